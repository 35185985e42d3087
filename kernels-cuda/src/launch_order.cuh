// Programmatic dependent launch (sm_90 and newer; compiled out below).
//
// On sm_90 the backend launches every kernel with the programmatic stream
// serialization attribute, so a kernel's blocks may start while the kernel
// before it on the stream is still running. Every kernel therefore calls
// `wait_for_previous_kernel()` before it reads anything an earlier kernel
// wrote and before it writes anything at all (an earlier kernel may still be
// reading it), and it does so unconditionally, before any early return:
// a kernel that finishes without waiting would let the next one overtake the
// one before it. Only reads of constant data (weights) may come first
// (and, in expert_attention.cu, cache rows that the host knows no kernel it
// may overlap writes: the one just before, as anything older has ended
// before this kernel starts, unless that one let this one go before its own
// wait, skinny_kernel_entry below; Gpu::may_overlap).
// `allow_next_kernel()` then lets the next kernel's blocks be scheduled as
// soon as every block of this one is running. On sm_80/86/89 both are empty
// and kernels run one after the other, as without the attribute.
// The in-graph trace (FASTSLOW_CUDA_TRACE=1 compiles every source with
// FASTSLOW_TRACE; kernels-cuda/src/trace.rs): thread 0 of block 0 stamps
// the global timer right after the wait, into the buffer the host points
// `fastslow_trace` at ([0]: the count, then the stamps in launch order), so
// that each kernel's share of a captured tick is the time from its stamp
// to the next kernel's. One atomic a kernel; nothing without the define.
// With FASTSLOW_TRACE_BLOCKS too (FASTSLOW_CUDA_TRACE=blocks), the kernels
// that hold a BlockTrace (below) also write one record a block as it ends:
// the global timer when it became resident and when it ended, and its SM's
// cycle counter then and at four phases of its own (trace_phase 2 to 5, 0
// where not reached). The cycle
// counter is cheap to read where %globaltimer is not (session 23: a
// version reading the global timer at every phase made the H100's tick
// 0.99 -> 1.40 ms) and counts cycles, where the global timer steps in up
// to a microsecond; the host puts the cycles on the global timeline with
// the clock the run's records give (kernels-cuda/src/trace.rs). Block 0
// publishes its launch's stamp index in fastslow_kernel_seq as it stamps;
// each block writes its record at slot (that index, its block index), so
// no block takes an atomic for it (a block past fastslow_blocks_per_launch,
// or a launch past fastslow_blocks_launches, writes none).
#ifdef FASTSLOW_TRACE
__device__ unsigned long long* fastslow_trace;
__device__ unsigned long long fastslow_trace_cap;
#endif
#ifdef FASTSLOW_TRACE_BLOCKS
__device__ unsigned long long* fastslow_blocks;  // records of 8 words
__device__ unsigned long long fastslow_blocks_per_launch;
__device__ unsigned long long fastslow_blocks_launches;
__device__ unsigned long long fastslow_kernel_seq;
// Thread 0's marks of this block: [0] the global timer when resident, [1]
// the cycle counter then, [2..5] phases 2 to 5 (cycles); and where its
// record goes: [6] the buffer, [7] records a launch, [8] launches.
__device__ __forceinline__ unsigned long long* block_phases() {
    __shared__ unsigned long long t[9];
    return t;
}
#endif
__device__ __forceinline__ unsigned long long global_timer() {
    unsigned long long t;
    asm volatile("mov.u64 %0, %%globaltimer;\n" : "=l"(t));
    return t;
}

__device__ __forceinline__ void trace_stamp() {
#ifdef FASTSLOW_TRACE
    if (threadIdx.x == 0 && blockIdx.x == 0 && blockIdx.y == 0 && blockIdx.z == 0 && fastslow_trace != nullptr) {
        const unsigned long long t = global_timer();
        const unsigned long long i = atomicAdd(fastslow_trace, 1ull);
        if (i < fastslow_trace_cap) fastslow_trace[1 + i] = t;
#ifdef FASTSLOW_TRACE_BLOCKS
        *reinterpret_cast<volatile unsigned long long*>(&fastslow_kernel_seq) = i;
#endif
    }
#endif
}

// Phase k (2 to 5: the kernel's own) of this block, by thread 0.
__device__ __forceinline__ void trace_phase(int k) {
#ifdef FASTSLOW_TRACE_BLOCKS
    if (threadIdx.x == 0) block_phases()[k] = clock64();
#endif
}

