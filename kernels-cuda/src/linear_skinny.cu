// Skinny projections for 1..16 tokens: weight-streaming GEMVs on the tensor
// cores.
//
//   linear_skinny_f16: out[t][o] = act(sum_k x[t][k] * w[o][k] + bias[o])
//   swiglu_skinny_f16: out[t][j] = silu(x_t . w[j]) * (x_t . w[d_ff + j])
//
// x [n, in_f], w [out_f, in_f] (Hugging Face [out, in]), out [n, out_f], all
// row-major fp16; accumulation in fp32; bias may be null; act 0 none, 1 ReLU,
// 2 SiLU, applied after the bias; each output is rounded to fp16 once.
//
// These are memory-bound: every weight byte is read from DRAM exactly once
// per launch, for all n tokens at once. The arithmetic (n <= 16 dot products
// per weight) goes to mma.sync m16n8k16 so that it costs nothing next to the
// loads: A = 16 tokens x 16 k of x (tokens >= n are zero), B = 16 k x 8
// weight rows, C = 16 tokens x 8 outputs in fp32.
//
// The reduction over k does not care which k sits in which mma slot, so each
// lane loads 8 *consecutive* halves (one 16-byte load) of a weight row and of
// its two token rows, and the same permutation is used for A and B: for a
// "k-step" of 32 consecutive k, lane (g = lane / 4, q = lane % 4) loads
// k0 + 8q .. k0 + 8q + 7 of weight row g and of tokens g and g + 8; halves
// 0..3 feed the first mma (its slots 2q, 2q+1, 2q+8, 2q+9) and halves 4..7
// the second. The four lanes of a row read 64 contiguous bytes: full sectors.
//
// Work split: a block owns ROWS = 8 G weight rows (G groups of 8; for swiglu
// G/2 gate groups and the G/2 up groups of the same j) and all of K; its warps
// interleave over the k-steps (warp w takes k-steps w, w + W, ...), each
// issuing U k-steps x G rows of 16-byte weight loads (and 2 U of x) before it
// consumes them (G = 4: U = 4, 256 weight bytes a lane, 8 KB a warp; G = 1:
// U = 8), then the warps' fp32 partials are summed in shared memory. No
// atomics, no second pass, deterministic.
//
// x is read through the read-only/L1 path (__ldg), not staged in shared
// memory: x can be 16 x 11008 halves (352 KB), each warp needs only its own
// k-steps of it, and the same x slices are read by every block on the SM, so
// L1/L2 serve it; per weight byte the block reads n / ROWS bytes of x. The
// weights are loaded with L1::no_allocate so that they do not evict x.
//
// Configuration (the kernel derives it from the launch, so any launch is
// correct): G = 4 (32 rows a block) unless gridDim.x >= ceil(rows / 8), then
// G = 1 for linear, 2 for swiglu (8 rows a block: more blocks for small
// out_f). Blocks stride over row blocks, and tokens are taken 16 at a time,
// so any grid and any n are computed. blockDim.x must be a multiple of 32,
// at most 512.
//
// Fast path when in_f % 8 == 0 and x, w are 16-byte aligned (every row is
// then 16-byte aligned); otherwise a general path with element loads.
#include <cuda_fp16.h>

#define SK_MAX_WARPS 16
#define SK_MAX_ROWS 32  // 8 * G, G <= 4
#define SK_RED_STRIDE 20  // floats per reduced row: 16 tokens + pad (fewer bank conflicts)

