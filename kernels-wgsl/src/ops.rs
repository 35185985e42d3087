//! Launches: one function per kernel family. Each records its dispatches
//! into the pending encoder (nothing is submitted here) and checks the
//! limits of its kernel; the engine's adapter checks the shapes.

use crate::gpu::{Buf, Chunk, DevTensor, Dispatch, Gpu, ARGS_WINDOW, MAX_CONSTS};
use crate::shaders::Kernel;
use crate::{Result, WgpuError};

/// Activation codes of the projection epilogues.
pub const ACT_NONE: u32 = 0;
pub const ACT_RELU: u32 = 1;
pub const ACT_SILU: u32 = 2;

/// Most tokens the skinny projections take; more go to the tiled product.
pub const SKINNY_MAX_TOKENS: usize = 16;
/// Most query rows of the expert attention.
pub const EXPERT_MAX_QUERIES: usize = 16;

fn shape(msg: String) -> WgpuError {
    WgpuError::Shape(msg)
}

fn u(v: usize) -> u32 {
    v as u32
}

/// Chunk pairs of same-shape tensors (their row splits are identical).
fn same_chunks<'a>(
    what: &str,
    a: &'a DevTensor,
    b: &'a DevTensor,
) -> Result<Vec<(&'a Chunk, &'a Chunk)>> {
    if a.chunks.len() != b.chunks.len()
        || a.chunks
            .iter()
            .zip(&b.chunks)
            .any(|(x, y)| (x.row0, x.rows) != (y.row0, y.rows))
    {
        return Err(shape(format!("{what}: tensors split differently")));
    }
    Ok(a.chunks.iter().zip(&b.chunks).collect())
}

/// `out = rmsnorm(x) * w` per row. Row-split activations run one dispatch
/// per chunk.
pub fn rmsnorm(gpu: &Gpu, x: &DevTensor, w: &DevTensor, eps: f32, out: &DevTensor) -> Result<()> {
    let wb = w.single("rmsnorm w")?;
    let pairs = same_chunks("rmsnorm", x, out)?;
    let mut ds = Vec::new();
    for (xc, oc) in pairs.iter() {
        if xc.rows == 0 {
            continue;
        }
        if xc.rows as u64 > gpu.limits.max_compute_workgroups_per_dimension as u64 {
            return Err(shape(format!("rmsnorm: {} rows in one dispatch", xc.rows)));
        }
        ds.push(Dispatch {
            kernel: Kernel::Rmsnorm,
            vec4: false,
            consts: [0; MAX_CONSTS],
            args: vec![u(xc.rows), u(x.cols), eps.to_bits(), 0],
            bufs: vec![&xc.buf, wb, &oc.buf],
            groups: [u(xc.rows), 1, 1],
        });
    }
    if ds.is_empty() {
        return Ok(());
    }
    gpu.run(&ds)
}

/// `x += y` elementwise (per chunk where the tensors are split).
pub fn add(gpu: &Gpu, x: &DevTensor, y: &DevTensor) -> Result<()> {
    let ds: Vec<Dispatch<'_>> = same_chunks("add", x, y)?
        .into_iter()
        .filter(|(xc, _)| xc.rows * x.cols > 0)
        .map(|(xc, yc)| {
            let n = xc.rows * x.cols;
            Dispatch {
                kernel: Kernel::Add,
                vec4: false,
                consts: [0; MAX_CONSTS],
                args: vec![u(n), 0, 0, 0],
                bufs: vec![&xc.buf, &yc.buf],
                groups: gpu.grid((n as u64).div_ceil(256)),
            }
        })
        .collect();
    if ds.is_empty() {
        return Ok(());
    }
    gpu.run(&ds)
}

