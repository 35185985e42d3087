//! `fastslow._native`: the engine from Python. `Model.load` opens a
//! checkpoint on a backend, `Agent` drives it one 50 ms tick at a time with
//! numpy arrays in and out; the `fastslow` package (python/fastslow)
//! re-exports these and adds the reference CARLA agent and the converter.
//!
//! - Frames are read in place when they are C-contiguous float32; float16
//!   (and strided) frames are converted once. The GIL is released while a
//!   model loads and while an agent ticks, so other Python threads run; the
//!   frame must not be written meanwhile.
//! - Engine errors become `fastslow.InputError`, `LoadError` or
//!   `BackendError` (all `FastslowError`) with the engine's message.
//! - An agent serializes its own calls with a mutex taken with the GIL
//!   released, so sharing one between threads is safe (not parallel).

use fastslow::agent::{AgentConfig, Completion, EgoState, Execution, JobOutcome, Mode, TickOutput};
use fastslow::synth::Preset;
use fastslow::EngineError;
use fastslow_capi::handle::{token_ids, BackendKind, DynAgent, DynModel, ErrorKind};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};

create_exception!(
    fastslow,
    FastslowError,
    PyException,
    "Base class of the engine's errors; the message is the engine's."
);
create_exception!(
    fastslow,
    InputError,
    FastslowError,
    "Bad arguments or tick input: a token past the vocabulary, a frame of the wrong shape, NaN in the ego state, a tick before an instruction."
);
create_exception!(
    fastslow,
    LoadError,
    FastslowError,
    "An unusable checkpoint: the message names the file, the tensor and the problem (every problem found)."
);
create_exception!(
    fastslow,
    BackendError,
    FastslowError,
    "A device failure: no driver or adapter, out of memory, a failed launch."
);

create_exception!(
    fastslow,
    OutOfMemoryError,
    FastslowError,
    "An allocation the device cannot hold (a KV cache too large for it), refused before it was made; the message gives the bytes needed and free."
);

fn py_err(e: EngineError) -> PyErr {
    let msg = e.to_string();
    match ErrorKind::of(&e) {
        ErrorKind::Input => InputError::new_err(msg),
        ErrorKind::Load => LoadError::new_err(msg),
        ErrorKind::Backend => BackendError::new_err(msg),
        ErrorKind::OutOfMemory => OutOfMemoryError::new_err(msg),
    }
}

fn input_err(msg: impl Into<String>) -> PyErr {
    InputError::new_err(msg.into())
}

/// A model loaded on one backend; any number of agents share it.
#[pyclass(frozen, module = "fastslow", name = "Model")]
struct Model {
    inner: Arc<DynModel>,
}

#[pymethods]
impl Model {
    /// Opens and validates the checkpoint directory `path` (what `fastslow
    /// inspect` checks, every problem reported at once) and uploads it to
    /// `backend`: "cpu", "cuda", "cuda:N" or "wgpu". Raises LoadError for a
    /// bad checkpoint, BackendError when the device cannot be opened.
    #[staticmethod]
    #[pyo3(signature = (path, backend = "cpu"))]
    fn load(py: Python<'_>, path: PathBuf, backend: &str) -> PyResult<Model> {
        let kind: BackendKind = backend.parse().map_err(py_err)?;
        let inner = py.detach(|| DynModel::load(&path, kind)).map_err(py_err)?;
        Ok(Model {
            inner: Arc::new(inner),
        })
    }

    /// A random model of a preset ("tiny" or "llama7b"), built in memory with
    /// the weights `fastslow synth --preset P --seed S` writes: for tests and
    /// demos (the llama7b preset needs about 30 GB of host memory).
    #[staticmethod]
    #[pyo3(signature = (preset = "tiny", seed = 0, backend = "cpu"))]
    fn synthetic(py: Python<'_>, preset: &str, seed: u64, backend: &str) -> PyResult<Model> {
        let preset: Preset = preset.parse().map_err(input_err)?;
        let kind: BackendKind = backend.parse().map_err(py_err)?;
        let inner = py
            .detach(|| DynModel::synthetic(preset, seed, kind))
            .map_err(py_err)?;
        Ok(Model {
            inner: Arc::new(inner),
        })
    }

