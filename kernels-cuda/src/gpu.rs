//! One CUDA device: its context, the stream every launch goes on, the
//! compiled kernels, and plain device buffers addressed by raw pointers.

use crate::compile::{compile_all_with, compile_source_with, Source, SOURCES, SWITCHED_SOURCES};
use crate::ops::attention::ClusterBlocks;
use crate::ops::prefetch::{L2Hint, Prefetch};
use crate::profile::{KernelTimes, Profiler};
use crate::trace::{
    BlockTimes, Mark, TraceState, Tracer, BLOCKS_PER_LAUNCH, BLOCK_LAUNCHES, BLOCK_WORDS, TRACE_CAP,
};
use crate::{CudaError, Result};
use cudarc::driver::{
    result, sys, CudaContext, CudaEvent, CudaFunction, CudaGraph, CudaModule, CudaSlice,
    CudaStream, DevicePtr, LaunchConfig,
};
use cudarc::nvrtc::Ptx;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Whether the CUDA driver library can be loaded. cudarc panics when it
/// cannot, so this is asked before any context is made.
pub fn driver_available() -> bool {
    // SAFETY: only tries to dlopen the library.
    unsafe { sys::is_culib_present() }
}

/// Device memory, freed on drop; `ptr` is its address for kernel arguments.
pub struct DevBuf {
    _slice: CudaSlice<u8>,
    pub ptr: u64,
    pub bytes: usize,
}

impl std::fmt::Debug for DevBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DevBuf({:#x}, {} bytes)", self.ptr, self.bytes)
    }
}

/// A captured sequence of launches, replayed with one call.
pub struct GpuGraph {
    graph: CudaGraph,
    /// The capturing stream's [`Gpu::issued`] and [`Gpu::may_overlap`]:
    /// a replay issues work there too.
    issued: Arc<AtomicU64>,
    overlap: Arc<Mutex<Vec<&'static str>>>,
    /// The in-graph trace and the graph's launches, in order
    /// (`FASTSLOW_CUDA_TRACE=1`; `crate::trace`).
    trace: Option<(Arc<TraceState>, Vec<Mark>)>,
}

// SAFETY: a graph exec handle may be launched from any thread; the driver
// orders each launch behind earlier work on the stream and earlier launches
// of the same graph.
unsafe impl Send for GpuGraph {}
unsafe impl Sync for GpuGraph {}

impl GpuGraph {
    pub fn replay(&self) -> Result<()> {
        self.graph.launch()?;
        if let Some((t, marks)) = &self.trace {
            t.tracer.lock().unwrap().replayed(marks);
        }
        self.issued.fetch_add(1, Ordering::Relaxed);
        // What the graph's last kernels were is not tracked: count them as unknown.
        *self.overlap.lock().unwrap() = vec![""];
        Ok(())
    }
}

/// Device-side timing of the work issued between `start` and `stop`.
pub struct Timer {
    start: CudaEvent,
}

/// The launches of a yielding fork still queued on its stream: one event
/// each, in a ring of `depth`; the launch `depth` back is waited for before
/// the next, so that a tick finds at most `depth` of them ahead of it.
struct InFlight {
    events: Vec<CudaEvent>,
    launched: usize,
    /// Called before each launch (the engine's `gate::yield_point`: waits
    /// while a tick runs).
    before_launch: fn(),
}

/// Whether `kernel` lets the next kernel be scheduled before its own wait
/// when compiled with `FASTSLOW_SKINNY_ALLOW_EARLY` (the skinny projections,
/// linear_skinny.cu's `skinny_kernel_entry`).
fn allows_next_early(kernel: &str) -> bool {
    kernel.starts_with("linear_skinny_") || kernel.starts_with("swiglu_skinny_")
}

/// [`Gpu::may_overlap`] after a launch of `kernel`: a kernel that lets the
/// next one be scheduled before its own wait (`early` and
/// [`allows_next_early`]) leaves the kernels it may overlap to the next one
/// too; any other is the only one the next may overlap.
fn note_launch(overlap: &mut Vec<&'static str>, kernel: &'static str, early: bool) {
    if early && allows_next_early(kernel) {
        if !overlap.contains(&kernel) {
            overlap.push(kernel);
        }
    } else {
        overlap.clear();
        overlap.push(kernel);
    }
}

/// How [`Gpu::launch_with`] launches.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Launch {
    /// After the previous kernel (programmatic where `pdl` is on).
    Ordered,
    /// Every block resident at once, after the previous kernel has ended.
    Cooperative,
    /// As `Ordered`, for a kernel that writes nothing: the stream's
    /// previous kernel and issued count stay.
    Hint,
    /// As `Ordered`, in thread block clusters of this many blocks along x
    /// (sm_90+).
    Cluster(u32),
}