/// `dst[dst_row + i] = src[rows[i]]`; `src` may be split (one dispatch per
/// chunk that holds picked rows, per 500 or so of them in a list; a run of
/// consecutive rows in a chunk takes one dispatch per 65535 rows).
pub fn gather_rows(
    gpu: &Gpu,
    src: &DevTensor,
    rows: &[usize],
    dst: &DevTensor,
    dst_row: usize,
) -> Result<()> {
    let db = dst.single("gather_rows dst")?;
    // Whole rows in 16-byte loads where the row length allows.
    let (vec4, row_words) = vector_words(gpu, src.cols);
    let per_dispatch = ((ARGS_WINDOW as usize) / 4 - 4) / 2;
    let most_rows = gpu.limits.max_compute_workgroups_per_dimension.max(1) as usize;
    let mut ds = Vec::new();
    for c in &src.chunks {
        // `n` rows of chunk `c`: `run` 1 takes them as the run from the
        // first pair of `pairs`, 0 as the list of pairs.
        let dispatch = |n: usize, run: u32, pairs: &[u32]| {
            let mut args = vec![u(n), u(row_words), run, 0];
            args.extend_from_slice(pairs);
            Dispatch {
                kernel: Kernel::Gather,
                vec4,
                consts: [0; MAX_CONSTS],
                args,
                bufs: vec![&c.buf, db],
                groups: [u(row_words.div_ceil(256)), u(n), 1],
            }
        };
        let pairs: Vec<u32> = rows
            .iter()
            .enumerate()
            .filter(|(_, &r)| r >= c.row0 && r < c.row0 + c.rows)
            .flat_map(|(i, &r)| [u(dst_row + i), u(r - c.row0)])
            .collect();
        // A run (consecutive destination and source rows): its first pair
        // and its length, a dispatch for every `most_rows` rows.
        let n = pairs.len() / 2;
        let run = n > 1
            && (1..n)
                .all(|j| pairs[2 * j] == pairs[0] + u(j) && pairs[2 * j + 1] == pairs[1] + u(j));
        if run {
            for start in (0..n).step_by(most_rows) {
                let first = [pairs[0] + u(start), pairs[1] + u(start)];
                ds.push(dispatch(most_rows.min(n - start), 1, &first));
            }
        } else {
            for part in pairs.chunks(2 * per_dispatch) {
                ds.push(dispatch(part.len() / 2, 0, part));
            }
        }
    }
    if ds.is_empty() {
        return Ok(());
    }
    for batch in ds.chunks(128) {
        gpu.run(batch)?;
    }
    Ok(())
}

/// Argument words of the projection kernels.
#[allow(clippy::too_many_arguments)]
fn proj_args(
    n: usize,
    in_words: usize,
    out_cols: usize,
    col0: usize,
    rows: usize,
    w_row0: usize,
    up_row0: usize,
    bias: bool,
    act: u32,
    accumulate: bool,
    norm: Norm,
) -> Vec<u32> {
    vec![
        u(n),
        u(in_words),
        u(out_cols),
        u(col0),
        u(rows),
        u(w_row0),
        u(up_row0),
        bias as u32,
        act,
        accumulate as u32,
        u(norm.in_f),
        norm.eps.to_bits(),
    ]
}

/// The fused input norm of the skinny projections (`NORM`): x's width and
/// eps; `NONE` for a plain projection.
#[derive(Clone, Copy)]
struct Norm {
    in_f: usize,
    eps: f32,
}

impl Norm {
    const NONE: Norm = Norm { in_f: 0, eps: 0.0 };
}

/// Whether rows of `len` values take the vector load ([`Gpu::vector_load`]),
/// and their length in loads.
fn vector_words(gpu: &Gpu, len: usize) -> (bool, usize) {
    let width = gpu.vector_load().values();
    if len.is_multiple_of(width) {
        (true, len / width)
    } else {
        (false, len)
    }
}

/// Lanes a skinny projection gives each weight row of `in_words` load
/// words: the most of 8, 16, 32, 64 and 128 from `least` up to `most` that
/// leave every lane at least `words` steps of the row (4 by default,
/// [`crate::GpuOptions::skinny_lane_words`]; `least` where none does).
pub fn skinny_lanes(in_words: usize, least: usize, most: usize, words: usize) -> usize {
    [128, 64, 32, 16, 8]
        .into_iter()
        .find(|&l| l <= most && l >= least && in_words >= words * l)
        .unwrap_or(least)
}

/// The most threads a key row takes for the row attention's shuffles:
/// `row_attention.wgsl`'s reduce-scatter spreads a thread's 16 partial dots
/// over at most 16 lanes (f32 loads of head_dim 128 take 32 threads a key,
/// and so the workgroup-memory path).
pub const ROW_SHUFFLE_KEY_THREADS: usize = 16;

/// The fewest workgroups a skinny projection keeps when its threads take
/// several rows ([`skinny_rows`]) by default: about two an SM of a large GPU (132 on
/// the H100 and H200), so that every SM streams weights.
pub const SKINNY_MIN_GROUPS: usize = 256;

/// Weight rows a skinny projection's thread takes over each x load: the
/// most of 4, 2 and 1 up to `most` that leave `rows` rows at least
/// `min_groups` workgroups of `128 / lanes` row groups (1 where none does).
pub fn skinny_rows(rows: usize, lanes: usize, most: usize, min_groups: usize) -> usize {
    [4, 2]
        .into_iter()
        .find(|&r| r <= most && skinny_workgroups(rows, lanes, r) >= min_groups)
        .unwrap_or(1)
}

