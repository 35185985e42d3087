// The least a kernel of the expert tick's chain can cost, for the bench's
// launch floor (kernels-cuda/examples/launch_floor.rs); no op of the engine
// uses it. Each launch waits for the kernel before it (launch_order.cuh) and
// lets the next one be scheduled, as every kernel of the chain does; then
// each thread reads the 16 bytes the kernel before wrote for it (through
// L2) and writes them, plus 1, for the next. With cold_loads > 0 each thread
// also streams cold_loads 16-byte values of `cold`, a range no kernel of the
// chain read before (so from DRAM), as a projection streams its weights:
// after the wait, or before it (early != 0) as constant data may be.
// The sum of the thread's `loads` 16-byte values of block b's part of `cold`,
// cold[(b * loads + k) * blockDim.x + t]: coalesced, all in flight.
__device__ __forceinline__ float cold_sum(const float4* __restrict__ cold, int loads) {
    const float4* c = cold + (size_t)blockIdx.x * loads * blockDim.x + threadIdx.x;
    float sum = 0.f;
#pragma unroll 8
    for (int k = 0; k < loads; ++k) sum += __ldcs(c + (size_t)k * blockDim.x).x;
    return sum;
}

extern "C" __global__ void __launch_bounds__(256)
chain_step(const float4* __restrict__ src, float4* __restrict__ dst, const float4* __restrict__ cold,
           int cold_loads, int early) {
    const size_t i = (size_t)blockIdx.x * blockDim.x + threadIdx.x;
    float sum = early ? cold_sum(cold, cold_loads) : 0.f;
    ordered_kernel_entry();
    if (!early) sum = cold_sum(cold, cold_loads);
    float4 v = __ldcg(src + i);
    v.x += 1.f + sum;
    dst[i] = v;
}
