// Skinny projections for 1..16 tokens: every weight row is read once and
// used for all tokens. `V` is the load type chosen by the host prelude:
// 16 bytes when in_f is a multiple of its values (f16 storage: 8 halves
// packed in a vec4<u32>, in_v = in_f / 8; f32: vec4<f32>, in_v = in_f / 4),
// `S` otherwise (in_v = in_f); `vdot` multiplies two of them in fp32.
//
// Workgroup: 128 threads = RPW row groups x LANES lanes (4 x 32 by
// default; 8 x 16 for short rows, 16 x 8 with `FASTSLOW_WGPU_SKINNY_
// LANE_WORDS`, 2 x 64 or 1 x 128 for long rows on few outputs), each row
// group ROWS weight rows (1, 2 or 4; all pipeline constants). Lane l of row group g accumulates, for each of the NTOK
// tokens (a pipeline constant) and each of its rows, the partial dot
// product over k = l, l + LANES, ...; the LANES partials of each (row,
// token) are summed from workgroup memory by one thread, a row at a time.
// A lane takes its k-steps STEPS at a time (`wbatch`: every weight load of
// the batch issued before any is used; see STEPS below).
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
//
// SHUFFLE = w > 0 (a pipeline constant, `FASTSLOW_WGPU_SKINNY_SHUFFLE`: the
// host's min(LANES, the adapter's least subgroup size)): the lane partials
// are summed in registers over aligned blocks of w lanes by subgroup
// shuffles (`lanes_xor`, a butterfly: every lane of a block ends with its
// sum), and through `red` across the LANES / w blocks only where w < LANES;
// lane t of a row group then stores token t (so the host takes it only
// where LANES >= NTOK). At w = LANES the epilogue has
// no barrier and no workgroup memory (the 2 ROWS + 2 barriers and the
// stash of the default). Assumes a subgroup holds consecutive invocations
// from a multiple of its size (NVIDIA, AMD, Intel and lavapipe do; the op
// checks run it on lavapipe's subgroups of 8: two to sixteen blocks a row).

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
// Weight loads a row a lane issues before it uses any (1, 2, 4 or 8: the
// host's `GpuOptions::skinny_steps`, capped at 16 loads a thread): the K
// loop takes STEPS k-steps at a time, the last batch of a row only those
// inside it.
override STEPS: u32 = 1u;
// Lanes a weight row (8, 16, 32, 64 or 128: the host's `ops::skinny_lanes`),
// row groups a workgroup, and rows a thread (1, 2 or 4: `ops::skinny_rows`).
override LANES: u32 = 32u;
const WG: u32 = 128u;
override RPW: u32 = WG / LANES;
override ROWS: u32 = 1u;
// Lanes a butterfly sums (0: none, the workgroup-memory epilogue).
override SHUFFLE: u32 = 0u;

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

// Up to four weight rows a thread (ROWS, a pipeline constant: 1, 2 or 4),
// all of them over the same x: token t's partial sums in t{t}, row i in its
// component i; with NORM, token t's x . x in sq. Each x load (and its
// unpacking to fp32) then serves ROWS rows instead of one: the skinny
// projections convert every x value once a row, which for 10 tokens is
// ten conversions for each weight value's one (docs/kernels/wgsl.md,
// session 12).
struct Rows {
    t0: vec4<f32>,
    t1: vec4<f32>,
    t2: vec4<f32>,
    t3: vec4<f32>,
    t4: vec4<f32>,
    t5: vec4<f32>,
    t6: vec4<f32>,
    t7: vec4<f32>,
    t8: vec4<f32>,
    t9: vec4<f32>,
    t10: vec4<f32>,
    t11: vec4<f32>,
    t12: vec4<f32>,
    t13: vec4<f32>,
    t14: vec4<f32>,
    t15: vec4<f32>,
    sq: Acc,
}

fn zero_rows() -> Rows {
    return Rows(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), zero_acc());
}

// The terms of one x load with the thread's weight loads at the same k
// (rows past ROWS are zero and never loaded).
fn terms(xv: V, ws: W4, gv: V) -> vec4<f32> {
    var v = vec4<f32>(term(ws.w0, xv, gv), 0.0, 0.0, 0.0);
    if (ROWS > 1u) {
        v.y = term(ws.w1, xv, gv);
    }
    if (ROWS > 2u) {
        v.z = term(ws.w2, xv, gv);
        v.w = term(ws.w3, xv, gv);
    }
    return v;
}

