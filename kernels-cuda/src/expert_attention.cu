// The action expert's attention, flash-decoding style: n_q <= 16 query rows
// of the fused QKV attend with no mask over the keys
//   [K cache positions 0..n_visible-1 of their kv head ; the n_q rows' own keys]
// (values likewise), scale 1/sqrt(head_dim). n_visible is read on the device
// from *visible, so one captured graph serves every cache length: the grid
// is fixed and each block derives its key range from n_visible.
//
// expert_attention_f16: grid (splits + 1, kv_heads), block 128.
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
// The last of the splits + 1 blocks of kv head g to finish (a per-head
//   counter in `done`, reset by that block for the next launch) then merges:
//   it combines the splits + 1 partials of each of the head group's rows by
//   the log-sum-exp rule (empty splits weigh 0; the own-keys split is never
//   empty) and writes out[i][h * D + d] in fp16. So the whole op is one
//   launch, and no merge kernel waits on the slowest split.
// min_split > 0 (FASTSLOW_ATTN_MIN_SPLIT): only used = clamp(ceil(nv /
//   min_split), 1, splits) of the cache splits take keys, [s nv / used,
//   (s + 1) nv / used) each; blocks s in [used, splits) write nothing and
//   only count themselves in `done`, and the merge reads the used splits and
//   the own keys. At short histories that halves the partials written and
//   merged (LLaMA-7B, 40 frames: 4 of 9 splits of about 50 keys, not 9 of
//   22). min_split = 0: every split takes keys, as before.
// early_cache_reads (early != 0): a cache split reads *visible and copies its first key
//   and value tile before waiting for the kernel before it (launch_order.cuh),
//   so that the DRAM fetch overlaps the QKV projection's tail. Neither is
//   written by any kernel of the expert's launch sequence: the cache rows
//   below *visible and *visible itself are committed before the sequence
//   starts (a writer on this stream is at least two kernels back, which a
//   dependent launch cannot overtake; the host checks that the kernel just
//   before is one that writes no cache), and rows an append writes on another
//   stream are never below the committed length. The own keys, the queries,
//   the partials and the counters are touched only after the wait.
// The shared tile machinery (attention_tiles.cuh) and half8.cuh are placed before this text by compile.rs.

// ---- the kernels ----

#define SMEM_BYTES (2 * KT * (MAX_D + PAD) * 2)  // K and V tiles; the epilogue reuses them

// Cache splits that take keys at this launch's length (see min_split above).
__device__ __forceinline__ int splits_used(const int* __restrict__ visible, int capacity, int splits,
                                           int min_split) {
    if (min_split <= 0) return splits;
    const int nv = min(max(*visible, 0), capacity);
    return max(1, min(splits, (nv + min_split - 1) / min_split));
}

// ---- a thread block cluster's primitives (sm_90+; no-ops before) ----

__device__ __forceinline__ void cluster_barrier() {
#if __CUDA_ARCH__ >= 900
    asm volatile("barrier.cluster.arrive.release.aligned;\n"
                 "barrier.cluster.wait.acquire.aligned;\n" ::: "memory");
#endif
}

// The barrier split in two: every block arrives at its start and waits
// before its first store into another block's shared memory, which must
// not come before that block has started (the programming guide's rule
// for distributed shared memory). By then all arrived long ago, so the
// wait costs a look at the phase.
__device__ __forceinline__ void cluster_arrive_started() {
#if __CUDA_ARCH__ >= 900
    asm volatile("barrier.cluster.arrive.relaxed.aligned;\n" ::: "memory");
#endif
}
__device__ __forceinline__ void cluster_wait_started() {
#if __CUDA_ARCH__ >= 900
    asm volatile("barrier.cluster.wait.aligned;\n" ::: "memory");
#endif
}

// Address of the same shared variable in cluster block `rank`.
__device__ __forceinline__ unsigned cluster_addr(const void* p, unsigned rank) {
    unsigned r = 0;
#if __CUDA_ARCH__ >= 900
    asm volatile("mapa.shared::cluster.u32 %0, %1, %2;\n" : "=r"(r) : "r"(smem_u32(p)), "r"(rank));
#endif
    return r;
}

__device__ __forceinline__ float4 ld_cluster4(unsigned a) {
    float4 v = make_float4(0.f, 0.f, 0.f, 0.f);
#if __CUDA_ARCH__ >= 900
    asm volatile("ld.shared::cluster.v4.f32 {%0,%1,%2,%3}, [%4];\n"
                 : "=f"(v.x), "=f"(v.y), "=f"(v.z), "=f"(v.w)
                 : "r"(a));
#endif
    return v;
}

__device__ __forceinline__ float2 ld_cluster2(unsigned a) {
    float2 v = make_float2(0.f, 0.f);
#if __CUDA_ARCH__ >= 900
    asm volatile("ld.shared::cluster.v2.f32 {%0,%1}, [%2];\n" : "=f"(v.x), "=f"(v.y) : "r"(a));
#endif
    return v;
}

__device__ __forceinline__ void st_cluster4(unsigned a, float4 v) {
#if __CUDA_ARCH__ >= 900
    asm volatile("st.shared::cluster.v4.f32 [%0], {%1,%2,%3,%4};\n" ::"r"(a), "f"(v.x), "f"(v.y), "f"(v.z),
                 "f"(v.w)
                 : "memory");
#endif
}

__device__ __forceinline__ void st_cluster2(unsigned a, float2 v) {
#if __CUDA_ARCH__ >= 900
    asm volatile("st.shared::cluster.v2.f32 [%0], {%1,%2};\n" ::"r"(a), "f"(v.x), "f"(v.y) : "memory");
#endif
}

// An mbarrier that other blocks of the cluster arrive on: initialized for
// `count` arrivals and fenced for the cluster (then a cluster barrier
// before the first remote arrival); a remote arrival releases the
// arriving thread's earlier stores at cluster scope; the wait acquires them.
__device__ __forceinline__ void mbar_init_for_cluster(unsigned long long* bar, unsigned count) {
#if __CUDA_ARCH__ >= 900
    asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n"
                 "fence.mbarrier_init.release.cluster;\n" ::"r"(smem_u32(bar)), "r"(count)
                 : "memory");
#endif
}
__device__ __forceinline__ void mbar_arrive_remote(unsigned cluster_bar) {
#if __CUDA_ARCH__ >= 900
    asm volatile("mbarrier.arrive.release.cluster.shared::cluster.b64 _, [%0];\n" ::"r"(cluster_bar) : "memory");
#endif
}
// A phase that never completes (a protocol error) traps after some 16
// million tries (seconds) instead of hanging the device.
__device__ __forceinline__ void mbar_wait_cluster(unsigned long long* bar, unsigned parity) {
#if __CUDA_ARCH__ >= 900
    unsigned done = 0;
    for (unsigned tries = 0; !done; ++tries) {
        if (tries > (1u << 24)) __trap();
        asm volatile(
            "{\n .reg .pred p;\n mbarrier.try_wait.parity.acquire.cluster.shared::cta.b64 p, [%1], %2;\n"
            " selp.u32 %0, 1, 0, p;\n}\n"
            : "=r"(done)
            : "r"(smem_u32(bar)), "r"(parity)
            : "memory");
    }
#endif
}

