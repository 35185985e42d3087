// Attention by row: one workgroup of WG threads per ROWS consecutive
// query rows of one query head, over all of the rows' keys, with no split
// and so no merge (one dispatch, `row_attention`); or, for the expert over
// a long cache, per (row, head, split) over an even share of the keys,
// writing partials for the split attention's merge (`row_attention_split`,
// `FASTSLOW_WGPU_ROW_SPLIT_KEYS`: a workgroup's chain of blocks one block
// long where the cache takes several). ROWS (1 or 2) and WG (128, 256 or 512)
// are constants the host puts before this text (`shaders::ROW_ATTENTION`,
// `ROW_ATTENTION_PAIRS`, `ROW_ATTENTION_256`, `ROW_ATTENTION_512`). Two
// users:
//
//   the backbone's causal attention (causal = 1, own = 0): row r at
//     absolute position start + r sees cache positions 0 ..= start + r
//     (its own key already appended by rope_kv_append);
//   the expert (causal = 0, start = u32 max): each of the nq query rows
//     sees cache positions 0 .. visible[0] (read when the work runs,
//     clamped to the capacity), then the nq own keys and values of `qkv`
//     (own = nq), no mask.
//
// Grouped heads: query head h reads kv head h / (heads / kv_heads). The
// cache is `[kv_head][position][d]`; `qkv` rows are `[q heads; k heads; v
// heads]`, each head d values.
//
// Why this shape (docs/kernels/wgsl.md, sessions 12 and 16): the kernels
// before it read a key with one thread, eight 2-byte loads at a time (16
// dependent round trips for d = 128), and the split one needs a second
// dispatch to merge. Here a key row is TPK = d / VW loads of V (the
// prelude's load type: 8 halves, 4 floats or 1 value), read by TPK
// consecutive threads: thread (kp, s) = (lid / TPK, lid % TPK) takes slice
// s of keys kp, kp + KPP, ... (KPP = WG / TPK keys a pass), NP = min(LOADS,
// TPK, MAX_LOADS) passes a block of KB = NP KPP <= WG keys (LOADS: 16, or 8
// or 4 by the host's choice), every load of a block issued before any is
// used: one round trip a block for its keys and one for its values (the
// latter in flight during the softmax). Every loaded key and value serves the
// workgroup's ROWS rows: with one row a workgroup the expert's 10 queries
// read their head's keys 10 times from L2; two rows halve that, but were
// slower on the H200 (session 16: the re-reads are not the bound), so one
// row is the default. A wider workgroup (WG 256 or 512) takes a block of
// 2 or 4 times the keys: fewer blocks in turn, so a shorter chain of
// round trips and barriers for the same keys (session 17). Per block:
//   1. each thread's partial dots of its slice with each row's q (staged
//      in fp32, pre-scaled) into `part` (row stride TPK + 1: no bank
//      conflicts);
//   2. threads lid < KB sum key lid's TPK partials for each row: its
//      scores; an online softmax a row in fp32 (`wg_max`, `wg_sum`: the
//      reduction prelude);
//   3. P.V: each thread adds p[row][key] times its slice of the key's value
//      for its keys, rescaled by the row's alpha, in fp32.
// With LATE_SUM = 1 (a pipeline constant, `FASTSLOW_WGPU_ROW_LATE_SUM`) the
// softmax's sum is not reduced a block: thread lid keeps its own keys'
// share, rescaled by the same alpha (one running max for the workgroup), and
// the shares are summed once after the last block; a block then waits at 4
// barriers, not 6 (the max's closing one and the sum's two replaced by the
// one that publishes P).
// With SHUFFLED = 1 (`FASTSLOW_WGPU_ROW_SHUFFLE`; the host sets it only
// with subgroups, and where a key row's TPK threads fit the adapter's
// least subgroup size and 16 lanes; one row or two a workgroup, each row
// its own scatter, max and P.V over the same loads) a block needs neither `part` nor
// `ps`: a reduce-scatter of the TPK lanes of each key group
// (`scatter_scores`, 8 + 4 + 2 + 1 shuffles at 16) leaves lane s with the
// score of the group's pass-s key, the max is one `wg_max` (the block's
// only two barriers), each thread takes its keys' P from its group's lanes
// (`group_p`), and the sum is the late one. Assumes a subgroup holds
// consecutive invocations from a multiple of its size, as the skinny
// projections' shuffles do.
// With PIPELINE = 1 (`FASTSLOW_WGPU_ROW_PIPELINE`) a block's keys were
// loaded during the block before it (right after that block's values), so
// only the first block waits for its keys: the chain of a block is its
// values' round trip and its barriers, not both round trips. The next
// keys' registers are live through the softmax and P.V (16 more loads a
// thread at most).
// At the end the KPP key subsets' sums are added in workgroup memory (in
// `part`, free by then). Keys past a row's last are read clamped to the
// workgroup's last (a valid row) and weigh 0, so a poisoned cache past the
// keys cannot leak in; a row past the last query loads nothing of its own
// and writes nothing.
// Limits: d divides 128, VW divides d (the host falls back to the scalar
// load otherwise), nq <= 16 with own keys; workgroup memory 10 KB at one
// row and 128 threads, 20 KB at two rows or 256 threads, 23 KB at 512
// (`gpu::row_attention_workgroup_bytes`: the host takes a shape only where
// the adapter allows it).

