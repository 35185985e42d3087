//! `expert_stack.cu`: the action expert's whole layer stack in one
//! persistent, cooperative launch (one block a SM streaming its share of
//! every weight through a ring of shared memory, grid barriers between the
//! phases of a layer). Design and times: `docs/kernels/expert_stack.md`.

use super::attention::AttnGeom;
use crate::{CudaError, DevBuf, Gpu, Result};
use cudarc::driver::{sys, LaunchConfig};

/// Threads of a block (the `.cu`'s `ES_THREADS`), and with the producer
/// warp (`ES_BLOCK_THREADS` of `expert_stack_ws_f16`).
const THREADS: u32 = 256;
const THREADS_WITH_PRODUCER: u32 = THREADS + 32;
/// One ring slot: a 64-key tile of head_dim 128 with its padding (`ES_SLOT_BYTES`).
const SLOT_BYTES: usize = 64 * (128 + 8) * 2;
/// Shared memory besides the ring: the work area, the chunk list and slack
/// (`ES_FIXED_BYTES`).
const FIXED_BYTES: usize = WORK_BYTES + 4 * MAX_LIST + 64;
const WORK_BYTES: usize = {
    let stash = 4 * 16 * (128 + 4) * 4 + 2 * 4 * 16 * 4;
    let linear = 16 * (512 + 8) * 2 + 8 * 8 * 20 * 4;
    if stash > linear {
        stash
    } else {
        linear
    }
};
/// Chunks a block takes in one layer, at most (`ES_MAX_LIST`).
const MAX_LIST: usize = 256;
/// Ring slots the kernel uses at most, and needs at least.
const MAX_SLOTS: usize = 14;
const MIN_SLOTS: usize = 3;
/// The kernel's static shared memory (its `Plan`), beside the dynamic, and
/// with the producer warp's mbarriers (two of 8 bytes a slot).
const STATIC_BYTES: usize = 64;
const STATIC_BYTES_WITH_PRODUCER: usize = STATIC_BYTES + 2 * 8 * MAX_SLOTS;
/// Widest expert the kernel takes (`ES_MAX_WIDTH`), and most tokens.
const MAX_WIDTH: usize = 512;
const MAX_TOKENS: usize = 16;
/// K columns of one output-projection chunk (`ES_KCHUNK`).
const KCHUNK: usize = 1024;
/// Cache rows and kv heads a cache tile's chunk entry can name
/// (`ES_KV_MAX_ROWS`, `ES_KV_MAX_HEADS`).
const KV_MAX_ROWS: usize = 32768;
const KV_MAX_HEADS: usize = 128;

/// The shapes of an expert layer stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StackGeom {
    pub layers: usize,
    /// Query rows (the expert's tokens).
    pub tokens: usize,
    pub width: usize,
    pub d_ff: usize,
    pub attn: AttnGeom,
    pub eps_bits: u32,
}

impl StackGeom {
    /// Why the fused kernel cannot run these shapes (then the caller runs the
    /// layers op by op), or `None`.
    pub fn unsupported(&self) -> Option<String> {
        let a = self.attn;
        let why = if self.layers == 0 || self.tokens == 0 || self.tokens > MAX_TOKENS {
            format!(
                "{} tokens, {} layers (1..={MAX_TOKENS} tokens)",
                self.tokens, self.layers
            )
        } else if !self.width.is_multiple_of(32) || self.width > MAX_WIDTH {
            format!(
                "width {} (a multiple of 32, at most {MAX_WIDTH})",
                self.width
            )
        } else if self.d_ff == 0 || !self.d_ff.is_multiple_of(32) {
            format!("d_ff {} (a multiple of 32)", self.d_ff)
        } else if !matches!(a.head_dim, 32 | 64 | 128)
            || a.kv_heads == 0
            || !a.heads.is_multiple_of(a.kv_heads)
            || !(a.heads * a.head_dim).is_multiple_of(32)
            || !a.qkv_width().is_multiple_of(16)
        {
            format!("attention {a:?} (head_dim 32, 64 or 128; heads a multiple of kv_heads)")
        } else {
            return None;
        };
        Some(format!("expert_stack: {why}"))
    }
}

