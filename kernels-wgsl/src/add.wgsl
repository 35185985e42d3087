// Elementwise residual add: x += y over `n` elements, fp32 arithmetic.
// One thread per element; the grid may be 2-D when n / 256 exceeds the
// per-dimension workgroup limit.

struct Params {
    n: u32,
    _a: u32,
    _b: u32,
    _c: u32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<S>;
@group(0) @binding(2) var<storage, read> y: array<S>;

@compute @workgroup_size(256)
fn add(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let i = (wid.x + wid.y * nwg.x) * 256u + lid;
    if (i < p.n) {
        x[i] = S(f32(x[i]) + f32(y[i]));
    }
}
