//! The device: adapter selection, buffers split into whole-row chunks, and
//! the recorder that turns kernel launches into dispatches of one open
//! compute pass of one pending command encoder, submitted only when the
//! host needs a result.

use crate::shaders::{compose, Kernel, Load, Reduce};
use crate::{Result, WgpuError};
use half::{f16, slice::HalfFloatSliceExt};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Element type of every tensor and cache buffer on the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Storage {
    /// fp16 storage, fp32 math (adapters with `SHADER_F16`).
    F16,
    /// f32 storage and math.
    F32,
}

impl Storage {
    pub fn bytes(self) -> usize {
        match self {
            Storage::F16 => 2,
            Storage::F32 => 4,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Storage::F16 => "f16",
            Storage::F32 => "f32",
        }
    }
}

/// Choices [`Gpu::new`] would otherwise make from the adapter.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Storage precision; `None`: f16 where the adapter has `SHADER_F16`, else f32.
    pub storage: Option<Storage>,
    /// Largest single buffer in bytes; `None`: the adapter's
    /// `max_storage_buffer_binding_size` (and `max_buffer_size`). Tests set
    /// it small to exercise the split paths.
    pub max_buffer_bytes: Option<u64>,
    /// A case-insensitive substring of the adapter's name; `None`: the
    /// `WGPU_ADAPTER_NAME` environment variable, if set.
    pub adapter_name: Option<String>,
    /// How workgroups reduce; `None`: subgroup operations where the adapter
    /// has `SUBGROUP`, unless `FASTSLOW_WGPU_SUBGROUPS=0`, else workgroup
    /// trees. Asking for subgroups on an adapter without them is an error.
    pub reduce: Option<Reduce>,
    /// The causal attention scores keys staged in workgroup memory;
    /// `None`: `FASTSLOW_WGPU_CAUSAL_STAGED=1` (off: slower on lavapipe and
    /// on the H200).
    pub causal_staged: Option<bool>,
    /// Weight loads a row a skinny projection's lane issues before it uses
    /// any (1, 2, 4 or 8; capped at 16 a thread: fewer where a thread takes
    /// several rows, or gate and up; the sums are the same bits for every
    /// count). `None`: `FASTSLOW_WGPU_SKINNY_STEPS`, else 2 on GPU adapters
    /// (two against one: the H200 through Vulkan's append 13.31 -> 12.47
    /// ms, session 9; 4 and 8 slower on the H100, session 18, and 1 on the
    /// H200, session 19) and 1 on CPU adapters (lavapipe: 5-40 % slower
    /// with two).
    pub skinny_steps: Option<usize>,
    /// The same for projections of fewer than
    /// [`GpuOptions::skinny_min_groups`] workgroups (the expert's o_proj and
    /// down: 128 workgroups, one an SM of a large GPU), where the grid
    /// cannot hide a lane's round trips; `None`:
    /// `FASTSLOW_WGPU_SKINNY_STEPS_FEW`, else [`GpuOptions::skinny_steps`]
    /// (session 18: 4 and 8 everywhere were slower on the H100; session 19
    /// on the H200: 4 even, 8 slower, on the short grids alone).
    pub skinny_steps_few: Option<usize>,
    /// Causal attention of up to 16 rows (the append) takes the expert
    /// attention's split kernels with a causal mask (else a workgroup a
    /// (row, head)); `None`: `FASTSLOW_WGPU_APPEND_SPLIT=1` on, else off
    /// (the H200, session 11: the append at 40 / 100 frames 9.907 / 11.507
    /// ms with the split kernels, 8.827 / 9.953 without).
    pub append_split: Option<bool>,
    /// The backbone's causal attention through `row_attention.wgsl` (a
    /// workgroup a (row, head), a key row read by consecutive threads with
    /// vector loads, every load of a block issued at once) where it does
    /// not take the split kernels; `None`: `FASTSLOW_WGPU_ROW_CAUSAL=1` on,
    /// `=0` off (`causal_attention.wgsl`), unset on except on a CPU adapter
    /// (the H200, session 16: the append at 40 frames 9.11 -> 8.54 ms).
    pub row_causal: Option<bool>,
    /// The expert's attention through `row_attention.wgsl` (one dispatch, no
    /// split and no merge); `None`: `FASTSLOW_WGPU_ROW_EXPERT=1` on, `=0`
    /// off (the split kernels), unset on except on a CPU adapter (the H200,
    /// session 16: one layer's expert attention at 40 frames 34 -> 17 us on
    /// the device).
    pub row_expert: Option<bool>,
    /// The row attention (both users) takes two query rows a workgroup,
    /// each loaded key and value serving both (`row_attention.wgsl` with
    /// `ROWS = 2`: about 20 KB of workgroup memory, taken only where the
    /// adapter allows [`row_attention_workgroup_bytes`]; 128 threads a
    /// workgroup only); `None`:
    /// `FASTSLOW_WGPU_ROW_PAIRS=1` on, else off (the H200, session 16: the
    /// expert tick 3.21 -> 3.37 ms at 40 frames with two).
    pub row_pairs: Option<bool>,
    /// The most loads a row-attention thread issues for a block of keys (4,
    /// 8 or 16; blocks of 32, 64 or 128 keys at head_dim 128): fewer values
    /// held at once, more blocks in turn. `None`: `FASTSLOW_WGPU_ROW_LOADS`,
    /// else 16 (the H200, session 19: the one-layer attention 25 / 38 us
    /// at 40 / 100 frames with 16, 32 / 48 with 8, 34 / 58 with 4).
    pub row_loads: Option<usize>,
    /// Threads a row-attention workgroup (128, 256 or 512): a wider one
    /// takes a block of 2 or 4 times the keys, so fewer blocks in turn
    /// (taken only where the adapter allows the threads and
    /// [`row_attention_workgroup_bytes`], else 128; 8 loads a block at the
    /// most at 512). `None`:
    /// `FASTSLOW_WGPU_ROW_THREADS`, else 128 (the H100, session 18: 256
    /// and 512 slower, the one-layer attention 20 -> 25 and 36 us at 40
    /// frames).
    pub row_threads: Option<usize>,
    /// The row attention's softmax sum kept a thread and reduced once
    /// after the last block, not a block (`row_attention.wgsl`'s LATE_SUM:
    /// 4 barriers a block, not 6). `None`: `FASTSLOW_WGPU_ROW_LATE_SUM=1`
    /// on, else off (the H200, session 19, without the shuffles: even; the
    /// shuffles, the default on GPUs, have a late sum of their own).
    pub row_late_sum: Option<bool>,
    /// The row attention's scores and P by subgroup shuffles within each
    /// key row's threads (`row_attention.wgsl`'s SHUFFLED: two barriers a
    /// block, no workgroup memory for them; the sum late), where a key
    /// row's threads fit the adapter's least subgroup size and 16 lanes
    /// ([`crate::ops::ROW_SHUFFLE_KEY_THREADS`]), at one row a workgroup or
    /// two ([`GpuOptions::row_pairs`]); only with subgroup reductions. `None`:
    /// `FASTSLOW_WGPU_ROW_SHUFFLE=1` on, `=0` off, else on for GPU adapters
    /// with subgroup reductions (the H100, session 18: the expert tick
    /// 3.032 / 3.479 -> 2.859 / 3.183 ms at 40 / 100 frames, the append
    /// 7.93 / 8.21 -> 7.76 / 8.12).
    pub row_shuffle: Option<bool>,
    /// The row attention's next block of keys loaded with this block's
    /// values (`row_attention.wgsl`'s PIPELINE: only the first block waits
    /// for its keys; up to 16 more loaded registers a thread). `None`:
    /// `FASTSLOW_WGPU_ROW_PIPELINE=1` on, else off (session 18: not yet on
    /// a GPU).
    pub row_pipeline: Option<bool>,
    /// The expert's row attention split along its keys, about this many
    /// cache positions a split (0: no split): a (row, head) takes
    /// `capacity / row_split_keys` workgroups (at most the split
    /// attention's scratch), each over an even share of the keys, and the
    /// split attention's merge combines them (two dispatches, not one: a
    /// workgroup's chain of key blocks one block long, not the cache's
    /// length over 128). One row and 128 threads a workgroup only. `None`:
    /// `FASTSLOW_WGPU_ROW_SPLIT_KEYS`, else 0 (the H200, session 19: the
    /// one-layer attention 25 / 38 us at 40 / 100 frames without, 31 / 43
    /// at 256, 43 / 43 at 128, 57 / 60 at 64: slower at every size).
    pub row_split_keys: Option<usize>,
    /// Consecutive [`Gpu::run`] calls record into one open compute pass
    /// (each op its own pass otherwise: a pass boundary costs a command
    /// buffer split in wgpu, and on some drivers much more than a
    /// dispatch). The order and visibility between dispatches are the same
    /// either way: WebGPU orders the dispatches of a pass and wgpu places
    /// its barriers between them. `None`: on unless
    /// `FASTSLOW_WGPU_SHARED_PASS=0`.
    pub shared_pass: Option<bool>,
    /// Cache positions a split of the split attention is sized for (the
    /// splits are `capacity / split_keys`: 1 to 8 from 128 up, to
    /// [`crate::ops::MAX_SPLITS`] below; [`crate::ops::expert_splits`]);
    /// `None`: `FASTSLOW_WGPU_SPLIT_KEYS`, else 24 (the H200, session 11:
    /// one layer's expert attention at 40 frames 57 -> 36 us on the
    /// device against 128; 12 was slower than 24).
    pub split_keys: Option<usize>,
    /// The most lanes a skinny projection gives one weight row: 32 (one
    /// subgroup's worth, 4 rows a workgroup), 64 or 128 (one row a
    /// workgroup); a row takes the most of those that leave each lane at
    /// least 4 K steps (`ops::skinny_lanes`), so long rows on few outputs
    /// (the expert's `[4096 -> 512]`: 128 workgroups at 32) get more
    /// workgroups. `None`: `FASTSLOW_WGPU_SKINNY_LANES`, else 32.
    pub skinny_lanes: Option<usize>,
    /// The fewest lanes a skinny projection gives one weight row: 32, or
    /// 16 (8 rows a workgroup) for short rows (fewer than 128 load words:
    /// the expert's 512-wide inputs), whose lanes then take 4 steps each
    /// instead of 2 and whose lane sums are half as long. `None`:
    /// `FASTSLOW_WGPU_SKINNY_MIN_LANES` (8, 16 or 32), else 16 (the H200,
    /// session 11: the expert tick 5.459 -> 5.016 ms against 32; session
    /// 19: 32 again +0.3 ms). 8 takes effect with
    /// [`GpuOptions::skinny_lane_words`] above 4.
    pub skinny_min_lanes: Option<usize>,
    /// The fewest load words a skinny lane takes of a row (4, 8 or 16): a
    /// row of W words gets the most lanes L (between the fewest and the
    /// most) with W >= words L, so more words a lane means fewer lanes, more
    /// rows a workgroup and a shorter lane sum for the same weight bytes
    /// (the expert's 512-wide rows, 64 words of 8 halves: 16 lanes at 4,
    /// 8 lanes at 8 with `skinny_min_lanes` 8; its 1376-wide down rows: 32
    /// lanes at 4, 16 at 8). `None`: `FASTSLOW_WGPU_SKINNY_LANE_WORDS`,
    /// else 4 (session 19: 8 and 16 not yet on a GPU).
    pub skinny_lane_words: Option<usize>,
    /// The most weight rows a skinny projection's thread takes over one x
    /// load (1, 2 or 4) where a row has 32 lanes or more: a projection takes
    /// the most that leave it at least [`crate::ops::SKINNY_MIN_GROUPS`]
    /// workgroups (`ops::skinny_rows`), so that each x value is loaded and
    /// converted once for that many rows. `None`:
    /// `FASTSLOW_WGPU_SKINNY_ROWS`, else 2 on a GPU adapter (the H200,
    /// session 16: the append at 40 / 100 frames 7.62 / 8.02 -> 7.12 / 7.52
    /// ms; 4: slower than 1) and 1 on a CPU adapter.
    pub skinny_rows: Option<usize>,
    /// The same for the short rows of 16 lanes (the expert's 512-wide
    /// inputs: its QKV). `None`: `FASTSLOW_WGPU_SKINNY_ROWS_SHORT`, else 1
    /// (the H200, session 16: 2 made the expert tick 1 % slower).
    pub skinny_rows_short: Option<usize>,
    /// The skinny projections sum their lanes' partials by subgroup
    /// shuffles (a butterfly over the adapter's least subgroup size, at
    /// most the row's lanes; `linear_skinny.wgsl`'s SHUFFLE): no barrier or
    /// workgroup memory in the epilogue where a subgroup holds a row's
    /// lanes. Only with subgroup reductions ([`GpuOptions::reduce`]) and
    /// a least subgroup size that is a power of two. `None`:
    /// `FASTSLOW_WGPU_SKINNY_SHUFFLE=1` on, else off (session 17: not yet
    /// on a GPU).
    pub skinny_shuffle: Option<bool>,
    /// The fewest workgroups a projection keeps when its threads take
    /// several rows; `None`: [`crate::ops::SKINNY_MIN_GROUPS`] (the op
    /// checks set 1, so that small shapes take several rows too).
    pub skinny_min_groups: Option<usize>,
    /// The pending work is submitted after every this many dispatches (0:
    /// only when something needs it: a read, a write, the argument ring
    /// full), so that the device starts on a tick's first layers while the
    /// host records the rest (a tick records its ~200 dispatches before the
    /// device starts otherwise). `None`: `FASTSLOW_WGPU_SUBMIT_EVERY`, else 8
    /// on a GPU adapter (with `submit_grow`, the H200, session 16: the
    /// expert tick 4.42 -> 3.61 ms; 16 even with it in session 19) and 0 on
    /// a CPU adapter (lavapipe runs a
    /// submit only when the host waits, so early submits gain nothing).
    pub submit_every: Option<usize>,
    /// With `submit_every` N > 0: the first submit after the host last
    /// waited for the device comes after N dispatches, each next one after
    /// twice as many as the one before (N, 2N, 4N, ...), so that an idle
    /// device starts early and a long tick still takes few submits (each
    /// costs the host a fixed 15-40 us here). `None`:
    /// `FASTSLOW_WGPU_SUBMIT_GROW=1` on, `=0` off (every N), unset on
    /// except on a CPU adapter.
    pub submit_grow: Option<bool>,
    /// Argument blocks kept in the argument buffer by their contents: a
    /// dispatch whose block is there already binds it where it is, and only
    /// new blocks are written (at the next submit), so that a run repeated
    /// with the same arguments (the expert tick: its visible length is read
    /// on the device) writes none after the first, and no submit's write
    /// waits for the previous submit's reads of the buffer. When the buffer
    /// is full the host submits, waits for the device and starts it over.
    /// `None`: `FASTSLOW_WGPU_ARGS_KEPT=1` on, else off (the H200, session
    /// 19: with submits from 16 the expert tick 4 % faster in one call, 1 %
    /// in the next; and where the arguments change from run to run, as in
    /// the bench's copy ceiling, 1.7 times slower: a full ring waits for
    /// the device).
    pub args_kept: Option<bool>,
    /// A device timestamp after every dispatch of each timed run
    /// ([`Gpu::timestamp_start`] .. [`Gpu::timestamp_end`]), summed by
    /// kernel, grid and bound bytes ([`Gpu::profile_take`]): where a tick's device time
    /// goes, barriers and launch gaps counted with the dispatch after them.
    /// Needs `TIMESTAMP_QUERY_INSIDE_PASSES` (an error otherwise). `None`:
    /// `FASTSLOW_WGPU_PROFILE=1` on, else off.
    pub profile: Option<bool>,
    /// Bytes of the argument ring (at least [`ARGS_WINDOW`]); `None`: 1 MiB.
    /// Small rings are for tests of what happens when it fills.
    pub args_ring: Option<u64>,
    /// The runtime checks wgpu's shader translation adds to every shader
    /// (`wgpu::ShaderRuntimeChecks`): a clamp on every index into a local
    /// or workgroup array (and into buffers where the driver has no robust
    /// access of its own), a bounding counter in every loop, a guard on
    /// every integer division. `false` builds the shaders with none of
    /// them (`create_shader_module_trusted`): sound because the shaders
    /// are this crate's own, their loops bounded, their indices and
    /// divisors kept in range by the host's checks of every op's shapes,
    /// and each op checked against the CPU reference with them off; buffer
    /// accesses stay bounded by the driver's robust access where it has
    /// it, as wgpu enables it. `None`: `FASTSLOW_WGPU_SHADER_CHECKS=1` on,
    /// else off (the H200, session 20: the expert tick 3.10 -> 2.55-2.61 ms
    /// at 40 frames and 3.45-3.47 -> 2.93-3.00 at 100, the append 7.05 ->
    /// 6.20-6.22 ms; wgpu 30 adds a counter to every loop, which the
    /// driver's compiler keeps).
    pub shader_checks: Option<bool>,
    /// Vulkan's robust buffer access (`robustBufferAccess` and
    /// `robustBufferAccess2`, which wgpu enables on every Vulkan device it
    /// opens): the driver bounds every storage access in every shader.
    /// `false` opens the device without them (`device.rs`): sound for the
    /// same reasons as [`GpuOptions::shader_checks`]'s `false`, every op
    /// checked against the CPU reference without them; on other backends
    /// it changes nothing. `None`: `FASTSLOW_WGPU_ROBUST_ACCESS=0` off,
    /// else on.
    pub robust_access: Option<bool>,
    /// The engine's captured work (the expert tick) recorded ahead into a
    /// command buffer of its own ([`Gpu::record_ahead`]) and submitted
    /// whole when it runs, so that a tick is one command buffer and its
    /// recording happens between ticks (the engine's `Backend::rearm`).
    /// `None`: `FASTSLOW_WGPU_RECORD_AHEAD=1` on, `=0` off, unset on except
    /// on a CPU adapter.
    pub record_ahead: Option<bool>,
}