// The pushed merge (FASTSLOW_ATTN_PUSH): the cluster's nb = splits + 1
// blocks each merge a share of the items (row f, 4 columns c4i; items =
// rows x c4 of them), block r the items [r items / nb, (r + 1) items / nb).
// Each block with keys stores its partial's items straight into their
// merging block's `own`, as source k (k < used: cache split k; k =
// min(used, splits): the own keys, as cluster_merge orders them), laid out
// there as
//   o:      own[(k * share + item - first) * 4], share = ceil(items / nb)
//   (m, l): own[PUSH_ML + (k * 16 + f) * 2], in every block whose share
//           holds an item of row f
// (at most nb x share <= items + 7 <= 519 float4s, then 8 x 16 float2s),
// so that after one barrier each block merges from its own memory: no
// remote loads after it, and no second barrier keeping memory alive.
constexpr int PUSH_ML = 16 * MAX_D + 32;
constexpr int PUSH_OWN_FLOATS = PUSH_ML + 8 * 16 * 2;
__device__ __forceinline__ int push_owner(int item, int items, int nb) { return ((item + 1) * nb - 1) / items; }
__device__ __forceinline__ void cluster_push(float* own, int f, int c4i, int c4, int rows, int splits, int k,
                                             float4 o, float m, float l) {
    const int items = rows * c4, nb = splits + 1, share = (items + nb - 1) / nb;
    const int item = f * c4 + c4i, r = push_owner(item, items, nb);
    st_cluster4(cluster_addr(own + (k * share + item - r * items / nb) * 4, r), o);
    if (c4i == 0)
        for (int q = r, last = push_owner(f * c4 + c4 - 1, items, nb); q <= last; ++q)
            st_cluster2(cluster_addr(own + PUSH_ML + (k * 16 + f) * 2, q), make_float2(m, l));
}

// Split s's partial of (head h, query i) at columns c..c+3 (the layout of
// part_o / part_ml above); (m, l) with the first columns.
__device__ __forceinline__ void store_partial(float* __restrict__ part_o, float* __restrict__ part_ml, int s,
                                              int heads, int n_q, int head_dim, int h, int i, int c, float4 o,
                                              float m, float l) {
    const size_t p = ((size_t)s * heads + h) * n_q + i;
    *reinterpret_cast<float4*>(part_o + p * head_dim + c) = o;
    if (c == 0) *reinterpret_cast<float2*>(part_ml + p * 2) = make_float2(m, l);
}

// A block's partial kept in shared memory for its cluster's merge (the
// cluster kernel's `own`, the resident kernel's `kept` and `recv`): row f's
// o at [f * head_dim], its (m, l) after the 16 rows.
__device__ __forceinline__ int kept_o(int head_dim, int f, int c) { return f * head_dim + c; }
__device__ __forceinline__ int kept_ml(int head_dim, int f) { return 16 * head_dim + f * 2; }
__device__ __forceinline__ void keep_partial(float* kept, int head_dim, int f, int c, float4 o, float m, float l) {
    *reinterpret_cast<float4*>(kept + kept_o(head_dim, f, c)) = o;
    if (c == 0) *reinterpret_cast<float2*>(kept + kept_ml(head_dim, f)) = make_float2(m, l);
}

// `entry`: the block's step past the kernel before (ordered_kernel_entry, or
// the fused QKV projection's, which waits first): run once, right after the
// early tile's copies are issued when early_reads, else by the caller before.
// Q_L2: the queries through L2 (written by another block of this launch).
// PUSH: the partial goes to the merging blocks' shared memory (own_part in
// each, cluster_push below), not to this block's.
template <int D, int WK, bool Q_L2, bool PUSH, class Entry>
__device__ __forceinline__ void split_body(unsigned char* smem, float* mbuf, float* lbuf,
                                           const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                           const __half* __restrict__ v_cache, const int* __restrict__ visible,
                                           float* __restrict__ part_o, float* __restrict__ part_ml, int n_q,
                                           int heads, int kv_heads, int capacity, int splits, int used,
                                           bool early_reads, float* own_part, Entry& entry) {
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
        b = (int)((long long)s * nv / used);
        e = (int)((long long)(s + 1) * nv / used);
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

    // The cache split's first tile does not depend on the kernels before this
    // one (early_cache_reads above): start copying it before the wait.
    const bool early = early_reads && s < splits && e > b;
    if (early) load_tile<D>(ks, vs, kg + (size_t)b * stride, vg + (size_t)b * stride, stride, e - b);
    if (early_reads) entry();

    for (int t0 = 0; t0 * 16 < rows; t0 += MPG) {
        const int f0 = (t0 + wm) * 16;  // this warp's first flattened row
        const int fa = f0 + ln.g, fb = f0 + ln.g + 8;
        // Flattened row f = r * n_q + i: query row i, query head g * group + r.
        const __half* qra =
            fa < rows ? qkv + (fa % n_q) * width + (size_t)(kvh * group + fa / n_q) * D : nullptr;
        const __half* qrb =
            fb < rows ? qkv + (fb % n_q) * width + (size_t)(kvh * group + fb / n_q) * D : nullptr;
        unsigned qa[D / 16][4];
        load_q<D, Q_L2>(qa, qra, qrb);
        WarpAcc<D> acc;
        acc.init();

        for (int kt0 = b; kt0 < e; kt0 += KT) {
            if (!(early && t0 == 0 && kt0 == b))
                load_tile<D>(ks, vs, kg + (size_t)kt0 * stride, vg + (size_t)kt0 * stride, stride, e - kt0);
            cp_async_wait_all();
            __syncthreads();
            const int lim = e - kt0 - 1 - wk * SK;  // last valid key of the warp's slice
            if (f0 < rows && lim >= 0)
                attend_slice<D, SK>(acc, qa, ks + wk * SK * (D + PAD), vs + wk * SK * (D + PAD),
                                    fa < rows ? lim : -1, fb < rows ? lim : -1, qk_scale);
            __syncthreads();
            trace_phase_once(2);  // block trace: the first tile attended (the queries in)
        }

        // An empty range leaves m = -inf, l = 0, o = 0: the neutral partial.
        stash<D>(acc, obuf + warp * 16 * (D + 4), mbuf + warp * 16, lbuf + warp * 16);
        __syncthreads();
        // Every block of the cluster has started (its shared memory is there)
        // before the first store into another's (cluster_push).
        if (PUSH && own_part && t0 == 0) cluster_wait_started();
        for (int x = threadIdx.x; x < MPG * 16 * (D / 4); x += ATT_THREADS) {
            const int r = x / (D / 4), c = (x % (D / 4)) * 4;
            const int f = t0 * 16 + r;
            if (f >= rows) continue;
            float m, l;
            float4 o;
            combine<D, WK>(obuf, mbuf, lbuf, r / 16, r % 16, c, m, l, o);
            if (own_part && PUSH) {
                cluster_push(own_part, f, c / 4, D / 4, rows, splits, s < splits ? s : min(used, splits), o, m, l);
                continue;
            }
            if (own_part) {
                // The cluster's merge reads it from here (expert_attention_cluster_f16).
                keep_partial(own_part, D, f, c, o, m, l);
                continue;
            }
            store_partial(part_o, part_ml, s, heads, n_q, D, kvh * group + f / n_q, f % n_q, c, o, m, l);
        }
        __syncthreads();  // the next tile group reuses the shared memory
    }
}

// Folds N partials (ml[k] = (m, l), v[k] = o at 4 columns) into a running
// log-sum-exp state (m, l, o). Empty partials (m = -inf) weigh 0; so does
// the running state while it is still empty.
template <int N>
__device__ __forceinline__ void fold_partials(float& m, float& l, float4& o, const float2 (&ml)[N],
                                              const float4 (&v)[N]) {
    float bm = m;
#pragma unroll
    for (int k = 0; k < N; ++k) bm = fmaxf(bm, ml[k].x);
    const float rescale = m == NEG_INF ? 0.f : exp2f(m - bm);
    l *= rescale;
    o.x *= rescale;
    o.y *= rescale;
    o.z *= rescale;
    o.w *= rescale;
#pragma unroll
    for (int k = 0; k < N; ++k) {
        const float f = ml[k].x == NEG_INF ? 0.f : exp2f(ml[k].x - bm);
        l += f * ml[k].y;
        o.x += f * v[k].x;
        o.y += f * v[k].y;
        o.z += f * v[k].z;
        o.w += f * v[k].w;
    }
    m = bm;
}

