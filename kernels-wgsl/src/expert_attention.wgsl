// The expert's attention: each of the nq query rows of `qkv` (all heads)
// over the concatenated keys [K cache 0 .. n_visible ; own keys of qkv] and
// the values likewise, no mask, n_visible read from a device buffer when the
// work runs (clamped to the capacity). Flash-decoding in two entry points:
//
// expert_split, 128 threads a workgroup, grid (splits + 1, heads): block
//   (s, h), s < splits, takes cache positions [s nv / splits, (s + 1) nv /
//   splits) of kv head h / group; block (splits, h) takes the nq own keys
//   and values from `qkv` (a branch uniform over the workgroup picks the
//   source; one dispatch for both). All NQ queries of head h are
//   staged (pre-scaled, fp32) in workgroup memory as vec4s, rows padded by
//   one vec4 so that threads reading the same dims of different rows hit
//   different banks; keys go in blocks of BK = 12: the block's keys and
//   values are loaded together (coalesced, all loads of a thread
//   independent; zero past the block's end), the keys copied into
//   workgroup memory as fp32, then the scores of
//   every (query, key) pair, 16 bytes of q and of k a step, consecutive
//   threads on consecutive queries of one key; a per-query online softmax
//   in fp32 while the other threads copy the block's values (already in
//   their registers) over the keys;
//   then P.V: thread lid owns dim lid % D of the queries lid / D + G c (G =
//   128 / D), reads each value once for all of them and the queries' P four
//   keys at a time. v4 (session 8): the P.V partials are the named vec4s of
//   `Acc`, updated by straight-line code (v3 kept them in a function-local
//   array indexed in a loop, which a driver that does not unroll naga's
//   loops puts in local memory), and the scores read vec4s (v3: one value,
//   128 steps a score). v5 (session 9): a block's values are fetched with
//   its keys, one DRAM round trip a block instead of two in a row; the
//   queries, the scores and the softmax issue their loads before using
//   them (eight query elements, four vec4 pairs, a query's three vec4s of
//   scores), where v4 waited a round trip a step. NQ and
//   D are pipeline constants, so every loop
//   bound is known when the pipeline is built. It writes unnormalised
//   partials: m (running max), l (sum of exp), o. An empty split writes
//   m = -3e38, l = 0, o = 0.
// expert_merge, one thread per (query, head, dim): the log-sum-exp merge
//   out = sum_s exp(m_s - M) o_s / sum_s exp(m_s - M) l_s, M = max_s m_s,
//   four splits' partials loaded at once (session 9: up to 33 partials
//   with small splits, FASTSLOW_WGPU_SPLIT_KEYS).
//   The own-keys split is never empty, so the denominator is at least 1.
//
// With CAUSAL (a pipeline constant) and `nv_fixed` the same kernels are the
// backbone's short causal attention (up to 16 new rows at positions start
// .. over the cache): the cache part is positions 0 .. start (nv_fixed =
// start), the own keys are the new rows' rotated keys in `qkv`, and own
// query i sees own keys 0 ..= i.
//
// Partials of split s (the own keys: s = splits), head h, query i at
// q = (s heads + h) nq + i: ml[2q] = m, ml[2q + 1] = l, po[q d + j] = o_j.
// Limits: nq <= 16, head_dim <= 128 and a multiple of 4.