/// Bytes of one argument block (the binding window of the argument ring).
pub const ARGS_WINDOW: u64 = 4096;
/// Bytes of the argument ring by default; when full, the pending work is
/// submitted ([`GpuOptions::args_ring`]).
const ARGS_RING: u64 = 1 << 20;
/// Writes bytes `at..at + piece.len()` of a tensor's storage encoding into
/// `piece`; an error says what was wrong with the source.
pub type Fill<'a> = dyn FnMut(usize, &mut [u8]) -> std::result::Result<(), String> + 'a;

/// Largest piece [`Gpu::tensor_filled`] fills and queues at once.
pub const UPLOAD_PIECE: usize = 32 << 20;
/// Queued upload bytes after which [`Gpu::tensor_filled`] flushes.
pub const UPLOAD_FLUSH: usize = 256 << 20;

type DeadList = Arc<Mutex<Vec<u64>>>;

/// A device buffer with an identity (for the bind group cache). Dropping it
/// evicts the bind groups that name it at the next submit.
pub struct Buf {
    pub id: u64,
    pub buf: wgpu::Buffer,
    /// Bytes (a multiple of 4).
    pub size: u64,
    dead: DeadList,
}

impl Drop for Buf {
    fn drop(&mut self) {
        if let Ok(mut d) = self.dead.lock() {
            d.push(self.id);
        }
    }
}

/// Rows `row0 .. row0 + rows` of a tensor, in one buffer.
pub struct Chunk {
    pub row0: usize,
    pub rows: usize,
    pub buf: Buf,
}

/// A row-major `[rows, cols]` matrix of [`Storage`] elements, split into
/// whole-row chunks no larger than the device's buffer limit (one chunk
/// unless the tensor is larger).
pub struct DevTensor {
    pub rows: usize,
    pub cols: usize,
    pub chunks: Vec<Chunk>,
}

impl DevTensor {
    /// The buffer of a tensor that is one chunk (every activation).
    pub fn single(&self, what: &str) -> Result<&Buf> {
        match self.chunks.as_slice() {
            [c] => Ok(&c.buf),
            _ => Err(WgpuError::Shape(format!(
                "{what}: [{}, {}] is split into {} buffers; only weights and gather sources may be",
                self.rows,
                self.cols,
                self.chunks.len()
            ))),
        }
    }

    /// Index of the chunk holding `row`.
    pub fn chunk_of(&self, row: usize) -> usize {
        self.chunks
            .iter()
            .position(|c| row < c.row0 + c.rows)
            .unwrap_or(self.chunks.len().saturating_sub(1))
    }
}

/// One kernel launch: the kernel, its variant, its argument words, its
/// buffers (in [`Kernel::bindings`] order) and its grid.
/// Pipeline constants a dispatch can set (the skinny projections set six).
pub const MAX_CONSTS: usize = 6;

pub struct Dispatch<'a> {
    pub kernel: Kernel,
    /// Vector loads (projections whose reduced dimension is a multiple of
    /// [`Gpu::vector_load`]'s values).
    pub vec4: bool,
    /// Values of the kernel's pipeline constants ([`Kernel::overrides`]):
    /// the token count, the fused norm, the loads in flight a row, the
    /// lanes a row, the rows a thread and the butterfly's lanes of the
    /// skinny projections, the query count and head_dim of the expert
    /// attention, the causal attention's staging, the row attention's
    /// loads, late sum, shuffles and early keys; unused elsewhere.
    pub consts: [u32; MAX_CONSTS],
    pub args: Vec<u32>,
    pub bufs: Vec<&'a Buf>,
    pub groups: [u32; 3],
}

/// A pipeline's identity: kernel, vec4 loads, pipeline constants.
type PipeKey = (Kernel, bool, [u32; MAX_CONSTS]);

struct Pipe {
    pipeline: wgpu::ComputePipeline,
}

/// Work recorded ahead ([`Gpu::record_ahead`]): a finished command buffer
/// and the argument blocks its dispatches bind, from offset 0 of the ring.
pub struct Recorded {
    commands: wgpu::CommandBuffer,
    args: Vec<u8>,
}

impl std::fmt::Debug for Recorded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorded")
            .field("arg_bytes", &self.args.len())
            .finish_non_exhaustive()
    }
}