// out[i][h * head_dim + c .. c + 3] = o / l in fp16. l >= 1: the split
// holding the row's max adds exp2(0), and the own keys' split is never empty.
__device__ __forceinline__ void store_merged(__half* __restrict__ out, int heads, int head_dim, int h, int i, int c,
                                             float4 o, float l) {
    const float inv = 1.f / l;
    const __half2 lo = __floats2half2_rn(o.x * inv, o.y * inv), hi = __floats2half2_rn(o.z * inv, o.w * inv);
    uint2 packed;
    packed.x = *reinterpret_cast<const unsigned*>(&lo);
    packed.y = *reinterpret_cast<const unsigned*>(&hi);
    *reinterpret_cast<uint2*>(out + (size_t)i * heads * head_dim + (size_t)h * head_dim + c) = packed;
}

// The merge of kv head kvh's rows (row = h * n_q + i for the group's heads
// h), by the block that finished last. The partials were written by other
// blocks of this launch: read through L2 (__ldcg), never a stale L1 line.
// The used splits and the own keys are taken MERGE_BATCH at a time, every
// load of a batch issued before any is used (one L2 round trip a batch, not
// one a split), and folded into a running log-sum-exp state. MERGE_BATCH 8,
// or 16 (merge_batch = 16, FASTSLOW_ATTN_MERGE16=1: one round trip for up
// to 15 splits and the own keys instead of two at 9 + 1; same registers).
// A thread takes ITEMS (row, 4 columns) items at once, all their loads
// issued together: ITEMS = 1 is a round trip an item (LLaMA-7B's 320 items
// on 128 threads: three); ITEMS = 3 (merge_once, FASTSLOW_ATTN_MERGE_ONCE=1)
// one for up to 384 items and MERGE_BATCH - 1 splits. THREADS: the block's.
template <int MERGE_BATCH, int ITEMS, int THREADS = ATT_THREADS>
__device__ __forceinline__ void merge_group(const float* __restrict__ part_o, const float* __restrict__ part_ml,
                                            __half* __restrict__ out, int n_q, int heads, int kv_heads,
                                            int head_dim, int splits, int used, int kvh) {
    const int group = heads / kv_heads, c4 = head_dim / 4, items = group * n_q * c4;
    const size_t per_split = (size_t)heads * n_q;
    for (int x0 = threadIdx.x; x0 < items; x0 += ITEMS * THREADS) {
        int row[ITEMS], c[ITEMS];
        float m[ITEMS], l[ITEMS];
        float4 o[ITEMS];
#pragma unroll
        for (int r = 0; r < ITEMS; ++r) {
            const int x = min(x0 + r * THREADS, items - 1);  // past the end: a copy of the last, not stored
            row[r] = kvh * group * n_q + x / c4;
            c[r] = (x % c4) * 4;
            m[r] = NEG_INF;
            l[r] = 0.f;
            o[r] = make_float4(0.f, 0.f, 0.f, 0.f);
        }
        // The used cache splits u < used, then the own keys (split `splits`) as u = used.
        for (int u0 = 0; u0 <= used; u0 += MERGE_BATCH) {
            float2 ml[ITEMS][MERGE_BATCH];
            float4 v[ITEMS][MERGE_BATCH];
#pragma unroll
            for (int r = 0; r < ITEMS; ++r)
#pragma unroll
                for (int k = 0; k < MERGE_BATCH; ++k) {
                    const int u = u0 + k;
                    const size_t p = (size_t)(u >= used ? splits : u) * per_split + row[r];
                    const bool in = u <= used;
                    ml[r][k] = in ? __ldcg(reinterpret_cast<const float2*>(part_ml + p * 2))
                                  : make_float2(NEG_INF, 0.f);
                    v[r][k] = in ? __ldcg(reinterpret_cast<const float4*>(part_o + p * head_dim + c[r]))
                                 : make_float4(0.f, 0.f, 0.f, 0.f);
                }
#pragma unroll
            for (int r = 0; r < ITEMS; ++r) fold_partials<MERGE_BATCH>(m[r], l[r], o[r], ml[r], v[r]);
        }
#pragma unroll
        for (int r = 0; r < ITEMS; ++r)
            if (x0 + r * THREADS < items)
                store_merged(out, heads, head_dim, row[r] / n_q, row[r] % n_q, c[r], o[r], l[r]);
    }
}

// The splits' 4 warps: one 16-row tile, 4 warps split the keys; two tiles,
// 2 warps each; more, one each (split_body's WK).
__device__ __forceinline__ int key_ways(int n_q, int heads, int kv_heads) {
    const int tiles = (n_q * (heads / kv_heads) + 15) / 16;
    return tiles == 1 ? 4 : tiles == 2 ? 2 : 1;
}

// The splits' phase of the entry points, for head_dim D with the keys split
// WK ways, or, with D = 0, for whichever the arguments name (chosen at run
// time: one entry point for every shape, every path's code and registers in
// it; ONE_TILE: only the one-16-row-tile shapes, WK = 4). Every block runs
// `entry` exactly once (ordering itself behind the kernel before: after
// its early tile's copies are issued, or first); a block with keys writes
// its partial, to part_o / part_ml or, with `own`, to that shared memory
// (row f's o at own[f * D], its (m, l) after 16 rows). `used`: the cache
// splits that take keys. Returns whether the entry point takes the shape.
template <int D, int WK, bool ONE_TILE, bool Q_L2 = false, bool PUSH = false, class Entry>
__device__ __forceinline__ bool split_phase(const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                            const __half* __restrict__ v_cache, const int* __restrict__ visible,
                                            float* __restrict__ part_o, float* __restrict__ part_ml, int n_q,
                                            int heads, int kv_heads, int head_dim, int capacity, int splits,
                                            int min_split, int early, float* own, int& used, Entry&& entry) {
    // Without early reads every block waits first, as every other kernel does.
    if (!early) entry();
    used = splits_used(visible, capacity, splits, min_split);
    const bool takes_keys = blockIdx.x == splits || (int)blockIdx.x < used;
    __shared__ __align__(16) unsigned char smem[SMEM_BYTES];
    __shared__ float mbuf[ATT_WARPS * 16], lbuf[ATT_WARPS * 16];
    const int wk = key_ways(n_q, heads, kv_heads);
    bool known = false;
#define SPLIT_CASE(DD, WW)                                                                           \
    if (head_dim == DD && wk == WW) {                                                                \
        known = true;                                                                                \
        if (takes_keys)                                                                              \
            split_body<DD, WW, Q_L2, PUSH>(smem, mbuf, lbuf, qkv, k_cache, v_cache, visible, part_o,       \
                                           part_ml, n_q, heads, kv_heads, capacity, splits, used, early != 0, \
                                           own, entry);                                                     \
    }
    if constexpr (D == 0 && ONE_TILE) {
        SPLIT_CASE(16, 4) else SPLIT_CASE(32, 4) else SPLIT_CASE(64, 4) else SPLIT_CASE(128, 4)
    } else if constexpr (D == 0) {
#define SPLIT_CASES(DD) SPLIT_CASE(DD, 4) else SPLIT_CASE(DD, 2) else SPLIT_CASE(DD, 1)
        SPLIT_CASES(16)
        SPLIT_CASES(32)
        SPLIT_CASES(64)
        SPLIT_CASES(128)
#undef SPLIT_CASES
    } else {
        SPLIT_CASE(D, WK)
    }
#undef SPLIT_CASE
    // With early reads split_body waited; a block without keys (or of a
    // shape this entry point does not take) waits here.
    if (early && (!known || !takes_keys)) entry();
    return known;
}

