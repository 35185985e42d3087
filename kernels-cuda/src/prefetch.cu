// A hint, not an op: start pulling up to four ranges of constant data (the
// weights a later kernel of the chain reads) from DRAM into L2, so that the
// kernel finds them there and the memory stays busy while the chain's
// latency-bound kernels (the attention, the norms, the short projections)
// leave it idle. Writes nothing.
//
// The ordering rule of launch_order.cuh holds: the kernel waits for the one
// before it before it ends, so the kernel after it (whose wait waits for
// this one) still runs after the one before. It lets the next kernel be
// scheduled first: the next kernel's early part (its own constant reads)
// is not held up by the prefetch, and the one before this kernel is also
// the one the host's early-read rule (Gpu::previous_kernel) names, because
// this launch leaves that unchanged.
extern "C" __global__ void __launch_bounds__(256)
prefetch_to_l2(const char* p0, unsigned long long b0, const char* p1, unsigned long long b1, const char* p2,
               unsigned long long b2, const char* p3, unsigned long long b3) {
    allow_next_kernel();
    const char* p[4] = {p0, p1, p2, p3};
    const unsigned long long b[4] = {b0, b1, b2, b3};
    // Block x takes the x-th of gridDim.x equal pieces (whole 128-byte
    // lines) of each range, its threads over the piece (prefetch_l2).
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const unsigned long long piece = (b[i] + 128ull * gridDim.x - 1) / (128ull * gridDim.x) * 128ull;
        const unsigned long long at = piece * blockIdx.x;
        if (at < b[i]) prefetch_l2(p[i] + at, min(piece, b[i] - at));
    }
    wait_for_previous_kernel();
}
