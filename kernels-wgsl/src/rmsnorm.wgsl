// RMSNorm over rows: y = x * rsqrt(mean(x^2) + eps) * w. One workgroup per
// row; the fp32 sum of squares by `wg_sum` (the host's reduction prelude:
// subgroup operations where the adapter has them, else a workgroup tree). (The residual
// add happens in the projection before it: linear_skinny.wgsl's accumulate.)
//
// `S` (the storage type, f16 or f32) is defined by the prelude the host
// prepends. Statistics and products are fp32.

struct Params {
    rows: u32,
    cols: u32,
    eps: f32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> x: array<S>;
@group(0) @binding(2) var<storage, read> w: array<S>;
@group(0) @binding(3) var<storage, read_write> y: array<S>;

const WG: u32 = 256u;

fn write_normed(row: u32, lid: u32, sumsq: f32) {
    let cols = p.cols;
    let inv = 1.0 / sqrt(sumsq / f32(cols) + p.eps);
    let base = row * cols;
    for (var c = lid; c < cols; c += WG) {
        y[base + c] = S(f32(x[base + c]) * inv * f32(w[c]));
    }
}

@compute @workgroup_size(256)
fn rmsnorm(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    ln: Lanes,
) {
    let row = wid.x;
    let base = row * p.cols;
    var ss = 0.0;
    for (var c = lid; c < p.cols; c += WG) {
        let v = f32(x[base + c]);
        ss += v * v;
    }
    let total = wg_sum(lid, ln, ss);
    write_normed(row, lid, total);
}