/// Variants of the kernel, for A/B runs on a card.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StackOptions {
    /// The grid barrier counts arrivals in one 64-bit word that only grows
    /// (one atomic a block) instead of a count reset by the last arrival
    /// and a generation word (`FASTSLOW_STACK_BARRIER=count`).
    pub counting_barrier: bool,
    /// One attention item a head (no cache splits, so no partials and no
    /// merge): the head's block streams its whole cache, and those blocks
    /// take no QKV units so that their ring holds the cache when the phase
    /// starts (`FASTSLOW_STACK_SPLITS=1`). Otherwise `SMs / heads` splits.
    pub whole_heads: bool,
    /// A ninth warp streams the ring alone and signals each slot with an
    /// mbarrier (`expert_stack_ws_f16`); the 8 consumer warps issue no copy
    /// (`FASTSLOW_STACK_PRODUCER=1`). Otherwise every thread copies its share
    /// of a chunk as it takes the chunk `slots - 2` before.
    pub producer_warp: bool,
}

impl StackOptions {
    fn kernel(&self) -> (&'static str, u32, usize) {
        if self.producer_warp {
            (
                "expert_stack_ws_f16",
                THREADS_WITH_PRODUCER,
                STATIC_BYTES_WITH_PRODUCER,
            )
        } else {
            ("expert_stack_f16", THREADS, STATIC_BYTES)
        }
    }
}

/// One layer's weights, as device addresses: attention norm, `[q; k; v]`,
/// output projection, FFN norm, `[gate; up]`, down projection.
pub type LayerPtrs = [u64; 6];

/// The launch's arguments, laid out as the kernel's `StackArgs`.
#[repr(C)]
#[derive(Clone, Copy)]
struct StackArgs {
    layers: u64,
    x: u64,
    qkv: u64,
    attn: u64,
    ffn: u64,
    k_cache: u64,
    v_cache: u64,
    visible: u64,
    part_o: u64,
    part_ml: u64,
    done: u64,
    barrier: u64,
    trace: u64,
    n_layers: i32,
    n_q: i32,
    width: i32,
    d_ff: i32,
    heads: i32,
    kv_heads: i32,
    head_dim: i32,
    capacity: i32,
    splits: i32,
    flags: i32,
    eps: f32,
}

/// `StackArgs::flags`: the counting grid barrier (`ES_COUNTING_BARRIER`).
const COUNTING_BARRIER: i32 = 1;

/// The prepared launch for one stack and cache capacity: the device table
/// of the layers' weights, the attention's partials, the counters and the
/// grid barrier (zero between launches), and the launch shape. Launches of
/// one `ExpertStack` must not overlap (they share the barrier): the expert
/// runs on one stream.
pub struct ExpertStack {
    pub geom: StackGeom,
    pub capacity: usize,
    /// Cache splits a head (`S`).
    pub splits: usize,
    /// Ring slots and the dynamic shared memory they take.
    pub slots: usize,
    pub smem_bytes: usize,
    /// Blocks of the launch: one a SM.
    pub blocks: usize,
    pub options: StackOptions,
    /// Where set ([`ExpertStack::enable_trace`]), every launch stamps each
    /// block's phases into it.
    trace: Option<DevBuf>,
    table: DevBuf,
    part_o: DevBuf,
    part_ml: DevBuf,
    done: DevBuf,
    barrier: DevBuf,
}

fn as_i32(v: usize, what: &str) -> Result<i32> {
    i32::try_from(v).map_err(|_| CudaError::Shape(format!("expert_stack: {what} {v} too large")))
}

