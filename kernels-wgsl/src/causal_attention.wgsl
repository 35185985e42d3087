// Causal cached attention (the backbone). One workgroup of 128 threads per
// (query row, query head); the row at absolute position start + row
// attends to cache positions 0 ..= its own (grouped heads: query head h
// reads kv head h / (heads / kv_heads)). Keys stream in blocks of 128, one
// key per thread for the scores (q staged in workgroup memory, pre-scaled),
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

var<workgroup> qs: array<f32, WG>;
var<workgroup> ps: array<f32, WG>;
var<workgroup> red: array<f32, WG>;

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
    for (var b0 = 0u; b0 < nk; b0 += WG) {
        let key = b0 + lid;
        var s = NEG;
        if (key < nk) {
            let kb = kv_base + key * d;
            var acc = 0.0;
            for (var e = 0u; e < d; e++) {
                acc = fma(qs[e], f32(kc[kb + e]), acc);
            }
            s = acc;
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
        let kend = min(WG, nk - b0);
        for (var kk = sub; kk < kend; kk += nsub) {
            o = fma(ps[kk], f32(vc[kv_base + (b0 + kk) * d + j]), o);
        }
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