    /// "cpu", "cuda", "cuda:N" or "wgpu".
    #[getter]
    fn backend(&self) -> String {
        self.inner.backend().to_string()
    }

    /// The backend's own description of its device.
    #[getter]
    fn device(&self) -> String {
        self.inner.device().to_string()
    }

    /// The checkpoint directory, or the preset it was built from.
    #[getter]
    fn source(&self) -> String {
        self.inner.source().to_string()
    }

    /// Width of a visual token (the backbone's hidden size).
    #[getter]
    fn hidden_size(&self) -> usize {
        self.inner.config().backbone.hidden_size
    }

    /// Visual tokens per frame.
    #[getter]
    fn n_visual(&self) -> usize {
        self.inner.config().expert.n_visual
    }

    /// Waypoints per command.
    #[getter]
    fn n_waypoints(&self) -> usize {
        self.inner.config().expert.n_waypoints
    }

    /// Token ids must be below this.
    #[getter]
    fn vocab_size(&self) -> usize {
        self.inner.config().backbone.vocab_size
    }

    /// Backbone (and expert) layers.
    #[getter]
    fn num_layers(&self) -> usize {
        self.inner.config().backbone.num_hidden_layers
    }

    /// `(n_visual, hidden_size)`: the shape `Agent.tick` takes.
    #[getter]
    fn frame_shape(&self) -> (usize, usize) {
        let c = self.inner.config();
        (c.expert.n_visual, c.backbone.hidden_size)
    }

    /// The backbone's and the expert's configuration as two dicts.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.inner.config();
        let (b, e) = (&c.backbone, &c.expert);
        let backbone = PyDict::new(py);
        backbone.set_item("hidden_size", b.hidden_size)?;
        backbone.set_item("intermediate_size", b.intermediate_size)?;
        backbone.set_item("num_hidden_layers", b.num_hidden_layers)?;
        backbone.set_item("num_attention_heads", b.num_attention_heads)?;
        backbone.set_item("num_key_value_heads", b.num_key_value_heads)?;
        backbone.set_item("head_dim", b.head_dim)?;
        backbone.set_item("rms_norm_eps", b.rms_norm_eps)?;
        backbone.set_item("rope_theta", b.rope_theta)?;
        backbone.set_item("rope_linear_factor", b.rope_linear_factor)?;
        backbone.set_item("vocab_size", b.vocab_size)?;
        backbone.set_item("max_position_embeddings", b.max_position_embeddings)?;
        let expert = PyDict::new(py);
        expert.set_item("layers", e.layers)?;
        expert.set_item("d_model", e.d_model)?;
        expert.set_item("d_ff", e.d_ff)?;
        expert.set_item("heads", e.heads)?;
        expert.set_item("kv_heads", e.kv_heads)?;
        expert.set_item("head_dim", e.head_dim)?;
        expert.set_item("n_waypoints", e.n_waypoints)?;
        expert.set_item("n_visual", e.n_visual)?;
        expert.set_item("state_dim", e.state_dim)?;
        expert.set_item("rms_norm_eps", e.rms_norm_eps)?;
        let out = PyDict::new(py);
        out.set_item("backbone", backbone)?;
        out.set_item("expert", expert)?;
        Ok(out)
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        format!(
            "Model(source={:?}, backend={:?}, layers={}, hidden={}, frame_shape=({}, {}))",
            self.inner.source(),
            self.inner.backend().to_string(),
            c.backbone.num_hidden_layers,
            c.backbone.hidden_size,
            c.expert.n_visual,
            c.backbone.hidden_size
        )
    }
}

/// Wall-clock milliseconds per stage of one tick; `None` where a stage did not run.
#[pyclass(frozen, get_all, module = "fastslow", name = "StageTimes")]
#[derive(Clone)]
struct StageTimes {
    /// The action expert (fast system).
    expert_ms: Option<f64>,
    /// Appending the frame to the cache (in `sync` execution; async work is in `completed`).
    append_ms: Option<f64>,
    /// Rebuilding the cache.
    rebuild_ms: Option<f64>,
    /// Legacy full recompute.
    recompute_ms: Option<f64>,
    /// The LMDrive heads after the backbone.
    heads_ms: Option<f64>,
    /// The whole `tick` call.
    total_ms: f64,
}

