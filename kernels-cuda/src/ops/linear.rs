//! `linear_skinny.cu` and `linear_tc.cu`: projections and the fused SwiGLU,
//! plain, accumulating into the residual stream, or with the RMSNorm before
//! them fused in.
//!
//! Up to [`SKINNY_MAX_TOKENS`] tokens the weight-streaming kernels run (each
//! weight byte read once for all tokens); past that the tensor-core GEMM.
//! Both kernels take any shape; both derive their tiling from the launch
//! (see the `.cu` headers), which is chosen here. `docs/kernels/linear.md`
//! gives the design and the floors.

use super::attention::ReadySignal;
use super::{need, norm};
use crate::gpu::{NormStats, SplitKScratch, StatsOf};
use crate::{launch, CudaError, DevBuf, Gpu, Result, ACT_NONE, ACT_SILU};
use cudarc::driver::{sys::CUfunction_attribute, LaunchConfig};

/// Tokens up to which the skinny (weight-streaming) kernels are used.
pub const SKINNY_MAX_TOKENS: usize = 16;

/// Dynamic shared memory of the tensor-core kernels: a 6-stage ring of
/// 128x32 + 128x32 fp16 tiles, 96 KB (the 64-row variant uses 72 KB of it);
/// within sm_86's 99 KB per block.
const TC_SMEM_BYTES: u32 = 6 * (128 + 128) * 32 * 2;
const TC_THREADS: u32 = 256;

/// `epilogue.cuh`: add the result to what the output holds.
const EPI_ACCUMULATE: i32 = 4;
/// `epilogue.cuh`: with [`EPI_ACCUMULATE`], the skinny kernels read the
/// output they add to right after their wait (unless `FASTSLOW_EARLY_RESIDUAL=0`).
const EPI_EARLY_RESIDUAL: i32 = 8;

/// Most dynamic shared memory the skinny kernels take for the normalized
/// tokens (on top of their 40 KB of static shared memory: 88 KB in all,
/// within sm_86's 99 KB per block). LLaMA-7B's 4096-wide rows fit up to 5
/// tokens (the appends' 4), the expert's 512-wide rows all 16.
const NORM_SMEM_MAX: usize = 48 << 10;

/// Row stride, in halves, of the normalized tokens in shared memory
/// (`norm_stride` in linear_skinny.cu).
fn norm_stride(in_f: usize) -> usize {
    in_f.div_ceil(64) * 64 + 32
}

#[derive(Clone, Copy)]
enum Kind {
    Linear,
    Swiglu,
}

fn to_i32(v: usize, what: &str) -> Result<i32> {
    i32::try_from(v)
        .map_err(|_| CudaError::Shape(format!("{what} = {v} does not fit the kernels' i32")))
}

fn product(a: usize, b: usize, what: &str) -> Result<usize> {
    a.checked_mul(b)
        .ok_or_else(|| CudaError::Shape(format!("{what}: {a} x {b} overflows")))
}

/// The kernels read `x` and `w` while writing `out`: they must not overlap.
fn disjoint(
    out: &DevBuf,
    out_bytes: usize,
    other: &DevBuf,
    other_bytes: usize,
    what: &str,
) -> Result<()> {
    let (a0, a1) = (out.ptr, out.ptr + out_bytes as u64);
    let (b0, b1) = (other.ptr, other.ptr + other_bytes as u64);
    if out_bytes > 0 && other_bytes > 0 && a0 < b1 && b0 < a1 {
        return Err(CudaError::Shape(format!(
            "{what}: output overlaps an input"
        )));
    }
    Ok(())
}

/// Checks every buffer against the shape; `rows` is out_f (linear) or d_ff
/// (swiglu, whose weight holds 2 d_ff rows). Returns the i32 arguments.
#[allow(clippy::too_many_arguments)]
fn check(
    kind: Kind,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    act: i32,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    rows: usize,
) -> Result<(i32, i32, i32)> {
    // Static names: this runs on every launch of a decode step.
    let (name, nx, nw, nout, nb) = match kind {
        Kind::Linear => (
            "linear",
            "linear x",
            "linear w",
            "linear out",
            "linear bias",
        ),
        Kind::Swiglu => (
            "swiglu",
            "swiglu x",
            "swiglu w_gate_up",
            "swiglu out",
            "swiglu bias",
        ),
    };
    if !(ACT_NONE..=ACT_SILU).contains(&(act & !(EPI_ACCUMULATE | EPI_EARLY_RESIDUAL))) {
        return Err(CudaError::Shape(format!(
            "{name}: unknown activation code {act}"
        )));
    }
    let w_rows = match kind {
        Kind::Linear => rows,
        Kind::Swiglu => product(2, rows, "swiglu 2 d_ff")?,
    };
    let x_len = product(n, in_f, name)?;
    let w_len = product(w_rows, in_f, name)?;
    let out_len = product(n, rows, name)?;
    need(x, 0, x_len, nx)?;
    need(w, 0, w_len, nw)?;
    need(out, 0, out_len, nout)?;
    if let Some(b) = bias {
        need(b, 0, rows, nb)?;
        disjoint(out, 2 * out_len, b, 2 * rows, name)?;
    }
    disjoint(out, 2 * out_len, x, 2 * x_len, name)?;
    disjoint(out, 2 * out_len, w, 2 * w_len, name)?;
    to_i32(w_rows, "weight rows")?;
    Ok((
        to_i32(n, "n")?,
        to_i32(in_f, "in_f")?,
        to_i32(rows, "out features")?,
    ))
}

