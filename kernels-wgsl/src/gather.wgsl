// Row gather: dst[pairs[2i]] = src[pairs[2i + 1]] for i < n, rows of `cols`
// values (the embedding lookup; picking the rows the heads read); or, with
// `run` set, the run dst[pairs[0] + i] = src[pairs[1] + i] for i < n (a
// range of rows in one dispatch, where a list of pairs takes one for every
// 500 rows: the bench's copy ceiling moves 65536 rows). `src` is
// one chunk of a row-split tensor: the host groups the picked rows by chunk
// and dispatches once per chunk, with chunk-local source rows.
// Rows are copied in `V`s, the projections' vector load (16 bytes where
// the row length is a multiple of its values, else one value): `cols` is
// the row length in `V`s. Grid: (ceil(cols / 256), n).

struct Params {
    n: u32,
    cols: u32,
    run: u32,
    _b: u32,
    pairs: array<u32>,
}

@group(0) @binding(0) var<storage, read> p: Params;
@group(0) @binding(1) var<storage, read> src: array<V>;
@group(0) @binding(2) var<storage, read_write> dst: array<V>;

@compute @workgroup_size(256)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let i = wid.y;
    let c = wid.x * 256u + lid;
    if (i < p.n && c < p.cols) {
        var d = p.pairs[0] + i;
        var s = p.pairs[1] + i;
        if (p.run == 0u) {
            d = p.pairs[2u * i];
            s = p.pairs[2u * i + 1u];
        }
        dst[d * p.cols + c] = src[s * p.cols + c];
    }
}
