// The action expert's attention, flash-decoding style: n_q <= 16 query rows
// of the fused QKV attend with no mask over the keys
//   [K cache positions 0..n_visible-1 of their kv head ; the n_q rows' own keys]
// (values likewise), scale 1/sqrt(head_dim). n_visible is read on the device
// from *visible, so one captured graph serves every cache length: the grid
// is fixed and each block derives its key range from n_visible.
//
// expert_attention_split_f16: grid (splits + 1, kv_heads), block 128.
//   Block (s, g), s < splits, takes cache positions
//   [s * nv / splits, (s + 1) * nv / splits) of kv head g (nv = n_visible
//   clamped to [0, capacity]): an even share at every length, possibly
//   empty. Block (splits, g) takes the n_q own keys from qkv. Each block
//   streams its keys once (cp.async 16-byte copies into shared tiles of 64)
//   and uses every key for all n_q queries of all query heads of kv head g:
//   the (head-in-group, query) pairs are flattened (f = r * n_q + i, head
//   h = g * group + r) into m16 tiles of an mma.sync flash-attention. With one
//   or two 16-row tiles the 4 warps split each key tile 4 or 2 ways and
//   merge in shared memory. (More than 4 tiles, i.e. n_q * group > 64,
//   loops over groups of 4 tiles and re-reads the block's keys per group.)
//   It writes one fp32 partial per (split, head, query):
//     part_ml[p * 2 + 0] = m  running max of score * log2(e), -inf if empty
//     part_ml[p * 2 + 1] = l  sum of exp2(score * log2(e) - m), 0 if empty
//     part_o[p * D + d]      sum of exp2(score * log2(e) - m) * v[d], unnormalized
//   with p = (s * heads + h) * n_q + i, s in 0..=splits.
// expert_attention_merge_f16: one thread per 4 output values; combines the
//   splits + 1 partials of its row by the log-sum-exp rule (empty splits
//   weigh 0; the own-keys split is never empty) and writes
//   out[i][h * D + d] in fp16.
#include <cuda_fp16.h>

#define ATT_THREADS 128
#define ATT_WARPS 4
#define KT 64       // key positions per shared tile
#define PAD 8       // fp16 padding per shared row: ldmatrix rows hit distinct banks
#define MAX_D 128
#define LOG2E 1.4426950408889634f
#define NEG_INF __int_as_float(0xff800000u)

// ---- sm_80 building blocks (a copy of causal_attention.cu's: NVRTC compiles each file alone) ----

__device__ __forceinline__ unsigned smem_u32(const void* p) {
    return (unsigned)__cvta_generic_to_shared(p);
}

// 16 bytes global -> shared, asynchronously; zero-fills (reads nothing) when !valid.
__device__ __forceinline__ void cp_async16(void* dst, const void* src, bool valid) {
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(smem_u32(dst)), "l"(src),
                 "r"(valid ? 16 : 0));
}

__device__ __forceinline__ void cp_async_wait_all() { asm volatile("cp.async.wait_all;\n" ::: "memory"); }

__device__ __forceinline__ void ldsm_x4(unsigned (&r)[4], const __half* p) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(smem_u32(p)));
}

__device__ __forceinline__ void ldsm_x4_trans(unsigned (&r)[4], const __half* p) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
                 : "r"(smem_u32(p)));
}

