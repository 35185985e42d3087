// Skinny projections for 1..16 tokens: every weight row is read once and
// used for all tokens. `V` is the load type chosen by the host prelude:
// 16 bytes when in_f is a multiple of its values (f16 storage: 8 halves
// packed in a vec4<u32>, in_v = in_f / 8; f32: vec4<f32>, in_v = in_f / 4),
// `S` otherwise (in_v = in_f); `vdot` multiplies two of them in fp32.
//
// Workgroup: 128 threads = RPW (4) weight rows x 32 lanes. Lane l of row
// group g accumulates, for each of the NTOK tokens (a pipeline constant, so
// the accumulators stay in registers), the partial dot product over
// k = l, l + 32, ...; the 32 partials of each (row, token) are summed from
// workgroup memory by one thread. Epilogues:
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
const NT_MAX: u32 = 16u;
const LANES: u32 = 32u;
const RPW: u32 = 4u;
const WG: u32 = 128u;

var<workgroup> red: array<f32, 2048>; // NT_MAX * WG

fn act(v: f32, code: u32) -> f32 {
    if (code == 1u) {
        return max(v, 0.0);
    }
    if (code == 2u) {
        return v / (1.0 + exp(-v));
    }
    return v;
}

// 1 / rms of token t from its lanes' sums of squares (NORM only): the sums
// go through `red` like the dot products (every row group holds the same).
fn stash(lid: u32, vals: array<f32, NT_MAX>) {
    for (var t = 0u; t < NTOK; t++) {
        red[t * WG + lid] = vals[t];
    }
}

fn inv_rms(ss: f32) -> f32 {
    return 1.0 / sqrt(ss / f32(p.in_f) + p.eps);
}

fn group_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Sums the 32 lane partials of (row group g, token t) for thread lid < RPW * NTOK.
// Thread lid starts at lane lid % 32 and wraps: at each step the threads of
// a warp read 32 different banks (in lane order they would all read the same
// one, the rows of `red` being 32-float aligned). Each sum still takes its
// 32 partials in a fixed order.
fn lane_sum(lid: u32) -> f32 {
    let g = lid % RPW;
    let t = lid / RPW;
    let base = t * WG + g * LANES;
    var s = 0.0;
    for (var l = 0u; l < LANES; l++) {
        s += red[base + (l + lid) % LANES];
    }
    return s;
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
    var acc: array<f32, NT_MAX>;
    var ss: array<f32, NT_MAX>;
    if (r < p.rows) {
        let wbase = (p.w_row0 + r) * p.in_v;
        for (var k = lane; k < p.in_v; k += LANES) {
            let wv = w[wbase + k];
            if (NORM != 0u) {
                let gv = gamma[k];
                for (var t = 0u; t < NTOK; t++) {
                    let xv = x[t * p.in_v + k];
                    acc[t] += vdot3(wv, xv, gv);
                    ss[t] += vsq(xv);
                }
            } else {
                for (var t = 0u; t < NTOK; t++) {
                    acc[t] += vdot(wv, x[t * p.in_v + k]);
                }
            }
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
            if (p.has_bias != 0u) {
                v += f32(bias[p.col0 + rr]);
            }
            let o = t * p.out_cols + p.col0 + rr;
            v = act(v, p.act);
            if (p.accumulate != 0u) {
                v += f32(out[o]);
            }
            out[o] = S(v);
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
    var ag: array<f32, NT_MAX>;
    var au: array<f32, NT_MAX>;
    var ss: array<f32, NT_MAX>;
    if (r < p.rows) {
        let gbase = (p.w_row0 + r) * p.in_v;
        let ubase = (p.up_row0 + r) * p.in_v;
        for (var k = lane; k < p.in_v; k += LANES) {
            let gv = w[gbase + k];
            let uv = u[ubase + k];
            if (NORM != 0u) {
                let nv = gamma[k];
                for (var t = 0u; t < NTOK; t++) {
                    let xv = x[t * p.in_v + k];
                    ag[t] += vdot3(gv, xv, nv);
                    au[t] += vdot3(uv, xv, nv);
                    ss[t] += vsq(xv);
                }
            } else {
                for (var t = 0u; t < NTOK; t++) {
                    let xv = x[t * p.in_v + k];
                    ag[t] += vdot(gv, xv);
                    au[t] += vdot(uv, xv);
                }
            }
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
            out[t * p.out_cols + p.col0 + rr] = S(act(gate, 2u) * up);
        }
    }
}