// `a` plus every token's terms of the weight loads `ws` at load index k
// (times the norm weight there with NORM), and with NORM every token's
// x . x: one x load a token for all the thread's rows.
fn rows_dots(a: Rows, k: u32, ws: W4) -> Rows {
    var r = a;
    var gv = ws.w0;
    if (NORM != 0u) {
        gv = gamma[k];
    }
    {
        let x0 = x[k];
        r.t0 += terms(x0, ws, gv);
        if (NORM != 0u) {
            r.sq.a0.x += vsq(x0);
        }
    }
    if (NTOK > 1u) {
        let x1 = x[p.in_v + k];
        r.t1 += terms(x1, ws, gv);
        if (NORM != 0u) {
            r.sq.a0.y += vsq(x1);
        }
    }
    if (NTOK > 2u) {
        let x2 = x[2u * p.in_v + k];
        r.t2 += terms(x2, ws, gv);
        if (NORM != 0u) {
            r.sq.a0.z += vsq(x2);
        }
    }
    if (NTOK > 3u) {
        let x3 = x[3u * p.in_v + k];
        r.t3 += terms(x3, ws, gv);
        if (NORM != 0u) {
            r.sq.a0.w += vsq(x3);
        }
    }
    if (NTOK > 4u) {
        let x4 = x[4u * p.in_v + k];
        r.t4 += terms(x4, ws, gv);
        if (NORM != 0u) {
            r.sq.a1.x += vsq(x4);
        }
    }
    if (NTOK > 5u) {
        let x5 = x[5u * p.in_v + k];
        r.t5 += terms(x5, ws, gv);
        if (NORM != 0u) {
            r.sq.a1.y += vsq(x5);
        }
    }
    if (NTOK > 6u) {
        let x6 = x[6u * p.in_v + k];
        r.t6 += terms(x6, ws, gv);
        if (NORM != 0u) {
            r.sq.a1.z += vsq(x6);
        }
    }
    if (NTOK > 7u) {
        let x7 = x[7u * p.in_v + k];
        r.t7 += terms(x7, ws, gv);
        if (NORM != 0u) {
            r.sq.a1.w += vsq(x7);
        }
    }
    if (NTOK > 8u) {
        let x8 = x[8u * p.in_v + k];
        r.t8 += terms(x8, ws, gv);
        if (NORM != 0u) {
            r.sq.a2.x += vsq(x8);
        }
    }
    if (NTOK > 9u) {
        let x9 = x[9u * p.in_v + k];
        r.t9 += terms(x9, ws, gv);
        if (NORM != 0u) {
            r.sq.a2.y += vsq(x9);
        }
    }
    if (NTOK > 10u) {
        let x10 = x[10u * p.in_v + k];
        r.t10 += terms(x10, ws, gv);
        if (NORM != 0u) {
            r.sq.a2.z += vsq(x10);
        }
    }
    if (NTOK > 11u) {
        let x11 = x[11u * p.in_v + k];
        r.t11 += terms(x11, ws, gv);
        if (NORM != 0u) {
            r.sq.a2.w += vsq(x11);
        }
    }
    if (NTOK > 12u) {
        let x12 = x[12u * p.in_v + k];
        r.t12 += terms(x12, ws, gv);
        if (NORM != 0u) {
            r.sq.a3.x += vsq(x12);
        }
    }
    if (NTOK > 13u) {
        let x13 = x[13u * p.in_v + k];
        r.t13 += terms(x13, ws, gv);
        if (NORM != 0u) {
            r.sq.a3.y += vsq(x13);
        }
    }
    if (NTOK > 14u) {
        let x14 = x[14u * p.in_v + k];
        r.t14 += terms(x14, ws, gv);
        if (NORM != 0u) {
            r.sq.a3.z += vsq(x14);
        }
    }
    if (NTOK > 15u) {
        let x15 = x[15u * p.in_v + k];
        r.t15 += terms(x15, ws, gv);
        if (NORM != 0u) {
            r.sq.a3.w += vsq(x15);
        }
    }
    return r;
}

// Row i's per-token partials (component i of every token).
fn row_of(a: Rows, i: u32) -> Acc {
    return Acc(
        vec4<f32>(a.t0[i], a.t1[i], a.t2[i], a.t3[i]),
        vec4<f32>(a.t4[i], a.t5[i], a.t6[i], a.t7[i]),
        vec4<f32>(a.t8[i], a.t9[i], a.t10[i], a.t11[i]),
        vec4<f32>(a.t12[i], a.t13[i], a.t14[i], a.t15[i]),
    );
}

// A thread's weight loads at one k, one a row (rows past ROWS zero).
struct W4 {
    w0: V,
    w1: V,
    w2: V,
    w3: V,
}