// c += a (16x16, row) * b (16x8, col), fp16 in, fp32 accumulate.
__device__ __forceinline__ void mma16816(float (&c)[4], const unsigned (&a)[4], unsigned b0, unsigned b1) {
    asm("mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
        "{%0,%1,%2,%3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

__device__ __forceinline__ unsigned pack_half2(float lo, float hi) {
    __half2 h = __floats2half2_rn(lo, hi);
    return *reinterpret_cast<unsigned*>(&h);
}

// Lane roles in an m16n8k16 fragment: row group g (rows g and g + 8), quad q
// (columns 2q, 2q + 1); for ldmatrix x4, the 8x8 matrix a lane addresses and
// the row of it.
struct Lane {
    int g, q, mat, mrow;
    __device__ Lane() {
        const int lane = threadIdx.x & 31;
        g = lane >> 2;
        q = lane & 3;
        mat = lane >> 3;
        mrow = lane & 7;
    }
};

// A-fragments of 16 query rows (row g at qa, row g + 8 at qb; null: zeros).
template <int D>
__device__ __forceinline__ void load_q(unsigned (&qa)[D / 16][4], const __half* ra, const __half* rb) {
    const Lane ln;
#pragma unroll
    for (int k = 0; k < D / 16; ++k) {
        const int c = k * 16 + 2 * ln.q;
        qa[k][0] = ra ? *reinterpret_cast<const unsigned*>(ra + c) : 0u;
        qa[k][1] = rb ? *reinterpret_cast<const unsigned*>(rb + c) : 0u;
        qa[k][2] = ra ? *reinterpret_cast<const unsigned*>(ra + c + 8) : 0u;
        qa[k][3] = rb ? *reinterpret_cast<const unsigned*>(rb + c + 8) : 0u;
    }
}

// One warp's running softmax state for its 16 rows: o in the C-fragment
// layout, m the running max of score * log2(e) (quad-uniform), l this lane's
// share of the running sum (quad-reduced in stash()).
template <int D>
struct WarpAcc {
    float o[D / 8][4];
    float m[2], l[2];
    __device__ void init() {
#pragma unroll
        for (int n = 0; n < D / 8; ++n) o[n][0] = o[n][1] = o[n][2] = o[n][3] = 0.f;
        m[0] = m[1] = NEG_INF;
        l[0] = l[1] = 0.f;
    }
};

// Copies `valid` key and value rows (row stride `stride` fp16) into the
// shared tile (KT rows of D + PAD), zero-filling rows valid..KT-1.
template <int D>
__device__ __forceinline__ void load_tile(__half* ks, __half* vs, const __half* kg, const __half* vg,
                                          size_t stride, int valid) {
    constexpr int CH = D / 8;  // 16-byte chunks per row
#pragma unroll
    for (int c = threadIdx.x; c < KT * CH; c += ATT_THREADS) {
        const int j = c / CH, part = (c % CH) * 8;
        const bool ok = j < valid;
        const size_t off = ok ? (size_t)j * stride + part : 0;
        cp_async16(ks + j * (D + PAD) + part, kg + off, ok);
        cp_async16(vs + j * (D + PAD) + part, vg + off, ok);
    }
}

// One warp: its 16 rows (qa) against the SK keys at shared rows ks[0..SK),
// vs[0..SK). Key j of the slice counts for row g iff j <= lim0 (row g + 8:
// lim1); a negative limit masks the whole row.
template <int D, int SK>
__device__ __forceinline__ void attend_slice(WarpAcc<D>& acc, const unsigned (&qa)[D / 16][4], const __half* ks,
                                             const __half* vs, int lim0, int lim1, float qk_scale) {
    constexpr int LD = D + PAD;
    const Lane ln;
    float s[SK / 8][4];
#pragma unroll
    for (int n = 0; n < SK / 8; ++n) s[n][0] = s[n][1] = s[n][2] = s[n][3] = 0.f;

    // S = Q K^T. B[k = d][n = key] is K row-major, i.e. ldmatrix without
    // .trans; one x4 covers two 8-key tiles x the two 8-wide halves of k16.
#pragma unroll
    for (int k = 0; k < D / 16; ++k) {
#pragma unroll
        for (int n = 0; n < SK / 8; n += 2) {
            unsigned b[4];
            ldsm_x4(b, ks + ((n + (ln.mat >> 1)) * 8 + ln.mrow) * LD + k * 16 + (ln.mat & 1) * 8);
            mma16816(s[n], qa[k], b[0], b[1]);
            mma16816(s[n + 1], qa[k], b[2], b[3]);
        }
    }

    // Scale into the log2 domain, mask, and take the row maxima (the 4 lanes
    // of a quad hold one row's columns).
    float mx0 = NEG_INF, mx1 = NEG_INF;
#pragma unroll
    for (int n = 0; n < SK / 8; ++n) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
            const int j = n * 8 + 2 * ln.q + (e & 1);
            s[n][e] = j <= (e < 2 ? lim0 : lim1) ? s[n][e] * qk_scale : NEG_INF;
        }
        mx0 = fmaxf(mx0, fmaxf(s[n][0], s[n][1]));
        mx1 = fmaxf(mx1, fmaxf(s[n][2], s[n][3]));
    }
#pragma unroll
    for (int x = 1; x <= 2; x <<= 1) {
        mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffffu, mx0, x));
        mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffffu, mx1, x));
    }
    const float m0 = fmaxf(acc.m[0], mx0), m1 = fmaxf(acc.m[1], mx1);
    // A row with no key yet keeps m = -inf; subtract 0 then so that
    // exp2(-inf - base) is 0, never NaN.
    const float base0 = m0 == NEG_INF ? 0.f : m0, base1 = m1 == NEG_INF ? 0.f : m1;
    const float alpha0 = exp2f(acc.m[0] - base0), alpha1 = exp2f(acc.m[1] - base1);
    acc.m[0] = m0;
    acc.m[1] = m1;
    float sum0 = 0.f, sum1 = 0.f;
