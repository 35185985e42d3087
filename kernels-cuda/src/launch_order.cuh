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
// (and, in expert_attention.cu, cache rows that the host knows the kernel just
// before does not write: anything older has ended before this kernel starts).
// `allow_next_kernel()` then lets the next kernel's blocks be scheduled as
// soon as every block of this one is running. On sm_80/86/89 both are empty
// and kernels run one after the other, as without the attribute.
__device__ __forceinline__ void wait_for_previous_kernel() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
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

// Starts pulling `bytes` of constant data at `p` into L2 (128-byte lines,
// spread over the block's threads); a hint, so it may run before the wait.
__device__ __forceinline__ void prefetch_l2(const void* p, unsigned long long bytes) {
    const char* c = static_cast<const char*>(p);
    for (unsigned long long off = threadIdx.x * 128ull; off < bytes; off += blockDim.x * 128ull)
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(c + off));
}