/// The skinny projections' pipeline constants (`NTOK`, `NORM`, `STEPS`,
/// `LANES`, `ROWS`, `SHUFFLE`; the tiled ones read none).
fn skinny_consts(
    gpu: &Gpu,
    (ntok, norm_on): (u32, u32),
    (rows, lanes, per_thread): (usize, usize, usize),
    swiglu: bool,
) -> [u32; MAX_CONSTS] {
    let workgroups = skinny_workgroups(rows, lanes, per_thread);
    [
        ntok,
        norm_on,
        u(gpu.steps_a_row(per_thread, swiglu, workgroups)),
        u(lanes),
        u(per_thread),
        // The shuffled epilogue stores token t from lane t: lanes enough
        // for every token, or the workgroup-memory one.
        if lanes >= ntok as usize {
            u(gpu.skinny_shuffle.min(lanes))
        } else {
            0
        },
    ]
}

/// Workgroups of a skinny projection over `rows` weight rows: one for each
/// `128 / lanes` row groups of `per_thread` rows.
fn skinny_workgroups(rows: usize, lanes: usize, per_thread: usize) -> usize {
    rows.div_ceil(128 / lanes * per_thread)
}

/// The grid of a projection of `n` tokens over `rows` weight rows: for the
/// skinny kernels a workgroup of 128 threads for each `128 / lanes` row
/// groups of `per_thread` rows (neither is read for the tiled ones).
fn proj_grid(gpu: &Gpu, n: usize, rows: usize, lanes: usize, per_thread: usize) -> [u32; 3] {
    if n <= SKINNY_MAX_TOKENS {
        gpu.grid(skinny_workgroups(rows, lanes, per_thread) as u64)
    } else {
        [u(rows.div_ceil(64)), u(n.div_ceil(64)), 1]
    }
}

/// `out = act(x · wᵀ + bias)`: skinny (each weight row read once for all
/// tokens) for up to 16 tokens, tiled above; one dispatch per weight chunk.
pub fn linear(
    gpu: &Gpu,
    x: &DevTensor,
    w: &DevTensor,
    bias: Option<&DevTensor>,
    act: u32,
    out: &DevTensor,
) -> Result<()> {
    project(gpu, x, w, bias, act, false, None, out)
}

/// `residual += x · wᵀ` (the sum rounded once), as [`linear`].
pub fn linear_residual(
    gpu: &Gpu,
    x: &DevTensor,
    w: &DevTensor,
    residual: &DevTensor,
) -> Result<()> {
    project(gpu, x, w, None, ACT_NONE, true, None, residual)
}

/// `out = (rmsnorm(x) * norm_w) · wᵀ` for up to [`SKINNY_MAX_TOKENS`] rows,
/// the norm inside the skinny projection (no dispatch of its own).
pub fn rmsnorm_linear(
    gpu: &Gpu,
    x: &DevTensor,
    norm_w: &DevTensor,
    eps: f32,
    w: &DevTensor,
    out: &DevTensor,
) -> Result<()> {
    fused_norm_rows("rmsnorm_linear", x)?;
    project(gpu, x, w, None, ACT_NONE, false, Some((norm_w, eps)), out)
}

/// `out = swiglu(rmsnorm(x) * norm_w)` for up to [`SKINNY_MAX_TOKENS`]
/// rows, as [`rmsnorm_linear`].
pub fn rmsnorm_swiglu(
    gpu: &Gpu,
    x: &DevTensor,
    norm_w: &DevTensor,
    eps: f32,
    gate_up: &DevTensor,
    out: &DevTensor,
) -> Result<()> {
    fused_norm_rows("rmsnorm_swiglu", x)?;
    swiglu_with(gpu, x, gate_up, Some((norm_w, eps)), out)
}

fn fused_norm_rows(what: &str, x: &DevTensor) -> Result<()> {
    if x.rows > SKINNY_MAX_TOKENS {
        return Err(shape(format!(
            "{what}: {} rows; the fused norm takes at most {SKINNY_MAX_TOKENS}",
            x.rows
        )));
    }
    Ok(())
}

/// The norm weight's buffer and the kernel's norm arguments (a dummy
/// binding and `Norm::NONE` without one).
fn norm_binding<'a>(
    gpu: &'a Gpu,
    norm: Option<(&'a DevTensor, f32)>,
    in_f: usize,
) -> Result<(&'a Buf, Norm, u32)> {
    Ok(match norm {
        Some((w, eps)) => (w.single("norm weight")?, Norm { in_f, eps }, 1),
        None => (gpu.dummy(), Norm::NONE, 0),
    })
}

