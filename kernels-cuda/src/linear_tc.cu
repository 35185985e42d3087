// Tensor-core projections for many tokens (prefill): out = x . w^T.
//
//   linear_tc_f16: out[t][o] = act(sum_k x[t][k] * w[o][k] + bias[o]) (+ out[t][o])
//   swiglu_tc_f16: out[t][j] = silu(x_t . w[j]) * (x_t . w[d_ff + j])
//
// Same storage and arguments as the skinny kernels (linear_skinny.cu): x
// [n, in_f], w [out_f, in_f], out [n, out_f], row-major fp16, fp32
// accumulation, bias may be null, `epi` the epilogue of epilogue.cuh (the
// activation after the bias; EPI_ACCUMULATE adds the result to `out`).
//
// A "TN" GEMM: both operands are K-contiguous, which is exactly what
// mma.sync m16n8k16 .row.col wants (A = x rows, B = weight rows), so both
// are fed by ldmatrix without transposition.
//
// Block tile BM x BN x BK (BM, BN = 128 x 128, 64 x 128, or 64 x 64 for few
// tokens and outputs), 256 threads = 8 warps as 2 (M) x 4 (N); warp tile
// (BM/2) x (BN/4) = BM/32 m16 tiles x BN/32 n8 tiles. K is walked in BK-wide
// tiles through a cp.async ring of up to 6 stages in dynamic shared memory,
// at most 96 KB (the launcher must allow 96 KB with
// CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES). Two versions, side by
// side: v1 (linear_tc_f16, swiglu_tc_f16) has BK = 32 and 6 stages; v2
// (linear_tc2_f16, swiglu_tc2_f16) has BK = 64 for the 64-row tiles, half
// the barriers and twice the mma per barrier, with 96 KB / stage bytes
// stages (4 for 64 x 128, 6 for 64 x 64); its 128 x 128 tiles stay at
// BK = 32 (BK = 64 would spill at 128 registers). Rows of a tile are BK * 2 bytes = BK / 8
// 16-byte chunks; chunk c of row r is stored at chunk c ^ ((r >> 1) & 3)
// (BK = 32) or c ^ (r & 7) (BK = 64), which makes both the cp.async writes
// and the ldmatrix reads (8 rows of one chunk column) bank-conflict free.
//
// swiglu: a block's BN weight rows are BN/2 gate rows and the up rows of the
// same j: warp column wn holds gate j0 + (BN/8) wn .. + BN/8 in its first
// half of n8 tiles and the up rows of the same j in the second half, so gate
// and up meet in one thread's registers and the epilogue combines them.
//
// Tails: rows past n / out_f and k past in_f are zero-filled (cp.async with
// src-size 0), and the epilogue stores only in-range outputs. When in_f % 8
// != 0 (rows not 16-byte aligned) or a base pointer is misaligned, tiles are
// filled with guarded element loads instead (slower, same pipeline).
//
// Configuration comes from the launch, so any launch is correct: BM = 64 iff
// gridDim.x * 64 >= n, BN = 64 iff gridDim.y * 64 >= out_f (32 j for
// swiglu); blocks stride over M tiles (gridDim.x) and N tiles (gridDim.y).
// M tiles are on x so that consecutive blocks share one weight tile: each
// weight tile is read from DRAM once and then hit in L2. 128 x 128 is taken
// only for the aligned path on a grid sized for it; otherwise 64-row tiles.
#include <cuda_fp16.h>

#define TC_THREADS 256
#define TC_SMEM_MAX (96 * 1024)

// Ring depth for a BM x BN x BK tile: as many stages as fit 96 KB, at most 6.
template <int BM, int BN, int BK>
struct TcRing {
    static constexpr int STAGE_BYTES = (BM + BN) * BK * 2;
    static constexpr int STAGES = TC_SMEM_MAX / STAGE_BYTES < 6 ? TC_SMEM_MAX / STAGE_BYTES : 6;
};

