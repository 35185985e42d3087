// Skinny projections for 1..16 tokens: every weight row is read once and
// used for all tokens. `V` is the load type chosen by the host prelude:
// 16 bytes when in_f is a multiple of its values (f16 storage: 8 halves
// packed in a vec4<u32>, in_v = in_f / 8; f32: vec4<f32>, in_v = in_f / 4),
// `S` otherwise (in_v = in_f); `vdot` multiplies two of them in fp32.
//
// Workgroup: 128 threads = RPW weight rows x LANES lanes (4 x 32 by
// default; 2 x 64 or 1 x 128 for long rows on few outputs, both pipeline
// constants). Lane l of row group g accumulates, for each of the NTOK
// tokens (a pipeline constant), the partial dot product over k = l, l +
// LANES, ...; the LANES partials of each (row, token) are summed from
// workgroup memory by one thread.
//
// The accumulators are the four named vec4s of `Acc` (tokens 4 q .. 4 q + 3
// in `a{q}`), updated by straight-line code in which every token past NTOK
// is a branch on a constant: never a function-local array indexed in a
// loop, which a driver that does not unroll naga's loops keeps in local
// memory (a load and a store for each token of each step; v1 did that).
// Epilogues (projection_epilogue.wgsl, shared with linear_tiled.wgsl):
//
//   linear: out[t][col0 + r] = act(x[t] . w[w_row0 + r] + bias[col0 + r])
//           (+ out[t][col0 + r] when `accumulate`: the residual stream)
//   swiglu: out[t][col0 + r] = silu(x[t] . w[w_row0 + r]) * (x[t] . u[up_row0 + r])
//
// `w` (and `u`) are one row chunk of a possibly split weight: the host
// dispatches once per chunk with the chunk-local first rows.
//
// NORM = 1 (a pipeline constant): x is RMS-normalized first, for free: each
// lane also sums x^2 over its k (the same x it already reads), the dot
// products take the norm weight `gamma` (x . w becomes (x * gamma) . w), and
// the epilogue scales by 1 / sqrt(mean(x^2) + eps): rmsnorm(x) * gamma . w
// without a dispatch of its own (`in_f` and `eps` in the arguments).

