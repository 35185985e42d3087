// The expert's attention: each of the nq query rows of `qkv` (all heads)
// over the concatenated keys [K cache 0 .. n_visible ; own keys of qkv] and
// the values likewise, no mask, n_visible read from a device buffer when the
// work runs (clamped to the capacity). Flash-decoding in two entry points:
//
// expert_split, 128 threads a workgroup, grid (splits + 1, heads): block
//   (s, h), s < splits, takes cache positions [s nv / splits, (s + 1) nv /
//   splits) of kv head h / group; block (splits, h) takes the nq own keys
//   and values from `qkv` (a branch uniform over the workgroup picks the
//   source; one dispatch for both). All NQ queries of head h are
//   staged (pre-scaled, fp32) in workgroup memory, rows padded to D + 1 so
//   that threads reading the same dim of different queries hit different
//   banks; keys go in blocks of BK = 12: the block's keys are first copied
//   into workgroup memory (coalesced, all loads of a thread independent; v2
//   read them from the buffer inside each thread's 128-long dot product, one
//   dependent global load a multiply-add), then the scores of every (query,
//   key) pair, consecutive threads on consecutive queries of one key; a
//   per-query online softmax in fp32 while the other threads copy the
//   block's values over the keys; then P.V with each thread owning NC =
//   ceil(NQ D / 128) (query, dim) outputs. NQ and D are pipeline constants, so every loop bound is known
//   when the pipeline is built. It writes unnormalised partials: m (running
//   max), l (sum of exp), o. An empty split writes m = -3e38, l = 0, o = 0.
// expert_merge, one thread per (query, head, dim): the log-sum-exp merge
//   out = sum_s exp(m_s - M) o_s / sum_s exp(m_s - M) l_s, M = max_s m_s.
//   The own-keys split is never empty, so the denominator is at least 1.
//
// Partials of split s (the own keys: s = splits), head h, query i at
// q = (s heads + h) nq + i: ml[2q] = m, ml[2q + 1] = l, po[q d + j] = o_j.
// Limits: nq <= 16, head_dim <= 128.