#[allow(clippy::too_many_arguments)]
fn project(
    gpu: &Gpu,
    x: &DevTensor,
    w: &DevTensor,
    bias: Option<&DevTensor>,
    act: u32,
    accumulate: bool,
    norm: Option<(&DevTensor, f32)>,
    out: &DevTensor,
) -> Result<()> {
    let (n, in_f) = (x.rows, x.cols);
    if n == 0 {
        return Ok(());
    }
    let xb = x.single("linear x")?;
    let ob = out.single("linear out")?;
    let bb = match bias {
        Some(b) => b.single("linear bias")?,
        None => gpu.dummy(),
    };
    let (nb, nargs, norm_on) = norm_binding(gpu, norm, in_f)?;
    let skinny = n <= SKINNY_MAX_TOKENS;
    let (vec4, words) = vector_words(gpu, in_f);
    let vec4 = skinny && vec4;
    let (kernel, ntok, in_words, lanes) = if skinny {
        (
            Kernel::LinearSkinny,
            u(n),
            words,
            skinny_lanes(
                words,
                gpu.skinny_min_lanes,
                gpu.skinny_lanes,
                gpu.skinny_lane_words,
            ),
        )
    } else {
        (Kernel::LinearTiled, 0, in_f, 32)
    };
    let ds: Vec<Dispatch<'_>> = w
        .chunks
        .iter()
        .map(|c| {
            let per_thread = skinny_rows(
                c.rows,
                lanes,
                gpu.rows_a_thread(lanes),
                gpu.skinny_min_groups,
            );
            Dispatch {
                kernel,
                vec4,
                consts: skinny_consts(gpu, (ntok, norm_on), (c.rows, lanes, per_thread), false),
                args: proj_args(
                    n,
                    in_words,
                    w.rows,
                    c.row0,
                    c.rows,
                    0,
                    0,
                    bias.is_some(),
                    act,
                    accumulate,
                    nargs,
                ),
                bufs: if skinny {
                    vec![xb, &c.buf, bb, ob, nb]
                } else {
                    vec![xb, &c.buf, bb, ob, gpu.dummy()]
                },
                groups: proj_grid(gpu, n, c.rows, lanes, per_thread),
            }
        })
        .collect();
    gpu.run(&ds)
}

/// `out = silu(x · gateᵀ) * (x · upᵀ)`, `gate_up` stacking `[gate; up]`
/// (`2 f` rows). Where the weight is split, one dispatch per run of rows
/// whose gate and up rows each lie in one chunk.
pub fn swiglu(gpu: &Gpu, x: &DevTensor, gate_up: &DevTensor, out: &DevTensor) -> Result<()> {
    swiglu_with(gpu, x, gate_up, None, out)
}

fn swiglu_with(
    gpu: &Gpu,
    x: &DevTensor,
    gate_up: &DevTensor,
    norm: Option<(&DevTensor, f32)>,
    out: &DevTensor,
) -> Result<()> {
    let (n, in_f, f) = (x.rows, x.cols, gate_up.rows / 2);
    if n == 0 || f == 0 {
        return Ok(());
    }
    let xb = x.single("swiglu x")?;
    let ob = out.single("swiglu out")?;
    let (nb, nargs, norm_on) = norm_binding(gpu, norm, in_f)?;
    let skinny = n <= SKINNY_MAX_TOKENS;
    let (vec4, words) = vector_words(gpu, in_f);
    let vec4 = skinny && vec4;
    let (kernel, ntok, in_words, lanes) = if skinny {
        (
            Kernel::SwigluSkinny,
            u(n),
            words,
            skinny_lanes(
                words,
                gpu.skinny_min_lanes,
                gpu.skinny_lanes,
                gpu.skinny_lane_words,
            ),
        )
    } else {
        (Kernel::SwigluTiled, 0, in_f, 32)
    };
    let mut ds = Vec::new();
    let mut j = 0;
    while j < f {
        let cg = &gate_up.chunks[gate_up.chunk_of(j)];
        let cu = &gate_up.chunks[gate_up.chunk_of(f + j)];
        let len = (cg.row0 + cg.rows - j)
            .min(cu.row0 + cu.rows - (f + j))
            .min(f - j);
        let per_thread = skinny_rows(len, lanes, gpu.rows_a_thread(lanes), gpu.skinny_min_groups);
        ds.push(Dispatch {
            kernel,
            vec4,
            consts: skinny_consts(gpu, (ntok, norm_on), (len, lanes, per_thread), true),
            args: proj_args(
                n,
                in_words,
                f,
                j,
                len,
                j - cg.row0,
                f + j - cu.row0,
                false,
                ACT_NONE,
                false,
                nargs,
            ),
            bufs: if skinny {
                vec![xb, &cg.buf, ob, &cu.buf, nb]
            } else {
                vec![xb, &cg.buf, ob, &cu.buf]
            },
            groups: proj_grid(gpu, n, len, lanes, per_thread),
        });
        j += len;
    }
    gpu.run(&ds)
}