#pragma unroll
    for (int n = 0; n < SK / 8; ++n) {
        s[n][0] = exp2f(s[n][0] - base0);
        s[n][1] = exp2f(s[n][1] - base0);
        s[n][2] = exp2f(s[n][2] - base1);
        s[n][3] = exp2f(s[n][3] - base1);
        sum0 += s[n][0] + s[n][1];
        sum1 += s[n][2] + s[n][3];
    }
    acc.l[0] = acc.l[0] * alpha0 + sum0;
    acc.l[1] = acc.l[1] * alpha1 + sum1;
#pragma unroll
    for (int n = 0; n < D / 8; ++n) {
        acc.o[n][0] *= alpha0;
        acc.o[n][1] *= alpha0;
        acc.o[n][2] *= alpha1;
        acc.o[n][3] *= alpha1;
    }

    // O += P V. The C fragments of two adjacent 8-key tiles are exactly the
    // A fragment of one k16 step; B[k = key][n = d] is V row-major, read
    // with ldmatrix.trans (one x4: two 8-wide d tiles x both key halves).
#pragma unroll
    for (int k = 0; k < SK / 16; ++k) {
        const unsigned pa[4] = {pack_half2(s[2 * k][0], s[2 * k][1]), pack_half2(s[2 * k][2], s[2 * k][3]),
                                pack_half2(s[2 * k + 1][0], s[2 * k + 1][1]),
                                pack_half2(s[2 * k + 1][2], s[2 * k + 1][3])};
#pragma unroll
        for (int n = 0; n < D / 8; n += 2) {
            unsigned b[4];
            ldsm_x4_trans(b, vs + (k * 16 + (ln.mat & 1) * 8 + ln.mrow) * LD + (n + (ln.mat >> 1)) * 8);
            mma16816(acc.o[n], pa, b[0], b[1]);
            mma16816(acc.o[n + 1], pa, b[2], b[3]);
        }
    }
}

// Writes a warp's state to shared: m and the quad-reduced l per row
// (mbuf/lbuf[16]), o unnormalized (obuf[16][D + 4]).
template <int D>
__device__ __forceinline__ void stash(const WarpAcc<D>& acc, float* obuf, float* mbuf, float* lbuf) {
    const Lane ln;
    float l0 = acc.l[0], l1 = acc.l[1];
#pragma unroll
    for (int x = 1; x <= 2; x <<= 1) {
        l0 += __shfl_xor_sync(0xffffffffu, l0, x);
        l1 += __shfl_xor_sync(0xffffffffu, l1, x);
    }
    if (ln.q == 0) {
        mbuf[ln.g] = acc.m[0];
        mbuf[ln.g + 8] = acc.m[1];
        lbuf[ln.g] = l0;
        lbuf[ln.g + 8] = l1;
    }
#pragma unroll
    for (int n = 0; n < D / 8; ++n) {
        const int c = n * 8 + 2 * ln.q;
        *reinterpret_cast<float2*>(obuf + ln.g * (D + 4) + c) = make_float2(acc.o[n][0], acc.o[n][1]);
        *reinterpret_cast<float2*>(obuf + (ln.g + 8) * (D + 4) + c) = make_float2(acc.o[n][2], acc.o[n][3]);
    }
}

// Combines the WK stashed partials of row rr of query tile wm (log-sum-exp
// rule) at columns c..c+3: m = max of the m's, l and o the rescaled sums.
template <int D, int WK>
__device__ __forceinline__ void combine(const float* obuf, const float* mbuf, const float* lbuf, int wm, int rr,
                                        int c, float& m, float& l, float4& o) {
    m = NEG_INF;
#pragma unroll
    for (int k = 0; k < WK; ++k) m = fmaxf(m, mbuf[(wm * WK + k) * 16 + rr]);
    l = 0.f;
    o = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll
    for (int k = 0; k < WK; ++k) {
        const int w = wm * WK + k;
        const float mw = mbuf[w * 16 + rr];
        const float f = mw == NEG_INF ? 0.f : exp2f(mw - m);
        const float4 v = *reinterpret_cast<const float4*>(obuf + (w * 16 + rr) * (D + 4) + c);
        l += f * lbuf[w * 16 + rr];
        o.x += f * v.x;
        o.y += f * v.y;
        o.z += f * v.z;
        o.w += f * v.w;
    }
}