// Phase k unless this block has reached it already.
__device__ __forceinline__ void trace_phase_once(int k) {
#ifdef FASTSLOW_TRACE_BLOCKS
    if (threadIdx.x == 0 && block_phases()[k] == 0) block_phases()[k] = clock64();
#endif
}

// Held for a kernel's whole body: its block's record, written as it ends.
// The record's place (the buffer and its bounds, constant for the run) is
// read as the block becomes resident, so that at its end only the launch's
// stamp index is a load on the way to the stores; it is kept in shared
// memory with the marks, not in registers: values live across the kernels'
// non-inlined calls are saved to the stack (session 24: 48-152 bytes of
// spills in the traced skinny entry points, 186 registers in the traced
// cluster attention against 162).
struct BlockTrace {
    __device__ __forceinline__ BlockTrace() {
#ifdef FASTSLOW_TRACE_BLOCKS
        if (threadIdx.x == 0) {
            unsigned long long* t = block_phases();
            t[0] = global_timer();
            t[1] = clock64();
            t[2] = t[3] = t[4] = t[5] = 0;
            t[6] = reinterpret_cast<unsigned long long>(fastslow_blocks);
            t[7] = fastslow_blocks_per_launch;
            t[8] = fastslow_blocks_launches;
        }
#endif
    }
    // No record for this block: one that leaves before its launch's block 0
    // has stamped (an idle block of the resident expert attention) would
    // read the launch before's index and write into that one's records.
    __device__ __forceinline__ void skip() const {
#ifdef FASTSLOW_TRACE_BLOCKS
        if (threadIdx.x == 0) block_phases()[6] = 0;
#endif
    }
    __device__ __forceinline__ ~BlockTrace() {
#ifdef FASTSLOW_TRACE_BLOCKS
        const unsigned long long* t = block_phases();
        if (threadIdx.x == 0 && t[6] != 0) {
            const unsigned long long seq = *reinterpret_cast<volatile unsigned long long*>(&fastslow_kernel_seq);
            const unsigned long long end_cycles = clock64();
            const unsigned long long end = global_timer();
            const unsigned long long b = blockIdx.x + gridDim.x * (blockIdx.y + gridDim.y * blockIdx.z);
            const unsigned long long per_launch = t[7];
            if (seq < t[8] && b < per_launch) {
                unsigned long long* r = reinterpret_cast<unsigned long long*>(t[6]) + 8 * (seq * per_launch + b);
                // [entry, end] global timer; [entry, phases 2-5, end] cycles.
                r[0] = t[0];
                r[1] = end;
#pragma unroll
                for (int k = 1; k < 6; ++k) r[1 + k] = t[k];
                r[7] = end_cycles;
            }
        }
#endif
    }
};

__device__ __forceinline__ void wait_for_previous_kernel() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
    trace_stamp();
}

__device__ __forceinline__ void allow_next_kernel() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
#endif
}

// Both, at the top of a kernel that has nothing constant to prefetch.
__device__ __forceinline__ void ordered_kernel_entry() {
    wait_for_previous_kernel();
    allow_next_kernel();
}

// Readiness counters between the expert's QKV projection and its attention
// (the NVRTC define FASTSLOW_ATTN_READY, `FASTSLOW_ATTN_READY=1`, sm_90):
// the projection's blocks count the qkv columns they have stored into one
// counter a kv head (the columns its attention reads: its group's query
// heads, its key head and its value head), and a kv head's attention
// cluster starts when its counter is full, instead of waiting for the whole
// projection to end and flush. The attention then does not wait on the
// grid: what it reads from earlier kernels is ordered through the
// projection's own wait (the attention is scheduled only once every
// projection block is past it), and the kernels after the attention are
// ordered behind the projection too, because every projection block counts
// its columns only after all its reads and writes. The cluster resets its
// counter once all its blocks have seen it full (the next writer is the
// next layer's projection, four waits later).
struct ReadySignal {
    int* counters;  // kv_heads counters, zero before the projection; null: no signal
    int head_dim, heads, kv_heads;
};

// The counter of qkv column `col`: query head h -> kv head h / group; the
// key and value heads -> themselves.
__device__ __forceinline__ int ready_counter(int col, const ReadySignal& r) {
    const int s = col / r.head_dim;
    return s < r.heads ? s / (r.heads / r.kv_heads) : s < r.heads + r.kv_heads ? s - r.heads : s - r.heads - r.kv_heads;
}