/// Launch of the skinny kernels. A block owns 32 weight rows (16 j of gate
/// and up for swiglu) when that still gives about one block per SM, else 8
/// rows (8 j); the kernel tells the two apart by the grid size. Its warps
/// split K, each with 4 (8 for 8-row blocks) 32-wide k-steps in flight, at
/// most 16 warps (8-row blocks: `Gpu::skinny_small_warps`, 16 by default).
fn skinny_cfg(
    gpu: &Gpu,
    kind: Kind,
    in_f: usize,
    rows: usize,
    shared_mem_bytes: u32,
) -> LaunchConfig {
    let (big_rows, small_rows) = match kind {
        Kind::Linear => (32, 8),
        Kind::Swiglu => (16, 8),
    };
    let big_blocks = rows.div_ceil(big_rows);
    let small_blocks = rows.div_ceil(small_rows);
    // 90% of the SMs busy is worth the 4x better reuse of x of big blocks.
    let big = big_blocks * 10 >= gpu.sm_count * 9 && big_blocks < small_blocks;
    let (blocks, k_steps_per_warp) = if big {
        (big_blocks, 4)
    } else {
        (
            small_blocks,
            if matches!(kind, Kind::Linear) { 8 } else { 4 },
        )
    };
    let k_steps = in_f.div_ceil(32);
    let most = if big { 16 } else { gpu.skinny_small_warps };
    let warps = k_steps.div_ceil(k_steps_per_warp).clamp(1, most);
    LaunchConfig {
        grid_dim: (blocks.clamp(1, i32::MAX as usize) as u32, 1, 1),
        block_dim: (32 * warps as u32, 1, 1),
        shared_mem_bytes,
    }
}

/// The split-K launch of a skinny linear projection (`FASTSLOW_SPLIT_K=1`),
/// if it pays: the 8-row configuration (`skinny`, as [`skinny_cfg`] chose
/// it) leaves at least half the SMs without a row block, and the rows are
/// long (at least 2048: the expert's o_proj, 4096 -> 512). Then K is split
/// in as many parts (up to 4) as give every SM a block, each block's warps
/// sized for its part.
fn split_k_cfg(
    sm_count: usize,
    kind: Kind,
    n: usize,
    in_f: usize,
    rows: usize,
    skinny: &LaunchConfig,
) -> Option<LaunchConfig> {
    let blocks = rows.div_ceil(8);
    let fits = n <= 16 && rows <= SplitKScratch::MAX_ROWS;
    if !matches!(kind, Kind::Linear) || !eight_row_blocks(skinny, rows) || !fits || in_f < 2048 {
        return None;
    }
    let parts = (sm_count / blocks).min(SplitKScratch::MAX_PARTS);
    if parts < 2 {
        return None;
    }
    let warps = in_f.div_ceil(32).div_ceil(parts).div_ceil(8).clamp(1, 16);
    Some(LaunchConfig {
        grid_dim: (blocks as u32, parts as u32, 1),
        block_dim: (32 * warps as u32, 1, 1),
        shared_mem_bytes: 0,
    })
}

/// Launch of the tensor-core kernels, in the tiles of [`tc_tiles`]; the
/// kernel reads the tile shape off the grid (gridDim.x = token tiles,
/// gridDim.y = weight-row tiles; a swiglu tile of 128 rows is 64 j).
fn tc_cfg(gpu: &Gpu, kind: Kind, n: usize, rows: usize) -> LaunchConfig {
    let (m_tiles, n_tiles) = tc_tiles(
        gpu.sm_count,
        tc_slots_per_sm(gpu),
        gpu.tc_waves,
        kind,
        n,
        rows,
    );
    // The kernel strides over tiles, so clamping the grid stays correct.
    LaunchConfig {
        grid_dim: (
            m_tiles.clamp(1, i32::MAX as usize) as u32,
            n_tiles.clamp(1, 65535) as u32,
            1,
        ),
        block_dim: (TC_THREADS, 1, 1),
        shared_mem_bytes: TC_SMEM_BYTES,
    }
}

