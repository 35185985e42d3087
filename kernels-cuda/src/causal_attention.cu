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
// The shared tile machinery (attention_tiles.cuh) is placed before this text by compile.rs.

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
    ordered_kernel_entry();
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