// The producer's count, by every thread of the block after its last store
// and read: rows [r0, r0 + cols) of qkv in each of the block's row blocks
// (whole row blocks of one head: the host checks that per_block divides
// head_dim).
__device__ __forceinline__ void signal_ready(const ReadySignal& r, int rows, int per_block) {
    if (!r.counters) return;
    __threadfence();  // this thread's stores, device-wide
    __syncthreads();
    if (threadIdx.x == 0) {
        __threadfence();
        const int nrb = (rows + per_block - 1) / per_block;
        for (int rb = blockIdx.x; rb < nrb; rb += gridDim.x)
            atomicAdd(r.counters + ready_counter(rb * per_block, r), min(per_block, rows - rb * per_block));
    }
}

// The consumer's step past the projection (instead of ordered_kernel_entry):
// thread 0 polls the counter (acquire) until it holds `expected` columns,
// the block meets, then it lets the next kernel go. A counter that never
// fills (a projection launched without the signal) traps after some four
// million polls (a second or more) instead of hanging the device.
__device__ __forceinline__ void await_ready(const int* counter, int expected) {
    if (threadIdx.x == 0) {
        int v = 0;
        for (unsigned spins = 0;; ++spins) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
            asm volatile("ld.acquire.gpu.global.b32 %0, [%1];\n" : "=r"(v) : "l"(counter) : "memory");
#else
            v = *reinterpret_cast<const volatile int*>(counter);
#endif
            if (v >= expected) break;
            if (spins > (1u << 22)) __trap();
            __nanosleep(32);
        }
    }
    __syncthreads();
    trace_stamp();
    allow_next_kernel();
}

// The skinny projections' step past the kernel before. With the NVRTC
// define FASTSLOW_SKINNY_ALLOW_EARLY (`FASTSLOW_SKINNY_ALLOW_EARLY=1`,
// `Gpu::skinny_allow_early`) they let the next kernel be scheduled before
// their own wait, as soon as all their blocks are resident, so that its
// constant reads (weights, hints) start one kernel earlier still; the next
// kernel's early part may then overlap this one's predecessor too, which
// the host accounts for (`Gpu::may_overlap`). Their wait stays unconditional.
__device__ __forceinline__ void skinny_kernel_entry() {
#ifdef FASTSLOW_SKINNY_ALLOW_EARLY
    allow_next_kernel();
    wait_for_previous_kernel();
#else
    ordered_kernel_entry();
#endif
}

// Starts pulling `bytes` of constant data at `p` into L2 (128-byte lines,
// spread over the block's threads); a hint, so it may run before the wait.
// With the NVRTC define FASTSLOW_PREFETCH_EVICT_LAST
// (`FASTSLOW_PREFETCH_EVICT_LAST=1`) the lines come in at the L2's
// evict-last priority, so that the traffic between the prefetch and its
// reader evicts other lines first (sm_80 PTX).
__device__ __forceinline__ void prefetch_l2(const void* p, unsigned long long bytes) {
    const char* c = static_cast<const char*>(p);
    for (unsigned long long off = threadIdx.x * 128ull; off < bytes; off += blockDim.x * 128ull) {
#ifdef FASTSLOW_PREFETCH_EVICT_LAST
        asm volatile("prefetch.global.L2::evict_last [%0];\n" ::"l"(c + off));
#else
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(c + off));
#endif
    }
}

// Up to four ranges of constant data (weights) that a later kernel of the
// stream reads: the host's `Backend::prefetch` hints, launched on their own
// (prefetch.cu) or riding on the next skinny projection (`ops::prefetch`,
// `FASTSLOW_PREFETCH`). Passed by value; a zero size is no range.
struct L2Hint {
    const char* p[4];
    unsigned long long bytes[4];
};

// This block's share of `h`: block b of the grid's B blocks takes the b-th
// of B equal pieces (whole 128-byte lines) of each range, its threads over
// the piece. A hint: it may run before the wait.
__device__ __forceinline__ void prefetch_hint(const L2Hint& h) {
    const unsigned long long blocks = (unsigned long long)gridDim.x * gridDim.y * gridDim.z;
    const unsigned long long b = blockIdx.x + gridDim.x * (blockIdx.y + (unsigned long long)gridDim.y * blockIdx.z);
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        if (h.bytes[i] == 0) continue;
        const unsigned long long piece = (h.bytes[i] + 128ull * blocks - 1) / (128ull * blocks) * 128ull;
        const unsigned long long at = piece * b;
        if (at < h.bytes[i]) prefetch_l2(h.p[i] + at, min(piece, h.bytes[i] - at));
    }
}
