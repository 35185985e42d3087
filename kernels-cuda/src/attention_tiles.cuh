// Building blocks of the two attention kernels (causal_attention.cu and
// expert_attention.cu): mma.sync / ldmatrix / cp.async helpers for sm_80+
// and the shared tile constants. NVRTC compiles each source alone and the
// sources are embedded, so compile.rs places this text in front of both.
#include <cuda_fp16.h>

#define ATT_THREADS 128
#define ATT_WARPS 4
#define KT 64       // key positions per shared tile
#define PAD 8       // fp16 padding per shared row: ldmatrix rows hit distinct banks
#define MAX_D 128
#define LOG2E 1.4426950408889634f
#define NEG_INF __int_as_float(0xff800000u)

// ---- sm_80 building blocks ----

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

// Two halves at p, through L2 only when L2 (data other blocks of this
// launch wrote: never a stale L1 line).
template <bool L2>
__device__ __forceinline__ unsigned ld_half2(const __half* p) {
    const unsigned* u = reinterpret_cast<const unsigned*>(p);
    return L2 ? __ldcg(u) : *u;
}

// A-fragments of 16 query rows (row g at qa, row g + 8 at qb; null: zeros).
template <int D, bool L2 = false>
__device__ __forceinline__ void load_q(unsigned (&qa)[D / 16][4], const __half* ra, const __half* rb) {
    const Lane ln;
#pragma unroll
    for (int k = 0; k < D / 16; ++k) {
        const int c = k * 16 + 2 * ln.q;
        qa[k][0] = ra ? ld_half2<L2>(ra + c) : 0u;
        qa[k][1] = rb ? ld_half2<L2>(rb + c) : 0u;
        qa[k][2] = ra ? ld_half2<L2>(ra + c + 8) : 0u;
        qa[k][3] = rb ? ld_half2<L2>(rb + c + 8) : 0u;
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
// shared tile (ROWS rows of D + PAD), zero-filling rows valid..ROWS-1, on a
// block of THREADS threads.
template <int D, int THREADS = ATT_THREADS, int ROWS = KT>
__device__ __forceinline__ void load_tile(__half* ks, __half* vs, const __half* kg, const __half* vg,
                                          size_t stride, int valid) {
    constexpr int CH = D / 8;  // 16-byte chunks per row
#pragma unroll
    for (int c = threadIdx.x; c < ROWS * CH; c += THREADS) {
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

