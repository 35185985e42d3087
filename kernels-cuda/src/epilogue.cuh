// The projections' epilogue code, shared by linear_skinny.cu and linear_tc.cu
// (placed in front of both): `epi` holds the activation in bits 0-1 (0 none,
// 1 ReLU, 2 SiLU; after the bias) and EPI_ACCUMULATE, which adds the result
// to what the output already holds (the residual stream, x += a . W^T),
// before the one rounding to fp16. EPI_EARLY_RESIDUAL (with EPI_ACCUMULATE,
// skinny kernels only; on unless FASTSLOW_EARLY_RESIDUAL=0): each thread reads the
// output it will add to right after the kernel's wait, so that the L2 round
// trip overlaps the weights' loads instead of following the reduction.
#define EPI_ACT_MASK 3
#define EPI_ACCUMULATE 4
#define EPI_EARLY_RESIDUAL 8

__device__ __forceinline__ float act_apply(float v, int act) {
    if (act == 1) return fmaxf(v, 0.f);
    if (act == 2) return v / (1.f + __expf(-v));  // exp overflow gives -0, never NaN
    return v;
}
