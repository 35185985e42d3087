//! `causal_attention.cu` and `expert_attention.cu`: attention over the KV
//! cache (prefill and append) and the action expert's split attention.
//! Design, floors and timings: `docs/kernels/attention.md`.

use super::{f16_bytes, need};
use crate::{launch, CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// Attention geometry: a fused QKV row holds `heads` query heads, then
/// `kv_heads` key heads, then `kv_heads` value heads, each `head_dim` wide;
/// query head `h` reads kv head `h / (heads / kv_heads)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttnGeom {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl AttnGeom {
    pub fn qkv_width(&self) -> usize {
        (self.heads + 2 * self.kv_heads) * self.head_dim
    }

    /// Fails unless the kernels support this geometry: `head_dim` one of
    /// 16, 32, 64, 128 and `heads` a positive multiple of `kv_heads`.
    pub fn check(&self, what: &str) -> Result<()> {
        if !matches!(self.head_dim, 16 | 32 | 64 | 128)
            || self.kv_heads == 0
            || self.heads == 0
            || !self.heads.is_multiple_of(self.kv_heads)
        {
            return Err(CudaError::Shape(format!(
                "{what}: unsupported geometry {self:?} (head_dim 16, 32, 64 or 128; heads a multiple of kv_heads)"
            )));
        }
        Ok(())
    }
}

/// One layer of a KV cache: keys and values laid out
/// `[layer][kv_head][position][head_dim]` in two buffers of fp16.
#[derive(Debug, Clone, Copy)]
pub struct KvLayer<'a> {
    pub k: &'a DevBuf,
    pub v: &'a DevBuf,
    pub layer: usize,
    pub capacity: usize,
}

impl KvLayer<'_> {
    /// Device pointers to this layer's keys and values, after checking that
    /// both buffers hold the whole layer.
    pub(crate) fn layer_ptrs(&self, geom: AttnGeom, what: &str) -> Result<(u64, u64)> {
        let len = geom.kv_heads * self.capacity * geom.head_dim;
        let offset = self.layer * len;
        need(
            self.k,
            offset,
            len,
            &format!("{what} K cache layer {}", self.layer),
        )?;
        need(
            self.v,
            offset,
            len,
            &format!("{what} V cache layer {}", self.layer),
        )?;
        let bytes = f16_bytes(offset) as u64;
        Ok((self.k.ptr + bytes, self.v.ptr + bytes))
    }
}

/// A size as a kernel's `int` argument.
pub(crate) fn as_i32(x: usize, what: &str) -> Result<i32> {
    i32::try_from(x).map_err(|_| CudaError::Shape(format!("{what}: {x} does not fit an i32")))
}

/// Scratch of the split expert attention, sized once for a cache capacity.
///
/// `max_splits` is the number of cache splits S; every (head, query) row has
/// S + 1 fp32 partials (the last one over the rows' own keys), partial
/// `p = (s * heads + h) * n_q + i` for split `s`, head `h`, query `i` (`n_q`
/// the launch's query count):
/// `partial_ml[2p] = m` (running max of score * log2(e), -inf if the split
/// is empty), `partial_ml[2p + 1] = l` (sum of exp2(score * log2(e) - m)),
/// `partial_o[p * head_dim + d]` = sum of exp2(score * log2(e) - m) * `v[d]`
/// (unnormalized; 0 if empty).
/// `done` holds one i32 counter per kv head (zero between launches): the
/// last block of a head to finish merges its rows.
pub struct ExpertScratch {
    pub partial_o: DevBuf,
    pub partial_ml: DevBuf,
    pub done: DevBuf,
    /// The readiness counters (`FASTSLOW_ATTN_READY`): one a kv head, zero
    /// between launches ([`rmsnorm_qkv_expert_attention_ready`]).
    pub ready: DevBuf,
    pub max_splits: usize,
    /// Blocks a kv head's cluster takes where the cluster kernel may run
    /// (the cache splits and the own keys, at least 2; [`cluster_blocks`]);
    /// 0 where it does not.
    pub cluster_blocks: usize,
    /// The most query rows a launch may have.
    pub n_q: usize,
    /// The geometry the scratch was sized for.
    pub geom: AttnGeom,
}

/// The expert's query rows at most (its 10 tokens, with room to spare).
pub const EXPERT_MAX_QUERIES: usize = 16;

/// Keys a cache split should hold at least (at full capacity): fewer makes
/// the fixed per-block cost and the partials dominate.
const MIN_KEYS_PER_SPLIT: usize = 64;

/// Cache splits for `kv_heads` heads over `capacity` positions: enough
/// blocks for two per SM, each split holding at least 64 keys at capacity.
/// The splits share out `n_visible` evenly at run time, so every length
/// keeps all of them busy.
pub fn expert_splits(sm_count: usize, kv_heads: usize, capacity: usize) -> usize {
    let fill = (2 * sm_count.max(1)).div_ceil(kv_heads.max(1));
    let by_keys = (capacity / MIN_KEYS_PER_SPLIT).max(1);
    fill.min(by_keys).max(1)
}

