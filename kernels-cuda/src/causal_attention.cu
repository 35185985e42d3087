// Causal attention over the KV cache (prefill and append): n query rows of
// the fused QKV (already rotated) at positions start..start+n-1; query row r,
// head h attends over cache positions 0..=start+r of kv head h / (heads /
// kv_heads). The cache already holds these rows' keys and values
// (rope_kv_append ran first). Scale 1/sqrt(head_dim), fp32 online softmax.
//
// Design (flash-attention 2 on mma.sync, sm_80+): block = (tile of query
// rows, query head), 4 warps. Each warp owns 16 query rows (one m16 tile;
// its Q fragments stay in registers). The block streams the keys of its kv
// head in tiles of KT = 64 positions: cp.async 16-byte copies into padded
// shared memory (K and V), then every warp computes S = Q K^T (ldmatrix +
// m16n8k16, fp32 accumulation), masks, updates its running max / sum, and
// accumulates O += P V with P rounded to fp16 (V via ldmatrix.trans).
// The 4 warps are laid out WM x WK: WM query tiles of 16 rows each take a
// 1/WK slice of every key tile. Large n uses WK = 1 (64 rows a block, each
// key tile read once for 64 queries); small n (appends: 4 rows) uses WK = 4
// so that the 4 warps split the keys instead of idling; the WK partial
// results of a row are merged in shared memory at the end (log-sum-exp).
//
// Positions past the causal range are never read: rows beyond the block's
// last key are zero-filled (a poisoned cache past the committed length
// cannot leak NaN through 0 * NaN) and masked to -inf.
#include <cuda_fp16.h>

#define ATT_THREADS 128
#define ATT_WARPS 4
#define KT 64       // key positions per shared tile
#define PAD 8       // fp16 padding per shared row: ldmatrix rows hit distinct banks
#define MAX_D 128
#define LOG2E 1.4426950408889634f
#define NEG_INF __int_as_float(0xff800000u)

// ---- sm_80 building blocks (shared with expert_attention.cu) ----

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

// ---- the kernel ----

#define SMEM_BYTES (2 * KT * (MAX_D + PAD) * 2)  // K and V tiles; the epilogue reuses them

template <int D, int WK>
__device__ __forceinline__ void causal_body(unsigned char* smem, float* mbuf, float* lbuf,
                                            const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                            const __half* __restrict__ v_cache, __half* __restrict__ out, int n,
                                            int heads, int kv_heads, int capacity, int start) {
    constexpr int MPG = ATT_WARPS / WK;  // query tiles per block
    constexpr int BM = 16 * MPG;         // query rows per block
    constexpr int SK = KT / WK;          // keys of each tile per warp
    __half* ks = reinterpret_cast<__half*>(smem);
    __half* vs = ks + KT * (D + PAD);
    float* obuf = reinterpret_cast<float*>(smem);  // [ATT_WARPS][16][D + 4], after the key loop

    const Lane ln;
    const int warp = threadIdx.x >> 5, wm = warp / WK, wk = warp % WK;
    const int h = blockIdx.y, kvh = h / (heads / kv_heads);
    const size_t width = (size_t)(heads + 2 * kv_heads) * D;
    const int row0 = blockIdx.x * BM;
    const int wrow0 = row0 + wm * 16;  // this warp's first query row
    const int ra = wrow0 + ln.g, rb = wrow0 + ln.g + 8;
    const int kend = start + min(row0 + BM, n);             // the block's keys: 0..kend-1
    const int warp_last = start + min(wrow0 + 15, n - 1);  // the warp's last position
    const bool warp_live = wrow0 < n;
    const float qk_scale = rsqrtf((float)D) * LOG2E;

    unsigned qa[D / 16][4];
    load_q<D>(qa, ra < n ? qkv + ra * width + (size_t)h * D : nullptr,
              rb < n ? qkv + rb * width + (size_t)h * D : nullptr);
    WarpAcc<D> acc;
    acc.init();

    const __half* kg = k_cache + (size_t)kvh * capacity * D;
    const __half* vg = v_cache + (size_t)kvh * capacity * D;
    for (int kt0 = 0; kt0 < kend; kt0 += KT) {
        load_tile<D>(ks, vs, kg + (size_t)kt0 * D, vg + (size_t)kt0 * D, D, kend - kt0);
        cp_async_wait_all();
        __syncthreads();
        const int j0 = kt0 + wk * SK;  // position of the warp's first key in this tile
        if (warp_live && j0 <= warp_last) {
            // Row r sees positions <= start + r; rows past n see nothing.
            const int lim0 = ra < n ? start + ra - j0 : -1;
            const int lim1 = rb < n ? start + rb - j0 : -1;
            attend_slice<D, SK>(acc, qa, ks + wk * SK * (D + PAD), vs + wk * SK * (D + PAD), lim0, lim1, qk_scale);
        }
        __syncthreads();
    }

    stash<D>(acc, obuf + warp * 16 * (D + 4), mbuf + warp * 16, lbuf + warp * 16);
    __syncthreads();
    for (int e = threadIdx.x; e < BM * (D / 4); e += ATT_THREADS) {
        const int r = e / (D / 4), c = (e % (D / 4)) * 4;
        const int row = row0 + r;
        if (row >= n) continue;
        float m, l;
        float4 o;
        combine<D, WK>(obuf, mbuf, lbuf, r / 16, r % 16, c, m, l, o);
        const float inv = 1.f / l;  // l >= 1: every row sees its own position
        const __half2 lo = __floats2half2_rn(o.x * inv, o.y * inv), hi = __floats2half2_rn(o.z * inv, o.w * inv);
        uint2 packed;
        packed.x = *reinterpret_cast<const unsigned*>(&lo);
        packed.y = *reinterpret_cast<const unsigned*>(&hi);
        *reinterpret_cast<uint2*>(out + (size_t)row * heads * D + (size_t)h * D + c) = packed;
    }
}

// grid (ceil(n / (64 / wk)), heads), block 128; wk in {1, 2, 4} (warps per
// query tile sharing its keys); head_dim in {16, 32, 64, 128}.
// k_cache / v_cache: the layer's base, [kv_head][capacity][head_dim].
extern "C" __global__ void __launch_bounds__(ATT_THREADS)
causal_attention_f16(const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                     const __half* __restrict__ v_cache, __half* __restrict__ out, int n, int heads, int kv_heads,
                     int head_dim, int capacity, int start, int wk) {
    __shared__ __align__(16) unsigned char smem[SMEM_BYTES];
    __shared__ float mbuf[ATT_WARPS * 16], lbuf[ATT_WARPS * 16];
#define CAUSAL_CASE(D)                                                                                             \
    if (head_dim == D) {                                                                                           \
        if (wk == 4)                                                                                               \
            causal_body<D, 4>(smem, mbuf, lbuf, qkv, k_cache, v_cache, out, n, heads, kv_heads, capacity, start); \
        else if (wk == 2)                                                                                          \
            causal_body<D, 2>(smem, mbuf, lbuf, qkv, k_cache, v_cache, out, n, heads, kv_heads, capacity, start); \
        else                                                                                                       \
            causal_body<D, 1>(smem, mbuf, lbuf, qkv, k_cache, v_cache, out, n, heads, kv_heads, capacity, start); \
        return;                                                                                                    \
    }
    CAUSAL_CASE(16)
    CAUSAL_CASE(32)
    CAUSAL_CASE(64)
    CAUSAL_CASE(128)
#undef CAUSAL_CASE
}