#[derive(Default)]
struct Recorder {
    /// The open compute pass of `encoder`, kept across [`Gpu::run`] calls
    /// ([`GpuOptions::shared_pass`]); ended before anything else is recorded
    /// into the encoder and before it is submitted. Declared first: it must
    /// drop before the encoder.
    pass: Option<wgpu::ComputePass<'static>>,
    encoder: Option<wgpu::CommandEncoder>,
    /// Host copy of the argument ring's used part, written before each submit.
    args: Vec<u8>,
    /// With [`GpuOptions::args_kept`]: the offset of every block in `args`
    /// (a mirror of the buffer's used part, kept across submits), and the
    /// first byte not yet written to the device.
    kept: HashMap<Vec<u8>, u32>,
    kept_written: usize,
    /// Argument bytes written to the device, in all.
    args_written: u64,
    bind_groups: HashMap<Vec<u64>, wgpu::BindGroup>,
    readback: Option<wgpu::Buffer>,
    dispatches: u64,
    /// Dispatches recorded since the last submit.
    unsubmitted: usize,
    /// Recording ahead ([`Gpu::record_ahead`]): no submit is forced, and
    /// one that happens anyway (a host transfer, a full argument ring)
    /// sets `ahead_broken`, which gives up the recording.
    ahead: bool,
    ahead_broken: bool,
    /// Dispatches the next forced submit waits for (with `submit_grow`;
    /// 0: `submit_every`, as after the host waited for the device).
    submit_after: usize,
    submits: u64,
    /// Host time spent recording dispatches and submitting, nanoseconds.
    record_ns: u64,
    submit_ns: u64,
    /// Of `submit_ns`, the encoders' `finish` (wgpu encoding the recorded
    /// passes into the backend's commands).
    finish_ns: u64,
    /// The dispatches of the timed run being recorded, where profiling
    /// ([`GpuOptions::profile`]): query `i + 1` is written after `marks[i]`.
    marks: Vec<String>,
    /// Whether a timed run is being recorded (between `timestamp_start`
    /// and `timestamp_end`).
    profiling: bool,
    /// Marks past the query set's capacity (not timed).
    unmarked: u64,
    /// The marks resolved by `timestamp_end`, read by `timestamp_ms`.
    resolved_marks: Vec<String>,
    profile: ProfileTotals,
}

/// Device time summed by dispatch label over the profiled runs.
#[derive(Debug, Clone, Default)]
pub struct ProfileTotals {
    /// Timed runs summed.
    pub runs: u64,
    /// (label: kernel entry, grid and the bytes of the buffers it binds,
    /// total nanoseconds, dispatches), in
    /// the order first seen.
    pub rows: Vec<(String, f64, u64)>,
    /// Dispatches past the query set's capacity, not timed.
    pub untimed: u64,
}

/// The most loads a row-attention thread issues for a block at `threads`
/// threads a workgroup: 16, or 8 at 512 (its partial dots in 23 KB of
/// workgroup memory, not 39: lavapipe has 32). [`GpuOptions::row_loads`]
/// is capped to it.
pub const fn row_attention_max_loads(threads: u32) -> u32 {
    if threads >= 512 {
        8
    } else {
        16
    }
}

/// Workgroup memory `row_attention.wgsl` takes at `rows` query rows and
/// `threads` threads a workgroup (a row's query 136 floats, its partial
/// dots `max loads + 1` a thread and its P one a thread, the reduction
/// prelude's one a thread): what [`GpuOptions::row_pairs`] and
/// [`GpuOptions::row_threads`] need of the adapter (10,272 bytes at one row
/// and 128 threads).
pub const fn row_attention_workgroup_bytes(rows: u32, threads: u32) -> u32 {
    let part = row_attention_max_loads(threads) + 1;
    4 * (rows * 136 + rows * part * threads + rows * threads + threads)
}

/// The profile's row for the start of each new submit of a timed run: the
/// device idle until the host submits, then the writes queued before it.
pub const NEW_SUBMIT_MARK: &str = "(a new submit: waiting for the host, queued writes)";

/// Timestamps a profiled run can hold (the start and one a dispatch); the
/// dispatches past them are counted as untimed.
pub const PROFILE_QUERIES: u32 = wgpu::QUERY_SET_MAX_QUERIES;

/// Counters of the work recorded so far.
#[derive(Debug, Clone, Copy, Default)]
pub struct GpuStats {
    pub dispatches: u64,
    pub submits: u64,
    /// Host time spent in [`Gpu::run`] (validating, looking up pipelines and
    /// bind groups, encoding), milliseconds.
    pub record_ms: f64,
    /// Host time spent submitting (the argument ring's write, `finish`,
    /// `submit`), milliseconds.
    pub submit_ms: f64,
    /// Of `submit_ms`, the encoders' `finish` (where wgpu encodes a
    /// compute pass's commands into the backend's), milliseconds.
    pub finish_ms: f64,
    pub pipelines: usize,
    pub bind_groups: usize,
    /// Argument bytes written to the device.
    pub args_written: u64,
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub storage: Storage,
    /// The projections' vector load ([`Gpu::vector_load`]).
    vector_load: Load,
    /// The causal attention's staged scores ([`GpuOptions::causal_staged`]).
    pub causal_staged: bool,
    /// The skinny projections' weight loads in flight a row
    /// ([`GpuOptions::skinny_steps`]).
    pub skinny_steps: usize,
    /// ([`GpuOptions::skinny_steps_few`]).
    pub skinny_steps_few: usize,
    /// Short causal attention through the split kernels
    /// ([`GpuOptions::append_split`]).
    pub append_split: bool,
    /// ([`GpuOptions::row_causal`]).
    pub row_causal: bool,
    /// ([`GpuOptions::row_expert`]).
    pub row_expert: bool,
    /// ([`GpuOptions::row_pairs`], where the adapter's workgroup memory allows it).
    pub row_pairs: bool,
    /// ([`GpuOptions::row_loads`], at most [`row_attention_max_loads`]).
    pub row_loads: usize,
    /// ([`GpuOptions::row_threads`], where the adapter allows it).
    pub row_threads: usize,
    /// ([`GpuOptions::row_late_sum`]).
    pub row_late_sum: bool,
    /// The most threads a key row takes for the row attention's shuffles (0:
    /// none; [`GpuOptions::row_shuffle`]: the adapter's least subgroup size).
    pub row_shuffle: usize,
    /// ([`GpuOptions::row_pipeline`]).
    pub row_pipeline: bool,
    /// ([`GpuOptions::row_split_keys`]; 0: none).
    pub row_split_keys: usize,
    /// Ops share one open compute pass ([`GpuOptions::shared_pass`]).
    pub shared_pass: bool,
    /// Cache positions a split is sized for ([`GpuOptions::split_keys`]).
    pub split_keys: usize,
    /// The most lanes a skinny projection's row takes ([`GpuOptions::skinny_lanes`]).
    pub skinny_lanes: usize,
    /// The fewest ([`GpuOptions::skinny_min_lanes`]).
    pub skinny_min_lanes: usize,
    /// Load words a lane at least ([`GpuOptions::skinny_lane_words`]).
    pub skinny_lane_words: usize,
    /// The most rows a thread ([`GpuOptions::skinny_rows`]).
    pub skinny_rows: usize,
    /// The most rows a thread of a 16-lane row ([`GpuOptions::skinny_rows_short`]).
    pub skinny_rows_short: usize,
    /// Lanes a skinny projection's butterfly sums, at most (0: none;
    /// [`GpuOptions::skinny_shuffle`]: the adapter's least subgroup size).
    pub skinny_shuffle: usize,
    /// ([`GpuOptions::skinny_min_groups`]).
    pub skinny_min_groups: usize,
    /// Dispatches between submits, 0: none forced ([`GpuOptions::submit_every`]).
    pub submit_every: usize,
    /// Whether that doubles after each submit ([`GpuOptions::submit_grow`]).
    pub submit_grow: bool,
    /// Argument blocks kept by content ([`GpuOptions::args_kept`]).
    pub args_kept: bool,
    /// wgpu's runtime checks in the shaders ([`GpuOptions::shader_checks`]).
    pub shader_checks: bool,
    /// Whether the device bounds every storage access
    /// ([`GpuOptions::robust_access`]; always true off Vulkan).
    pub robust_access: bool,
    /// Captured work recorded ahead ([`GpuOptions::record_ahead`]).
    pub record_ahead: bool,
    /// How the kernels that reduce across a workgroup do it.
    pub reduce: Reduce,
    /// Whether the adapter has subgroup operations (`SUBGROUP`).
    pub has_subgroups: bool,
    /// Largest buffer in bytes (chunks are at most this).
    pub max_buffer: u64,
    pub limits: wgpu::Limits,
    args_buf: wgpu::Buffer,
    /// Bytes of `args_buf` the blocks fill before the window's tail.
    args_ring: u64,
    args_align: u64,
    /// Bound where a kernel's optional input is absent (no bias).
    dummy: Option<Buf>,
    /// Buffer identities, shared with every [`Gpu::fork`] (bind groups are
    /// keyed by them).
    ids: Arc<AtomicU64>,
    dead: DeadList,
    error: Arc<Mutex<Option<String>>>,
    layouts: Arc<Mutex<HashMap<Kernel, (wgpu::BindGroupLayout, wgpu::PipelineLayout)>>>,
    modules: Arc<Mutex<HashMap<(&'static str, bool), wgpu::ShaderModule>>>,
    pipes: Arc<Mutex<HashMap<PipeKey, Arc<Pipe>>>>,
    rec: Mutex<Recorder>,
    /// Device timestamps around timed work, where the adapter has
    /// `TIMESTAMP_QUERY_INSIDE_ENCODERS` (each handle its own pair).
    timestamps: Option<Timestamps>,
    /// A timestamp after every dispatch of a timed run, where profiling.
    profile: Option<Timestamps>,
}

/// Timestamp queries (a pair, or [`PROFILE_QUERIES`] for the profile) and
/// the buffer they resolve into.
struct Timestamps {
    set: wgpu::QuerySet,
    resolved: Buf,
    /// Nanoseconds a timestamp tick.
    period_ns: f64,
}

impl Gpu {
    /// Whether the adapter is a CPU implementation (lavapipe, SwiftShader).
    pub fn is_cpu_adapter(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }
}

/// A switch from the environment: `1` on, `0` off, unset (or anything
/// else) `default`.
fn env_switch(name: &str, default: bool) -> bool {
    match std::env::var(name).as_deref() {
        Ok("1") => true,
        Ok("0") => false,
        _ => default,
    }
}

/// A switch: `opt` where given, else `var` (`1` on, `0` off), else
/// `default`; logged as `wgpu {what}: {on or off text} ({var})`.
fn logged_switch(opt: Option<bool>, var: &str, default: bool, what: &str, text: [&str; 2]) -> bool {
    let on = opt.unwrap_or_else(|| env_switch(var, default));
    tracing::info!("wgpu {what}: {} ({var})", text[usize::from(!on)]);
    on
}

/// A count from the environment, `default` where unset; an error names a
/// value that is not one.
fn env_count(name: &str, default: usize) -> Result<usize> {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .map_err(|_| WgpuError::Device(format!("{name}={v:?}: not a count"))),
        Err(_) => Ok(default),
    }
}

