// Attention by row: one workgroup of 128 threads per (query row, query
// head) over all of the row's keys, with no split and so no merge (one
// dispatch). Two users:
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
// Why this shape (docs/kernels/wgsl.md, session 12): the kernels before it
// read a key with one thread, eight 2-byte loads at a time (16 dependent
// round trips for d = 128), and the split one needs a second dispatch to
// merge. Here a key row is TPK = d / VW loads of V (the prelude's load
// type: 8 halves, 4 floats or 1 value), read by TPK consecutive threads:
// thread (kp, s) = (lid / TPK, lid % TPK) takes slice s of keys kp, kp +
// KPP, ... (KPP = 128 / TPK keys a pass), NP = min(16, TPK) passes a block
// of KB = NP KPP <= 128 keys, every load of a block issued before any is
// used: one round trip a block for its keys and one for its values (the
// latter in flight during the softmax). Per block:
//   1. each thread's partial dots of its slice with q (staged in fp32,
//      pre-scaled) into `part` (row stride TPK + 1: no bank conflicts);
//   2. threads lid < KB sum key lid's TPK partials: its score; an online
//      softmax in fp32 (`wg_max`, `wg_sum`: the reduction prelude);
//   3. P.V: each thread adds p[key] times its slice of the key's value for
//      its keys, rescaled by the block's alpha, in fp32.
// At the end the KPP key subsets' sums are added in workgroup memory.
// Keys past the row's last are read clamped to it (a valid row) and
// weigh 0, so a poisoned cache past the keys cannot leak in.
// Limits: d divides 128, VW divides d (the host falls back to the scalar
// load otherwise), nq <= 16 with own keys.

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
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<V>;
@group(0) @binding(2) var<storage, read> kc: array<V>;
@group(0) @binding(3) var<storage, read> vc: array<V>;
@group(0) @binding(4) var<storage, read> visible: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<S>;

const WG: u32 = 128u;
const NEG: f32 = -3.0e38;

var<workgroup> qs: array<f32, 136>; // d pre-scaled query values, zero past d
var<workgroup> part: array<f32, 2176>; // KB x (TPK + 1) partial dots
var<workgroup> ps: array<f32, WG>; // the block's P
var<workgroup> osum: array<f32, 1024>; // KPP x d partial outputs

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

fn partial_dot(qlo: vec4<f32>, qhi: vec4<f32>, k: V) -> f32 {
    return dot(qlo, vlo(k)) + dot(qhi, vhi(k));
}

