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
// is not held up by the prefetch, and the kernels before this one are also
// the ones the host's early-read rule (Gpu::may_overlap) names, because
// this launch leaves that unchanged. The same hint may instead ride on the
// next skinny projection (FASTSLOW_PREFETCH=ride: its `ahead` argument,
// prefetch_hint in launch_order.cuh), with no launch of its own.
extern "C" __global__ void __launch_bounds__(256) prefetch_to_l2(L2Hint h) {
    allow_next_kernel();
    prefetch_hint(h);
    wait_for_previous_kernel();
}