/// Causal attention of `n` query rows of `qkv` at positions `start..` over
/// cache positions `0..=own position`; `out` is `[n, heads * head_dim]`.
pub fn causal_attention(
    gpu: &Gpu,
    qkv: &DevBuf,
    n: usize,
    geom: AttnGeom,
    kv: KvLayer<'_>,
    start: usize,
    out: &DevBuf,
) -> Result<()> {
    geom.check("causal_attention")?;
    if start + n > kv.capacity {
        return Err(CudaError::Shape(format!(
            "causal_attention: rows {start}..{} past the cache capacity {}",
            start + n,
            kv.capacity
        )));
    }
    need(qkv, 0, n * geom.qkv_width(), "causal_attention qkv")?;
    need(
        out,
        0,
        n * geom.heads * geom.head_dim,
        "causal_attention out",
    )?;
    let (kp, vp) = kv.layer_ptrs(geom, "causal_attention")?;
    if n == 0 {
        return Ok(());
    }
    // Warps per 16-row query tile: few rows (an append) split the keys of
    // each tile 4 ways instead of leaving 3 warps idle.
    let wk: i32 = match n {
        0..=16 => 4,
        17..=32 => 2,
        _ => 1,
    };
    let rows_per_block = 64 / wk as usize;
    let cfg = LaunchConfig {
        grid_dim: (n.div_ceil(rows_per_block) as u32, geom.heads as u32, 1),
        block_dim: (128, 1, 1),
        shared_mem_bytes: 0,
    };
    let (qp, op) = (qkv.ptr, out.ptr);
    let n_ = as_i32(n, "causal_attention n")?;
    let heads = as_i32(geom.heads, "causal_attention heads")?;
    let kv_heads = as_i32(geom.kv_heads, "causal_attention kv_heads")?;
    let head_dim = geom.head_dim as i32;
    let capacity = as_i32(kv.capacity, "causal_attention capacity")?;
    let start_ = as_i32(start, "causal_attention start")?;
    launch!(gpu, "causal_attention_f16", cfg;
        qp, kp, vp, op, n_, heads, kv_heads, head_dim, capacity, start_, wk)
}

/// Scratch for queries of up to `n_q` rows over caches of up to `capacity` positions.
pub fn expert_scratch(
    gpu: &Gpu,
    n_q: usize,
    geom: AttnGeom,
    capacity: usize,
) -> Result<ExpertScratch> {
    geom.check("expert_scratch")?;
    if n_q == 0 || n_q > EXPERT_MAX_QUERIES {
        return Err(CudaError::Shape(format!(
            "expert_scratch: {n_q} query rows (1..={EXPERT_MAX_QUERIES})"
        )));
    }
    let splits = expert_splits(gpu.sm_count, geom.kv_heads, capacity);
    // Whether a launch takes the clusters depends on its own rows (at most
    // `n_q`), so the size is chosen wherever any launch may.
    let cluster_blocks = if clusters_on(gpu) {
        cluster_blocks(gpu, geom, splits)
    } else {
        0
    };
    if let Some((tiles, blocks)) = resident_blocks(gpu, geom, n_q, capacity, splits) {
        tracing::info!(
            "expert attention: keys resident in shared memory, {tiles} tiles of {TILE_KEYS} a block of {} warps, {blocks} blocks a kv head at the capacity of {capacity}",
            gpu.attn_resident_warps
        );
    }
    let rows = (splits + 1) * geom.heads * n_q;
    let done = gpu.alloc(4 * geom.kv_heads)?;
    gpu.memset(&done, 0)?;
    let ready = gpu.alloc(4 * geom.kv_heads)?;
    gpu.memset(&ready, 0)?;
    Ok(ExpertScratch {
        partial_o: gpu.alloc(4 * rows * geom.head_dim)?,
        partial_ml: gpu.alloc(4 * rows * 2)?,
        done,
        ready,
        max_splits: splits,
        cluster_blocks,
        n_q,
        geom,
    })
}

/// What both expert attention launches check; the layer's K and V pointers.
fn expert_checks(
    geom: AttnGeom,
    kv: KvLayer<'_>,
    n_q: usize,
    visible: &DevBuf,
    scratch: &ExpertScratch,
    (qkv, out): (&DevBuf, &DevBuf),
    what: &str,
) -> Result<(u64, u64)> {
    geom.check(what)?;
    if geom != scratch.geom {
        return Err(CudaError::Shape(format!(
            "{what}: geometry {geom:?}, scratch sized for {:?}",
            scratch.geom
        )));
    }
    if n_q == 0 || n_q > scratch.n_q {
        return Err(CudaError::Shape(format!(
            "{what}: {n_q} query rows, scratch holds 1..={}",
            scratch.n_q
        )));
    }
    need(qkv, 0, n_q * geom.qkv_width(), &format!("{what} qkv"))?;
    need(
        out,
        0,
        n_q * geom.heads * geom.head_dim,
        &format!("{what} out"),
    )?;
    if visible.bytes < 4 {
        return Err(CudaError::Shape(format!(
            "{what}: `visible` must hold one i32"
        )));
    }
    kv.layer_ptrs(geom, what)
}