/// An option of a few allowed counts: `asked`, else the environment's
/// `var`, else `default`; a value outside `allowed` is an error naming the
/// option, its variable and what it takes.
fn one_of(
    asked: Option<usize>,
    field: &str,
    var: &str,
    default: usize,
    allowed: &[usize],
) -> Result<usize> {
    let v = match asked {
        Some(v) => v,
        None => env_count(var, default)?,
    };
    if allowed.contains(&v) {
        return Ok(v);
    }
    let names: Vec<String> = allowed.iter().map(|a| a.to_string()).collect();
    let (last, rest) = names.split_last().expect("an allowed value");
    let takes = if rest.is_empty() {
        last.clone()
    } else {
        format!("{} or {last}", rest.join(", "))
    };
    Err(WgpuError::Device(format!("{field} ({var}) {v}: {takes}")))
}

fn adapter_rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let ty = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    (ty, backend)
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// The process's one instance for `backends`, made on first use and kept.
/// NVIDIA's Vulkan driver breaks after a few dozen instances made and
/// destroyed in one process: on the H100 and the H200 (driver 580.178) the
/// wgpu suite in one process found no adapter at all after about 30
/// backends had come and gone (sessions 18 and 19), and others report its
/// subgroup ids corrupted after about 11 such cycles. Devices still come
/// and go with their backends; only the instance stays.
fn instance_for(backends: wgpu::Backends) -> wgpu::Instance {
    static INSTANCES: std::sync::OnceLock<Mutex<HashMap<u32, wgpu::Instance>>> =
        std::sync::OnceLock::new();
    let mut made = INSTANCES
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    made.entry(backends.bits())
        .or_insert_with(|| {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
            desc.backends = backends;
            wgpu::Instance::new(desc)
        })
        .clone()
}

/// Picks the adapter: `WGPU_BACKEND` (a comma list: vulkan, metal, dx12, gl)
/// restricts the backends (default: Vulkan, Metal and DX12, then GL if
/// those have none); `name` or else `WGPU_ADAPTER_NAME` (case-insensitive
/// substring) restricts the names; among the rest, discrete before integrated before
/// virtual before CPU adapters, native APIs before GL.
fn pick_adapter(name: Option<&str>) -> Result<wgpu::Adapter> {
    let from_env = wgpu::Backends::from_env();
    let wanted_name = name
        .map(str::to_string)
        .or_else(|| std::env::var("WGPU_ADAPTER_NAME").ok())
        .filter(|s| !s.is_empty())
        .map(|s| s.to_lowercase());
    let tries: Vec<wgpu::Backends> = match from_env {
        Some(b) => vec![b],
        None => vec![wgpu::Backends::PRIMARY, wgpu::Backends::GL],
    };
    let mut seen = Vec::new();
    for backends in tries {
        let instance = instance_for(backends);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let mut usable: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| {
                let info = a.get_info();
                seen.push(describe(&info));
                a.get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
                    && wanted_name
                        .as_ref()
                        .is_none_or(|n| info.name.to_lowercase().contains(n))
            })
            .collect();
        usable.sort_by_key(|a| adapter_rank(&a.get_info()));
        if let Some(a) = usable.into_iter().next() {
            return Ok(a);
        }
    }
    let env = format!(
        "WGPU_BACKEND={}, adapter name {}",
        std::env::var("WGPU_BACKEND").unwrap_or_else(|_| "(unset)".into()),
        wanted_name.as_deref().unwrap_or("(any)")
    );
    Err(WgpuError::NoAdapter(if seen.is_empty() {
        format!("no adapter with compute shaders found ({env}); on Linux without a GPU, install Mesa's lavapipe (apt-get install mesa-vulkan-drivers)")
    } else {
        format!(
            "none of the adapters found matches ({env}) with compute shaders: {}",
            seen.join("; ")
        )
    }))
}

fn align_up(v: u64, a: u64) -> u64 {
    v.div_ceil(a) * a
}