/// Attention geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttnGeom {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl AttnGeom {
    pub fn qkv_cols(&self) -> usize {
        (self.heads + 2 * self.kv_heads) * self.head_dim
    }
}

/// One layer of a cache: `[kv_head][position][head_dim]` keys and values.
pub struct KvLayer<'a> {
    pub k: &'a Buf,
    pub v: &'a Buf,
    pub capacity: usize,
}

/// Rotates the q and k heads of `qkv` (rows at positions `start..`) in
/// place and writes rotated keys and the values into `kv`.
pub fn rope_kv_append(
    gpu: &Gpu,
    qkv: &DevTensor,
    g: AttnGeom,
    inv_freq: &Buf,
    kv: KvLayer<'_>,
    start: usize,
) -> Result<()> {
    if !g.head_dim.is_multiple_of(2) {
        return Err(shape(format!("rope: odd head_dim {}", g.head_dim)));
    }
    let total = qkv.rows * (g.heads + 2 * g.kv_heads) * g.head_dim / 2;
    if total == 0 {
        return Ok(());
    }
    gpu.run(&[Dispatch {
        kernel: Kernel::RopeKvAppend,
        vec4: false,
        consts: [0; MAX_CONSTS],
        args: vec![
            u(qkv.rows),
            u(g.heads),
            u(g.kv_heads),
            u(g.head_dim),
            u(start),
            u(kv.capacity),
            u(g.qkv_cols()),
            0,
        ],
        bufs: vec![qkv.single("rope qkv")?, inv_freq, kv.k, kv.v],
        groups: gpu.grid((total as u64).div_ceil(128)),
    }])
}

fn check_head_dim(op: &str, d: usize) -> Result<()> {
    if d == 0 || d > 128 || !128usize.is_multiple_of(d) {
        return Err(shape(format!(
            "{op}: head_dim {d} unsupported (a divisor of 128)"
        )));
    }
    Ok(())
}

/// Causal attention of the rows of `qkv` (positions `start..`) over the
/// cache positions up to each row's own. Up to [`EXPERT_MAX_QUERIES`] rows
/// with a `scratch` (and [`Gpu::append_split`]) take the split kernels of
/// the expert attention with its causal mask: the cache part is positions
/// `0..start` in splits, the rows' own keys (rotated in `qkv` by
/// [`rope_kv_append`]) the last split; more rows, one workgroup per (row,
/// head) over keys `0..=start + row`.
pub fn causal_attention(
    gpu: &Gpu,
    qkv: &DevTensor,
    g: AttnGeom,
    kv: KvLayer<'_>,
    start: usize,
    scratch: Option<&ExpertScratch>,
    out: &DevTensor,
) -> Result<()> {
    check_head_dim("causal_attention", g.head_dim)?;
    if qkv.rows == 0 {
        return Ok(());
    }
    let short = split_fits(qkv.rows, g.head_dim);
    if let Some(scratch) = scratch.filter(|_| gpu.append_split && short) {
        let fixed = Visible::Fixed(u(start));
        return split_attention(gpu, qkv, g, kv, fixed, scratch, out);
    }
    if gpu.row_causal {
        let keys = RowKeys::Causal(u(start));
        return row_attention(gpu, qkv, g, kv, keys, RowOut::Whole, out);
    }
    let scale = 1.0 / (g.head_dim as f32).sqrt();
    gpu.run(&[Dispatch {
        kernel: Kernel::CausalAttention,
        vec4: false,
        consts: [u32::from(gpu.causal_staged), 0, 0, 0, 0, 0],
        args: vec![
            u(qkv.rows),
            u(g.heads),
            u(g.kv_heads),
            u(g.head_dim),
            u(start),
            u(kv.capacity),
            u(g.qkv_cols()),
            scale.to_bits(),
        ],
        bufs: vec![
            qkv.single("causal qkv")?,
            kv.k,
            kv.v,
            out.single("causal out")?,
        ],
        groups: [u(qkv.rows), u(g.heads), 1],
    }])
}

/// Partials of the split expert attention, sized for a cache capacity.
pub struct ExpertScratch {
    pub splits: usize,
    pub heads: usize,
    pub head_dim: usize,
    po: Buf,
    ml: Buf,
}

/// Most cache splits of the split attention.
pub const MAX_SPLITS: usize = 32;

/// Cache splits for a capacity: about `split_keys` positions each (24 by
/// default, [`crate::GpuOptions::split_keys`]), 1 to 8 from 128 up, to
/// [`MAX_SPLITS`] for smaller splits.
pub fn expert_splits(capacity: usize, split_keys: usize) -> usize {
    let most = if split_keys >= 128 { 8 } else { MAX_SPLITS };
    capacity.div_ceil(split_keys.max(1)).clamp(1, most)
}