/// The expert's attention: every query row of `qkv` (`n_q` rows) over keys
/// `[cache 0..n_visible; the rows' own keys]`, no mask, split across the
/// cache length with a log-sum-exp merge. `n_visible` is read on the device
/// from `visible` (one i32, clamped to `0..=capacity`), so a captured graph
/// serves every length. `ready`: the readiness counters that start each kv
/// head's cluster (their buffer, the columns a counter must reach; only
/// after a projection that fills them,
/// [`rmsnorm_qkv_expert_attention_ready`]); `None`: the attention waits for
/// the kernel before, as every kernel does.
#[allow(clippy::too_many_arguments)]
pub fn expert_attention(
    gpu: &Gpu,
    qkv: &DevBuf,
    n_q: usize,
    geom: AttnGeom,
    kv: KvLayer<'_>,
    visible: &DevBuf,
    scratch: &ExpertScratch,
    out: &DevBuf,
    ready: Option<(&DevBuf, i32)>,
) -> Result<()> {
    let (kp, vp) = expert_checks(
        geom,
        kv,
        n_q,
        visible,
        scratch,
        (qkv, out),
        "expert_attention",
    )?;
    // FASTSLOW_ATTN_CLUSTER: a kv head's blocks as one cluster (at most
    // CLUSTER_MAX: the cache splits and the own keys), the head group's rows
    // one 16-row tile.
    let cluster = takes_clusters(gpu, geom, n_q) && scratch.cluster_blocks >= 2;
    let splits = if cluster {
        scratch.cluster_blocks - 1
    } else {
        scratch.max_splits
    };
    let split_cfg = LaunchConfig {
        grid_dim: (splits as u32 + 1, geom.kv_heads as u32, 1),
        block_dim: (128, 1, 1),
        shared_mem_bytes: 0,
    };
    let (qp, visp, pop, pmp, dp, op) = (
        qkv.ptr,
        visible.ptr,
        scratch.partial_o.ptr,
        scratch.partial_ml.ptr,
        scratch.done.ptr,
        out.ptr,
    );
    let n_q_ = n_q as i32;
    let heads = as_i32(geom.heads, "expert_attention heads")?;
    let kv_heads = as_i32(geom.kv_heads, "expert_attention kv_heads")?;
    let head_dim = geom.head_dim as i32;
    let capacity = as_i32(kv.capacity, "expert_attention capacity")?;
    let early = i32::from(early_cache_reads(gpu));
    // FASTSLOW_ATTN_RESIDENT: few blocks a head, each with all its keys in
    // shared memory (readiness counters only with the cluster kernel).
    if let (None, Some((tiles, blocks))) = (
        ready,
        resident_blocks(gpu, geom, n_q, kv.capacity, scratch.max_splits),
    ) {
        let warps = gpu.attn_resident_warps;
        let name =
            resident_kernel(geom.head_dim, warps).expect("resident_blocks checked the shape");
        let tiles_ = tiles as i32;
        let cluster =
            resident_cluster_mode(gpu.attn_resident_cluster, gpu.attn_resident_push, blocks);
        let (kvh, nb) = (geom.kv_heads as u32, blocks as u32);
        let cfg = LaunchConfig {
            // Clusters: a kv head's blocks along x, one cluster.
            grid_dim: if cluster > 0 {
                (nb, kvh, 1)
            } else {
                (kvh, nb, 1)
            },
            block_dim: (32 * warps as u32, 1, 1),
            shared_mem_bytes: resident_smem_bytes(tiles, geom.head_dim, warps) as u32,
        };
        if cluster > 0 {
            return launch!(cluster nb, gpu, name, cfg;
                qp, kp, vp, visp, pop, pmp, dp, op, n_q_, heads, kv_heads, capacity, tiles_, early, cluster);
        }
        return launch!(gpu, name, cfg;
            qp, kp, vp, visp, pop, pmp, dp, op, n_q_, heads, kv_heads, capacity, tiles_, early, cluster);
    }
    let splits_ = as_i32(splits, "expert_attention splits")?;
    let min_split = as_i32(gpu.attn_min_split, "expert_attention min_split")?;
    let merge_batch: i32 = if gpu.attn_merge16 { 16 } else { 8 };
    let merge_once = i32::from(gpu.attn_merge_once);
    if cluster {
        let name = "expert_attention_cluster_f16";
        let (rp, r_expected) = ready.map_or((0u64, 0i32), |(b, n)| (b.ptr, n));
        // The grid's x (the splits and the own keys) is one cluster.
        return launch!(cluster splits as u32 + 1, gpu, name, split_cfg;
            qp, kp, vp, visp, pop, pmp, dp, op, n_q_, heads, kv_heads, head_dim, capacity, splits_, min_split,
            early, merge_batch, merge_once, rp, r_expected);
    }
    if ready.is_some() {
        return Err(CudaError::Shape(
            "expert_attention: readiness counters without the cluster kernel".into(),
        ));
    }
    let name = if gpu.attn_specialized {
        specialized_expert_attention(geom, n_q)
    } else {
        "expert_attention_f16"
    };
    launch!(gpu, name, split_cfg;
        qp, kp, vp, visp, pop, pmp, dp, op, n_q_, heads, kv_heads, head_dim, capacity, splits_, min_split, early,
        merge_batch, merge_once)
}

/// Whether the expert attention of `n_q` rows runs as clusters
/// (`FASTSLOW_ATTN_CLUSTER`): a kv head's blocks one cluster, the head
/// group's rows one 16-row tile.
fn takes_clusters(gpu: &Gpu, geom: AttnGeom, n_q: usize) -> bool {
    clusters_on(gpu) && n_q * (geom.heads / geom.kv_heads) <= 16
}

/// Whether the cluster kernel runs at all (the rows permitting).
fn clusters_on(gpu: &Gpu) -> bool {
    gpu.attn_cluster && !gpu.attn_specialized
}

/// launch_order.cuh's `ReadySignal`, passed by value to the pre-normed
/// projection (`linear_skinny_prenormed_f16`): the readiness counters (a
/// device pointer, one `i32` a kv head; 0: no signal) and the geometry
/// that maps a qkv column to its counter.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReadySignal {
    pub counters: u64,
    pub head_dim: i32,
    pub heads: i32,
    pub kv_heads: i32,
}

/// The expert layer's pre-norm QKV projection and its attention with
/// readiness counters (`FASTSLOW_ATTN_READY=1`, launch_order.cuh): the
/// projection (`linear_skinny_prenormed_f16`, its own norm statistics)
/// counts the columns each kv head's attention reads as it stores them,
/// and the cluster attention starts each kv head when its count is full
/// rather than when the projection has ended. `Ok(false)` (nothing
/// launched: the caller runs the two ops) where the switch is off or the
/// shapes take another path: the cluster attention, head_dim a multiple of
/// the projection's 32-row blocks, the projection's own statistics.
pub fn rmsnorm_qkv_expert_attention_ready(gpu: &Gpu, op: &QkvAttention<'_>) -> Result<bool> {
    let (geom, n_q, scratch) = (op.geom, op.n_q, op.scratch);
    if !gpu.attn_ready {
        return Ok(false);
    }
    // The attention's checks (the fallback's attention would make the same)
    // before the projection counts anything.
    op.attention_checks("expert_attention")?;
    if !takes_clusters(gpu, geom, n_q) || !geom.head_dim.is_multiple_of(32) {
        return Ok(false);
    }
    let signal = ReadySignal {
        counters: scratch.ready.ptr,
        head_dim: geom.head_dim as i32,
        heads: as_i32(geom.heads, "expert_attention heads")?,
        kv_heads: as_i32(geom.kv_heads, "expert_attention kv_heads")?,
    };
    let dims = (n_q, op.in_f, geom.qkv_width());
    let (x, norm, wqkv, qkv) = (op.x, op.norm, op.wqkv, op.qkv);
    if !super::linear::rmsnorm_linear_signalling(gpu, x, norm, op.eps, wqkv, qkv, dims, signal)? {
        return Ok(false);
    }
    // Each kv head's columns: its group's query heads, its key and value heads.
    let columns = (geom.heads / geom.kv_heads + 2) * geom.head_dim;
    let ready = (
        &scratch.ready,
        as_i32(columns, "expert_attention ready columns")?,
    );
    let (kv, visible, out) = (op.kv, op.visible, op.out);
    expert_attention(gpu, qkv, n_q, geom, kv, visible, scratch, out, Some(ready))?;
    Ok(true)
}