/// The most chunks a block takes from the ring in each phase of a layer
/// (norm + QKV, attention, o-proj, norm + gate/up, down) with `keys` cache
/// positions visible, over `blocks` blocks and `splits` cache splits a
/// head: the kernel's `build_list` and `qkv_range` (where the attention
/// items take at most half the blocks, the blocks without one take the QKV
/// units).
pub fn chunks_a_layer(geom: &StackGeom, blocks: usize, splits: usize, keys: usize) -> [usize; 5] {
    let a = geom.attn;
    let per_block = |units: usize| units.div_ceil(blocks);
    let items = a.heads * splits;
    let qkv_blocks = if items * 2 > blocks {
        blocks
    } else {
        blocks - items
    };
    [
        (a.qkv_width() / 16).div_ceil(qkv_blocks),
        per_block(a.heads * splits) * 2 * keys.div_ceil(splits).div_ceil(64),
        per_block(geom.width / 8) * (a.heads * a.head_dim).div_ceil(KCHUNK),
        per_block(geom.d_ff / 8),
        per_block(geom.width / 8) * geom.d_ff.div_ceil(KCHUNK),
    ]
}

fn device_attr(gpu: &Gpu, a: sys::CUdevice_attribute) -> Result<usize> {
    Ok(gpu.ctx.attribute(a)?.max(0) as usize)
}

impl ExpertStack {
    /// Prepares the launch: checks the shapes, the device (cooperative
    /// launch, shared memory for at least 3 ring slots, one block a SM
    /// resident) and that no block's chunk list can overflow at any cache
    /// length up to `capacity`.
    pub fn new(
        gpu: &Gpu,
        geom: StackGeom,
        layers: &[LayerPtrs],
        capacity: usize,
        options: StackOptions,
    ) -> Result<Self> {
        if let Some(why) = geom.unsupported() {
            return Err(CudaError::Shape(why));
        }
        if layers.len() != geom.layers {
            return Err(CudaError::Shape(format!(
                "expert_stack: {} layer tables for {} layers",
                layers.len(),
                geom.layers
            )));
        }
        if let Some(p) = layers.iter().flatten().find(|p| **p % 16 != 0) {
            return Err(CudaError::Shape(format!(
                "expert_stack: weight address {p:#x} is not 16-byte aligned"
            )));
        }
        if device_attr(
            gpu,
            sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_COOPERATIVE_LAUNCH,
        )? == 0
        {
            return Err(CudaError::Shape(
                "expert_stack: the device has no cooperative launch".into(),
            ));
        }
        let optin = device_attr(
            gpu,
            sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MAX_SHARED_MEMORY_PER_BLOCK_OPTIN,
        )?;
        let (kernel, threads, static_bytes) = options.kernel();
        let slots = (optin.saturating_sub(static_bytes + FIXED_BYTES) / SLOT_BYTES).min(MAX_SLOTS);
        if slots < MIN_SLOTS {
            return Err(CudaError::Shape(format!(
                "expert_stack: {optin} bytes of shared memory a block hold {slots} ring slots (at least {MIN_SLOTS})"
            )));
        }
        let smem_bytes = FIXED_BYTES + slots * SLOT_BYTES;
        let func = gpu.func(kernel)?;
        gpu.ctx.bind_to_thread()?;
        func.set_attribute(
            sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES,
            smem_bytes as i32,
        )?;
        let mut resident: std::ffi::c_int = 0;
        // SAFETY: a valid function handle; the call writes one int.
        unsafe {
            sys::cuOccupancyMaxActiveBlocksPerMultiprocessor(
                &mut resident,
                func.cu_function(),
                threads as i32,
                smem_bytes,
            )
        }
        .result()?;
        if resident < 1 {
            return Err(CudaError::Shape(format!(
                "expert_stack: no block of {threads} threads and {smem_bytes} bytes of shared memory fits a SM"
            )));
        }
        let a = geom.attn;
        // A cache tile's chunk entry holds its first row in 15 bits and its
        // kv head in 7 (`kv_entry` in expert_stack.cu).
        if capacity > KV_MAX_ROWS || a.kv_heads > KV_MAX_HEADS {
            return Err(CudaError::Shape(format!(
                "expert_stack: cache capacity {capacity} and {} kv heads (at most {KV_MAX_ROWS} and {KV_MAX_HEADS})",
                a.kv_heads
            )));
        }
        let blocks = gpu.sm_count;
        let splits = if options.whole_heads {
            1
        } else {
            (blocks / a.heads).max(1)
        };
        let list: usize = chunks_a_layer(&geom, blocks, splits, capacity).iter().sum();
        if list > MAX_LIST {
            return Err(CudaError::Shape(format!(
                "expert_stack: a block would take {list} chunks a layer at capacity {capacity} (at most {MAX_LIST})"
            )));
        }
        let table = gpu.alloc(8 * 6 * layers.len())?;
        let flat: Vec<u64> = layers.iter().flatten().copied().collect();
        gpu.upload(&table, 0, &flat)?;
        let parts = a.heads * splits * 16;
        let done = gpu.alloc(4 * a.heads)?;
        gpu.memset(&done, 0)?;
        let barrier = gpu.alloc(16)?;
        gpu.memset(&barrier, 0)?;
        Ok(ExpertStack {
            geom,
            capacity,
            splits,
            slots,
            smem_bytes,
            blocks,
            options,
            trace: None,
            table,
            part_o: gpu.alloc(4 * parts * a.head_dim)?,
            part_ml: gpu.alloc(4 * parts * 2)?,
            done,
            barrier,
        })
    }