/// Tensor-core blocks an SM holds at once: its shared memory over the
/// ring's (and 1 KB the driver reserves a block), at least 1.
fn tc_slots_per_sm(gpu: &Gpu) -> usize {
    (gpu.smem_per_sm / (TC_SMEM_BYTES as usize + 1024)).max(1)
}

/// The (token tiles, weight-row tiles) of a tensor-core launch of `n` tokens
/// over `rows` output rows (d_ff for swiglu).
///
/// By default (from H100 measurements, 4096 x 4096: n = 200 is fastest in
/// 64 x 64 tiles, n = 400 in 64 x 128, n = 1024 in 128 x 128): tiles of 128
/// tokens x 128 weight rows when that gives 1.5 blocks an SM, else 64 x 128
/// if that does, else 64 x 64, so that more SMs stream the weights.
///
/// `by_waves` (`FASTSLOW_TC_WAVES=1`): the tile whose launch takes the
/// fewest block-times, counting whole waves of `slots_per_sm x sm_count`
/// resident blocks, a 64 x 128 block costing 0.59 and a 64 x 64 block 0.36
/// of a 128 x 128 one (half and a quarter of the work at 85 % and 70 % of
/// its rate: the rates that make this rule give the three H100 thresholds
/// above). Where the default leaves a last, mostly idle wave (LLaMA-7B's
/// gate and up at n = 200: 344 blocks of 128 x 128 on 264 slots) it takes
/// smaller tiles, and where one wave of big tiles fits (its QKV at n =
/// 200: 192 blocks) it keeps them.
fn tc_tiles(
    sm_count: usize,
    slots_per_sm: usize,
    by_waves: bool,
    kind: Kind,
    n: usize,
    rows: usize,
) -> (usize, usize) {
    let (per128, per64) = match kind {
        Kind::Linear => (128, 64),
        Kind::Swiglu => (64, 32),
    };
    let (n128, n64) = (rows.div_ceil(per128), rows.div_ceil(per64));
    let (m128, m64) = (n.div_ceil(128), n.div_ceil(64));
    let options = [(m128, n128, 1.0), (m64, n128, 0.59), (m64, n64, 0.36)];
    if by_waves {
        let slots = (slots_per_sm * sm_count).max(1);
        let cost = |&(m, r, block): &(usize, usize, f64)| (m * r).div_ceil(slots) as f64 * block;
        // The first (largest) of the cheapest: ties keep the bigger tiles.
        let best = options.iter().fold(options[0], |best, o| {
            if cost(o) < cost(&best) - 1e-9 {
                *o
            } else {
                best
            }
        });
        return (best.0, best.1);
    }
    let enough = |blocks: usize| 2 * blocks >= 3 * sm_count;
    let pick = options
        .iter()
        .take(2)
        .find(|(m, r, _)| enough(m * r))
        .unwrap_or(&options[2]);
    (pick.0, pick.1)
}

/// Raises the dynamic shared memory limit of the kernels that need more
/// than the default 48 KB (with their static shared memory): the
/// tensor-core ring ([`TC_SMEM_BYTES`]) and the normalized tokens of the
/// skinny kernels ([`NORM_SMEM_MAX`]). Called once by `Gpu::new`.
pub(crate) fn allow_dynamic_shared_memory(gpu: &Gpu) -> Result<()> {
    gpu.ctx.bind_to_thread()?;
    let limits = [
        ("linear_tc_f16", TC_SMEM_BYTES as usize),
        ("swiglu_tc_f16", TC_SMEM_BYTES as usize),
        ("linear_tc2_f16", TC_SMEM_BYTES as usize),
        ("swiglu_tc2_f16", TC_SMEM_BYTES as usize),
        ("linear_skinny_normed_f16", NORM_SMEM_MAX),
        ("swiglu_skinny_normed_f16", NORM_SMEM_MAX),
        ("linear_skinny_prenormed_f16", NORM_SMEM_MAX),
        ("swiglu_skinny_prenormed_f16", NORM_SMEM_MAX),
    ];
    for (name, bytes) in limits {
        gpu.func(name)?.set_attribute(
            CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
            bytes as i32,
        )?;
    }
    Ok(())
}

#[derive(Clone, Copy, PartialEq)]
enum Path {
    Auto,
    Skinny,
    Tc,
}

