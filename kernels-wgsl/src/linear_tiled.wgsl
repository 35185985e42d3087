// Tiled matrix product for prefill (more than 16 tokens):
// out[t][col0 + r] = epilogue(x[t] . w[w_row0 + r]) over a 64 (tokens) x 64
// (weight rows) output tile per workgroup, K staged through workgroup
// memory in slices of 16 (converted to fp32 on load, zero-filled past the
// edges), 16 x 16 threads each owning a 4 x 4 block of outputs (strided by
// 16 so neighbouring threads read neighbouring rows). Grid:
// (ceil(rows / 64), ceil(n / 64)). Epilogues as in linear_skinny.wgsl:
// bias + activation (+ out when `accumulate`), or the fused SwiGLU (gate rows from `w`, up rows from
// `u`, both tiles accumulated by the same threads).

struct Params {
    n: u32,
    in_f: u32,
    out_cols: u32,
    col0: u32,
    rows: u32,
    w_row0: u32,
    up_row0: u32,
    has_bias: u32,
    act: u32,
    accumulate: u32,
    _b: u32,
    _c: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;
@group(0) @binding(2) var<storage, read> w: array<S>;
@group(0) @binding(3) var<storage, read> bias: array<S>;
@group(0) @binding(4) var<storage, read_write> out: array<S>;
@group(0) @binding(5) var<storage, read> u: array<S>;

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;

var<workgroup> xs: array<f32, 1024>; // TM * TK
var<workgroup> ws: array<f32, 1024>; // TN * TK
var<workgroup> us: array<f32, 1024>; // TN * TK (SwiGLU only)

fn act(v: f32, code: u32) -> f32 {
    if (code == 1u) {
        return max(v, 0.0);
    }
    if (code == 2u) {
        return v / (1.0 + exp(-v));
    }
    return v;
}

fn load_x(t0: u32, k0: u32, lid: u32) {
    for (var e = 0u; e < 4u; e++) {
        let idx = lid + e * 256u;
        let row = idx / TK;
        let kk = idx % TK;
        let t = t0 + row;
        let k = k0 + kk;
        var v = 0.0;
        if (t < p.n && k < p.in_f) {
            v = f32(x[t * p.in_f + k]);
        }
        xs[idx] = v;
    }
}

fn load_w(r0: u32, k0: u32, lid: u32) {
    for (var e = 0u; e < 4u; e++) {
        let idx = lid + e * 256u;
        let row = idx / TK;
        let kk = idx % TK;
        let r = r0 + row;
        let k = k0 + kk;
        var v = 0.0;
        if (r < p.rows && k < p.in_f) {
            v = f32(w[(p.w_row0 + r) * p.in_f + k]);
        }
        ws[idx] = v;
    }
}

fn load_u(r0: u32, k0: u32, lid: u32) {
    for (var e = 0u; e < 4u; e++) {
        let idx = lid + e * 256u;
        let row = idx / TK;
        let kk = idx % TK;
        let r = r0 + row;
        let k = k0 + kk;
        var v = 0.0;
        if (r < p.rows && k < p.in_f) {
            v = f32(u[(p.up_row0 + r) * p.in_f + k]);
        }
        us[idx] = v;
    }
}

@compute @workgroup_size(16, 16)
fn linear_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let r0 = wid.x * TN;
    let t0 = wid.y * TM;
    var acc: array<f32, 16>;
    for (var k0 = 0u; k0 < p.in_f; k0 += TK) {
        load_x(t0, k0, lid);
        load_w(r0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            var xv: array<f32, 4>;
            var wv: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                xv[i] = xs[(li.y + 16u * i) * TK + kk];
                wv[i] = ws[(li.x + 16u * i) * TK + kk];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i * 4u + j] = fma(xv[i], wv[j], acc[i * 4u + j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let t = t0 + li.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let r = r0 + li.x + 16u * j;
            if (t < p.n && r < p.rows) {
                var v = acc[i * 4u + j];
                if (p.has_bias != 0u) {
                    v += f32(bias[p.col0 + r]);
                }
                let o = t * p.out_cols + p.col0 + r;
                v = act(v, p.act);
                if (p.accumulate != 0u) {
                    v += f32(out[o]);
                }
                out[o] = S(v);
            }
        }
    }
}

@compute @workgroup_size(16, 16)
fn swiglu_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let r0 = wid.x * TN;
    let t0 = wid.y * TM;
    var ag: array<f32, 16>;
    var au: array<f32, 16>;
    for (var k0 = 0u; k0 < p.in_f; k0 += TK) {
        load_x(t0, k0, lid);
        load_w(r0, k0, lid);
        load_u(r0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            var xv: array<f32, 4>;
            var gv: array<f32, 4>;
            var uv: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                xv[i] = xs[(li.y + 16u * i) * TK + kk];
                gv[i] = ws[(li.x + 16u * i) * TK + kk];
                uv[i] = us[(li.x + 16u * i) * TK + kk];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    ag[i * 4u + j] = fma(xv[i], gv[j], ag[i * 4u + j]);
                    au[i * 4u + j] = fma(xv[i], uv[j], au[i * 4u + j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let t = t0 + li.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let r = r0 + li.x + 16u * j;
            if (t < p.n && r < p.rows) {
                let gate = ag[i * 4u + j];
                out[t * p.out_cols + p.col0 + r] = S(act(gate, 2u) * au[i * 4u + j]);
            }
        }
    }
}
