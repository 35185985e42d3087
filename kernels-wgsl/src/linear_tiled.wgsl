// Tiled matrix product for prefill (more than 16 tokens):
// out[t][col0 + r] = epilogue(x[t] . w[w_row0 + r]) over a 64 (tokens) x 64
// (weight rows) output tile per workgroup of 16 x 16 threads. K is staged
// through workgroup memory in slices of 16, converted to fp32 on load and
// zero-filled past the edges, stored K-major as vec4s of 4 consecutive
// tokens (or weight rows): thread (tx, ty) owns tokens 4 ty .. 4 ty + 3 and
// rows 4 tx .. 4 tx + 3, and each step of the slice is two 16-byte reads
// of workgroup memory (the 16 threads of a row read 16 consecutive vec4s,
// the others broadcast) and four vec4 FMAs.
//
// The accumulators are named vec4s, never an array: naga emits loops that
// drivers may not unroll (gfx-rs/wgpu#6521), and a dynamically indexed
// function-local array then lives in local memory, one load and one store
// an FMA. v1 (an array of 16, K slices read with a stride of 16 words: an
// 8-way bank conflict) ran at 0.35 TFLOP/s on the H200.
//
// Grid: (ceil(rows / 64), ceil(n / 64)). Epilogues (projection_epilogue.wgsl,
// shared with linear_skinny.wgsl): bias + activation (+ out when
// `accumulate`), or the fused SwiGLU (gate rows from `w`, up rows from `u`,
// both accumulated by the same threads).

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
// vec4s in one K step of a tile: 64 / 4.
const QV: u32 = 16u;

// Three [TK][QV] tiles of vec4s (slice row k, values 4 q .. 4 q + 3 of the
// tile) at XS, WS and US (SwiGLU only): one array, as naga takes no
// pointer to workgroup memory as an argument.
const XS: u32 = 0u;
const WS: u32 = 256u;
const US: u32 = 512u;
var<workgroup> tiles: array<vec4<f32>, 768>;

// Value (row, k) of the x tile (src 0), the weight rows (1) or the up rows
// (2), zero past the edges.
fn tile_value(src: u32, row: u32, k: u32) -> f32 {
    if (k >= p.in_f) {
        return 0.0;
    }
    switch (src) {
        case 0u: {
            if (row < p.n) {
                return f32(x[row * p.in_f + k]);
            }
        }
        case 1u: {
            if (row < p.rows) {
                return f32(w[(p.w_row0 + row) * p.in_f + k]);
            }
        }
        default: {
            if (row < p.rows) {
                return f32(u[(p.up_row0 + row) * p.in_f + k]);
            }
        }
    }
    return 0.0;
}

// Thread lid stages 4 consecutive k of one tile row (row lid / 4, k from
// 4 (lid % 4)) of source `src` starting at row0: one value of each of 4
// slice rows of the tile at `dst`, all 4 loads before the stores.
fn stage(dst: u32, src: u32, row0: u32, k0: u32, lid: u32) {
    let row = lid / 4u;
    let kq = (lid % 4u) * 4u;
    let v0 = tile_value(src, row0 + row, k0 + kq);
    let v1 = tile_value(src, row0 + row, k0 + kq + 1u);
    let v2 = tile_value(src, row0 + row, k0 + kq + 2u);
    let v3 = tile_value(src, row0 + row, k0 + kq + 3u);
    let q = row / 4u;
    let c = row % 4u;
    tiles[dst + kq * QV + q][c] = v0;
    tiles[dst + (kq + 1u) * QV + q][c] = v1;
    tiles[dst + (kq + 2u) * QV + q][c] = v2;
    tiles[dst + (kq + 3u) * QV + q][c] = v3;
}

// One output row's 4 columns: token t, rows r .. r + 3 of the tile.
fn store_linear(t: u32, r: u32, acc: vec4<f32>) {
    if (t >= p.n) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        let rr = r + j;
        if (rr < p.rows) {
            store_linear_out(t, rr, acc[j]);
        }
    }
}

fn store_swiglu(t: u32, r: u32, gate: vec4<f32>, up: vec4<f32>) {
    if (t >= p.n) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        let rr = r + j;
        if (rr < p.rows) {
            store_swiglu_out(t, rr, gate[j], up[j]);
        }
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
    // a{i}: token 4 ty + i, rows 4 tx .. 4 tx + 3.
    var a0 = vec4<f32>(0.0);
    var a1 = vec4<f32>(0.0);
    var a2 = vec4<f32>(0.0);
    var a3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.in_f; k0 += TK) {
        stage(XS, 0u, t0, k0, lid);
        stage(WS, 1u, r0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let xv = tiles[XS + kk * QV + li.y];
            let wv = tiles[WS + kk * QV + li.x];
            a0 = fma(vec4<f32>(xv.x), wv, a0);
            a1 = fma(vec4<f32>(xv.y), wv, a1);
            a2 = fma(vec4<f32>(xv.z), wv, a2);
            a3 = fma(vec4<f32>(xv.w), wv, a3);
        }
        workgroupBarrier();
    }
    let t = t0 + 4u * li.y;
    let r = r0 + 4u * li.x;
    store_linear(t, r, a0);
    store_linear(t + 1u, r, a1);
    store_linear(t + 2u, r, a2);
    store_linear(t + 3u, r, a3);
}

@compute @workgroup_size(16, 16)
fn swiglu_tiled(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) li: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let r0 = wid.x * TN;
    let t0 = wid.y * TM;
    var g0 = vec4<f32>(0.0);
    var g1 = vec4<f32>(0.0);
    var g2 = vec4<f32>(0.0);
    var g3 = vec4<f32>(0.0);
    var u0 = vec4<f32>(0.0);
    var u1 = vec4<f32>(0.0);
    var u2 = vec4<f32>(0.0);
    var u3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.in_f; k0 += TK) {
        stage(XS, 0u, t0, k0, lid);
        stage(WS, 1u, r0, k0, lid);
        stage(US, 2u, r0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let xv = tiles[XS + kk * QV + li.y];
            let gv = tiles[WS + kk * QV + li.x];
            let uv = tiles[US + kk * QV + li.x];
            g0 = fma(vec4<f32>(xv.x), gv, g0);
            g1 = fma(vec4<f32>(xv.y), gv, g1);
            g2 = fma(vec4<f32>(xv.z), gv, g2);
            g3 = fma(vec4<f32>(xv.w), gv, g3);
            u0 = fma(vec4<f32>(xv.x), uv, u0);
            u1 = fma(vec4<f32>(xv.y), uv, u1);
            u2 = fma(vec4<f32>(xv.z), uv, u2);
            u3 = fma(vec4<f32>(xv.w), uv, u3);
        }
        workgroupBarrier();
    }
    let t = t0 + 4u * li.y;
    let r = r0 + 4u * li.x;
    store_swiglu(t, r, g0, u0);
    store_swiglu(t + 1u, r, g1, u1);
    store_swiglu(t + 2u, r, g2, u2);
    store_swiglu(t + 3u, r, g3, u3);
}