/// The kernel of each kind, path and tensor-core version
/// (`FASTSLOW_TC`: 1 = BK 32, 2 = BK 64; `linear_tc.cu`).
fn kernel_name(kind: Kind, skinny: bool, tc_version: u8) -> &'static str {
    match (kind, skinny, tc_version) {
        (Kind::Linear, true, _) => "linear_skinny_f16",
        (Kind::Swiglu, true, _) => "swiglu_skinny_f16",
        (Kind::Linear, false, 2) => "linear_tc2_f16",
        (Kind::Swiglu, false, 2) => "swiglu_tc2_f16",
        (Kind::Linear, false, _) => "linear_tc_f16",
        (Kind::Swiglu, false, _) => "swiglu_tc_f16",
    }
}

/// One projection of either kind on the chosen path. `rows` is out_f
/// (linear) or d_ff (swiglu); swiglu has no bias and no activation code.
/// `epi` is the activation code, with [`EPI_ACCUMULATE`] for `out += ..`
/// (linear only). `norm`: the norm weight and eps for the skinny kernel to
/// normalize x with first (the caller checked [`can_fuse_norm`]).
#[allow(clippy::too_many_arguments)]
fn run(
    gpu: &Gpu,
    kind: Kind,
    path: Path,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    epi: i32,
    norm: Option<(&DevBuf, f32)>,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    rows: usize,
) -> Result<()> {
    let (nn, k, o) = check(kind, x, w, bias, epi, out, n, in_f, rows)?;
    if n == 0 || rows == 0 {
        return Ok(());
    }
    let skinny = match path {
        Path::Auto => n <= SKINNY_MAX_TOKENS,
        Path::Skinny => true,
        Path::Tc => false,
    };
    let name = match (kind, norm.is_some()) {
        (Kind::Linear, true) => "linear_skinny_normed_f16",
        (Kind::Swiglu, true) => "swiglu_skinny_normed_f16",
        _ => kernel_name(kind, skinny, gpu.tc_version),
    };
    let (np, eps) = match norm {
        Some((nw, eps)) => {
            need(nw, 0, in_f, "norm weight")?;
            (nw.ptr, eps)
        }
        None => (0, 0.0),
    };
    let cfg = if skinny {
        let smem = if norm.is_some() {
            (n.min(16) * norm_stride(in_f) * 2) as u32
        } else {
            0
        };
        skinny_cfg(gpu, kind, in_f, rows, smem)
    } else {
        if norm.is_some() {
            return Err(CudaError::Shape(
                "the tensor-core projections take no fused norm".into(),
            ));
        }
        tc_cfg(gpu, kind, n, rows)
    };
    let (xp, wp, op, e) = (x.ptr, w.ptr, out.ptr, epi);
    let bp: u64 = bias.map_or(0, |b| b.ptr);
    if let (Some(sk), true, false) = (&gpu.split_k, skinny, norm.is_some()) {
        if let Some(cfg) = split_k_cfg(gpu.sm_count, kind, n, in_f, rows, &cfg) {
            let (pp, cp, ahead) = (sk.part.ptr, sk.counters.ptr, gpu.take_ahead());
            return launch!(gpu, "linear_skinny_splitk_f16", cfg; xp, wp, bp, op, nn, k, o, e, pp, cp, ahead);
        }
    }
    if !skinny {
        return match kind {
            Kind::Linear => launch!(gpu, name, cfg; xp, wp, bp, op, nn, k, o, e),
            Kind::Swiglu => launch!(gpu, name, cfg; xp, wp, op, nn, k, o),
        };
    }
    // The skinny kernels carry the prefetch hint left for this launch.
    let ahead = gpu.take_ahead();
    match (kind, norm.is_some()) {
        (Kind::Linear, true) => {
            launch!(gpu, name, cfg; xp, wp, bp, op, nn, k, o, e, np, eps, ahead)
        }
        (Kind::Swiglu, true) => launch!(gpu, name, cfg; xp, wp, op, nn, k, o, np, eps, ahead),
        (Kind::Linear, false) => launch!(gpu, name, cfg; xp, wp, bp, op, nn, k, o, e, ahead),
        (Kind::Swiglu, false) => launch!(gpu, name, cfg; xp, wp, op, nn, k, o, ahead),
    }
}

/// Whether the skinny kernel can normalize `x` itself: few tokens, the
/// vector layout (`in_f % 8 == 0`, 16-byte aligned) and the normalized rows
/// within [`NORM_SMEM_MAX`]; and `FASTSLOW_FUSE_NORM=1` ([`Gpu::fuse_norm`]).
fn can_fuse_norm(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    norm_w: &DevBuf,
    n: usize,
    in_f: usize,
) -> bool {
    gpu.fuse_norm
        && n <= SKINNY_MAX_TOKENS
        && vector_layout(&[x, w, norm_w], in_f)
        && n.min(16) * norm_stride(in_f) * 2 <= NORM_SMEM_MAX
}