/// Loads each compiled source as a module and its kernels by name.
fn load_modules(
    ctx: &Arc<CudaContext>,
    compiled: Vec<(&'static Source, Ptx)>,
    funcs: &mut HashMap<&'static str, CudaFunction>,
    modules: &mut Vec<Arc<CudaModule>>,
) -> Result<()> {
    for (src, ptx) in compiled {
        let module = ctx.load_module(ptx)?;
        for k in src.kernels {
            funcs.insert(*k, module.load_function(k)?);
        }
        modules.push(module);
    }
    Ok(())
}

/// The residual width from which the norm statistics are carried by
/// default (the backbone's 4096; below it the pre-norms take their own).
const NORM_STATS_MIN_COLS: usize = 4096;

/// NVRTC options of the kernels: with the in-graph trace, its stamps (and
/// with the block trace, its records); the cluster attention's blocks an
/// SM that its registers must allow (`FASTSLOW_ATTN_MIN_BLOCKS`; 1:
/// whatever ptxas takes); the compiled-in switches' defines.
#[allow(clippy::too_many_arguments)]
fn kernel_defines(
    tracing: bool,
    trace_blocks: bool,
    attn_min_blocks: u32,
    skinny_allow_early: bool,
    prefetch_evict_last: bool,
    (skinny_preload, skinny_preload_steps): (u8, Option<u32>),
    attn_push: bool,
    attn_ready: bool,
) -> Vec<String> {
    let mut defines = Vec::new();
    if tracing {
        defines.push("-DFASTSLOW_TRACE".to_string());
    }
    if tracing && trace_blocks {
        defines.push("-DFASTSLOW_TRACE_BLOCKS".to_string());
    }
    if attn_min_blocks > 1 {
        defines.push(format!("-DFASTSLOW_ATTN_MIN_BLOCKS={attn_min_blocks}"));
    }
    if skinny_allow_early {
        defines.push("-DFASTSLOW_SKINNY_ALLOW_EARLY".to_string());
    }
    if prefetch_evict_last {
        defines.push("-DFASTSLOW_PREFETCH_EVICT_LAST".to_string());
    }
    if skinny_preload > 0 {
        defines.push("-DFASTSLOW_SKINNY_PRELOAD".to_string());
    }
    if skinny_preload > 1 {
        defines.push("-DFASTSLOW_SKINNY_X_L2_WHERE_PRELOADED".to_string());
    }
    if let (true, Some(n)) = (skinny_preload > 0, skinny_preload_steps) {
        defines.push(format!("-DFASTSLOW_SKINNY_PRELOAD_STEPS={n}"));
    }
    if attn_push {
        defines.push("-DFASTSLOW_ATTN_PUSH".to_string());
    }
    if attn_ready {
        defines.push("-DFASTSLOW_ATTN_READY".to_string());
    }
    defines
}

/// The launch attribute of a thread block cluster of `x` blocks along x.
fn cluster_dimension(x: u32) -> sys::CUlaunchAttribute {
    // SAFETY: a zeroed attribute value is a valid union (plain integers).
    let mut a: sys::CUlaunchAttribute = unsafe { std::mem::zeroed() };
    a.id = sys::CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_CLUSTER_DIMENSION;
    a.value.clusterDim.x = x;
    a.value.clusterDim.y = 1;
    a.value.clusterDim.z = 1;
    a
}

/// A clone shares the context, the stream and the kernels;
/// [`Gpu::fork_stream`] gives a handle with a stream of its own.
#[derive(Clone)]
pub struct Gpu {
    pub ctx: Arc<CudaContext>,
    pub stream: Arc<CudaStream>,
    funcs: HashMap<&'static str, CudaFunction>,
    _modules: Vec<Arc<CudaModule>>,
    /// The device's name, e.g. "NVIDIA H100 80GB HBM3".
    pub name: String,
    /// The NVRTC target the kernels were compiled for, e.g. "sm_90".
    pub arch: String,
    pub sm_count: usize,
    /// Wall-clock time NVRTC took for all sources (in parallel).
    pub compile_ms: f64,
    /// The NVRTC defines every source was compiled with (`kernel_defines`).
    defines: Arc<[String]>,
    /// The cluster attention's registers allow this many blocks an SM
    /// (`FASTSLOW_ATTN_MIN_BLOCKS`, 1 to 4; 1 by default: 4 was slower on
    /// the H100).
    pub attn_min_blocks: u32,
    /// Most warps of a skinny projection's 8-row blocks (the short grids;
    /// `FASTSLOW_SKINNY_WARPS`, 1 to 16; 16 by default: 8 and 4 were
    /// slower on the H100).
    pub skinny_small_warps: usize,
    /// Kernels are launched with programmatic dependent launch (sm_90+,
    /// unless `FASTSLOW_PDL=0`).
    pub pdl: bool,
    /// Which tensor-core projection kernels run (`FASTSLOW_TC`: 1 or 2 (the default),
    /// `linear_tc.cu`).
    pub tc_version: u8,
    /// The tensor-core projections pick their tile by whole waves of
    /// resident blocks (`FASTSLOW_TC_WAVES=1`; `ops::linear::tc_tiles`).
    pub tc_waves: bool,
    /// Shared memory an SM has for resident blocks, in bytes (how many
    /// tensor-core blocks of 96 KB fit at once).
    pub smem_per_sm: usize,
    /// Set on a yielding fork: its launches call its hook and wait for
    /// their queue to drain below the depth.
    yielding: Option<Arc<Mutex<InFlight>>>,
    /// The skinny projections normalize their input themselves where the
    /// rows fit (`FASTSLOW_FUSE_NORM=1`; `ops::linear::rmsnorm_linear`).
    pub fuse_norm: bool,
    /// The expert attention's cache splits take at least this many keys
    /// each, fewer splits at short lengths (`FASTSLOW_ATTN_MIN_SPLIT`; 64 by
    /// default, 0: every split).
    pub attn_min_split: usize,
    /// The expert attention's cache splits copy their first tile before
    /// waiting for the projection before them (on; `FASTSLOW_ATTN_EARLY=0`
    /// turns it off; `expert_attention.cu`).
    pub attn_early: bool,
    /// The expert attention's merge loads 16 partials at once, not 8
    /// (`FASTSLOW_ATTN_MERGE16=1`; off: slower on the H200).
    pub attn_merge16: bool,
    /// The expert attention's merge issues the loads of all of a thread's
    /// (row, 4 columns) items at once: one L2 round trip where LLaMA-7B's
    /// 320 items took three (`FASTSLOW_ATTN_MERGE_ONCE=1`; not yet timed).
    pub attn_merge_once: bool,
    /// The expert attention's merge through the shared memory of a kv
    /// head's blocks launched as one thread block cluster, where the device
    /// has clusters and the head group's rows fit one tile (on since
    /// session 21 with the two below; `FASTSLOW_ATTN_CLUSTER=0` turns it
    /// off; `expert_attention_cluster_f16`).
    pub attn_cluster: bool,
    /// How many blocks a kv head's cluster of the expert attention takes at
    /// most (`FASTSLOW_ATTN_CLUSTER_BLOCKS`; `ops::attention::cluster_blocks`).
    pub attn_cluster_blocks: ClusterBlocks,
    /// The cluster launches (the expert attention's) with programmatic
    /// dependent launch like every other kernel (on;
    /// `FASTSLOW_ATTN_CLUSTER_PDL=0`: each starts after the kernel before
    /// has ended, so that its clusters are placed on an idle device, none
    /// beside the projection's blocks).
    pub attn_cluster_pdl: bool,
    /// The expert attention's blocks hold this many tiles of 64 keys each
    /// in shared memory, all copied before the wait, so that few blocks a
    /// kv head take the whole cache (one at 40 frames and 4 tiles: no
    /// merge); 0 off (`FASTSLOW_ATTN_RESIDENT=T`, 1 to 6, fewer where the
    /// device's shared memory a block holds less; 4 by default on sm_90 and
    /// newer, off before; `ops::attention::resident_blocks`).
    pub attn_resident: usize,
    /// The most tiles a resident block may hold on this device (its shared
    /// memory a block at head_dim 128; the kernels' limits are set for it).
    pub attn_resident_max: usize,
    /// The warps of a resident block (`FASTSLOW_ATTN_RESIDENT_WARPS`, 4 or 8;
    /// 4 by default).
    pub attn_resident_warps: usize,
    /// Where a resident launch has 2 to 8 blocks a kv head (LLaMA-7B's 100
    /// frames at 4 tiles: two), they run as one cluster and merge their
    /// partials through shared memory instead of through L2 and a last
    /// block (on by default on sm_90 and newer, where clusters exist: the
    /// H200's 100-frame attention 7.3 -> 6.1 us, session 29;
    /// `FASTSLOW_ATTN_RESIDENT_CLUSTER=0` off;
    /// `ops::attention::resident_clusters`).
    pub attn_resident_cluster: bool,
    /// With the clusters and two blocks a head, block 1 stores its
    /// partial straight into block 0's shared memory and arrives on its
    /// mbarrier, and block 0 alone folds both: no cluster barrier after the
    /// start's, no remote reads (`FASTSLOW_ATTN_RESIDENT_PUSH=1`; off: not
    /// yet on a card; `ops::attention::resident_cluster_mode`).
    pub attn_resident_push: bool,
    /// The expert layer's pre-norm QKV projection inside the cluster
    /// attention's launch, its weights prefetched into L2 before the wait
    /// (`FASTSLOW_ATTN_QKV=1`, with the cluster merge; off: slower on the
    /// H100 in sessions 22-23; `expert_attention_qkv_f16`).
    pub attn_qkv: bool,
    /// Readiness counters between the expert layer's QKV projection and its
    /// cluster attention: each kv head's cluster starts when the projection
    /// has stored its columns, not when the projection has ended
    /// (`FASTSLOW_ATTN_READY=1`, with the cluster merge; NVRTC define
    /// `FASTSLOW_ATTN_READY`; launch_order.cuh; off: slower on the H100, session 26).
    pub attn_ready: bool,
    /// The expert attention through an entry point a (head_dim, key split)
    /// (`FASTSLOW_ATTN_SPECIALIZED=1`, `expert_attention_dw.cu`, compiled and
    /// loaded only then: LLaMA-7B's path 162 registers against the generic
    /// entry point's 241; off until a card has timed it).
    pub attn_specialized: bool,
    /// The pre-norm skinny projections of inputs narrower than this take
    /// their sums of squares from their own loads of it, with no norm
    /// kernel and no statistics from the producer: by default below the
    /// statistics' 4096 columns (the expert; the backbone keeps the
    /// statistics, faster for its append), `FASTSLOW_SELF_NORM=1` every
    /// width, `=0` none (`ops::linear::rmsnorm_linear`).
    pub self_norm_max_cols: usize,
    /// The skinny residual projections read the residual they add to right
    /// after their wait, beside the weights (on since session 21;
    /// `FASTSLOW_EARLY_RESIDUAL=0` turns it off; `EPI_EARLY_RESIDUAL`,
    /// `ops::linear::linear_residual`).
    pub early_residual: bool,
    /// The residual projections carry norm statistics (when `norm_stats` is
    /// on) only into residual streams at least this wide: 4096 by default,
    /// the backbone's (`FASTSLOW_NORM_STATS=1`: every width).
    pub norm_stats_min_cols: usize,
    /// What weight prefetch hints do (`FASTSLOW_PREFETCH`, `ops::prefetch`).
    pub prefetch: Prefetch,
    /// The skinny projections let the next kernel be scheduled before their
    /// own wait (`FASTSLOW_SKINNY_ALLOW_EARLY=1`; launch_order.cuh,
    /// `skinny_kernel_entry`).
    pub skinny_allow_early: bool,
    /// The device's L2 cache in bytes (a prefetch hint larger than half of
    /// it is dropped: it would evict itself).
    pub l2_bytes: usize,
    /// The kernels on this handle's stream (each fork has its own) that
    /// may still run while the next launch's early part does
    /// ([`Gpu::may_overlap`]; "" for one not known).
    overlap: Arc<Mutex<Vec<&'static str>>>,
    /// The prefetch hint waiting for the next launch on this stream to
    /// carry it (`Prefetch::Ride`; [`Gpu::take_ahead`]).
    ahead: Arc<Mutex<L2Hint>>,
    /// Operations issued on this handle's stream so far (launches, copies,
    /// fills), so that a kernel can tell whether anything ran between it and
    /// another ([`Gpu::issued`]).
    issued: Arc<AtomicU64>,
    /// The residual stream's norm statistics on this stream
    /// (`FASTSLOW_NORM_STATS=1`, `ops::linear`); `None` when off.
    pub(crate) norm_stats: Option<Arc<Mutex<NormStats>>>,
    /// The split-K skinny projection's partial sums and counters on this
    /// stream (`FASTSLOW_SPLIT_K=1`, `ops::linear`); `None` when off.
    pub(crate) split_k: Option<Arc<SplitKScratch>>,
    /// The row indices of this stream's gathers (`ops::elementwise::gather_rows`),
    /// grown to the most a gather took: reused in stream order (each
    /// upload lands after the gather before it), not allocated and waited
    /// for per call (which a prefill's first op did: session 26's suspect
    /// for the 0.9-1.3 ms before its first layer).
    pub(crate) gather_index: Arc<Mutex<Option<DevBuf>>>,
    /// Device time by kernel of the timed runs (`FASTSLOW_CUDA_PROFILE=1`,
    /// [`Gpu::set_profile`]); `None` when off. Each fork has its own.
    profile: Option<Arc<Mutex<Profiler>>>,
    /// The in-graph trace (`FASTSLOW_CUDA_TRACE=1`, the kernels compiled
    /// with its stamps; `crate::trace`); one a context, shared by forks.
    trace: Option<Arc<TraceState>>,
}

/// What `linear_skinny_splitk_f16` needs beside its operands: the fp32 sums
/// of each part of K and a counter a row block (zero between launches; the
/// kernel's last block of each row block resets its own).
pub(crate) struct SplitKScratch {
    pub part: DevBuf,
    pub counters: DevBuf,
}

impl SplitKScratch {
    /// Most parts of K, and most output rows a split launch takes.
    pub const MAX_PARTS: usize = 4;
    pub const MAX_ROWS: usize = 2048;
}

/// Partial sums of squares of a residual tensor, written by the projection
/// that last added into it (`linear_skinny_residual_stats_f16`), so that the
/// next pre-norm projection can normalize without a norm kernel.
pub(crate) struct NormStats {
    /// `[part][16]` fp32, [`NormStats::MAX_PARTS`] parts.
    pub buf: DevBuf,
    /// What `buf` holds, if anything.
    pub holds: Option<StatsOf>,
}

impl NormStats {
    pub const MAX_PARTS: usize = 1024;
}

/// The tensor the statistics describe, and when they were written.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) struct StatsOf {
    pub ptr: u64,
    pub rows: usize,
    pub cols: usize,
    pub parts: usize,
    /// [`Gpu::issued`] right after the writing launch: the statistics are
    /// current only while nothing else was issued on the stream.
    pub issued: u64,
}