    /// Runs every layer on `x` (`[tokens, width]`, updated in place), with
    /// `qkv`, `attn` and `ffn` as the layers' activations, attending to
    /// `k_cache` / `v_cache` (`[layer][kv_head][capacity][head_dim]`)
    /// positions `0..*visible` (one i32 read on the device, clamped to the
    /// capacity) and to the tokens' own keys.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        gpu: &Gpu,
        x: &DevBuf,
        qkv: &DevBuf,
        attn: &DevBuf,
        ffn: &DevBuf,
        k_cache: &DevBuf,
        v_cache: &DevBuf,
        visible: &DevBuf,
    ) -> Result<()> {
        let g = self.geom;
        let a = g.attn;
        let cache = 2 * g.layers * a.kv_heads * self.capacity * a.head_dim;
        for (buf, bytes, what) in [
            (x, 2 * g.tokens * g.width, "x"),
            (qkv, 2 * g.tokens * a.qkv_width(), "qkv"),
            (attn, 2 * g.tokens * a.heads * a.head_dim, "attn"),
            (ffn, 2 * g.tokens * g.d_ff, "ffn"),
            (k_cache, cache, "K cache"),
            (v_cache, cache, "V cache"),
            (visible, 4, "visible"),
        ] {
            if buf.bytes < bytes {
                return Err(CudaError::Shape(format!(
                    "expert_stack: {what} holds {} bytes, needs {bytes}",
                    buf.bytes
                )));
            }
            if buf.ptr % 16 != 0 {
                return Err(CudaError::Shape(format!(
                    "expert_stack: {what} is not 16-byte aligned"
                )));
            }
        }
        let mut args = StackArgs {
            layers: self.table.ptr,
            x: x.ptr,
            qkv: qkv.ptr,
            attn: attn.ptr,
            ffn: ffn.ptr,
            k_cache: k_cache.ptr,
            v_cache: v_cache.ptr,
            visible: visible.ptr,
            part_o: self.part_o.ptr,
            part_ml: self.part_ml.ptr,
            done: self.done.ptr,
            barrier: self.barrier.ptr,
            trace: self.trace.as_ref().map_or(0, |t| t.ptr),
            n_layers: as_i32(g.layers, "layers")?,
            n_q: as_i32(g.tokens, "tokens")?,
            width: as_i32(g.width, "width")?,
            d_ff: as_i32(g.d_ff, "d_ff")?,
            heads: as_i32(a.heads, "heads")?,
            kv_heads: as_i32(a.kv_heads, "kv_heads")?,
            head_dim: as_i32(a.head_dim, "head_dim")?,
            capacity: as_i32(self.capacity, "capacity")?,
            splits: as_i32(self.splits, "splits")?,
            flags: if self.options.counting_barrier {
                COUNTING_BARRIER
            } else {
                0
            },
            eps: f32::from_bits(g.eps_bits),
        };
        let (kernel, threads, _) = self.options.kernel();
        let cfg = LaunchConfig {
            grid_dim: (self.blocks as u32, 1, 1),
            block_dim: (threads, 1, 1),
            shared_mem_bytes: self.smem_bytes as u32,
        };
        let mut params = [&mut args as *mut StackArgs as *mut std::ffi::c_void];
        // SAFETY: one parameter, the kernel's `StackArgs`, mirrored above;
        // every buffer was checked to hold what the shapes read and write.
        unsafe { gpu.launch_cooperative(kernel, cfg, &mut params) }
    }
}