/// The skinny kernels' vector path: rows of a multiple of 8 halves and
/// every base 16-byte aligned (so every row is).
fn vector_layout(bufs: &[&DevBuf], in_f: usize) -> bool {
    in_f.is_multiple_of(8) && bufs.iter().all(|b| b.ptr.is_multiple_of(16))
}

fn run_linear(
    gpu: &Gpu,
    path: Path,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    act: i32,
    out: &DevBuf,
    (n, in_f, out_f): (usize, usize, usize),
) -> Result<()> {
    run(
        gpu,
        Kind::Linear,
        path,
        x,
        w,
        bias,
        act,
        None,
        out,
        n,
        in_f,
        out_f,
    )
}

fn run_swiglu(
    gpu: &Gpu,
    path: Path,
    x: &DevBuf,
    w_gate_up: &DevBuf,
    out: &DevBuf,
    (n, in_f, d_ff): (usize, usize, usize),
) -> Result<()> {
    run(
        gpu,
        Kind::Swiglu,
        path,
        x,
        w_gate_up,
        None,
        ACT_NONE,
        None,
        out,
        n,
        in_f,
        d_ff,
    )
}

/// `out[n, out_f] = act(x[n, in_f] · w[out_f, in_f]ᵀ + bias)`; `act` is one
/// of `ACT_NONE`, `ACT_RELU`, `ACT_SILU`. Skinny kernel up to
/// [`SKINNY_MAX_TOKENS`] tokens, tensor cores past that; `n == 0` does nothing.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    act: i32,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    out_f: usize,
) -> Result<()> {
    run_linear(gpu, Path::Auto, x, w, bias, act, out, (n, in_f, out_f))
}

/// `out[n, d_ff] = silu(x · gateᵀ) * (x · upᵀ)` with `w_gate_up = [gate; up]` `[2 d_ff, in_f]`.
#[allow(clippy::too_many_arguments)]
pub fn swiglu(
    gpu: &Gpu,
    x: &DevBuf,
    w_gate_up: &DevBuf,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    d_ff: usize,
) -> Result<()> {
    run_swiglu(gpu, Path::Auto, x, w_gate_up, out, (n, in_f, d_ff))
}

/// `residual[n, out_f] += x[n, in_f] · w[out_f, in_f]ᵀ`, rounded once: the
/// output projections (attention, FFN down) adding into the residual stream.
///
/// With norm statistics on ([`Gpu`]'s `FASTSLOW_NORM_STATS`), at most
/// [`SKINNY_MAX_TOKENS`] tokens and a residual at least
/// [`Gpu::norm_stats_min_cols`] wide (and not narrower than
/// [`Gpu::self_norm_max_cols`], below which the next pre-norm takes its own),
/// the kernel also leaves the sums of squares of `residual`'s rows on the
/// stream, for the next pre-norm projection of `residual` to use if nothing
/// else is issued in between ([`rmsnorm_linear`]). Otherwise the skinny
/// kernel reads the residual it adds to right after its wait
/// ([`Gpu::early_residual`]).
#[allow(clippy::too_many_arguments)]
pub fn linear_residual(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    residual: &DevBuf,
    n: usize,
    in_f: usize,
    out_f: usize,
) -> Result<()> {
    let early = if gpu.early_residual {
        EPI_EARLY_RESIDUAL
    } else {
        0
    };
    let epi = ACT_NONE | EPI_ACCUMULATE | early;
    // Where the next pre-norm takes its own statistics nobody reads these.
    let norm_stats = gpu
        .norm_stats
        .as_ref()
        .filter(|_| out_f >= gpu.self_norm_max_cols);
    if let Some(stats) = norm_stats {
        let cfg = skinny_cfg(gpu, Kind::Linear, in_f, out_f, 0);
        let parts = stats_parts(&cfg, out_f);
        let wide = out_f >= gpu.norm_stats_min_cols;
        if (1..=SKINNY_MAX_TOKENS).contains(&n) && parts <= NormStats::MAX_PARTS && wide {
            let (nn, k, o) = check(Kind::Linear, x, w, None, epi, residual, n, in_f, out_f)?;
            let mut stats = stats.lock().unwrap();
            let (xp, wp, rp, sp, ahead) =
                (x.ptr, w.ptr, residual.ptr, stats.buf.ptr, gpu.take_ahead());
            launch!(gpu, "linear_skinny_residual_stats_f16", cfg; xp, wp, rp, nn, k, o, sp, ahead)?;
            stats.holds = Some(StatsOf {
                ptr: residual.ptr,
                rows: n,
                cols: out_f,
                parts,
                issued: gpu.issued(),
            });
            return Ok(());
        }
    }
    run_linear(gpu, Path::Auto, x, w, None, epi, residual, (n, in_f, out_f))
}