struct Params {
    nq: u32,
    heads: u32,
    kv_heads: u32,
    d: u32,
    cap: u32,
    qkv_cols: u32,
    splits: u32,
    scale: f32,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<S>;
@group(0) @binding(2) var<storage, read> kcache: array<S>;
@group(0) @binding(3) var<storage, read> vcache: array<S>;
@group(0) @binding(4) var<storage, read> visible: array<u32>;
@group(0) @binding(5) var<storage, read_write> po: array<f32>;
@group(0) @binding(6) var<storage, read_write> ml: array<f32>;
@group(0) @binding(7) var<storage, read_write> out: array<S>;

const WG: u32 = 128u;
const BK: u32 = 12u;
const NQ_MAX: u32 = 16u;
const NEG: f32 = -3.0e38;
// Row stride of the staged keys and values: D + 2 values, so that the rows
// of one column fall in different banks for 2- and 4-byte values alike.
const KS: u32 = 130u; // 128 + 2

override NQ: u32 = 10u;
override D: u32 = 128u;
override NC: u32 = (NQ * D + WG - 1u) / WG;

override QS_STRIDE: u32 = D + 1u;
// 15.4 KB in f32 storage, 12.3 KB in f16: within WebGPU's default 16 KB.
var<workgroup> qs: array<f32, 2064>; // NQ_MAX * (128 + 1)
var<workgroup> kv: array<S, 1560>; // BK * KS: the block's keys, then its values
var<workgroup> ss: array<f32, 192>; // NQ_MAX * BK
var<workgroup> ms: array<f32, NQ_MAX>;
var<workgroup> ls: array<f32, NQ_MAX>;
var<workgroup> als: array<f32, NQ_MAX>;

// Element `idx` of the keys (values) of this block's source: the cache, or
// the own keys of `qkv` (`own` is the same for the whole workgroup).
fn key_at(own: bool, idx: u32) -> S {
    if (own) {
        return qkv[idx];
    }
    return kcache[idx];
}

fn value_at(own: bool, idx: u32) -> S {
    if (own) {
        return qkv[idx];
    }
    return vcache[idx];
}

@compute @workgroup_size(128)
fn expert_split(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let h = wid.y;
    let g = h / (p.heads / p.kv_heads);
    let s = wid.x;
    let own = s == p.splits;
    // Key p, dim j of kv head g at kb0 + p * key_stride + j (vb0: values).
    var k0 = 0u;
    var k1 = NQ;
    var kb0 = (p.heads + g) * D;
    var vb0 = (p.heads + p.kv_heads + g) * D;
    var key_stride = p.qkv_cols;
    if (!own) {
        let nv = min(visible[0], p.cap);
        k0 = s * nv / p.splits;
        k1 = (s + 1u) * nv / p.splits;
        kb0 = g * p.cap * D;
        vb0 = kb0;
        key_stride = D;
    }

    for (var e = lid; e < NQ * D; e += WG) {
        let i = e / D;
        let j = e % D;
        qs[i * QS_STRIDE + j] = f32(qkv[i * p.qkv_cols + h * D + j]) * p.scale;
    }
    if (lid < NQ_MAX) {
        ms[lid] = NEG;
        ls[lid] = 0.0;
    }

    var acc: array<f32, NQ_MAX>;
    for (var b0 = k0; b0 < k1; b0 += BK) {
        let nb = min(BK, k1 - b0);
        // The block's keys into workgroup memory, coalesced (consecutive
        // threads, consecutive dims), every load of a thread independent.
        for (var e = lid; e < nb * D; e += WG) {
            let kk = e / D;
            let j = e % D;
            kv[kk * KS + j] = key_at(own, kb0 + (b0 + kk) * key_stride + j);
        }
        workgroupBarrier();
        // Scores of every (query, key) pair of the block, from workgroup memory.
        for (var e = lid; e < NQ * BK; e += WG) {
            let i = e % NQ;
            let kk = e / NQ;
            var sc = NEG;
            if (kk < nb) {
                var a = 0.0;
                for (var j = 0u; j < D; j++) {
                    a = fma(qs[i * QS_STRIDE + j], f32(kv[kk * KS + j]), a);
                }
                sc = a;
            }
            ss[i * BK + kk] = sc;
        }
        workgroupBarrier();
        // Online softmax, one thread per query; then everyone stages the
        // block's values where its keys were.
        if (lid < NQ) {
            let i = lid;
            var mb = NEG;
            for (var kk = 0u; kk < nb; kk++) {
                mb = max(mb, ss[i * BK + kk]);
            }
            let m_new = max(ms[i], mb);
            let alpha = exp(ms[i] - m_new);
            var sum = 0.0;
            for (var kk = 0u; kk < BK; kk++) {
                var pv = 0.0;
                if (kk < nb) {
                    pv = exp(ss[i * BK + kk] - m_new);
                }
                ss[i * BK + kk] = pv;
                sum += pv;
            }
            ls[i] = ls[i] * alpha + sum;
            ms[i] = m_new;
            als[i] = alpha;
        }
        for (var e = lid; e < nb * D; e += WG) {
            let kk = e / D;
            let j = e % D;
            kv[kk * KS + j] = value_at(own, vb0 + (b0 + kk) * key_stride + j);
        }
        workgroupBarrier();
        // P.V: thread lid owns outputs e = lid + WG c.
        for (var c = 0u; c < NC; c++) {
            let e = lid + WG * c;
            if (e < NQ * D) {
                let i = e / D;
                let j = e % D;
                var a = acc[c] * als[i];
                for (var kk = 0u; kk < nb; kk++) {
                    a = fma(ss[i * BK + kk], f32(kv[kk * KS + j]), a);
                }
                acc[c] = a;
            }
        }
        workgroupBarrier();
    }

    let q0 = (s * p.heads + h) * NQ;
    for (var c = 0u; c < NC; c++) {
        let e = lid + WG * c;
        if (e < NQ * D) {
            po[q0 * D + e] = acc[c];
        }
    }
    if (lid < NQ) {
        ml[2u * (q0 + lid)] = ms[lid];
        ml[2u * (q0 + lid) + 1u] = ls[lid];
    }
}

@compute @workgroup_size(128)
fn expert_merge(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let idx = (wid.x + wid.y * nwg.x) * WG + lid;
    let d = p.d;
    if (idx >= p.nq * p.heads * d) {
        return;
    }
    let j = idx % d;
    let h = (idx / d) % p.heads;
    let i = idx / (d * p.heads);
    var big = NEG;
    for (var s = 0u; s <= p.splits; s++) {
        big = max(big, ml[2u * ((s * p.heads + h) * p.nq + i)]);
    }
    var num = 0.0;
    var den = 0.0;
    for (var s = 0u; s <= p.splits; s++) {
        let q = (s * p.heads + h) * p.nq + i;
        let l = ml[2u * q + 1u];
        if (l > 0.0) {
            let wgt = exp(ml[2u * q] - big);
            num += wgt * po[q * d + j];
            den += wgt * l;
        }
    }
    out[i * p.heads * d + h * d + j] = S(num / den);
}