// The whole op (below) through the global partials and the last block's merge.
template <int D, int WK>
__device__ __forceinline__ void expert_attention(const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                                 const __half* __restrict__ v_cache, const int* __restrict__ visible,
                                                 float* __restrict__ part_o, float* __restrict__ part_ml,
                                                 int* __restrict__ done, __half* __restrict__ out, int n_q, int heads,
                                                 int kv_heads, int head_dim, int capacity, int splits, int min_split,
                                                 int early, int merge_batch, int merge_once) {
    __shared__ int is_last;
    int used;
    const bool known = split_phase<D, WK, false>(qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads,
                                                 kv_heads, head_dim, capacity, splits, min_split, early, nullptr,
                                                 used, ordered_kernel_entry);
    if (!known) return;
    // This block's partials are written; the last block of the head merges.
    __threadfence();
    __syncthreads();
    const int kvh = blockIdx.y;
    if (threadIdx.x == 0) is_last = atomicAdd(done + kvh, 1) == splits;
    __syncthreads();
    if (!is_last) return;
    __threadfence();
    if (merge_batch == 16)
        merge_group<16, 1>(part_o, part_ml, out, n_q, heads, kv_heads, head_dim, splits, used, kvh);
    else if (merge_once)
        merge_group<8, 3>(part_o, part_ml, out, n_q, heads, kv_heads, head_dim, splits, used, kvh);
    else
        merge_group<8, 1>(part_o, part_ml, out, n_q, heads, kv_heads, head_dim, splits, used, kvh);
    if (threadIdx.x == 0) done[kvh] = 0;
}

// grid (splits + 1, kv_heads), block 128; n_q <= 16, head_dim in {16, 32, 64, 128};
// min_split: keys a cache split takes at least (0: every split takes keys).
// early != 0: the cache splits read the cache before the wait (early_cache_reads
// above); the host passes it only when the kernel before writes no cache
// (ops::attention::writes_no_cache: in the layers, the QKV projection).
// merge_batch: partials the merge loads at once, 8 or 16 (merge_group);
// merge_once != 0 (with 8): three items a thread at once (merge_group's ITEMS).
// k_cache / v_cache: the layer's base, [kv_head][capacity][head_dim].
// done: kv_heads counters, zero before the launch, zero again after it.
#define EXPERT_ATTENTION_PARAMS                                                                            \
    const __half *__restrict__ qkv, const __half *__restrict__ k_cache, const __half *__restrict__ v_cache, \
        const int *__restrict__ visible, float *__restrict__ part_o, float *__restrict__ part_ml,           \
        int *__restrict__ done, __half *__restrict__ out, int n_q, int heads, int kv_heads, int head_dim,    \
        int capacity, int splits, int min_split, int early, int merge_batch, int merge_once
#define EXPERT_ATTENTION_ARGS                                                                                  \
    qkv, k_cache, v_cache, visible, part_o, part_ml, done, out, n_q, heads, kv_heads, head_dim, capacity, splits, \
        min_split, early, merge_batch, merge_once

#ifndef EA_SPECIALIZED
// ---- the merge through distributed shared memory (sm_90+; on unless FASTSLOW_ATTN_CLUSTER=0) ----
//
// expert_attention_cluster_f16: the same op, grid (splits + 1, kv_heads)
// launched as clusters of (splits + 1, 1, 1) blocks (splits + 1 <= 8, the
// portable cluster size), so that a kv head's blocks are one cluster. Each
// block leaves its partial in its own shared memory (`own`: up to 16 rows
// of head_dim fp32 and their (m, l); the host takes this kernel only when
// the head group's rows n_q * group fit one 16-row tile), the cluster
// meets at one barrier, and then block r merges its share of the
// (row, 4 columns) items, reading the used splits' and the own keys'
// partials from their blocks' shared memory (ld.shared::cluster); a second
// barrier keeps every block's memory alive until all have read it. No
// partials through L2, no fence, no counter: the global path's fence,
// atomic and merge loads (three or more dependent L2 round trips after
// the last split) become two cluster barriers and one DSMEM round trip.
// Before sm_90 the body is compiled out (the host never launches it there).

// Folds the (row, 4 columns) items [first, last) of kv head kvh: source
// k < sources (at most 8) of item (row f, columns c..c+3; the range's
// `local`-th) comes from `source.ml(k, f, local)` and `source.v(k, f, c,
// local)`, folded in k order (the same sums whatever the source), and
// stores out. THREADS: the block's.
template <int THREADS, class Source>
__device__ __forceinline__ void merge_items(__half* __restrict__ out, int n_q, int heads, int kv_heads, int head_dim,
                                            int first, int last, int sources, int kvh, Source&& source) {
    constexpr int CM = 8;  // most sources: a cluster's blocks
    const int group = heads / kv_heads, c4 = head_dim / 4;
    for (int x = first + threadIdx.x; x < last; x += THREADS) {
        const int f = x / c4, c = (x % c4) * 4;
        float2 ml[CM];
        float4 v[CM];
#pragma unroll
        for (int k = 0; k < CM; ++k) {
            const bool in = k < sources;
            ml[k] = in ? source.ml(k, f, x - first) : make_float2(NEG_INF, 0.f);
            v[k] = in ? source.v(k, f, c, x - first) : make_float4(0.f, 0.f, 0.f, 0.f);
        }
        float m = NEG_INF, l = 0.f;
        float4 o = make_float4(0.f, 0.f, 0.f, 0.f);
        fold_partials<CM>(m, l, o, ml, v);
        store_merged(out, heads, head_dim, kvh * group + f / n_q, f % n_q, c, o, l);
    }
}

// Block r of the cluster's nb = splits + 1 folds its share of the items,
// [r items / nb, (r + 1) items / nb): sources k <= used (k < used the used
// cache splits, k = used the own keys), merge_items above.
template <class Source>
__device__ __forceinline__ void merge_share(__half* __restrict__ out, int n_q, int heads, int kv_heads, int head_dim,
                                            int splits, int used, Source&& source) {
    const int items = n_q * (heads / kv_heads) * (head_dim / 4), nb = splits + 1, r = blockIdx.x;
    merge_items<ATT_THREADS>(out, n_q, heads, kv_heads, head_dim, r * items / nb, (r + 1) * items / nb,
                             min(used + 1, nb), blockIdx.y, source);
}

// The cluster's merge, after its first barrier: each source's partial read
// from its block's `own` (ld.shared::cluster; the own keys' block is
// `splits`).
__device__ __forceinline__ void cluster_merge(const float* own, __half* __restrict__ out, int n_q, int heads,
                                              int kv_heads, int head_dim, int splits, int used) {
    struct Remote {
        const float* own;
        int head_dim, splits, used;
        __device__ unsigned rank(int k) const { return k >= used ? splits : k; }
        __device__ float2 ml(int k, int f, int) const {
            return ld_cluster2(cluster_addr(own + kept_ml(head_dim, f), rank(k)));
        }
        __device__ float4 v(int k, int f, int c, int) const {
            return ld_cluster4(cluster_addr(own + kept_o(head_dim, f, c), rank(k)));
        }
    };
    merge_share(out, n_q, heads, kv_heads, head_dim, splits, used, Remote{own, head_dim, splits, used});
}

// The pushed merge's fold (FASTSLOW_ATTN_PUSH), after the one barrier:
// every source's partial from this block's own `own` (cluster_push's layout).
__device__ __forceinline__ void pushed_merge(const float* own, __half* __restrict__ out, int n_q, int heads,
                                             int kv_heads, int head_dim, int splits, int used) {
    const int items = n_q * (heads / kv_heads) * (head_dim / 4), nb = splits + 1, share = (items + nb - 1) / nb;
    struct Pushed {
        const float* own;
        int share;
        __device__ float2 ml(int k, int f, int) const {
            return *reinterpret_cast<const float2*>(own + PUSH_ML + (k * 16 + f) * 2);
        }
        __device__ float4 v(int k, int, int, int local) const {
            return *reinterpret_cast<const float4*>(own + (k * share + local) * 4);
        }
    };
    merge_share(out, n_q, heads, kv_heads, head_dim, splits, used, Pushed{own, share});
}