struct Params {
    nq: u32,
    heads: u32,
    kv_heads: u32,
    d: u32,
    cap: u32,
    qkv_cols: u32,
    splits: u32,
    scale: f32,
    // The cache positions to attend: u32 max: `visible[0]` (the expert,
    // read when the work runs), else this many (a short causal attention).
    nv_fixed: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<S>;
@group(0) @binding(2) var<storage, read> kcache: array<S>;
@group(0) @binding(3) var<storage, read> vcache: array<S>;
@group(0) @binding(4) var<storage, read> visible: array<u32>;
@group(0) @binding(5) var<storage, read_write> po: array<f32>;
@group(0) @binding(6) var<storage, read_write> ml: array<f32>;
@group(0) @binding(7) var<storage, read_write> out: array<S>;

const WG: u32 = 128u;
const BK: u32 = 12u;
// Vec4s of one block's P row (BK / 4).
const BQ: u32 = 3u;
const NQ_MAX: u32 = 16u;
const NEG: f32 = -3.0e38;
// Row stride of the staged queries, keys and values in vec4s: 128 / 4 + 1,
// so that the rows of one column fall in different banks.
const RS: u32 = 33u;

override NQ: u32 = 10u;
override D: u32 = 128u;
override CAUSAL: u32 = 0u;
// P.V: thread lid owns dim lid % D of queries lid / D + G c, c < NCQ.
override G: u32 = WG / D;
override NCQ: u32 = (NQ + G - 1u) / G;
// Staging: elements of a block a thread copies (at most 12: BK D / WG).
override NE: u32 = (BK * D + WG - 1u) / WG;

// 15.7 KB: within WebGPU's default 16 KB.
var<workgroup> qs4: array<vec4<f32>, 528>; // NQ_MAX * RS, pre-scaled queries
var<workgroup> kv4: array<vec4<f32>, 396>; // BK * RS: the block's keys, then its values
var<workgroup> ss4: array<vec4<f32>, 48>; // NQ_MAX * BQ: scores, then P
var<workgroup> ms: array<f32, NQ_MAX>;
var<workgroup> ls: array<f32, NQ_MAX>;
var<workgroup> als: array<f32, NQ_MAX>;

// Per-slot accumulators of P.V: slot c in component c % 4 of a{c / 4}.
struct Acc {
    a0: vec4<f32>,
    a1: vec4<f32>,
    a2: vec4<f32>,
    a3: vec4<f32>,
}

// Element `idx` of the keys (values) of this block's source: the cache, or
// the own keys of `qkv` (`own` is the same for the whole workgroup).
fn key_at(own: bool, idx: u32) -> S {
    if (own) {
        return qkv[idx];
    }
    return kcache[idx];
}

fn value_at(own: bool, idx: u32) -> S {
    if (own) {
        return qkv[idx];
    }
    return vcache[idx];
}

// A thread's share of one block's keys or values on their way to kv4:
// elements lid + WG c, c < NE (at most 12), as fp32.
struct Staged {
    v0: f32,
    v1: f32,
    v2: f32,
    v3: f32,
    v4: f32,
    v5: f32,
    v6: f32,
    v7: f32,
    v8: f32,
    v9: f32,
    v10: f32,
    v11: f32,
}

// Rows kk < nb of the block from `base + (b0 + kk) stride + j`, keys or
// values, loaded (rows past nb are zero: P is 0 there, and 0 x a stale
// value must not be NaN). Every load is issued before any is used (a loop
// of load-then-store would wait for each load in turn where the driver
// does not unroll it), and a block's values are fetched with its keys
// (v5): one DRAM round trip a block, not one for each.
fn stage_fetch(own: bool, values: bool, base: u32, stride: u32, b0: u32, nb: u32, lid: u32) -> Staged {
    var st = Staged(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    st.v0 = stage_load(own, values, base, stride, b0, nb, lid);
    if (NE > 1u) {
        st.v1 = stage_load(own, values, base, stride, b0, nb, lid + 1u * WG);
    }
    if (NE > 2u) {
        st.v2 = stage_load(own, values, base, stride, b0, nb, lid + 2u * WG);
    }
    if (NE > 3u) {
        st.v3 = stage_load(own, values, base, stride, b0, nb, lid + 3u * WG);
    }
    if (NE > 4u) {
        st.v4 = stage_load(own, values, base, stride, b0, nb, lid + 4u * WG);
    }
    if (NE > 5u) {
        st.v5 = stage_load(own, values, base, stride, b0, nb, lid + 5u * WG);
    }
    if (NE > 6u) {
        st.v6 = stage_load(own, values, base, stride, b0, nb, lid + 6u * WG);
    }
    if (NE > 7u) {
        st.v7 = stage_load(own, values, base, stride, b0, nb, lid + 7u * WG);
    }
    if (NE > 8u) {
        st.v8 = stage_load(own, values, base, stride, b0, nb, lid + 8u * WG);
    }
    if (NE > 9u) {
        st.v9 = stage_load(own, values, base, stride, b0, nb, lid + 9u * WG);
    }
    if (NE > 10u) {
        st.v10 = stage_load(own, values, base, stride, b0, nb, lid + 10u * WG);
    }
    if (NE > 11u) {
        st.v11 = stage_load(own, values, base, stride, b0, nb, lid + 11u * WG);
    }
    return st;
}

// The fetched share into kv4.
fn stage_put(lid: u32, st: Staged) {
    stage_store(lid, st.v0);
    if (NE > 1u) {
        stage_store(lid + 1u * WG, st.v1);
    }
    if (NE > 2u) {
        stage_store(lid + 2u * WG, st.v2);
    }
    if (NE > 3u) {
        stage_store(lid + 3u * WG, st.v3);
    }
    if (NE > 4u) {
        stage_store(lid + 4u * WG, st.v4);
    }
    if (NE > 5u) {
        stage_store(lid + 5u * WG, st.v5);
    }
    if (NE > 6u) {
        stage_store(lid + 6u * WG, st.v6);
    }
    if (NE > 7u) {
        stage_store(lid + 7u * WG, st.v7);
    }
    if (NE > 8u) {
        stage_store(lid + 8u * WG, st.v8);
    }
    if (NE > 9u) {
        stage_store(lid + 9u * WG, st.v9);
    }
    if (NE > 10u) {
        stage_store(lid + 10u * WG, st.v10);
    }
    if (NE > 11u) {
        stage_store(lid + 11u * WG, st.v11);
    }
}

fn stage_load(own: bool, values: bool, base: u32, stride: u32, b0: u32, nb: u32, e: u32) -> f32 {
    let kk = e / D;
    if (kk >= nb) {
        return 0.0;
    }
    let idx = base + (b0 + kk) * stride + e % D;
    if (values) {
        return f32(value_at(own, idx));
    }
    return f32(key_at(own, idx));
}

fn stage_store(e: u32, v: f32) {
    if (e < BK * D) {
        let j = e % D;
        kv4[(e / D) * RS + j / 4u][j % 4u] = v;
    }
}

// Query elements lid + WG (c0 + c), c < 8, of head h into qs4, pre-scaled
// fp32: the eight loads issued before any store.
fn stage_queries(h: u32, lid: u32, c0: u32) {
    let v0 = query_load(h, lid + 0u * WG + c0 * WG);
    let v1 = query_load(h, lid + 1u * WG + c0 * WG);
    let v2 = query_load(h, lid + 2u * WG + c0 * WG);
    let v3 = query_load(h, lid + 3u * WG + c0 * WG);
    let v4 = query_load(h, lid + 4u * WG + c0 * WG);
    let v5 = query_load(h, lid + 5u * WG + c0 * WG);
    let v6 = query_load(h, lid + 6u * WG + c0 * WG);
    let v7 = query_load(h, lid + 7u * WG + c0 * WG);
    query_store(lid + 0u * WG + c0 * WG, v0);
    query_store(lid + 1u * WG + c0 * WG, v1);
    query_store(lid + 2u * WG + c0 * WG, v2);
    query_store(lid + 3u * WG + c0 * WG, v3);
    query_store(lid + 4u * WG + c0 * WG, v4);
    query_store(lid + 5u * WG + c0 * WG, v5);
    query_store(lid + 6u * WG + c0 * WG, v6);
    query_store(lid + 7u * WG + c0 * WG, v7);
}

fn query_load(h: u32, e: u32) -> f32 {
    if (e >= NQ * D) {
        return 0.0;
    }
    return f32(qkv[(e / D) * p.qkv_cols + h * D + e % D]) * p.scale;
}

fn query_store(e: u32, v: f32) {
    if (e < NQ * D) {
        let j = e % D;
        qs4[(e / D) * RS + j / 4u][j % 4u] = v;
    }
}

// q . k of the staged query row at qr and key row at kr (vec4 offsets),
// four vec4 pairs a step with all eight reads issued before any is used
// (one read pair a step waits a workgroup-memory round trip each where the
// driver does not unroll naga's loop), in four partial sums.
fn score(qr: u32, kr: u32) -> f32 {
    let n4 = D / 4u;
    var a0 = 0.0;
    var a1 = 0.0;
    var a2 = 0.0;
    var a3 = 0.0;
    var j4 = 0u;
    for (; j4 + 4u <= n4; j4 += 4u) {
        let q0 = qs4[qr + j4];
        let q1 = qs4[qr + j4 + 1u];
        let q2 = qs4[qr + j4 + 2u];
        let q3 = qs4[qr + j4 + 3u];
        let k0 = kv4[kr + j4];
        let k1 = kv4[kr + j4 + 1u];
        let k2 = kv4[kr + j4 + 2u];
        let k3 = kv4[kr + j4 + 3u];
        a0 += dot(q0, k0);
        a1 += dot(q1, k1);
        a2 += dot(q2, k2);
        a3 += dot(q3, k3);
    }
    for (; j4 < n4; j4++) {
        a0 += dot(qs4[qr + j4], kv4[kr + j4]);
    }
    return (a0 + a1) + (a2 + a3);
}

fn set_p(i: u32, kk: u32, v: f32) {
    ss4[i * BQ + kk / 4u][kk % 4u] = v;
}

// Every slot rescaled by its query's alpha (the block's new maximum).
fn rescale(acc: Acc, qg: u32) -> Acc {
    var a = acc;
    a.a0.x *= als[min(qg, NQ_MAX - 1u)];
    if (NCQ > 1u) {
        a.a0.y *= als[min(qg + 1u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 2u) {
        a.a0.z *= als[min(qg + 2u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 3u) {
        a.a0.w *= als[min(qg + 3u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 4u) {
        a.a1.x *= als[min(qg + 4u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 5u) {
        a.a1.y *= als[min(qg + 5u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 6u) {
        a.a1.z *= als[min(qg + 6u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 7u) {
        a.a1.w *= als[min(qg + 7u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 8u) {
        a.a2.x *= als[min(qg + 8u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 9u) {
        a.a2.y *= als[min(qg + 9u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 10u) {
        a.a2.z *= als[min(qg + 10u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 11u) {
        a.a2.w *= als[min(qg + 11u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 12u) {
        a.a3.x *= als[min(qg + 12u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 13u) {
        a.a3.y *= als[min(qg + 13u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 14u) {
        a.a3.z *= als[min(qg + 14u * G, NQ_MAX - 1u)];
    }
    if (NCQ > 15u) {
        a.a3.w *= als[min(qg + 15u * G, NQ_MAX - 1u)];
    }
    return a;
}

// Every slot plus its query's P (keys 4 kq .. 4 kq + 3) . the values vv of
// those keys at this thread's dim.
fn pv(acc: Acc, qg: u32, kq: u32, vv: vec4<f32>) -> Acc {
    var a = acc;
    a.a0.x += dot(ss4[min(qg, NQ_MAX - 1u) * BQ + kq], vv);
    if (NCQ > 1u) {
        a.a0.y += dot(ss4[min(qg + 1u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 2u) {
        a.a0.z += dot(ss4[min(qg + 2u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 3u) {
        a.a0.w += dot(ss4[min(qg + 3u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 4u) {
        a.a1.x += dot(ss4[min(qg + 4u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 5u) {
        a.a1.y += dot(ss4[min(qg + 5u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 6u) {
        a.a1.z += dot(ss4[min(qg + 6u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 7u) {
        a.a1.w += dot(ss4[min(qg + 7u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 8u) {
        a.a2.x += dot(ss4[min(qg + 8u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 9u) {
        a.a2.y += dot(ss4[min(qg + 9u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 10u) {
        a.a2.z += dot(ss4[min(qg + 10u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 11u) {
        a.a2.w += dot(ss4[min(qg + 11u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 12u) {
        a.a3.x += dot(ss4[min(qg + 12u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 13u) {
        a.a3.y += dot(ss4[min(qg + 13u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 14u) {
        a.a3.z += dot(ss4[min(qg + 14u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    if (NCQ > 15u) {
        a.a3.w += dot(ss4[min(qg + 15u * G, NQ_MAX - 1u) * BQ + kq], vv);
    }
    return a;
}

fn store_o(q0: u32, i: u32, j: u32, v: f32) {
    if (i < NQ) {
        po[(q0 + i) * D + j] = v;
    }
}

// Limits: NQ <= 16, D <= 128 and a multiple of 4.
@compute @workgroup_size(128)
fn expert_split(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let h = wid.y;
    let g = h / (p.heads / p.kv_heads);
    let s = wid.x;
    let own = s == p.splits;
    // Key p, dim j of kv head g at kb0 + p * key_stride + j (vb0: values).
    var k0 = 0u;
    var k1 = NQ;
    var kb0 = (p.heads + g) * D;
    var vb0 = (p.heads + p.kv_heads + g) * D;
    var key_stride = p.qkv_cols;
    if (!own) {
        var nv = p.nv_fixed;
        if (nv == 0xffffffffu) {
            nv = visible[0];
        }
        nv = min(nv, p.cap);
        k0 = s * nv / p.splits;
        k1 = (s + 1u) * nv / p.splits;
        kb0 = g * p.cap * D;
        vb0 = kb0;
        key_stride = D;
    }

    // The queries, eight elements a thread at a time (loads first).
    stage_queries(h, lid, 0u);
    if (NQ * D > 8u * WG) {
        stage_queries(h, lid, 8u);
    }
    if (lid < NQ_MAX) {
        ms[lid] = NEG;
        ls[lid] = 0.0;
    }

    let j = lid % D;
    let qg = lid / D;
    let owner = lid < G * D;
    var acc = Acc(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var b0 = k0; b0 < k1; b0 += BK) {
        let nb = min(BK, k1 - b0);
        let keys = stage_fetch(own, false, kb0, key_stride, b0, nb, lid);
        let vals = stage_fetch(own, true, vb0, key_stride, b0, nb, lid);
        stage_put(lid, keys);
        workgroupBarrier();
        // Scores of every (query, key) pair of the block, 16 bytes a read:
        // consecutive threads on consecutive queries of one key.
        for (var e = lid; e < NQ * BK; e += WG) {
            let i = e % NQ;
            let kk = e / NQ;
            var sc = NEG;
            // CAUSAL: own query i sees own keys 0 ..= i (rows of a short
            // causal attention whose cache part is the positions before them).
            let masked = CAUSAL != 0u && own && b0 + kk > i;
            if (kk < nb && !masked) {
                sc = score(i * RS, kk * RS);
            }
            set_p(i, kk, sc);
        }
        workgroupBarrier();
        // Online softmax, one thread per query; then everyone puts the
        // block's values (fetched with its keys) where its keys were.
        // A query's BK = 12 scores are its BQ = 3 vec4s of ss4, read at
        // once; the scores of keys past nb (and masked ones) are NEG, so
        // they leave the maximum alone, and P is 0 there.
        if (lid < NQ) {
            let i = lid;
            let r = i * BQ;
            let s0 = ss4[r];
            let s1 = ss4[r + 1u];
            let s2 = ss4[r + 2u];
            let m4 = max(max(s0, s1), s2);
            let m_new = max(ms[i], max(max(m4.x, m4.y), max(m4.z, m4.w)));
            let alpha = exp(ms[i] - m_new);
            let mv = vec4<f32>(m_new);
            let e0 = select(vec4<f32>(0.0), exp(s0 - mv), vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(nb));
            let e1 = select(vec4<f32>(0.0), exp(s1 - mv), vec4<u32>(4u, 5u, 6u, 7u) < vec4<u32>(nb));
            let e2 = select(vec4<f32>(0.0), exp(s2 - mv), vec4<u32>(8u, 9u, 10u, 11u) < vec4<u32>(nb));
            ss4[r] = e0;
            ss4[r + 1u] = e1;
            ss4[r + 2u] = e2;
            ls[i] = ls[i] * alpha + dot(e0 + e1 + e2, vec4<f32>(1.0));
            ms[i] = m_new;
            als[i] = alpha;
        }
        stage_put(lid, vals);
        workgroupBarrier();
        // P.V: one value read a key for all of the thread's queries.
        if (owner) {
            acc = rescale(acc, qg);
            for (var kq = 0u; kq < BQ; kq++) {
                let r = 4u * kq * RS;
                let c = j / 4u;
                let vv = vec4<f32>(
                    kv4[r + c][j % 4u],
                    kv4[r + RS + c][j % 4u],
                    kv4[r + 2u * RS + c][j % 4u],
                    kv4[r + 3u * RS + c][j % 4u],
                );
                acc = pv(acc, qg, kq, vv);
            }
        }
        workgroupBarrier();
    }

    let q0 = (s * p.heads + h) * NQ;
    if (owner) {
        let a = acc;
        store_o(q0, qg, j, a.a0.x);
        if (NCQ > 1u) {
            store_o(q0, qg + 1u * G, j, a.a0.y);
        }
        if (NCQ > 2u) {
            store_o(q0, qg + 2u * G, j, a.a0.z);
        }
        if (NCQ > 3u) {
            store_o(q0, qg + 3u * G, j, a.a0.w);
        }
        if (NCQ > 4u) {
            store_o(q0, qg + 4u * G, j, a.a1.x);
        }
        if (NCQ > 5u) {
            store_o(q0, qg + 5u * G, j, a.a1.y);
        }
        if (NCQ > 6u) {
            store_o(q0, qg + 6u * G, j, a.a1.z);
        }
        if (NCQ > 7u) {
            store_o(q0, qg + 7u * G, j, a.a1.w);
        }
        if (NCQ > 8u) {
            store_o(q0, qg + 8u * G, j, a.a2.x);
        }
        if (NCQ > 9u) {
            store_o(q0, qg + 9u * G, j, a.a2.y);
        }
        if (NCQ > 10u) {
            store_o(q0, qg + 10u * G, j, a.a2.z);
        }
        if (NCQ > 11u) {
            store_o(q0, qg + 11u * G, j, a.a2.w);
        }
        if (NCQ > 12u) {
            store_o(q0, qg + 12u * G, j, a.a3.x);
        }
        if (NCQ > 13u) {
            store_o(q0, qg + 13u * G, j, a.a3.y);
        }
        if (NCQ > 14u) {
            store_o(q0, qg + 14u * G, j, a.a3.z);
        }
        if (NCQ > 15u) {
            store_o(q0, qg + 15u * G, j, a.a3.w);
        }
    }
    if (lid < NQ) {
        ml[2u * (q0 + lid)] = ms[lid];
        ml[2u * (q0 + lid) + 1u] = ls[lid];
    }
}

@compute @workgroup_size(128)
fn expert_merge(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = (wid.x + wid.y * nwg.x) * WG + lid;
    let d = p.d;
    if (idx >= p.nq * p.heads * d) {
        return;
    }
    let j = idx % d;
    let h = (idx / d) % p.heads;
    let i = idx / (d * p.heads);
    // The partials four splits a step, all loads of a step issued before
    // any is used (a loop of one load a step waits a round trip a split
    // where the driver does not unroll it), added in split order.
    let parts = p.splits + 1u;
    var big = NEG;
    for (var s = 0u; s < parts; s += 4u) {
        let m0 = merge_m(s, parts, h, i);
        let m1 = merge_m(s + 1u, parts, h, i);
        let m2 = merge_m(s + 2u, parts, h, i);
        let m3 = merge_m(s + 3u, parts, h, i);
        big = max(max(big, max(m0, m1)), max(m2, m3));
    }
    var num = 0.0;
    var den = 0.0;
    for (var s = 0u; s < parts; s += 4u) {
        let t0 = merge_term(s, parts, h, i, j, big);
        let t1 = merge_term(s + 1u, parts, h, i, j, big);
        let t2 = merge_term(s + 2u, parts, h, i, j, big);
        let t3 = merge_term(s + 3u, parts, h, i, j, big);
        num += t0.x;
        den += t0.y;
        num += t1.x;
        den += t1.y;
        num += t2.x;
        den += t2.y;
        num += t3.x;
        den += t3.y;
    }
    out[i * p.heads * d + h * d + j] = S(num / den);
}

// Split s's running max for query i of head h (NEG past the last split).
fn merge_m(s: u32, parts: u32, h: u32, i: u32) -> f32 {
    if (s >= parts) {
        return NEG;
    }
    return ml[2u * ((s * p.heads + h) * p.nq + i)];
}

// Split s's (weighted o_j, weighted l) against the overall max `big`;
// (0, 0) for an empty split or past the last.
fn merge_term(s: u32, parts: u32, h: u32, i: u32, j: u32, big: f32) -> vec2<f32> {
    if (s >= parts) {
        return vec2<f32>(0.0);
    }
    let q = (s * p.heads + h) * p.nq + i;
    let m = ml[2u * q];
    let l = ml[2u * q + 1u];
    let o = po[q * p.d + j];
    if (l > 0.0) {
        let wgt = exp(m - big);
        return vec2<f32>(wgt * o, wgt * l);
    }
    return vec2<f32>(0.0);
}