// ---- the kernels ----

#define SMEM_BYTES (2 * KT * (MAX_D + PAD) * 2)  // K and V tiles; the epilogue reuses them

template <int D, int WK>
__device__ __forceinline__ void split_body(unsigned char* smem, float* mbuf, float* lbuf,
                                           const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                           const __half* __restrict__ v_cache, const int* __restrict__ visible,
                                           float* __restrict__ part_o, float* __restrict__ part_ml, int n_q,
                                           int heads, int kv_heads, int capacity, int splits) {
    constexpr int MPG = ATT_WARPS / WK;  // 16-row tiles processed at once
    constexpr int SK = KT / WK;          // keys of each tile per warp
    __half* ks = reinterpret_cast<__half*>(smem);
    __half* vs = ks + KT * (D + PAD);
    float* obuf = reinterpret_cast<float*>(smem);  // [ATT_WARPS][16][D + 4], after the key loop

    const Lane ln;
    const int warp = threadIdx.x >> 5, wm = warp / WK, wk = warp % WK;
    const int s = blockIdx.x, kvh = blockIdx.y;
    const int group = heads / kv_heads, rows = n_q * group;
    const size_t width = (size_t)(heads + 2 * kv_heads) * D;
    const float qk_scale = rsqrtf((float)D) * LOG2E;

    // This block's keys: rows b..e-1 of kg / vg, row stride `stride`.
    int b, e;
    const __half *kg, *vg;
    size_t stride;
    if (s < splits) {
        const int nv = min(max(*visible, 0), capacity);
        b = (int)((long long)s * nv / splits);
        e = (int)((long long)(s + 1) * nv / splits);
        kg = k_cache + (size_t)kvh * capacity * D;
        vg = v_cache + (size_t)kvh * capacity * D;
        stride = D;
    } else {
        b = 0;
        e = n_q;
        kg = qkv + (size_t)(heads + kvh) * D;
        vg = qkv + (size_t)(heads + kv_heads + kvh) * D;
        stride = width;
    }

    for (int t0 = 0; t0 * 16 < rows; t0 += MPG) {
        const int f0 = (t0 + wm) * 16;  // this warp's first flattened row
        const int fa = f0 + ln.g, fb = f0 + ln.g + 8;
        // Flattened row f = r * n_q + i: query row i, query head g * group + r.
        const __half* qra =
            fa < rows ? qkv + (fa % n_q) * width + (size_t)(kvh * group + fa / n_q) * D : nullptr;
        const __half* qrb =
            fb < rows ? qkv + (fb % n_q) * width + (size_t)(kvh * group + fb / n_q) * D : nullptr;
        unsigned qa[D / 16][4];
        load_q<D>(qa, qra, qrb);
        WarpAcc<D> acc;
        acc.init();

        for (int kt0 = b; kt0 < e; kt0 += KT) {
            load_tile<D>(ks, vs, kg + (size_t)kt0 * stride, vg + (size_t)kt0 * stride, stride, e - kt0);
            cp_async_wait_all();
            __syncthreads();
            const int lim = e - kt0 - 1 - wk * SK;  // last valid key of the warp's slice
            if (f0 < rows && lim >= 0)
                attend_slice<D, SK>(acc, qa, ks + wk * SK * (D + PAD), vs + wk * SK * (D + PAD),
                                    fa < rows ? lim : -1, fb < rows ? lim : -1, qk_scale);
            __syncthreads();
        }

        // An empty range leaves m = -inf, l = 0, o = 0: the neutral partial.
        stash<D>(acc, obuf + warp * 16 * (D + 4), mbuf + warp * 16, lbuf + warp * 16);
        __syncthreads();
        for (int x = threadIdx.x; x < MPG * 16 * (D / 4); x += ATT_THREADS) {
            const int r = x / (D / 4), c = (x % (D / 4)) * 4;
            const int f = t0 * 16 + r;
            if (f >= rows) continue;
            float m, l;
            float4 o;
            combine<D, WK>(obuf, mbuf, lbuf, r / 16, r % 16, c, m, l, o);
            const int h = kvh * group + f / n_q, i = f % n_q;
            const size_t p = ((size_t)s * heads + h) * n_q + i;
            *reinterpret_cast<float4*>(part_o + p * D + c) = o;
            if (c == 0) *reinterpret_cast<float2*>(part_ml + p * 2) = make_float2(m, l);
        }
        __syncthreads();  // the next tile group reuses the shared memory
    }
}