// FASTSLOW_ATTN_MIN_BLOCKS (the host's define, `Gpu::attn_min_blocks`): the
// blocks an SM its registers must allow; at 4, 128 registers, so that a
// block fits beside three of the QKV projection's before it and its early
// cache reads overlap that projection (at the default, 162 do not).
#ifndef FASTSLOW_ATTN_MIN_BLOCKS
#define FASTSLOW_ATTN_MIN_BLOCKS 1
#endif
// ready / ready_expected: with FASTSLOW_ATTN_READY and a non-null `ready`,
// kv head g's cluster starts when ready[g] counts ready_expected columns of
// qkv stored by the projection before it (launch_order.cuh, await_ready),
// not when that projection has ended; its queries then come through L2, and
// its block 0 zeroes the counter once the cluster has met.
extern "C" __global__ void __launch_bounds__(ATT_THREADS, FASTSLOW_ATTN_MIN_BLOCKS)
    expert_attention_cluster_f16(EXPERT_ATTENTION_PARAMS, int* __restrict__ ready, int ready_expected) {
#if __CUDA_ARCH__ >= 900
    const BlockTrace block_trace;
#ifdef FASTSLOW_ATTN_READY
    constexpr bool Q_L2 = true;  // written by a kernel that may still run
    auto entry = [&] {
        if (ready) await_ready(ready + blockIdx.y, ready_expected);
        else ordered_kernel_entry();
    };
    // After the cluster's first barrier every block has seen the counter full.
    auto reset_ready = [&] {
        if (ready && blockIdx.x == 0 && threadIdx.x == 0) ready[blockIdx.y] = 0;
    };
#else
    constexpr bool Q_L2 = false;
    auto entry = [] { ordered_kernel_entry(); };
    auto reset_ready = [] {};
    (void)ready, (void)ready_expected;
#endif
#ifdef FASTSLOW_ATTN_PUSH
    // The partials pushed into the merging blocks (cluster_push): one
    // barrier, every block's merge from its own memory.
    __shared__ __align__(16) float own[PUSH_OWN_FLOATS];
    cluster_arrive_started();
    int used;
    const bool known = split_phase<0, 0, true, Q_L2, true>(qkv, k_cache, v_cache, visible, part_o, part_ml, n_q,
                                                           heads, kv_heads, head_dim, capacity, splits, min_split,
                                                           early, own, used, entry);
    // A block that pushed nothing waits for the cluster's start here (the
    // others did before their first push), so that every block waits once.
    if (!known || !(blockIdx.x == splits || (int)blockIdx.x < used)) cluster_wait_started();
    trace_phase(3);  // block trace: this block's partial pushed
    cluster_barrier();
    reset_ready();
    trace_phase(4);  // the cluster's partials all there
    if (known) pushed_merge(own, out, n_q, heads, kv_heads, head_dim, splits, used);
    trace_phase(5);  // this block's share merged and stored
#else
    __shared__ __align__(16) float own[16 * MAX_D + 32];
    int used;
    const bool known = split_phase<0, 0, true, Q_L2>(qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads,
                                                     kv_heads, head_dim, capacity, splits, min_split, early, own,
                                                     used, entry);
    trace_phase(3);  // block trace: this block's partial in shared memory
    // Every block of the cluster reaches both barriers, whatever it did.
    cluster_barrier();
    reset_ready();
    trace_phase(4);  // the cluster's partials all there
    if (known) cluster_merge(own, out, n_q, heads, kv_heads, head_dim, splits, used);
    trace_phase(5);  // this block's share merged and stored
    cluster_barrier();
#endif
#endif
}

// ---- the layer's pre-norm QKV projection fused in (sm_90+; FASTSLOW_ATTN_QKV=1) ----
//
// expert_attention_qkv_f16: qkv = (rmsnorm(x) * gamma) . Wqkv^T (x [n_q,
// in_f], Wqkv [qkv width, in_f], rmsnorm_f16's numerics), then the cluster
// kernel's attention of those rows, in one launch with its clusters: kv
// head g's cluster computes exactly the columns its attention reads (the
// group's query heads, key head g and value head g: (group + 2) head_dim
// rows of Wqkv), each of its nb = splits + 1 blocks an even share of their
// 8-row tiles. The weights are constant, so every block starts its rows
// (48 KB for the expert: 384 rows / 8 blocks x 512) towards L2 *before*
// waiting for the kernel before, beside its early cache tile: the
// projection's DRAM stream overlaps the previous kernel, and the layer has
// one launch and one dependent round trip fewer. After the wait: x
// through L2, normalized into shared memory (one warp a token), the
// block's rows by mma.sync (A = the 16 normalized rows from shared memory,
// B = the weight rows from L2, each lane 16 bytes of a row a k-step as the
// skinny projections load them; v2: each warp its 8-row tiles; v3: every
// warp a quarter of every tile's k-steps, their sums added through shared
// memory), rounded once to fp16 and stored into qkv (global, as the projection kernel would), a
// cluster barrier (release / acquire: the head's q, k and v visible to its
// blocks), and the attention reads them through L2. qkv is this launch's
// output as well as its input: never read through the non-coherent path.
// (v1, session 22, copied the weight rows into shared memory before the
// wait: 110 KB a block, two an SM, and not all of the 32 clusters fit at
// once: the block trace of session 23 showed a second wave, 14 us late.)
//
// Dynamic shared memory (the host sizes it, qkv_smem_bytes in
// ops/attention.rs): the 16 normalized rows, each in_f + 8 halves.
// in_f % 32 == 0 (a k-step), 16-byte aligned x, gamma and Wqkv (the host
// checks both).

// Wqkv row (= qkv column) of row j of kv head kvh's [query heads of its group; key head; value head].
__device__ __forceinline__ int head_row(int j, int kvh, int heads, int kv_heads, int head_dim) {
    const int group = heads / kv_heads, qrows = group * head_dim;
    if (j < qrows) return kvh * qrows + j;
    if (j < qrows + head_dim) return heads * head_dim + kvh * head_dim + (j - qrows);
    return (heads + kv_heads) * head_dim + kvh * head_dim + (j - qrows - head_dim);
}

// This block's 8-row tiles [t0, t1) of its head's (group + 2) head_dim rows.
__device__ __forceinline__ void qkv_tiles(int heads, int kv_heads, int head_dim, int nb, int& t0, int& t1) {
    const int tiles = (heads / kv_heads + 2) * head_dim / 8, r = blockIdx.x;
    t0 = r * tiles / nb;
    t1 = (r + 1) * tiles / nb;
}

// Before the wait: the block's weight rows towards L2 (a hint: the rows are
// constant), each 8-row tile contiguous in Wqkv.
__device__ __forceinline__ void qkv_weights_to_l2(const __half* __restrict__ wqkv, int in_f, int t0, int t1,
                                                  int heads, int kv_heads, int head_dim) {
    for (int t = t0; t < t1; ++t)
        prefetch_l2(wqkv + (size_t)head_row(t * 8, blockIdx.y, heads, kv_heads, head_dim) * in_f,
                    8ull * in_f * 2);
}

// The projection's work split (v3): every warp takes every tile of the
// block, QKV_TILES at a time, and the k-steps k = warp, warp + 4, ...,
// QKV_STEPS of them at a time; a lane then has QKV_TILES x QKV_STEPS
// 16-byte weight loads in flight (the expert's 6 tiles of 512 columns:
// three batches of 8 for every warp, where v2's warps took whole tiles, 8
// loads at a time, and the busiest of them 4 batches). The warps' sums
// meet in shared memory. (3 x 4 spilled: ptxas kept the kernel at 168
// registers; 2 x 4: 162, none.)
#define QKV_TILES 2
#define QKV_STEPS 4
static_assert(QKV_TILES <= ATT_WARPS, "warp i stores tile i of a batch");
static_assert(ATT_WARPS * QKV_TILES * 32 * 4 <= 16 * MAX_D + 32, "the warps' sums fit the kernel's `own`");