/// Whether a skinny launch over `rows` outputs runs 8 rows a block: the
/// kernel derives its configuration from the grid, 8 rows a block when the
/// grid has a block for each 8 (else 32 for linear).
fn eight_row_blocks(cfg: &LaunchConfig, rows: usize) -> bool {
    cfg.grid_dim.0 as usize >= rows.div_ceil(8)
}

/// Row blocks of a skinny launch over `rows` outputs: the parts of its norm
/// statistics.
fn stats_parts(cfg: &LaunchConfig, rows: usize) -> usize {
    rows.div_ceil(if eight_row_blocks(cfg, rows) { 8 } else { 32 })
}

/// The statistics of `x` (`bufs`: x, w, the norm weight) on this stream, if
/// the launch just before wrote them for exactly this tensor and the
/// pre-normed kernel can take it.
fn current_stats(gpu: &Gpu, bufs: [&DevBuf; 3], n: usize, in_f: usize) -> Option<(u64, usize)> {
    let stats = gpu.norm_stats.as_ref()?.lock().unwrap();
    let of = stats.holds?;
    let x = bufs[0];
    let current = of.ptr == x.ptr && of.rows == n && of.cols == in_f && of.issued == gpu.issued();
    (current && prenormed_fits(bufs, in_f)).then_some((stats.buf.ptr, of.parts))
}

/// Whether the pre-normed kernels take these operands (`bufs`: x, w, the
/// norm weight): the vector layout, and gamma's `in_f` halves within their
/// dynamic shared memory.
fn prenormed_fits(bufs: [&DevBuf; 3], in_f: usize) -> bool {
    vector_layout(&bufs, in_f) && in_f * 2 <= NORM_SMEM_MAX
}

/// `out = rmsnorm(x) * norm_w · wᵀ`: the norm inside the skinny kernel where
/// it can be (its own sums of squares below [`Gpu::self_norm_max_cols`], the
/// producer's statistics, or `can_fuse_norm`), else `normed = rmsnorm(x) *
/// norm_w` first (`normed` is scratch; unspecified afterwards).
#[allow(clippy::too_many_arguments)]
pub fn rmsnorm_linear(
    gpu: &Gpu,
    x: &DevBuf,
    norm_w: &DevBuf,
    eps: f32,
    w: &DevBuf,
    normed: &DevBuf,
    out: &DevBuf,
    (n, in_f, out_f): (usize, usize, usize),
) -> Result<()> {
    pre_normed(
        gpu,
        Kind::Linear,
        x,
        (norm_w, eps),
        w,
        normed,
        out,
        (n, in_f, out_f),
    )
}

/// `out = swiglu(rmsnorm(x) * norm_w)`, the norm fused as in [`rmsnorm_linear`].
#[allow(clippy::too_many_arguments)]
pub fn rmsnorm_swiglu(
    gpu: &Gpu,
    x: &DevBuf,
    norm_w: &DevBuf,
    eps: f32,
    w_gate_up: &DevBuf,
    normed: &DevBuf,
    out: &DevBuf,
    (n, in_f, d_ff): (usize, usize, usize),
) -> Result<()> {
    pre_normed(
        gpu,
        Kind::Swiglu,
        x,
        (norm_w, eps),
        w_gate_up,
        normed,
        out,
        (n, in_f, d_ff),
    )
}

/// A projection of either kind after the norm: fused, or the norm kernel
/// into `normed` and the plain projection.
#[allow(clippy::too_many_arguments)]
fn pre_normed(
    gpu: &Gpu,
    kind: Kind,
    x: &DevBuf,
    (norm_w, eps): (&DevBuf, f32),
    w: &DevBuf,
    normed: &DevBuf,
    out: &DevBuf,
    (n, in_f, rows): (usize, usize, usize),
) -> Result<()> {
    let stats = if own_stats(gpu, [x, w, norm_w], n, in_f) {
        Some((norm_w.ptr, 0))
    } else {
        current_stats(gpu, [x, w, norm_w], n, in_f)
    };
    if let Some(stats) = stats {
        let signal = ReadySignal::default();
        return launch_prenormed(
            gpu,
            kind,
            x,
            (norm_w, eps),
            w,
            out,
            (n, in_f, rows),
            stats,
            signal,
        );
    }
    if can_fuse_norm(gpu, x, w, norm_w, n, in_f) {
        let norm = Some((norm_w, eps));
        return run(
            gpu,
            kind,
            Path::Skinny,
            x,
            w,
            None,
            ACT_NONE,
            norm,
            out,
            n,
            in_f,
            rows,
        );
    }
    norm::rmsnorm(gpu, x, norm_w, normed, n, in_f, eps)?;
    run(
        gpu,
        kind,
        Path::Auto,
        normed,
        w,
        None,
        ACT_NONE,
        None,
        out,
        n,
        in_f,
        rows,
    )
}