// The load indices of a thread's rows r0 + i RPW, i < 4, of the weight
// whose row 0 is row0; rows past the projection's clamped to r0 (their
// sums are dropped).
fn row_bases(r0: u32, row0: u32) -> vec4<u32> {
    let r = vec4<u32>(r0) + vec4<u32>(0u, 1u, 2u, 3u) * RPW;
    let rows = select(r, vec4<u32>(r0), r >= vec4<u32>(p.rows));
    return (vec4<u32>(row0) + rows) * p.in_v;
}

// Load k of each of the thread's ROWS rows of `w` (bases from row_bases);
// the others are not loaded.
fn wloads(b: vec4<u32>, k: u32) -> W4 {
    var ws = W4(w[b.x + k], V(), V(), V());
    if (ROWS > 1u) {
        ws.w1 = w[b.y + k];
    }
    if (ROWS > 2u) {
        ws.w2 = w[b.z + k];
        ws.w3 = w[b.w + k];
    }
    return ws;
}

// The same from `u` (SwiGLU's up rows; WGSL takes no storage buffer as an
// argument, so each binding has its loader).
fn uloads(b: vec4<u32>, k: u32) -> W4 {
    var ws = W4(u[b.x + k], V(), V(), V());
    if (ROWS > 1u) {
        ws.w1 = u[b.y + k];
    }
    if (ROWS > 2u) {
        ws.w2 = u[b.z + k];
        ws.w3 = u[b.w + k];
    }
    return ws;
}

// A thread's weight loads for the k-steps k + i LANES, i < STEPS.
struct Batch {
    s0: W4,
    s1: W4,
    s2: W4,
    s3: W4,
    s4: W4,
    s5: W4,
    s6: W4,
    s7: W4,
}

// Whether step i of the batch at k is taken: every step below STEPS of a
// full batch (`full`: all inside the row), else those inside the row.
fn in_batch(k: u32, i: u32, full: bool) -> bool {
    return i < STEPS && (full || k + i * LANES < p.in_v);
}

// Every load of the batch at k from `w`, issued before any is used (the
// steps not taken are not loaded). `ubatch` is the same from `u`: WGSL
// takes no storage buffer as an argument, and naming `u` here would bind
// it in the linear pipeline, which has none.
fn wbatch(b: vec4<u32>, k: u32, full: bool) -> Batch {
    let s0 = wloads(b, k);
    var r = Batch(s0, s0, s0, s0, s0, s0, s0, s0);
    if (in_batch(k, 1u, full)) {
        r.s1 = wloads(b, k + LANES);
    }
    if (in_batch(k, 2u, full)) {
        r.s2 = wloads(b, k + 2u * LANES);
    }
    if (in_batch(k, 3u, full)) {
        r.s3 = wloads(b, k + 3u * LANES);
    }
    if (in_batch(k, 4u, full)) {
        r.s4 = wloads(b, k + 4u * LANES);
    }
    if (in_batch(k, 5u, full)) {
        r.s5 = wloads(b, k + 5u * LANES);
    }
    if (in_batch(k, 6u, full)) {
        r.s6 = wloads(b, k + 6u * LANES);
    }
    if (in_batch(k, 7u, full)) {
        r.s7 = wloads(b, k + 7u * LANES);
    }
    return r;
}

fn ubatch(b: vec4<u32>, k: u32, full: bool) -> Batch {
    let s0 = uloads(b, k);
    var r = Batch(s0, s0, s0, s0, s0, s0, s0, s0);
    if (in_batch(k, 1u, full)) {
        r.s1 = uloads(b, k + LANES);
    }
    if (in_batch(k, 2u, full)) {
        r.s2 = uloads(b, k + 2u * LANES);
    }
    if (in_batch(k, 3u, full)) {
        r.s3 = uloads(b, k + 3u * LANES);
    }
    if (in_batch(k, 4u, full)) {
        r.s4 = uloads(b, k + 4u * LANES);
    }
    if (in_batch(k, 5u, full)) {
        r.s5 = uloads(b, k + 5u * LANES);
    }
    if (in_batch(k, 6u, full)) {
        r.s6 = uloads(b, k + 6u * LANES);
    }
    if (in_batch(k, 7u, full)) {
        r.s7 = uloads(b, k + 7u * LANES);
    }
    return r;
}

