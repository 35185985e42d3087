//! The portable backend: adapts `fastslow-kernels-wgsl`'s launches to the
//! [`Backend`] trait. Storage is fp16 with fp32 accumulation where the
//! adapter has `SHADER_F16`, f32 otherwise. Every op records its compute
//! pass into one pending command encoder; the work is submitted only when
//! the host needs a result (`read`, `read_kv`, `synchronize`, a timer), so
//! a tick's passes go to the device in one command buffer. wgpu has no
//! graphs: `capture` returns `None` and the expert runs its work directly
//! every tick, reading `n_visible` from a device buffer all the same.

use crate::backend::{check, Act, AttnShape, Backend, DeviceTensor, HostWork, KvShape, Rope};
use crate::error::{EngineError, Result};
use fastslow_kernels_wgsl::ops::{self, AttnGeom, ExpertScratch, KvLayer};
use fastslow_kernels_wgsl::{Buf, DevTensor, Gpu, GpuOptions, Storage, WgpuError};
use fastslow_loader::TensorView;
use std::sync::Mutex;
use std::time::Instant;

impl From<WgpuError> for EngineError {
    fn from(e: WgpuError) -> EngineError {
        EngineError::Backend(e.to_string())
    }
}

/// A row-major matrix on the device (split into whole-row buffers when it
/// is larger than the adapter's largest storage binding).
pub struct WgpuTensor {
    pub t: DevTensor,
}

impl DeviceTensor for WgpuTensor {
    fn rows(&self) -> usize {
        self.t.rows
    }
    fn cols(&self) -> usize {
        self.t.cols
    }
}

/// One cache buffer: per layer, keys and values `[kv_head][position][head_dim]`
/// (a buffer each), and the scratch of the split expert attention.
pub struct WgpuKv {
    pub shape: KvShape,
    pub k: Vec<Buf>,
    pub v: Vec<Buf>,
    id: usize,
    scratch: Mutex<Option<ExpertScratch>>,
}

impl WgpuKv {
    fn layer(&self, layer: usize) -> KvLayer<'_> {
        KvLayer {
            k: &self.k[layer],
            v: &self.v[layer],
            capacity: self.shape.capacity,
        }
    }

    /// The split attention's scratch for `shape`, made on first use (the
    /// expert's attention and the backbone's short causal attention share
    /// it: each records its two dispatches back to back).
    fn scratch_for(
        &self,
        gpu: &Gpu,
        shape: AttnShape,
    ) -> Result<std::sync::MutexGuard<'_, Option<ExpertScratch>>> {
        let mut scratch = self.scratch.lock().unwrap();
        if scratch
            .as_ref()
            .is_none_or(|sc| sc.heads != shape.heads || sc.head_dim != shape.head_dim)
        {
            *scratch = Some(ops::expert_scratch(gpu, geom(shape), self.shape.capacity)?);
        }
        Ok(scratch)
    }
}

/// The wgpu backend's graph: work recorded ahead into a command buffer
/// (`Gpu::record_ahead`), submitted once by `replay`; empty after that
/// until `rearm`.
pub struct RecordedWork {
    recorded: Mutex<Option<fastslow_kernels_wgsl::Recorded>>,
}

pub struct WgpuBackend {
    pub gpu: Gpu,
    /// Rotary frequencies uploaded once per distinct table.
    rope_tables: Mutex<Vec<(Vec<f32>, Buf)>>,
    /// Shared with every fork, so that cache identities stay unique.
    kv_ids: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// Device time of the last timed run (`Backend::last_device_ms`).
    last_device_ms: Mutex<Option<f64>>,
}

fn geom(s: AttnShape) -> AttnGeom {
    AttnGeom {
        heads: s.heads,
        kv_heads: s.kv_heads,
        head_dim: s.head_dim,
    }
}

fn act_code(a: Act) -> u32 {
    match a {
        Act::None => ops::ACT_NONE,
        Act::Relu => ops::ACT_RELU,
        Act::Silu => ops::ACT_SILU,
    }
}

fn shape_err(op: &str, what: String) -> EngineError {
    EngineError::Backend(format!("wgpu {op}: shape mismatch: {what}"))
}

