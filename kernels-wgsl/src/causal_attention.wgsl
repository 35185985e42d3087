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
            for (var x = lid; x < nsb * d; x += WG) {
                let kk = x / d;
                kst[kk * KS + x % d] = kc[kv_base + (b0 + k0 + kk) * d + x % d];
            }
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
