// The action expert's whole layer stack in one persistent launch: for every
// layer of engine/src/model/transformer.rs with the expert attention,
//
//   qkv  = rmsnorm(x) * attn_norm . Wqkv^T                      (phase 1)
//   attn = softmax(q [K_cache[0..nv]; k]^T / sqrt(d)) [V; v]     (phase 2)
//   x   += attn . Wo^T                                           (phase 3)
//   ffn  = swiglu(rmsnorm(x) * ffn_norm . [Wgate; Wup]^T)        (phase 4)
//   x   += ffn . Wdown^T                                         (phase 5)
//
// with the numerics of the op-by-op kernels (fp16 storage, fp32
// accumulation, each output rounded to fp16 once, x += rounded once).
//
// Why one launch: the expert's tick reads ~672 MB of weights in 32 layers of
// 7 small dependent kernels each (1-5 us apiece, ~0.4 us boundary even with
// programmatic launch): ~1.1 ms against a ~0.26 ms byte floor on an H100.
// Here one block per SM stays resident for the whole stack and streams its
// share of every weight matrix (and of the cache) through a ring of shared
// memory slots with cp.async, NS - 2 slots ahead of what it computes. The
// weights do not depend on the activations, so the stream runs ahead across
// phase and layer boundaries while the block waits at a grid barrier; a
// phase then finds its weights in shared memory and costs one read of its
// (L2-resident) activations, a few mma.sync and a store.
//
// Work split (same formulas in the producer and the consumer; block b of B,
// "range(b, U)" = units [b U / B, (b + 1) U / B)):
//   phase 1: units of 16 rows of Wqkv (all of K = width): range(b, qkv/16)
//   phase 2: items (head h, split s), S = max(1, B / heads) cache splits a
//            head, range(b, heads S); split s takes cache positions
//            [s nv / S, (s + 1) nv / S) in tiles of 64 keys (a K chunk and a
//            V chunk each); split S - 1 also the n_q own keys (from qkv, not
//            through the ring: they are this launch's data). Partials as in
//            expert_attention.cu; the last split of a head to finish (a
//            counter) merges the head's rows and writes attn.
//   phase 3: units of 8 output columns of x (8 rows of Wo, K = heads d in
//            chunks of 1024): range(b, width/8)
//   phase 4: units of 8 j (8 gate rows + the 8 up rows): range(b, d_ff/8)
//   phase 5: units of 8 output columns (8 rows of Wdown, K = d_ff in chunks of
//            1024): range((b + 1) % B, width/8), so that they land on the
//            blocks that phase 3 left without a unit.
// Between phases a grid barrier (all B blocks are resident: the launch is
// cooperative, one block per SM). Inter-block data (x, qkv, attn, ffn,
// partials) is read through L2 (ld.global.cg / cp.async.cg), never from a
// possibly stale L1 line.
//
// Shared memory (dynamic): the ring (NS slots of ES_SLOT_BYTES), a work area
// (normalized x and the projection reductions, or the own-key tile and the
// attention's stash) and the block's chunk list. NS comes from the launch's
// dynamic shared memory size (the host gives as much as the device allows:
// 11 slots on an H100, 3 on sm_86).
//
// Two kernels from this text: expert_stack_f16, whose 8 warps copy each
// chunk themselves (each thread its share, as it takes the chunk slots - 2
// before), and expert_stack_ws_f16 (compile.rs defines ES_PRODUCER_WARP),
// whose ninth warp alone streams the ring, signalling each slot with an
// mbarrier, so that the 8 consumer warps neither issue copies nor wait on
// copy groups (`StackOptions::producer_warp`).
//
// Limits (the host checks them and runs the op-by-op path otherwise):
// n_q <= 16, width % 32 == 0 and <= 512, d_ff % 32 == 0, heads * head_dim
// % 32 == 0, head_dim in {32, 64, 128}, heads % kv_heads == 0, all base
// pointers 16-byte aligned. The shared tile machinery (attention_tiles.cuh)
// is placed before this text by compile.rs.

#define ES_THREADS 256  // the consumer: 8 warps share every phase's work
// expert_stack_ws_f16 (compile.rs defines ES_PRODUCER_WARP for it) adds a
// ninth warp that only streams the ring (below, "the ring").
#ifdef ES_PRODUCER_WARP
#define ES_BLOCK_THREADS (ES_THREADS + 32)
#define ES_KERNEL expert_stack_ws_f16
#else
#define ES_BLOCK_THREADS ES_THREADS
#define ES_KERNEL expert_stack_f16
#endif
#define ES_WARPS 8
#define ES_MAX_TOKENS 16
#define ES_MAX_WIDTH 512
#define ES_HS_STRIDE (ES_MAX_WIDTH + 8)  // halves: 8 token rows of a fragment load hit distinct banks
#define ES_RED_STRIDE 20                  // floats per reduced row: 16 tokens + pad
#define ES_SLOT_BYTES (KT * (MAX_D + PAD) * 2)  // 17408: a K or V tile, or 8192 halves of weights
#define ES_SLOT_HALVES (ES_SLOT_BYTES / 2)
#define ES_KCHUNK 1024                    // K columns of one o / down chunk (8 rows x 1024 = 16 KB)
#define ES_HS_BYTES (ES_MAX_TOKENS * ES_HS_STRIDE * 2)
#define ES_RED_BYTES (ES_WARPS * 8 * ES_RED_STRIDE * 4)
#define ES_STASH_BYTES (ATT_WARPS * 16 * (MAX_D + 4) * 4 + 2 * ATT_WARPS * 16 * 4)
#define ES_WORK_BYTES (ES_STASH_BYTES > ES_HS_BYTES + ES_RED_BYTES ? ES_STASH_BYTES : ES_HS_BYTES + ES_RED_BYTES)
#define ES_MAX_LIST 256
#define ES_FIXED_BYTES (ES_WORK_BYTES + ES_MAX_LIST * 4 + 64)

// One layer's weights, as the host's table lays them out (6 device addresses).
struct StackLayer {
    const __half* attn_norm;
    const __half* wqkv;
    const __half* wo;
    const __half* ffn_norm;
    const __half* w_gate_up;
    const __half* w_down;
};