/// Where one launch's time went, from its trace: per phase of a layer
/// (1 norm + QKV, 2 attention, 3 o-proj, 4 norm + gate/up, 5 down), the
/// median over the layers of its critical path (from the barrier that
/// started it letting the last block go to the last block arriving at the
/// next) and of the barrier itself (last arrival to last release), in us.
#[derive(Debug, Clone)]
pub struct StackTrace {
    pub phase_us: [f64; 5],
    pub barrier_us: [f64; 5],
    /// First block start to last block end.
    pub total_us: f64,
}

impl std::fmt::Display for StackTrace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        const NAMES: [&str; 5] = ["norm+qkv", "attention", "o-proj", "norm+gate/up", "down"];
        writeln!(
            f,
            "one launch: {:.1} us, a layer's phases (median over layers):",
            self.total_us
        )?;
        for ((name, work), wait) in NAMES.iter().zip(self.phase_us).zip(self.barrier_us) {
            writeln!(
                f,
                "  {name:<13} {work:>6.2} us work, {wait:>5.2} us barrier"
            )?;
        }
        Ok(())
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        0.0
    } else {
        v[v.len() / 2]
    }
}

impl ExpertStack {
    /// Every later launch stamps its blocks' phases (a few hundred KB of
    /// device memory; thread 0 of each block writes one timer value a phase).
    pub fn enable_trace(&mut self, gpu: &Gpu) -> Result<()> {
        let n = self.blocks * self.geom.layers * 10 + self.blocks;
        self.trace = Some(gpu.alloc(8 * n)?);
        Ok(())
    }