impl WgpuBackend {
    /// Whether the adapter is a CPU implementation (lavapipe, SwiftShader):
    /// the benches then take the tiny preset, not LLaMA-7B.
    pub fn is_cpu_adapter(&self) -> bool {
        self.gpu.is_cpu_adapter()
    }

    /// Opens the best adapter: `WGPU_BACKEND` (vulkan, metal, dx12, gl; a
    /// comma list) and `WGPU_ADAPTER_NAME` (a case-insensitive substring of
    /// the adapter's name) narrow the choice, and `FASTSLOW_WGPU_STORAGE`
    /// (`f16` or `f32`) overrides the storage precision. A clear
    /// [`EngineError::Backend`], never a panic, when there is no adapter.
    pub fn new() -> Result<WgpuBackend> {
        let storage = match std::env::var("FASTSLOW_WGPU_STORAGE").ok().as_deref() {
            None | Some("") => None,
            Some("f16") => Some(Storage::F16),
            Some("f32") => Some(Storage::F32),
            Some(other) => {
                return Err(EngineError::input(format!(
                    "FASTSLOW_WGPU_STORAGE={other}: expected f16 or f32"
                )))
            }
        };
        WgpuBackend::with_options(&GpuOptions {
            storage,
            ..GpuOptions::default()
        })
    }

    /// As [`Self::new`] with explicit choices (storage precision, a smaller
    /// buffer limit to exercise the split paths).
    pub fn with_options(opts: &GpuOptions) -> Result<WgpuBackend> {
        Ok(WgpuBackend {
            gpu: Gpu::new(opts)?,
            rope_tables: Mutex::new(Vec::new()),
            kv_ids: std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(1)),
            last_device_ms: Mutex::new(None),
        })
    }

    fn tensor(&self, rows: usize, cols: usize) -> Result<WgpuTensor> {
        Ok(WgpuTensor {
            t: self.gpu.tensor(rows, cols, true)?,
        })
    }

    /// `parts` stacked by rows (all with the first's last dimension) as one
    /// tensor in the device's storage, converted on the rayon pool a piece
    /// at a time (`Gpu::tensor_filled`).
    fn upload_rows(&self, parts: &[TensorView<'_>]) -> Result<WgpuTensor> {
        let (rows, cols) =
            crate::upload::stacked_shape(parts).map_err(|w| shape_err("upload_stacked", w))?;
        let t = self
            .gpu
            .tensor_filled(rows, cols, &mut |at, piece| match self.gpu.storage {
                Storage::F16 => crate::upload::fill_f16(parts, at, piece),
                Storage::F32 => crate::upload::fill_f32(parts, at, piece),
            })?;
        Ok(WgpuTensor { t })
    }

    /// Runs `f` with the inv_freq buffer of `rope` (uploaded on first use).
    fn with_inv_freq<T>(&self, rope: &Rope, f: impl FnOnce(&Buf) -> Result<T>) -> Result<T> {
        let mut tables = self.rope_tables.lock().unwrap();
        let i = match tables.iter().position(|(t, _)| *t == rope.inv_freq) {
            Some(i) => i,
            None => {
                let buf = self
                    .gpu
                    .buffer((4 * rope.inv_freq.len()) as u64, "inv_freq")?;
                self.gpu
                    .write_raw(&buf, 0, bytemuck::cast_slice(&rope.inv_freq))?;
                tables.push((rope.inv_freq.clone(), buf));
                tables.len() - 1
            }
        };
        f(&tables[i].1)
    }
}

impl Backend for WgpuBackend {
    type Tensor = WgpuTensor;
    type Kv = WgpuKv;
    type Scalar = Buf;
    type Graph = RecordedWork;
    type Timer = Instant;

    fn value_bytes(&self) -> usize {
        self.gpu.storage.bytes()
    }

    fn name(&self) -> String {
        format!("wgpu {}", self.gpu.name())
    }