// Every argument of the launch (one struct: the host mirrors it, #[repr(C)]).
struct StackArgs {
    const StackLayer* layers;
    __half* x;     // [n_q, width]: the residual stream, updated in place
    __half* qkv;   // [n_q, (heads + 2 kv_heads) d]
    __half* attn;  // [n_q, heads d]
    __half* ffn;   // [n_q, d_ff]
    const __half* k_cache;  // [layer][kv_head][capacity][d]
    const __half* v_cache;
    const int* visible;     // n_visible, read on the device
    float* part_o;          // [heads S][16][d]
    float* part_ml;         // [heads S][16][2]
    int* done;              // [heads]: zero between launches
    unsigned* barrier;      // [4]: arrivals, generation; then one u64 arrival count (ES_COUNTING_BARRIER)
    unsigned long long* trace;  // null, or [block][layer][phase][2] (globaltimer ns at the phase's end,
                                // after its barrier), then [block] (its start)
    int n_layers, n_q, width, d_ff, heads, kv_heads, head_dim, capacity, splits;
    int flags;              // ES_COUNTING_BARRIER
    float eps;
};

// The grid barrier counts arrivals in one 64-bit word that only grows
// instead of resetting a count and bumping a generation.
#define ES_COUNTING_BARRIER 1

// A barrier of the consumer's threads: the whole block without a producer
// warp, named barrier 1 of ES_THREADS threads with one (the producer never
// waits for the consumer's phases).
__device__ __forceinline__ void consumer_sync() {
#ifdef ES_PRODUCER_WARP
    asm volatile("bar.sync 1, %0;\n" ::"n"(ES_THREADS) : "memory");
#else
    __syncthreads();
#endif
}

// ---- the grid barrier ----

__device__ __forceinline__ unsigned ld_acquire(const unsigned* p) {
    unsigned v;
    asm volatile("ld.acquire.gpu.global.u32 %0, [%1];\n" : "=r"(v) : "l"(p) : "memory");
    return v;
}

// Every block arrives; the last one resets the count and bumps the
// generation the others wait on. The count is zero again afterwards, so the
// next barrier (and the next launch) starts from a clean state.
__device__ __forceinline__ void grid_barrier(unsigned* bar) {
    consumer_sync();
    if (threadIdx.x == 0) {
        const unsigned gen = ld_acquire(bar + 1);  // cannot move before this block arrives
        __threadfence();
        if (atomicAdd(bar, 1u) == gridDim.x - 1) {
            atomicExch(bar, 0u);
            __threadfence();
            atomicAdd(bar + 1, 1u);
        } else {
            while (ld_acquire(bar + 1) == gen) {
            }
        }
        __threadfence();
    }
    consumer_sync();
}

__device__ __forceinline__ unsigned long long ld_acquire64(const unsigned long long* p) {
    unsigned long long v;
    asm volatile("ld.acquire.gpu.global.u64 %0, [%1];\n" : "=l"(v) : "l"(p) : "memory");
    return v;
}

// The counting barrier: each block adds one to a count that never goes back
// and waits for it to reach the next multiple of the grid size. One atomic
// a block and no second round trip through a last arriver. `target` (thread
// 0's) starts at the count's value when the launch began: launches of one
// plan run one after the other with the same grid, so the count is a
// multiple of the grid size between them, and no block can arrive at the
// first barrier before every block has read it (the barrier needs them
// all), so each reads the same multiple. 64 bits: no wrap in practice.
__device__ __forceinline__ void grid_barrier_counting(unsigned long long* count, unsigned long long& target) {
    consumer_sync();
    if (threadIdx.x == 0) {
        target += gridDim.x;
        __threadfence();
        atomicAdd(count, 1ull);
        while (ld_acquire64(count) < target) {
        }
        __threadfence();
    }
    consumer_sync();
}

// Where `trace` is given, thread 0 of each block stamps the end of each
// phase (before its barrier) and the moment the barrier let it go.
__device__ __forceinline__ void stamp(const StackArgs& a, int layer, int phase, int which) {
    if (a.trace == nullptr || threadIdx.x != 0) return;
    unsigned long long t;
    asm volatile("mov.u64 %0, %%globaltimer;\n" : "=l"(t));
    a.trace[(((size_t)blockIdx.x * a.n_layers + layer) * 5 + phase) * 2 + which] = t;
}

// ---- the work split ----

__device__ __forceinline__ int range_begin(int b, int units) { return (int)((long long)b * units / gridDim.x); }
__device__ __forceinline__ int range_end(int b, int units) { return (int)((long long)(b + 1) * units / gridDim.x); }

// Phase 1's units of this block. Where the attention items take at most
// half the blocks (one item a head, no splits), those blocks take no QKV
// units, so that their ring holds the head's cache when phase 2 starts.
__device__ __forceinline__ void qkv_range(int items, int units, int& u0, int& u1) {
    const int b = blockIdx.x, B = gridDim.x;
    if (items * 2 > B) {
        u0 = range_begin(b, units);
        u1 = range_end(b, units);
        return;
    }
    const int upto = range_end(b, items);  // attention blocks among 0..b (one item each)
    if (upto > range_begin(b, items)) {
        u0 = u1 = 0;
        return;
    }
    const int rank = b - upto, n = B - items;
    u0 = (int)((long long)rank * units / n);
    u1 = (int)((long long)(rank + 1) * units / n);
}

// Chunk list entries: kind (3 bits) | a (16 bits) | sub (13 bits); a cache
// tile (E_KV) as kind | V (1) | valid rows - 1 (6) | kv head (7) | first
// row (15), decoded once here so that the producer divides nothing.
#define E_QKV 0
#define E_KV 1
#define E_O 2
#define E_GU 3
#define E_DOWN 4
__device__ __forceinline__ unsigned entry(int kind, int a, int sub) {
    return ((unsigned)kind << 29) | ((unsigned)a << 13) | (unsigned)sub;
}
#define ES_KV_MAX_ROWS 32768
#define ES_KV_MAX_HEADS 128
__device__ __forceinline__ unsigned kv_entry(int v, int valid, int kvh, int row0) {
    static_assert(KT == 64, "valid - 1 takes 6 bits");
    return ((unsigned)E_KV << 29) | ((unsigned)v << 28) | ((unsigned)(valid - 1) << 22) | ((unsigned)kvh << 15) |
           (unsigned)row0;
}