// Thread (kp, s)'s partial dots of the block's keys b0 + i KPP + kp, i <
// NP, into part: all NP loads first.
fn block_dots(ks: Keys, b0: u32, kp: u32, s: u32, kpp: u32, np: u32, tpk: u32) {
    let qlo = vec4<f32>(qs[s * VW], qs[s * VW + 1u], qs[s * VW + 2u], qs[s * VW + 3u]);
    let qhi = vec4<f32>(qs[s * VW + 4u], qs[s * VW + 5u], qs[s * VW + 6u], qs[s * VW + 7u]);
    let b = b0 + kp;
    let k0 = key_load(ks, b, s, false);
    var k1 = k0;
    var k2 = k0;
    var k3 = k0;
    var k4 = k0;
    var k5 = k0;
    var k6 = k0;
    var k7 = k0;
    var k8 = k0;
    var k9 = k0;
    var k10 = k0;
    var k11 = k0;
    var k12 = k0;
    var k13 = k0;
    var k14 = k0;
    var k15 = k0;
    if (np > 1u) {
        k1 = key_load(ks, b + kpp, s, false);
    }
    if (np > 2u) {
        k2 = key_load(ks, b + 2u * kpp, s, false);
        k3 = key_load(ks, b + 3u * kpp, s, false);
    }
    if (np > 4u) {
        k4 = key_load(ks, b + 4u * kpp, s, false);
        k5 = key_load(ks, b + 5u * kpp, s, false);
        k6 = key_load(ks, b + 6u * kpp, s, false);
        k7 = key_load(ks, b + 7u * kpp, s, false);
    }
    if (np > 8u) {
        k8 = key_load(ks, b + 8u * kpp, s, false);
        k9 = key_load(ks, b + 9u * kpp, s, false);
        k10 = key_load(ks, b + 10u * kpp, s, false);
        k11 = key_load(ks, b + 11u * kpp, s, false);
        k12 = key_load(ks, b + 12u * kpp, s, false);
        k13 = key_load(ks, b + 13u * kpp, s, false);
        k14 = key_load(ks, b + 14u * kpp, s, false);
        k15 = key_load(ks, b + 15u * kpp, s, false);
    }
    // Key i kpp + kp of the block at row (i kpp + kp) (tpk + 1).
    let rs = tpk + 1u;
    let at = kp * rs + s;
    let step = kpp * rs;
    part[at] = partial_dot(qlo, qhi, k0);
    if (np > 1u) {
        part[at + step] = partial_dot(qlo, qhi, k1);
    }
    if (np > 2u) {
        part[at + 2u * step] = partial_dot(qlo, qhi, k2);
        part[at + 3u * step] = partial_dot(qlo, qhi, k3);
    }
    if (np > 4u) {
        part[at + 4u * step] = partial_dot(qlo, qhi, k4);
        part[at + 5u * step] = partial_dot(qlo, qhi, k5);
        part[at + 6u * step] = partial_dot(qlo, qhi, k6);
        part[at + 7u * step] = partial_dot(qlo, qhi, k7);
    }
    if (np > 8u) {
        part[at + 8u * step] = partial_dot(qlo, qhi, k8);
        part[at + 9u * step] = partial_dot(qlo, qhi, k9);
        part[at + 10u * step] = partial_dot(qlo, qhi, k10);
        part[at + 11u * step] = partial_dot(qlo, qhi, k11);
        part[at + 12u * step] = partial_dot(qlo, qhi, k12);
        part[at + 13u * step] = partial_dot(qlo, qhi, k13);
        part[at + 14u * step] = partial_dot(qlo, qhi, k14);
        part[at + 15u * step] = partial_dot(qlo, qhi, k15);
    }
}