#[pymethods]
impl StageTimes {
    /// The stages as a dict (stages that did not run are left out).
    fn as_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (k, v) in [
            ("expert_ms", self.expert_ms),
            ("append_ms", self.append_ms),
            ("rebuild_ms", self.rebuild_ms),
            ("recompute_ms", self.recompute_ms),
            ("heads_ms", self.heads_ms),
        ] {
            if let Some(v) = v {
                d.set_item(k, v)?;
            }
        }
        d.set_item("total_ms", self.total_ms)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let f = |v: Option<f64>| v.map_or("None".to_string(), |v| format!("{v:.3}"));
        format!(
            "StageTimes(expert_ms={}, append_ms={}, rebuild_ms={}, recompute_ms={}, heads_ms={}, total_ms={:.3})",
            f(self.expert_ms),
            f(self.append_ms),
            f(self.rebuild_ms),
            f(self.recompute_ms),
            f(self.heads_ms),
            self.total_ms
        )
    }
}

/// A slow-system job that finished (reported by the tick that learned of it).
#[pyclass(frozen, get_all, module = "fastslow", name = "Completion")]
#[derive(Clone)]
struct PyCompletion {
    /// "append", "rebuild(notice)", "recompute", ...
    work: String,
    /// The tick that scheduled it.
    scheduled_tick: u64,
    /// "published", "failed", "skipped" or "discarded".
    outcome: String,
    /// The cache version it published (outcome "published").
    version: Option<u64>,
    /// Why it failed (outcome "failed").
    error: Option<String>,
    /// Its backbone work and its heads (ms).
    work_ms: f64,
    heads_ms: Option<f64>,
    /// From its scheduling to its start, and to its end (ms).
    queued_ms: f64,
    turnaround_ms: f64,
}

#[pymethods]
impl PyCompletion {
    fn __repr__(&self) -> String {
        format!(
            "Completion(work={:?}, scheduled_tick={}, outcome={:?}, work_ms={:.3}, turnaround_ms={:.3})",
            self.work, self.scheduled_tick, self.outcome, self.work_ms, self.turnaround_ms
        )
    }
}

impl From<&Completion> for PyCompletion {
    fn from(c: &Completion) -> PyCompletion {
        let (outcome, version, error) = match &c.outcome {
            JobOutcome::Published(v) => ("published", Some(*v), None),
            JobOutcome::Failed(e) => ("failed", None, Some(e.clone())),
            JobOutcome::Skipped => ("skipped", None, None),
            JobOutcome::Discarded => ("discarded", None, None),
        };
        PyCompletion {
            work: c.work.to_string(),
            scheduled_tick: c.scheduled_tick,
            outcome: outcome.into(),
            version,
            error,
            work_ms: c.work_ms,
            heads_ms: c.heads_ms,
            queued_ms: c.queued_ms,
            turnaround_ms: c.turnaround_ms,
        }
    }
}

/// What one tick produced: the command and everything about how fresh it is.
#[pyclass(frozen, get_all, module = "fastslow", name = "TickOutput")]
struct PyTickOutput {
    /// The agent's tick counter (0 at the first tick after creation or reset).
    tick: u64,
    /// The command: float32 array (n_waypoints, 2), (x, y) in metres, ego frame.
    waypoints: Py<PyAny>,
    /// Computed at this tick (False: replayed from an earlier tick).
    fresh: bool,
    /// The slow work this tick scheduled: "-", "append", "rebuild(instruction)", "recompute", ...
    slow: String,
    /// Frames the computation behind this command saw.
    visible_frames: usize,
    /// Ticks between the newest frame behind this command and now.
    staleness_ticks: u64,
    /// The same age in wall-clock milliseconds.
    staleness_ms: f64,
    /// The tick whose input the command was computed from (None: no command yet).
    command_tick: Option<u64>,
    /// Wall-clock age of the command at the end of this tick (ms).
    command_age_ms: f64,
    /// `end_predictor`'s episode-end probability, where a backbone result arrived this tick.
    end_prob: Option<f32>,
    /// `waypoints_predictor`'s float32 (5, 2) waypoints, where a backbone result arrived.
    backbone_waypoints: Option<Py<PyAny>>,
    /// Version of the cache state behind the command.
    snapshot_version: u64,
    /// Measured latency of this tick (ms).
    latency_ms: f64,
    /// `latency_ms` above the agent's `deadline_ms`.
    deadline_missed: bool,
    /// Slow-system work was queued or running while the expert ran (async execution).
    slow_busy: bool,
    /// Slow-system jobs that finished since the last tick.
    completed: Vec<PyCompletion>,
    /// The last slow-system failure, until a rebuild succeeds (None: healthy).
    degraded: Option<String>,
    /// Per-stage wall-clock times.
    times: StageTimes,
}