/// Most blocks of the expert attention's clusters (`FASTSLOW_ATTN_CLUSTER`):
/// the portable cluster size.
const CLUSTER_MAX: usize = 8;

/// How many blocks a kv head's cluster of the expert attention takes
/// (`FASTSLOW_ATTN_CLUSTER_BLOCKS`): its cache splits and the own keys.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClusterBlocks {
    /// `=N`: at most N (2 to 8), whether or not they all fit at once.
    AtMost(usize),
    /// The default (`=fit`): the most, up to 8, for which the device holds
    /// every kv head's cluster at once (`cuOccupancyMaxActiveClusters`), so
    /// that no cluster waits for another one to end before it starts: 8 on
    /// the H200 (45 clusters of 8 fit, session 27), 7 in the block trace's
    /// build (its records take registers).
    Fit,
}

impl ClusterBlocks {
    /// `FASTSLOW_ATTN_CLUSTER_BLOCKS`: unset or `fit`, or 2 to 8.
    pub fn from_env() -> Result<ClusterBlocks> {
        match std::env::var("FASTSLOW_ATTN_CLUSTER_BLOCKS") {
            Err(_) => Ok(ClusterBlocks::Fit),
            Ok(v) => ClusterBlocks::parse(&v).ok_or_else(|| {
                CudaError::Shape(format!(
                    "FASTSLOW_ATTN_CLUSTER_BLOCKS={v}: expected `fit` or a number of blocks from 2 to {CLUSTER_MAX}"
                ))
            }),
        }
    }

    fn parse(v: &str) -> Option<ClusterBlocks> {
        if v == "fit" {
            return Some(ClusterBlocks::Fit);
        }
        let n = v.parse::<usize>().ok()?;
        (2..=CLUSTER_MAX)
            .contains(&n)
            .then_some(ClusterBlocks::AtMost(n))
    }
}

impl std::fmt::Display for ClusterBlocks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ClusterBlocks::AtMost(n) => write!(f, "at most {n}"),
            ClusterBlocks::Fit => write!(f, "as many as fit at once"),
        }
    }
}

/// Blocks a kv head's cluster of `expert_attention_cluster_f16` takes for a
/// scratch of `max_splits` cache splits: at most the splits and the own
/// keys, at most 8, and with [`ClusterBlocks::Fit`] the most of which the
/// device holds all `kv_heads` clusters at once (where none does, the
/// largest of which it holds any). A cluster that does not fit waits for another one to end (the
/// block trace's build at 8 blocks: 10 % of the blocks starting about 6 us
/// after the kernel's first, sessions 26-27), and a device whose GPCs are
/// smaller than 8 SMs (a MIG slice) may not launch 8 at all. Fewer blocks
/// where 8 fit is slower (4 on the H200: the tick +2.5 % at 40 frames, +9 %
/// at 100, session 27). Logs the choice and how many of its clusters the
/// device holds at once.
pub fn cluster_blocks(gpu: &Gpu, geom: AttnGeom, max_splits: usize) -> usize {
    let most = (max_splits + 1).min(CLUSTER_MAX);
    let at_once = |c: usize| {
        let cfg = LaunchConfig {
            grid_dim: (c as u32, geom.kv_heads as u32, 1),
            block_dim: (128, 1, 1),
            shared_mem_bytes: 0,
        };
        gpu.max_active_clusters("expert_attention_cluster_f16", cfg, c as u32)
    };
    let (blocks, held) = match gpu.attn_cluster_blocks {
        // Only reported here: a driver that cannot say does not stop the launch.
        ClusterBlocks::AtMost(n) => (n.min(most), at_once(n.min(most)).ok()),
        ClusterBlocks::Fit => {
            // From the largest down: the first whose clusters all fit, else
            // the largest of which any fits (2 where none does: the launch
            // then says why).
            let mut chosen: Option<(usize, usize)> = None;
            for c in (2..=most).rev() {
                let n = match at_once(c) {
                    Ok(n) => n,
                    // A driver that cannot say: the size before this switch.
                    Err(e) => {
                        tracing::warn!("expert attention: the occupancy of its clusters is unknown ({e}); clusters of {most} blocks");
                        chosen = Some((most, 0));
                        break;
                    }
                };
                if n >= geom.kv_heads {
                    chosen = Some((c, n));
                    break;
                }
                if n > 0 && chosen.is_none() {
                    chosen = Some((c, n));
                }
            }
            chosen.map_or((2, None), |(c, n)| (c, (n > 0).then_some(n)))
        }
    };
    tracing::info!(
        "expert attention: {max_splits} cache splits, clusters of {blocks} blocks ({}), {} of them resident at once for {} kv heads",
        gpu.attn_cluster_blocks,
        held.map_or("unknown".to_string(), |n| n.to_string()),
        geom.kv_heads
    );
    blocks
}