// After the wait: the block's columns of qkv for the n_q rows of x. `red`:
// ATT_WARPS x QKV_TILES x 32 float4 of shared memory (the kernel's `own`,
// free until its split phase).
__device__ __forceinline__ void qkv_project(__half* hs, float* red, const __half* __restrict__ x,
                                            const __half* __restrict__ gamma, const __half* __restrict__ wqkv,
                                            float eps, __half* qkv, int n_q, int in_f, int t0, int t1, int heads,
                                            int kv_heads, int head_dim) {
    const int ldw = in_f + 8, lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    // hs[t] = gamma * half(x[t] * rsqrt(mean(x[t]^2) + eps)); rows n_q..15 zero.
    for (int t = warp; t < 16; t += ATT_WARPS) {
        __half* hr = hs + t * ldw;
        if (t >= n_q) {
            for (int k = lane * 8; k < in_f; k += 256) *reinterpret_cast<uint4*>(hr + k) = make_uint4(0, 0, 0, 0);
            continue;
        }
        const __half* xr = x + (size_t)t * in_f;
        float ss = 0.f;
        for (int k = lane * 8; k < in_f; k += 256) {
            const uint4 v = __ldcg(reinterpret_cast<const uint4*>(xr + k));
            *reinterpret_cast<uint4*>(hr + k) = v;
            ss += sumsq8(v);
        }
#pragma unroll
        for (int o = 16; o > 0; o >>= 1) ss += __shfl_xor_sync(0xffffffffu, ss, o);
        const float inv = rsqrtf(ss / (float)in_f + eps);
        for (int k = lane * 8; k < in_f; k += 256)
            *reinterpret_cast<uint4*>(hr + k) = norm8(*reinterpret_cast<const uint4*>(hr + k),
                                                      *reinterpret_cast<const uint4*>(gamma + k), inv);
    }
    __syncthreads();  // hs
    const Lane ln;
    const size_t width = (size_t)(heads + 2 * kv_heads) * head_dim;
    const int nks = in_f / 32, tiles = t1 - t0;
    // As the skinny projections: lane (g, q) takes 8 consecutive columns of
    // weight row g of a tile and of tokens g and g + 8 a k-step, in the same
    // order for A and B (a dot product does not mind which column is which
    // mma slot): one 16-byte load a row and k-step.
    const __half* xa = hs + ln.g * ldw + ln.q * 8;
    const __half* xb = hs + (ln.g + 8) * ldw + ln.q * 8;
    for (int tb = 0; tb < tiles; tb += QKV_TILES) {
        const __half* wr[QKV_TILES];
#pragma unroll
        for (int i = 0; i < QKV_TILES; ++i) {
            const int tile = min(tb + i, tiles - 1);  // past the end: a copy of the last, not stored
            wr[i] = wqkv + (size_t)head_row((t0 + tile) * 8 + ln.g, blockIdx.y, heads, kv_heads, head_dim) * in_f +
                    ln.q * 8;
        }
        float c[QKV_TILES][4];
#pragma unroll
        for (int i = 0; i < QKV_TILES; ++i) c[i][0] = c[i][1] = c[i][2] = c[i][3] = 0.f;
        for (int ks0 = warp; ks0 < nks; ks0 += ATT_WARPS * QKV_STEPS) {
            uint4 wv[QKV_TILES][QKV_STEPS];
#pragma unroll
            for (int u = 0; u < QKV_STEPS; ++u) {
                const int ks = ks0 + u * ATT_WARPS;
#pragma unroll
                for (int i = 0; i < QKV_TILES; ++i)
                    wv[i][u] = ks < nks ? __ldg(reinterpret_cast<const uint4*>(wr[i] + ks * 32)) : make_uint4(0, 0, 0, 0);
            }
#pragma unroll
            for (int u = 0; u < QKV_STEPS; ++u) {
                const int ks = ks0 + u * ATT_WARPS;
                if (ks >= nks) break;
                const uint4 a = *reinterpret_cast<const uint4*>(xa + ks * 32);
                const uint4 b = *reinterpret_cast<const uint4*>(xb + ks * 32);
                const unsigned lo[4] = {a.x, b.x, a.y, b.y}, hi[4] = {a.z, b.z, a.w, b.w};
#pragma unroll
                for (int i = 0; i < QKV_TILES; ++i) {
                    mma16816(c[i], lo, wv[i][u].x, wv[i][u].y);
                    mma16816(c[i], hi, wv[i][u].z, wv[i][u].w);
                }
            }
        }
        // Each warp's C fragments of the batch's tiles; then warp i sums tile
        // tb + i over the warps in order (deterministic) and stores it.
#pragma unroll
        for (int i = 0; i < QKV_TILES; ++i)
            *reinterpret_cast<float4*>(red + ((warp * QKV_TILES + i) * 32 + lane) * 4) =
                make_float4(c[i][0], c[i][1], c[i][2], c[i][3]);
        __syncthreads();
        if (warp < QKV_TILES && tb + warp < tiles) {
            float4 sum = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll
            for (int wi = 0; wi < ATT_WARPS; ++wi) {
                const float4 v = *reinterpret_cast<const float4*>(red + ((wi * QKV_TILES + warp) * 32 + lane) * 4);
                sum.x += v.x;
                sum.y += v.y;
                sum.z += v.z;
                sum.w += v.w;
            }
            // Token g: rows 2q, 2q + 1 of the tile; token g + 8 likewise.
            const int col = head_row((t0 + tb + warp) * 8 + 2 * ln.q, blockIdx.y, heads, kv_heads, head_dim);
            if (ln.g < n_q)
                *reinterpret_cast<__half2*>(qkv + ln.g * width + col) = __floats2half2_rn(sum.x, sum.y);
            if (ln.g + 8 < n_q)
                *reinterpret_cast<__half2*>(qkv + (ln.g + 8) * width + col) = __floats2half2_rn(sum.z, sum.w);
        }
        __syncthreads();  // red, for the next batch
    }
}

extern "C" __global__ void __launch_bounds__(ATT_THREADS)
    expert_attention_qkv_f16(const __half* __restrict__ x, const __half* __restrict__ gamma,
                             const __half* __restrict__ wqkv, int in_f, float eps, __half* qkv,
                             const __half* __restrict__ k_cache, const __half* __restrict__ v_cache,
                             const int* __restrict__ visible, float* __restrict__ part_o,
                             float* __restrict__ part_ml, __half* __restrict__ out, int n_q, int heads, int kv_heads,
                             int head_dim, int capacity, int splits, int min_split, int early) {
#if __CUDA_ARCH__ >= 900
    const BlockTrace block_trace;
    extern __shared__ __align__(16) unsigned char qkv_smem[];
    __shared__ __align__(16) float own[16 * MAX_D + 32];
    int t0, t1;
    qkv_tiles(heads, kv_heads, head_dim, splits + 1, t0, t1);
    __half* hs = reinterpret_cast<__half*>(qkv_smem);
    qkv_weights_to_l2(wqkv, in_f, t0, t1, heads, kv_heads, head_dim);
    auto project = [&] {
        ordered_kernel_entry();
        qkv_project(hs, own, x, gamma, wqkv, eps, qkv, n_q, in_f, t0, t1, heads, kv_heads, head_dim);
        cluster_barrier();  // the head's q, k and v, stored by its blocks, visible to all of them
        trace_phase(2);     // block trace: the head's rows projected
    };
    int used;
    const bool known = split_phase<0, 0, true, true>(qkv, k_cache, v_cache, visible, part_o, part_ml, n_q, heads,
                                                     kv_heads, head_dim, capacity, splits, min_split, early, own,
                                                     used, project);
    trace_phase(3);  // this block's partial in shared memory
    cluster_barrier();
    trace_phase(4);
    if (known) cluster_merge(own, out, n_q, heads, kv_heads, head_dim, splits, used);
    trace_phase(5);
    cluster_barrier();
#endif
}

// ---- the cache keys resident in shared memory (FASTSLOW_ATTN_RESIDENT=T) ----