pub fn expert_scratch(gpu: &Gpu, g: AttnGeom, capacity: usize) -> Result<ExpertScratch> {
    let splits = expert_splits(capacity, gpu.split_keys);
    let q = (splits + 1) * g.heads * EXPERT_MAX_QUERIES;
    Ok(ExpertScratch {
        splits,
        heads: g.heads,
        head_dim: g.head_dim,
        po: gpu.buffer((4 * q * g.head_dim) as u64, "expert partial o")?,
        ml: gpu.buffer((8 * q) as u64, "expert partial m, l")?,
    })
}

/// The expert's attention of the rows of `qkv` over `[kv[0..n_visible]; own
/// keys]`, `n_visible` read from `visible` (a u32) when the work runs.
pub fn expert_attention(
    gpu: &Gpu,
    qkv: &DevTensor,
    g: AttnGeom,
    kv: KvLayer<'_>,
    visible: &Buf,
    scratch: &ExpertScratch,
    out: &DevTensor,
) -> Result<()> {
    // (The split kernels take the head dims that do not divide 128.)
    if gpu.row_expert && check_head_dim("expert_attention", g.head_dim).is_ok() {
        let keys = RowKeys::Expert(visible);
        if gpu.row_split_keys > 0 && split_fits(qkv.rows, g.head_dim) {
            check_scratch(scratch, g)?;
            let splits = row_splits(kv.capacity, gpu.row_split_keys, scratch.splits + 1);
            let to = RowOut::Split { scratch, splits };
            return row_attention(gpu, qkv, g, kv, keys, to, out);
        }
        return row_attention(gpu, qkv, g, kv, keys, RowOut::Whole, out);
    }
    split_attention(gpu, qkv, g, kv, Visible::Device(visible), scratch, out)
}

/// The keys of [`row_attention`]'s rows.
#[derive(Clone, Copy)]
enum RowKeys<'a> {
    /// Row r at position `start + r` sees cache positions `0..=start + r`.
    Causal(u32),
    /// Every row sees cache positions `0..` the u32 in this buffer (when the
    /// work runs), then every row's own key and value in `qkv`.
    Expert(&'a Buf),
}

/// Where [`row_attention`] puts its rows' attention.
#[derive(Clone, Copy)]
enum RowOut<'a> {
    /// Into `out`, one dispatch.
    Whole,
    /// Partials of `splits` splits of each row's keys into `scratch`, then
    /// the split attention's merge into `out` (one row and 128 threads a
    /// workgroup: [`Gpu::row_split_keys`]).
    Split {
        scratch: &'a ExpertScratch,
        splits: usize,
    },
}

/// Splits of the expert's row attention at a cache capacity: about
/// `split_keys` positions each, 1 to `parts` (the scratch's).
pub fn row_splits(capacity: usize, split_keys: usize, parts: usize) -> usize {
    capacity.div_ceil(split_keys.max(1)).clamp(1, parts.max(1))
}