/// Keys a shared tile of the attention kernels holds (attention_tiles.cuh's
/// `KT`) and the halves of padding a shared row carries (`PAD`).
const TILE_KEYS: usize = 64;
const ROW_PAD: usize = 8;

/// Most tiles a resident block may hold (`FASTSLOW_ATTN_RESIDENT`): 6 at
/// head_dim 128 is 217 KB of shared memory, under sm_90's 227 KB a block.
pub const RESIDENT_TILES_MAX: usize = 6;

/// Tiles a resident block holds by default on sm_90 and newer: 256 keys, so
/// that LLaMA-7B's expert at 40 frames (200 keys) takes one block a kv
/// head (the H200's tick 0.990 -> 0.905 ms at 40 frames, even at 100;
/// session 28, docs/kernels/attention.md). Off before sm_90, where no
/// card has timed it.
pub const RESIDENT_TILES_DEFAULT: usize = 4;

/// `FASTSLOW_ATTN_RESIDENT`: `0` off, else the tiles of 64 keys a block of
/// `expert_attention_resident_d<D>_w<W>_f16` holds (1 to
/// [`RESIDENT_TILES_MAX`]); unset, `default`.
pub fn resident_tiles_from_env(default: usize) -> Result<usize> {
    env_count(
        "FASTSLOW_ATTN_RESIDENT",
        default,
        |t| t <= RESIDENT_TILES_MAX,
        &format!(
            "0 (off) or the tiles of {TILE_KEYS} keys a block holds, 1 to {RESIDENT_TILES_MAX}"
        ),
    )
}

/// The count in `var`, `default` where unset; an error naming `expected`
/// where it is not a count that `accept` takes.
fn env_count(
    var: &str,
    default: usize,
    accept: impl Fn(usize) -> bool,
    expected: &str,
) -> Result<usize> {
    match std::env::var(var) {
        Err(_) => Ok(default),
        Ok(v) => v
            .parse::<usize>()
            .ok()
            .filter(|&n| accept(n))
            .ok_or_else(|| CudaError::Shape(format!("{var}={v}: expected {expected}"))),
    }
}

/// Dynamic shared memory of `expert_attention_resident_d<D>_w<W>_f16`
/// holding `tiles` tiles on `warps` warps: the block's share of the cache
/// and 16 rows of own keys, of K and of V, each row `head_dim + 8` halves,
/// or, where larger, what reuses them after the slices: the warps' stash
/// (`[warps][16][head_dim + 4]` fp32) and the partial a cluster's block
/// keeps for the others (`[16][head_dim]` fp32 and 16 (m, l)); then, past
/// both, room for the partial another block pushes into it
/// (`FASTSLOW_ATTN_RESIDENT_PUSH`, as large as the kept one;
/// expert_attention.cu).
pub fn resident_smem_bytes(tiles: usize, head_dim: usize, warps: usize) -> usize {
    let tiles_bytes = 2 * (tiles * TILE_KEYS + 16) * (head_dim + ROW_PAD) * 2;
    let partial = (16 * head_dim + 32) * 4;
    tiles_bytes.max(warps * 16 * (head_dim + 4) * 4 + partial) + partial
}

/// Whether a resident launch of `blocks` blocks a kv head runs as clusters
/// that merge through shared memory (on sm_90 and newer,
/// `FASTSLOW_ATTN_RESIDENT_CLUSTER=0` off; `Gpu::attn_resident_cluster`): two to 8 (the portable cluster size)
/// blocks. One block a head needs no merge; more than the portable cluster
/// size merge through L2.
pub fn resident_clusters(on: bool, blocks: usize) -> bool {
    on && (2..=CLUSTER_MAX).contains(&blocks)
}

/// The resident kernel's `cluster` argument for a launch of `blocks`
/// blocks a kv head: 0 the merge through L2, 1 the cluster's barriers and
/// shared memory ([`resident_clusters`]), 2 block 1 pushing its partial
/// into block 0 (`push`, `FASTSLOW_ATTN_RESIDENT_PUSH=1`; two blocks only).
pub fn resident_cluster_mode(clusters: bool, push: bool, blocks: usize) -> i32 {
    match (resident_clusters(clusters, blocks), push && blocks == 2) {
        (false, _) => 0,
        (true, false) => 1,
        (true, true) => 2,
    }
}

/// The warps a resident block may have.
pub const RESIDENT_WARPS: [usize; 2] = [4, 8];

/// `FASTSLOW_ATTN_RESIDENT_WARPS`: the warps of a resident block, 4 or 8
/// (unset: 4).
pub fn resident_warps_from_env() -> Result<usize> {
    env_count(
        "FASTSLOW_ATTN_RESIDENT_WARPS",
        4,
        |w| RESIDENT_WARPS.contains(&w),
        "4 or 8",
    )
}

/// The resident kernels, by (head_dim, warps): the four head_dims
/// `AttnGeom::check` admits, each on 4 and on 8 warps.
const RESIDENT_KERNELS: [(usize, usize, &str); 8] = [
    (16, 4, "expert_attention_resident_d16_w4_f16"),
    (32, 4, "expert_attention_resident_d32_w4_f16"),
    (64, 4, "expert_attention_resident_d64_w4_f16"),
    (128, 4, "expert_attention_resident_d128_w4_f16"),
    (16, 8, "expert_attention_resident_d16_w8_f16"),
    (32, 8, "expert_attention_resident_d32_w8_f16"),
    (64, 8, "expert_attention_resident_d64_w8_f16"),
    (128, 8, "expert_attention_resident_d128_w8_f16"),
];

fn resident_kernel(head_dim: usize, warps: usize) -> Option<&'static str> {
    RESIDENT_KERNELS
        .iter()
        .find(|(d, w, _)| *d == head_dim && *w == warps)
        .map(|(_, _, name)| *name)
}