// A resident cluster's merge (grid (nb, kv_heads), after the barrier that
// follows the partials): block r of the nb folds its share of the items,
// [r items / nb, (r + 1) items / nb), from the kept partials of the used
// blocks 0..used-1 (ld.shared::cluster; the own keys are in block 0's), in
// block order.
template <int THREADS>
__device__ __forceinline__ void resident_cluster_merge(const float* kept, __half* __restrict__ out, int n_q,
                                                       int heads, int kv_heads, int head_dim, int nb, int used) {
    struct Remote {
        const float* kept;
        int head_dim;
        __device__ float2 ml(int k, int f, int) const {
            return ld_cluster2(cluster_addr(kept + kept_ml(head_dim, f), k));
        }
        __device__ float4 v(int k, int f, int c, int) const {
            return ld_cluster4(cluster_addr(kept + kept_o(head_dim, f, c), k));
        }
    };
    const int items = n_q * (heads / kv_heads) * (head_dim / 4), r = blockIdx.x;
    merge_items<THREADS>(out, n_q, heads, kv_heads, head_dim, r * items / nb, (r + 1) * items / nb, used, blockIdx.y,
                         Remote{kept, head_dim});
}
//
// expert_attention_resident_d<D>_w<W>_f16: the same op for the shapes whose
// head group's rows fit one 16-row tile, with few splits that each hold all
// their keys at once: grid (kv_heads, nb), block W warps (4 or 8), nb =
// ceil(capacity / (T KT)) blocks a kv head, each with room for T tiles of KT
// keys (dynamic shared memory: the host's resident_smem_bytes, (T KT + 16)
// rows of K and of V, or the warps' stash and the kept partial where those
// are larger, then room for a pushed partial).
// At run time used = clamp(ceil(nv / (T KT)), 1, nb) blocks take
// [s nv / used, (s + 1) nv / used) of the cache each (at most T KT keys), and
// block 0 also the n_q own keys. A block copies its whole share before
// waiting for the kernel before (as the cache splits' first tile above,
// when early), then the queries and the own keys, and its warps take the
// 32-key slices of the share in turn (the own keys a 16-key slice of the
// next warp), so that after the wait the chain is: the queries' round trip,
// one to three slices a warp, the warps' combine. With one block a head (LLaMA-7B at
// 40 frames, T = 4: 200 keys) the block stores out itself: no partials, no
// counter, no merge, no cluster. With more, each writes its partial as a
// cache split, and the last to count itself in `done` merges them
// (merge_group) as the global path does; or, with `cluster` (the default
// on sm_90 where nb is 2 to 8; FASTSLOW_ATTN_RESIDENT_CLUSTER=0 off: grid (nb, kv_heads), a kv head's nb
// blocks one cluster), each keeps its partial in its own shared memory
// (`kept`, after the warps' stash, laid out as the cluster kernel's `own`), the cluster meets
// at a barrier, every block folds its share of the items from the used
// blocks' memory (resident_cluster_merge, ld.shared::cluster) and stores out, and a
// second barrier keeps each block's memory alive until all have read it: no
// partials through L2, no fence, no counter, no last block. With cluster ==
// 2 (FASTSLOW_ATTN_RESIDENT_PUSH=1, nb == 2 only) block 1 stores its partial
// straight into block 0's `recv` (after everything else of block 0's
// shared memory, so that it may land while block 0 still attends) and each
// of its threads arrives on block 0's mbarrier; block 0 waits on that
// mbarrier alone, folds the two partials from its own memory and stores
// out: no cluster barrier after the start's (which only orders the
// mbarrier's init before the remote arrivals, and which every block
// reaches long before it pushes), and no block reads another's memory.
// Blocks s >= used have nothing to do and return at once, before the wait
// (with `cluster` only where used == 1, when no block of the cluster meets
// the others; else they take part in both barriers and their share of the
// merge): block 0 of every head always works and waits, so the launch as a
// whole still ends after the kernel before it, and an idle block that
// leaves early frees its SM for the next kernel's blocks.
template <int D, int WARPS>
__device__ __forceinline__ void resident_attention(const __half* __restrict__ qkv, const __half* __restrict__ k_cache,
                                                   const __half* __restrict__ v_cache, const int* __restrict__ visible,
                                                   float* __restrict__ part_o, float* __restrict__ part_ml,
                                                   int* __restrict__ done, __half* __restrict__ out, int n_q, int heads,
                                                   int kv_heads, int capacity, int tiles, int early, int cluster,
                                                   const BlockTrace& trace) {
    constexpr int LD = D + PAD;
    constexpr int SLICE = 32;  // keys a warp takes at once from the share
    extern __shared__ __align__(16) unsigned char resident_smem[];
    constexpr int THREADS = WARPS * 32;
    __shared__ float mbuf[WARPS * 16], lbuf[WARPS * 16];
    __shared__ int is_last;
    const int kvh = cluster ? blockIdx.y : blockIdx.x, s = cluster ? blockIdx.x : blockIdx.y;
    const int nb = cluster ? gridDim.x : gridDim.y;
    const int room = tiles * KT;  // cache rows a block holds
    const int nv = min(max(*visible, 0), capacity);
    const int used = max(1, min(nb, (nv + room - 1) / room));
    // The partial a cluster's block keeps for the others (keep_partial's layout).
    float* kept = reinterpret_cast<float*>(resident_smem) + WARPS * 16 * (D + 4);
    // Where block 1 pushes its partial into block 0 (cluster == 2): past the
    // tiles and the stash (the host's resident_smem_bytes), laid out as `kept`.
    const int tiles_bytes = 4 * (room + 16) * LD, stash_bytes = (WARPS * 16 * (D + 4) + 16 * D + 32) * 4;
    float* recv = reinterpret_cast<float*>(resident_smem + max(tiles_bytes, stash_bytes));
    __shared__ __align__(8) unsigned long long pushed;  // block 0's: block 1's THREADS arrivals
    const bool push = cluster == 2 && used == 2;
    if (push) {
        if (s == 0 && threadIdx.x == 0) mbar_init_for_cluster(&pushed, THREADS);
        cluster_arrive_started();  // block 1 waits for it before its first push
    }
    if (s >= used) {  // idle at this length (see above); no record (its launch may not have stamped)
        trace.skip();
        if (!cluster || used == 1) return;
        cluster_barrier();  // the used blocks' partials in their `kept`
        resident_cluster_merge<THREADS>(kept, out, n_q, heads, kv_heads, D, nb, used);
        cluster_barrier();  // every block's `kept` read
        return;
    }
    const int b = (int)((long long)s * nv / used), nk = (int)((long long)(s + 1) * nv / used) - b;
    __half* ks = reinterpret_cast<__half*>(resident_smem);
    __half* vs = ks + (room + 16) * LD;
    const __half* kg = k_cache + ((size_t)kvh * capacity + b) * D;
    const __half* vg = v_cache + ((size_t)kvh * capacity + b) * D;
    // The share in tiles of KT rows; load_tile zero-fills a tile's rows past
    // the share, so every 32-key slice below reads finite values.
    auto load_share = [&] {
        for (int t = 0; t * KT < nk; ++t)
            load_tile<D, THREADS>(ks + t * KT * LD, vs + t * KT * LD, kg + (size_t)t * KT * D,
                                  vg + (size_t)t * KT * D, D, nk - t * KT);
    };
    if (early) load_share();
    ordered_kernel_entry();
    if (!early) load_share();

    const size_t width = (size_t)(heads + 2 * kv_heads) * D;
    const bool own = s == 0;
    // The own keys and values after the share (rows n_q..15 zero-filled).
    if (own)
        load_tile<D, THREADS, 16>(ks + room * LD, vs + room * LD, qkv + (size_t)(heads + kvh) * D,
                                  qkv + (size_t)(heads + kv_heads + kvh) * D, width, n_q);
    const Lane ln;
    const int warp = threadIdx.x >> 5;
    const int group = heads / kv_heads, rows = n_q * group;
    // Flattened row f = r * n_q + i: query row i of query head kvh * group + r.
    const int fa = ln.g, fb = ln.g + 8;
    const __half* qra = fa < rows ? qkv + (fa % n_q) * width + (size_t)(kvh * group + fa / n_q) * D : nullptr;
    const __half* qrb = fb < rows ? qkv + (fb % n_q) * width + (size_t)(kvh * group + fb / n_q) * D : nullptr;
    unsigned qa[D / 16][4];
    load_q<D>(qa, qra, qrb);
    cp_async_wait_all();
    __syncthreads();
    trace_phase(2);  // block trace: the share, the queries and the own keys in

    const float qk_scale = rsqrtf((float)D) * LOG2E;
    WarpAcc<D> acc;
    acc.init();
    const int slices = (nk + SLICE - 1) / SLICE;
    for (int j = warp; j < slices; j += WARPS) {
        const int lim = nk - 1 - j * SLICE;  // the slice's last key of the share
        attend_slice<D, SLICE>(acc, qa, ks + j * SLICE * LD, vs + j * SLICE * LD, fa < rows ? lim : -1,
                               fb < rows ? lim : -1, qk_scale);
    }
    if (own && warp == slices % WARPS)
        attend_slice<D, 16>(acc, qa, ks + room * LD, vs + room * LD, fa < rows ? n_q - 1 : -1,
                            fb < rows ? n_q - 1 : -1, qk_scale);
    __syncthreads();  // every warp is done with the tiles: obuf takes their place
    trace_phase(3);   // the slices attended
    float* obuf = reinterpret_cast<float*>(resident_smem);  // [WARPS][16][D + 4]
    stash<D>(acc, obuf + warp * 16 * (D + 4), mbuf + warp * 16, lbuf + warp * 16);
    // Every block has passed the start's arrival (block 0's mbarrier is
    // initialized) long before: the wait costs a look at the phase.
    if (push) cluster_wait_started();
    __syncthreads();
    for (int x = threadIdx.x; x < rows * (D / 4); x += THREADS) {
        const int f = x / (D / 4), c = (x % (D / 4)) * 4;
        const int h = kvh * group + f / n_q, i = f % n_q;
        float m, l;
        float4 o;
        combine<D, WARPS>(obuf, mbuf, lbuf, 0, f, c, m, l, o);
        if (used == 1) {
            store_merged(out, heads, D, h, i, c, o, l);  // l >= 1: the own keys are here
            continue;
        }
        if (push && s == 1) {
            st_cluster4(cluster_addr(recv + kept_o(D, f, c), 0), o);
            if (c == 0) st_cluster2(cluster_addr(recv + kept_ml(D, f), 0), make_float2(m, l));
            continue;
        }
        if (cluster) {
            keep_partial(kept, D, f, c, o, m, l);
            continue;
        }
        store_partial(part_o, part_ml, s, heads, n_q, D, h, i, c, o, m, l);
    }
    trace_phase(4);  // stored: out (one block a head) or the partial
    if (used == 1) return;
    if (push) {
        if (s == 1) {
            mbar_arrive_remote(cluster_addr(&pushed, 0));  // after this thread's pushes
            return;
        }
        __syncthreads();            // kept, by every thread of block 0
        mbar_wait_cluster(&pushed, 0);  // block 1's partial in recv
        struct Local {
            const float *kept, *recv;
            __device__ float2 ml(int k, int f, int) const {
                return *reinterpret_cast<const float2*>((k ? recv : kept) + kept_ml(D, f));
            }
            __device__ float4 v(int k, int f, int c, int) const {
                return *reinterpret_cast<const float4*>((k ? recv : kept) + kept_o(D, f, c));
            }
        };
        merge_items<THREADS>(out, n_q, heads, kv_heads, D, 0, rows * (D / 4), 2, kvh, Local{kept, recv});
        trace_phase(5);  // merged and stored
        return;
    }
    if (cluster) {
        cluster_barrier();  // the used blocks' partials in their `kept`
        resident_cluster_merge<THREADS>(kept, out, n_q, heads, kv_heads, D, nb, used);
        trace_phase(5);  // this block's share merged and stored
        cluster_barrier();  // every block's `kept` read
        return;
    }
    // The used blocks' partials are cache splits 0..used-1 (the own keys are
    // in split 0's): merge_group with splits = used = used - 1 reads exactly
    // those, up to 4 of them and 3 items a thread in one round trip
    // (LLaMA-7B's 320 items on 128 threads; 8 x 1 took three: 3.6 us from
    // the partials stored to the merge's end at 100 frames on the H200).
    __threadfence();
    __syncthreads();
    if (threadIdx.x == 0) is_last = atomicAdd(done + kvh, 1) == used - 1;
    __syncthreads();
    if (!is_last) return;
    __threadfence();
    merge_group<4, 3, THREADS>(part_o, part_ml, out, n_q, heads, kv_heads, D, used - 1, used - 1, kvh);
    if (threadIdx.x == 0) done[kvh] = 0;
    trace_phase(5);  // merged
}