struct Plan {
    int nv, group, qkv_w, q_w, items;
    int start[6];  // phase boundaries in the list
    int n;         // entries per layer
    const unsigned* list;
};

__device__ __forceinline__ void split_keys(const StackArgs& a, const Plan& p, int item, int& kb, int& ke) {
    const int s = item % a.splits;
    kb = (int)((long long)s * p.nv / a.splits);
    ke = (int)((long long)(s + 1) * p.nv / a.splits);
}

// The block's chunks of one layer, in the order the consumer takes them.
__device__ void build_list(const StackArgs& a, Plan& p, unsigned* list) {
    const int b = blockIdx.x, B = gridDim.x;
    int n = 0;
    auto push = [&](unsigned e) {
        if (n >= ES_MAX_LIST) __trap();  // the host bounds the list; never silently wrong
        list[n++] = e;
    };
    p.start[0] = 0;
    int q0, q1;
    qkv_range(p.items, p.qkv_w / 16, q0, q1);
    for (int u = q0; u < q1; ++u) push(entry(E_QKV, u, 0));
    p.start[1] = n;
    for (int i = range_begin(b, p.items); i < range_end(b, p.items); ++i) {
        int kb, ke;
        split_keys(a, p, i, kb, ke);
        const int kvh = (i / a.splits) / p.group;
        if (ke > ES_KV_MAX_ROWS || kvh >= ES_KV_MAX_HEADS) __trap();  // the host bounds both
        for (int row0 = kb; row0 < ke; row0 += KT) {
            const int valid = min(KT, ke - row0);
            push(kv_entry(0, valid, kvh, row0));
            push(kv_entry(1, valid, kvh, row0));
        }
    }
    p.start[2] = n;
    const int kc_o = (p.q_w + ES_KCHUNK - 1) / ES_KCHUNK, kc_d = (a.d_ff + ES_KCHUNK - 1) / ES_KCHUNK;
    for (int u = range_begin(b, a.width / 8); u < range_end(b, a.width / 8); ++u)
        for (int c = 0; c < kc_o; ++c) push(entry(E_O, u, c));
    p.start[3] = n;
    for (int u = range_begin(b, a.d_ff / 8); u < range_end(b, a.d_ff / 8); ++u) push(entry(E_GU, u, 0));
    p.start[4] = n;
    const int bd = (b + 1) % B;
    for (int u = range_begin(bd, a.width / 8); u < range_end(bd, a.width / 8); ++u)
        for (int c = 0; c < kc_d; ++c) push(entry(E_DOWN, u, c));
    p.start[5] = n;
    p.n = n;
}

// ---- the ring ----

// 16-byte unit u of weight row r (of a chunk whose rows hold `units` units)
// sits at unit swz(u, r): XOR-swizzled within each full group of 8, so that
// the 8 rows of an mma B fragment load hit distinct banks.
__device__ __forceinline__ int swz(int u, int r, int units) { return (u | 7) < units ? (u ^ (r & 7)) : u; }

__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }

// Waits until at most n groups are pending (n is a runtime value; the
// instruction takes an immediate).
__device__ __forceinline__ void cp_async_wait_pending(int n) {
    switch (n) {
        case 0: asm volatile("cp.async.wait_group 0;\n" ::: "memory"); break;
        case 1: asm volatile("cp.async.wait_group 1;\n" ::: "memory"); break;
        case 2: asm volatile("cp.async.wait_group 2;\n" ::: "memory"); break;
        case 3: asm volatile("cp.async.wait_group 3;\n" ::: "memory"); break;
        case 4: asm volatile("cp.async.wait_group 4;\n" ::: "memory"); break;
        case 5: asm volatile("cp.async.wait_group 5;\n" ::: "memory"); break;
        case 6: asm volatile("cp.async.wait_group 6;\n" ::: "memory"); break;
        case 7: asm volatile("cp.async.wait_group 7;\n" ::: "memory"); break;
        case 8: asm volatile("cp.async.wait_group 8;\n" ::: "memory"); break;
        case 9: asm volatile("cp.async.wait_group 9;\n" ::: "memory"); break;
        case 10: asm volatile("cp.async.wait_group 10;\n" ::: "memory"); break;
        case 11: asm volatile("cp.async.wait_group 11;\n" ::: "memory"); break;
        case 12: asm volatile("cp.async.wait_group 12;\n" ::: "memory"); break;
        default: asm volatile("cp.async.wait_group 0;\n" ::: "memory"); break;
    }
}

// f(r, u) for every 16-byte unit u < units of every row r < rows, shared by
// T threads (this one is `tid`), with no division past the first step:
// whole rows a step where T is a multiple of units (256 threads: every
// chunk but the o / down tails; the producer warp: the cache tiles), whole
// steps a row where units is a multiple of T (the producer warp's weight
// rows), else consecutive units stepped by T with a carry.
template <int T, class F>
__device__ __forceinline__ void for_each_unit(int rows, int units, int tid, F&& f) {
    if (T % units == 0) {
        const int per = T / units, r0 = tid / units, u = tid - r0 * units;
#pragma unroll 1
        for (int r = r0; r < rows; r += per) f(r, u);
    } else if (units % T == 0) {
#pragma unroll 1
        for (int r = 0; r < rows; ++r)
#pragma unroll 4
            for (int u = tid; u < units; u += T) f(r, u);
    } else {
        const int step_r = T / units, step_u = T - step_r * units;
        int r = tid / units, u = tid - r * units;
#pragma unroll 1
        while (r < rows) {
            f(r, u);
            u += step_u;
            r += step_r;
            if (u >= units) {
                u -= units;
                ++r;
            }
        }
    }
}