struct Params {
    heads: u32,
    kv_heads: u32,
    d: u32,
    cap: u32,
    // Values a `qkv` row.
    qkv_cols: u32,
    scale: f32,
    // Cache positions: `start` (u32 max: visible[0]), plus row + 1 when causal.
    start: u32,
    causal: u32,
    // Own keys and values of `qkv` after the cache part (0: none).
    own: u32,
    // Query rows.
    rows: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<V>;
@group(0) @binding(2) var<storage, read> kc: array<V>;
@group(0) @binding(3) var<storage, read> vc: array<V>;
@group(0) @binding(4) var<storage, read> visible: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<S>;
// The split entry's partials (`row_attention_split`), as the split expert
// attention's: o, then m and l.
@group(0) @binding(6) var<storage, read_write> po: array<f32>;
@group(0) @binding(7) var<storage, read_write> ml: array<f32>;

// The most loads a thread issues for a block (4, 8 or 16): NP = min(LOADS,
// TPK); fewer keys a block, fewer values held at once.
override LOADS: u32 = 16u;
// 1: the softmax's sum once at the end, not a block (see the header).
override LATE_SUM: u32 = 0u;
// 1: a block's scores and P by subgroup shuffles (see the header); the
// sum late, TPK lanes within a subgroup.
override SHUFFLED: u32 = 0u;
// 1: the next block's keys are loaded with this block's values, in flight
// during this block's softmax and P.V (see the header).
override PIPELINE: u32 = 0u;
const NEG: f32 = -3.0e38;
// One row's share of `part`: KB x (TPK + 1) partial dots, KB = NP WG /
// TPK, NP = min(LOADS, TPK, MAX_LOADS): at most (MAX_LOADS + 1) WG (at TPK
// = MAX_LOADS). MAX_LOADS (16, or 8 at 512 threads: 23 KB, not 39) comes
// with the shape constants.
const PART: u32 = (MAX_LOADS + 1u) * WG;
// One row's staged query: d values, zero past d (a slice reads 8).
const QS: u32 = 136u;

var<workgroup> qs: array<f32, QS * ROWS>; // pre-scaled query values, a row's at r QS
var<workgroup> part: array<f32, PART * ROWS>; // partial dots, a row's at r PART; at the end its KPP x d sums
var<workgroup> ps: array<f32, WG * ROWS>; // the block's P, a row's at r WG

// Where a row's keys are: `nc` cache positions, then the own keys.
struct Keys {
    nc: u32,
    nk: u32,
    cache_base: u32, // load index of kv head g's position 0
    own_k: u32, // load index of own key 0 of kv head g (own value: + kv_heads dv)
    row_v: u32, // loads a qkv row
    dv: u32, // loads a head row
}

// Load s of key kk's row (clamped to the last key): the cache's or the
// row's own (`values`: the value row instead).
fn key_load(ks: Keys, kk_in: u32, s: u32, values: bool) -> V {
    let kk = min(kk_in, ks.nk - 1u);
    if (kk < ks.nc) {
        let i = ks.cache_base + kk * ks.dv + s;
        if (values) {
            return vc[i];
        }
        return kc[i];
    }
    var i = ks.own_k + (kk - ks.nc) * ks.row_v + s;
    if (values) {
        i += p.kv_heads * ks.dv;
    }
    return qkv[i];
}

// A block's keys (or values) for thread (kp, s): NP loads, all issued
// before any is used.
struct Loads {
    v0: V,
    v1: V,
    v2: V,
    v3: V,
    v4: V,
    v5: V,
    v6: V,
    v7: V,
    v8: V,
    v9: V,
    v10: V,
    v11: V,
    v12: V,
    v13: V,
    v14: V,
    v15: V,
}

fn block_loads(ks: Keys, b0: u32, kp: u32, s: u32, kpp: u32, np: u32, values: bool) -> Loads {
    let b = b0 + kp;
    let v0 = key_load(ks, b, s, values);
    var r = Loads(v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0);
    if (np > 1u) {
        r.v1 = key_load(ks, b + kpp, s, values);
    }
    if (np > 2u) {
        r.v2 = key_load(ks, b + 2u * kpp, s, values);
        r.v3 = key_load(ks, b + 3u * kpp, s, values);
    }
    if (np > 4u) {
        r.v4 = key_load(ks, b + 4u * kpp, s, values);
        r.v5 = key_load(ks, b + 5u * kpp, s, values);
        r.v6 = key_load(ks, b + 6u * kpp, s, values);
        r.v7 = key_load(ks, b + 7u * kpp, s, values);
    }
    if (np > 8u) {
        r.v8 = key_load(ks, b + 8u * kpp, s, values);
        r.v9 = key_load(ks, b + 9u * kpp, s, values);
        r.v10 = key_load(ks, b + 10u * kpp, s, values);
        r.v11 = key_load(ks, b + 11u * kpp, s, values);
        r.v12 = key_load(ks, b + 12u * kpp, s, values);
        r.v13 = key_load(ks, b + 13u * kpp, s, values);
        r.v14 = key_load(ks, b + 14u * kpp, s, values);
        r.v15 = key_load(ks, b + 15u * kpp, s, values);
    }
    return r;
}

// A value for each of thread (kp, s)'s block keys i KPP + kp in d{i}, i <
// NP (zero past): their partial dots with a row's query, or their P.
struct Dots {
    d0: f32,
    d1: f32,
    d2: f32,
    d3: f32,
    d4: f32,
    d5: f32,
    d6: f32,
    d7: f32,
    d8: f32,
    d9: f32,
    d10: f32,
    d11: f32,
    d12: f32,
    d13: f32,
    d14: f32,
    d15: f32,
}

fn kdot(qlo: vec4<f32>, qhi: vec4<f32>, k: V) -> f32 {
    return dot(qlo, vlo(k)) + dot(qhi, vhi(k));
}

// The partial dots of the thread's slice of keys `k` with row r's query.
fn block_partials(r: u32, k: Loads, s: u32, np: u32) -> Dots {
    let q = r * QS + s * VW;
    let qlo = vec4<f32>(qs[q], qs[q + 1u], qs[q + 2u], qs[q + 3u]);
    let qhi = vec4<f32>(qs[q + 4u], qs[q + 5u], qs[q + 6u], qs[q + 7u]);
    var d = Dots(kdot(qlo, qhi, k.v0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (np > 1u) {
        d.d1 = kdot(qlo, qhi, k.v1);
    }
    if (np > 2u) {
        d.d2 = kdot(qlo, qhi, k.v2);
        d.d3 = kdot(qlo, qhi, k.v3);
    }
    if (np > 4u) {
        d.d4 = kdot(qlo, qhi, k.v4);
        d.d5 = kdot(qlo, qhi, k.v5);
        d.d6 = kdot(qlo, qhi, k.v6);
        d.d7 = kdot(qlo, qhi, k.v7);
    }
    if (np > 8u) {
        d.d8 = kdot(qlo, qhi, k.v8);
        d.d9 = kdot(qlo, qhi, k.v9);
        d.d10 = kdot(qlo, qhi, k.v10);
        d.d11 = kdot(qlo, qhi, k.v11);
        d.d12 = kdot(qlo, qhi, k.v12);
        d.d13 = kdot(qlo, qhi, k.v13);
        d.d14 = kdot(qlo, qhi, k.v14);
        d.d15 = kdot(qlo, qhi, k.v15);
    }
    return d;
}

// The same dots for row r into `part`: key i KPP + kp of the block at row
// (i KPP + kp) (TPK + 1) of the row's share.
fn block_dots(r: u32, k: Loads, kp: u32, s: u32, kpp: u32, np: u32, tpk: u32) {
    let d = block_partials(r, k, s, np);
    let rs = tpk + 1u;
    let at = r * PART + kp * rs + s;
    let step = kpp * rs;
    part[at] = d.d0;
    if (np > 1u) {
        part[at + step] = d.d1;
    }
    if (np > 2u) {
        part[at + 2u * step] = d.d2;
        part[at + 3u * step] = d.d3;
    }
    if (np > 4u) {
        part[at + 4u * step] = d.d4;
        part[at + 5u * step] = d.d5;
        part[at + 6u * step] = d.d6;
        part[at + 7u * step] = d.d7;
    }
    if (np > 8u) {
        part[at + 8u * step] = d.d8;
        part[at + 9u * step] = d.d9;
        part[at + 10u * step] = d.d10;
        part[at + 11u * step] = d.d11;
        part[at + 12u * step] = d.d12;
        part[at + 13u * step] = d.d13;
        part[at + 14u * step] = d.d14;
        part[at + 15u * step] = d.d15;
    }
}

// Key `lid` of the block's score for row r: its tpk partials, four at a time.
fn key_score(r: u32, lid: u32, tpk: u32) -> f32 {
    let base = r * PART + lid * (tpk + 1u);
    var a0 = 0.0;
    var a1 = 0.0;
    var a2 = 0.0;
    var a3 = 0.0;
    var s = 0u;
    for (; s + 4u <= tpk; s += 4u) {
        let v0 = part[base + s];
        let v1 = part[base + s + 1u];
        let v2 = part[base + s + 2u];
        let v3 = part[base + s + 3u];
        a0 += v0;
        a1 += v1;
        a2 += v2;
        a3 += v3;
    }
    for (; s < tpk; s++) {
        a0 += part[base + s];
    }
    return (a0 + a1) + (a2 + a3);
}

// A thread's running P.V for one row: its slice's VW dims in lo (0..3) and
// hi (4..7).
struct Out {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

fn pv(o: Out, pk: f32, v: V) -> Out {
    return Out(o.lo + pk * vlo(v), o.hi + pk * vhi(v));
}

// The block's P of row r for thread (kp, s)'s keys i KPP + kp, i < NP,
// from `ps`.
fn block_p(r: u32, kp: u32, kpp: u32, np: u32) -> Dots {
    let pr = r * WG + kp;
    var p = Dots(ps[pr], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (np > 1u) {
        p.d1 = ps[pr + kpp];
    }
    if (np > 2u) {
        p.d2 = ps[pr + 2u * kpp];
        p.d3 = ps[pr + 3u * kpp];
    }
    if (np > 4u) {
        p.d4 = ps[pr + 4u * kpp];
        p.d5 = ps[pr + 5u * kpp];
        p.d6 = ps[pr + 6u * kpp];
        p.d7 = ps[pr + 7u * kpp];
    }
    if (np > 8u) {
        p.d8 = ps[pr + 8u * kpp];
        p.d9 = ps[pr + 9u * kpp];
        p.d10 = ps[pr + 10u * kpp];
        p.d11 = ps[pr + 11u * kpp];
        p.d12 = ps[pr + 12u * kpp];
        p.d13 = ps[pr + 13u * kpp];
        p.d14 = ps[pr + 14u * kpp];
        p.d15 = ps[pr + 15u * kpp];
    }
    return p;
}

// o rescaled by alpha plus the P of the thread's keys (`pk`: from
// `block_p`, or from its group's lanes with SHUFFLED) times its values.
fn block_pv(o_in: Out, alpha: f32, vs: Loads, pk: Dots, np: u32) -> Out {
    var o = Out(o_in.lo * alpha, o_in.hi * alpha);
    o = pv(o, pk.d0, vs.v0);
    if (np > 1u) {
        o = pv(o, pk.d1, vs.v1);
    }
    if (np > 2u) {
        o = pv(o, pk.d2, vs.v2);
        o = pv(o, pk.d3, vs.v3);
    }
    if (np > 4u) {
        o = pv(o, pk.d4, vs.v4);
        o = pv(o, pk.d5, vs.v5);
        o = pv(o, pk.d6, vs.v6);
        o = pv(o, pk.d7, vs.v7);
    }
    if (np > 8u) {
        o = pv(o, pk.d8, vs.v8);
        o = pv(o, pk.d9, vs.v9);
        o = pv(o, pk.d10, vs.v10);
        o = pv(o, pk.d11, vs.v11);
        o = pv(o, pk.d12, vs.v12);
        o = pv(o, pk.d13, vs.v13);
        o = pv(o, pk.d14, vs.v14);
        o = pv(o, pk.d15, vs.v15);
    }
    return o;
}

// One step of the reduce-scatter: the lane whose bit `m` is set keeps the
// upper of a pair (lo, up) and sends the lower, its partner the opposite;
// each adds what it keeps to what its partner sent.
fn halve(lo: f32, up: f32, upper: bool, m: u32) -> f32 {
    let keep = select(lo, up, upper);
    let send = select(up, lo, upper);
    return keep + lanes_xor(send, m);
}

// The reduce-scatter of the TPK lanes of a key group (tpk: 1 to 16, a
// power of two): lane s ends with the sum over the group of d{s}, the
// score of key s KPP + kp (8 + 4 + 2 + 1 shuffles at 16 lanes).
fn scatter_scores(d_in: Dots, s: u32, tpk: u32) -> f32 {
    var d = d_in;
    if (tpk >= 16u) {
        let u = (s & 8u) != 0u;
        d.d0 = halve(d.d0, d.d8, u, 8u);
        d.d1 = halve(d.d1, d.d9, u, 8u);
        d.d2 = halve(d.d2, d.d10, u, 8u);
        d.d3 = halve(d.d3, d.d11, u, 8u);
        d.d4 = halve(d.d4, d.d12, u, 8u);
        d.d5 = halve(d.d5, d.d13, u, 8u);
        d.d6 = halve(d.d6, d.d14, u, 8u);
        d.d7 = halve(d.d7, d.d15, u, 8u);
    }
    if (tpk >= 8u) {
        let u = (s & 4u) != 0u;
        d.d0 = halve(d.d0, d.d4, u, 4u);
        d.d1 = halve(d.d1, d.d5, u, 4u);
        d.d2 = halve(d.d2, d.d6, u, 4u);
        d.d3 = halve(d.d3, d.d7, u, 4u);
    }
    if (tpk >= 4u) {
        let u = (s & 2u) != 0u;
        d.d0 = halve(d.d0, d.d2, u, 2u);
        d.d1 = halve(d.d1, d.d3, u, 2u);
    }
    if (tpk >= 2u) {
        d.d0 = halve(d.d0, d.d1, (s & 1u) != 0u, 1u);
    }
    return d.d0;
}

// The P of the group's keys i KPP + kp, i < NP (lane i of the group holds
// key i's), by shuffles from the group's first lane `base`.
fn group_p(pk: f32, base: u32, np: u32) -> Dots {
    var p = Dots(lanes_shuffle(pk, base), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (np > 1u) {
        p.d1 = lanes_shuffle(pk, base + 1u);
    }
    if (np > 2u) {
        p.d2 = lanes_shuffle(pk, base + 2u);
        p.d3 = lanes_shuffle(pk, base + 3u);
    }
    if (np > 4u) {
        p.d4 = lanes_shuffle(pk, base + 4u);
        p.d5 = lanes_shuffle(pk, base + 5u);
        p.d6 = lanes_shuffle(pk, base + 6u);
        p.d7 = lanes_shuffle(pk, base + 7u);
    }
    if (np > 8u) {
        p.d8 = lanes_shuffle(pk, base + 8u);
        p.d9 = lanes_shuffle(pk, base + 9u);
        p.d10 = lanes_shuffle(pk, base + 10u);
        p.d11 = lanes_shuffle(pk, base + 11u);
        p.d12 = lanes_shuffle(pk, base + 12u);
        p.d13 = lanes_shuffle(pk, base + 13u);
        p.d14 = lanes_shuffle(pk, base + 14u);
        p.d15 = lanes_shuffle(pk, base + 15u);
    }
    return p;
}

// A row's running softmax: its max, this thread's share of the sum (the
// late sum), its P.V.
struct Running {
    m: f32,
    l: f32,
    o: Out,
}

// One shuffled block of one row: the block's max of the scores (`sum`:
// this lane's key's, where `visible_key`) by wg_max, this lane's P, and
// every thread's P.V over its keys with the P from its group's lanes.
fn shuffled_step(r: Running, sum: f32, visible_key: bool, vs: Loads, lid: u32, ln: Lanes, s: u32, np: u32) -> Running {
    var sc = NEG;
    if (visible_key) {
        sc = sum;
    }
    let m_new = max(r.m, wg_max(lid, ln, sc));
    let alpha = exp(r.m - m_new);
    var pk = 0.0;
    if (visible_key) {
        pk = exp(sc - m_new);
    }
    let pg = group_p(pk, lane_index(ln) - s, np);
    return Running(m_new, r.l * alpha + pk, block_pv(r.o, alpha, vs, pg, np));
}

// Cache positions row `row` sees.
fn cache_keys(row: u32) -> u32 {
    var nc = p.start;
    if (nc == 0xffffffffu) {
        nc = visible[0];
    }
    if (p.causal != 0u) {
        nc += row + 1u;
    }
    return min(nc, p.cap);
}

// What `attend` leaves its caller: each row's max and sum (uniform over
// the workgroup), the key subsets a pass (KPP) and, in `part`, each row's
// KPP subsets' sums of each dim.
struct Ends {
    m: array<f32, ROWS>,
    l: array<f32, ROWS>,
    kpp: u32,
}

// Row i's unnormalised output dim `j`: its KPP subsets' sums in `part`.
fn part_total(r: u32, j: u32, kpp: u32) -> f32 {
    var total = 0.0;
    for (var q = 0u; q < kpp; q++) {
        total += part[r * PART + q * p.d + j];
    }
    return total;
}

// Rows row0 .. row0 + ROWS of head h over split `split` of `nsplit` of
// their keys: keys [split nk / nsplit, (split + 1) nk / nsplit) of the
// concatenated [cache; own] (nk: the workgroup's last row's), all of them
// at nsplit = 1.
fn attend(row0: u32, h: u32, split: u32, nsplit: u32, lid: u32, ln: Lanes) -> Ends {
    let d = p.d;
    let g = h / (p.heads / p.kv_heads);
    let dv = d / VW;
    let tpk = dv;
    let kpp = WG / tpk;
    let np = min(min(LOADS, MAX_LOADS), tpk);
    let kb = np * kpp;
    let kp = lid / tpk;
    let s = lid % tpk;
    let row_v = p.qkv_cols / VW;
    let n_rows = p.rows;

    // Each row's keys; the loads walk the workgroup's last row's (the most:
    // causal rows see one more position each, the expert's all the same).
    var nk: array<u32, ROWS>;
    var last = row0;
    for (var r = 0u; r < ROWS; r++) {
        nk[r] = 0u;
        if (row0 + r < n_rows) {
            nk[r] = cache_keys(row0 + r) + p.own;
            last = row0 + r;
        }
    }
    let nc = cache_keys(last);
    // This split's keys [k_lo, k_hi): loads clamp to its last, so a split
    // reads no key of the next.
    let k_lo = split * (nc + p.own) / nsplit;
    let k_hi = (split + 1u) * (nc + p.own) / nsplit;
    for (var r = 0u; r < ROWS; r++) {
        nk[r] = min(nk[r], k_hi);
    }
    let ks = Keys(nc, k_hi, g * p.cap * dv, (p.heads + g) * dv, row_v, dv);

    // The queries, pre-scaled, as fp32 (zero past d, and for rows past the
    // last).
    for (var r = 0u; r < ROWS; r++) {
        let q = r * QS;
        if (lid < dv) {
            var lo = vec4<f32>(0.0);
            var hi = vec4<f32>(0.0);
            if (row0 + r < n_rows) {
                let qv = qkv[(row0 + r) * row_v + h * dv + lid];
                lo = vlo(qv) * p.scale;
                hi = vhi(qv) * p.scale;
            }
            for (var c = 0u; c < VW; c++) {
                if (c < 4u) {
                    qs[q + lid * VW + c] = lo[c];
                } else {
                    qs[q + lid * VW + c] = hi[c - 4u];
                }
            }
        }
        if (lid >= d && lid < QS) {
            qs[q + lid] = 0.0;
        }
        if (lid + WG < QS) {
            qs[q + lid + WG] = 0.0;
        }
    }
    workgroupBarrier();

    var m: array<f32, ROWS>;
    // The softmax's sum (with LATE_SUM: this thread's share of it).
    var l: array<f32, ROWS>;
    var o: array<Out, ROWS>;
    for (var r = 0u; r < ROWS; r++) {
        m[r] = NEG;
        l[r] = 0.0;
        o[r] = Out(vec4<f32>(0.0), vec4<f32>(0.0));
    }
    // SHUFFLED: a block's scores by a reduce-scatter within each key
    // group, its max by wg_max (the block's only two barriers), its P from
    // the group's lanes; no `part`, no `ps`, the sum late.
    // PIPELINE: the first block's keys now, each next block's with the
    // values of the one before it.
    var keys: Loads;
    if (PIPELINE != 0u && k_lo < k_hi) {
        keys = block_loads(ks, k_lo, kp, s, kpp, np, false);
    }
    // With two rows each loaded key and value serves both: the L2 reads of
    // a head's cache halve.
    for (var b0 = k_lo; SHUFFLED != 0u && b0 < ks.nk; b0 += kb) {
        if (PIPELINE == 0u) {
            keys = block_loads(ks, b0, kp, s, kpp, np, false);
        }
        let dots0 = block_partials(0u, keys, s, np);
        var dots1 = dots0;
        if (ROWS > 1u) {
            dots1 = block_partials(1u, keys, s, np);
        }
        let vs = block_loads(ks, b0, kp, s, kpp, np, true);
        if (PIPELINE != 0u && b0 + kb < ks.nk) {
            keys = block_loads(ks, b0 + kb, kp, s, kpp, np, false);
        }
        // Lane s of group kp holds key s KPP + kp of the block.
        let key = b0 + s * kpp + kp;
        let here = s < np;
        for (var r = 0u; r < ROWS; r++) {
            var sum = 0.0;
            if (r == 0u) {
                sum = scatter_scores(dots0, s, tpk);
            } else {
                sum = scatter_scores(dots1, s, tpk);
            }
            let st = shuffled_step(Running(m[r], l[r], o[r]), sum, here && key < nk[r], vs, lid, ln, s, np);
            m[r] = st.m;
            l[r] = st.l;
            o[r] = st.o;
        }
    }
    for (var b0 = k_lo; SHUFFLED == 0u && b0 < ks.nk; b0 += kb) {
        if (PIPELINE == 0u) {
            keys = block_loads(ks, b0, kp, s, kpp, np, false);
        }
        for (var r = 0u; r < ROWS; r++) {
            block_dots(r, keys, kp, s, kpp, np, tpk);
        }
        // The values are on their way during the softmax (loaded after the
        // dots, as session 12's kernel did: the keys' registers free by
        // then; the H200 timed that order at 17 us a layer, 40 frames).
        let vs = block_loads(ks, b0, kp, s, kpp, np, true);
        if (PIPELINE != 0u && b0 + kb < ks.nk) {
            keys = block_loads(ks, b0 + kb, kp, s, kpp, np, false);
        }
        workgroupBarrier();
        for (var r = 0u; r < ROWS; r++) {
            let visible_key = lid < kb && b0 + lid < nk[r];
            var sc = NEG;
            if (visible_key) {
                sc = key_score(r, lid, tpk);
            }
            var block_max = 0.0;
            if (LATE_SUM != 0u) {
                block_max = wg_max_open(lid, ln, sc);
            } else {
                block_max = wg_max(lid, ln, sc);
            }
            let m_new = max(m[r], block_max);
            let alpha = exp(m[r] - m_new);
            var pk = 0.0;
            if (visible_key) {
                pk = exp(sc - m_new);
            }
            ps[r * WG + lid] = pk;
            if (LATE_SUM != 0u) {
                l[r] = l[r] * alpha + pk;
                // Publishes ps (and closes the max's use of wg_red).
                workgroupBarrier();
            } else {
                // wg_sum's barriers also publish ps (and, after the last
                // row, free `part`).
                l[r] = l[r] * alpha + wg_sum(lid, ln, pk);
            }
            o[r] = block_pv(o[r], alpha, vs, block_p(r, kp, kpp, np), np);
            m[r] = m_new;
        }
        workgroupBarrier();
    }

    if (LATE_SUM != 0u || SHUFFLED != 0u) {
        for (var r = 0u; r < ROWS; r++) {
            l[r] = wg_sum(lid, ln, l[r]);
        }
    }
    // Each row's KPP key subsets' sums of each dim (in part, free now),
    // then one thread a dim.
    for (var r = 0u; r < ROWS; r++) {
        for (var c = 0u; c < VW; c++) {
            var v = 0.0;
            if (c < 4u) {
                v = o[r].lo[c];
            } else {
                v = o[r].hi[c - 4u];
            }
            part[r * PART + kp * d + s * VW + c] = v;
        }
    }
    workgroupBarrier();
    var ends: Ends;
    ends.kpp = kpp;
    for (var r = 0u; r < ROWS; r++) {
        ends.m[r] = m[r];
        ends.l[r] = l[r];
    }
    return ends;
}

// The rows' whole attention, one workgroup a (ROWS rows, head).
@compute @workgroup_size(WG)
fn row_attention(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    ln: Lanes,
) {
    let row0 = wid.x * ROWS;
    let h = wid.y;
    let e = attend(row0, h, 0u, 1u, lid, ln);
    let d = p.d;
    for (var r = 0u; r < ROWS; r++) {
        if (lid < d && row0 + r < p.rows) {
            out[(row0 + r) * p.heads * d + h * d + lid] = S(part_total(r, lid, e.kpp) / e.l[r]);
        }
    }
}

// Split z = wid.z of the grid's depth (`FASTSLOW_WGPU_ROW_SPLIT_KEYS`: the
// expert over long caches): the rows' unnormalised partials in the split
// expert attention's layout (query i of head h at q = (z heads + h) rows +
// i: ml[2q] = m, ml[2q + 1] = l, po[q d + j] = o_j), for its merge
// (`expert_merge`) to combine. A split with no keys writes m = -3e38, l =
// 0, o = 0, which the merge skips.
@compute @workgroup_size(WG)
fn row_attention_split(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    ln: Lanes,
) {
    let row0 = wid.x * ROWS;
    let h = wid.y;
    let e = attend(row0, h, wid.z, nwg.z, lid, ln);
    let d = p.d;
    for (var r = 0u; r < ROWS; r++) {
        if (row0 + r < p.rows) {
            let q = (wid.z * p.heads + h) * p.rows + row0 + r;
            if (lid < d) {
                po[q * d + lid] = part_total(r, lid, e.kpp);
            }
            if (lid == 0u) {
                ml[2u * q] = e.m[r];
                ml[2u * q + 1u] = e.l[r];
            }
        }
    }
}