struct Params {
    n: u32,
    in_v: u32,
    out_cols: u32,
    col0: u32,
    rows: u32,
    w_row0: u32,
    up_row0: u32,
    has_bias: u32,
    act: u32,
    accumulate: u32,
    in_f: u32,
    eps: f32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> x: array<V>;
@group(0) @binding(2) var<storage, read> w: array<V>;
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read_write> out: array<S>;
@group(0) @binding(5) var<storage, read> u: array<V>;
@group(0) @binding(6) var<storage, read> gamma: array<V>;

override NTOK: u32 = 16u;
override NORM: u32 = 0u;
// 1: the K loop takes two loads a lane a step (`FASTSLOW_WGPU_SKINNY_PAIRS=1`).
override PAIRS: u32 = 0u;
// Lanes a weight row (32, 64 or 128: the host's `ops::skinny_lanes`) and
// rows a workgroup.
override LANES: u32 = 32u;
const WG: u32 = 128u;
override RPW: u32 = WG / LANES;

var<workgroup> red: array<f32, 2048>; // 16 tokens * WG

// Per-token partial sums: token t in component t % 4 of a{t / 4}.
struct Acc {
    a0: vec4<f32>,
    a1: vec4<f32>,
    a2: vec4<f32>,
    a3: vec4<f32>,
}

fn zero_acc() -> Acc {
    return Acc(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
}

fn tok(a: Acc, t: u32) -> f32 {
    switch (t / 4u) {
        case 0u: {
            return a.a0[t % 4u];
        }
        case 1u: {
            return a.a1[t % 4u];
        }
        case 2u: {
            return a.a2[t % 4u];
        }
        default: {
            return a.a3[t % 4u];
        }
    }
}

// One lane's term of a dot product: w . x, or (w * gamma) . x with NORM.
fn term(wv: V, xv: V, gv: V) -> f32 {
    if (NORM != 0u) {
        return vdot3(wv, xv, gv);
    }
    return vdot(wv, xv);
}

// `acc` plus the terms of weight load `wv` (norm weight `gv`) with every
// token's x at load index k.
fn dots(acc: Acc, wv: V, gv: V, k: u32) -> Acc {
    var a = acc;
    a.a0.x += term(wv, x[k], gv);
    if (NTOK > 1u) {
        a.a0.y += term(wv, x[p.in_v + k], gv);
    }
    if (NTOK > 2u) {
        a.a0.z += term(wv, x[2u * p.in_v + k], gv);
    }
    if (NTOK > 3u) {
        a.a0.w += term(wv, x[3u * p.in_v + k], gv);
    }
    if (NTOK > 4u) {
        a.a1.x += term(wv, x[4u * p.in_v + k], gv);
    }
    if (NTOK > 5u) {
        a.a1.y += term(wv, x[5u * p.in_v + k], gv);
    }
    if (NTOK > 6u) {
        a.a1.z += term(wv, x[6u * p.in_v + k], gv);
    }
    if (NTOK > 7u) {
        a.a1.w += term(wv, x[7u * p.in_v + k], gv);
    }
    if (NTOK > 8u) {
        a.a2.x += term(wv, x[8u * p.in_v + k], gv);
    }
    if (NTOK > 9u) {
        a.a2.y += term(wv, x[9u * p.in_v + k], gv);
    }
    if (NTOK > 10u) {
        a.a2.z += term(wv, x[10u * p.in_v + k], gv);
    }
    if (NTOK > 11u) {
        a.a2.w += term(wv, x[11u * p.in_v + k], gv);
    }
    if (NTOK > 12u) {
        a.a3.x += term(wv, x[12u * p.in_v + k], gv);
    }
    if (NTOK > 13u) {
        a.a3.y += term(wv, x[13u * p.in_v + k], gv);
    }
    if (NTOK > 14u) {
        a.a3.z += term(wv, x[14u * p.in_v + k], gv);
    }
    if (NTOK > 15u) {
        a.a3.w += term(wv, x[15u * p.in_v + k], gv);
    }
    return a;
}

// `acc` plus the terms of weight load `wv` at load index k, times the norm
// weight there with NORM.
fn weight_dots(acc: Acc, wv: V, k: u32) -> Acc {
    if (NORM != 0u) {
        return dots(acc, wv, gamma[k], k);
    }
    return dots(acc, wv, wv, k);
}

// With NORM, `ss` plus every token's x . x at load index k; else `ss`.
fn norm_squares(ss: Acc, k: u32) -> Acc {
    if (NORM != 0u) {
        return squares(ss, k);
    }
    return ss;
}

// `acc` plus every token's x . x at load index k (NORM only).
fn squares(acc: Acc, k: u32) -> Acc {
    var a = acc;
    a.a0.x += vsq(x[k]);
    if (NTOK > 1u) {
        a.a0.y += vsq(x[p.in_v + k]);
    }
    if (NTOK > 2u) {
        a.a0.z += vsq(x[2u * p.in_v + k]);
    }
    if (NTOK > 3u) {
        a.a0.w += vsq(x[3u * p.in_v + k]);
    }
    if (NTOK > 4u) {
        a.a1.x += vsq(x[4u * p.in_v + k]);
    }
    if (NTOK > 5u) {
        a.a1.y += vsq(x[5u * p.in_v + k]);
    }
    if (NTOK > 6u) {
        a.a1.z += vsq(x[6u * p.in_v + k]);
    }
    if (NTOK > 7u) {
        a.a1.w += vsq(x[7u * p.in_v + k]);
    }
    if (NTOK > 8u) {
        a.a2.x += vsq(x[8u * p.in_v + k]);
    }
    if (NTOK > 9u) {
        a.a2.y += vsq(x[9u * p.in_v + k]);
    }
    if (NTOK > 10u) {
        a.a2.z += vsq(x[10u * p.in_v + k]);
    }
    if (NTOK > 11u) {
        a.a2.w += vsq(x[11u * p.in_v + k]);
    }
    if (NTOK > 12u) {
        a.a3.x += vsq(x[12u * p.in_v + k]);
    }
    if (NTOK > 13u) {
        a.a3.y += vsq(x[13u * p.in_v + k]);
    }
    if (NTOK > 14u) {
        a.a3.z += vsq(x[14u * p.in_v + k]);
    }
    if (NTOK > 15u) {
        a.a3.w += vsq(x[15u * p.in_v + k]);
    }
    return a;
}

// The partials go through `red`, token-major; the sums of squares (NORM
// only) the same way (every row group holds the same).
fn stash(lid: u32, vals: Acc) {
    for (var t = 0u; t < NTOK; t++) {
        red[t * WG + lid] = tok(vals, t);
    }
}

fn inv_rms(ss: f32) -> f32 {
    return 1.0 / sqrt(ss / f32(p.in_f) + p.eps);
}

fn group_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Sums the LANES lane partials of (row group g, token t) for thread lid <
// RPW * NTOK. Thread lid starts at lane lid % LANES and wraps: at each step
// the threads of a warp read different banks (in lane order they would all
// read the same one, the rows of `red` being 32-float aligned). Four partials a step, all
// read before any is added, into four sums (one read a step waits a
// workgroup-memory round trip each where the driver does not unroll the
// loop: 32 in a row before v3, session 9). Each sum still takes its
// partials in a fixed order.
fn lane_sum(lid: u32) -> f32 {
    let g = lid % RPW;
    let t = lid / RPW;
    let base = t * WG + g * LANES;
    var s0 = 0.0;
    var s1 = 0.0;
    var s2 = 0.0;
    var s3 = 0.0;
    for (var l = 0u; l < LANES; l += 4u) {
        let v0 = red[base + (l + lid) % LANES];
        let v1 = red[base + (l + 1u + lid) % LANES];
        let v2 = red[base + (l + 2u + lid) % LANES];
        let v3 = red[base + (l + 3u + lid) % LANES];
        s0 += v0;
        s1 += v1;
        s2 += v2;
        s3 += v3;
    }
    return (s0 + s1) + (s2 + s3);
}

@compute @workgroup_size(128)
fn linear_skinny(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = lid / LANES;
    let lane = lid % LANES;
    let r = group_index(wid, nwg) * RPW + g;
    var acc = zero_acc();
    var ss = zero_acc();
    if (r < p.rows) {
        let wbase = (p.w_row0 + r) * p.in_v;
        var k = lane;
        // PAIRS: two weight loads issued before either is used.
        for (; PAIRS != 0u && k + LANES < p.in_v; k += 2u * LANES) {
            let wa = w[wbase + k];
            let wb = w[wbase + k + LANES];
            acc = weight_dots(weight_dots(acc, wa, k), wb, k + LANES);
            ss = norm_squares(norm_squares(ss, k), k + LANES);
        }
        for (; k < p.in_v; k += LANES) {
            acc = weight_dots(acc, w[wbase + k], k);
            ss = norm_squares(ss, k);
        }
    }
    stash(lid, acc);
    workgroupBarrier();
    var v = 0.0;
    if (lid < RPW * NTOK) {
        v = lane_sum(lid);
    }
    if (NORM != 0u) {
        workgroupBarrier();
        stash(lid, ss);
        workgroupBarrier();
        if (lid < RPW * NTOK) {
            v *= inv_rms(lane_sum(lid));
        }
    }
    if (lid < RPW * NTOK) {
        let rr = group_index(wid, nwg) * RPW + lid % RPW;
        let t = lid / RPW;
        if (rr < p.rows) {
            store_linear_out(t, rr, v);
        }
    }
}

@compute @workgroup_size(128)
fn swiglu_skinny(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = lid / LANES;
    let lane = lid % LANES;
    let r = group_index(wid, nwg) * RPW + g;
    var ag = zero_acc();
    var au = zero_acc();
    var ss = zero_acc();
    if (r < p.rows) {
        let gbase = (p.w_row0 + r) * p.in_v;
        let ubase = (p.up_row0 + r) * p.in_v;
        var k = lane;
        for (; PAIRS != 0u && k + LANES < p.in_v; k += 2u * LANES) {
            let ga = w[gbase + k];
            let gb = w[gbase + k + LANES];
            let ua = u[ubase + k];
            let ub = u[ubase + k + LANES];
            ag = weight_dots(weight_dots(ag, ga, k), gb, k + LANES);
            au = weight_dots(weight_dots(au, ua, k), ub, k + LANES);
            ss = norm_squares(norm_squares(ss, k), k + LANES);
        }
        for (; k < p.in_v; k += LANES) {
            let gv = w[gbase + k];
            let uv = u[ubase + k];
            ag = weight_dots(ag, gv, k);
            au = weight_dots(au, uv, k);
            ss = norm_squares(ss, k);
        }
    }
    stash(lid, ag);
    workgroupBarrier();
    var gate = 0.0;
    if (lid < RPW * NTOK) {
        gate = lane_sum(lid);
    }
    workgroupBarrier();
    stash(lid, au);
    workgroupBarrier();
    var up = 0.0;
    if (lid < RPW * NTOK) {
        up = lane_sum(lid);
    }
    if (NORM != 0u) {
        workgroupBarrier();
        stash(lid, ss);
        workgroupBarrier();
        if (lid < RPW * NTOK) {
            let inv = inv_rms(lane_sum(lid));
            gate *= inv;
            up *= inv;
        }
    }
    if (lid < RPW * NTOK) {
        let rr = group_index(wid, nwg) * RPW + lid % RPW;
        let t = lid / RPW;
        if (rr < p.rows) {
            store_swiglu_out(t, rr, gate, up);
        }
    }
}