/// The most tiles at or under `tiles` whose resident block fits the
/// device's `smem_optin` bytes a block at head_dim 128 on 8 warps (0: none).
pub fn resident_tiles_that_fit(tiles: usize, smem_optin: usize) -> usize {
    (1..=tiles)
        .rev()
        .find(|&t| resident_smem_bytes(t, 128, 8) <= smem_optin)
        .unwrap_or(0)
}

/// `(tiles, blocks a kv head)` where the resident kernel runs the expert
/// attention of `n_q` rows over a cache of `capacity` positions: the switch
/// on (`Gpu::attn_resident`), the head group's rows one 16-row tile, and
/// room in a scratch of `max_splits` cache splits for the blocks' partials
/// (`capacity / (64 tiles)` rounded up, at most `max_splits + 1`). `None`:
/// the split kernels run.
pub fn resident_blocks(
    gpu: &Gpu,
    geom: AttnGeom,
    n_q: usize,
    capacity: usize,
    max_splits: usize,
) -> Option<(usize, usize)> {
    resident_shape(
        gpu.attn_resident.min(gpu.attn_resident_max),
        gpu.attn_resident_warps,
        geom,
        n_q,
        capacity,
        max_splits,
    )
}

/// [`resident_blocks`] for `tiles` tiles a block of `warps` warps.
fn resident_shape(
    tiles: usize,
    warps: usize,
    geom: AttnGeom,
    n_q: usize,
    capacity: usize,
    max_splits: usize,
) -> Option<(usize, usize)> {
    if tiles == 0
        || n_q * (geom.heads / geom.kv_heads) > 16
        || resident_kernel(geom.head_dim, warps).is_none()
    {
        return None;
    }
    let blocks = capacity.div_ceil(tiles * TILE_KEYS).max(1);
    (blocks <= max_splits + 1).then_some((tiles, blocks))
}

/// Once: the resident kernels' dynamic shared memory limits, for the most
/// tiles the device holds (`gpu.attn_resident_max`), so that any switch
/// setting up to it launches.
pub(crate) fn allow_resident_shared_memory(gpu: &Gpu) -> Result<()> {
    gpu.ctx.bind_to_thread()?;
    for (head_dim, warps, name) in RESIDENT_KERNELS {
        gpu.func(name)?.set_attribute(
            cudarc::driver::sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
            resident_smem_bytes(gpu.attn_resident_max.max(1), head_dim, warps) as i32,
        )?;
    }
    Ok(())
}

/// Most dynamic shared memory of `expert_attention_qkv_f16` (its 16
/// normalized rows): with its 44 KB of static shared memory, at most about
/// 3000 columns (the expert's 512: 17 KB, three blocks an SM on sm_90).
const QKV_SMEM_MAX: usize = 96 << 10;

/// The fused kernel's dynamic shared memory for `in_f`-wide rows: 16
/// normalized rows of `in_f + 8` halves (expert_attention.cu,
/// `expert_attention_qkv_f16`; its weight rows stream from L2).
fn qkv_smem_bytes(in_f: usize) -> usize {
    16 * (in_f + 8) * 2
}

/// Once, where the fused kernel may run: its dynamic shared memory limit.
pub(crate) fn allow_dynamic_shared_memory(gpu: &Gpu) -> Result<()> {
    gpu.ctx.bind_to_thread()?;
    gpu.func("expert_attention_qkv_f16")?.set_attribute(
        cudarc::driver::sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
        QKV_SMEM_MAX as i32,
    )?;
    Ok(())
}

/// The operands of the expert layer's pre-norm QKV projection and its
/// attention taken as one op ([`expert_attention_qkv`],
/// [`rmsnorm_qkv_expert_attention_ready`]): `qkv = (rmsnorm(x) * norm) ·
/// wqkvᵀ` (`x` `[n_q, in_f]`, `eps`), then [`expert_attention`] of those
/// rows into `out`.
#[derive(Clone, Copy)]
pub struct QkvAttention<'a> {
    pub x: &'a DevBuf,
    pub norm: &'a DevBuf,
    pub eps: f32,
    pub wqkv: &'a DevBuf,
    pub in_f: usize,
    pub n_q: usize,
    pub geom: AttnGeom,
    pub kv: KvLayer<'a>,
    pub visible: &'a DevBuf,
    pub scratch: &'a ExpertScratch,
    pub qkv: &'a DevBuf,
    pub out: &'a DevBuf,
}

impl QkvAttention<'_> {
    /// The attention's checks ([`expert_checks`]); the layer's K and V pointers.
    fn attention_checks(&self, what: &str) -> Result<(u64, u64)> {
        let io = (self.qkv, self.out);
        expert_checks(
            self.geom,
            self.kv,
            self.n_q,
            self.visible,
            self.scratch,
            io,
            what,
        )
    }
}