// grid (splits + 1, kv_heads), block 128; n_q <= 16, head_dim in {16, 32, 64, 128}.
// k_cache / v_cache: the layer's base, [kv_head][capacity][head_dim].
extern "C" __global__ void __launch_bounds__(ATT_THREADS)
expert_attention_split_f16(const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                           const __half* __restrict__ v_cache, const int* __restrict__ visible,
                           float* __restrict__ part_o, float* __restrict__ part_ml, int n_q, int heads,
                           int kv_heads, int head_dim, int capacity, int splits) {
    __shared__ __align__(16) unsigned char smem[SMEM_BYTES];
    __shared__ float mbuf[ATT_WARPS * 16], lbuf[ATT_WARPS * 16];
    // One 16-row tile: 4 warps split the keys; two tiles: 2 warps each.
    const int tiles = (n_q * (heads / kv_heads) + 15) / 16;
    const int wk = tiles == 1 ? 4 : tiles == 2 ? 2 : 1;
#define SPLIT_CASE(D)                                                                                     \
    if (head_dim == D) {                                                                                  \
        if (wk == 4)                                                                                      \
            split_body<D, 4>(smem, mbuf, lbuf, qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads, \
                             kv_heads, capacity, splits);                                                 \
        else if (wk == 2)                                                                                 \
            split_body<D, 2>(smem, mbuf, lbuf, qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads, \
                             kv_heads, capacity, splits);                                                 \
        else                                                                                              \
            split_body<D, 1>(smem, mbuf, lbuf, qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads, \
                             kv_heads, capacity, splits);                                                 \
        return;                                                                                           \
    }
    SPLIT_CASE(16)
    SPLIT_CASE(32)
    SPLIT_CASE(64)
    SPLIT_CASE(128)
#undef SPLIT_CASE
}

// grid ceil(n_q * heads * head_dim / 4 / 128), block 128: thread -> 4 values of one (head, query) row.
extern "C" __global__ void __launch_bounds__(ATT_THREADS)
expert_attention_merge_f16(const float* __restrict__ part_o, const float* __restrict__ part_ml,
                           __half* __restrict__ out, int n_q, int heads, int head_dim, int splits) {
    const int c4 = head_dim / 4;
    const int x = blockIdx.x * ATT_THREADS + threadIdx.x;
    if (x >= heads * n_q * c4) return;
    const int row = x / c4, c = (x % c4) * 4;  // row = h * n_q + i, as in the partials
    const int h = row / n_q, i = row % n_q;
    const size_t per_split = (size_t)heads * n_q;

    float m = NEG_INF;
    for (int s = 0; s <= splits; ++s) m = fmaxf(m, part_ml[(s * per_split + row) * 2]);
    float l = 0.f;
    float4 o = make_float4(0.f, 0.f, 0.f, 0.f);
    for (int s = 0; s <= splits; ++s) {
        const size_t p = s * per_split + row;
        const float2 ml = *reinterpret_cast<const float2*>(part_ml + p * 2);
        const float f = ml.x == NEG_INF ? 0.f : exp2f(ml.x - m);  // empty splits weigh 0
        const float4 v = *reinterpret_cast<const float4*>(part_o + p * head_dim + c);
        l += f * ml.y;
        o.x += f * v.x;
        o.y += f * v.y;
        o.z += f * v.z;
        o.w += f * v.w;
    }
    const float inv = 1.f / l;  // l >= 1: the split holding the row's max adds exp2(0)
    const __half2 lo = __floats2half2_rn(o.x * inv, o.y * inv), hi = __floats2half2_rn(o.z * inv, o.w * inv);
    uint2 packed;
    packed.x = *reinterpret_cast<const unsigned*>(&lo);
    packed.y = *reinterpret_cast<const unsigned*>(&hi);
    *reinterpret_cast<uint2*>(out + (size_t)i * heads * head_dim + (size_t)h * head_dim + c) = packed;
}
