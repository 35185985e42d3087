// RMSNorm over rows, fp32 statistics, in Hugging Face LLaMA's order:
// out = weight * half(x * rsqrt(mean(x^2) + eps)).
// (The residual add happens in the projection before the norm, and the
// expert's norms inside the projection after it: linear_skinny.cu.)
// One block of 256 threads per row; half2 loads (cols is even).
#include <cuda_fp16.h>

#define RMS_THREADS 256

__device__ __forceinline__ float block_sum(float v) {
    __shared__ float warp_sums[RMS_THREADS / 32];
    for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    if (lane == 0) warp_sums[warp] = v;
    __syncthreads();
    float total = 0.f;
    #pragma unroll
    for (int i = 0; i < RMS_THREADS / 32; ++i) total += warp_sums[i];
    return total;
}

__device__ __forceinline__ void normalize_row(const __half2* x, const __half2* w, __half2* out, int pairs, float eps, float sumsq) {
    const float inv = rsqrtf(sumsq / (2.f * pairs) + eps);
    for (int i = threadIdx.x; i < pairs; i += RMS_THREADS) {
        float2 v = __half22float2(x[i]);
        __half2 n = __floats2half2_rn(v.x * inv, v.y * inv);
        out[i] = __hmul2(w[i], n);
    }
}

extern "C" __global__ void __launch_bounds__(RMS_THREADS)
rmsnorm_f16(const __half* __restrict__ x, const __half* __restrict__ w, __half* __restrict__ out, int cols, float eps) {
    ordered_kernel_entry();
    const int pairs = cols / 2;
    const __half2* xr = reinterpret_cast<const __half2*>(x + (size_t)blockIdx.x * cols);
    __half2* outr = reinterpret_cast<__half2*>(out + (size_t)blockIdx.x * cols);
    float s = 0.f;
    for (int i = threadIdx.x; i < pairs; i += RMS_THREADS) {
        float2 v = __half22float2(xr[i]);
        s += v.x * v.x + v.y * v.y;
    }
    s = block_sum(s);
    normalize_row(xr, reinterpret_cast<const __half2*>(w), outr, pairs, eps, s);
}
