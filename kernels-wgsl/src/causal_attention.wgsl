// Causal cached attention (the backbone). One workgroup of 128 threads per
// (query row, query head); the row at absolute position start + row
// attends to cache positions 0 ..= its own (grouped heads: query head h
// reads kv head h / (heads / kv_heads)). Keys stream in blocks of 128, one
// key per thread for the softmax; with STAGED the scores are computed from
// keys copied into workgroup memory SB at a time (below), without it each
// thread reads its key's row from the buffer (32 rows 2 d bytes apart a
// warp load, one dependent load a multiply-add); q staged in workgroup
// memory, pre-scaled;
// an online softmax in fp32 (running max and sum by `wg_max` / `wg_sum`,
// the host's reduction prelude: subgroups where the adapter has them),
// and P.V with thread t owning dimension t % d of key subset t / d; the
// 128 / d subsets are summed at the end. head_dim must divide 128.
// Positions past the row's own are never read, so a poisoned cache cannot
// leak into the output.

struct Params {
    n: u32,
    heads: u32,
    kv_heads: u32,
    d: u32,
    start: u32,
    cap: u32,
    qkv_cols: u32,
    scale: f32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<S>;
@group(0) @binding(2) var<storage, read> kc: array<S>;
@group(0) @binding(3) var<storage, read> vc: array<S>;
@group(0) @binding(4) var<storage, read_write> out: array<S>;

const WG: u32 = 128u;
const NEG: f32 = -3.0e38;

// Keys are scored SB at a time from workgroup memory: the sub-block's rows
// (row stride KS = 128 + 2 values: the rows of one column in different
// banks) are copied in with coalesced, independent loads, then thread t
// takes key t % SB over dims [part d / P, (part + 1) d / P), part = t / SB,
// and P partials a key are summed. 8.3 KB in f32 storage.
// STAGED = 0 (a pipeline constant; the default until a GPU has timed the
// staged form, FASTSLOW_WGPU_CAUSAL_STAGED=1): each thread scores its own
// key straight from the buffer, as v1 did.
override STAGED: u32 = 0u;
const SB: u32 = 16u;
const P: u32 = 8u; // WG / SB
const KS: u32 = 130u;

var<workgroup> qs: array<f32, WG>;
var<workgroup> ps: array<f32, WG>;
var<workgroup> red: array<f32, WG>;
var<workgroup> kst: array<S, 2080>; // SB * KS
var<workgroup> part: array<f32, WG>; // P * SB
var<workgroup> scores: array<f32, WG>;

// A loop whose every step loads and then uses the value waits for each
// load in turn where the driver does not unroll it (naga's loops), so the
// loops over the buffer below issue 8 independent loads a step.

// q . key, the key's d values at kb in the cache (d a multiple of 8 takes
// them 8 loads at a time).
fn score_from_buffer(kb: u32, d: u32) -> f32 {
    var acc = 0.0;
    var e = 0u;
    if (d % 8u == 0u) {
        for (; e < d; e += 8u) {
            let k0 = f32(kc[kb + e]);
            let k1 = f32(kc[kb + e + 1u]);
            let k2 = f32(kc[kb + e + 2u]);
            let k3 = f32(kc[kb + e + 3u]);
            let k4 = f32(kc[kb + e + 4u]);
            let k5 = f32(kc[kb + e + 5u]);
            let k6 = f32(kc[kb + e + 6u]);
            let k7 = f32(kc[kb + e + 7u]);
            acc += dot(vec4<f32>(qs[e], qs[e + 1u], qs[e + 2u], qs[e + 3u]), vec4<f32>(k0, k1, k2, k3));
            acc += dot(vec4<f32>(qs[e + 4u], qs[e + 5u], qs[e + 6u], qs[e + 7u]), vec4<f32>(k4, k5, k6, k7));
        }
    }
    for (; e < d; e++) {
        acc = fma(qs[e], f32(kc[kb + e]), acc);
    }
    return acc;
}

// o + sum over the block's keys kk = sub, sub + nsub, ... < kend of
// P[kk] V[kk][j]; `vb` is V[0][j] of the block, rows d apart.
fn pv_block(o_in: f32, vb: u32, sub: u32, nsub: u32, kend: u32, d: u32) -> f32 {
    var o = o_in;
    var kk = sub;
    for (; kk + 7u * nsub < kend; kk += 8u * nsub) {
        let v0 = f32(vc[vb + kk * d]);
        let v1 = f32(vc[vb + (kk + nsub) * d]);
        let v2 = f32(vc[vb + (kk + 2u * nsub) * d]);
        let v3 = f32(vc[vb + (kk + 3u * nsub) * d]);
        let v4 = f32(vc[vb + (kk + 4u * nsub) * d]);
        let v5 = f32(vc[vb + (kk + 5u * nsub) * d]);
        let v6 = f32(vc[vb + (kk + 6u * nsub) * d]);
        let v7 = f32(vc[vb + (kk + 7u * nsub) * d]);
        o = fma(ps[kk], v0, o);
        o = fma(ps[kk + nsub], v1, o);
        o = fma(ps[kk + 2u * nsub], v2, o);
        o = fma(ps[kk + 3u * nsub], v3, o);
        o = fma(ps[kk + 4u * nsub], v4, o);
        o = fma(ps[kk + 5u * nsub], v5, o);
        o = fma(ps[kk + 6u * nsub], v6, o);
        o = fma(ps[kk + 7u * nsub], v7, o);
    }
    for (; kk < kend; kk += nsub) {
        o = fma(ps[kk], f32(vc[vb + kk * d]), o);
    }
    return o;
}

// The STAGED sub-block's n = nsb d values from kb (rows of d) into kst,
// rows KS apart: thread lid copies elements lid + WG c, all 16 loads (SB d
// / WG at d = 128) before any store.
fn stage_keys(kb: u32, n: u32, d: u32, lid: u32) {
    // n >= 1 (a sub-block has a key); loads past n repeat the last value.
    let x0 = min(lid, n - 1u);
    let v0 = kc[kb + x0];
    let x1 = min(lid + 1u * WG, n - 1u);
    let v1 = kc[kb + x1];
    let x2 = min(lid + 2u * WG, n - 1u);
    let v2 = kc[kb + x2];
    let x3 = min(lid + 3u * WG, n - 1u);
    let v3 = kc[kb + x3];
    let x4 = min(lid + 4u * WG, n - 1u);
    let v4 = kc[kb + x4];
    let x5 = min(lid + 5u * WG, n - 1u);
    let v5 = kc[kb + x5];
    let x6 = min(lid + 6u * WG, n - 1u);
    let v6 = kc[kb + x6];
    let x7 = min(lid + 7u * WG, n - 1u);
    let v7 = kc[kb + x7];
    let x8 = min(lid + 8u * WG, n - 1u);
    let v8 = kc[kb + x8];
    let x9 = min(lid + 9u * WG, n - 1u);
    let v9 = kc[kb + x9];
    let x10 = min(lid + 10u * WG, n - 1u);
    let v10 = kc[kb + x10];
    let x11 = min(lid + 11u * WG, n - 1u);
    let v11 = kc[kb + x11];
    let x12 = min(lid + 12u * WG, n - 1u);
    let v12 = kc[kb + x12];
    let x13 = min(lid + 13u * WG, n - 1u);
    let v13 = kc[kb + x13];
    let x14 = min(lid + 14u * WG, n - 1u);
    let v14 = kc[kb + x14];
    let x15 = min(lid + 15u * WG, n - 1u);
    let v15 = kc[kb + x15];
    if (lid < n) {
        kst[(x0 / d) * KS + x0 % d] = v0;
    }
    if (lid + 1u * WG < n) {
        kst[(x1 / d) * KS + x1 % d] = v1;
    }
    if (lid + 2u * WG < n) {
        kst[(x2 / d) * KS + x2 % d] = v2;
    }
    if (lid + 3u * WG < n) {
        kst[(x3 / d) * KS + x3 % d] = v3;
    }
    if (lid + 4u * WG < n) {
        kst[(x4 / d) * KS + x4 % d] = v4;
    }
    if (lid + 5u * WG < n) {
        kst[(x5 / d) * KS + x5 % d] = v5;
    }
    if (lid + 6u * WG < n) {
        kst[(x6 / d) * KS + x6 % d] = v6;
    }
    if (lid + 7u * WG < n) {
        kst[(x7 / d) * KS + x7 % d] = v7;
    }
    if (lid + 8u * WG < n) {
        kst[(x8 / d) * KS + x8 % d] = v8;
    }
    if (lid + 9u * WG < n) {
        kst[(x9 / d) * KS + x9 % d] = v9;
    }
    if (lid + 10u * WG < n) {
        kst[(x10 / d) * KS + x10 % d] = v10;
    }
    if (lid + 11u * WG < n) {
        kst[(x11 / d) * KS + x11 % d] = v11;
    }
    if (lid + 12u * WG < n) {
        kst[(x12 / d) * KS + x12 % d] = v12;
    }
    if (lid + 13u * WG < n) {
        kst[(x13 / d) * KS + x13 % d] = v13;
    }
    if (lid + 14u * WG < n) {
        kst[(x14 / d) * KS + x14 % d] = v14;
    }
    if (lid + 15u * WG < n) {
        kst[(x15 / d) * KS + x15 % d] = v15;
    }
}

@compute @workgroup_size(128)
fn causal_attention(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    ln: Lanes,
) {
    let row = wid.x;
    let h = wid.y;
    let d = p.d;
    let g = h / (p.heads / p.kv_heads);
    let kv_base = g * p.cap * d;
    if (lid < d) {
        qs[lid] = f32(qkv[row * p.qkv_cols + h * d + lid]) * p.scale;
    }
    workgroupBarrier();

    let nk = p.start + row + 1u;
    let j = lid % d;
    let sub = lid / d;
    let nsub = WG / d;
    var m = NEG;
    var l = 0.0;
    var o = 0.0;
    let sk = lid % SB;
    let sp = lid / SB;
    let per = (d + P - 1u) / P;
    let e0 = min(sp * per, d);
    let e1 = min(e0 + per, d);
    for (var b0 = 0u; b0 < nk; b0 += WG) {
        let kend = min(WG, nk - b0);
        // The block's scores, SB keys at a time; scores[k] for key b0 + k.
        for (var k0 = 0u; STAGED != 0u && k0 < kend; k0 += SB) {
            let nsb = min(SB, kend - k0);
            stage_keys(kv_base + (b0 + k0) * d, nsb * d, d, lid);
            workgroupBarrier();
            var acc = 0.0;
            if (sk < nsb) {
                for (var e = e0; e < e1; e++) {
                    acc = fma(qs[e], f32(kst[sk * KS + e]), acc);
                }
            }
            part[sp * SB + sk] = acc;
            workgroupBarrier();
            if (lid < nsb) {
                var t = 0.0;
                for (var q = 0u; q < P; q++) {
                    t += part[q * SB + lid];
                }
                scores[k0 + lid] = t;
            }
        }
        if (STAGED != 0u) {
            workgroupBarrier();
        }
        let key = b0 + lid;
        var s = NEG;
        if (key < nk && STAGED != 0u) {
            s = scores[lid];
        } else if (key < nk) {
            s = score_from_buffer(kv_base + key * d, d);
        }
        let m_new = max(m, wg_max(lid, ln, s));
        let alpha = exp(m - m_new);
        var pv = 0.0;
        if (key < nk) {
            pv = exp(s - m_new);
        }
        ps[lid] = pv;
        let lb = wg_sum(lid, ln, pv);
        l = l * alpha + lb;
        o = o * alpha;
        o = pv_block(o, kv_base + b0 * d + j, sub, nsub, kend, d);
        m = m_new;
    }
    workgroupBarrier();
    red[lid] = o;
    workgroupBarrier();
    if (lid < d) {
        var total = 0.0;
        for (var s2 = 0u; s2 < nsub; s2++) {
            total += red[s2 * d + lid];
        }
        out[row * p.heads * d + h * d + lid] = S(total / l);
    }
}
