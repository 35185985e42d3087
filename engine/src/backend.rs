//! The backend trait: the fused ops the models are written against.
//!
//! A backend owns device memory and kernels and knows nothing of the model:
//! the forward passes in [`crate::model`] call these ops in order, once, for
//! every backend. Tensors are 2-D and row-major (`[rows, cols]`, one token a
//! row); a weight matrix is `[out, in]` as in Hugging Face checkpoints.
//!
//! Storage precision is the backend's choice (the CPU reference keeps f32,
//! device backends fp16 with fp32 accumulation).

use crate::error::Result;
use crate::model::transformer::{Transformer, Workspace};
use fastslow_loader::TensorView;

/// Elementwise activation applied in a projection's epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Silu,
}

impl Act {
    #[inline]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Act::None => x,
            Act::Relu => x.max(0.0),
            Act::Silu => x / (1.0 + (-x).exp()),
        }
    }
}

/// Attention geometry shared by the backbone and the expert: `heads` query
/// heads, `kv_heads` key/value heads (query head `h` reads kv head
/// `h / (heads / kv_heads)`), each `head_dim` wide. A fused QKV row holds the
/// `heads` query heads, then the `kv_heads` key heads, then the value heads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttnShape {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl AttnShape {
    pub fn q_width(&self) -> usize {
        self.heads * self.head_dim
    }
    pub fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
    pub fn qkv_width(&self) -> usize {
        self.q_width() + 2 * self.kv_width()
    }
    pub fn group(&self) -> usize {
        self.heads / self.kv_heads
    }
    pub fn scale(&self) -> f32 {
        1.0 / (self.head_dim as f32).sqrt()
    }
}

/// Rotary embedding, Hugging Face half-split layout: pairs are `(i, i + d/2)`,
/// `inv_freq[i] = theta^(-2i/d)`, angle `= (pos / linear_factor) * inv_freq[i]`,
/// all in fp32.
#[derive(Debug, Clone, PartialEq)]
pub struct Rope {
    pub inv_freq: Vec<f32>,
}

impl Rope {
    pub fn new(head_dim: usize, theta: f32, linear_factor: f32) -> Rope {
        let inv_freq = (0..head_dim / 2)
            .map(|i| {
                // As Hugging Face: base ** (arange(0, d, 2) / d) in fp32, then 1/x,
                // and linear scaling divides the frequencies by the factor.
                let exponent = (2 * i) as f32 / head_dim as f32;
                (1.0 / theta.powf(exponent)) / linear_factor
            })
            .collect();
        Rope { inv_freq }
    }

    /// `(cos, sin)` of pair `i` at absolute position `pos`.
    #[inline]
    pub fn cos_sin(&self, pos: usize, i: usize) -> (f32, f32) {
        let angle = pos as f32 * self.inv_freq[i];
        (angle.cos(), angle.sin())
    }
}

/// Shape of one KV cache buffer: every layer, `capacity` positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KvShape {
    pub layers: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub capacity: usize,
}

impl KvShape {
    /// Positions `0..len` of one layer stored `[kv_head][position][head_dim]`
    /// (`layer` holds `kv_heads * capacity * head_dim` values) as rows
    /// `[len, kv_heads * head_dim]`, the layout `read_kv` returns.
    pub fn layer_to_rows(&self, layer: &[f32], len: usize) -> Vec<f32> {
        let width = self.kv_heads * self.head_dim;
        let mut out = vec![0f32; len * width];
        for p in 0..len {
            for h in 0..self.kv_heads {
                let from = (h * self.capacity + p) * self.head_dim;
                let to = p * width + h * self.head_dim;
                out[to..to + self.head_dim].copy_from_slice(&layer[from..from + self.head_dim]);
            }
        }
        out
    }

    /// Bytes of keys and values at `bytes_per_value`.
    pub fn bytes(&self, bytes_per_value: usize) -> usize {
        2 * self.layers * self.kv_heads * self.head_dim * self.capacity * bytes_per_value
    }
}