#[pymethods]
impl PyTickOutput {
    fn __repr__(&self) -> String {
        format!(
            "TickOutput(tick={}, fresh={}, slow={:?}, visible_frames={}, staleness_ticks={}, latency_ms={:.3})",
            self.tick,
            py_bool(self.fresh),
            self.slow,
            self.visible_frames,
            self.staleness_ticks,
            self.latency_ms
        )
    }
}

fn py_bool(b: bool) -> &'static str {
    if b {
        "True"
    } else {
        "False"
    }
}

fn waypoints_array<'py>(py: Python<'py>, w: &[[f32; 2]]) -> PyResult<Py<PyAny>> {
    let flat: Vec<f32> = w.iter().flatten().copied().collect();
    Ok(PyArray1::from_vec(py, flat)
        .reshape([w.len(), 2])?
        .into_any()
        .unbind())
}

fn tick_output(py: Python<'_>, out: TickOutput) -> PyResult<PyTickOutput> {
    let t = out.times;
    Ok(PyTickOutput {
        tick: out.tick,
        waypoints: waypoints_array(py, &out.waypoints)?,
        fresh: out.fresh,
        slow: out.slow.to_string(),
        visible_frames: out.visible_frames,
        staleness_ticks: out.staleness_ticks,
        staleness_ms: out.staleness_ms,
        command_tick: out.command_tick,
        command_age_ms: out.command_age_ms,
        end_prob: out.end_prob,
        backbone_waypoints: out
            .backbone_waypoints
            .map(|w| waypoints_array(py, &w))
            .transpose()?,
        snapshot_version: out.snapshot_version,
        latency_ms: out.latency_ms,
        deadline_missed: out.deadline_missed,
        slow_busy: out.slow_busy,
        completed: out.completed.iter().map(PyCompletion::from).collect(),
        degraded: out.degraded,
        times: StageTimes {
            expert_ms: t.expert_ms,
            append_ms: t.append_ms,
            rebuild_ms: t.rebuild_ms,
            recompute_ms: t.recompute_ms,
            heads_ms: t.heads_ms,
            total_ms: t.total_ms,
        },
    })
}

/// Token ids from a list, tuple or integer numpy array; a str is refused
/// (tokenize it first: LMDrive's LLaMA tokenizer, with the leading BOS).
fn extract_tokens(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<u32>> {
    if obj.is_instance_of::<PyString>() {
        return Err(PyTypeError::new_err(format!(
            "{what}: expected token ids (a sequence of ints), got a str; tokenize it first"
        )));
    }
    let ids: Vec<i64> = obj.extract().map_err(|_| {
        PyTypeError::new_err(format!(
            "{what}: expected token ids (a sequence of ints), got {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default()
        ))
    })?;
    token_ids(what, &ids).map_err(py_err)
}

/// `n` floats from a sequence or a numpy array.
fn extract_floats<const N: usize>(what: &str, obj: &Bound<'_, PyAny>) -> PyResult<[f32; N]> {
    let v: Vec<f32> = obj
        .extract()
        .map_err(|_| PyTypeError::new_err(format!("{what}: expected {N} floats")))?;
    <[f32; N]>::try_from(v.as_slice())
        .map_err(|_| input_err(format!("{what} has {} values, expected {N}", v.len())))
}

/// The frame as f32 values, borrowed where the array allows it.
enum Frame<'py> {
    Borrowed(numpy::PyReadonlyArrayDyn<'py, f32>),
    Owned(Vec<f32>),
}

impl Frame<'_> {
    fn values(&self) -> &[f32] {
        match self {
            Frame::Borrowed(a) => a.as_slice().expect("checked C-contiguous"),
            Frame::Owned(v) => v,
        }
    }
}