impl Gpu {
    /// Opens device `ordinal` and compiles every kernel for its architecture.
    pub fn new(ordinal: usize) -> Result<Gpu> {
        if !driver_available() {
            return Err(CudaError::NoDriver(
                "libcuda.so.1 could not be loaded (is the NVIDIA driver installed?)".into(),
            ));
        }
        let count = CudaContext::device_count().map_err(|e| CudaError::NoDriver(format!("{e}")))?;
        if ordinal >= count.max(0) as usize {
            return Err(CudaError::NoDriver(format!(
                "device {ordinal} requested, {count} present"
            )));
        }
        let ctx = CudaContext::new(ordinal)?;
        // Launches are ordered on one stream and graph capture must not see
        // cudarc's per-buffer events.
        // SAFETY: every buffer of this crate is used on `stream` only.
        unsafe { ctx.disable_event_tracking() };
        let stream = ctx.new_stream()?;
        let (major, minor) = ctx.compute_capability()?;
        if major < 8 {
            return Err(CudaError::NoDriver(format!(
                "compute capability {major}.{minor}: fastslow's kernels need sm_80 or newer"
            )));
        }
        let arch = format!("sm_{major}{minor}");
        // A diagnostic: every kernel stamps the time it passed its wait.
        // `blocks`: the block trace too (`crate::trace`).
        let trace_env = std::env::var("FASTSLOW_CUDA_TRACE");
        let trace_blocks = trace_env.as_deref() == Ok("blocks");
        let tracing = trace_blocks || trace_env.as_deref() == Ok("1");
        // Registers for this many cluster attention blocks an SM (at 4: 128,
        // so that one fits beside three QKV blocks). 1: the expert tick
        // 1.006 -> 1.086 ms at 4 on the H100 (session 23, docs/kernels/attention.md).
        let attn_min_blocks = std::env::var("FASTSLOW_ATTN_MIN_BLOCKS")
            .ok()
            .and_then(|v| v.parse::<u32>().ok())
            .unwrap_or(1)
            .clamp(1, 4);
        // Off: the expert tick 1.001 -> 1.021 ms on the H100 (session 24,
        // docs/kernels/linear.md).
        let skinny_allow_early =
            major >= 9 && std::env::var("FASTSLOW_SKINNY_ALLOW_EARLY").is_ok_and(|v| v == "1");
        // Off: even on the H100 (session 24, docs/kernels/linear.md).
        let prefetch_evict_last =
            std::env::var("FASTSLOW_PREFETCH_EVICT_LAST").is_ok_and(|v| v == "1");
        // On since session 24 (the H100's expert tick 1.000 -> 0.971 ms at 40
        // frames, 1.044 -> 0.996 at 100; docs/kernels/linear.md), x through
        // L2 only in the blocks that preload since session 25 (`2`: the
        // H200's append 5.19 -> 5.10 ms, the tick even); `1` x through L2 in
        // every skinny kernel (session 24's); `0` off.
        let skinny_preload: u8 = match std::env::var("FASTSLOW_SKINNY_PRELOAD").as_deref() {
            _ if major < 9 => 0,
            Ok("0") => 0,
            Ok("1") => 1,
            _ => 2,
        };
        // Of the 32-row blocks' first batch (4 k-steps a warp), how many
        // k-steps' weights are loaded before the wait (`FASTSLOW_SKINNY_PRELOAD_STEPS=N`,
        // 0-3; unset: all): the expert QKV's 12.6 MB flood against the
        // down projection's hand-over; off: the tick 3 % slower at 2 on the
        // H100 (session 27, docs/kernels/linear.md).
        let skinny_preload_steps = match std::env::var("FASTSLOW_SKINNY_PRELOAD_STEPS") {
            Err(_) => None,
            Ok(v) => match v.parse::<u32>() {
                Ok(n) if n < 4 => Some(n),
                _ => {
                    return Err(CudaError::Shape(format!(
                        "FASTSLOW_SKINNY_PRELOAD_STEPS={v}: expected 0 to 3 (unset: all 4)"
                    )))
                }
            },
        };
        // The cluster merge's partials stored into the merging blocks (one
        // barrier, no remote loads after it; docs/kernels/attention.md):
        // off, correct and 0.2 us a layer slower on the H200 (session 25).
        let attn_push = major >= 9 && std::env::var("FASTSLOW_ATTN_PUSH").is_ok_and(|v| v == "1");
        // Thread block clusters need sm_90. The cluster merge, the early residual and the self norm below 4096
        // columns: the expert tick 0.959-0.964 / 1.015-1.018 -> 0.941 / 0.951 ms
        // at 40 / 100 frames on the H200, together (session 21, docs/kernels/linear.md).
        let attn_cluster =
            major >= 9 && std::env::var("FASTSLOW_ATTN_CLUSTER").map_or(true, |v| v != "0");
        let attn_ready =
            attn_cluster && std::env::var("FASTSLOW_ATTN_READY").is_ok_and(|v| v == "1");
        let attn_cluster_blocks = ClusterBlocks::from_env()?;
        let resident_asked = crate::ops::attention::resident_tiles_from_env(if major >= 9 {
            crate::ops::attention::RESIDENT_TILES_DEFAULT
        } else {
            0
        })?;
        let smem_optin = ctx.attribute(
            sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN,
        )? as usize;
        let attn_resident_max = crate::ops::attention::resident_tiles_that_fit(
            crate::ops::attention::RESIDENT_TILES_MAX,
            smem_optin,
        );
        let attn_resident = resident_asked.min(attn_resident_max);
        let attn_resident_warps = crate::ops::attention::resident_warps_from_env()?;
        let attn_resident_cluster = major >= 9
            && std::env::var("FASTSLOW_ATTN_RESIDENT_CLUSTER").map_or(true, |v| v != "0");
        let attn_resident_push = attn_resident_cluster
            && std::env::var("FASTSLOW_ATTN_RESIDENT_PUSH").is_ok_and(|v| v == "1");
        if attn_resident < resident_asked {
            tracing::warn!(
                "FASTSLOW_ATTN_RESIDENT={resident_asked}: {smem_optin} bytes of shared memory a block hold {attn_resident} tiles at head_dim 128"
            );
        }
        // `0` asks whether the block trace's late clusters (3 % of the
        // blocks about 4 us after the stamp on the H100, session 27) are the
        // untraced tick's too, placed late beside the QKV's blocks; not yet
        // on a card.
        let attn_cluster_pdl =
            std::env::var("FASTSLOW_ATTN_CLUSTER_PDL").map_or(true, |v| v != "0");
        let defines = kernel_defines(
            tracing,
            trace_blocks,
            attn_min_blocks,
            skinny_allow_early,
            prefetch_evict_last,
            (skinny_preload, skinny_preload_steps),
            attn_push,
            attn_ready,
        );
        let t0 = std::time::Instant::now();
        let defines_ref: Vec<&str> = defines.iter().map(String::as_str).collect();
        let compiled = compile_all_with(&arch, &defines_ref)?;
        let compile_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut funcs = HashMap::new();
        let mut modules = Vec::new();
        load_modules(&ctx, compiled, &mut funcs, &mut modules)?;
        debug_assert_eq!(
            funcs.len(),
            SOURCES.iter().map(|s| s.kernels.len()).sum::<usize>()
        );
        let sm_count = ctx
            .attribute(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)?
            as usize;
        let l2_bytes =
            ctx.attribute(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE)? as usize;
        let smem_per_sm = ctx.attribute(
            sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_MULTIPROCESSOR,
        )? as usize;
        let name = ctx.name()?;
        // On by default since the H100 A/B of 2026-12-15 (expert tick 1.20 -> 1.11 ms,
        // append 6.08 -> 5.75 ms; docs/kernels/linear.md); `FASTSLOW_PDL=0` turns it off.
        let pdl = major >= 9 && std::env::var("FASTSLOW_PDL").map_or(true, |v| v != "0");
        // v2 (BK 64) by default since the H200 A/B of session 11 (prefill at 40 / 100
        // frames 19.90 / 34.52 -> 18.98 / 32.70 ms; docs/kernels/linear.md);
        // `FASTSLOW_TC=1` runs v1.
        let tc_version = match std::env::var("FASTSLOW_TC").as_deref() {
            Ok("1") => 1,
            _ => 2,
        };
        // Off: slower on the H200 at 40 frames, alone and with v2 (session 11,
        // docs/kernels/linear.md).
        let tc_waves = std::env::var("FASTSLOW_TC_WAVES").is_ok_and(|v| v == "1");
        // Off: slower on the H100 (expert tick 1.11 -> 1.36 ms, docs/kernels/linear.md).
        let fuse_norm = std::env::var("FASTSLOW_FUSE_NORM").is_ok_and(|v| v == "1");
        // 64 and early reads: expert tick 1.023 -> 0.951-0.959 ms on the H200,
        // merge batch 16 slower (docs/kernels/attention.md).
        let attn_min_split = std::env::var("FASTSLOW_ATTN_MIN_SPLIT")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(64);
        let attn_early = std::env::var("FASTSLOW_ATTN_EARLY").map_or(true, |v| v != "0");
        let attn_merge16 = std::env::var("FASTSLOW_ATTN_MERGE16").is_ok_and(|v| v == "1");
        let attn_merge_once = std::env::var("FASTSLOW_ATTN_MERGE_ONCE").is_ok_and(|v| v == "1");
        let attn_qkv = attn_cluster && std::env::var("FASTSLOW_ATTN_QKV").is_ok_and(|v| v == "1");
        let attn_specialized = std::env::var("FASTSLOW_ATTN_SPECIALIZED").is_ok_and(|v| v == "1");
        // On the H200 the statistics took the append 4.87 -> 4.75 ms but the
        // expert tick (512 wide) 1.02 -> 1.13 ms: by default only from 4096
        // columns up (docs/kernels/linear.md).
        let norm_stats_env = std::env::var("FASTSLOW_NORM_STATS");
        let norm_stats = norm_stats_env.as_deref() != Ok("0");
        let norm_stats_min_cols = if norm_stats_env.as_deref() == Ok("1") {
            0
        } else {
            NORM_STATS_MIN_COLS
        };
        let self_norm_max_cols = match std::env::var("FASTSLOW_SELF_NORM").as_deref() {
            Ok("1") => usize::MAX,
            Ok("0") => 0,
            _ => NORM_STATS_MIN_COLS,
        };
        let early_residual = std::env::var("FASTSLOW_EARLY_RESIDUAL").map_or(true, |v| v != "0");
        // 16: at 8 the expert tick 1.006 -> 1.216 ms on the H100 (session 23,
        // docs/kernels/linear.md).
        let skinny_small_warps = std::env::var("FASTSLOW_SKINNY_WARPS")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(16)
            .clamp(1, 16);
        // Off: its op checks pass, but the expert tick is slower on the H200 (session
        // 11, docs/kernels/linear.md).
        let split_k = std::env::var("FASTSLOW_SPLIT_K").is_ok_and(|v| v == "1");
        // Off: as launches, the expert tick slower on the H200 (session 11),
        // riding on the next projection slower on the H100 (session 24;
        // docs/kernels/linear.md).
        let prefetch = match std::env::var("FASTSLOW_PREFETCH").as_deref() {
            Ok("1") => Prefetch::Launch,
            Ok("ride") => Prefetch::Ride,
            _ => Prefetch::Off,
        };
        // A diagnostic: events around every launch of a timed run, no graphs.
        let profile = std::env::var("FASTSLOW_CUDA_PROFILE").is_ok_and(|v| v == "1");
        let on_off = |b: bool| if b { "on" } else { "off" };
        tracing::info!(
            "cuda: {name} ({arch}, {sm_count} SMs): {} kernels compiled with NVRTC in {compile_ms:.0} ms; programmatic dependent launch {}, tensor-core projections v{tc_version} (tiles by waves {}), norms fused into projections {}, pre-norms from the projections' own loads below {self_norm_max_cols} columns, residual read early {}, norm statistics carried by the residual projections {} (from {norm_stats_min_cols} columns), split K for the short skinny projections {}, weight prefetch hints {} ({} MB of L2), the skinny projections' next kernel scheduled before their wait {}, L2 prefetches at evict-last priority {}, the skinny projections' first weights loaded before their wait {} ({} of a 32-row block's 4 k-steps), expert attention splits of at least {attn_min_split} keys, its early cache reads {}, its merge batch {} (all of a thread's items at once {}; through a cluster's shared memory {} of {} blocks (launched early {}), its partials pushed to the merging blocks {}), its keys resident in shared memory {} (merged through a cluster {}, pushed into its first block {}), the QKV projection inside it {}, started by readiness counters {}, an entry point a shape {}, registers for {attn_min_blocks} cluster blocks an SM; at most {skinny_small_warps} warps a skinny 8-row block; per-kernel profile {}, in-graph trace {}",
            funcs.len(),
            on_off(pdl),
            on_off(tc_waves),
            on_off(fuse_norm),
            on_off(early_residual),
            on_off(norm_stats),
            on_off(split_k),
            prefetch.as_str(),
            l2_bytes >> 20,
            on_off(skinny_allow_early),
            on_off(prefetch_evict_last),
            ["off", "on", "on (x through L2 only where a block preloads)"][usize::from(skinny_preload)],
            skinny_preload_steps.map_or("all".to_string(), |n| n.to_string()),
            on_off(attn_early),
            if attn_merge16 { 16 } else { 8 },
            on_off(attn_merge_once),
            on_off(attn_cluster),
            attn_cluster_blocks,
            on_off(attn_cluster_pdl),
            on_off(attn_push),
            if attn_resident == 0 {
                "off".to_string()
            } else {
                format!("{attn_resident} tiles a block of {attn_resident_warps} warps")
            },
            on_off(attn_resident_cluster),
            on_off(attn_resident_push),
            on_off(attn_qkv),
            on_off(attn_ready),
            on_off(attn_specialized),
            on_off(profile),
            on_off(tracing)
        );
        let mut gpu = Gpu {
            ctx,
            stream,
            funcs,
            _modules: modules,
            name,
            arch,
            sm_count,
            compile_ms,
            defines: defines.into(),
            attn_min_blocks,
            skinny_small_warps,
            pdl,
            tc_version,
            tc_waves,
            smem_per_sm,
            fuse_norm,
            self_norm_max_cols,
            early_residual,
            attn_min_split,
            attn_early,
            attn_merge16,
            attn_merge_once,
            attn_cluster,
            attn_cluster_blocks,
            attn_cluster_pdl,
            attn_resident,
            attn_resident_max,
            attn_resident_warps,
            attn_resident_cluster,
            attn_resident_push,
            attn_qkv,
            attn_ready,
            attn_specialized,
            norm_stats_min_cols,
            prefetch,
            skinny_allow_early,
            l2_bytes,
            yielding: None,
            overlap: Arc::new(Mutex::new(vec![""])),
            ahead: Arc::new(Mutex::new(L2Hint::default())),
            issued: Arc::new(AtomicU64::new(0)),
            norm_stats: None,
            split_k: None,
            gather_index: Arc::new(Mutex::new(None)),
            profile: profile.then(|| Arc::new(Mutex::new(Profiler::new()))),
            trace: None,
        };
        if tracing {
            let buf = gpu.alloc(8 * (1 + TRACE_CAP))?;
            let blocks = if trace_blocks {
                Some(gpu.alloc(8 * BLOCK_WORDS * BLOCK_LAUNCHES * BLOCKS_PER_LAUNCH)?)
            } else {
                None
            };
            gpu.trace = Some(Arc::new(TraceState {
                buf,
                blocks,
                tracer: Mutex::new(Tracer::default()),
            }));
            let modules = gpu._modules.clone();
            gpu.point_trace_at_buffer(&modules)?;
        }
        if attn_specialized {
            gpu.load_sources(SWITCHED_SOURCES)?;
        }
        let gpu = gpu.with_scratch(norm_stats, split_k)?;
        // Once, not per launch: the kernels' dynamic shared memory limits.
        crate::ops::linear::allow_dynamic_shared_memory(&gpu)?;
        if gpu.attn_qkv {
            crate::ops::attention::allow_dynamic_shared_memory(&gpu)?;
        }
        crate::ops::attention::allow_resident_shared_memory(&gpu)?;
        Ok(gpu)
    }