/// The device a backend runs on, as a report names it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeviceInfo {
    /// The GPU's name, or the CPU's model.
    pub card: String,
    /// The driver's version ("" where there is none to name).
    pub driver: String,
}

/// What every tensor of a backend can say about itself.
pub trait DeviceTensor {
    fn rows(&self) -> usize;
    fn cols(&self) -> usize;
}

/// The host's side of recorded work ([`Backend::host_work`]): cumulative
/// since the backend was made, or per run in a [`crate::bench::Timing`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HostWork {
    pub dispatches: f64,
    pub submits: f64,
    /// Recording the dispatches (validation, pipeline and bind-group
    /// lookups, encoding), ms.
    pub record_ms: f64,
    /// Submitting (ending the pass, finishing the encoder, the queue's
    /// submit), ms.
    pub submit_ms: f64,
    /// Of `submit_ms`, finishing the encoders (wgpu encodes a compute
    /// pass's commands into the backend's there), ms; 0 in reports from
    /// before it was counted.
    #[serde(default)]
    pub finish_ms: f64,
}

impl HostWork {
    /// What happened between `before` and `self`, per run of `runs`.
    pub fn per_run_since(self, before: HostWork, runs: usize) -> HostWork {
        HostWork {
            dispatches: self.dispatches - before.dispatches,
            submits: self.submits - before.submits,
            record_ms: self.record_ms - before.record_ms,
            submit_ms: self.submit_ms - before.submit_ms,
            finish_ms: self.finish_ms - before.finish_ms,
        }
        .scaled(1.0 / runs.max(1) as f64)
    }

    /// Every figure times `factor`.
    pub fn scaled(self, factor: f64) -> HostWork {
        HostWork {
            dispatches: self.dispatches * factor,
            submits: self.submits * factor,
            record_ms: self.record_ms * factor,
            submit_ms: self.submit_ms * factor,
            finish_ms: self.finish_ms * factor,
        }
    }
}

/// Runs `run`, a backend's own call that takes a closure returning the
/// backend's error type `E` (a CUDA capture, wgpu's recording ahead),
/// with a closure that runs `issue`: an error of `issue` comes back as the
/// engine error it was, not as its message wrapped in `E` by `wrap`.
pub(crate) fn keeping_issue_errors<T, E>(
    issue: &mut dyn FnMut() -> Result<()>,
    wrap: impl Fn(String) -> E,
    run: impl FnOnce(&mut dyn FnMut() -> std::result::Result<(), E>) -> std::result::Result<T, E>,
) -> Result<T>
where
    crate::EngineError: From<E>,
{
    let mut failure = None;
    let out = run(&mut || {
        issue().map_err(|e| {
            let msg = e.to_string();
            failure = Some(e);
            wrap(msg)
        })
    });
    match failure {
        Some(e) => Err(e),
        None => Ok(out?),
    }
}