// Key `lid` of the block's score: its tpk partials, four at a time.
fn key_score(lid: u32, tpk: u32) -> f32 {
    let base = lid * (tpk + 1u);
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

// A thread's running P.V: its slice's VW dims in lo (0..3) and hi (4..7).
struct Out {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

fn pv(o: Out, pk: f32, v: V) -> Out {
    return Out(o.lo + pk * vlo(v), o.hi + pk * vhi(v));
}

// A block's values for thread (kp, s), loaded before the block's softmax.
struct Vals {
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

fn block_values(ks: Keys, b0: u32, kp: u32, s: u32, kpp: u32, np: u32) -> Vals {
    let b = b0 + kp;
    let v0 = key_load(ks, b, s, true);
    var r = Vals(v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0, v0);
    if (np > 1u) {
        r.v1 = key_load(ks, b + kpp, s, true);
    }
    if (np > 2u) {
        r.v2 = key_load(ks, b + 2u * kpp, s, true);
        r.v3 = key_load(ks, b + 3u * kpp, s, true);
    }
    if (np > 4u) {
        r.v4 = key_load(ks, b + 4u * kpp, s, true);
        r.v5 = key_load(ks, b + 5u * kpp, s, true);
        r.v6 = key_load(ks, b + 6u * kpp, s, true);
        r.v7 = key_load(ks, b + 7u * kpp, s, true);
    }
    if (np > 8u) {
        r.v8 = key_load(ks, b + 8u * kpp, s, true);
        r.v9 = key_load(ks, b + 9u * kpp, s, true);
        r.v10 = key_load(ks, b + 10u * kpp, s, true);
        r.v11 = key_load(ks, b + 11u * kpp, s, true);
        r.v12 = key_load(ks, b + 12u * kpp, s, true);
        r.v13 = key_load(ks, b + 13u * kpp, s, true);
        r.v14 = key_load(ks, b + 14u * kpp, s, true);
        r.v15 = key_load(ks, b + 15u * kpp, s, true);
    }
    return r;
}

// o rescaled by alpha plus the block's P (ps) times the thread's values.
fn block_pv(o_in: Out, alpha: f32, vs: Vals, kp: u32, kpp: u32, np: u32) -> Out {
    var o = Out(o_in.lo * alpha, o_in.hi * alpha);
    o = pv(o, ps[kp], vs.v0);
    if (np > 1u) {
        o = pv(o, ps[kp + kpp], vs.v1);
    }
    if (np > 2u) {
        o = pv(o, ps[kp + 2u * kpp], vs.v2);
        o = pv(o, ps[kp + 3u * kpp], vs.v3);
    }
    if (np > 4u) {
        o = pv(o, ps[kp + 4u * kpp], vs.v4);
        o = pv(o, ps[kp + 5u * kpp], vs.v5);
        o = pv(o, ps[kp + 6u * kpp], vs.v6);
        o = pv(o, ps[kp + 7u * kpp], vs.v7);
    }
    if (np > 8u) {
        o = pv(o, ps[kp + 8u * kpp], vs.v8);
        o = pv(o, ps[kp + 9u * kpp], vs.v9);
        o = pv(o, ps[kp + 10u * kpp], vs.v10);
        o = pv(o, ps[kp + 11u * kpp], vs.v11);
        o = pv(o, ps[kp + 12u * kpp], vs.v12);
        o = pv(o, ps[kp + 13u * kpp], vs.v13);
        o = pv(o, ps[kp + 14u * kpp], vs.v14);
        o = pv(o, ps[kp + 15u * kpp], vs.v15);
    }
    return o;
}

@compute @workgroup_size(128)
fn row_attention(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    ln: Lanes,
) {
    let row = wid.x;
    let h = wid.y;
    let d = p.d;
    let g = h / (p.heads / p.kv_heads);
    let dv = d / VW;
    let tpk = dv;
    let kpp = WG / tpk;
    let np = min(16u, tpk);
    let kb = np * kpp;
    let kp = lid / tpk;
    let s = lid % tpk;

    var nc = p.start;
    if (nc == 0xffffffffu) {
        nc = visible[0];
    }
    if (p.causal != 0u) {
        nc += row + 1u;
    }
    nc = min(nc, p.cap);
    let row_v = p.qkv_cols / VW;
    let ks = Keys(nc, nc + p.own, g * p.cap * dv, (p.heads + g) * dv, row_v, dv);

    // The query, pre-scaled, as fp32 (zero past d: the slices read 8).
    if (lid < dv) {
        let qv = qkv[row * row_v + h * dv + lid];
        let lo = vlo(qv) * p.scale;
        let hi = vhi(qv) * p.scale;
        for (var c = 0u; c < VW; c++) {
            if (c < 4u) {
                qs[lid * VW + c] = lo[c];
            } else {
                qs[lid * VW + c] = hi[c - 4u];
            }
        }
    }
    if (lid >= d && lid < 136u) {
        qs[lid] = 0.0;
    }
    if (lid + WG < 136u) {
        qs[lid + WG] = 0.0;
    }
    workgroupBarrier();

    var m = NEG;
    var l = 0.0;
    var o = Out(vec4<f32>(0.0), vec4<f32>(0.0));
    for (var b0 = 0u; b0 < ks.nk; b0 += kb) {
        block_dots(ks, b0, kp, s, kpp, np, tpk);
        // The values are on their way during the softmax.
        let vs = block_values(ks, b0, kp, s, kpp, np);
        workgroupBarrier();
        var sc = NEG;
        if (lid < kb && b0 + lid < ks.nk) {
            sc = key_score(lid, tpk);
        }
        let m_new = max(m, wg_max(lid, ln, sc));
        let alpha = exp(m - m_new);
        var pk = 0.0;
        if (lid < kb && b0 + lid < ks.nk) {
            pk = exp(sc - m_new);
        }
        ps[lid] = pk;
        // wg_sum's barriers also publish ps and free `part`.
        l = l * alpha + wg_sum(lid, ln, pk);
        o = block_pv(o, alpha, vs, kp, kpp, np);
        m = m_new;
        workgroupBarrier();
    }

    // The KPP key subsets' sums of each dim, then one thread a dim.
    for (var c = 0u; c < VW; c++) {
        var v = 0.0;
        if (c < 4u) {
            v = o.lo[c];
        } else {
            v = o.hi[c - 4u];
        }
        osum[kp * d + s * VW + c] = v;
    }
    workgroupBarrier();
    if (lid < d) {
        var total = 0.0;
        for (var q = 0u; q < kpp; q++) {
            total += osum[q * d + lid];
        }
        out[row * p.heads * d + h * d + lid] = S(total / l);
    }
}