fn extract_frame<'py>(obj: &Bound<'py, PyAny>, shape: (usize, usize)) -> PyResult<Frame<'py>> {
    let arr = obj.cast::<PyUntypedArray>().map_err(|_| {
        PyTypeError::new_err(format!(
            "frame_tokens: expected a numpy array of shape {shape:?} (float32 or float16), got {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_default()
        ))
    })?;
    let dims = arr.shape();
    let ok = dims == [shape.0, shape.1] || dims == [shape.0 * shape.1];
    if !ok {
        return Err(input_err(format!(
            "frame_tokens has shape {dims:?}, expected ({}, {}) ({} visual tokens x hidden {})",
            shape.0, shape.1, shape.0, shape.1
        )));
    }
    if let Ok(a) = arr.cast::<PyArrayDyn<f32>>() {
        let ro = a
            .try_readonly()
            .map_err(|e| input_err(format!("frame_tokens: {e}")))?;
        // `as_slice` also accepts Fortran order, whose memory is not row-major.
        if a.is_c_contiguous() && ro.as_slice().is_ok() {
            return Ok(Frame::Borrowed(ro));
        }
        return Ok(Frame::Owned(ro.as_array().iter().copied().collect()));
    }
    if let Ok(a) = arr.cast::<PyArrayDyn<half::f16>>() {
        let ro = a
            .try_readonly()
            .map_err(|e| input_err(format!("frame_tokens: {e}")))?;
        return Ok(Frame::Owned(
            ro.as_array().iter().map(|v| v.to_f32()).collect(),
        ));
    }
    Err(PyTypeError::new_err(format!(
        "frame_tokens: dtype {} is not supported (float32 or float16)",
        arr.dtype()
    )))
}

/// Agent(model, k=4, mode="fastslow", execution="async", *, window_cap=40,
/// keep_on_cap=20, end_threshold=0.75, max_instruction_tokens=64,
/// max_notice_tokens=32, visible_lag_frames=0, replay_period=2, deadline_ms=50.0)
///
/// One agent: its own KV cache and schedule on a model.
///
/// mode: "fastslow" (append every k ticks, the expert every tick), "legacy"
/// (LMDrive's agent: full recompute every replay_period ticks, replay
/// between) or "frameskip" (the expert at the legacy cadence).
/// execution: "async" (the slow system on a worker thread; ticks never
/// wait) or "sync" (its work runs inside the tick that scheduled it, so
/// staleness in fastslow mode is exactly 0..k-1 ticks).
/// window_cap / keep_on_cap: frames the cache holds, and keeps on a rebuild
/// at the cap. end_threshold: end_predictor probability that resets the
/// history. deadline_ms: ticks slower than this report deadline_missed.
///
/// Calls on one agent are serialized (a mutex, taken with the GIL
/// released); ticks and loads release the GIL.
#[pyclass(frozen, module = "fastslow", name = "Agent")]
struct PyAgent {
    inner: Mutex<DynAgent>,
    model: Py<Model>,
    frame_shape: (usize, usize),
    n_waypoints: usize,
}

impl PyAgent {
    fn lock(&self) -> PyResult<MutexGuard<'_, DynAgent>> {
        self.inner.lock().map_err(|_| {
            FastslowError::new_err(
                "this agent panicked in an earlier call and cannot be used; make a new one",
            )
        })
    }
}

