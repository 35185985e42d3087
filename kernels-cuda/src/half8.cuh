// Eight halves at a time (one 16-byte load), shared by the skinny
// projections (linear_skinny.cu) and the fused QKV attention
// (expert_attention.cu): the RMS norm's two steps in rmsnorm_f16's order.
// compile.rs places this text before both sources.
#include <cuda_fp16.h>

// h = w * half(x * inv) on 8 halves, in rmsnorm_f16's order.
__device__ __forceinline__ uint4 norm8(uint4 v, uint4 w, float inv) {
    __half2* h = reinterpret_cast<__half2*>(&v);
    const __half2* g = reinterpret_cast<const __half2*>(&w);
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const float2 f = __half22float2(h[i]);
        h[i] = __hmul2(g[i], __floats2half2_rn(f.x * inv, f.y * inv));
    }
    return v;
}

// The sum of the squares of 8 halves, in fp32.
__device__ __forceinline__ float sumsq8(uint4 v) {
    const __half2* h = reinterpret_cast<const __half2*>(&v);
    float s = 0.f;
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const float2 f = __half22float2(h[i]);
        s += f.x * f.x + f.y * f.y;
    }
    return s;
}