/// The ops the models are written against.
pub trait Backend: Send + Sync + 'static {
    /// A 2-D row-major tensor in device memory (weights and activations).
    type Tensor: DeviceTensor + Send + Sync;
    /// One KV cache buffer (all layers); keys are stored after rotary.
    type Kv: Send + Sync;
    /// A count the device reads when the work runs rather than when it is
    /// issued (the expert's visible cache length), so that captured work
    /// serves every value.
    type Scalar: Send + Sync;
    /// Recorded work, replayed with one call (a CUDA graph).
    type Graph: Send + Sync;
    /// A started device-side timer.
    type Timer;

    /// A short name for logs and reports ("cpu", "cuda:0 NVIDIA H100", ...).
    fn name(&self) -> String;
    /// Bytes of one stored value (4 for f32 storage, 2 for fp16).
    fn value_bytes(&self) -> usize;
    /// Bytes the device can still allocate (the CPU: available host memory;
    /// CUDA: the driver's free device memory); `None` where the backend
    /// cannot tell. Large allocations ask first ([`crate::memory`]).
    fn free_memory(&self) -> Result<Option<u64>> {
        Ok(None)
    }
    /// The device and its driver, for reports.
    fn device_info(&self) -> DeviceInfo {
        DeviceInfo {
            card: self.name(),
            driver: String::new(),
        }
    }

    /// Uploads a checkpoint tensor (F16, BF16 or F32) as `[rows, cols]`; a 1-D
    /// tensor becomes one row.
    fn upload(&self, t: &TensorView<'_>) -> Result<Self::Tensor>;
    /// Uploads several checkpoint tensors stacked by rows (fused projections).
    fn upload_stacked(&self, parts: &[TensorView<'_>]) -> Result<Self::Tensor>;
    /// Called once after the last upload of a model load: waits for the
    /// copies and frees what the uploads kept for reuse (CUDA: its
    /// page-locked staging buffers). Uploads may follow; they start over.
    fn finish_uploads(&self) -> Result<()> {
        Ok(())
    }
    /// A new tensor (contents unspecified).
    fn alloc(&self, rows: usize, cols: usize) -> Result<Self::Tensor>;
    /// Writes host values into rows `row..row + data.len() / cols`.
    fn write_rows(&self, dst: &mut Self::Tensor, row: usize, data: &[f32]) -> Result<()>;
    /// Writes `parts` (each whole rows) one after the other from row `row`
    /// on: [`Self::write_rows`] of their concatenation, as one transfer where
    /// the backend can (a history's frames in a prefill). Nothing is written
    /// when a part is not whole rows or they do not fit.
    fn write_rows_concat(
        &self,
        dst: &mut Self::Tensor,
        row: usize,
        parts: &[&[f32]],
    ) -> Result<()> {
        check::write_rows_concat(dst, row, parts)?;
        let cols = dst.cols().max(1);
        let mut at = row;
        for p in parts {
            self.write_rows(dst, at, p)?;
            at += p.len() / cols;
        }
        Ok(())
    }
    /// Reads a whole tensor back as f32.
    fn read(&self, t: &Self::Tensor) -> Result<Vec<f32>>;
    /// A new KV cache buffer (contents unspecified).
    fn alloc_kv(&self, shape: KvShape) -> Result<Self::Kv>;
    /// Reads keys and values of `layer` at positions `0..len`, each as
    /// `[len, kv_heads * head_dim]`.
    fn read_kv(&self, kv: &Self::Kv, layer: usize, len: usize) -> Result<(Vec<f32>, Vec<f32>)>;
    /// Waits until all queued work is done (timings; a no-op on the CPU).
    /// Only this handle's work: a [`Backend::fork`]ed handle has its own queue.
    fn synchronize(&self) -> Result<()> {
        Ok(())
    }
    /// A second handle on the same device and the same weights with its own
    /// queue of work (the CPU: a clone; wgpu: the same device and queue with
    /// its own command recorder; CUDA: a second stream on the same context,
    /// sharing its modules and kernels), for the slow system's worker
    /// thread. Tensors, caches and scalars made by either handle are valid
    /// on both. Work issued through one handle is ordered only against that
    /// handle's own work: a reader on the other handle must not touch what
    /// it writes until this handle's `synchronize` has returned.
    fn fork(&self) -> Result<Self>
    where
        Self: Sized;
    /// Makes the device usable from the calling thread (CUDA binds its
    /// context); called once by a thread before it issues work.
    fn enter_thread(&self) -> Result<()> {
        Ok(())
    }
    /// A stable identity of a cache buffer (its device address), for keying
    /// work captured against it.
    fn kv_id(&self, kv: &Self::Kv) -> usize;
    fn alloc_scalar(&self) -> Result<Self::Scalar>;
    fn set_scalar(&self, s: &Self::Scalar, value: usize) -> Result<()>;
    /// Records the work `issue` enqueues, without running it, into a graph.
    /// `None` where the backend has no graphs: then the caller runs the work directly.
    fn capture(&self, issue: &mut dyn FnMut() -> Result<()>) -> Result<Option<Self::Graph>>;
    fn replay(&self, graph: &Self::Graph) -> Result<()>;
    /// Whether `graph` can be replayed now: a CUDA graph any number of
    /// times; wgpu's recorded command buffer once, until [`Backend::rearm`]
    /// records it again.
    fn graph_ready(&self, _graph: &Self::Graph) -> bool {
        true
    }
    /// Records `issue`'s work into `graph` again where a replay used it up
    /// (wgpu), so that the next replay is one submit; between ticks, off
    /// their path. Nothing where a graph replays any number of times.
    fn rearm(&self, _graph: &Self::Graph, _issue: &mut dyn FnMut() -> Result<()>) -> Result<()> {
        Ok(())
    }
    /// Starts timing the work issued from now on.
    fn start_timer(&self) -> Result<Self::Timer>;
    /// Milliseconds the work issued since `start_timer` took; waits for it.
    fn elapsed_ms(&self, timer: &Self::Timer) -> Result<f64>;
    /// Where `elapsed_ms` is wall clock but the device has timestamps
    /// (wgpu): the device's own time of the last timed work, so that host
    /// overhead and kernel time can be told apart. `None` elsewhere (CUDA's
    /// timer is device time already).
    fn last_device_ms(&self) -> Option<f64> {
        None
    }
    /// Where the backend profiles its timed runs (wgpu with
    /// `FASTSLOW_WGPU_PROFILE=1`, CUDA with `FASTSLOW_CUDA_PROFILE=1`): the
    /// device time of every kernel since the last call, per timed run, as a
    /// table ([`crate::bench::time_table`]); the totals start again. `None`
    /// elsewhere.
    fn profile_report(&self) -> Option<String> {
        None
    }
    /// Where the host records and submits the work itself (wgpu): the
    /// counts and host time of that since the backend was made, so that a
    /// timing can say how much of its wall clock the host's side was.
    /// `None` elsewhere (CUDA's launches and graph replays are not counted).
    fn host_work(&self) -> Option<HostWork> {
        None
    }

    /// A hint: `weights` (constant tensors) are read by the ops issued soon
    /// after, so the backend may start moving them closer while the ops
    /// before run (CUDA with `FASTSLOW_PREFETCH=1`: into L2, where they fit
    /// in half of it). Never changes a result; nothing by default.
    fn prefetch(&self, weights: &[&Self::Tensor]) -> Result<()> {
        let _ = weights;
        Ok(())
    }

    /// `dst[dst_row + i] = src[rows[i]]`: the embedding gather, and picking the
    /// rows the heads read.
    fn gather_rows(
        &self,
        src: &Self::Tensor,
        rows: &[usize],
        dst: &mut Self::Tensor,
        dst_row: usize,
    ) -> Result<()>;
    /// `x += y`, same shape.
    fn add(&self, x: &mut Self::Tensor, y: &Self::Tensor) -> Result<()>;
    /// `out = rmsnorm(x) * w` per row (fp32 statistics).
    fn rmsnorm(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        eps: f32,
        out: &mut Self::Tensor,
    ) -> Result<()>;
    /// `out = act(x · wᵀ + bias)` with `w` `[out, in]`.
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        bias: Option<&Self::Tensor>,
        act: Act,
        out: &mut Self::Tensor,
    ) -> Result<()>;
    /// `out = silu(x · gateᵀ) * (x · upᵀ)` where `gate_up` stacks `[gate; up]`.
    fn swiglu(
        &self,
        x: &Self::Tensor,
        gate_up: &Self::Tensor,
        out: &mut Self::Tensor,
    ) -> Result<()>;
    /// `residual += x · wᵀ`: an output projection (attention, FFN down)
    /// adding into the residual stream, the sum rounded once.
    fn linear_residual(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        residual: &mut Self::Tensor,
    ) -> Result<()>;
    /// `out = (rmsnorm(x) * norm) · wᵀ`: a pre-norm projection. `normed`
    /// (`x`'s shape) holds the normed rows where a backend computes them
    /// apart; its contents are unspecified afterwards. A backend may
    /// normalize inside the projection instead (CUDA, for few tokens).
    #[allow(clippy::too_many_arguments)]
    fn rmsnorm_linear(
        &self,
        x: &Self::Tensor,
        norm: &Self::Tensor,
        eps: f32,
        w: &Self::Tensor,
        normed: &mut Self::Tensor,
        out: &mut Self::Tensor,
    ) -> Result<()> {
        self.rmsnorm(x, norm, eps, normed)?;
        self.linear(normed, w, None, Act::None, out)
    }
    /// `out = swiglu(rmsnorm(x) * norm)`, with `normed` as in
    /// [`Backend::rmsnorm_linear`].
    #[allow(clippy::too_many_arguments)]
    fn rmsnorm_swiglu(
        &self,
        x: &Self::Tensor,
        norm: &Self::Tensor,
        eps: f32,
        gate_up: &Self::Tensor,
        normed: &mut Self::Tensor,
        out: &mut Self::Tensor,
    ) -> Result<()> {
        self.rmsnorm(x, norm, eps, normed)?;
        self.swiglu(normed, gate_up, out)
    }
    /// Rotates the query and key heads of `qkv` (rows at absolute positions
    /// `start..`) in place and writes the rotated keys and the values into
    /// `kv[layer]` at positions `start..start + rows`.
    ///
    /// The cache is written through a shared reference: while one thread
    /// appends past the published length of a buffer, others read the
    /// positions before it ([`crate::cache`] publishes a position only after
    /// its writer synchronized). Writes and reads of disjoint positions never
    /// race; the CPU backend locks per layer for the copy itself.
    fn rope_kv_append(
        &self,
        qkv: &mut Self::Tensor,
        shape: AttnShape,
        rope: &Rope,
        kv: &Self::Kv,
        layer: usize,
        start: usize,
    ) -> Result<()>;
    /// Causal attention of the query heads of `qkv` (rows at positions
    /// `start..`) over `kv[layer]` positions `0..=own position`.
    fn causal_attention(
        &self,
        qkv: &Self::Tensor,
        shape: AttnShape,
        kv: &Self::Kv,
        layer: usize,
        start: usize,
        out: &mut Self::Tensor,
    ) -> Result<()>;
    /// The expert's attention: every query row of `qkv` over the keys
    /// `[kv[layer][0..n_visible]; k of qkv]` and values likewise, no mask;
    /// `n_visible` is read when the work runs.
    fn expert_attention(
        &self,
        qkv: &Self::Tensor,
        shape: AttnShape,
        kv: &Self::Kv,
        layer: usize,
        n_visible: &Self::Scalar,
        out: &mut Self::Tensor,
    ) -> Result<()>;
    /// The expert layer's front half: `qkv = (rmsnorm(x) * norm) · wqkvᵀ`
    /// ([`Backend::rmsnorm_linear`], `normed` its scratch), then
    /// [`Backend::expert_attention`] of those rows into `out`. A backend may
    /// run both as one op (CUDA with `FASTSLOW_ATTN_QKV=1`: one launch that
    /// projects each kv head's columns where its attention reads them);
    /// `qkv` holds the projected rows afterwards either way.
    #[allow(clippy::too_many_arguments)]
    fn rmsnorm_qkv_expert_attention(
        &self,
        (x, norm, eps, wqkv): (&Self::Tensor, &Self::Tensor, f32, &Self::Tensor),
        shape: AttnShape,
        kv: &Self::Kv,
        layer: usize,
        n_visible: &Self::Scalar,
        (normed, qkv): (&mut Self::Tensor, &mut Self::Tensor),
        out: &mut Self::Tensor,
    ) -> Result<()> {
        self.rmsnorm_linear(x, norm, eps, wqkv, normed, qkv)?;
        self.expert_attention(qkv, shape, kv, layer, n_visible, out)
    }
    /// Every layer of `stack` with the expert attention, i.e. what
    /// [`Transformer::forward`] otherwise runs op by op, as one fused op
    /// where the backend has one for these shapes and has it switched on:
    /// `Ok(true)` when it ran, the layers' output in `ws.x` (`ws.qkv`,
    /// `ws.attn`, `ws.ffn` unspecified; the final norm is the caller's).
    /// `Ok(false)`: it did nothing, the caller runs the ops. CUDA: one
    /// persistent kernel (`expert_stack.cu`); the CPU reference has none.
    fn expert_stack(
        &self,
        stack: &Transformer<Self>,
        ws: &mut Workspace<Self>,
        kv: &Self::Kv,
        n_visible: &Self::Scalar,
    ) -> Result<bool>
    where
        Self: Sized,
    {
        let _ = (stack, ws, kv, n_visible);
        Ok(false)
    }
}

/// Shape checks every backend runs before an op, so that a wrong call is
/// the same clear error on every backend (and never a fault or a panic).
pub mod check {
    use super::{AttnShape, DeviceTensor, KvShape};
    use crate::error::{EngineError, Result};

    fn fail(op: &str, what: String) -> Result<()> {
        Err(EngineError::Backend(format!(
            "{op}: shape mismatch: {what}"
        )))
    }

    fn dims<T: DeviceTensor>(t: &T) -> String {
        format!("[{}, {}]", t.rows(), t.cols())
    }

    pub fn write_rows<T: DeviceTensor>(dst: &T, row: usize, values: usize) -> Result<()> {
        let cols = dst.cols().max(1);
        if !values.is_multiple_of(cols) || row * dst.cols() + values > dst.rows() * dst.cols() {
            return fail(
                "write_rows",
                format!("{values} values at row {row} of {}", dims(dst)),
            );
        }
        Ok(())
    }

    /// [`write_rows`] of `parts`' concatenation, each part whole rows.
    pub fn write_rows_concat<T: DeviceTensor>(dst: &T, row: usize, parts: &[&[f32]]) -> Result<()> {
        let cols = dst.cols().max(1);
        if let Some(p) = parts.iter().position(|p| !p.len().is_multiple_of(cols)) {
            return fail(
                "write_rows",
                format!(
                    "part {p} has {} values, not whole rows of {}",
                    parts[p].len(),
                    dims(dst)
                ),
            );
        }
        write_rows(dst, row, parts.iter().map(|p| p.len()).sum())
    }

    pub fn gather_rows<T: DeviceTensor>(
        src: &T,
        rows: &[usize],
        dst: &T,
        dst_row: usize,
    ) -> Result<()> {
        if src.cols() != dst.cols() || dst_row + rows.len() > dst.rows() {
            return fail(
                "gather_rows",
                format!(
                    "{} rows of {} into {} at {dst_row}",
                    rows.len(),
                    dims(src),
                    dims(dst)
                ),
            );
        }
        if let Some(r) = rows.iter().find(|&&r| r >= src.rows()) {
            return fail("gather_rows", format!("row {r} of {}", dims(src)));
        }
        Ok(())
    }

    pub fn same<T: DeviceTensor>(op: &str, a: &T, b: &T) -> Result<()> {
        if (a.rows(), a.cols()) != (b.rows(), b.cols()) {
            return fail(op, format!("{} and {}", dims(a), dims(b)));
        }
        Ok(())
    }

    pub fn rmsnorm<T: DeviceTensor>(x: &T, w: &T, out: &T) -> Result<()> {
        if w.rows() * w.cols() != x.cols() {
            return fail("rmsnorm", format!("x {}, weight {}", dims(x), dims(w)));
        }
        same("rmsnorm", x, out)
    }

    pub fn linear<T: DeviceTensor>(x: &T, w: &T, bias: Option<&T>, out: &T) -> Result<()> {
        if x.cols() != w.cols()
            || (out.rows(), out.cols()) != (x.rows(), w.rows())
            || bias.is_some_and(|b| b.rows() * b.cols() != w.rows())
        {
            return fail(
                "linear",
                format!("x {} · w {}ᵀ into {}", dims(x), dims(w), dims(out)),
            );
        }
        Ok(())
    }

    pub fn swiglu<T: DeviceTensor>(x: &T, gate_up: &T, out: &T) -> Result<()> {
        if x.cols() != gate_up.cols()
            || !gate_up.rows().is_multiple_of(2)
            || (out.rows(), out.cols()) != (x.rows(), gate_up.rows() / 2)
        {
            return fail(
                "swiglu",
                format!(
                    "x {}, gate_up {}, out {}",
                    dims(x),
                    dims(gate_up),
                    dims(out)
                ),
            );
        }
        Ok(())
    }

    fn cache(
        op: &str,
        qkv: &impl DeviceTensor,
        shape: AttnShape,
        kv: KvShape,
        layer: usize,
        end: usize,
    ) -> Result<()> {
        if qkv.cols() != shape.qkv_width()
            || kv.kv_heads != shape.kv_heads
            || kv.head_dim != shape.head_dim
            || layer >= kv.layers
            || end > kv.capacity
            || shape.kv_heads == 0
            || !shape.heads.is_multiple_of(shape.kv_heads)
        {
            return fail(
                op,
                format!(
                    "qkv {} of {shape:?}, layer {layer}, positions to {end} in {kv:?}",
                    dims(qkv)
                ),
            );
        }
        Ok(())
    }

    pub fn rope_kv_append<T: DeviceTensor>(
        qkv: &T,
        shape: AttnShape,
        kv: KvShape,
        layer: usize,
        start: usize,
    ) -> Result<()> {
        cache("rope_kv_append", qkv, shape, kv, layer, start + qkv.rows())
    }

    pub fn causal_attention<T: DeviceTensor>(
        qkv: &T,
        shape: AttnShape,
        kv: KvShape,
        layer: usize,
        start: usize,
        out: &T,
    ) -> Result<()> {
        cache(
            "causal_attention",
            qkv,
            shape,
            kv,
            layer,
            start + qkv.rows(),
        )?;
        if (out.rows(), out.cols()) != (qkv.rows(), shape.q_width()) {
            return fail(
                "causal_attention",
                format!("out {} for qkv {}", dims(out), dims(qkv)),
            );
        }
        Ok(())
    }

    pub fn expert_attention<T: DeviceTensor>(
        qkv: &T,
        shape: AttnShape,
        kv: KvShape,
        layer: usize,
        out: &T,
    ) -> Result<()> {
        cache("expert_attention", qkv, shape, kv, layer, 0)?;
        if (out.rows(), out.cols()) != (qkv.rows(), shape.q_width()) {
            return fail(
                "expert_attention",
                format!("out {} for qkv {}", dims(out), dims(qkv)),
            );
        }
        Ok(())
    }

    pub fn read_kv(kv: KvShape, layer: usize, len: usize) -> Result<()> {
        if layer >= kv.layers || len > kv.capacity {
            return fail(
                "read_kv",
                format!("layer {layer}, {len} positions of {kv:?}"),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::keeping_issue_errors;
    use crate::EngineError;

    /// A backend-side error type, as CUDA's and wgpu's are.
    #[derive(Debug)]
    struct Other(String);
    impl From<Other> for EngineError {
        fn from(e: Other) -> EngineError {
            EngineError::Backend(format!("other: {}", e.0))
        }
    }

    #[test]
    fn an_issue_error_comes_back_as_it_was_through_a_backend_closure() {
        let mut failing = || Err(EngineError::input("bad shape"));
        let got = keeping_issue_errors(&mut failing, Other, |f| f().map(|()| 1)).unwrap_err();
        assert!(
            matches!(got, EngineError::Input(ref m) if m == "bad shape"),
            "{got:?}"
        );

        let mut fine = || Ok(());
        assert_eq!(
            keeping_issue_errors(&mut fine, Other, |f| f().map(|()| 7)).unwrap(),
            7
        );
        // The backend's own error, where the issue succeeded, is converted.
        let got = keeping_issue_errors(&mut fine, Other, |f| {
            f()?;
            Err::<(), _>(Other("lost".into()))
        })
        .unwrap_err();
        assert!(
            matches!(got, EngineError::Backend(ref m) if m == "other: lost"),
            "{got:?}"
        );
    }
}