#[pymethods]
impl PyAgent {
    /// A new agent on `model` (see the class documentation).
    #[new]
    #[pyo3(signature = (
        model, k = 4, mode = "fastslow", execution = "async", *,
        window_cap = 40, keep_on_cap = 20, end_threshold = 0.75,
        max_instruction_tokens = 64, max_notice_tokens = 32,
        visible_lag_frames = 0, replay_period = 2, deadline_ms = 50.0
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: Bound<'_, Model>,
        k: usize,
        mode: &str,
        execution: &str,
        window_cap: usize,
        keep_on_cap: usize,
        end_threshold: f32,
        max_instruction_tokens: usize,
        max_notice_tokens: usize,
        visible_lag_frames: usize,
        replay_period: usize,
        deadline_ms: f64,
    ) -> PyResult<PyAgent> {
        let cfg = AgentConfig {
            mode: mode.parse::<Mode>().map_err(input_err)?,
            execution: execution.parse::<Execution>().map_err(input_err)?,
            deadline_ms,
            k,
            window_cap,
            keep_on_cap,
            end_threshold,
            max_instruction_tokens,
            max_notice_tokens,
            visible_lag_frames,
            replay_period,
        };
        let m = model.get().inner.clone();
        let agent = py.detach(|| DynAgent::new(&m, cfg)).map_err(py_err)?;
        let c = m.config();
        Ok(PyAgent {
            frame_shape: (c.expert.n_visual, c.backbone.hidden_size),
            n_waypoints: c.expert.n_waypoints,
            inner: Mutex::new(agent),
            model: model.unbind(),
        })
    }

    /// The model this agent runs on.
    #[getter]
    fn model(&self, py: Python<'_>) -> Py<Model> {
        self.model.clone_ref(py)
    }

    /// The agent's configuration as a dict.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.lock()?.config().clone();
        let d = PyDict::new(py);
        d.set_item("mode", c.mode.to_string())?;
        d.set_item("execution", c.execution.to_string())?;
        d.set_item("k", c.k)?;
        d.set_item("window_cap", c.window_cap)?;
        d.set_item("keep_on_cap", c.keep_on_cap)?;
        d.set_item("end_threshold", c.end_threshold)?;
        d.set_item("max_instruction_tokens", c.max_instruction_tokens)?;
        d.set_item("max_notice_tokens", c.max_notice_tokens)?;
        d.set_item("visible_lag_frames", c.visible_lag_frames)?;
        d.set_item("replay_period", c.replay_period)?;
        d.set_item("deadline_ms", c.deadline_ms)?;
        Ok(d)
    }

    #[getter]
    fn mode(&self) -> PyResult<String> {
        Ok(self.lock()?.config().mode.to_string())
    }

    #[getter]
    fn execution(&self) -> PyResult<String> {
        Ok(self.lock()?.config().execution.to_string())
    }

    #[getter]
    fn k(&self) -> PyResult<usize> {
        Ok(self.lock()?.config().k)
    }

    /// Slow-system work is queued or running now (always False in sync execution).
    #[getter]
    fn slow_busy(&self, py: Python<'_>) -> PyResult<bool> {
        py.detach(|| Ok(self.lock()?.slow_busy()))
    }

    /// The last slow-system failure, until a rebuild succeeds (None: healthy).
    #[getter]
    fn degraded(&self, py: Python<'_>) -> PyResult<Option<String>> {
        py.detach(|| Ok(self.lock()?.degraded()))
    }

    /// A new instruction (token ids with the leading BOS): the history is
    /// dropped and the cache rebuilt at the next tick.
    fn set_instruction(&self, py: Python<'_>, token_ids: &Bound<'_, PyAny>) -> PyResult<()> {
        let ids = extract_tokens("instruction", token_ids)?;
        py.detach(|| self.lock()?.set_instruction(&ids).map_err(py_err))
    }

    /// A runtime notice (token ids), inserted after the frames seen so far;
    /// the cache is rebuilt at the next tick.
    fn notice(&self, py: Python<'_>, token_ids: &Bound<'_, PyAny>) -> PyResult<()> {
        let ids = extract_tokens("notice", token_ids)?;
        py.detach(|| self.lock()?.notice(&ids).map_err(py_err))
    }

    /// A new episode: instruction, history, cache and tick count cleared
    /// (queued async work dropped); set an instruction before the next tick.
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| {
            self.lock()?.reset();
            Ok(())
        })
    }

    /// Between ticks (GIL released), after a tick's output is used: records
    /// the next expert tick ahead where the backend does that (wgpu with
    /// `FASTSLOW_WGPU_RECORD_AHEAD=1`); nothing elsewhere. Optional: a tick
    /// not prepared runs as usual.
    fn prepare(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.lock()?.prepare().map_err(py_err))
    }

    /// Blocks (GIL released) until the slow system has nothing queued or
    /// running; its results are taken by the next tick.
    fn wait_slow_idle(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| {
            self.lock()?.wait_slow_idle();
            Ok(())
        })
    }

    /// One 50 ms tick.
    ///
    /// frame_tokens: the current frame's visual tokens (LMDrive's `llm_proj`
    /// output), a numpy array of shape (n_visual, hidden) or (n_visual *
    /// hidden,), float32 (read in place when C-contiguous) or float16.
    /// speed: m/s. target: the target point (x, y) in the ego frame.
    /// control: the previous command (steer, throttle, brake).
    /// prev_waypoints: (n_waypoints, 2) to teacher-force the expert's state;
    /// None feeds back the agent's own previous waypoints.
    #[pyo3(signature = (frame_tokens, speed = 0.0, target = None, control = None, prev_waypoints = None))]
    fn tick(
        &self,
        py: Python<'_>,
        frame_tokens: &Bound<'_, PyAny>,
        speed: f32,
        target: Option<&Bound<'_, PyAny>>,
        control: Option<&Bound<'_, PyAny>>,
        prev_waypoints: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyTickOutput> {
        let frame = extract_frame(frame_tokens, self.frame_shape)?;
        let target = target
            .map(|t| extract_floats::<2>("target", t))
            .transpose()?
            .unwrap_or([0.0; 2]);
        let control = control
            .map(|c| extract_floats::<3>("control", c))
            .transpose()?
            .unwrap_or([0.0; 3]);
        let prev_waypoints = match prev_waypoints {
            None => None,
            Some(p) => {
                let v: Vec<Vec<f32>> = p.extract().map_err(|_| {
                    PyTypeError::new_err("prev_waypoints: expected (n_waypoints, 2) floats")
                })?;
                if v.len() != self.n_waypoints || v.iter().any(|w| w.len() != 2) {
                    return Err(input_err(format!(
                        "prev_waypoints must have shape ({}, 2)",
                        self.n_waypoints
                    )));
                }
                Some(v.iter().map(|w| [w[0], w[1]]).collect())
            }
        };
        let ego = EgoState {
            prev_waypoints,
            control,
            speed,
            target,
        };
        let values = frame.values();
        let out = py.detach(|| self.lock()?.tick(values, &ego).map_err(py_err))?;
        drop(frame);
        tick_output(py, out)
    }

    fn __repr__(&self) -> PyResult<String> {
        let c = self.lock()?.config().clone();
        Ok(format!(
            "Agent(mode={:?}, execution={:?}, k={}, window_cap={})",
            c.mode.to_string(),
            c.execution.to_string(),
            c.k,
            c.window_cap
        ))
    }
}