    /// A second handle on the same context, modules and kernels with its own
    /// non-blocking stream of `priority` (lower numbers are served first;
    /// [`Gpu::stream_priorities`] gives the range): the slow system's worker
    /// launches on it while the tick launches on the first. Buffers of either
    /// handle are valid on both; work on the two streams is not ordered
    /// against each other (event tracking is off), so a reader on one must
    /// wait until the writer's stream was synchronized.
    pub fn fork_stream(&self, priority: i32) -> Result<Gpu> {
        let stream = self.ctx.new_stream_with_priority(priority)?;
        let fork = Gpu {
            stream,
            yielding: None,
            overlap: Arc::new(Mutex::new(vec![""])),
            ahead: Arc::new(Mutex::new(L2Hint::default())),
            issued: Arc::new(AtomicU64::new(0)),
            norm_stats: None,
            split_k: None,
            gather_index: Arc::new(Mutex::new(None)),
            // Its own events and totals: a timer on the fork profiles the fork's launches.
            profile: self
                .profile
                .as_ref()
                .map(|_| Arc::new(Mutex::new(Profiler::new()))),
            ..self.clone()
        };
        // Each stream its own statistics and split-K scratch: the two
        // streams' layers run at once.
        fork.with_scratch(self.norm_stats.is_some(), self.split_k.is_some())
    }