/// The expert layer's pre-norm QKV projection and its attention
/// ([`QkvAttention`]) as one launch (`expert_attention_qkv_f16`,
/// `FASTSLOW_ATTN_QKV=1`): each kv head's cluster projects the columns its
/// attention reads, its weights started towards L2 before the wait for the
/// kernel before. `qkv` receives the projected rows. `Ok(false)` where the
/// switch is off or the shapes do not fit the kernel (nothing launched: the
/// caller runs the two ops).
pub fn expert_attention_qkv(gpu: &Gpu, op: &QkvAttention<'_>) -> Result<bool> {
    let QkvAttention {
        x,
        norm,
        eps,
        wqkv,
        in_f,
        n_q,
        geom,
        kv,
        visible,
        scratch,
        qkv,
        out,
    } = *op;
    // Always the full cluster: its partials stay in shared memory, so the
    // scratch's splits do not bound it, and the most blocks share the
    // head's weight rows (the expert's: 48 rows a block).
    let blocks = CLUSTER_MAX;
    let aligned = [x, norm, wqkv].iter().all(|b| b.ptr % 16 == 0);
    if !gpu.attn_qkv
        || gpu.attn_specialized
        || geom.check("expert_attention_qkv").is_err()
        || n_q * (geom.heads / geom.kv_heads) > 16
        || in_f == 0
        || !in_f.is_multiple_of(32)
        || !aligned
        || qkv_smem_bytes(in_f) > QKV_SMEM_MAX
    {
        return Ok(false);
    }
    need(x, 0, n_q * in_f, "expert_attention_qkv x")?;
    need(norm, 0, in_f, "expert_attention_qkv norm")?;
    need(
        wqkv,
        0,
        geom.qkv_width() * in_f,
        "expert_attention_qkv weights",
    )?;
    let (kp, vp) = op.attention_checks("expert_attention_qkv")?;
    let cfg = LaunchConfig {
        grid_dim: (blocks as u32, geom.kv_heads as u32, 1),
        block_dim: (128, 1, 1),
        shared_mem_bytes: qkv_smem_bytes(in_f) as u32,
    };
    let (xp, np, wp, qp, visp, pop, pmp, op) = (
        x.ptr,
        norm.ptr,
        wqkv.ptr,
        qkv.ptr,
        visible.ptr,
        scratch.partial_o.ptr,
        scratch.partial_ml.ptr,
        out.ptr,
    );
    let in_f_ = as_i32(in_f, "expert_attention_qkv in_f")?;
    let n_q_ = n_q as i32;
    let heads = as_i32(geom.heads, "expert_attention_qkv heads")?;
    let kv_heads = as_i32(geom.kv_heads, "expert_attention_qkv kv_heads")?;
    let head_dim = geom.head_dim as i32;
    let capacity = as_i32(kv.capacity, "expert_attention_qkv capacity")?;
    let splits = blocks as i32 - 1;
    let min_split = as_i32(gpu.attn_min_split, "expert_attention_qkv min_split")?;
    // The weights always before the wait; the cache splits' first tile as
    // in expert_attention.
    let early = i32::from(early_cache_reads(gpu));
    launch!(cluster blocks as u32, gpu, "expert_attention_qkv_f16", cfg;
        xp, np, wp, in_f_, eps, qp, kp, vp, visp, pop, pmp, op, n_q_, heads, kv_heads, head_dim, capacity,
        splits, min_split, early)?;
    Ok(true)
}

/// Whether the cache splits copy their first tile before waiting for the
/// kernel before them (expert_attention.cu, early_cache_reads): where on
/// (`FASTSLOW_ATTN_EARLY`) and every kernel they may overlap
/// (`Gpu::may_overlap`: the one before, and those it may overlap in turn)
/// never writes a cache (in the expert's layers: the QKV projection, and
/// with FASTSLOW_SKINNY_ALLOW_EARLY the down projection before it).
fn early_cache_reads(gpu: &Gpu) -> bool {
    gpu.attn_early && gpu.may_overlap().iter().all(|k| writes_no_cache(k))
}

/// Kernels that never write a KV cache (they write activations, partials
/// and counters), so the expert attention may read the cache while one of
/// them is still running. Everything else (the rotary append, the generic
/// copies and gathers, a kernel added later) counts as a possible writer.
fn writes_no_cache(kernel: &str) -> bool {
    kernel.starts_with("linear_")
        || kernel.starts_with("swiglu_")
        || kernel == "rmsnorm_f16"
        || kernel.starts_with("expert_attention_")
}