// This thread's share (of T) of the copies of chunk list entry e of `layer`
// into the slot at dst: `rows` rows of `cols` halves, rows [0, 8) from src0
// and the rest from src1 (row stride `stride`); weight rows swizzled (rows
// `cols` apart), cache rows not (rows d + PAD apart), cache rows past the
// split's last zero-filled (never read stale).
template <int T>
__device__ __forceinline__ void copy_chunk(const StackArgs& a, const Plan& p, unsigned e, int layer, __half* dst,
                                           int tid) {
    const int kind = e >> 29;
    const StackLayer& L = a.layers[layer];
    const __half *src0, *src1;
    size_t stride;
    int rows, cols, valid;
    const bool swizzled = kind != E_KV;
    if (kind == E_KV) {
        const int kvh = (e >> 15) & 127, row0 = e & 0x7fff, d = a.head_dim;
        src0 = (((e >> 28) & 1) ? a.v_cache : a.k_cache) + (((size_t)layer * a.kv_heads + kvh) * a.capacity + row0) * d;
        src1 = src0 + (size_t)8 * d;
        stride = d;
        rows = KT;
        cols = d;
        valid = ((e >> 22) & 63) + 1;
    } else {
        const int x = (e >> 13) & 0xffff, sub = e & 0x1fff;
        if (kind == E_O || kind == E_DOWN) {
            const bool o = kind == E_O;
            const int K = o ? p.q_w : a.d_ff, c0 = sub * ES_KCHUNK;
            src0 = src1 = (o ? L.wo : L.w_down) + (size_t)8 * x * K + c0;
            stride = K;
            rows = 8;
            cols = min(ES_KCHUNK, K - c0);
        } else {  // E_QKV: 16 rows; E_GU: gate rows 8x.. and the up rows d_ff + 8x..
            src0 = (kind == E_QKV ? L.wqkv + (size_t)16 * x * a.width : L.w_gate_up + (size_t)8 * x * a.width);
            src1 = src0 + (size_t)(kind == E_QKV ? 8 : a.d_ff) * a.width;
            stride = a.width;
            rows = 16;
            cols = a.width;
        }
        valid = rows;
    }
    const int units = cols / 8, dst_stride = swizzled ? cols : cols + PAD;
    for_each_unit<T>(rows, units, tid, [&](int r, int u) {
        const bool ok = r < valid;
        const __half* src = (r < 8 ? src0 + (size_t)r * stride : src1 + (size_t)(r - 8) * stride) + u * 8;
        cp_async16(dst + r * dst_stride + (swizzled ? swz(u, r, units) : u) * 8, ok ? src : src0, ok);
    });
}

__device__ __forceinline__ __half* slot_at(unsigned char* base, int s) {
    return reinterpret_cast<__half*>(base + (size_t)s * ES_SLOT_BYTES);
}

#ifndef ES_PRODUCER_WARP

// The block's chunks in the order it takes them: layer after layer, each
// layer's list. Every consumer thread copies its share of a chunk when it
// takes the chunk slots - 2 before it (one cp.async group a chunk). The
// positions are counters stepped by one a chunk (no division on the way to
// a copy or a wait).
struct Ring {
    unsigned char* base;
    const unsigned* list;
    int slots, per_layer, layers;
    int layer, next;  // the next chunk to issue: entry `next` of `layer` (layer == layers: past the end)
    int issue_slot;   // its slot
    int take_slot;    // the slot of the next chunk acquire returns

    __device__ Ring(unsigned char* base, const unsigned* list, int slots, int per_layer, int layers)
        : base(base), list(list), slots(slots), per_layer(per_layer), layers(layers),
          layer(per_layer > 0 ? 0 : layers), next(0), issue_slot(0), take_slot(0) {}

    // Copies the next chunk (or nothing past the end) and commits one group,
    // so that the group count always matches the chunk count.
    __device__ __noinline__ void issue(const StackArgs& a, const Plan& p) {
        if (layer < layers) {
            copy_chunk<ES_THREADS>(a, p, list[next], layer, slot_at(base, issue_slot), threadIdx.x);
            if (++next == per_layer) {
                next = 0;
                ++layer;
            }
        }
        if (++issue_slot == slots) issue_slot = 0;
        cp_async_commit();
    }

    // Before the first acquire: the first slots - 2 chunks in flight.
    __device__ void start(const StackArgs& a, const Plan& p) {
        for (int i = 0; i < slots - 2; ++i) issue(a, p);
    }

    // The next chunk (j), with chunk j - 1 still valid: frees slot j - 2 for
    // chunk j + slots - 2, then waits for chunk j.
    __device__ __half* acquire(const StackArgs& a, const Plan& p) {
        consumer_sync();  // every thread is done with slot j - 2
        issue(a, p);
        cp_async_wait_pending(slots - 2);
        consumer_sync();
        __half* s = slot_at(base, take_slot);
        if (++take_slot == slots) take_slot = 0;
        return s;
    }
};

#else  // ES_PRODUCER_WARP

// The same chunks, copied by the producer warp alone: it fills slot after
// slot and signals each slot's `full` mbarrier when its copies have landed
// (cp.async.mbarrier.arrive.noinc, one arrival a lane); the consumer waits
// on `full`, and frees a slot (thread 0 arrives on its `empty` mbarrier)
// when it takes the chunk two after it, as above. The consumer's threads
// issue no copy and wait for no copy group: a chunk costs them one barrier
// and one mbarrier test. mbarrier and cp.async.mbarrier.arrive are sm_80.

__device__ __forceinline__ void mbar_init(unsigned bar, unsigned count) {
    asm volatile("mbarrier.init.shared.b64 [%0], %1;\n" ::"r"(bar), "r"(count) : "memory");
}

__device__ __forceinline__ void mbar_arrive(unsigned bar) {
    asm volatile("{\n .reg .b64 state;\n mbarrier.arrive.shared.b64 state, [%0];\n}\n" ::"r"(bar) : "memory");
}

// Waits until the phase of parity `parity` has completed.
__device__ __forceinline__ void mbar_wait(unsigned bar, int parity) {
    unsigned done;
    do {
        asm volatile(
            "{\n .reg .pred p;\n mbarrier.test_wait.parity.shared.b64 p, [%1], %2;\n selp.u32 %0, 1, 0, p;\n}\n"
            : "=r"(done)
            : "r"(bar), "r"(parity)
            : "memory");
    } while (!done);
}