/// Inputs narrower than `self_norm_max_cols` (FASTSLOW_SELF_NORM): the
/// pre-normed kernels with no statistics (parts 0) take them from their own
/// loads of x.
fn own_stats(gpu: &Gpu, bufs: [&DevBuf; 3], n: usize, in_f: usize) -> bool {
    in_f < gpu.self_norm_max_cols
        && (1..=SKINNY_MAX_TOKENS).contains(&n)
        && prenormed_fits(bufs, in_f)
}

/// The pre-normed skinny kernel of `kind` with x's statistics `(ss_part,
/// parts)` (parts 0: its own; ss_part then unused), `signal` its readiness
/// count (the linear kind's; none: default).
#[allow(clippy::too_many_arguments)]
fn launch_prenormed(
    gpu: &Gpu,
    kind: Kind,
    x: &DevBuf,
    (norm_w, eps): (&DevBuf, f32),
    w: &DevBuf,
    out: &DevBuf,
    (n, in_f, rows): (usize, usize, usize),
    (sp, parts): (u64, usize),
    signal: ReadySignal,
) -> Result<()> {
    let (nn, k, o) = check(kind, x, w, None, ACT_NONE, out, n, in_f, rows)?;
    need(norm_w, 0, in_f, "norm weight")?;
    let cfg = skinny_cfg(gpu, kind, in_f, rows, (in_f * 2) as u32);
    let (xp, wp, op, gp) = (x.ptr, w.ptr, out.ptr, norm_w.ptr);
    let parts = to_i32(parts, "norm statistics parts")?;
    let ahead = gpu.take_ahead();
    match kind {
        Kind::Linear => launch!(gpu, "linear_skinny_prenormed_f16", cfg;
            xp, wp, op, nn, k, o, gp, sp, parts, eps, ahead, signal),
        Kind::Swiglu => launch!(gpu, "swiglu_skinny_prenormed_f16", cfg;
            xp, wp, op, nn, k, o, gp, sp, parts, eps, ahead),
    }
}

/// [`rmsnorm_linear`] on the pre-normed kernel with its own statistics,
/// counting the columns it stores into `signal`'s readiness counters
/// (`attention::rmsnorm_qkv_expert_attention_ready`). `Ok(false)`, nothing
/// launched, where that kernel does not take the operands.
#[allow(clippy::too_many_arguments)]
pub(crate) fn rmsnorm_linear_signalling(
    gpu: &Gpu,
    x: &DevBuf,
    norm_w: &DevBuf,
    eps: f32,
    w: &DevBuf,
    out: &DevBuf,
    (n, in_f, out_f): (usize, usize, usize),
    signal: ReadySignal,
) -> Result<bool> {
    if !own_stats(gpu, [x, w, norm_w], n, in_f) {
        return Ok(false);
    }
    let dims = (n, in_f, out_f);
    launch_prenormed(
        gpu,
        Kind::Linear,
        x,
        (norm_w, eps),
        w,
        out,
        dims,
        (norm_w.ptr, 0),
        signal,
    )?;
    Ok(true)
}

/// [`linear`] forced onto the skinny kernel (correct for any `n`, fast up to 16).
#[allow(clippy::too_many_arguments)]
pub fn linear_skinny(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    act: i32,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    out_f: usize,
) -> Result<()> {
    run_linear(gpu, Path::Skinny, x, w, bias, act, out, (n, in_f, out_f))
}

/// [`linear`] forced onto the tensor-core kernel (any `n`).
#[allow(clippy::too_many_arguments)]
pub fn linear_tc(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    bias: Option<&DevBuf>,
    act: i32,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    out_f: usize,
) -> Result<()> {
    run_linear(gpu, Path::Tc, x, w, bias, act, out, (n, in_f, out_f))
}