__device__ __forceinline__ unsigned smem_addr(const void* p) {
    return static_cast<unsigned>(__cvta_generic_to_shared(p));
}

// 16-byte async copy; src_bytes = 0 writes zeros and reads nothing.
__device__ __forceinline__ void cp_async16(unsigned dst, const void* src, int src_bytes) {
    asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(dst), "l"(src), "r"(src_bytes));
}
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::); }
template <int N>
__device__ __forceinline__ void cp_async_wait() {
    asm volatile("cp.async.wait_group %0;\n" ::"n"(N));
}

__device__ __forceinline__ void ldmatrix_x4(unsigned addr, unsigned& r0, unsigned& r1, unsigned& r2,
                                            unsigned& r3) {
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
                 : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
                 : "r"(addr));
}

__device__ __forceinline__ void mma_16816(float (&c)[4], const unsigned (&a)[4], unsigned b0, unsigned b1) {
    asm volatile(
        "mma.sync.aligned.m16n8k16.row.col.f32.f16.f16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, {%0,%1,%2,%3};\n"
        : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
        : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// Byte offset of 16-byte chunk c (0 .. BK/8 - 1) of row r in a [rows][BK] fp16 tile.
template <int BK>
__device__ __forceinline__ unsigned tile_off(int r, int c) {
    const int swz = BK == 32 ? ((r >> 1) & 3) : (r & 7);
    return (unsigned)(r * BK * 2 + ((c ^ swz) << 4));
}


// One 16-byte chunk (8 halves at k .. k+7) of `row` into shared memory.
// ok: the row exists. VEC: K % 8 == 0 and rows are 16-byte aligned, so the
// chunk is either wholly inside the row or wholly past its end.
template <bool VEC>
__device__ __forceinline__ void load_chunk(unsigned dst, const __half* base, const __half* row, bool ok, int k,
                                           int K) {
    if constexpr (VEC) {
        const bool in = ok && k < K;
        cp_async16(dst, in ? (const void*)(row + k) : (const void*)base, in ? 16 : 0);
    } else {
        const unsigned short* s = reinterpret_cast<const unsigned short*>(row);
        unsigned short h[8];
#pragma unroll
        for (int i = 0; i < 8; ++i) h[i] = (ok && k + i < K) ? s[k + i] : (unsigned short)0;
        asm volatile("st.shared.v4.b32 [%0], {%1,%2,%3,%4};\n" ::"r"(dst), "r"(h[0] | ((unsigned)h[1] << 16)),
                     "r"(h[2] | ((unsigned)h[3] << 16)), "r"(h[4] | ((unsigned)h[5] << 16)),
                     "r"(h[6] | ((unsigned)h[7] << 16)));
    }
}

// Global weight row held in row r (0..BN-1) of the block's B tile.
template <int BN, bool SWIGLU>
__device__ __forceinline__ int b_row(int n0, int r, int nout, bool& ok) {
    if constexpr (SWIGLU) {
        // n0 is j0 here. Warp column wn owns rows WN wn .. WN wn + WN - 1:
        // s < WN/2 is gate j0 + (WN/2) wn + s, the rest the up rows of the same j.
        constexpr int WN = BN / 4, HALF = WN / 2;
        const int s = (unsigned)r % WN, j = n0 + HALF * (int)((unsigned)r / WN) + (int)((unsigned)s % HALF);
        ok = j < nout;
        return s < HALF ? j : nout + j;
    } else {
        const int o = n0 + r;
        ok = o < nout;
        return o;
    }
}

template <int BM, int BN, int BK, bool VEC, bool SWIGLU>
__device__ __forceinline__ void tc_tile(const __half* __restrict__ x, const __half* __restrict__ w,
                                        const __half* __restrict__ bias, __half* __restrict__ out, int n, int K,
                                        int nout, int epi, int m0, int n0, unsigned char* smem) {
    constexpr int MT = BM / 32;          // m16 tiles per warp
    constexpr int WN = BN / 4, NT = WN / 8;  // warp width, n8 tiles per warp
    constexpr int STAGES = TcRing<BM, BN, BK>::STAGES;
    constexpr int CPR = BK / 8;  // 16-byte chunks per tile row
    constexpr int A_BYTES = BM * BK * 2, B_BYTES = BN * BK * 2;
    const int tid = threadIdx.x, lane = tid & 31, warp = tid >> 5;
    const int wm = warp >> 2, wn = warp & 3;
    const unsigned sA = smem_addr(smem), sB = sA + STAGES * A_BYTES;
    const int KT = (K + BK - 1) / BK;

    // Fixed per thread: which rows/chunks it copies (A: BM*CPR chunks, B: BN*CPR chunks, 256 threads).
    auto load_stage = [&](int stage, int kt) {
        const int k0 = kt * BK;
#pragma unroll
        for (int i = 0; i < (BM * CPR) / TC_THREADS; ++i) {
            const int idx = tid + i * TC_THREADS, r = idx / CPR, c = idx % CPR;
            const int m = m0 + r;
            const bool ok = m < n;
            load_chunk<VEC>(sA + stage * A_BYTES + tile_off<BK>(r, c), x, x + (size_t)(ok ? m : 0) * K, ok,
                            k0 + 8 * c, K);
        }
#pragma unroll
        for (int i = 0; i < (BN * CPR) / TC_THREADS; ++i) {
            const int idx = tid + i * TC_THREADS, r = idx / CPR, c = idx % CPR;
            bool ok;
            const int row = b_row<BN, SWIGLU>(n0, r, nout, ok);
            load_chunk<VEC>(sB + stage * B_BYTES + tile_off<BK>(r, c), w, w + (size_t)(ok ? row : 0) * K, ok,
                            k0 + 8 * c, K);
        }
    };

    float acc[MT][NT][4];
#pragma unroll
    for (int i = 0; i < MT; ++i)
#pragma unroll
        for (int j = 0; j < NT; ++j) acc[i][j][0] = acc[i][j][1] = acc[i][j][2] = acc[i][j][3] = 0.f;

#pragma unroll
    for (int s = 0; s < STAGES - 1; ++s) {
        if (s < KT) load_stage(s, s);
        cp_async_commit();
    }
    for (int kt = 0; kt < KT; ++kt) {
        // Tile kt has landed (at most STAGES-2 younger groups pending), and the
        // barrier also means every warp is done with tile kt-1, whose stage
        // the prefetch below overwrites.
        cp_async_wait<STAGES - 2>();
        __syncthreads();
        const int pf = kt + STAGES - 1;
        if (pf < KT) load_stage(pf % STAGES, pf);
        cp_async_commit();

        const int st = kt % STAGES;
        const unsigned a_base = sA + st * A_BYTES, b_base = sB + st * B_BYTES;
#pragma unroll
        for (int kk = 0; kk < BK / 16; ++kk) {  // k16 steps per tile
            unsigned a[MT][4], b[NT][2];
#pragma unroll
            for (int mi = 0; mi < MT; ++mi) {
                // x4: rows 0-7 / 8-15 at k 0-7, then rows 0-7 / 8-15 at k 8-15 = a0..a3.
                const int r = wm * (BM / 2) + mi * 16 + (lane & 15);
                ldmatrix_x4(a_base + tile_off<BK>(r, 2 * kk + (lane >> 4)), a[mi][0], a[mi][1], a[mi][2],
                            a[mi][3]);
            }
#pragma unroll
            for (int nj = 0; nj < NT / 2; ++nj) {
                // x4: n 0-7 at k 0-7, n 0-7 at k 8-15, n 8-15 at k 0-7, n 8-15 at k 8-15.
                const int r = wn * WN + nj * 16 + (lane & 7) + ((lane >> 4) << 3);
                ldmatrix_x4(b_base + tile_off<BK>(r, 2 * kk + ((lane >> 3) & 1)), b[2 * nj][0], b[2 * nj][1],
                            b[2 * nj + 1][0], b[2 * nj + 1][1]);
            }
#pragma unroll
            for (int mi = 0; mi < MT; ++mi)
#pragma unroll
                for (int ni = 0; ni < NT; ++ni) mma_16816(acc[mi][ni], a[mi], b[ni][0], b[ni][1]);
        }
    }
    // Nothing is pending but empty groups; the barrier lets the next tile's
    // prologue overwrite the ring.
    cp_async_wait<0>();
    __syncthreads();

    // C fragment: acc[mi][ni][0..1] = row g, cols 2q, 2q+1; [2..3] = row g + 8.
    const int g = lane >> 2, q = lane & 3;
    // half2 stores need 4-byte alignment: an even row length and base.
    const bool pair_ok = (nout & 1) == 0 && (reinterpret_cast<size_t>(out) & 3) == 0;
#pragma unroll
    for (int mi = 0; mi < MT; ++mi) {
#pragma unroll
        for (int h = 0; h < 2; ++h) {
            const int m = m0 + wm * (BM / 2) + mi * 16 + g + 8 * h;
            if (m >= n) continue;
            __half* orow = out + (size_t)m * nout;
#pragma unroll
            for (int ni = 0; ni < (SWIGLU ? NT / 2 : NT); ++ni) {
                float v0, v1;
                int o;
                if constexpr (SWIGLU) {
                    o = n0 + wn * (WN / 2) + ni * 8 + 2 * q;
                    const float g0 = acc[mi][ni][2 * h], g1 = acc[mi][ni][2 * h + 1];
                    v0 = g0 / (1.f + __expf(-g0)) * acc[mi][ni + NT / 2][2 * h];
                    v1 = g1 / (1.f + __expf(-g1)) * acc[mi][ni + NT / 2][2 * h + 1];
                } else {
                    o = n0 + wn * WN + ni * 8 + 2 * q;
                    v0 = acc[mi][ni][2 * h];
                    v1 = acc[mi][ni][2 * h + 1];
                    if (bias != nullptr) {
                        if (o < nout) v0 += __half2float(bias[o]);
                        if (o + 1 < nout) v1 += __half2float(bias[o + 1]);
                    }
                    v0 = act_apply(v0, epi & EPI_ACT_MASK);
                    v1 = act_apply(v1, epi & EPI_ACT_MASK);
                    if (epi & EPI_ACCUMULATE) {
                        if (o < nout) v0 += __half2float(orow[o]);
                        if (o + 1 < nout) v1 += __half2float(orow[o + 1]);
                    }
                }
                if (pair_ok && o + 1 < nout) {
                    *reinterpret_cast<__half2*>(orow + o) = __floats2half2_rn(v0, v1);
                } else {
                    if (o < nout) orow[o] = __float2half_rn(v0);
                    if (o + 1 < nout) orow[o + 1] = __float2half_rn(v1);
                }
            }
        }
    }
}

// Every tile of the output for one configuration. Not inlined: each
// variant then gets its own register allocation.
template <int BM, int BN, int BK, bool VEC, bool SWIGLU>
__device__ __noinline__ void tc_run(const __half* x, const __half* w, const __half* bias, __half* out, int n, int K,
                                    int nout, int epi) {
    extern __shared__ __align__(16) unsigned char tc_smem[];
    const int mtiles = (n + BM - 1) / BM;
    const int per_n = SWIGLU ? BN / 2 : BN;  // outputs per N tile
    const int ntiles = (nout + per_n - 1) / per_n;
    for (int nt = blockIdx.y; nt < ntiles; nt += gridDim.y)
        for (int mt = blockIdx.x; mt < mtiles; mt += gridDim.x)
            tc_tile<BM, BN, BK, VEC, SWIGLU>(x, w, bias, out, n, K, nout, epi, mt * BM, nt * per_n, tc_smem);
}

template <int BK, bool SWIGLU>
__device__ __forceinline__ void tc_dispatch(const __half* x, const __half* w, const __half* bias, __half* out, int n,
                                            int K, int nout, int epi) {
    if (blockDim.x != TC_THREADS || n <= 0 || nout <= 0) return;
    const bool vec = (K & 7) == 0 && ((reinterpret_cast<size_t>(x) | reinterpret_cast<size_t>(w)) & 15) == 0;
    // Tile shape from the grid: BM = 64 iff there is a block column per 64
    // tokens, BN = 64 iff there is a block row per 64 outputs (32 j).
    const bool bm64 = (long long)gridDim.x * 64 >= n;
    const bool bn64 = (long long)gridDim.y * (SWIGLU ? 32 : 64) >= nout;
    // Too little shared memory for the ring: leave the output untouched (the
    // launcher passes TC_SMEM_BYTES, 96 KB).
    unsigned dyn_smem;
    asm("mov.u32 %0, %%dynamic_smem_size;\n" : "=r"(dyn_smem));
    if (dyn_smem < (unsigned)TC_SMEM_MAX) return;
    // 128 x 128 only for the vector path with a grid sized for it; any other
    // combination takes 64-row tiles (the block stride covers any grid). The
    // general (unaligned) path needs registers for its element loads.
    if (!vec) {
        if (bn64) tc_run<64, 64, BK, false, SWIGLU>(x, w, bias, out, n, K, nout, epi);
        else tc_run<64, 128, BK, false, SWIGLU>(x, w, bias, out, n, K, nout, epi);
    } else if (bn64) {
        tc_run<64, 64, BK, true, SWIGLU>(x, w, bias, out, n, K, nout, epi);
    } else if (bm64) {
        tc_run<64, 128, BK, true, SWIGLU>(x, w, bias, out, n, K, nout, epi);
    } else {
        // 128 x 128 x 64 would spill (128 registers); v2 keeps BK = 32 here.
        tc_run<128, 128, 32, true, SWIGLU>(x, w, bias, out, n, K, nout, epi);
    }
}

// v1: BK = 32.
extern "C" __global__ void __launch_bounds__(TC_THREADS, 2)
linear_tc_f16(const __half* __restrict__ x, const __half* __restrict__ w, const __half* __restrict__ bias,
              __half* __restrict__ out, int n, int in_f, int out_f, int epi) {
    ordered_kernel_entry();
    tc_dispatch<32, false>(x, w, bias, out, n, in_f, out_f, epi);
}

extern "C" __global__ void __launch_bounds__(TC_THREADS, 2)
swiglu_tc_f16(const __half* __restrict__ x, const __half* __restrict__ w_gate_up, __half* __restrict__ out, int n,
              int in_f, int d_ff) {
    ordered_kernel_entry();
    tc_dispatch<32, true>(x, w_gate_up, nullptr, out, n, in_f, d_ff, 0);
}

// v2: BK = 64.
extern "C" __global__ void __launch_bounds__(TC_THREADS, 2)
linear_tc2_f16(const __half* __restrict__ x, const __half* __restrict__ w, const __half* __restrict__ bias,
               __half* __restrict__ out, int n, int in_f, int out_f, int epi) {
    ordered_kernel_entry();
    tc_dispatch<64, false>(x, w, bias, out, n, in_f, out_f, epi);
}

extern "C" __global__ void __launch_bounds__(TC_THREADS, 2)
swiglu_tc2_f16(const __half* __restrict__ x, const __half* __restrict__ w_gate_up, __half* __restrict__ out, int n,
               int in_f, int d_ff) {
    ordered_kernel_entry();
    tc_dispatch<64, true>(x, w_gate_up, nullptr, out, n, in_f, d_ff, 0);
}