// Arrives on the mbarrier once this thread's earlier cp.async copies have landed.
__device__ __forceinline__ void mbar_arrive_on_copies(unsigned bar) {
    asm volatile("cp.async.mbarrier.arrive.noinc.shared.b64 [%0];\n" ::"r"(bar) : "memory");
}

struct Ring {
    unsigned char* base;
    unsigned full, empty;  // the slots' mbarriers (shared addresses, 8 bytes apart)
    int slots;
    int take_slot, take_round;  // the next chunk acquire returns: its slot, and how often the ring wrapped before it
    int taken;                  // chunks taken so far, counted up to 2 (from then on one is freed a take)

    __device__ Ring(unsigned char* base, unsigned full, unsigned empty, int slots)
        : base(base), full(full), empty(empty), slots(slots), take_slot(0), take_round(0), taken(0) {}

    __device__ void start(const StackArgs&, const Plan&) {}

    __device__ __half* acquire(const StackArgs&, const Plan&) {
        consumer_sync();  // every consumer thread is done with chunk j - 2 (and with the work area)
        if (taken == 2) {
            // Frees chunk j - 2's slot, two behind this one.
            const int freed = take_slot >= 2 ? take_slot - 2 : take_slot + slots - 2;
            if (threadIdx.x == 0) mbar_arrive(empty + 8 * freed);
        } else {
            ++taken;
        }
        mbar_wait(full + 8 * take_slot, take_round & 1);
        __half* s = slot_at(base, take_slot);
        if (++take_slot == slots) {
            take_slot = 0;
            ++take_round;
        }
        return s;
    }
};

// The producer warp: every chunk of every layer, in the consumer's order.
// A slot's k-th fill (k >= 1) waits for its k-th release. Like the consumer
// above, it waits for the previous kernel once slots - 2 chunks are in
// flight (the weights and the visible cache are constant for the launch).
__device__ void produce(const StackArgs& a, const Plan& p, unsigned char* base, unsigned full, unsigned empty,
                        int slots) {
    const int lane = threadIdx.x & 31;
    int slot = 0, round = 0, issued = 0;
    for (int layer = 0; layer < a.n_layers; ++layer) {
        for (int i = 0; i < p.n; ++i) {
            if (round > 0) mbar_wait(empty + 8 * slot, (round - 1) & 1);
            copy_chunk<32>(a, p, p.list[i], layer, slot_at(base, slot), lane);
            mbar_arrive_on_copies(full + 8 * slot);
            if (++slot == slots) {
                slot = 0;
                ++round;
            }
            if (++issued == slots - 2) wait_for_previous_kernel();
        }
    }
    if (issued < slots - 2) wait_for_previous_kernel();
    cp_async_wait_all();
}

#endif  // ES_PRODUCER_WARP

// ---- the projections ----

__device__ __forceinline__ uint4 ldcg16(const __half* p) {
    return __ldcg(reinterpret_cast<const uint4*>(p));
}

// out rows of tokens t < n_q: h = w * half(x * rsqrt(mean(x^2) + eps)), in
// rmsnorm_f16's order; rows n_q..15 zero. One warp a token. Ends with a barrier.
__device__ void normalize_tokens(const StackArgs& a, const __half* __restrict__ w, __half* hs) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    constexpr int PER_LANE = ES_MAX_WIDTH / 256;
    for (int t = warp; t < ES_MAX_TOKENS; t += ES_WARPS) {
        __half* row = hs + t * ES_HS_STRIDE;
        if (t >= a.n_q) {
            for (int k = lane * 8; k < a.width; k += 256) *reinterpret_cast<uint4*>(row + k) = make_uint4(0, 0, 0, 0);
            continue;
        }
        uint4 v[PER_LANE];
        float s = 0.f;
#pragma unroll
        for (int i = 0; i < PER_LANE; ++i) {
            const int k = lane * 8 + i * 256;
            v[i] = k < a.width ? ldcg16(a.x + (size_t)t * a.width + k) : make_uint4(0, 0, 0, 0);
            const __half2* h = reinterpret_cast<const __half2*>(&v[i]);
#pragma unroll
            for (int j = 0; j < 4; ++j) {
                const float2 f = __half22float2(h[j]);
                s += f.x * f.x + f.y * f.y;
            }
        }
#pragma unroll
        for (int o = 16; o > 0; o >>= 1) s += __shfl_xor_sync(0xffffffffu, s, o);
        const float inv = rsqrtf(s / (float)a.width + a.eps);
#pragma unroll
        for (int i = 0; i < PER_LANE; ++i) {
            const int k = lane * 8 + i * 256;
            if (k >= a.width) continue;
            const uint4 g = __ldg(reinterpret_cast<const uint4*>(w + k));
            __half2* h = reinterpret_cast<__half2*>(&v[i]);
            const __half2* gw = reinterpret_cast<const __half2*>(&g);
#pragma unroll
            for (int j = 0; j < 4; ++j) {
                const float2 f = __half22float2(h[j]);
                h[j] = __hmul2(gw[j], __floats2half2_rn(f.x * inv, f.y * inv));
            }
            *reinterpret_cast<uint4*>(row + k) = v[i];
        }
    }
    consumer_sync();
}

// A warp's share of one chunk's A operand: rows g and g + 8 of its k-steps
// warp / NT + i ES_WARPS / NT, i < 4 (a chunk has at most 4 ES_WARPS / NT
// k-steps of 32: 512 columns for NT = 2, 1024 for NT = 1).
struct AFrag {
    uint4 a[4], b[4];
};