/// The expert attention's entry point for `geom`'s head_dim and `n_q` query
/// rows (`expert_attention_dw.cu`): the 16-row tiles of the head group's
/// (head, query) rows set how many ways the 4 warps split each key tile
/// (`key_ways` there: 4 for one tile, 2 for two, else 1).
fn specialized_expert_attention(geom: AttnGeom, n_q: usize) -> &'static str {
    let tiles = (n_q * (geom.heads / geom.kv_heads)).div_ceil(16);
    // 128: the last head_dim `AttnGeom::check` admits.
    let dim = match geom.head_dim {
        16 => 0,
        32 => 1,
        64 => 2,
        _ => 3,
    };
    let ways = match tiles {
        1 => 2,
        2 => 1,
        _ => 0,
    };
    crate::compile::EXPERT_ATTENTION_SHAPES[dim * 3 + ways]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resident_blocks_hold_their_tiles_and_the_own_keys_within_each_cards_limit() {
        // 4 tiles at head_dim 128: 272 rows of K and of V, 136 halves each,
        // then room for a pushed partial.
        let partial = (16 * 128 + 32) * 4;
        assert_eq!(resident_smem_bytes(4, 128, 4), 2 * 272 * 136 * 2 + partial);
        assert_eq!(resident_smem_bytes(4, 128, 8), 2 * 272 * 136 * 2 + partial);
        // One tile on 8 warps: the stash and the kept partial are the larger.
        assert_eq!(
            resident_smem_bytes(1, 128, 8),
            8 * 16 * 132 * 4 + 2 * partial
        );
        // sm_90's 227 KB a block, sm_80's 163 KB, sm_86's 99 KB.
        assert_eq!(resident_tiles_that_fit(RESIDENT_TILES_MAX, 232_448), 6);
        assert_eq!(resident_tiles_that_fit(RESIDENT_TILES_MAX, 166_912), 4);
        assert_eq!(resident_tiles_that_fit(RESIDENT_TILES_MAX, 101_376), 2);
        assert_eq!(resident_tiles_that_fit(3, 232_448), 3);
        assert_eq!(resident_tiles_that_fit(RESIDENT_TILES_MAX, 40_000), 0);
        for d in [16, 32, 64, 128] {
            for w in RESIDENT_WARPS {
                assert!((w * 16 * (d + 4) + 2 * (16 * d + 32)) * 4 <= resident_smem_bytes(1, d, w));
                assert!(resident_kernel(d, w).is_some());
            }
        }
    }

    #[test]
    fn resident_attention_takes_the_one_tile_shapes_whose_blocks_fit_the_scratch() {
        let llama = AttnGeom {
            heads: 32,
            kv_heads: 32,
            head_dim: 128,
        };
        // The agent's default cache (256 positions) and 40 frames of the
        // bench: one block a head; the bench's 100-frame cache (448): two.
        let splits = expert_splits(132, 32, 256);
        assert_eq!(resident_shape(4, 4, llama, 10, 256, splits), Some((4, 1)));
        assert_eq!(
            resident_shape(4, 4, llama, 10, 448, expert_splits(132, 32, 448)),
            Some((4, 2))
        );
        // Full capacity: 5 blocks at 4 tiles, 9 at 2, but 17 at 1 do not
        // fit the scratch's 9 splits and the own keys.
        let full = expert_splits(132, 32, 1088);
        assert_eq!(full, 9);
        assert_eq!(resident_shape(4, 8, llama, 10, 1088, full), Some((4, 5)));
        assert_eq!(resident_shape(2, 4, llama, 10, 1088, full), Some((2, 9)));
        assert_eq!(resident_shape(1, 4, llama, 10, 1088, full), None);
        // Off; rows past one 16-row tile (a grouped-head expert of 10
        // queries); an unknown warp count.
        assert_eq!(resident_shape(0, 4, llama, 10, 256, splits), None);
        let grouped = AttnGeom {
            heads: 32,
            kv_heads: 8,
            head_dim: 64,
        };
        assert_eq!(resident_shape(4, 4, grouped, 10, 256, splits), None);
        assert_eq!(resident_shape(4, 4, grouped, 4, 256, splits), Some((4, 1)));
        assert_eq!(resident_shape(4, 6, llama, 10, 256, splits), None);
    }

    #[test]
    fn resident_clusters_take_two_to_eight_blocks_a_head() {
        assert!(!resident_clusters(true, 1));
        assert!(resident_clusters(true, 2));
        assert!(resident_clusters(true, CLUSTER_MAX));
        assert!(!resident_clusters(true, CLUSTER_MAX + 1));
        assert!(!resident_clusters(false, 2));
        // The push takes two blocks only; without the clusters, nothing.
        assert_eq!(resident_cluster_mode(true, true, 2), 2);
        assert_eq!(resident_cluster_mode(true, true, 3), 1);
        assert_eq!(resident_cluster_mode(true, false, 2), 1);
        assert_eq!(resident_cluster_mode(false, true, 2), 0);
        assert_eq!(resident_cluster_mode(true, true, 1), 0);
    }

    #[test]
    fn cluster_blocks_switch_parses_fit_and_two_to_eight() {
        assert_eq!(ClusterBlocks::parse("fit"), Some(ClusterBlocks::Fit));
        assert_eq!(ClusterBlocks::parse("2"), Some(ClusterBlocks::AtMost(2)));
        assert_eq!(ClusterBlocks::parse("8"), Some(ClusterBlocks::AtMost(8)));
        for bad in ["1", "9", "0", "", "Fit", "4 "] {
            assert_eq!(ClusterBlocks::parse(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn the_ready_signal_has_the_kernels_layout() {
        // launch_order.cuh: `int* counters; int head_dim, heads, kv_heads;`,
        // padded to the pointer's 8-byte alignment.
        assert_eq!(std::mem::size_of::<ReadySignal>(), 24);
        assert_eq!(std::mem::align_of::<ReadySignal>(), 8);
    }

    #[test]
    fn the_fused_qkv_attention_holds_only_its_normalized_rows() {
        // The expert: 16 rows of 520 halves; with the cluster kernel's 44 KB
        // of static shared memory, three blocks an SM (228 KB, 1 KB each
        // reserved).
        assert_eq!(qkv_smem_bytes(512), 16 * 520 * 2);
        assert!(3 * (qkv_smem_bytes(512) + 43_648 + 1024) <= 228 << 10);
        // The tiny preset's 64 columns; 2048-wide rows fit the limit, LLaMA's
        // 4096 do not.
        assert_eq!(qkv_smem_bytes(64), 16 * 72 * 2);
        assert!(qkv_smem_bytes(2048) <= QKV_SMEM_MAX);
        assert!(qkv_smem_bytes(4096) > QKV_SMEM_MAX);
    }

    #[test]
    fn specialized_expert_attention_names_the_shape_and_the_key_split() {
        let geom = |heads, kv_heads, head_dim| AttnGeom {
            heads,
            kv_heads,
            head_dim,
        };
        // LLaMA-7B's expert: 10 queries of one head a kv head, one tile.
        assert_eq!(
            specialized_expert_attention(geom(32, 32, 128), 10),
            "expert_attention_d128_w4_f16"
        );
        // 16 rows still one tile; 17 two; grouped heads multiply the rows.
        assert_eq!(
            specialized_expert_attention(geom(4, 2, 64), 8),
            "expert_attention_d64_w4_f16"
        );
        assert_eq!(
            specialized_expert_attention(geom(4, 2, 64), 9),
            "expert_attention_d64_w2_f16"
        );
        assert_eq!(
            specialized_expert_attention(geom(8, 1, 32), 16),
            "expert_attention_d32_w1_f16"
        );
        assert_eq!(
            specialized_expert_attention(geom(2, 1, 16), 1),
            "expert_attention_d16_w4_f16"
        );
        // Every name is one the dw source compiles.
        let dw = crate::compile::SWITCHED_SOURCES
            .iter()
            .find(|s| s.name == "expert_attention_dw.cu")
            .unwrap();
        for d in [16, 32, 64, 128] {
            for n_q in [1, 9, 16] {
                for (heads, kv) in [(1, 1), (2, 1), (4, 1)] {
                    let name = specialized_expert_attention(geom(heads, kv, d), n_q);
                    assert!(dw.kernels.contains(&name), "{name}");
                }
            }
        }
    }
}