impl Gpu {
    /// Opens the adapter `pick_adapter` chooses; a clear error (never a
    /// panic) when there is none. Logs the adapter, the storage precision
    /// and the reduction strategy.
    pub fn new(opts: &GpuOptions) -> Result<Gpu> {
        let adapter = pick_adapter(opts.adapter_name.as_deref())?;
        let info = adapter.get_info();
        let has_f16 = adapter.features().contains(wgpu::Features::SHADER_F16);
        let storage = match opts.storage {
            Some(Storage::F16) if !has_f16 => {
                return Err(WgpuError::Device(format!(
                    "f16 storage asked for, but {} lacks SHADER_F16",
                    info.name
                )))
            }
            Some(s) => s,
            None if has_f16 => Storage::F16,
            None => Storage::F32,
        };
        // 16-byte loads of 8 packed halves need unpack2x16float.
        let vector_load = match storage {
            Storage::F16
                if adapter
                    .get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::SHADER_F16_IN_F32) =>
            {
                Load::Packed8
            }
            _ => Load::Vec4,
        };
        let causal_staged = opts
            .causal_staged
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_CAUSAL_STAGED", false));
        let skinny_steps = one_of(
            opts.skinny_steps,
            "skinny_steps",
            "FASTSLOW_WGPU_SKINNY_STEPS",
            if info.device_type == wgpu::DeviceType::Cpu {
                1
            } else {
                2
            },
            &[1, 2, 4, 8],
        )?;
        let skinny_steps_few = one_of(
            opts.skinny_steps_few,
            "skinny_steps_few",
            "FASTSLOW_WGPU_SKINNY_STEPS_FEW",
            skinny_steps,
            &[1, 2, 4, 8],
        )?;
        let append_split = opts
            .append_split
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_APPEND_SPLIT", false));
        // The row attentions, the growing submits: on for GPU adapters (the
        // H200, session 16: expert tick 4.42 -> 3.09 ms with both); on
        // lavapipe the row attention is slower and submits cost nothing.
        let gpu_adapter = info.device_type != wgpu::DeviceType::Cpu;
        let row_causal = opts
            .row_causal
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROW_CAUSAL", gpu_adapter));
        let row_expert = opts
            .row_expert
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROW_EXPERT", gpu_adapter));
        let row_loads = one_of(
            opts.row_loads,
            "row_loads",
            "FASTSLOW_WGPU_ROW_LOADS",
            16,
            &[4, 8, 16],
        )?;
        let shared_pass = opts
            .shared_pass
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_SHARED_PASS", true));
        let split_keys = match opts.split_keys {
            Some(k) => k,
            None => env_count("FASTSLOW_WGPU_SPLIT_KEYS", 24)?,
        };
        if split_keys == 0 {
            return Err(WgpuError::Device(
                "split_keys (FASTSLOW_WGPU_SPLIT_KEYS) must be at least 1".into(),
            ));
        }
        let skinny_lanes = one_of(
            opts.skinny_lanes,
            "skinny_lanes",
            "FASTSLOW_WGPU_SKINNY_LANES",
            32,
            &[32, 64, 128],
        )?;
        let skinny_min_lanes = one_of(
            opts.skinny_min_lanes,
            "skinny_min_lanes",
            "FASTSLOW_WGPU_SKINNY_MIN_LANES",
            16,
            &[8, 16, 32],
        )?;
        let skinny_lane_words = one_of(
            opts.skinny_lane_words,
            "skinny_lane_words",
            "FASTSLOW_WGPU_SKINNY_LANE_WORDS",
            4,
            &[4, 8, 16],
        )?;
        let skinny_rows = one_of(
            opts.skinny_rows,
            "skinny_rows",
            "FASTSLOW_WGPU_SKINNY_ROWS",
            if gpu_adapter { 2 } else { 1 },
            &[1, 2, 4],
        )?;
        let skinny_rows_short = one_of(
            opts.skinny_rows_short,
            "skinny_rows_short",
            "FASTSLOW_WGPU_SKINNY_ROWS_SHORT",
            1,
            &[1, 2, 4],
        )?;
        let skinny_min_groups = opts
            .skinny_min_groups
            .unwrap_or(crate::ops::SKINNY_MIN_GROUPS);
        let submit_every = match opts.submit_every {
            Some(n) => n,
            None => env_count(
                "FASTSLOW_WGPU_SUBMIT_EVERY",
                if gpu_adapter { 8 } else { 0 },
            )?,
        };
        let submit_grow = opts
            .submit_grow
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_SUBMIT_GROW", gpu_adapter));
        let args_kept = logged_switch(
            opts.args_kept,
            "FASTSLOW_WGPU_ARGS_KEPT",
            false,
            "argument blocks",
            ["kept by content, only new ones written", "written a submit"],
        );
        let shader_checks = logged_switch(
            opts.shader_checks,
            "FASTSLOW_WGPU_SHADER_CHECKS",
            false,
            "shader runtime checks",
            ["on", "off"],
        );
        // On for GPU adapters since session 24 (the H100: the expert tick 2.64-2.76
        // -> 2.55 ms at 40 frames, its p99 4.4-9.8 -> 2.8-3.2; docs/kernels/wgsl.md).
        let record_ahead = logged_switch(
            opts.record_ahead,
            "FASTSLOW_WGPU_RECORD_AHEAD",
            gpu_adapter,
            "captured work",
            ["recorded ahead, submitted whole", "recorded when it runs"],
        );
        let has_subgroups = adapter.features().contains(wgpu::Features::SUBGROUP);
        let reduce = match opts.reduce {
            Some(Reduce::Subgroup) if !has_subgroups => {
                return Err(WgpuError::Device(format!(
                    "subgroup reductions asked for, but {} lacks SUBGROUP",
                    info.name
                )))
            }
            Some(r) => r,
            None if has_subgroups && env_switch("FASTSLOW_WGPU_SUBGROUPS", true) => {
                Reduce::Subgroup
            }
            None => Reduce::Workgroup,
        };
        // The shuffles' reach: the adapter's least subgroup size, where
        // the reductions take subgroups and it is a power of two.
        let least_subgroup = info.subgroup_min_size as usize;
        let shuffle_reach = |what: &str, asked: bool| {
            if !asked {
                0
            } else if reduce == Reduce::Subgroup && least_subgroup.is_power_of_two() {
                least_subgroup
            } else {
                tracing::warn!(
                    "wgpu: {what} by shuffles need subgroup reductions and a power-of-two least subgroup size ({}: {}, {least_subgroup}): workgroup memory",
                    info.name,
                    reduce.as_str()
                );
                0
            }
        };
        let skinny_shuffle = shuffle_reach(
            "the skinny projections' lane sums",
            opts.skinny_shuffle
                .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_SKINNY_SHUFFLE", false)),
        );
        // On for GPU adapters with subgroups (the H100, session 18: the
        // expert tick 3.032 / 3.479 -> 2.859 / 3.183 ms at 40 / 100 frames).
        let row_shuffle = shuffle_reach(
            "the row attention's scores",
            opts.row_shuffle.unwrap_or_else(|| {
                env_switch(
                    "FASTSLOW_WGPU_ROW_SHUFFLE",
                    gpu_adapter && reduce == Reduce::Subgroup,
                )
            }),
        );
        let mut features = wgpu::Features::empty();
        if storage == Storage::F16 {
            features |= wgpu::Features::SHADER_F16;
        }
        if reduce == Reduce::Subgroup {
            features |= wgpu::Features::SUBGROUP;
        }
        let timestamp_features =
            wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS;
        let has_timestamps = adapter.features().contains(timestamp_features);
        if has_timestamps {
            features |= timestamp_features;
        }
        let profile = opts
            .profile
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_PROFILE", false));
        if profile {
            let need = timestamp_features | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
            if !adapter.features().contains(need) {
                return Err(WgpuError::Device(format!(
                    "profiling (FASTSLOW_WGPU_PROFILE) needs timestamps inside passes, which {} lacks",
                    info.name
                )));
            }
            features |= need;
        }
        let limits = adapter.limits();
        let row_pairs_asked = opts
            .row_pairs
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROW_PAIRS", false));
        let row_threads_asked = one_of(
            opts.row_threads,
            "row_threads",
            "FASTSLOW_WGPU_ROW_THREADS",
            128,
            &[128, 256, 512],
        )?;
        if row_pairs_asked && row_threads_asked != 128 {
            return Err(WgpuError::Device(format!(
                "two rows a row-attention workgroup (FASTSLOW_WGPU_ROW_PAIRS) take 128 threads, not {row_threads_asked} (FASTSLOW_WGPU_ROW_THREADS)"
            )));
        }
        let row_fits = |rows: u32, threads: u32| {
            limits.max_compute_workgroup_storage_size
                >= row_attention_workgroup_bytes(rows, threads)
                && limits.max_compute_invocations_per_workgroup >= threads
                && limits.max_compute_workgroup_size_x >= threads
        };
        let row_pairs = row_pairs_asked && row_fits(2, 128);
        if row_pairs_asked && !row_pairs {
            tracing::warn!(
                "wgpu: two rows a row-attention workgroup need {} bytes of workgroup memory, {} has {}: one row a workgroup",
                row_attention_workgroup_bytes(2, 128),
                info.name,
                limits.max_compute_workgroup_storage_size
            );
        }
        let row_threads = if row_fits(1, row_threads_asked as u32) {
            row_threads_asked
        } else {
            tracing::warn!(
                "wgpu: {row_threads_asked} threads a row-attention workgroup need {} bytes of workgroup memory, {} has {} (and {} threads a workgroup): 128 threads",
                row_attention_workgroup_bytes(1, row_threads_asked as u32),
                info.name,
                limits.max_compute_workgroup_storage_size,
                limits.max_compute_invocations_per_workgroup
            );
            128
        };
        let row_loads = row_loads.min(row_attention_max_loads(row_threads as u32) as usize);
        let row_late_sum = opts
            .row_late_sum
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROW_LATE_SUM", false));
        let row_pipeline = opts
            .row_pipeline
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROW_PIPELINE", false));
        let row_split_keys = match opts.row_split_keys {
            Some(n) => n,
            None => env_count("FASTSLOW_WGPU_ROW_SPLIT_KEYS", 0)?,
        };
        if row_split_keys > 0 && (row_pairs || row_threads != 128) {
            return Err(WgpuError::Device(format!(
                "the split row attention (FASTSLOW_WGPU_ROW_SPLIT_KEYS={row_split_keys}) takes one row and 128 threads a workgroup, not {} and {row_threads} (FASTSLOW_WGPU_ROW_PAIRS, FASTSLOW_WGPU_ROW_THREADS)",
                if row_pairs { "two rows" } else { "one row" }
            )));
        }
        let robust_asked = opts
            .robust_access
            .unwrap_or_else(|| env_switch("FASTSLOW_WGPU_ROBUST_ACCESS", true));
        let (device, queue, robust_access) = crate::device::request_device(
            &adapter,
            &wgpu::DeviceDescriptor {
                label: Some("fastslow"),
                required_features: features,
                required_limits: limits.clone(),
                ..Default::default()
            },
            robust_asked,
        )?;
        tracing::info!(
            "wgpu robust buffer access: {} (FASTSLOW_WGPU_ROBUST_ACCESS)",
            if robust_access { "on" } else { "off" }
        );
        let error: Arc<Mutex<Option<String>>> = Arc::new(Mutex::new(None));
        let sink = error.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            tracing::error!("wgpu: {e}");
            let mut s = sink.lock().unwrap_or_else(|p| p.into_inner());
            if s.is_none() {
                *s = Some(e.to_string());
            }
        }));
        let mut max_buffer = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        if let Some(m) = opts.max_buffer_bytes {
            max_buffer = max_buffer.min(m);
        }
        max_buffer = max_buffer / 4 * 4;
        let args_align = (limits.min_storage_buffer_offset_alignment as u64).max(4);
        let args_ring = opts.args_ring.unwrap_or(ARGS_RING).max(ARGS_WINDOW);
        let args_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fastslow args ring"),
            size: args_ring + ARGS_WINDOW,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        tracing::info!(
            "wgpu adapter {} ({:?}, {:?}, driver {} {})",
            info.name,
            info.backend,
            info.device_type,
            info.driver,
            info.driver_info
        );
        tracing::info!(
            "wgpu storage {}: {}",
            storage.as_str(),
            match (storage, has_f16) {
                (Storage::F16, _) => "fp16 storage, fp32 accumulation (adapter has SHADER_F16)",
                (Storage::F32, true) => "f32 storage by request (the adapter has SHADER_F16)",
                (Storage::F32, false) => "f32 storage: the adapter lacks SHADER_F16",
            }
        );
        tracing::info!(
            "wgpu projection loads: {}; skinny steps: up to {skinny_steps} loads a row a lane in flight, {skinny_steps_few} on grids of fewer than {skinny_min_groups} workgroups (FASTSLOW_WGPU_SKINNY_STEPS, FASTSLOW_WGPU_SKINNY_STEPS_FEW); causal scores {}",
            match vector_load {
                Load::Packed8 => "16 bytes, 8 packed halves (the adapter has SHADER_F16_IN_F32)",
                _ if storage == Storage::F16 => {
                    "8 bytes, vec4<f16> (the adapter lacks SHADER_F16_IN_F32)"
                }
                _ => "16 bytes, vec4<f32>",
            },
            if causal_staged {
                "from staged keys"
            } else {
                "from the buffer"
            }
        );
        tracing::info!(
            "wgpu attention by row: the append's {}, the expert's {}; {} a workgroup of {row_threads} threads, up to {row_loads} loads a thread a block, the softmax's sum {}, scores by shuffles over {row_shuffle} lanes at most, the next block's keys {}, the expert's keys {} (FASTSLOW_WGPU_ROW_CAUSAL, FASTSLOW_WGPU_ROW_EXPERT, FASTSLOW_WGPU_ROW_PAIRS, FASTSLOW_WGPU_ROW_THREADS, FASTSLOW_WGPU_ROW_LOADS, FASTSLOW_WGPU_ROW_LATE_SUM, FASTSLOW_WGPU_ROW_SHUFFLE, FASTSLOW_WGPU_ROW_PIPELINE, FASTSLOW_WGPU_ROW_SPLIT_KEYS)",
            on_off(row_causal),
            on_off(row_expert),
            if row_pairs { "two rows" } else { "one row" },
            if row_late_sum {
                "once at the end"
            } else {
                "a block"
            },
            if row_pipeline {
                "with this block's values"
            } else {
                "after this block"
            },
            if row_split_keys > 0 {
                format!("in splits of about {row_split_keys} cache positions, merged")
            } else {
                "in one workgroup a row and head".to_string()
            }
        );
        tracing::info!(
            "wgpu reductions: {}; buffers split above {} bytes",
            match (reduce, has_subgroups) {
                (Reduce::Subgroup, _) =>
                    "subgroup operations (the adapter has SUBGROUP), one workgroup slot a subgroup",
                (Reduce::Workgroup, true) =>
                    "workgroup-memory trees by request (the adapter has SUBGROUP)",
                (Reduce::Workgroup, false) => "workgroup-memory trees: the adapter lacks SUBGROUP",
            },
            max_buffer
        );
        tracing::info!(
            "wgpu split attention: splits of about {split_keys} cache positions (FASTSLOW_WGPU_SPLIT_KEYS); skinny rows {skinny_min_lanes} to {skinny_lanes} lanes, at least {skinny_lane_words} load words a lane (FASTSLOW_WGPU_SKINNY_MIN_LANES, FASTSLOW_WGPU_SKINNY_LANES, FASTSLOW_WGPU_SKINNY_LANE_WORDS), up to {skinny_rows} a thread, {skinny_rows_short} in a 16-lane row (FASTSLOW_WGPU_SKINNY_ROWS, FASTSLOW_WGPU_SKINNY_ROWS_SHORT), {} (FASTSLOW_WGPU_SKINNY_SHUFFLE); {}; {}",
            if skinny_shuffle > 0 {
                format!("lanes summed by shuffles over {skinny_shuffle}")
            } else {
                "lanes summed in workgroup memory".to_string()
            },
            if shared_pass {
                "ops in one open compute pass"
            } else {
                "a compute pass an op (FASTSLOW_WGPU_SHARED_PASS=0)"
            },
            if submit_every > 0 && submit_grow {
                format!("submits after {submit_every}, then twice as many dispatches each (FASTSLOW_WGPU_SUBMIT_EVERY, FASTSLOW_WGPU_SUBMIT_GROW)")
            } else if submit_every > 0 {
                format!("a submit every {submit_every} dispatches (FASTSLOW_WGPU_SUBMIT_EVERY)")
            } else {
                "submits when needed".to_string()
            }
        );
        let mut gpu = Gpu {
            device,
            queue,
            info,
            storage,
            vector_load,
            causal_staged,
            skinny_steps,
            skinny_steps_few,
            append_split,
            row_causal,
            row_expert,
            row_pairs,
            row_loads,
            row_threads,
            row_late_sum,
            row_shuffle,
            row_pipeline,
            row_split_keys,
            shared_pass,
            split_keys,
            skinny_lanes,
            skinny_min_lanes,
            skinny_lane_words,
            skinny_rows,
            skinny_rows_short,
            skinny_shuffle,
            skinny_min_groups,
            submit_every,
            submit_grow,
            args_kept,
            shader_checks,
            robust_access,
            record_ahead,
            reduce,
            has_subgroups,
            max_buffer,
            limits,
            args_buf,
            args_ring,
            args_align,
            dummy: None,
            ids: Arc::new(AtomicU64::new(1)),
            dead: Arc::new(Mutex::new(Vec::new())),
            error,
            layouts: Arc::new(Mutex::new(HashMap::new())),
            modules: Arc::new(Mutex::new(HashMap::new())),
            pipes: Arc::new(Mutex::new(HashMap::new())),
            timestamps: None,
            profile: None,
            rec: Mutex::new(Recorder::default()),
        };
        gpu.dummy = Some(gpu.buffer(16, "dummy")?);
        if has_timestamps {
            gpu.timestamps = Some(gpu.timestamp_set(2)?);
        }
        if profile {
            gpu.profile = Some(gpu.timestamp_set(PROFILE_QUERIES)?);
        }
        tracing::info!(
            "wgpu timing: {}",
            if profile {
                "wall clock, device timestamps around each timed run and after each of its dispatches (FASTSLOW_WGPU_PROFILE)"
            } else if has_timestamps {
                "wall clock, and device timestamps around each timed run"
            } else {
                "wall clock only (the adapter lacks TIMESTAMP_QUERY_INSIDE_ENCODERS)"
            }
        );
        Ok(gpu)
    }

    /// A second handle on the same device and queue, sharing the compiled
    /// pipelines and the buffer identities, with its own recorder (pending
    /// encoder, argument ring, bind groups, readback buffer): the slow
    /// system's worker records and submits its passes there while the tick
    /// records on the first. Buffers of either handle are valid on both.
    /// Both submit to the device's one queue, which runs submissions in
    /// order: the host threads never wait on each other's recording, but a
    /// tick submitted behind a long rebuild waits for it on the device.
    /// Uncaptured device errors are reported to whichever handle looks first.
    pub fn fork(&self) -> Result<Gpu> {
        let args_buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("fastslow args ring (fork)"),
            size: self.args_ring + ARGS_WINDOW,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut gpu = Gpu {
            device: self.device.clone(),
            queue: self.queue.clone(),
            info: self.info.clone(),
            storage: self.storage,
            vector_load: self.vector_load,
            causal_staged: self.causal_staged,
            skinny_steps: self.skinny_steps,
            skinny_steps_few: self.skinny_steps_few,
            append_split: self.append_split,
            row_causal: self.row_causal,
            row_expert: self.row_expert,
            row_pairs: self.row_pairs,
            row_loads: self.row_loads,
            row_threads: self.row_threads,
            row_late_sum: self.row_late_sum,
            row_shuffle: self.row_shuffle,
            row_pipeline: self.row_pipeline,
            row_split_keys: self.row_split_keys,
            shared_pass: self.shared_pass,
            split_keys: self.split_keys,
            skinny_lanes: self.skinny_lanes,
            skinny_rows: self.skinny_rows,
            skinny_rows_short: self.skinny_rows_short,
            skinny_shuffle: self.skinny_shuffle,
            skinny_min_groups: self.skinny_min_groups,
            skinny_min_lanes: self.skinny_min_lanes,
            skinny_lane_words: self.skinny_lane_words,
            submit_every: self.submit_every,
            submit_grow: self.submit_grow,
            args_kept: self.args_kept,
            shader_checks: self.shader_checks,
            robust_access: self.robust_access,
            record_ahead: self.record_ahead,
            reduce: self.reduce,
            has_subgroups: self.has_subgroups,
            max_buffer: self.max_buffer,
            limits: self.limits.clone(),
            args_buf,
            args_ring: self.args_ring,
            args_align: self.args_align,
            dummy: None,
            ids: self.ids.clone(),
            dead: Arc::new(Mutex::new(Vec::new())),
            error: self.error.clone(),
            layouts: self.layouts.clone(),
            modules: self.modules.clone(),
            pipes: self.pipes.clone(),
            rec: Mutex::new(Recorder::default()),
            timestamps: None,
            profile: None,
        };
        gpu.dummy = Some(gpu.buffer(16, "dummy")?);
        if self.timestamps.is_some() {
            gpu.timestamps = Some(gpu.timestamp_set(2)?);
        }
        if self.profile.is_some() {
            gpu.profile = Some(gpu.timestamp_set(PROFILE_QUERIES)?);
        }
        Ok(gpu)
    }

    fn timestamp_set(&self, count: u32) -> Result<Timestamps> {
        let set = self.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("fastslow timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let resolved = self.buffer_for(
            count as u64 * 8,
            "fastslow timestamps resolved",
            wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
        )?;
        Ok(Timestamps {
            set,
            resolved,
            period_ns: self.queue.get_timestamp_period() as f64,
        })
    }

    /// Whether [`Gpu::timestamp_start`], [`Gpu::timestamp_end`] and
    /// [`Gpu::timestamp_ms`] measure device time on this adapter.
    pub fn has_timestamps(&self) -> bool {
        self.timestamps.is_some()
    }

    /// The pending encoder, made when there is none, with no pass open
    /// (an open one is ended: the caller records something else).
    fn pending<'r>(&self, rec: &'r mut Recorder) -> &'r mut wgpu::CommandEncoder {
        rec.pass = None;
        rec.encoder.get_or_insert_with(|| {
            self.device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor::default())
        })
    }

    /// Marks the start of timed work in the pending encoder (nothing where
    /// the adapter has no timestamps).
    pub fn timestamp_start(&self) {
        let Some(ts) = &self.timestamps else { return };
        let mut rec = self.rec.lock().unwrap();
        self.pending(&mut rec).write_timestamp(&ts.set, 0);
        if let Some(p) = &self.profile {
            self.pending(&mut rec).write_timestamp(&p.set, 0);
            rec.marks.clear();
            rec.unmarked = 0;
            rec.profiling = true;
        }
    }

    /// Marks the end of the timed work (recorded, not submitted: the work
    /// and the mark go with the next submit).
    pub fn timestamp_end(&self) {
        let Some(ts) = &self.timestamps else { return };
        let mut rec = self.rec.lock().unwrap();
        let enc = self.pending(&mut rec);
        enc.write_timestamp(&ts.set, 1);
        enc.resolve_query_set(&ts.set, 0..2, &ts.resolved.buf, 0);
        if let Some(p) = &self.profile {
            if rec.profiling {
                let n = rec.marks.len() as u32 + 1;
                self.pending(&mut rec)
                    .resolve_query_set(&p.set, 0..n, &p.resolved.buf, 0);
                rec.resolved_marks = std::mem::take(&mut rec.marks);
                rec.profiling = false;
            }
        }
    }

    /// The device time between [`Gpu::timestamp_start`] and
    /// [`Gpu::timestamp_end`] in milliseconds, submitting and waiting for
    /// what is pending (`None` without timestamps, or when the pair is not
    /// ordered, as after a device reset).
    pub fn timestamp_ms(&self) -> Result<Option<f64>> {
        let Some(ts) = &self.timestamps else {
            return Ok(None);
        };
        let raw = self
            .read_buffers(&[(&ts.resolved, ts.resolved.size)])?
            .remove(0);
        let t0 = u64::from_le_bytes(raw[0..8].try_into().unwrap());
        let t1 = u64::from_le_bytes(raw[8..16].try_into().unwrap());
        self.profile_add()?;
        Ok((t1 > t0).then(|| (t1 - t0) as f64 * ts.period_ns * 1e-6))
    }

    /// Adds the last resolved profiled run to the totals: each dispatch
    /// gets the time from the timestamp before it to its own (the barrier
    /// and launch before it, and its run).
    fn profile_add(&self) -> Result<()> {
        let Some(p) = &self.profile else {
            return Ok(());
        };
        let marks = std::mem::take(&mut self.rec.lock().unwrap().resolved_marks);
        if marks.is_empty() {
            return Ok(());
        }
        let bytes = (marks.len() as u64 + 1) * 8;
        let raw = self.read_buffers(&[(&p.resolved, bytes)])?.remove(0);
        let stamps: Vec<u64> = raw
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let mut rec = self.rec.lock().unwrap();
        let untimed = rec.unmarked;
        let totals = &mut rec.profile;
        totals.runs += 1;
        totals.untimed += untimed;
        for (label, w) in marks.into_iter().zip(stamps.windows(2)) {
            let ns = w[1].saturating_sub(w[0]) as f64 * p.period_ns;
            match totals.rows.iter_mut().find(|r| r.0 == label) {
                Some(r) => {
                    r.1 += ns;
                    r.2 += 1;
                }
                None => totals.rows.push((label, ns, 1)),
            }
        }
        Ok(())
    }

    /// The profile summed since the last call (`None` unless profiling,
    /// [`GpuOptions::profile`]), and a fresh start.
    pub fn profile_take(&self) -> Option<ProfileTotals> {
        self.profile.as_ref()?;
        Some(std::mem::take(&mut self.rec.lock().unwrap().profile))
    }

    /// A small buffer bound in place of an absent optional input.
    pub fn dummy(&self) -> &Buf {
        self.dummy.as_ref().expect("created in new")
    }

    /// "llvmpipe (LLVM 15.0.6, 256 bits) Vulkan f16".
    pub fn name(&self) -> String {
        format!(
            "{} {:?} {}",
            self.info.name,
            self.info.backend,
            self.storage.as_str()
        )
    }

    fn take_error(&self) -> Result<()> {
        let mut e = self.error.lock().unwrap_or_else(|p| p.into_inner());
        match e.take() {
            Some(msg) => Err(WgpuError::Device(msg)),
            None => Ok(()),
        }
    }

    pub fn stats(&self) -> GpuStats {
        let rec = self.rec.lock().unwrap();
        GpuStats {
            dispatches: rec.dispatches,
            submits: rec.submits,
            record_ms: rec.record_ns as f64 * 1e-6,
            submit_ms: rec.submit_ns as f64 * 1e-6,
            finish_ms: rec.finish_ns as f64 * 1e-6,
            pipelines: self.pipes.lock().unwrap().len(),
            bind_groups: rec.bind_groups.len(),
            args_written: rec.args_written,
        }
    }

    // ----- buffers -----

    /// A new buffer of at least `bytes` (rounded up to 4, at least 4).
    pub fn buffer(&self, bytes: u64, label: &str) -> Result<Buf> {
        self.buffer_for(
            bytes,
            label,
            wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
        )
    }

    /// [`Gpu::buffer`] with other usages.
    fn buffer_for(&self, bytes: u64, label: &str, usage: wgpu::BufferUsages) -> Result<Buf> {
        let size = align_up(bytes.max(4), 4);
        if size > self.max_buffer {
            return Err(WgpuError::Shape(format!(
                "{label}: {size} bytes exceed the largest buffer of {} ({} bytes)",
                self.info.name, self.max_buffer
            )));
        }
        let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        });
        Ok(Buf {
            id: self.ids.fetch_add(1, Ordering::Relaxed),
            buf,
            size,
            dead: self.dead.clone(),
        })
    }

    /// Fills a buffer with 0xFF bytes: NaN in f16 and f32.
    pub fn poison(&self, b: &Buf) -> Result<()> {
        const STEP: u64 = 16 << 20;
        let ones = vec![0xFFu8; b.size.min(STEP) as usize];
        let mut off = 0;
        while off < b.size {
            let n = (b.size - off).min(STEP);
            self.write_raw(b, off, &ones[..n as usize])?;
            off += n;
        }
        Ok(())
    }

    /// Writes `data` at byte `offset` (both multiples of 4). Work recorded
    /// before the write is submitted first, so it sees the old contents.
    pub fn write_raw(&self, b: &Buf, offset: u64, data: &[u8]) -> Result<()> {
        if !offset.is_multiple_of(4)
            || !(data.len() as u64).is_multiple_of(4)
            || offset + data.len() as u64 > b.size
        {
            return Err(WgpuError::Shape(format!(
                "write of {} bytes at {offset} into a buffer of {}",
                data.len(),
                b.size
            )));
        }
        let mut rec = self.rec.lock().unwrap();
        if rec.encoder.is_some() {
            self.submit(&mut rec);
        }
        self.queue.write_buffer(&b.buf, offset, data);
        Ok(())
    }

    /// Host values in the storage type, as bytes.
    pub fn encode_f32(&self, v: &[f32]) -> Vec<u8> {
        match self.storage {
            Storage::F32 => bytemuck::cast_slice(v).to_vec(),
            Storage::F16 => {
                // The slice conversion (F16C where the CPU has it): a tick's
                // frame in 6 us where value by value took 38.
                let mut h = vec![f16::ZERO; v.len()];
                h.convert_from_f32_slice(v);
                bytemuck::cast_slice(&h).to_vec()
            }
        }
    }

    pub fn decode(&self, bytes: &[u8], n: usize) -> Vec<f32> {
        match self.storage {
            Storage::F32 => bytes[..4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Storage::F16 => bytes[..2 * n]
                .chunks_exact(2)
                .map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
                .collect(),
        }
    }

    /// Rows per chunk of a tensor `cols` wide.
    fn rows_per_chunk(&self, cols: usize) -> Result<usize> {
        let row = (cols.max(1) * self.storage.bytes()) as u64;
        let n = self.max_buffer / row;
        if n == 0 {
            return Err(WgpuError::Shape(format!(
                "one row of {cols} values is larger than the largest buffer ({} bytes)",
                self.max_buffer
            )));
        }
        Ok(n as usize)
    }

    /// A `[rows, cols]` tensor, poisoned (NaN) when `poison`.
    pub fn tensor(&self, rows: usize, cols: usize, poison: bool) -> Result<DevTensor> {
        let per = self.rows_per_chunk(cols)?;
        let mut chunks = Vec::new();
        let mut row0 = 0;
        loop {
            let n = per.min(rows - row0);
            let buf = self.buffer((n * cols * self.storage.bytes()) as u64, "tensor")?;
            if poison {
                self.poison(&buf)?;
            }
            chunks.push(Chunk { row0, rows: n, buf });
            row0 += n;
            if row0 >= rows {
                break;
            }
        }
        Ok(DevTensor { rows, cols, chunks })
    }

    /// A tensor whose storage-encoded bytes `fill(at, piece)` writes, a
    /// piece of at most [`UPLOAD_PIECE`] bytes at a time into one reused host
    /// buffer, each piece queued as it is filled. The queued writes are
    /// flushed to the device (an empty submit, then a wait) every
    /// [`UPLOAD_FLUSH`] bytes, so that wgpu's staging memory stays bounded
    /// instead of holding a whole checkpoint until the first submit.
    pub fn tensor_filled(
        &self,
        rows: usize,
        cols: usize,
        fill: &mut Fill<'_>,
    ) -> Result<DevTensor> {
        let t = self.tensor(rows, cols, false)?;
        {
            // Work recorded before sees the buffers' old contents.
            let mut rec = self.rec.lock().unwrap();
            if rec.encoder.is_some() {
                self.submit(&mut rec);
            }
        }
        let e = self.storage.bytes();
        let mut piece = Vec::new();
        let mut queued = 0;
        for c in &t.chunks {
            let (begin, len) = (c.row0 * cols * e, c.rows * cols * e);
            let mut done = 0;
            while done < len {
                let n = (len - done).min(UPLOAD_PIECE);
                piece.resize(n, 0);
                fill(begin + done, &mut piece).map_err(WgpuError::Shape)?;
                // Only a chunk's last piece can end off a 4-byte boundary.
                piece.resize(align_up(n as u64, 4) as usize, 0);
                self.queue.write_buffer(&c.buf.buf, done as u64, &piece);
                done += n;
                queued += piece.len();
                if queued >= UPLOAD_FLUSH {
                    self.flush_writes()?;
                    queued = 0;
                }
            }
        }
        self.flush_writes()?;
        Ok(t)
    }

    /// Starts the queued buffer writes and waits for them (their staging
    /// memory is released then).
    fn flush_writes(&self) -> Result<()> {
        self.queue.submit([]);
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| WgpuError::Device(format!("poll: {e}")))?;
        self.take_error()
    }

    /// Writes host rows `row..row + data.len() / cols` of `t`.
    pub fn write_rows(&self, t: &DevTensor, row: usize, data: &[f32]) -> Result<()> {
        let cols = t.cols.max(1);
        if !data.len().is_multiple_of(cols) || row * t.cols + data.len() > t.rows * t.cols {
            return Err(WgpuError::Shape(format!(
                "write of {} values at row {row} of [{}, {}]",
                data.len(),
                t.rows,
                t.cols
            )));
        }
        let n = data.len() / cols;
        let e = self.storage.bytes();
        for c in &t.chunks {
            let lo = row.max(c.row0);
            let hi = (row + n).min(c.row0 + c.rows);
            if lo >= hi {
                continue;
            }
            let vals = &data[(lo - row) * t.cols..(hi - row) * t.cols];
            let off = ((lo - c.row0) * t.cols * e) as u64;
            let bytes = self.encode_f32(vals);
            if off.is_multiple_of(4) && (bytes.len().is_multiple_of(4) || hi == c.row0 + c.rows) {
                let mut b = bytes;
                b.resize(align_up(b.len() as u64, 4) as usize, 0);
                self.write_raw(&c.buf, off, &b)?;
            } else {
                // f16 rows of odd width at an odd row: read, patch, write the chunk.
                let mut whole = self.read_buffers(&[(&c.buf, c.buf.size)])?.remove(0);
                whole[off as usize..off as usize + bytes.len()].copy_from_slice(&bytes);
                self.write_raw(&c.buf, 0, &whole)?;
            }
        }
        Ok(())
    }

    /// Reads a whole tensor as f32.
    pub fn read_tensor(&self, t: &DevTensor) -> Result<Vec<f32>> {
        let e = self.storage.bytes();
        let parts: Vec<(&Buf, u64)> = t
            .chunks
            .iter()
            .map(|c| (&c.buf, (c.rows * t.cols * e) as u64))
            .collect();
        let raw = self.read_buffers(&parts)?;
        let mut out = Vec::with_capacity(t.rows * t.cols);
        for (c, bytes) in t.chunks.iter().zip(raw) {
            out.extend(self.decode(&bytes, c.rows * t.cols));
        }
        Ok(out)
    }

    /// Submits the pending work with copies of the first `bytes` of each
    /// buffer, waits, and returns those bytes.
    pub fn read_buffers(&self, parts: &[(&Buf, u64)]) -> Result<Vec<Vec<u8>>> {
        let mut rec = self.rec.lock().unwrap();
        let sizes: Vec<u64> = parts.iter().map(|(_, n)| align_up(*n, 4)).collect();
        let total: u64 = sizes.iter().sum::<u64>().max(4);
        if rec.readback.as_ref().is_none_or(|b| b.size() < total) {
            rec.readback = Some(self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("fastslow readback"),
                size: align_up(total, 1 << 16),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let staging = rec.readback.clone().unwrap();
        let enc = self.pending(&mut rec);
        let mut off = 0;
        for ((b, _), n) in parts.iter().zip(&sizes) {
            if *n > 0 {
                enc.copy_buffer_to_buffer(&b.buf, 0, &staging, off, *n);
            }
            off += n;
        }
        self.submit(&mut rec);
        // The host waits for the device below: the next work starts an idle one.
        rec.submit_after = 0;
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, 0..total, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| WgpuError::Device(format!("poll: {e}")))?;
        let mapped = rx
            .recv()
            .map_err(|_| WgpuError::Device("readback never completed".into()))?;
        self.take_error()?;
        mapped.map_err(|e| WgpuError::Device(format!("readback map: {e}")))?;
        let mut out = Vec::with_capacity(parts.len());
        {
            let view = staging
                .get_mapped_range(0..total)
                .map_err(|e| WgpuError::Device(format!("readback view: {e}")))?;
            let mut off = 0usize;
            for n in &sizes {
                out.push(view[off..off + *n as usize].to_vec());
                off += *n as usize;
            }
        }
        staging.unmap();
        Ok(out)
    }

    /// Submits the pending work and waits for it.
    pub fn synchronize(&self) -> Result<()> {
        {
            let mut rec = self.rec.lock().unwrap();
            self.submit(&mut rec);
            rec.submit_after = 0;
        }
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| WgpuError::Device(format!("poll: {e}")))?;
        self.take_error()
    }

    /// Records the work `issue` enqueues into a command buffer of its own,
    /// finished but not submitted, for [`Gpu::submit_recorded`] to submit
    /// later in one piece: the host's recording and wgpu's encoding (about
    /// 5 us a dispatch) then happen here, off the path of the work's
    /// latency. What was pending before is submitted first. `None` where
    /// it cannot record ahead, with [`GpuOptions::args_kept`] (its blocks
    /// live in the ring across submits) or while profiling (`issue` is not
    /// called), and where `issue` submitted on the way (a host transfer, a
    /// full argument ring: its work then runs as usual).
    pub fn record_ahead(&self, issue: impl FnOnce() -> Result<()>) -> Result<Option<Recorded>> {
        if self.args_kept || self.profile.is_some() {
            return Ok(None);
        }
        {
            let mut rec = self.rec.lock().unwrap();
            self.submit(&mut rec);
            rec.ahead = true;
            rec.ahead_broken = false;
        }
        let issued = issue();
        let mut rec = self.rec.lock().unwrap();
        rec.ahead = false;
        if let Err(e) = issued {
            // Drop what was recorded: nothing of it was submitted whole.
            rec.pass = None;
            rec.encoder = None;
            rec.args.clear();
            rec.unsubmitted = 0;
            return Err(e);
        }
        if rec.ahead_broken {
            return Ok(None);
        }
        rec.pass = None;
        rec.unsubmitted = 0;
        let args = std::mem::take(&mut rec.args);
        let Some(encoder) = rec.encoder.take() else {
            return Ok(None);
        };
        let finishing = std::time::Instant::now();
        let commands = encoder.finish();
        let spent = finishing.elapsed().as_nanos() as u64;
        rec.submit_ns += spent;
        rec.finish_ns += spent;
        Ok(Some(Recorded { commands, args }))
    }

    /// Submits work recorded by [`Gpu::record_ahead`], after what is
    /// pending (and the buffer writes queued before it: they land first).
    pub fn submit_recorded(&self, recorded: Recorded) {
        let mut rec = self.rec.lock().unwrap();
        self.submit(&mut rec);
        let started = std::time::Instant::now();
        if !recorded.args.is_empty() {
            // The blocks sit at the offsets they were recorded at, from 0:
            // the ring's writes are ordered after the work submitted before.
            self.queue.write_buffer(&self.args_buf, 0, &recorded.args);
            rec.args_written += recorded.args.len() as u64;
        }
        self.queue.submit([recorded.commands]);
        rec.submits += 1;
        rec.submit_ns += started.elapsed().as_nanos() as u64;
    }

    /// Submits what `rec` holds: the argument blocks first, then the encoder.
    fn submit(&self, rec: &mut Recorder) {
        let started = std::time::Instant::now();
        if rec.ahead {
            rec.ahead_broken = true;
        }
        if self.args_kept {
            // Only the blocks added since the last submit.
            if rec.args.len() > rec.kept_written {
                let from = rec.kept_written;
                self.queue
                    .write_buffer(&self.args_buf, from as u64, &rec.args[from..]);
                rec.args_written += (rec.args.len() - from) as u64;
                rec.kept_written = rec.args.len();
            }
        } else if !rec.args.is_empty() {
            self.queue.write_buffer(&self.args_buf, 0, &rec.args);
            rec.args_written += rec.args.len() as u64;
            rec.args.clear();
        }
        rec.pass = None;
        if let Some(enc) = rec.encoder.take() {
            let finishing = std::time::Instant::now();
            let commands = enc.finish();
            rec.finish_ns += finishing.elapsed().as_nanos() as u64;
            self.queue.submit([commands]);
            rec.submits += 1;
        }
        rec.unsubmitted = 0;
        let dead: Vec<u64> = std::mem::take(&mut *self.dead.lock().unwrap());
        if !dead.is_empty() {
            rec.bind_groups
                .retain(|k, _| !k[1..].iter().any(|id| dead.contains(id)));
        }
        rec.submit_ns += started.elapsed().as_nanos() as u64;
    }

    // ----- pipelines and dispatch -----

    fn layout(&self, k: Kernel) -> (wgpu::BindGroupLayout, wgpu::PipelineLayout) {
        let mut layouts = self.layouts.lock().unwrap();
        layouts
            .entry(k)
            .or_insert_with(|| {
                let mut entries = vec![wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: true },
                        has_dynamic_offset: true,
                        min_binding_size: None,
                    },
                    count: None,
                }];
                for &(binding, read_only) in k.bindings() {
                    entries.push(wgpu::BindGroupLayoutEntry {
                        binding,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: wgpu::BindingType::Buffer {
                            ty: wgpu::BufferBindingType::Storage { read_only },
                            has_dynamic_offset: false,
                            min_binding_size: None,
                        },
                        count: None,
                    });
                }
                let bgl = self
                    .device
                    .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                        label: Some(k.entry()),
                        entries: &entries,
                    });
                let pl = self
                    .device
                    .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                        label: Some(k.entry()),
                        bind_group_layouts: &[Some(&bgl)],
                        immediate_size: 0,
                    });
                (bgl, pl)
            })
            .clone()
    }

    /// The most weight rows a skinny thread takes in a row of `lanes` lanes
    /// ([`GpuOptions::skinny_rows`], [`GpuOptions::skinny_rows_short`]).
    pub fn rows_a_thread(&self, lanes: usize) -> usize {
        if lanes <= 16 {
            self.skinny_rows_short
        } else {
            self.skinny_rows
        }
    }

    /// Weight loads a row a skinny lane issues at once for `per_thread`
    /// rows (`swiglu`: gate and up rows each) in a grid of `workgroups`:
    /// [`GpuOptions::skinny_steps`] ([`GpuOptions::skinny_steps_few`] under
    /// [`GpuOptions::skinny_min_groups`] workgroups), halved until a thread
    /// holds at most 16 loads.
    pub fn steps_a_row(&self, per_thread: usize, swiglu: bool, workgroups: usize) -> usize {
        let rows = per_thread * if swiglu { 2 } else { 1 };
        let mut steps = if workgroups < self.skinny_min_groups {
            self.skinny_steps_few
        } else {
            self.skinny_steps
        };
        while steps > 1 && steps * rows > 16 {
            steps /= 2;
        }
        steps
    }

    /// The projections' vector load: 8 packed halves (16 bytes) in f16
    /// storage where the adapter has `SHADER_F16_IN_F32`, else `vec4<S>`.
    pub fn vector_load(&self) -> Load {
        self.vector_load
    }

    fn pipe(&self, k: Kernel, vec4: bool, consts: [u32; MAX_CONSTS]) -> Result<Arc<Pipe>> {
        let names = k.overrides();
        let consts = std::array::from_fn(|i| if i < names.len() { consts[i] } else { 0 });
        let key = (k, vec4, consts);
        if let Some(p) = self.pipes.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let src = k.source();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = {
            let mut modules = self.modules.lock().unwrap();
            modules
                .entry((src.name, vec4 && src.vector))
                .or_insert_with(|| {
                    let load = if vec4 { self.vector_load } else { Load::Scalar };
                    let text = compose(src, self.storage, load, self.reduce);
                    let desc = wgpu::ShaderModuleDescriptor {
                        label: Some(src.name),
                        source: wgpu::ShaderSource::Wgsl(text.into()),
                    };
                    if self.shader_checks {
                        self.device.create_shader_module(desc)
                    } else {
                        // SAFETY: GpuOptions::shader_checks says why these
                        // shaders need none of wgpu's runtime checks.
                        unsafe {
                            self.device.create_shader_module_trusted(
                                desc,
                                wgpu::ShaderRuntimeChecks::unchecked(),
                            )
                        }
                    }
                })
                .clone()
        };
        let (_, layout) = self.layout(k);
        let constants: Vec<(&str, f64)> = names
            .iter()
            .zip(consts)
            .map(|(n, v)| (*n, v as f64))
            .collect();
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(k.entry()),
                layout: Some(&layout),
                module: &module,
                entry_point: Some(k.entry()),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(WgpuError::Device(format!(
                "building {} from {}: {e}",
                k.entry(),
                src.name
            )));
        }
        let p = Arc::new(Pipe { pipeline });
        self.pipes.lock().unwrap().insert(key, p.clone());
        Ok(p)
    }

    /// A grid of `n` workgroups, 2-D when `n` exceeds the per-dimension
    /// limit (the kernels linearise `wid.x + wid.y * nwg.x` and bound it).
    pub fn grid(&self, n: u64) -> [u32; 3] {
        let max = self.limits.max_compute_workgroups_per_dimension.max(1) as u64;
        if n <= max {
            [n.max(1) as u32, 1, 1]
        } else {
            [max as u32, n.div_ceil(max) as u32, 1]
        }
    }

    /// Records `ds` into the pending encoder's open compute pass (a pass of
    /// their own without [`GpuOptions::shared_pass`]).
    pub fn run(&self, ds: &[Dispatch<'_>]) -> Result<()> {
        let started = std::time::Instant::now();
        let pipes: Vec<Arc<Pipe>> = ds
            .iter()
            .map(|d| self.pipe(d.kernel, d.vec4, d.consts))
            .collect::<Result<_>>()?;
        let layouts: Vec<wgpu::BindGroupLayout> =
            ds.iter().map(|d| self.layout(d.kernel).0).collect();
        for d in ds {
            if d.bufs.len() != d.kernel.bindings().len() || 4 * d.args.len() as u64 > ARGS_WINDOW {
                return Err(WgpuError::Shape(format!(
                    "{}: {} buffers, {} argument words",
                    d.kernel.entry(),
                    d.bufs.len(),
                    d.args.len()
                )));
            }
        }
        let need: u64 = ds
            .iter()
            .map(|d| align_up(4 * d.args.len() as u64, self.args_align))
            .sum();
        if need > self.args_ring {
            return Err(WgpuError::Shape(format!(
                "{} dispatches need {need} bytes of arguments, over the ring's {}",
                ds.len(),
                self.args_ring
            )));
        }
        let mut rec = self.rec.lock().unwrap();
        if rec.args.len() as u64 + need > self.args_ring {
            self.submit(&mut rec);
            if self.args_kept {
                // The kept blocks fill the buffer: once the device is done
                // with every block, start it over.
                self.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| WgpuError::Device(format!("poll: {e}")))?;
                rec.args.clear();
                rec.kept.clear();
                rec.kept_written = 0;
            }
        }
        let mut recorded = Vec::with_capacity(ds.len());
        for (i, d) in ds.iter().enumerate() {
            let block: &[u8] = bytemuck::cast_slice(&d.args);
            let kept = if self.args_kept {
                rec.kept.get(block).copied()
            } else {
                None
            };
            let offset = match kept {
                Some(at) => at,
                None => {
                    let at = rec.args.len() as u32;
                    rec.args.extend_from_slice(block);
                    let padded = align_up(rec.args.len() as u64, self.args_align) as usize;
                    rec.args.resize(padded, 0);
                    if self.args_kept {
                        rec.kept.insert(block.to_vec(), at);
                    }
                    at
                }
            };
            let mut key = Vec::with_capacity(1 + d.bufs.len());
            key.push(d.kernel as u64);
            key.extend(d.bufs.iter().map(|b| b.id));
            let bg = match rec.bind_groups.get(&key) {
                Some(bg) => bg.clone(),
                None => {
                    let mut entries = vec![wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &self.args_buf,
                            offset: 0,
                            size: wgpu::BufferSize::new(ARGS_WINDOW),
                        }),
                    }];
                    for (&(binding, _), b) in d.kernel.bindings().iter().zip(&d.bufs) {
                        entries.push(wgpu::BindGroupEntry {
                            binding,
                            resource: b.buf.as_entire_binding(),
                        });
                    }
                    let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some(d.kernel.entry()),
                        layout: &layouts[i],
                        entries: &entries,
                    });
                    rec.bind_groups.insert(key, bg.clone());
                    bg
                }
            };
            recorded.push((offset, bg));
        }
        if rec.pass.is_none() {
            // Profiling: a timestamp at the head of each new encoder of the
            // run, so that the time the device waits for the host's next
            // submit (and the buffer writes queued before it) is a row of
            // its own, not part of the first dispatch after it.
            if let (Some(prof), true, true) = (&self.profile, rec.profiling, rec.encoder.is_none())
            {
                let query = rec.marks.len() as u32 + 1;
                if query < PROFILE_QUERIES {
                    self.pending(&mut rec).write_timestamp(&prof.set, query);
                    rec.marks.push(NEW_SUBMIT_MARK.to_string());
                } else {
                    rec.unmarked += 1;
                }
            }
            let pass = self
                .pending(&mut rec)
                .begin_compute_pass(&wgpu::ComputePassDescriptor::default())
                .forget_lifetime();
            rec.pass = Some(pass);
        }
        let rec = &mut *rec;
        let pass = rec.pass.as_mut().expect("a pass was opened above");
        for ((d, p), (offset, bg)) in ds.iter().zip(&pipes).zip(&recorded) {
            pass.set_pipeline(&p.pipeline);
            pass.set_bind_group(0, bg, &[*offset]);
            pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
            if let (Some(prof), true) = (&self.profile, rec.profiling) {
                let query = rec.marks.len() as u32 + 1;
                if query < PROFILE_QUERIES {
                    pass.write_timestamp(&prof.set, query);
                    // The grid and the bound bytes tell apart the ops of
                    // one kernel (o_proj and down share a grid).
                    let [x, y, z] = d.groups;
                    let bound: u64 = d.bufs.iter().map(|b| b.size).sum();
                    rec.marks.push(format!(
                        "{} {x}x{y}x{z} {:.2} MB",
                        d.kernel.entry(),
                        bound as f64 * 1e-6
                    ));
                } else {
                    rec.unmarked += 1;
                }
            }
        }
        if !self.shared_pass {
            rec.pass = None;
        }
        rec.dispatches += ds.len() as u64;
        rec.unsubmitted += ds.len();
        rec.record_ns += started.elapsed().as_nanos() as u64;
        if self.submit_every > 0 && !rec.ahead {
            let after = rec.submit_after.max(self.submit_every);
            if rec.unsubmitted >= after {
                self.submit(rec);
                if self.submit_grow {
                    rec.submit_after = 2 * after;
                }
            }
        }
        Ok(())
    }
}

fn on_off(on: bool) -> &'static str {
    if on {
        "on"
    } else {
        "off"
    }
}