// `a` plus the batch's steps in k order (the same sums, in the same
// order, as one step at a time).
fn batch_dots(a: Rows, k: u32, ws: Batch, full: bool) -> Rows {
    var r = rows_dots(a, k, ws.s0);
    if (in_batch(k, 1u, full)) {
        r = rows_dots(r, k + LANES, ws.s1);
    }
    if (in_batch(k, 2u, full)) {
        r = rows_dots(r, k + 2u * LANES, ws.s2);
    }
    if (in_batch(k, 3u, full)) {
        r = rows_dots(r, k + 3u * LANES, ws.s3);
    }
    if (in_batch(k, 4u, full)) {
        r = rows_dots(r, k + 4u * LANES, ws.s4);
    }
    if (in_batch(k, 5u, full)) {
        r = rows_dots(r, k + 5u * LANES, ws.s5);
    }
    if (in_batch(k, 6u, full)) {
        r = rows_dots(r, k + 6u * LANES, ws.s6);
    }
    if (in_batch(k, 7u, full)) {
        r = rows_dots(r, k + 7u * LANES, ws.s7);
    }
    return r;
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

// Sums the LANES lane partials of (row group g, token t) = pair j (j <
// RPW * NTOK; `pair`). Pair j starts at lane j % LANES and wraps: at each step
// the threads of a warp read different banks (in lane order they would all
// read the same one, the rows of `red` being 32-float aligned). Four partials a step, all
// read before any is added, into four sums (one read a step waits a
// workgroup-memory round trip each where the driver does not unroll the
// loop: 32 in a row before v3, session 9). Each sum still takes its
// partials in a fixed order.
fn lane_sum(j: u32) -> f32 {
    let g = j % RPW;
    let t = j / RPW;
    let base = t * WG + g * LANES;
    var s0 = 0.0;
    var s1 = 0.0;
    var s2 = 0.0;
    var s3 = 0.0;
    for (var l = 0u; l < LANES; l += 4u) {
        let v0 = red[base + (l + j) % LANES];
        let v1 = red[base + (l + 1u + j) % LANES];
        let v2 = red[base + (l + 2u + j) % LANES];
        let v3 = red[base + (l + 3u + j) % LANES];
        s0 += v0;
        s1 += v1;
        s2 += v2;
        s3 += v3;
    }
    return (s0 + s1) + (s2 + s3);
}

// Sum of v over the SHUFFLE lanes of this lane's aligned block, in every
// lane of it.
fn block_sum(v: f32) -> f32 {
    var s = v;
    for (var m = SHUFFLE / 2u; m > 0u; m = m >> 1u) {
        s += lanes_xor(s, m);
    }
    return s;
}

// With SHUFFLE: for lane t < NTOK of row group g, token t's sum of `vals`
// over the group's LANES lanes (0 for the other lanes): a butterfly in
// each block, then, where the row spans several blocks, the blocks' sums
// through `red` (two barriers; every lane of the workgroup calls this).
fn row_sums(lid: u32, lane: u32, vals: Acc) -> f32 {
    var mine = 0.0;
    for (var t = 0u; t < NTOK; t++) {
        let s = block_sum(tok(vals, t));
        if (LANES == SHUFFLE) {
            if (lane == t) {
                mine = s;
            }
        } else {
            red[t * WG + lid] = s;
        }
    }
    if (LANES > SHUFFLE) {
        workgroupBarrier();
        if (lane < NTOK) {
            // Token `lane`'s block sums: one a block, from the group's lane 0.
            let base = lane * WG + lid - lane;
            var total = 0.0;
            for (var j = 0u; j < LANES; j += SHUFFLE) {
                total += red[base + j];
            }
            mine = total;
        }
        workgroupBarrier();
    }
    return mine;
}

// With NORM and SHUFFLE: 1 / rms of token `lane` (lanes < NTOK; 1 without
// NORM).
fn shuffled_norm_scale(lid: u32, lane: u32, sq: Acc) -> f32 {
    if (NORM != 0u) {
        return inv_rms(row_sums(lid, lane, sq));
    }
    return 1.0;
}

// The workgroup's rows: RPW row groups of ROWS rows each; thread (g, lane)
// takes rows first + g + i RPW, i < ROWS (`first` = the workgroup's first).
@compute @workgroup_size(128)
fn linear_skinny(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = lid / LANES;
    let lane = lid % LANES;
    let first = group_index(wid, nwg) * RPW * ROWS;
    let r0 = first + g;
    var a = zero_rows();
    if (r0 < p.rows) {
        let b = row_bases(r0, p.w_row0);
        // Full batches of STEPS steps, then the row's last steps.
        var k = lane;
        for (; k + (STEPS - 1u) * LANES < p.in_v; k += STEPS * LANES) {
            a = batch_dots(a, k, wbatch(b, k, true), true);
        }
        if (k < p.in_v) {
            a = batch_dots(a, k, wbatch(b, k, false), false);
        }
    }
    if (SHUFFLE != 0u) {
        let inv = shuffled_norm_scale(lid, lane, a.sq);
        for (var i = 0u; i < ROWS; i++) {
            let v = row_sums(lid, lane, row_of(a, i)) * inv;
            let rr = r0 + i * RPW;
            if (lane < NTOK && rr < p.rows) {
                store_linear_out(lane, rr, v);
            }
        }
        return;
    }
    let inv = norm_scale(lid, a.sq);
    for (var i = 0u; i < ROWS; i++) {
        stash(lid, row_of(a, i));
        workgroupBarrier();
        for (var q = 0u; q < PAIRS_A_THREAD; q++) {
            let j = pair(lid, q);
            if (j < RPW * NTOK) {
                let rr = first + i * RPW + j % RPW;
                let v = lane_sum(j) * inv[q];
                if (rr < p.rows) {
                    store_linear_out(j / RPW, rr, v);
                }
            }
        }
        workgroupBarrier();
    }
}

// The (row group, token) pairs a workgroup's epilogue sums, RPW NTOK, are
// up to 2 WG (16 row groups of 8 lanes, 16 tokens): thread lid takes pairs
// lid and lid + WG.
const PAIRS_A_THREAD: u32 = 2u;

fn pair(lid: u32, q: u32) -> u32 {
    return lid + q * WG;
}

// With NORM, 1 / rms of the token of each of the thread's pairs (`pair`)
// that sum a row's lanes (every row group holds the same sums of squares);
// 1 elsewhere. Ends with a barrier (`red` is free again).
fn norm_scale(lid: u32, sq: Acc) -> vec2<f32> {
    var inv = vec2<f32>(1.0);
    if (NORM != 0u) {
        stash(lid, sq);
        workgroupBarrier();
        for (var q = 0u; q < PAIRS_A_THREAD; q++) {
            let j = pair(lid, q);
            if (j < RPW * NTOK) {
                inv[q] = inv_rms(lane_sum(j));
            }
        }
        workgroupBarrier();
    }
    return inv;
}

// As linear_skinny, with each row j's gate row (w_row0 + j of w) and up
// row (up_row0 + j of u): 2 ROWS weight rows a thread over one x load.
@compute @workgroup_size(128)
fn swiglu_skinny(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let g = lid / LANES;
    let lane = lid % LANES;
    let first = group_index(wid, nwg) * RPW * ROWS;
    let r0 = first + g;
    var ag = zero_rows();
    var au = zero_rows();
    if (r0 < p.rows) {
        let gb = row_bases(r0, p.w_row0);
        let ub = row_bases(r0, p.up_row0);
        var k = lane;
        for (; k + (STEPS - 1u) * LANES < p.in_v; k += STEPS * LANES) {
            let gw = wbatch(gb, k, true);
            let uw = ubatch(ub, k, true);
            ag = batch_dots(ag, k, gw, true);
            au = batch_dots(au, k, uw, true);
        }
        if (k < p.in_v) {
            let gw = wbatch(gb, k, false);
            let uw = ubatch(ub, k, false);
            ag = batch_dots(ag, k, gw, false);
            au = batch_dots(au, k, uw, false);
        }
    }
    if (SHUFFLE != 0u) {
        let inv = shuffled_norm_scale(lid, lane, ag.sq);
        for (var i = 0u; i < ROWS; i++) {
            let gate = row_sums(lid, lane, row_of(ag, i)) * inv;
            let up = row_sums(lid, lane, row_of(au, i)) * inv;
            let rr = r0 + i * RPW;
            if (lane < NTOK && rr < p.rows) {
                store_swiglu_out(lane, rr, gate, up);
            }
        }
        return;
    }
    let inv = norm_scale(lid, ag.sq);
    for (var i = 0u; i < ROWS; i++) {
        stash(lid, row_of(ag, i));
        workgroupBarrier();
        var gate = vec2<f32>(0.0);
        for (var q = 0u; q < PAIRS_A_THREAD; q++) {
            let j = pair(lid, q);
            if (j < RPW * NTOK) {
                gate[q] = lane_sum(j) * inv[q];
            }
        }
        workgroupBarrier();
        stash(lid, row_of(au, i));
        workgroupBarrier();
        for (var q = 0u; q < PAIRS_A_THREAD; q++) {
            let j = pair(lid, q);
            if (j < RPW * NTOK) {
                let up = lane_sum(j) * inv[q];
                let rr = first + i * RPW + j % RPW;
                if (rr < p.rows) {
                    store_swiglu_out(j / RPW, rr, gate[q], up);
                }
            }
        }
        workgroupBarrier();
    }
}