    /// [`Gpu::fork_stream`] for work that yields to another stream's: each
    /// launch first calls `before_launch` (which may block, e.g. while a
    /// tick runs elsewhere), and the fork never has more than `depth`
    /// kernels queued, so the other stream waits at most for those.
    /// Graph captures on the fork are not held back.
    pub fn fork_yielding(&self, priority: i32, depth: usize, before_launch: fn()) -> Result<Gpu> {
        let mut fork = self.fork_stream(priority)?;
        let events = (0..depth.max(1))
            .map(|_| {
                self.ctx
                    .new_event(Some(sys::CUevent_flags::CU_EVENT_DISABLE_TIMING))
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        fork.yielding = Some(Arc::new(Mutex::new(InFlight {
            events,
            launched: 0,
            before_launch,
        })));
        Ok(fork)
    }

    /// `(least, greatest)` stream priority of the device: numerically the
    /// greatest priority is the smaller (e.g. `(0, -5)`).
    pub fn stream_priorities(&self) -> Result<(i32, i32)> {
        self.ctx.bind_to_thread()?;
        Ok(result::stream::get_priority_range()?)
    }

    /// Compiles and loads `sources` beside the engine's kernels (a
    /// benchmark's own, [`BENCH_SOURCES`](crate::BENCH_SOURCES)), for this
    /// handle and the clones made after.
    pub fn load_sources(&mut self, sources: &'static [Source]) -> Result<()> {
        let defines: Vec<&str> = self.defines.iter().map(String::as_str).collect();
        let compiled = sources
            .iter()
            .map(|s| Ok((s, compile_source_with(s, &self.arch, &defines)?)))
            .collect::<Result<Vec<_>>>()?;
        let before = self._modules.len();
        load_modules(&self.ctx, compiled, &mut self.funcs, &mut self._modules)?;
        let added = self._modules[before..].to_vec();
        self.point_trace_at_buffer(&added)
    }

    /// With the trace on, sets each module's `fastslow_trace` to the trace
    /// buffer and `fastslow_trace_cap` to its stamps (`launch_order.cuh`).
    fn point_trace_at_buffer(&self, modules: &[Arc<CudaModule>]) -> Result<()> {
        let Some(t) = &self.trace else {
            return Ok(());
        };
        for m in modules {
            let mut ptr = m.get_global("fastslow_trace", &self.stream)?;
            self.stream
                .memcpy_htod(&t.buf.ptr.to_le_bytes(), &mut ptr)?;
            let mut cap = m.get_global("fastslow_trace_cap", &self.stream)?;
            self.stream
                .memcpy_htod(&(TRACE_CAP as u64).to_le_bytes(), &mut cap)?;
            // Only the modules whose kernels write block records may keep
            // the variables (NVRTC drops unused ones).
            if let (Some(blocks), Ok(mut ptr)) =
                (&t.blocks, m.get_global("fastslow_blocks", &self.stream))
            {
                self.stream
                    .memcpy_htod(&blocks.ptr.to_le_bytes(), &mut ptr)?;
                let mut per = m.get_global("fastslow_blocks_per_launch", &self.stream)?;
                self.stream
                    .memcpy_htod(&(BLOCKS_PER_LAUNCH as u64).to_le_bytes(), &mut per)?;
                let mut launches = m.get_global("fastslow_blocks_launches", &self.stream)?;
                self.stream
                    .memcpy_htod(&(BLOCK_LAUNCHES as u64).to_le_bytes(), &mut launches)?;
            }
        }
        self.sync()
    }

    /// The in-graph trace summed since the last call and the runs whose
    /// stamps did not match their launches (`None` unless tracing), and a
    /// fresh start.
    pub fn trace_take(&self) -> Option<(KernelTimes, u64)> {
        Some(self.trace.as_ref()?.tracer.lock().unwrap().take())
    }

    /// The block trace summed since the last call (`None` unless
    /// `FASTSLOW_CUDA_TRACE=blocks`), and a fresh start.
    pub fn trace_blocks_take(&self) -> Option<BlockTimes> {
        let t = self.trace.as_ref()?;
        t.blocks.as_ref()?;
        Some(t.tracer.lock().unwrap().take_blocks())
    }

    pub fn func(&self, name: &str) -> Result<&CudaFunction> {
        Ok(self.func_entry(name)?.1)
    }

    /// The kernel and its name as compiled (`'static`, for `may_overlap`).
    fn func_entry(&self, name: &str) -> Result<(&'static str, &CudaFunction)> {
        self.funcs
            .get_key_value(name)
            .map(|(&k, f)| (k, f))
            .ok_or_else(|| CudaError::Shape(format!("no kernel named {name}")))
    }

    /// Launches `name` on the stream; on sm_90 and newer (unless
    /// `FASTSLOW_PDL=0`), with programmatic stream serialization, so that the
    /// kernel's blocks can be scheduled before the previous kernel ends (every
    /// kernel waits for it in `launch_order.cuh` before touching its data).
    ///
    /// # Safety
    /// `params` must point at one value of each kernel parameter's type, in
    /// order, and every pointer among them at memory the kernel may use.
    pub unsafe fn launch_raw(
        &self,
        name: &str,
        cfg: LaunchConfig,
        params: &mut [*mut std::ffi::c_void],
    ) -> Result<()> {
        // SAFETY: the caller's guarantee, passed on.
        unsafe { self.launch_with(name, cfg, params, Launch::Ordered) }
    }

    /// Launches a kernel that writes nothing (a hint such as
    /// `prefetch_to_l2`) as [`Gpu::launch_raw`] does, but leaves
    /// [`Gpu::may_overlap`] and [`Gpu::issued`] as they were: what the
    /// next kernel may overlap and whether the norm statistics are current
    /// do not change with it.
    ///
    /// # Safety
    /// As [`Gpu::launch_raw`].
    pub unsafe fn launch_hint(
        &self,
        name: &str,
        cfg: LaunchConfig,
        params: &mut [*mut std::ffi::c_void],
    ) -> Result<()> {
        // SAFETY: the caller's guarantee, passed on.
        unsafe { self.launch_with(name, cfg, params, Launch::Hint) }
    }

    /// Launches `name` as [`Gpu::launch_raw`] does, in thread block clusters
    /// of `cluster_x` blocks along x (the grid's x a multiple of it; sm_90
    /// and newer), so that a cluster's blocks share their
    /// shared memory.
    ///
    /// # Safety
    /// As [`Gpu::launch_raw`].
    pub unsafe fn launch_cluster(
        &self,
        name: &str,
        cfg: LaunchConfig,
        cluster_x: u32,
        params: &mut [*mut std::ffi::c_void],
    ) -> Result<()> {
        // SAFETY: the caller's guarantee, passed on.
        unsafe { self.launch_with(name, cfg, params, Launch::Cluster(cluster_x)) }
    }

    /// The driver's launch configuration of `cfg` on this handle's stream
    /// with `attrs` (which must outlive its use).
    fn launch_config(
        &self,
        cfg: LaunchConfig,
        attrs: &mut [sys::CUlaunchAttribute],
    ) -> sys::CUlaunchConfig {
        sys::CUlaunchConfig {
            gridDimX: cfg.grid_dim.0,
            gridDimY: cfg.grid_dim.1,
            gridDimZ: cfg.grid_dim.2,
            blockDimX: cfg.block_dim.0,
            blockDimY: cfg.block_dim.1,
            blockDimZ: cfg.block_dim.2,
            sharedMemBytes: cfg.shared_mem_bytes,
            hStream: self.stream.cu_stream(),
            attrs: if attrs.is_empty() {
                std::ptr::null_mut()
            } else {
                attrs.as_mut_ptr()
            },
            numAttrs: attrs.len() as u32,
        }
    }

    /// How many clusters of `cluster_x` blocks of `name`, launched at `cfg`,
    /// the device holds at once (`cuOccupancyMaxActiveClusters`: on an idle
    /// device, from the kernel's registers and shared memory and the GPCs'
    /// SMs).
    pub fn max_active_clusters(
        &self,
        name: &str,
        cfg: LaunchConfig,
        cluster_x: u32,
    ) -> Result<usize> {
        let (_, f) = self.func_entry(name)?;
        self.ctx.bind_to_thread()?;
        let mut attrs = [cluster_dimension(cluster_x)];
        let config = self.launch_config(cfg, &mut attrs);
        let mut clusters: std::ffi::c_int = 0;
        // SAFETY: `config` and `attrs` live until the call returns; the
        // function belongs to this context.
        unsafe { sys::cuOccupancyMaxActiveClusters(&mut clusters, f.cu_function(), &config) }
            .result()?;
        Ok(clusters.max(0) as usize)
    }

    /// Launches `name` cooperatively: every block of the grid is resident at
    /// once, so that they may wait for each other (a persistent kernel's grid
    /// barrier). The driver refuses a grid larger than the device holds.
    /// Without programmatic dependent launch: the kernel starts after the
    /// previous one has ended.
    ///
    /// # Safety
    /// As [`Gpu::launch_raw`].
    pub unsafe fn launch_cooperative(
        &self,
        name: &str,
        cfg: LaunchConfig,
        params: &mut [*mut std::ffi::c_void],
    ) -> Result<()> {
        // SAFETY: the caller's guarantee, passed on.
        unsafe { self.launch_with(name, cfg, params, Launch::Cooperative) }
    }

    /// # Safety
    /// As [`Gpu::launch_raw`].
    unsafe fn launch_with(
        &self,
        name: &str,
        cfg: LaunchConfig,
        params: &mut [*mut std::ffi::c_void],
        how: Launch,
    ) -> Result<()> {
        let cooperative = how == Launch::Cooperative;
        let (key, f) = self.func_entry(name)?;
        self.ctx.bind_to_thread()?;
        let in_flight = match &self.yielding {
            Some(q) if !self.capturing()? => Some(q),
            _ => None,
        };
        let mut queue = in_flight.map(|q| q.lock().unwrap());
        if let Some(q) = queue.as_deref_mut() {
            (q.before_launch)();
            let slot = q.launched % q.events.len();
            if q.launched >= q.events.len() {
                q.events[slot].synchronize()?;
            }
        }
        // SAFETY: a zeroed attribute value is a valid union (plain integers).
        let mut attrs: [sys::CUlaunchAttribute; 2] = unsafe { std::mem::zeroed() };
        let mut n_attrs = 0;
        if cooperative {
            attrs[0].id = sys::CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_COOPERATIVE;
            attrs[0].value.cooperative = 1;
            n_attrs = 1;
        } else if self.pdl && (self.attn_cluster_pdl || !matches!(how, Launch::Cluster(_))) {
            attrs[0].id =
                sys::CUlaunchAttributeID::CU_LAUNCH_ATTRIBUTE_PROGRAMMATIC_STREAM_SERIALIZATION;
            attrs[0].value.programmaticStreamSerializationAllowed = 1;
            n_attrs = 1;
        }
        if let Launch::Cluster(x) = how {
            attrs[n_attrs] = cluster_dimension(x);
            n_attrs += 1;
        }
        let config = self.launch_config(cfg, &mut attrs[..n_attrs]);
        let profiled = match &self.profile {
            Some(p) if !self.capturing()? => {
                p.lock()
                    .unwrap()
                    .before(&self.ctx, &self.stream, key, cfg.grid_dim)?
            }
            _ => None,
        };
        // SAFETY: the caller vouches for the parameters; `config` and `attrs`
        // live until the call returns.
        unsafe {
            sys::cuLaunchKernelEx(
                &config,
                f.cu_function(),
                params.as_mut_ptr(),
                std::ptr::null_mut(),
            )
        }
        .result()?;
        if let (Some(p), Some(i)) = (&self.profile, profiled) {
            p.lock().unwrap().after(i, &self.stream)?;
        }
        if how != Launch::Hint {
            let early = how == Launch::Ordered && self.pdl && self.skinny_allow_early;
            note_launch(&mut self.overlap.lock().unwrap(), key, early);
            // A hint rides on the launch right after it or on none.
            *self.ahead.lock().unwrap() = L2Hint::default();
            self.note_issued();
        }
        if let Some(t) = &self.trace {
            let capturing = self.capturing()?;
            t.tracer
                .lock()
                .unwrap()
                .launched((key, cfg.grid_dim), capturing);
        }
        if let Some(q) = queue.as_deref_mut() {
            let slot = q.launched % q.events.len();
            q.events[slot].record(&self.stream)?;
            q.launched += 1;
        }
        Ok(())
    }

    /// This handle with its own norm-statistics buffer and split-K scratch
    /// (the counters zeroed) where those are on: allocated here, never during
    /// a graph capture.
    fn with_scratch(mut self, norm_stats: bool, split_k: bool) -> Result<Gpu> {
        if norm_stats {
            let buf = self.alloc(NormStats::MAX_PARTS * 16 * 4)?;
            self.norm_stats = Some(Arc::new(Mutex::new(NormStats { buf, holds: None })));
        }
        if split_k {
            let part = self.alloc(SplitKScratch::MAX_PARTS * 16 * SplitKScratch::MAX_ROWS * 4)?;
            let counters = self.alloc(SplitKScratch::MAX_ROWS.div_ceil(8) * 4)?;
            self.memset(&counters, 0)?;
            self.sync()?;
            self.split_k = Some(Arc::new(SplitKScratch { part, counters }));
        }
        Ok(self)
    }

    /// How many operations were issued on this stream so far.
    pub fn issued(&self) -> u64 {
        self.issued.load(Ordering::Relaxed)
    }

    pub(crate) fn note_issued(&self) {
        self.issued.fetch_add(1, Ordering::Relaxed);
    }

    /// The kernels that may still run while the next launch on this stream
    /// runs the code before its wait ("" for one not known: before the
    /// first launch, after a graph replay). With programmatic dependent
    /// launch that is the kernel launched last, and, where that one lets
    /// the next be scheduled before its own wait (a skinny projection with
    /// `FASTSLOW_SKINNY_ALLOW_EARLY=1`), the ones it may overlap too; a
    /// kernel that reads data before its wait asks whether any of them
    /// could be writing it.
    pub fn may_overlap(&self) -> Vec<&'static str> {
        self.overlap.lock().unwrap().clone()
    }

    /// The prefetch hint waiting to ride on the next launch (empty if none),
    /// taken: a launcher whose kernel carries hints passes it as the
    /// kernel's `ahead` argument (launch_order.cuh, `L2Hint`).
    pub fn take_ahead(&self) -> L2Hint {
        std::mem::take(&mut *self.ahead.lock().unwrap())
    }

    /// Adds `hint`'s ranges to the hint waiting for the next launch, as many
    /// as its free slots hold (`ops::prefetch`, `Prefetch::Ride`).
    pub(crate) fn ride_ahead(&self, hint: &L2Hint) {
        self.ahead.lock().unwrap().merge(hint);
    }

    /// Whether the stream is being captured into a graph.
    pub(crate) fn capturing(&self) -> Result<bool> {
        Ok(self.stream.capture_status()?
            != sys::CUstreamCaptureStatus::CU_STREAM_CAPTURE_STATUS_NONE)
    }

    /// `(free, total)` device memory in bytes.
    pub fn mem_info(&self) -> Result<(usize, usize)> {
        Ok(self.ctx.mem_get_info()?)
    }

    /// `bytes` of device memory (at least 1), contents unspecified.
    pub fn alloc(&self, bytes: usize) -> Result<DevBuf> {
        // SAFETY: the contents are written before they are read by every user.
        let slice = unsafe { self.stream.alloc::<u8>(bytes.max(1)) }?;
        let ptr = slice.device_ptr(&self.stream).0;
        Ok(DevBuf {
            _slice: slice,
            ptr,
            bytes,
        })
    }

    pub(crate) fn check(&self, buf: &DevBuf, offset: usize, len: usize, what: &str) -> Result<()> {
        if offset.checked_add(len).is_none_or(|end| end > buf.bytes) {
            return Err(CudaError::Shape(format!(
                "{what}: {len} bytes at {offset} of a {}-byte buffer",
                buf.bytes
            )));
        }
        Ok(())
    }

    /// Host to device, `offset` bytes into `dst`.
    pub fn upload<T: Copy>(&self, dst: &DevBuf, offset: usize, data: &[T]) -> Result<()> {
        self.check(dst, offset, std::mem::size_of_val(data), "upload")?;
        // SAFETY: the range was checked; the host slice outlives the call
        // (pageable memory is staged before the call returns).
        unsafe {
            result::memcpy_htod_async(dst.ptr + offset as u64, data, self.stream.cu_stream())
        }?;
        self.note_issued();
        Ok(())
    }

    /// Device to host, `offset` bytes into `src`; waits for the stream.
    pub fn download<T: Copy>(&self, src: &DevBuf, offset: usize, out: &mut [T]) -> Result<()> {
        self.check(src, offset, std::mem::size_of_val(out), "download")?;
        // SAFETY: the range was checked; the stream is synchronized before return.
        unsafe {
            result::memcpy_dtoh_async(out, src.ptr + offset as u64, self.stream.cu_stream())
        }?;
        self.note_issued();
        self.sync()
    }

    /// Device to device on the stream.
    pub fn copy(
        &self,
        dst: &DevBuf,
        dst_offset: usize,
        src: &DevBuf,
        src_offset: usize,
        bytes: usize,
    ) -> Result<()> {
        self.check(dst, dst_offset, bytes, "copy (destination)")?;
        self.check(src, src_offset, bytes, "copy (source)")?;
        // SAFETY: both ranges were checked.
        unsafe {
            result::memcpy_dtod_async(
                dst.ptr + dst_offset as u64,
                src.ptr + src_offset as u64,
                bytes,
                self.stream.cu_stream(),
            )
        }?;
        self.note_issued();
        Ok(())
    }

    /// Fills with a byte value (tests poison outputs with 0xFF: fp16 NaN).
    pub fn memset(&self, dst: &DevBuf, value: u8) -> Result<()> {
        // SAFETY: the whole buffer.
        unsafe { result::memset_d8_async(dst.ptr, value, dst.bytes, self.stream.cu_stream()) }?;
        self.note_issued();
        Ok(())
    }

    pub fn sync(&self) -> Result<()> {
        Ok(self.stream.synchronize()?)
    }

    pub fn timer(&self) -> Result<Timer> {
        if let Some(t) = &self.trace {
            // The count back to 0 before the run's first kernel (not an
            // issued operation: it touches only the trace).
            // SAFETY: the buffer's first 8 bytes.
            unsafe { result::memset_d8_async(t.buf.ptr, 0, 8, self.stream.cu_stream()) }?;
            if let Some(blocks) = &t.blocks {
                // No records: the run's blocks write theirs into zeros.
                // SAFETY: the whole block buffer.
                unsafe {
                    result::memset_d8_async(blocks.ptr, 0, blocks.bytes, self.stream.cu_stream())
                }?;
            }
            t.tracer.lock().unwrap().begin();
        }
        let start = self
            .stream
            .record_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT))?;
        if let Some(p) = &self.profile {
            p.lock().unwrap().begin();
        }
        Ok(Timer { start })
    }

    /// Milliseconds of device time since `timer` was made; waits for the work.
    pub fn elapsed_ms(&self, timer: &Timer) -> Result<f32> {
        let end = self
            .stream
            .record_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT))?;
        end.synchronize()?;
        if let Some(p) = &self.profile {
            p.lock().unwrap().resolve(&timer.start, &end)?;
        }
        let ms = timer.start.elapsed_ms(&end)?;
        if let Some(t) = &self.trace {
            let mut count = [0u64];
            self.download(&t.buf, 0, &mut count)?;
            let n = (count[0] as usize).min(TRACE_CAP);
            let mut stamps = vec![0u64; n];
            if n > 0 {
                self.download(&t.buf, 8, &mut stamps)?;
            }
            let records = match &t.blocks {
                Some(blocks) => {
                    let launches = (count[0] as usize).min(BLOCK_LAUNCHES);
                    let mut words = vec![0u64; launches * BLOCKS_PER_LAUNCH * BLOCK_WORDS];
                    if launches > 0 {
                        self.download(blocks, 0, &mut words)?;
                    }
                    Some(
                        words
                            .chunks_exact(BLOCK_WORDS)
                            .map(|c| <[u64; BLOCK_WORDS]>::try_from(c).unwrap())
                            .collect::<Vec<_>>(),
                    )
                }
                None => None,
            };
            t.tracer.lock().unwrap().resolve(
                &stamps,
                count[0],
                f64::from(ms) * 1e6,
                records.as_deref(),
            );
        }
        Ok(ms)
    }

    /// Turns the per-kernel profile on or off (`FASTSLOW_CUDA_PROFILE=1`
    /// turns it on when the handle is made; `crate::profile`). While it is
    /// on, every launch of a timed run is bracketed by events, so the
    /// kernels no longer overlap, and the engine does not capture graphs.
    pub fn set_profile(&mut self, on: bool) {
        self.profile = on.then(|| Arc::new(Mutex::new(Profiler::new())));
    }

    /// Whether the per-kernel profile is on.
    pub fn profiling(&self) -> bool {
        self.profile.is_some()
    }

    /// The profile summed since the last call (`None` unless profiling), and
    /// a fresh start.
    pub fn profile_take(&self) -> Option<KernelTimes> {
        Some(self.profile.as_ref()?.lock().unwrap().take())
    }

    /// Records the launches `issue` makes on the stream into a graph.
    pub fn capture(&self, issue: impl FnOnce() -> Result<()>) -> Result<GpuGraph> {
        self.stream
            .begin_capture(sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL)?;
        let issued = issue();
        let ended = self.stream.end_capture(sys::CUgraphInstantiate_flags(0));
        issued?;
        let marks = self
            .trace
            .as_ref()
            .map(|t| (t.clone(), t.tracer.lock().unwrap().take_captured()));
        let graph = ended?.ok_or_else(|| CudaError::Shape("captured an empty graph".into()))?;
        graph.upload()?;
        Ok(GpuGraph {
            graph,
            issued: self.issued.clone(),
            overlap: self.overlap.clone(),
            trace: marks,
        })
    }
}