/// Attention of each row of `qkv` over its keys, a workgroup (of
/// [`Gpu::row_threads`]) a (row, head), or a (pair of rows, head) with
/// [`Gpu::row_pairs`], one dispatch (`row_attention.wgsl`); vector loads
/// where the head and the `qkv` rows are whole loads. With
/// [`RowOut::Split`] a workgroup a (row, head, split), then the merge.
fn row_attention(
    gpu: &Gpu,
    qkv: &DevTensor,
    g: AttnGeom,
    kv: KvLayer<'_>,
    keys: RowKeys<'_>,
    to: RowOut<'_>,
    out: &DevTensor,
) -> Result<()> {
    let width = gpu.vector_load().values();
    let vec4 = g.head_dim.is_multiple_of(width) && g.qkv_cols().is_multiple_of(width);
    let scale = 1.0 / (g.head_dim as f32).sqrt();
    let (start, causal, own, visible) = match keys {
        RowKeys::Causal(start) => (start, 1, 0, gpu.dummy()),
        RowKeys::Expert(b) => (u32::MAX, 0, u(qkv.rows), b),
    };
    let (kernel, rows_a_group) = match (gpu.row_pairs, gpu.row_threads) {
        (true, _) => (Kernel::RowAttentionPairs, 2),
        (false, 256) => (Kernel::RowAttention256, 1),
        (false, 512) => (Kernel::RowAttention512, 1),
        (false, _) => (Kernel::RowAttention, 1),
    };
    // A key row's threads (head_dim over the load's values) within one
    // subgroup and the scatter's 16 lanes for the shuffles.
    let key_threads = g.head_dim / if vec4 { width } else { 1 };
    let shuffled = key_threads <= gpu.row_shuffle && key_threads <= ROW_SHUFFLE_KEY_THREADS;
    let qb = qkv.single("row attention qkv")?;
    let ob = out.single("row attention out")?;
    let (kernel, out_bufs, splits) = match to {
        RowOut::Whole => (kernel, vec![ob], 1),
        RowOut::Split { scratch, splits } => (
            Kernel::RowAttentionSplit,
            vec![&scratch.po, &scratch.ml],
            splits,
        ),
    };
    let mut bufs = vec![qb, kv.k, kv.v, visible];
    bufs.extend(out_bufs);
    let attend = Dispatch {
        kernel,
        vec4,
        consts: [
            u(gpu.row_loads),
            u32::from(gpu.row_late_sum),
            u32::from(shuffled),
            u32::from(gpu.row_pipeline),
            0,
            0,
        ],
        args: vec![
            u(g.heads),
            u(g.kv_heads),
            u(g.head_dim),
            u(kv.capacity),
            u(g.qkv_cols()),
            scale.to_bits(),
            start,
            causal,
            own,
            u(qkv.rows),
        ],
        bufs,
        groups: [u(qkv.rows.div_ceil(rows_a_group)), u(g.heads), u(splits)],
    };
    match to {
        RowOut::Whole => gpu.run(&[attend]),
        RowOut::Split { scratch, splits } => {
            let merge = merge_dispatch(gpu, qkv.rows, g, kv.capacity, splits, scratch, ob);
            gpu.run(&[attend, merge])
        }
    }
}

/// The split attention's scratch fits this geometry.
fn check_scratch(scratch: &ExpertScratch, g: AttnGeom) -> Result<()> {
    if scratch.heads != g.heads || scratch.head_dim != g.head_dim {
        return Err(shape(
            "expert_attention: scratch of another geometry".into(),
        ));
    }
    Ok(())
}

/// The split expert attention's arguments (`expert_attention.wgsl`'s
/// Params): `parts` partials a (query, head), the last the own keys' for
/// the split kernels.
fn split_args(nq: usize, g: AttnGeom, capacity: usize, parts: usize, nv_fixed: u32) -> Vec<u32> {
    let scale = 1.0 / (g.head_dim as f32).sqrt();
    vec![
        u(nq),
        u(g.heads),
        u(g.kv_heads),
        u(g.head_dim),
        u(capacity),
        u(g.qkv_cols()),
        u(parts - 1),
        scale.to_bits(),
        nv_fixed,
    ]
}

/// The log-sum-exp merge of `parts` partials a (query, head) in `scratch`
/// into `out`.
fn merge_dispatch<'a>(
    gpu: &Gpu,
    nq: usize,
    g: AttnGeom,
    capacity: usize,
    parts: usize,
    scratch: &'a ExpertScratch,
    out: &'a Buf,
) -> Dispatch<'a> {
    Dispatch {
        kernel: Kernel::ExpertMerge,
        vec4: false,
        consts: [0; MAX_CONSTS],
        args: split_args(nq, g, capacity, parts, u32::MAX),
        bufs: vec![&scratch.po, &scratch.ml, out],
        groups: gpu.grid(((nq * g.heads * g.head_dim) as u64).div_ceil(128)),
    }
}

/// How many cache positions the split attention takes.
#[derive(Clone, Copy)]
enum Visible<'a> {
    /// The u32 in this buffer when the work runs, no mask (the expert).
    Device(&'a Buf),
    /// This many, and own query i sees own keys 0..=i (a short causal
    /// attention at position `start`).
    Fixed(u32),
}

/// What the split kernels take: 1 to [`EXPERT_MAX_QUERIES`] queries, a
/// head_dim of at most 128 and a multiple of 4.
fn split_fits(nq: usize, head_dim: usize) -> bool {
    (1..=EXPERT_MAX_QUERIES).contains(&nq)
        && (4..=128).contains(&head_dim)
        && head_dim.is_multiple_of(4)
}