__device__ __forceinline__ void mma_16816(float (&c)[4], unsigned a0, unsigned a1, unsigned a2, unsigned a3,
                                          unsigned b0, unsigned b1) {
    asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

// 16-byte loads as single predicated instructions (zero when !pred), so that
// a batch of them is straight-line code that ptxas issues back to back.
// Weights are streamed once: read-only path, no L1 allocation.
__device__ __forceinline__ uint4 ld_weights(const __half* p, bool pred) {
    uint4 v;
    asm("{\n .reg .pred p;\n setp.ne.b32 p, %5, 0;\n"
        " mov.b32 %0, 0;\n mov.b32 %1, 0;\n mov.b32 %2, 0;\n mov.b32 %3, 0;\n"
        " @p ld.global.nc.L1::no_allocate.v4.u32 {%0,%1,%2,%3}, [%4];\n}\n"
        : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
        : "l"(p), "r"((int)pred));
    return v;
}

// x is shared by every block: read-only path, cached in L1.
__device__ __forceinline__ uint4 ld_x(const __half* p, bool pred) {
    uint4 v;
    asm("{\n .reg .pred p;\n setp.ne.b32 p, %5, 0;\n"
        " mov.b32 %0, 0;\n mov.b32 %1, 0;\n mov.b32 %2, 0;\n mov.b32 %3, 0;\n"
        " @p ld.global.nc.v4.u32 {%0,%1,%2,%3}, [%4];\n}\n"
        : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
        : "l"(p), "r"((int)pred));
    return v;
}

// 8 consecutive halves p[0..8), those at k + i >= K read as zero (general path).
__device__ __forceinline__ uint4 ld8_guarded(const __half* p, int k, int K) {
    unsigned short h[8];
    const unsigned short* s = reinterpret_cast<const unsigned short*>(p);
#pragma unroll
    for (int i = 0; i < 8; ++i) h[i] = (k + i < K) ? __ldg(s + i) : (unsigned short)0;
    uint4 v;
    v.x = h[0] | ((unsigned)h[1] << 16);
    v.y = h[2] | ((unsigned)h[3] << 16);
    v.z = h[4] | ((unsigned)h[5] << 16);
    v.w = h[6] | ((unsigned)h[7] << 16);
    return v;
}

__device__ __forceinline__ float act_apply(float v, int act) {
    if (act == 1) return fmaxf(v, 0.f);
    if (act == 2) return v / (1.f + __expf(-v));  // exp overflow gives -0, never NaN
    return v;
}

// One row block (ROWS = 8 G rows) for 16 tokens starting at t0.
// SWIGLU: groups [0, G/2) are gate rows j0 + 8i + c, groups [G/2, G) the up
// rows d_ff + j0 + 8(i - G/2) + c; `rows` is d_ff then, else out_f.
template <int G, bool VEC, bool SWIGLU>
__device__ __forceinline__ void skinny_block(const __half* __restrict__ x, const __half* __restrict__ w,
                                             const __half* __restrict__ bias, __half* __restrict__ out, int n,
                                             int K, int rows, int act, int t0, int rb, float* red) {
    // k-steps in flight per warp (the general path holds 8 scalars per load: fewer).
    constexpr int U = VEC ? (G == 1 ? 8 : 4) : (G == 1 ? 2 : 1);
    constexpr int OUT_PER_BLOCK = SWIGLU ? 4 * G : 8 * G;
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, nw = blockDim.x >> 5;
    const int g = lane >> 2, q = lane & 3;
    const int nks = (K + 31) >> 5;

    // This lane's two token rows (g and g + 8) and its weight row in each group.
    const int ta = t0 + g, tb = t0 + g + 8;
    const bool ta_ok = ta < n, tb_ok = tb < n;
    const __half* xa = x + (size_t)(ta_ok ? ta : 0) * K;
    const __half* xb = x + (size_t)(tb_ok ? tb : 0) * K;
    const __half* wr[G];
    bool wok[G];
#pragma unroll
    for (int i = 0; i < G; ++i) {
        int r;
        if constexpr (SWIGLU) {
            const int j = rb * OUT_PER_BLOCK + 8 * (i % (G / 2)) + g;
            wok[i] = j < rows;
            r = (i < G / 2) ? j : rows + j;
        } else {
            r = rb * OUT_PER_BLOCK + 8 * i + g;
            wok[i] = r < rows;
        }
        wr[i] = w + (size_t)(wok[i] ? r : 0) * K;
    }

    float acc[G][4];
#pragma unroll
    for (int i = 0; i < G; ++i) acc[i][0] = acc[i][1] = acc[i][2] = acc[i][3] = 0.f;

    for (int ks0 = warp; ks0 < nks; ks0 += nw * U) {
        uint4 av[U], bv[U], wv[U][G];
        // Issue every load of the batch first (weights from DRAM, x from L1/L2).
#pragma unroll
        for (int u = 0; u < U; ++u) {
            const int k = (ks0 + u * nw) * 32 + q * 8;
            const bool kin = k < K;  // VEC: K % 8 == 0, so the 8 halves are all in or all out
            if constexpr (VEC) {
                av[u] = ld_x(xa + k, kin && ta_ok);
                bv[u] = ld_x(xb + k, kin && tb_ok);
#pragma unroll
                for (int i = 0; i < G; ++i) wv[u][i] = ld_weights(wr[i] + k, kin && wok[i]);
            } else {
                const uint4 z = make_uint4(0, 0, 0, 0);
                av[u] = (kin && ta_ok) ? ld8_guarded(xa + k, k, K) : z;
                bv[u] = (kin && tb_ok) ? ld8_guarded(xb + k, k, K) : z;
#pragma unroll
                for (int i = 0; i < G; ++i) wv[u][i] = (kin && wok[i]) ? ld8_guarded(wr[i] + k, k, K) : z;
            }
        }
#pragma unroll
        for (int u = 0; u < U; ++u) {
#pragma unroll
            for (int i = 0; i < G; ++i) {
                mma_16816(acc[i], av[u].x, bv[u].x, av[u].y, bv[u].y, wv[u][i].x, wv[u][i].y);
                mma_16816(acc[i], av[u].z, bv[u].z, av[u].w, bv[u].w, wv[u][i].z, wv[u][i].w);
            }
        }
    }

    // C fragment: acc[i][0..1] = token g, rows 8i + 2q, 8i + 2q + 1; acc[i][2..3] = token g + 8.
#pragma unroll
    for (int i = 0; i < G; ++i) {
        float* r0 = red + (warp * SK_MAX_ROWS + 8 * i + 2 * q) * SK_RED_STRIDE;
        float* r1 = r0 + SK_RED_STRIDE;
        r0[g] = acc[i][0];
        r1[g] = acc[i][1];
        r0[g + 8] = acc[i][2];
        r1[g + 8] = acc[i][3];
    }
    __syncthreads();
    const int ntok = min(16, n - t0);
    for (int idx = threadIdx.x; idx < OUT_PER_BLOCK * ntok; idx += blockDim.x) {
        const int c = idx % OUT_PER_BLOCK, t = idx / OUT_PER_BLOCK;  // c fastest: coalesced stores
        const int o = rb * OUT_PER_BLOCK + c;
        if (o >= rows) continue;
        if constexpr (SWIGLU) {
            // gate row c of the block is reduced row (c / 8) * 8 + c % 8 = c (c < 4G), up is c + 4G.
            float gs = 0.f, us = 0.f;
            for (int wi = 0; wi < nw; ++wi) {
                gs += red[(wi * SK_MAX_ROWS + c) * SK_RED_STRIDE + t];
                us += red[(wi * SK_MAX_ROWS + c + 4 * G) * SK_RED_STRIDE + t];
            }
            out[(size_t)(t0 + t) * rows + o] = __float2half_rn(gs / (1.f + __expf(-gs)) * us);
        } else {
            float s = 0.f;
            for (int wi = 0; wi < nw; ++wi) s += red[(wi * SK_MAX_ROWS + c) * SK_RED_STRIDE + t];
            if (bias != nullptr) s += __half2float(bias[o]);
            out[(size_t)(t0 + t) * rows + o] = __float2half_rn(act_apply(s, act));
        }
    }
    __syncthreads();  // `red` is reused by the next row block
}

// Every row block and token chunk for one configuration. Not inlined: each
// variant then gets its own register allocation.
template <int G, bool VEC, bool SWIGLU>
__device__ __noinline__ void skinny_all(const __half* x, const __half* w, const __half* bias, __half* out, int n,
                                        int K, int rows, int act, float* red) {
    const int per_block = SWIGLU ? 4 * G : 8 * G;
    const int nrb = (rows + per_block - 1) / per_block;
    for (int t0 = 0; t0 < n; t0 += 16)
        for (int rb = blockIdx.x; rb < nrb; rb += gridDim.x)
            skinny_block<G, VEC, SWIGLU>(x, w, bias, out, n, K, rows, act, t0, rb, red);
}

// The weights of this block's first row block (`per_block` outputs: rows
// for linear, j of gate and of up for swiglu) start towards L2 while the
// previous kernel may still run (programmatic dependent launch): the
// weights are constant, and the block's own loads then find them closer.
// At most 64 KB a range, so that early blocks do not flood L2.
template <bool SWIGLU>
__device__ __forceinline__ void prefetch_first_rows(const __half* w, int K, int rows, int per_block) {
    const int r0 = blockIdx.x * per_block;
    if (r0 >= rows || K <= 0) return;
    const unsigned long long cap = 64ull << 10;
    const unsigned long long bytes = (unsigned long long)min(per_block, rows - r0) * K * 2;
    prefetch_l2(w + (size_t)r0 * K, bytes < cap ? bytes : cap);
    if (SWIGLU) prefetch_l2(w + ((size_t)rows + r0) * K, bytes < cap ? bytes : cap);
}

template <bool SWIGLU>
__device__ __forceinline__ void skinny_dispatch(const __half* x, const __half* w, const __half* bias, __half* out,
                                                int n, int K, int rows, int act) {
    __shared__ __align__(16) float red[SK_MAX_WARPS * SK_MAX_ROWS * SK_RED_STRIDE];
    // Small configuration (8 rows a block) iff the grid has a block for each of them.
    const bool small = gridDim.x >= (unsigned)((rows + 7) / 8);
    prefetch_first_rows<SWIGLU>(w, K, rows, small ? 8 : (SWIGLU ? 16 : 32));
    ordered_kernel_entry();
    if ((blockDim.x & 31) != 0 || blockDim.x > 32 * SK_MAX_WARPS || n <= 0 || rows <= 0) return;
    const bool vec = (K & 7) == 0 && ((reinterpret_cast<size_t>(x) | reinterpret_cast<size_t>(w)) & 15) == 0;
    constexpr int GS = SWIGLU ? 2 : 1;
    if (small) {
        if (vec) skinny_all<GS, true, SWIGLU>(x, w, bias, out, n, K, rows, act, red);
        else skinny_all<GS, false, SWIGLU>(x, w, bias, out, n, K, rows, act, red);
    } else {
        if (vec) skinny_all<4, true, SWIGLU>(x, w, bias, out, n, K, rows, act, red);
        else skinny_all<4, false, SWIGLU>(x, w, bias, out, n, K, rows, act, red);
    }
}

extern "C" __global__ void __launch_bounds__(512)
linear_skinny_f16(const __half* __restrict__ x, const __half* __restrict__ w, const __half* __restrict__ bias,
                  __half* __restrict__ out, int n, int in_f, int out_f, int act) {
    skinny_dispatch<false>(x, w, bias, out, n, in_f, out_f, act);
}

extern "C" __global__ void __launch_bounds__(512)
swiglu_skinny_f16(const __half* __restrict__ x, const __half* __restrict__ w_gate_up, __half* __restrict__ out,
                  int n, int in_f, int d_ff) {
    skinny_dispatch<true>(x, w_gate_up, nullptr, out, n, in_f, d_ff, 0);
}