/// Validates a checkpoint directory as `fastslow inspect` does and returns
/// its configuration and sizes; raises LoadError listing every problem.
#[pyfunction]
fn inspect<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let ck = py
        .detach(|| fastslow::Checkpoint::open(&path))
        .map_err(|e| py_err(e.into()))?;
    let [(bn, bp, bb), (en, ep, eb)] = ck.sizes();
    let d = PyDict::new(py);
    let part = |n: usize, p: usize, b: usize| -> PyResult<Bound<'py, PyDict>> {
        let x = PyDict::new(py);
        x.set_item("tensors", n)?;
        x.set_item("parameters", p)?;
        x.set_item("bytes", b)?;
        Ok(x)
    };
    d.set_item("backbone", part(bn, bp, bb)?)?;
    d.set_item("expert", part(en, ep, eb)?)?;
    d.set_item("backbone_files", ck.backbone.files().len())?;
    d.set_item("hidden_size", ck.config.backbone.hidden_size)?;
    d.set_item("num_layers", ck.config.backbone.num_hidden_layers)?;
    d.set_item("vocab_size", ck.config.backbone.vocab_size)?;
    Ok(d)
}

/// The engine from Python: Model, Agent, TickOutput and the engine's errors.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<Model>()?;
    m.add_class::<PyAgent>()?;
    m.add_class::<PyTickOutput>()?;
    m.add_class::<StageTimes>()?;
    m.add_class::<PyCompletion>()?;
    m.add_function(wrap_pyfunction!(inspect, m)?)?;
    m.add("FastslowError", py.get_type::<FastslowError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("LoadError", py.get_type::<LoadError>())?;
    m.add("BackendError", py.get_type::<BackendError>())?;
    m.add("OutOfMemoryError", py.get_type::<OutOfMemoryError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