    /// The adapter's name, and its driver's name and version string as the
    /// graphics API reports them.
    fn device_info(&self) -> crate::backend::DeviceInfo {
        let info = &self.gpu.info;
        let driver = [info.driver.trim(), info.driver_info.trim()]
            .iter()
            .filter(|s| !s.is_empty())
            .copied()
            .collect::<Vec<_>>()
            .join(" ");
        crate::backend::DeviceInfo {
            card: format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type),
            driver,
        }
    }

    fn upload(&self, t: &TensorView<'_>) -> Result<WgpuTensor> {
        self.upload_rows(std::slice::from_ref(t))
    }

    fn upload_stacked(&self, parts: &[TensorView<'_>]) -> Result<WgpuTensor> {
        if parts.is_empty() {
            return Err(EngineError::Backend("upload_stacked of nothing".into()));
        }
        self.upload_rows(parts)
    }

    fn alloc(&self, rows: usize, cols: usize) -> Result<WgpuTensor> {
        self.tensor(rows, cols)
    }

    fn write_rows(&self, dst: &mut WgpuTensor, row: usize, data: &[f32]) -> Result<()> {
        Ok(self.gpu.write_rows(&dst.t, row, data)?)
    }

    fn read(&self, t: &WgpuTensor) -> Result<Vec<f32>> {
        Ok(self.gpu.read_tensor(&t.t)?)
    }

    fn alloc_kv(&self, shape: KvShape) -> Result<WgpuKv> {
        let bytes =
            (shape.kv_heads * shape.capacity * shape.head_dim * self.gpu.storage.bytes()) as u64;
        let mut k = Vec::with_capacity(shape.layers);
        let mut v = Vec::with_capacity(shape.layers);
        for _ in 0..shape.layers {
            for side in [&mut k, &mut v] {
                let b = self.gpu.buffer(bytes, "kv cache layer")?;
                self.gpu.poison(&b)?;
                side.push(b);
            }
        }
        Ok(WgpuKv {
            shape,
            k,
            v,
            id: self
                .kv_ids
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            scratch: Mutex::new(None),
        })
    }

    fn read_kv(&self, kv: &WgpuKv, layer: usize, len: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let s = kv.shape;
        check::read_kv(kv.shape, layer, len)?;
        let n = s.kv_heads * s.capacity * s.head_dim;
        let bytes = (n * self.gpu.storage.bytes()) as u64;
        let raw = self
            .gpu
            .read_buffers(&[(&kv.k[layer], bytes), (&kv.v[layer], bytes)])?;
        let reorder = |src: &[u8]| s.layer_to_rows(&self.gpu.decode(src, n), len);
        Ok((reorder(&raw[0]), reorder(&raw[1])))
    }

    fn synchronize(&self) -> Result<()> {
        Ok(self.gpu.synchronize()?)
    }

    /// The same device and queue with its own recorder ([`Gpu::fork`]),
    /// sharing the pipelines; its own rotary tables.
    fn fork(&self) -> Result<WgpuBackend> {
        Ok(WgpuBackend {
            gpu: self.gpu.fork()?,
            rope_tables: Mutex::new(Vec::new()),
            kv_ids: self.kv_ids.clone(),
            last_device_ms: Mutex::new(None),
        })
    }

    fn kv_id(&self, kv: &WgpuKv) -> usize {
        kv.id
    }

    fn alloc_scalar(&self) -> Result<Buf> {
        let b = self.gpu.buffer(4, "scalar")?;
        self.gpu.write_raw(&b, 0, &0u32.to_le_bytes())?;
        Ok(b)
    }

    fn set_scalar(&self, s: &Buf, value: usize) -> Result<()> {
        let v = u32::try_from(value)
            .map_err(|_| shape_err("set_scalar", format!("{value} does not fit u32")))?;
        // Work recorded before this call is submitted first and sees the old value.
        Ok(self.gpu.write_raw(s, 0, &v.to_le_bytes())?)
    }

    /// With `FASTSLOW_WGPU_RECORD_AHEAD` (`GpuOptions::record_ahead`): the
    /// work recorded into a command buffer of its own, submitted whole by
    /// `replay`, once; `rearm` records it again. Otherwise no graph: the
    /// caller runs the work directly.
    fn capture(&self, issue: &mut dyn FnMut() -> Result<()>) -> Result<Option<RecordedWork>> {
        if !self.gpu.record_ahead {
            return Ok(None);
        }
        let graph = RecordedWork {
            recorded: Mutex::new(None),
        };
        self.rearm(&graph, issue)?;
        Ok(self.graph_ready(&graph).then_some(graph))
    }

    fn replay(&self, graph: &RecordedWork) -> Result<()> {
        let recorded = graph.recorded.lock().unwrap().take().ok_or_else(|| {
            EngineError::Backend("wgpu: recorded work replayed twice without a rearm".into())
        })?;
        self.gpu.submit_recorded(recorded);
        Ok(())
    }

    fn graph_ready(&self, graph: &RecordedWork) -> bool {
        graph.recorded.lock().unwrap().is_some()
    }

    fn rearm(&self, graph: &RecordedWork, issue: &mut dyn FnMut() -> Result<()>) -> Result<()> {
        let recorded = crate::backend::keeping_issue_errors(issue, WgpuError::Device, |f| {
            self.gpu.record_ahead(f)
        })?;
        // `None`: nothing recorded ahead (argument blocks kept, profiling,
        // or the work submitted on the way): the graph stays spent and the
        // next tick runs directly.
        *graph.recorded.lock().unwrap() = recorded;
        Ok(())
    }

    fn start_timer(&self) -> Result<Instant> {
        self.gpu.synchronize()?;
        self.gpu.timestamp_start();
        Ok(Instant::now())
    }

    /// Wall clock: the host's recording and submitting count, as they do
    /// in a tick. The device's own time goes to `last_device_ms`.
    fn elapsed_ms(&self, timer: &Instant) -> Result<f64> {
        self.gpu.timestamp_end();
        self.gpu.synchronize()?;
        let wall = timer.elapsed().as_secs_f64() * 1e3;
        // Read after the wall clock stopped: the readback is not the work's.
        *self.last_device_ms.lock().unwrap() = self.gpu.timestamp_ms()?;
        Ok(wall)
    }

    fn last_device_ms(&self) -> Option<f64> {
        *self.last_device_ms.lock().unwrap()
    }

    fn host_work(&self) -> Option<HostWork> {
        let s = self.gpu.stats();
        Some(HostWork {
            dispatches: s.dispatches as f64,
            submits: s.submits as f64,
            record_ms: s.record_ms,
            submit_ms: s.submit_ms,
            finish_ms: s.finish_ms,
        })
    }

    fn profile_report(&self) -> Option<String> {
        let p = self.gpu.profile_take().filter(|p| p.runs > 0)?;
        let mut table = crate::bench::time_table(
            "device time by dispatch (each counts from the timestamp before it: its barrier and launch gap with it)",
            p.runs,
            &p.rows,
        );
        if p.untimed > 0 {
            table += &format!(
                "\n  ({} dispatches past the {} timestamps of a run were not timed)",
                p.untimed,
                fastslow_kernels_wgsl::gpu::PROFILE_QUERIES
            );
        }
        Some(table)
    }

    fn gather_rows(
        &self,
        src: &WgpuTensor,
        rows: &[usize],
        dst: &mut WgpuTensor,
        dst_row: usize,
    ) -> Result<()> {
        check::gather_rows(src, rows, dst, dst_row)?;

        Ok(ops::gather_rows(&self.gpu, &src.t, rows, &dst.t, dst_row)?)
    }

    fn add(&self, x: &mut WgpuTensor, y: &WgpuTensor) -> Result<()> {
        check::same("add", x, y)?;
        Ok(ops::add(&self.gpu, &x.t, &y.t)?)
    }

    fn rmsnorm(
        &self,
        x: &WgpuTensor,
        w: &WgpuTensor,
        eps: f32,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::rmsnorm(x, w, out)?;
        Ok(ops::rmsnorm(&self.gpu, &x.t, &w.t, eps, &out.t)?)
    }

    fn linear(
        &self,
        x: &WgpuTensor,
        w: &WgpuTensor,
        bias: Option<&WgpuTensor>,
        act: Act,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::linear(x, w, bias, out)?;
        Ok(ops::linear(
            &self.gpu,
            &x.t,
            &w.t,
            bias.map(|b| &b.t),
            act_code(act),
            &out.t,
        )?)
    }

    fn swiglu(&self, x: &WgpuTensor, gate_up: &WgpuTensor, out: &mut WgpuTensor) -> Result<()> {
        check::swiglu(x, gate_up, out)?;
        Ok(ops::swiglu(&self.gpu, &x.t, &gate_up.t, &out.t)?)
    }

    fn linear_residual(
        &self,
        x: &WgpuTensor,
        w: &WgpuTensor,
        residual: &mut WgpuTensor,
    ) -> Result<()> {
        check::linear(x, w, None, residual)?;
        Ok(ops::linear_residual(&self.gpu, &x.t, &w.t, &residual.t)?)
    }

    /// Up to 16 rows the norm goes inside the skinny projection.
    fn rmsnorm_linear(
        &self,
        x: &WgpuTensor,
        norm: &WgpuTensor,
        eps: f32,
        w: &WgpuTensor,
        normed: &mut WgpuTensor,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::rmsnorm(x, norm, normed)?;
        check::linear(x, w, None, out)?;
        if x.rows() > ops::SKINNY_MAX_TOKENS {
            self.rmsnorm(x, norm, eps, normed)?;
            return self.linear(normed, w, None, Act::None, out);
        }
        Ok(ops::rmsnorm_linear(
            &self.gpu, &x.t, &norm.t, eps, &w.t, &out.t,
        )?)
    }

    fn rmsnorm_swiglu(
        &self,
        x: &WgpuTensor,
        norm: &WgpuTensor,
        eps: f32,
        gate_up: &WgpuTensor,
        normed: &mut WgpuTensor,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::rmsnorm(x, norm, normed)?;
        check::swiglu(x, gate_up, out)?;
        if x.rows() > ops::SKINNY_MAX_TOKENS {
            self.rmsnorm(x, norm, eps, normed)?;
            return self.swiglu(normed, gate_up, out);
        }
        Ok(ops::rmsnorm_swiglu(
            &self.gpu, &x.t, &norm.t, eps, &gate_up.t, &out.t,
        )?)
    }

    fn rope_kv_append(
        &self,
        qkv: &mut WgpuTensor,
        shape: AttnShape,
        rope: &Rope,
        kv: &WgpuKv,
        layer: usize,
        start: usize,
    ) -> Result<()> {
        check::rope_kv_append(qkv, shape, kv.shape, layer, start)?;
        self.with_inv_freq(rope, |table| {
            Ok(ops::rope_kv_append(
                &self.gpu,
                &qkv.t,
                geom(shape),
                table,
                kv.layer(layer),
                start,
            )?)
        })
    }

    fn causal_attention(
        &self,
        qkv: &WgpuTensor,
        shape: AttnShape,
        kv: &WgpuKv,
        layer: usize,
        start: usize,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::causal_attention(qkv, shape, kv.shape, layer, start, out)?;
        let scratch = kv.scratch_for(&self.gpu, shape)?;
        Ok(ops::causal_attention(
            &self.gpu,
            &qkv.t,
            geom(shape),
            kv.layer(layer),
            start,
            scratch.as_ref(),
            &out.t,
        )?)
    }

    fn expert_attention(
        &self,
        qkv: &WgpuTensor,
        shape: AttnShape,
        kv: &WgpuKv,
        layer: usize,
        n_visible: &Buf,
        out: &mut WgpuTensor,
    ) -> Result<()> {
        check::expert_attention(qkv, shape, kv.shape, layer, out)?;
        if qkv.t.rows > ops::EXPERT_MAX_QUERIES {
            return Err(shape_err(
                "expert_attention",
                format!(
                    "{} query rows, at most {}",
                    qkv.t.rows,
                    ops::EXPERT_MAX_QUERIES
                ),
            ));
        }
        let scratch = kv.scratch_for(&self.gpu, shape)?;
        Ok(ops::expert_attention(
            &self.gpu,
            &qkv.t,
            geom(shape),
            kv.layer(layer),
            n_visible,
            scratch.as_ref().unwrap(),
            &out.t,
        )?)
    }
}