// tiles: T, the KT-key tiles a block's shared memory holds (the host sized
// the dynamic shared memory for them); the other arguments as
// EXPERT_ATTENTION_PARAMS. A head_dim and a block of WW warps an entry point.
#define EXPERT_ATTENTION_RESIDENT_KERNEL(DD, WW)                                                                  \
    extern "C" __global__ void __launch_bounds__(WW * 32) expert_attention_resident_d##DD##_w##WW##_f16(         \
        const __half* __restrict__ qkv, const __half* __restrict__ k_cache, const __half* __restrict__ v_cache,  \
        const int* __restrict__ visible, float* __restrict__ part_o, float* __restrict__ part_ml,                \
        int* __restrict__ done, __half* __restrict__ out, int n_q, int heads, int kv_heads, int capacity,        \
        int tiles, int early, int cluster) {                                                                     \
        const BlockTrace block_trace;                                                                            \
        resident_attention<DD, WW>(qkv, k_cache, v_cache, visible, part_o, part_ml, done, out, n_q, heads,       \
                                   kv_heads, capacity, tiles, early, cluster, block_trace);                      \
    }
EXPERT_ATTENTION_RESIDENT_KERNEL(16, 4)
EXPERT_ATTENTION_RESIDENT_KERNEL(32, 4)
EXPERT_ATTENTION_RESIDENT_KERNEL(64, 4)
EXPERT_ATTENTION_RESIDENT_KERNEL(128, 4)
EXPERT_ATTENTION_RESIDENT_KERNEL(16, 8)
EXPERT_ATTENTION_RESIDENT_KERNEL(32, 8)
EXPERT_ATTENTION_RESIDENT_KERNEL(64, 8)
EXPERT_ATTENTION_RESIDENT_KERNEL(128, 8)
#undef EXPERT_ATTENTION_RESIDENT_KERNEL

extern "C" __global__ void __launch_bounds__(ATT_THREADS) expert_attention_f16(EXPERT_ATTENTION_PARAMS) {
    expert_attention<0, 0>(EXPERT_ATTENTION_ARGS);
}
#else
// One entry point a (head_dim, key split) (FASTSLOW_ATTN_SPECIALIZED=1, the
// second source `expert_attention_dw.cu`): only that path's code and
// registers (the generic entry point: 241 registers and 12 inlined bodies;
// session 16's ncu found its warps stalled on instruction fetch).
#define EXPERT_ATTENTION_KERNEL(DD, WW)                                                       \
    extern "C" __global__ void __launch_bounds__(ATT_THREADS)                                 \
        expert_attention_d##DD##_w##WW##_f16(EXPERT_ATTENTION_PARAMS) {                       \
        expert_attention<DD, WW>(EXPERT_ATTENTION_ARGS);                                      \
    }
EXPERT_ATTENTION_KERNEL(16, 1)
EXPERT_ATTENTION_KERNEL(16, 2)
EXPERT_ATTENTION_KERNEL(16, 4)
EXPERT_ATTENTION_KERNEL(32, 1)
EXPERT_ATTENTION_KERNEL(32, 2)
EXPERT_ATTENTION_KERNEL(32, 4)
EXPERT_ATTENTION_KERNEL(64, 1)
EXPERT_ATTENTION_KERNEL(64, 2)
EXPERT_ATTENTION_KERNEL(64, 4)
EXPERT_ATTENTION_KERNEL(128, 1)
EXPERT_ATTENTION_KERNEL(128, 2)
EXPERT_ATTENTION_KERNEL(128, 4)
#undef EXPERT_ATTENTION_KERNEL
#endif