/// Launches kernel `$name` with `cfg`; every argument must be a place
/// (a variable) of the kernel parameter's exact type (`u64` for pointers,
/// `i32`, `f32`), so that it outlives the launch call. `launch!(hint gpu,
/// ...)` launches a kernel that writes nothing ([`Gpu::launch_hint`]).
#[macro_export]
macro_rules! launch {
    (hint $gpu:expr, $name:expr, $cfg:expr; $($arg:expr),* $(,)?) => {
        $crate::launch!(@with launch_hint, $gpu, $name, $cfg; $($arg),*)
    };
    (cluster $x:expr, $gpu:expr, $name:expr, $cfg:expr; $($arg:expr),* $(,)?) => {{
        let cfg: cudarc::driver::LaunchConfig = $cfg;
        let gpu: &$crate::Gpu = $gpu;
        let name: &str = $name;
        let cluster_x: u32 = $x;
        let mut params = [$( &$arg as *const _ as *mut ::core::ffi::c_void ),*];
        // SAFETY: as below; the grid's x is a multiple of `cluster_x` (the caller's).
        unsafe { gpu.launch_cluster(name, cfg, cluster_x, &mut params) }
    }};
    (@with $method:ident, $gpu:expr, $name:expr, $cfg:expr; $($arg:expr),* $(,)?) => {{
        let cfg: cudarc::driver::LaunchConfig = $cfg;
        let gpu: &$crate::Gpu = $gpu;
        let name: &str = $name;
        let mut params = [$( &$arg as *const _ as *mut ::core::ffi::c_void ),*];
        // SAFETY: argument types match the kernel's signature (each wrapper is
        // written beside its .cu source) and every pointer was range-checked.
        unsafe { gpu.$method(name, cfg, &mut params) }
    }};
    ($gpu:expr, $name:expr, $cfg:expr; $($arg:expr),* $(,)?) => {
        $crate::launch!(@with launch_raw, $gpu, $name, $cfg; $($arg),*)
    };
}