// From shared memory (the normalized x, row stride ES_HS_STRIDE) or,
// A_GLOBAL, from global through L2 (row stride a_stride, rows >= n_q zero),
// columns from `a` on. Global loads are only issued here: the caller may
// compute on an earlier fragment while they are in flight.
template <int NT, bool A_GLOBAL>
__device__ __forceinline__ void load_a(AFrag& f, int cols, const __half* a, size_t a_stride, int n_q) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    const int g = lane >> 2, q = lane & 3;
    constexpr int STEP = ES_WARPS / NT;
    const int nks = cols / 32;
    const __half* ra = A_GLOBAL ? a + (size_t)g * a_stride : a + g * ES_HS_STRIDE;
    const __half* rb = A_GLOBAL ? a + (size_t)(g + 8) * a_stride : a + (g + 8) * ES_HS_STRIDE;
    const bool oka = !A_GLOBAL || g < n_q, okb = !A_GLOBAL || g + 8 < n_q;
    const uint4 z = make_uint4(0, 0, 0, 0);
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const int ks = warp / NT + i * STEP, k = ks * 32 + q * 8;
        const bool in = ks < nks;
        if (A_GLOBAL) {
            f.a[i] = in && oka ? ldcg16(ra + k) : z;
            f.b[i] = in && okb ? ldcg16(rb + k) : z;
        } else {
            f.a[i] = in ? *reinterpret_cast<const uint4*>(ra + k) : z;
            f.b[i] = in ? *reinterpret_cast<const uint4*>(rb + k) : z;
        }
    }
}

// acc (this warp's C fragment, n-tile warp % NT) += A . slot_rows^T over
// the warp's k-steps of the chunk (`cols` columns of swizzled weight rows).
template <int NT>
__device__ __forceinline__ void mma_chunk(float (&acc)[4], const __half* slot, int cols, const AFrag& f) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
    const int g = lane >> 2, q = lane & 3;
    constexpr int STEP = ES_WARPS / NT;
    const int r = (warp % NT) * 8 + g, units = cols / 8, nks = cols / 32;
    const __half* wrow = slot + r * cols;
    uint4 wv[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const int ks = warp / NT + i * STEP;
        wv[i] = ks < nks ? *reinterpret_cast<const uint4*>(wrow + swz(ks * 4 + q, r, units) * 8)
                         : make_uint4(0, 0, 0, 0);
    }
#pragma unroll
    for (int i = 0; i < 4; ++i) {
        const unsigned lo[4] = {f.a[i].x, f.b[i].x, f.a[i].y, f.b[i].y};
        const unsigned hi[4] = {f.a[i].z, f.b[i].z, f.a[i].w, f.b[i].w};
        mma16816(acc, lo, wv[i].x, wv[i].y);
        mma16816(acc, hi, wv[i].z, wv[i].w);
    }
}

// This warp's C fragment (token g: rows 2q, 2q + 1; token g + 8 the same)
// into red[warp][row 0..7][token].
__device__ __forceinline__ void stash_acc(const float (&acc)[4], float* red) {
    const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5, g = lane >> 2, q = lane & 3;
    float* r0 = red + (warp * 8 + 2 * q) * ES_RED_STRIDE;
    float* r1 = r0 + ES_RED_STRIDE;
    r0[g] = acc[0];
    r1[g] = acc[1];
    r0[g + 8] = acc[2];
    r1[g + 8] = acc[3];
}

// Row r of n-tile nt, token t: the sum over that tile's warps, in warp order
// (deterministic).
template <int NT>
__device__ __forceinline__ float reduced(const float* red, int nt, int r, int t) {
    float s = 0.f;
    for (int w = nt; w < ES_WARPS; w += NT) s += red[(w * 8 + r) * ES_RED_STRIDE + t];
    return s;
}

// The unit's 16 weight rows (one ring slot) against the normalized tokens
// hs, the warps' partials stashed in red for `reduced`.
__device__ __forceinline__ void normed_unit(const StackArgs& a, const __half* slot, const __half* hs, float* red) {
    float acc[4] = {0.f, 0.f, 0.f, 0.f};
    AFrag f;
    load_a<2, false>(f, a.width, hs, 0, a.n_q);
    mma_chunk<2>(acc, slot, a.width, f);
    stash_acc(acc, red);
    consumer_sync();
}

// Phase 1: qkv[t][16u + r] for the unit's 16 rows.
__device__ void qkv_unit(const StackArgs& a, const Plan& p, const __half* slot, int u, const __half* hs,
                         float* red) {
    normed_unit(a, slot, hs, red);
    for (int i = threadIdx.x; i < 16 * a.n_q; i += ES_THREADS) {
        const int rr = i % 16, t = i / 16;
        a.qkv[(size_t)t * p.qkv_w + 16 * u + rr] = __float2half_rn(reduced<2>(red, rr / 8, rr % 8, t));
    }
}

// Phase 4: ffn[t][8u + j] = silu(gate) * up for the unit's 8 j.
__device__ void gate_up_unit(const StackArgs& a, const __half* slot, int u, const __half* hs, float* red) {
    normed_unit(a, slot, hs, red);
    for (int i = threadIdx.x; i < 8 * a.n_q; i += ES_THREADS) {
        const int j = i % 8, t = i / 8;
        const float gs = reduced<2>(red, 0, j, t), us = reduced<2>(red, 1, j, t);
        a.ffn[(size_t)t * a.d_ff + 8 * u + j] = __float2half_rn(gs / (1.f + __expf(-gs)) * us);
    }
}

// Phases 3 and 5: x[t][8u + r] += (A . W^T)[t][8u + r] for the unit's 8 rows
// of W, K columns of A in chunks of ES_KCHUNK, rounded once. Each chunk's A
// is loaded (from L2) before its weights are waited for.
__device__ void residual_unit(const StackArgs& a, const Plan& p, Ring& ring, int u, int K, const __half* A,
                              float* red) {
    float acc[4] = {0.f, 0.f, 0.f, 0.f};
#pragma unroll 1
    for (int c0 = 0; c0 < K; c0 += ES_KCHUNK) {
        const int cols = min(ES_KCHUNK, K - c0);
        AFrag f;
        load_a<1, true>(f, cols, A + c0, K, a.n_q);
        mma_chunk<1>(acc, ring.acquire(a, p), cols, f);
    }
    stash_acc(acc, red);
    consumer_sync();
    for (int i = threadIdx.x; i < 8 * a.n_q; i += ES_THREADS) {
        const int r = i % 8, t = i / 8;
        __half* dst = a.x + (size_t)t * a.width + 8 * u + r;
        *dst = __float2half_rn(reduced<1>(red, 0, r, t) + __half2float(__ldcg(dst)));
    }
}

// ---- phase 2: the attention ----