    /// The last launch's trace, summarized (waits for the stream); `None`
    /// unless [`ExpertStack::enable_trace`] was called before it.
    pub fn last_trace(&self, gpu: &Gpu) -> Result<Option<StackTrace>> {
        let Some(buf) = &self.trace else {
            return Ok(None);
        };
        let (b, l) = (self.blocks, self.geom.layers);
        let mut t = vec![0u64; b * l * 10 + b];
        gpu.download(buf, 0, &mut t)?;
        let at = |block: usize, layer: usize, phase: usize, which: usize| {
            t[((block * l + layer) * 5 + phase) * 2 + which] as f64 / 1e3
        };
        let start = |block: usize| t[b * l * 10 + block] as f64 / 1e3;
        let max_over = |f: &dyn Fn(usize) -> f64| (0..b).map(f).fold(f64::MIN, f64::max);
        let (mut phase_us, mut barrier_us) = ([0.0; 5], [0.0; 5]);
        for phase in 0..5 {
            let mut work = Vec::new();
            let mut wait = Vec::new();
            for layer in 0..l {
                let began = match (layer, phase) {
                    (0, 0) => max_over(&start),
                    (_, 0) => max_over(&|k| at(k, layer - 1, 4, 1)),
                    _ => max_over(&|k| at(k, layer, phase - 1, 1)),
                };
                let arrived = max_over(&|k| at(k, layer, phase, 0));
                let released = max_over(&|k| at(k, layer, phase, 1));
                work.push(arrived - began);
                wait.push(released - arrived);
            }
            phase_us[phase] = median(work);
            barrier_us[phase] = median(wait);
        }
        let first = (0..b).map(start).fold(f64::MAX, f64::min);
        let last = max_over(&|k| at(k, l - 1, 4, 0));
        Ok(Some(StackTrace {
            phase_us,
            barrier_us,
            total_us: last - first,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(tokens: usize, width: usize, d_ff: usize, head_dim: usize) -> StackGeom {
        StackGeom {
            layers: 2,
            tokens,
            width,
            d_ff,
            attn: AttnGeom {
                heads: 32,
                kv_heads: 32,
                head_dim,
            },
            eps_bits: 1e-6f32.to_bits(),
        }
    }

    #[test]
    fn the_limits_name_what_is_out_of_range() {
        assert_eq!(geom(10, 512, 1376, 128).unsupported(), None);
        assert!(geom(17, 512, 1376, 128)
            .unsupported()
            .unwrap()
            .contains("17 tokens"));
        assert!(geom(10, 1024, 1376, 128)
            .unsupported()
            .unwrap()
            .contains("width 1024"));
        assert!(geom(10, 64, 172, 32)
            .unsupported()
            .unwrap()
            .contains("d_ff 172"));
        assert!(geom(10, 512, 1376, 16)
            .unsupported()
            .unwrap()
            .contains("head_dim"));
    }

    #[test]
    fn the_shared_memory_layout_matches_the_kernel() {
        // ES_SLOT_BYTES, ES_WORK_BYTES (the attention's stash is the larger),
        // ES_FIXED_BYTES; an H100 (227 KB opt-in) gets 11 slots, sm_86 (99 KB) 3.
        assert_eq!(SLOT_BYTES, 17408);
        assert_eq!(WORK_BYTES, 34304);
        assert_eq!(FIXED_BYTES, 35392);
        assert_eq!((232448 - STATIC_BYTES - FIXED_BYTES) / SLOT_BYTES, 11);
        assert_eq!((101376 - STATIC_BYTES - FIXED_BYTES) / SLOT_BYTES, 3);
        // The producer warp's mbarriers cost neither card a slot.
        assert_eq!(
            (232448 - STATIC_BYTES_WITH_PRODUCER - FIXED_BYTES) / SLOT_BYTES,
            11
        );
        assert_eq!(
            (101376 - STATIC_BYTES_WITH_PRODUCER - FIXED_BYTES) / SLOT_BYTES,
            3
        );
        assert_eq!(std::mem::size_of::<StackArgs>(), 152);
    }

    #[test]
    fn chunks_a_layer_follow_the_kernels_work_split() {
        // LLaMA-7B's expert on 132 SMs, 200 cache positions: 768 QKV units
        // over every block (128 attention items take more than half), one
        // item of 50 keys (a K and a V tile), 64 o-proj units of 4 chunks,
        // 172 gate/up units, 64 down units of 2 chunks.
        let g = geom(10, 512, 1376, 128);
        assert_eq!(chunks_a_layer(&g, 132, 4, 200), [6, 2, 4, 2, 2]);
        // One item a head: the 100 blocks without one take the QKV units,
        // the 32 with one stream 200 keys (4 tiles each of K and V).
        assert_eq!(chunks_a_layer(&g, 132, 1, 200), [8, 8, 4, 2, 2]);
        // The bound the host checks: at the capacity the lists stay short.
        assert!(chunks_a_layer(&g, 132, 4, 1088).iter().sum::<usize>() <= MAX_LIST);
    }
}