fn split_attention(
    gpu: &Gpu,
    qkv: &DevTensor,
    g: AttnGeom,
    kv: KvLayer<'_>,
    visible: Visible<'_>,
    scratch: &ExpertScratch,
    out: &DevTensor,
) -> Result<()> {
    let nq = qkv.rows;
    if !split_fits(nq, g.head_dim) {
        return Err(shape(format!(
            "expert_attention: {nq} queries (1 to {EXPERT_MAX_QUERIES}), head_dim {} (a multiple of 4, at most 128)",
            g.head_dim
        )));
    }
    check_scratch(scratch, g)?;
    let (visible, nv_fixed, causal) = match visible {
        Visible::Device(b) => (b, u32::MAX, 0),
        Visible::Fixed(n) => (gpu.dummy(), n, 1),
    };
    let parts = scratch.splits + 1;
    let qb = qkv.single("expert qkv")?;
    let ob = out.single("expert out")?;
    gpu.run(&[
        // The cache splits and, as split `splits`, the own keys.
        Dispatch {
            kernel: Kernel::ExpertSplit,
            vec4: false,
            consts: [u(nq), u(g.head_dim), causal, 0, 0, 0],
            args: split_args(nq, g, kv.capacity, parts, nv_fixed),
            bufs: vec![qb, kv.k, kv.v, visible, &scratch.po, &scratch.ml],
            groups: [u(parts), u(g.heads), 1],
        },
        merge_dispatch(gpu, nq, g, kv.capacity, parts, scratch, ob),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_follow_the_capacity_and_the_split_size() {
        // The default: about 128 positions a split, at most 8.
        assert_eq!(expert_splits(1, 128), 1);
        assert_eq!(expert_splits(208, 128), 2);
        assert_eq!(expert_splits(448, 128), 4);
        assert_eq!(expert_splits(100_000, 128), 8);
        // Smaller splits, at most MAX_SPLITS.
        assert_eq!(expert_splits(208, 24), 9);
        assert_eq!(expert_splits(448, 48), 10);
        assert_eq!(expert_splits(100_000, 24), MAX_SPLITS);
        assert_eq!(expert_splits(0, 24), 1);
    }

    #[test]
    fn skinny_threads_take_rows_while_the_grid_stays_wide() {
        // The expert's QKV (12288 rows, 16 lanes: 8 row groups) takes 4;
        // its o_proj (512 rows, 32 lanes) and SwiGLU (1376, 16) keep 1;
        // the backbone's projections (4096 and more rows, 32 lanes) take 4.
        let m = SKINNY_MIN_GROUPS;
        assert_eq!(skinny_rows(12288, 16, 4, m), 4);
        assert_eq!(skinny_rows(512, 32, 4, m), 1);
        assert_eq!(skinny_rows(1376, 16, 4, m), 1);
        assert_eq!(skinny_rows(4096, 32, 4, m), 4);
        assert_eq!(skinny_rows(11008, 32, 4, m), 4);
        // Two where four would leave too few; never more than asked.
        assert_eq!(skinny_rows(2048, 32, 4, m), 2);
        assert_eq!(skinny_rows(12288, 16, 2, m), 2);
        assert_eq!(skinny_rows(12288, 16, 1, m), 1);
        // The op checks' threshold of 1: every shape takes what it is given.
        assert_eq!(skinny_rows(3, 32, 4, 1), 4);
    }

    #[test]
    fn skinny_rows_take_lanes_by_their_length() {
        // 32 to 32 (the defaults): every row 32.
        assert_eq!(skinny_lanes(512, 32, 32, 4), 32);
        assert_eq!(skinny_lanes(64, 32, 32, 4), 32);
        // Up to 128: the expert's [4096 -> 512] (512 words of 8 halves)
        // 128 lanes, [1376 -> 512] (172) and [512 -> 12288] (64) 32; 64
        // where 128 would leave a lane under 4 steps.
        assert_eq!(skinny_lanes(512, 32, 128, 4), 128);
        assert_eq!(skinny_lanes(172, 32, 128, 4), 32);
        assert_eq!(skinny_lanes(64, 32, 128, 4), 32);
        assert_eq!(skinny_lanes(300, 32, 128, 4), 64);
        assert_eq!(skinny_lanes(1376, 32, 64, 4), 64);
        // From 16: the short rows (64 words) 16, the others as before; a
        // row too short for 4 steps at 16 still takes 16.
        assert_eq!(skinny_lanes(64, 16, 32, 4), 16);
        assert_eq!(skinny_lanes(172, 16, 32, 4), 32);
        assert_eq!(skinny_lanes(512, 16, 128, 4), 128);
        assert_eq!(skinny_lanes(10, 16, 32, 4), 16);
        // 8 words a lane from 8 lanes: the short rows 8, [1376 -> 512] 16,
        // [4096 -> 512] 64; from 16 the short rows keep 16.
        assert_eq!(skinny_lanes(64, 8, 32, 8), 8);
        assert_eq!(skinny_lanes(172, 8, 32, 8), 16);
        assert_eq!(skinny_lanes(512, 8, 128, 8), 64);
        assert_eq!(skinny_lanes(64, 16, 32, 8), 16);
        // 16 words a lane: [1376 -> 512] 8 lanes too.
        assert_eq!(skinny_lanes(172, 8, 32, 16), 8);
    }
}