// Item (head h, split s): the split's cache tiles from the ring (4 warps
// take 16 keys of each), the own keys on the last split, the 4 warps'
// states combined into the item's partial; the head's last item merges.
template <int D>
__device__ __noinline__ void attention_item(const StackArgs& a, const Plan& p, Ring& ring, int item,
                                           unsigned char* work, int* flag) {
    const int h = item / a.splits, s = item % a.splits, kvh = h / p.group;
    int kb, ke;
    split_keys(a, p, item, kb, ke);
    const int warp = threadIdx.x >> 5;
    const bool attends = warp < ATT_WARPS;
    const Lane ln;
    const float qk_scale = rsqrtf((float)D) * LOG2E;
    const bool ra_ok = ln.g < a.n_q, rb_ok = ln.g + 8 < a.n_q;
    unsigned qa[D / 16][4];
    WarpAcc<D> acc;
    acc.init();
    if (attends)
        // Through L2: qkv was written by other blocks.
        load_q<D, true>(qa, ra_ok ? a.qkv + (size_t)ln.g * p.qkv_w + (size_t)h * D : nullptr,
                     rb_ok ? a.qkv + (size_t)(ln.g + 8) * p.qkv_w + (size_t)h * D : nullptr);

    // The last split's own keys and values (this launch's data, from qkv,
    // not through the ring), loaded with Q: one L2 round trip for both. The
    // work area is free until the stash.
    __half* ko = reinterpret_cast<__half*>(work);
    __half* vo = ko + 16 * (D + PAD);
    if (s == a.splits - 1) {
        for (int i = threadIdx.x; i < 16 * (D / 8); i += ES_THREADS) {
            const int r = i / (D / 8), c = (i % (D / 8)) * 8;
            const bool ok = r < a.n_q;
            const __half* row = a.qkv + (size_t)r * p.qkv_w;
            const uint4 z = make_uint4(0, 0, 0, 0);
            *reinterpret_cast<uint4*>(ko + r * (D + PAD) + c) =
                ok ? ldcg16(row + (size_t)(a.heads + kvh) * D + c) : z;
            *reinterpret_cast<uint4*>(vo + r * (D + PAD) + c) =
                ok ? ldcg16(row + (size_t)(a.heads + a.kv_heads + kvh) * D + c) : z;
        }
    }

    // The split's cache tiles from the ring, then (last split) the own tile:
    // one call site of the unrolled tile math, so that its code is there once.
    const int tiles = (ke - kb + KT - 1) / KT, own = s == a.splits - 1 ? 1 : 0;
    for (int t = 0; t < tiles + own; ++t) {
        const __half *ks, *vs;
        int lim;  // the last valid key of the warp's 16, or negative
        if (t < tiles) {
            ks = ring.acquire(a, p) + warp * 16 * (D + PAD);
            vs = ring.acquire(a, p) + warp * 16 * (D + PAD);
            lim = ke - kb - t * KT - 1 - warp * 16;
        } else {
            consumer_sync();  // the own tile (stored at the item's start) is visible
            ks = ko;
            vs = vo;
            lim = warp == 0 ? a.n_q - 1 : -1;
        }
        if (attends && lim >= 0)
            attend_slice<D, 16>(acc, qa, ks, vs, ra_ok ? lim : -1, rb_ok ? lim : -1, qk_scale);
    }
    consumer_sync();  // the stash below reuses the own tile's memory

    float* obuf = reinterpret_cast<float*>(work);
    float* mbuf = obuf + ATT_WARPS * 16 * (MAX_D + 4);
    float* lbuf = mbuf + ATT_WARPS * 16;
    if (attends) stash<D>(acc, obuf + warp * 16 * (D + 4), mbuf + warp * 16, lbuf + warp * 16);
    consumer_sync();
    if (a.splits == 1) {  // the head's whole cache was this item's: no partials, no merge
        for (int x = threadIdx.x; x < a.n_q * (D / 4); x += ES_THREADS) {
            const int r = x / (D / 4), c = (x % (D / 4)) * 4;
            float m, l;
            float4 o;
            combine<D, ATT_WARPS>(obuf, mbuf, lbuf, 0, r, c, m, l, o);
            const float inv = 1.f / l;  // l >= 1: the own keys are always there
            const __half2 lo = __floats2half2_rn(o.x * inv, o.y * inv), hi = __floats2half2_rn(o.z * inv, o.w * inv);
            uint2 packed;
            packed.x = *reinterpret_cast<const unsigned*>(&lo);
            packed.y = *reinterpret_cast<const unsigned*>(&hi);
            *reinterpret_cast<uint2*>(a.attn + (size_t)r * p.q_w + (size_t)h * D + c) = packed;
        }
        consumer_sync();  // the work area is reused by the next item
        return;
    }
    for (int x = threadIdx.x; x < a.n_q * (D / 4); x += ES_THREADS) {
        const int r = x / (D / 4), c = (x % (D / 4)) * 4;
        float m, l;
        float4 o;
        combine<D, ATT_WARPS>(obuf, mbuf, lbuf, 0, r, c, m, l, o);
        const size_t pi = (size_t)item * 16 + r;
        *reinterpret_cast<float4*>(a.part_o + pi * D + c) = o;
        if (c == 0) *reinterpret_cast<float2*>(a.part_ml + pi * 2) = make_float2(m, l);
    }
    __threadfence();
    consumer_sync();
    if (threadIdx.x == 0) *flag = atomicAdd(a.done + h, 1) == a.splits - 1;
    consumer_sync();
    if (*flag) {
        __threadfence();
        for (int x = threadIdx.x; x < a.n_q * (D / 4); x += ES_THREADS) {
            const int i = x / (D / 4), c = (x % (D / 4)) * 4;
            float m = NEG_INF;
            for (int sp = 0; sp < a.splits; ++sp)
                m = fmaxf(m, __ldcg(a.part_ml + (((size_t)h * a.splits + sp) * 16 + i) * 2));
            float l = 0.f;
            float4 o = make_float4(0.f, 0.f, 0.f, 0.f);
            for (int sp = 0; sp < a.splits; ++sp) {
                const size_t pi = ((size_t)h * a.splits + sp) * 16 + i;
                const float2 ml = __ldcg(reinterpret_cast<const float2*>(a.part_ml + pi * 2));
                const float f = ml.x == NEG_INF ? 0.f : exp2f(ml.x - m);  // empty splits weigh 0
                const float4 v = __ldcg(reinterpret_cast<const float4*>(a.part_o + pi * D + c));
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
            *reinterpret_cast<uint2*>(a.attn + (size_t)i * p.q_w + (size_t)h * D + c) = packed;
        }
        if (threadIdx.x == 0) a.done[h] = 0;
    }
    consumer_sync();  // *flag is rewritten by the next item
}

// ---- the kernel ----

// grid = B blocks, all resident (cooperative launch, one a SM), block
// ES_BLOCK_THREADS, dynamic shared memory ES_FIXED_BYTES + NS * ES_SLOT_BYTES
// with 3 <= NS <= 14.
extern "C" __global__ void __launch_bounds__(ES_BLOCK_THREADS, 1) ES_KERNEL(const StackArgs a) {
    extern __shared__ __align__(16) unsigned char es_smem[];
    __shared__ Plan plan;
#ifdef ES_PRODUCER_WARP
    __shared__ __align__(8) unsigned long long es_mbar[2 * 14];  // full[14], then empty[14]
    const unsigned full = smem_u32(es_mbar), empty = full + 8 * 14;
#endif
    unsigned dyn;
    asm("mov.u32 %0, %%dynamic_smem_size;\n" : "=r"(dyn));
    const int slots = min(14, dyn > ES_FIXED_BYTES ? (int)((dyn - ES_FIXED_BYTES) / ES_SLOT_BYTES) : 0);
    if (slots < 3 || blockDim.x != ES_BLOCK_THREADS) __trap();  // the host never launches it so
    unsigned char* work = es_smem + (size_t)slots * ES_SLOT_BYTES;
    unsigned* list = reinterpret_cast<unsigned*>(work + ES_WORK_BYTES);
    int* flag = reinterpret_cast<int*>(list + ES_MAX_LIST);

    // The plan reads n_visible before the previous kernel is waited for: it
    // is written by a copy that precedes this launch in stream order, which
    // programmatic launch does not relax (it orders only kernel after kernel).
    if (threadIdx.x == 0) {
        plan.nv = min(max(*a.visible, 0), a.capacity);
        plan.group = a.heads / a.kv_heads;
        plan.qkv_w = (a.heads + 2 * a.kv_heads) * a.head_dim;
        plan.q_w = a.heads * a.head_dim;
        plan.items = a.heads * a.splits;
        plan.list = list;
        build_list(a, plan, list);
#ifdef ES_PRODUCER_WARP
        for (int s = 0; s < slots; ++s) {
            mbar_init(full + 8 * s, 32);  // the producer's lanes, once their copies land
            mbar_init(empty + 8 * s, 1);  // consumer thread 0
        }
#endif
    }
    __syncthreads();
    const Plan p = plan;
    if (a.trace != nullptr && threadIdx.x == 0) {  // the block's start, after the trace's phase stamps
        unsigned long long t;
        asm volatile("mov.u64 %0, %%globaltimer;\n" : "=l"(t));
        a.trace[(size_t)gridDim.x * a.n_layers * 10 + blockIdx.x] = t;
    }
    // The weights and the visible cache are constant for the launch: the
    // first chunks may stream before the previous kernel is waited for.
#ifdef ES_PRODUCER_WARP
    if (threadIdx.x >= ES_THREADS) {  // the producer warp (it waits for the previous kernel itself)
        produce(a, p, es_smem, full, empty, slots);
        return;
    }
    Ring ring(es_smem, full, empty, slots);
#else
    Ring ring(es_smem, p.list, slots, p.n, a.n_layers);
#endif
    ring.start(a, p);
    wait_for_previous_kernel();

    unsigned long long* count = reinterpret_cast<unsigned long long*>(a.barrier + 2);
    const bool counting = a.flags & ES_COUNTING_BARRIER;
    unsigned long long target = 0;
    if (counting && threadIdx.x == 0) target = ld_acquire64(count) / gridDim.x * gridDim.x;
    auto barrier_after = [&](int layer, int phase) {
        stamp(a, layer, phase, 0);
        if (counting) grid_barrier_counting(count, target);
        else grid_barrier(a.barrier);
        stamp(a, layer, phase, 1);
    };

    __half* hs = reinterpret_cast<__half*>(work);
    float* red = reinterpret_cast<float*>(work + ES_HS_BYTES);
    const int b = blockIdx.x, bd = (b + 1) % gridDim.x;
    for (int layer = 0; layer < a.n_layers; ++layer) {
        const StackLayer& L = a.layers[layer];
        normalize_tokens(a, L.attn_norm, hs);
        int q0, q1;
        qkv_range(p.items, p.qkv_w / 16, q0, q1);
        for (int u = q0; u < q1; ++u) qkv_unit(a, p, ring.acquire(a, p), u, hs, red);
        barrier_after(layer, 0);

        for (int i = range_begin(b, p.items); i < range_end(b, p.items); ++i) {
            if (a.head_dim == 128) attention_item<128>(a, p, ring, i, work, flag);
            else if (a.head_dim == 64) attention_item<64>(a, p, ring, i, work, flag);
            else attention_item<32>(a, p, ring, i, work, flag);
        }
        barrier_after(layer, 1);

        for (int u = range_begin(b, a.width / 8); u < range_end(b, a.width / 8); ++u)
            residual_unit(a, p, ring, u, p.q_w, a.attn, red);
        barrier_after(layer, 2);

        normalize_tokens(a, L.ffn_norm, hs);
        for (int u = range_begin(b, a.d_ff / 8); u < range_end(b, a.d_ff / 8); ++u)
            gate_up_unit(a, ring.acquire(a, p), u, hs, red);
        barrier_after(layer, 3);

        for (int u = range_begin(bd, a.width / 8); u < range_end(bd, a.width / 8); ++u)
            residual_unit(a, p, ring, u, a.d_ff, a.ffn, red);
        if (layer + 1 < a.n_layers) {
            barrier_after(layer, 4);
        } else {
            stamp(a, layer, 4, 0);
            stamp(a, layer, 4, 1);
        }
    }
    cp_async_wait_all();
}