/// [`swiglu`] forced onto the skinny kernel (correct for any `n`, fast up to 16).
#[allow(clippy::too_many_arguments)]
pub fn swiglu_skinny(
    gpu: &Gpu,
    x: &DevBuf,
    w_gate_up: &DevBuf,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    d_ff: usize,
) -> Result<()> {
    run_swiglu(gpu, Path::Skinny, x, w_gate_up, out, (n, in_f, d_ff))
}

/// [`swiglu`] forced onto the tensor-core kernel (any `n`).
#[allow(clippy::too_many_arguments)]
pub fn swiglu_tc(
    gpu: &Gpu,
    x: &DevBuf,
    w_gate_up: &DevBuf,
    out: &DevBuf,
    n: usize,
    in_f: usize,
    d_ff: usize,
) -> Result<()> {
    run_swiglu(gpu, Path::Tc, x, w_gate_up, out, (n, in_f, d_ff))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensor_core_tiles_by_default_and_by_waves() {
        // An H100 / H200: 132 SMs, two 96 KB blocks an SM.
        let tiles = |waves, kind, n, rows| tc_tiles(132, 2, waves, kind, n, rows);
        // The default: the H100's measured thresholds at 4096 x 4096.
        assert_eq!(tiles(false, Kind::Linear, 200, 4096), (4, 64)); // 64 x 64
        assert_eq!(tiles(false, Kind::Linear, 400, 4096), (7, 32)); // 64 x 128
        assert_eq!(tiles(false, Kind::Linear, 1024, 4096), (8, 32)); // 128 x 128
        assert_eq!(tiles(false, Kind::Swiglu, 200, 11008), (2, 172));
        assert_eq!(tiles(false, Kind::Linear, 200, 12288), (4, 96));
        // By waves: the same three at 4096 x 4096 ...
        assert_eq!(tiles(true, Kind::Linear, 200, 4096), (4, 64));
        assert_eq!(tiles(true, Kind::Linear, 400, 4096), (7, 32));
        assert_eq!(tiles(true, Kind::Linear, 1024, 4096), (8, 32));
        // ... gate and up at n = 200 in 64 x 128 (688 blocks, 3 waves, not
        // 344 blocks of 128 x 128 in 2), QKV in one wave of 128 x 128.
        assert_eq!(tiles(true, Kind::Swiglu, 200, 11008), (4, 172));
        assert_eq!(tiles(true, Kind::Linear, 200, 12288), (2, 96));
        // A small card (28 SMs, one block each): 64 x 128, 5 waves at 0.59
        // against 3 of 128 x 128 at 1.0 and 10 of 64 x 64 at 0.36.
        assert_eq!(tc_tiles(28, 1, true, Kind::Linear, 200, 4096), (4, 32));
    }

    /// A skinny launch of `blocks` row blocks (what `skinny_cfg` returns).
    fn skinny(blocks: usize) -> LaunchConfig {
        LaunchConfig {
            grid_dim: (blocks as u32, 1, 1),
            block_dim: (512, 1, 1),
            shared_mem_bytes: 0,
        }
    }

    #[test]
    fn split_k_takes_the_short_grids_of_long_rows_only() {
        // The expert's o_proj on 132 SMs: 64 row blocks of 8, K in 2 parts
        // of 64 k-steps, 8 warps each.
        let cfg = split_k_cfg(132, Kind::Linear, 10, 4096, 512, &skinny(64)).unwrap();
        assert_eq!(cfg.grid_dim, (64, 2, 1));
        assert_eq!(cfg.block_dim, (256, 1, 1));
        // A handful of rows: as many parts as the SMs allow, at most 4.
        let cfg = split_k_cfg(132, Kind::Linear, 1, 4096, 10, &skinny(2)).unwrap();
        assert_eq!(cfg.grid_dim, (2, 4, 1));
        assert_eq!(cfg.block_dim, (128, 1, 1));
        // Rows too short (the expert's down, 1376 -> 512), the grid already
        // big (32-row blocks), too many rows or tokens, SwiGLU, too few SMs.
        assert!(split_k_cfg(132, Kind::Linear, 10, 1376, 512, &skinny(64)).is_none());
        assert!(split_k_cfg(132, Kind::Linear, 4, 4096, 4096, &skinny(128)).is_none());
        assert!(split_k_cfg(132, Kind::Linear, 4, 4096, 4096, &skinny(512)).is_none());
        assert!(split_k_cfg(132, Kind::Linear, 17, 4096, 512, &skinny(64)).is_none());
        assert!(split_k_cfg(132, Kind::Swiglu, 10, 4096, 512, &skinny(64)).is_none());
        assert!(split_k_cfg(84, Kind::Linear, 10, 4096, 512, &skinny(64)).is_none());
    }
}