#[cfg(test)]
mod tests {
    use super::note_launch;

    #[test]
    fn kernels_that_let_the_next_go_early_pass_on_what_they_overlap() {
        let mut overlap = vec![""];
        // Allowing early off: each launch is all the next one may overlap.
        note_launch(&mut overlap, "linear_skinny_f16", false);
        assert_eq!(overlap, ["linear_skinny_f16"]);
        note_launch(&mut overlap, "rope_kv_append_f16", false);
        assert_eq!(overlap, ["rope_kv_append_f16"]);
        // On: a skinny projection after the append leaves the append in the
        // list (the attention after them must not read the cache early)...
        note_launch(&mut overlap, "linear_skinny_prenormed_f16", true);
        assert_eq!(
            overlap,
            ["rope_kv_append_f16", "linear_skinny_prenormed_f16"]
        );
        note_launch(&mut overlap, "swiglu_skinny_prenormed_f16", true);
        note_launch(&mut overlap, "linear_skinny_prenormed_f16", true);
        assert_eq!(
            overlap,
            [
                "rope_kv_append_f16",
                "linear_skinny_prenormed_f16",
                "swiglu_skinny_prenormed_f16"
            ]
        );
        // ...and any other kernel (it waits before it lets the next go) resets it.
        note_launch(&mut overlap, "expert_attention_cluster_f16", true);
        assert_eq!(overlap, ["expert_attention_cluster_f16"]);
    }
}
