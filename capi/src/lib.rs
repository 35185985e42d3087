//! fastslow from C and C++: the `extern "C"` functions of `libfastslow_capi`
//! and their header `include/fastslow.h` (generated from this file by
//! cbindgen; `capi/tests/header.rs` checks it is current and rewrites it with
//! `FASTSLOW_BLESS=1`).
//!
//! Conventions of the ABI:
//! - Every function returns a status (`FASTSLOW_OK` = 0, or a `FASTSLOW_ERR_*`
//!   code) and writes its results through pointers the caller owns.
//! - `fastslow_last_error()` gives the message of the last call on the calling
//!   thread (empty after a success), the engine's own text.
//! - No panic crosses the boundary: one is caught and reported as
//!   `FASTSLOW_ERR_PANIC`; an agent that panicked mid-tick refuses further calls.
//! - Handles are opaque; a model may be freed while agents made from it live
//!   (they keep it). An agent serializes its own calls (a mutex), so using one
//!   from several threads is safe but not parallel.
//!
//! The backend-erased handles behind these functions, shared with the Python
//! package, are in [`handle`].

pub mod handle;

use fastslow::agent::{AgentConfig, EgoState, Execution, Mode, SlowWork, TickOutput};
use handle::{BackendKind, DynAgent, DynModel, ErrorKind};
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Mutex;

/// The version of this ABI: bumped whenever a struct or a signature changes.
pub const FASTSLOW_ABI_VERSION: u32 = 1;

/// A status returned by every function.
pub type FastslowStatus = i32;
/// Success.
pub const FASTSLOW_OK: FastslowStatus = 0;
/// Bad arguments: a NULL pointer, a buffer too small, a frame of the wrong
/// length, a token past the vocabulary, a tick before an instruction.
pub const FASTSLOW_ERR_INPUT: FastslowStatus = 1;
/// An unusable checkpoint: the message names the file, the tensor and the problem.
pub const FASTSLOW_ERR_LOAD: FastslowStatus = 2;
/// A device failure (no driver, out of memory, a failed launch).
pub const FASTSLOW_ERR_BACKEND: FastslowStatus = 3;
/// A bug inside the engine, caught at the boundary.
pub const FASTSLOW_ERR_PANIC: FastslowStatus = 4;
/// An allocation the device cannot hold (a KV cache too large for it),
/// refused before it was made: the message gives the bytes needed and free.
pub const FASTSLOW_ERR_OUT_OF_MEMORY: FastslowStatus = 5;

/// `FastslowAgentConfig.mode`: the paper's schedule (append every K ticks, expert every tick).
pub const FASTSLOW_MODE_FASTSLOW: u32 = 0;
/// `FastslowAgentConfig.mode`: LMDrive's agent (full recompute every second tick, replay between).
pub const FASTSLOW_MODE_LEGACY: u32 = 1;
/// `FastslowAgentConfig.mode`: the expert at the legacy 10 Hz cadence.
pub const FASTSLOW_MODE_FRAMESKIP: u32 = 2;

/// `FastslowAgentConfig.execution`: the slow system's work runs inside the tick that scheduled it.
pub const FASTSLOW_EXECUTION_SYNC: u32 = 0;
/// `FastslowAgentConfig.execution`: the slow system runs on a worker thread; ticks never wait.
pub const FASTSLOW_EXECUTION_ASYNC: u32 = 1;

/// `FastslowTickInfo.slow`: the slow system did nothing this tick.
pub const FASTSLOW_SLOW_NONE: u32 = 0;
/// `FastslowTickInfo.slow`: the current frame was appended to the cache.
pub const FASTSLOW_SLOW_APPEND: u32 = 1;
/// `FastslowTickInfo.slow`: the cache was rebuilt (`slow_reason` says why).
pub const FASTSLOW_SLOW_REBUILD: u32 = 2;
/// `FastslowTickInfo.slow`: legacy full recompute.
pub const FASTSLOW_SLOW_RECOMPUTE: u32 = 3;

/// `FastslowTickInfo.slow_reason`: none.
pub const FASTSLOW_REASON_NONE: u32 = 0;
/// `FastslowTickInfo.slow_reason`: a new instruction.
pub const FASTSLOW_REASON_INSTRUCTION: u32 = 1;
/// `FastslowTickInfo.slow_reason`: a notice arrived.
pub const FASTSLOW_REASON_NOTICE: u32 = 2;
/// `FastslowTickInfo.slow_reason`: `end_predictor` declared an episode end.
pub const FASTSLOW_REASON_EPISODE_END: u32 = 3;
/// `FastslowTickInfo.slow_reason`: the cache reached its window cap.
pub const FASTSLOW_REASON_WINDOW_CAP: u32 = 4;
/// `FastslowTickInfo.slow_reason`: an earlier slow-system job failed; rebuilt from the history.
pub const FASTSLOW_REASON_RETRY: u32 = 5;
/// `FastslowTickInfo.slow_reason`: a reason this header does not know yet.
pub const FASTSLOW_REASON_OTHER: u32 = 255;

/// A loaded model (opaque).
pub struct FastslowModel {
    inner: DynModel,
}

/// An agent: one cache and one schedule on a model (opaque).
pub struct FastslowAgent {
    inner: Mutex<DynAgent>,
}

/// The geometry of a loaded model.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct FastslowModelInfo {
    /// Width of a visual token (the backbone's hidden size).
    pub hidden_size: usize,
    /// Visual tokens per frame.
    pub n_visual: usize,
    /// Floats of one frame: `n_visual * hidden_size`.
    pub frame_len: usize,
    /// Waypoints per command; a tick writes `2 * n_waypoints` floats.
    pub n_waypoints: usize,
    /// Token ids must be below this.
    pub vocab_size: usize,
    /// Backbone layers (and expert layers).
    pub layers: usize,
}

/// The agent's schedule. Start from `fastslow_agent_config_default`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct FastslowAgentConfig {
    /// `FASTSLOW_MODE_*`.
    pub mode: u32,
    /// `FASTSLOW_EXECUTION_*`.
    pub execution: u32,
    /// Ticks between cache appends (K).
    pub k: u32,
    /// Frames the cache holds before a rebuild (the training window).
    pub window_cap: u32,
    /// Frames kept (the current one included) on a window-cap rebuild.
    pub keep_on_cap: u32,
    /// `end_predictor` probability above which the history resets.
    pub end_threshold: f32,
    /// Longest instruction accepted (tokens).
    pub max_instruction_tokens: u32,
    /// Longest notice accepted (tokens).
    pub max_notice_tokens: u32,
    /// Open-loop staleness protocol: the expert sees the cache only up to
    /// this many frames back (0 in deployment).
    pub visible_lag_frames: u32,
    /// Legacy and frameskip compute every this many ticks and replay between.
    pub replay_period: u32,
    /// A tick slower than this (ms) reports `deadline_missed`.
    pub deadline_ms: f64,
}

/// What the vehicle reports at a tick.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct FastslowEgo {
    /// Speed in m/s.
    pub speed: f32,
    /// Target point (x, y) in the ego frame.
    pub target: [f32; 2],
    /// The previous command: steer, throttle, brake.
    pub control: [f32; 3],
    /// NULL: the agent feeds back its own previous waypoints; otherwise
    /// `2 * n_waypoints` floats (teacher forcing).
    pub prev_waypoints: *const f32,
}

/// What a tick did, besides its waypoints.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct FastslowTickInfo {
    /// The agent's tick counter (0 at the first tick after create or reset).
    pub tick: u64,
    /// Computed at this tick (false: replayed from an earlier tick).
    pub fresh: bool,
    /// `FASTSLOW_SLOW_*`: the slow work this tick scheduled (in sync execution, also did).
    pub slow: u32,
    /// `FASTSLOW_REASON_*`: why it rebuilt or recomputed.
    pub slow_reason: u32,
    /// Frames the computation behind this command saw.
    pub visible_frames: u64,
    /// Ticks between the newest frame behind this command and now.
    pub staleness_ticks: u64,
    /// The same age in wall-clock milliseconds.
    pub staleness_ms: f64,
    /// The tick whose input the command was computed from; -1: no command yet
    /// (the waypoints are zeros: stand still).
    pub command_tick: i64,
    /// Wall-clock age of the command at the end of this tick (ms).
    pub command_age_ms: f64,
    /// `end_predictor` probability; NaN where no backbone result arrived this tick.
    pub end_prob: f32,
    /// Whether `backbone_waypoints` holds `waypoints_predictor`'s output.
    pub has_backbone_waypoints: bool,
    /// `waypoints_predictor`'s 5 (x, y) waypoints where a backbone result arrived this tick.
    pub backbone_waypoints: [f32; 10],
    /// Version of the cache state behind the command.
    pub snapshot_version: u64,
    /// Measured latency of this tick (ms).
    pub latency_ms: f64,
    /// `latency_ms` above the configured `deadline_ms`.
    pub deadline_missed: bool,
    /// Slow-system work was queued or running while the expert ran (async execution).
    pub slow_busy: bool,
    /// Slow-system jobs that finished since the last tick.
    pub completed: u32,
    /// The agent is degraded (a slow-system job failed; `fastslow_agent_degraded` says why).
    pub degraded: bool,
    /// Milliseconds per stage; NaN where the stage did not run this tick.
    pub expert_ms: f64,
    pub append_ms: f64,
    pub rebuild_ms: f64,
    pub recompute_ms: f64,
    pub heads_ms: f64,
    /// The whole tick, in milliseconds.
    pub total_ms: f64,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
    static DEGRADED: RefCell<CString> = RefCell::new(CString::default());
}

fn c_string(msg: &str) -> CString {
    CString::new(msg.replace('\0', "\\0")).expect("NULs replaced")
}

fn set_last_error(msg: &str) {
    LAST_ERROR.with(|e| *e.borrow_mut() = c_string(msg));
}

/// A failed call: its status and message.
struct Failure(FastslowStatus, String);

impl From<fastslow::EngineError> for Failure {
    fn from(e: fastslow::EngineError) -> Failure {
        let status = match ErrorKind::of(&e) {
            ErrorKind::Input => FASTSLOW_ERR_INPUT,
            ErrorKind::Load => FASTSLOW_ERR_LOAD,
            ErrorKind::Backend => FASTSLOW_ERR_BACKEND,
            ErrorKind::OutOfMemory => FASTSLOW_ERR_OUT_OF_MEMORY,
        };
        Failure(status, e.to_string())
    }
}

fn input(msg: impl Into<String>) -> Failure {
    Failure(FASTSLOW_ERR_INPUT, msg.into())
}

/// Runs one call: clears the last error, catches panics, records a failure.
fn guard(f: impl FnOnce() -> Result<(), Failure>) -> FastslowStatus {
    set_last_error("");
    let outcome = catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown payload".into());
        Err(Failure(
            FASTSLOW_ERR_PANIC,
            format!("internal error (panic): {what}"),
        ))
    });
    match outcome {
        Ok(()) => FASTSLOW_OK,
        Err(Failure(status, msg)) => {
            set_last_error(&msg);
            status
        }
    }
}

/// A required pointer argument.
unsafe fn non_null<'a, T>(p: *const T, what: &str) -> Result<&'a T, Failure> {
    p.as_ref().ok_or_else(|| input(format!("`{what}` is NULL")))
}

/// `len` values at `p` (NULL is allowed only for an empty slice).
unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T], Failure> {
    if len == 0 {
        Ok(&[])
    } else if p.is_null() {
        Err(input(format!("`{what}` is NULL but its length is {len}")))
    } else {
        Ok(std::slice::from_raw_parts(p, len))
    }
}

unsafe fn c_str<'a>(p: *const c_char, what: &str) -> Result<&'a str, Failure> {
    let p = non_null(p, what)?;
    CStr::from_ptr(p)
        .to_str()
        .map_err(|_| input(format!("`{what}` is not UTF-8")))
}

fn agent_lock(agent: &FastslowAgent) -> Result<std::sync::MutexGuard<'_, DynAgent>, Failure> {
    agent.inner.lock().map_err(|_| {
        Failure(
            FASTSLOW_ERR_PANIC,
            "this agent panicked in an earlier call and cannot be used; destroy it".into(),
        )
    })
}

/// The ABI version this library implements (`FASTSLOW_ABI_VERSION` of its header).
#[no_mangle]
pub extern "C" fn fastslow_abi_version() -> u32 {
    FASTSLOW_ABI_VERSION
}

/// The message of the last call on this thread: empty after a success. The
/// pointer stays valid until the next fastslow call on this thread.
#[no_mangle]
pub extern "C" fn fastslow_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Opens and validates the checkpoint directory `path` and uploads it to
/// `backend` ("cpu", "cuda", "cuda:N" or "wgpu"; NULL means "cpu").
///
/// # Safety
/// `path` (and `backend` unless NULL) are NUL-terminated strings; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn fastslow_model_load(
    path: *const c_char,
    backend: *const c_char,
    out: *mut *mut FastslowModel,
) -> FastslowStatus {
    guard(|| {
        let out = out.as_mut().ok_or_else(|| input("`out` is NULL"))?;
        *out = std::ptr::null_mut();
        let path = c_str(path, "path")?;
        let kind: BackendKind = if backend.is_null() {
            BackendKind::Cpu
        } else {
            c_str(backend, "backend")?.parse()?
        };
        let inner = DynModel::load(std::path::Path::new(path), kind)?;
        *out = Box::into_raw(Box::new(FastslowModel { inner }));
        Ok(())
    })
}

/// Frees a model (NULL is ignored). Agents made from it stay usable.
///
/// # Safety
/// `model` comes from `fastslow_model_load` and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn fastslow_model_free(model: *mut FastslowModel) {
    if !model.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(model))));
    }
}

/// The model's geometry.
///
/// # Safety
/// `model` is a live model; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn fastslow_model_info(
    model: *const FastslowModel,
    out: *mut FastslowModelInfo,
) -> FastslowStatus {
    guard(|| {
        let m = &non_null(model, "model")?.inner;
        let out = out.as_mut().ok_or_else(|| input("`out` is NULL"))?;
        let c = m.config();
        *out = FastslowModelInfo {
            hidden_size: c.backbone.hidden_size,
            n_visual: c.expert.n_visual,
            frame_len: m.frame_len(),
            n_waypoints: c.expert.n_waypoints,
            vocab_size: c.backbone.vocab_size,
            layers: c.backbone.num_hidden_layers,
        };
        Ok(())
    })
}

fn to_u32(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

/// Writes the default schedule: the `fastslow` mode, async execution, K = 4,
/// cap 40 keeping 20, end threshold 0.75, 64 instruction and 32 notice
/// tokens, a 50 ms deadline.
///
/// # Safety
/// `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_config_default(
    out: *mut FastslowAgentConfig,
) -> FastslowStatus {
    guard(|| {
        let out = out.as_mut().ok_or_else(|| input("`out` is NULL"))?;
        let d = AgentConfig::default();
        *out = FastslowAgentConfig {
            mode: match d.mode {
                Mode::FastSlow => FASTSLOW_MODE_FASTSLOW,
                Mode::Legacy => FASTSLOW_MODE_LEGACY,
                Mode::FrameSkip => FASTSLOW_MODE_FRAMESKIP,
            },
            // The paper's deployment: the slow system never blocks a tick
            // (the Python package's default too).
            execution: FASTSLOW_EXECUTION_ASYNC,
            k: to_u32(d.k),
            window_cap: to_u32(d.window_cap),
            keep_on_cap: to_u32(d.keep_on_cap),
            end_threshold: d.end_threshold,
            max_instruction_tokens: to_u32(d.max_instruction_tokens),
            max_notice_tokens: to_u32(d.max_notice_tokens),
            visible_lag_frames: to_u32(d.visible_lag_frames),
            replay_period: to_u32(d.replay_period),
            deadline_ms: d.deadline_ms,
        };
        Ok(())
    })
}

fn agent_config(c: &FastslowAgentConfig) -> Result<AgentConfig, Failure> {
    let mode = match c.mode {
        FASTSLOW_MODE_FASTSLOW => Mode::FastSlow,
        FASTSLOW_MODE_LEGACY => Mode::Legacy,
        FASTSLOW_MODE_FRAMESKIP => Mode::FrameSkip,
        other => {
            return Err(input(format!(
                "unknown mode {other} (FASTSLOW_MODE_FASTSLOW, _LEGACY or _FRAMESKIP)"
            )))
        }
    };
    let execution = match c.execution {
        FASTSLOW_EXECUTION_SYNC => Execution::Sync,
        FASTSLOW_EXECUTION_ASYNC => Execution::Async,
        other => {
            return Err(input(format!(
                "unknown execution {other} (FASTSLOW_EXECUTION_SYNC or _ASYNC)"
            )))
        }
    };
    Ok(AgentConfig {
        mode,
        execution,
        deadline_ms: c.deadline_ms,
        k: c.k as usize,
        window_cap: c.window_cap as usize,
        keep_on_cap: c.keep_on_cap as usize,
        end_threshold: c.end_threshold,
        max_instruction_tokens: c.max_instruction_tokens as usize,
        max_notice_tokens: c.max_notice_tokens as usize,
        visible_lag_frames: c.visible_lag_frames as usize,
        replay_period: c.replay_period as usize,
    })
}

/// A new agent on `model` with schedule `config` (NULL: the defaults).
///
/// # Safety
/// `model` is a live model; `config` is NULL or readable; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_create(
    model: *const FastslowModel,
    config: *const FastslowAgentConfig,
    out: *mut *mut FastslowAgent,
) -> FastslowStatus {
    guard(|| {
        let out = out.as_mut().ok_or_else(|| input("`out` is NULL"))?;
        *out = std::ptr::null_mut();
        let m = &non_null(model, "model")?.inner;
        let cfg = match config.as_ref() {
            Some(c) => agent_config(c)?,
            None => AgentConfig::default(),
        };
        let inner = Mutex::new(DynAgent::new(m, cfg)?);
        *out = Box::into_raw(Box::new(FastslowAgent { inner }));
        Ok(())
    })
}

/// Destroys an agent (NULL is ignored).
///
/// # Safety
/// `agent` comes from `fastslow_agent_create` and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_destroy(agent: *mut FastslowAgent) {
    if !agent.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(agent))));
    }
}

/// A new instruction (`n` token ids, with the leading BOS): the history is
/// dropped and the cache rebuilt at the next tick.
///
/// # Safety
/// `agent` is live; `tokens` holds `n` ids.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_set_instruction(
    agent: *mut FastslowAgent,
    tokens: *const u32,
    n: usize,
) -> FastslowStatus {
    guard(|| {
        let a = non_null(agent, "agent")?;
        let tokens = slice(tokens, n, "tokens")?;
        agent_lock(a)?.set_instruction(tokens)?;
        Ok(())
    })
}

/// A runtime notice (`n` token ids), inserted after the frames seen so far;
/// the cache is rebuilt at the next tick.
///
/// # Safety
/// `agent` is live; `tokens` holds `n` ids.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_notice(
    agent: *mut FastslowAgent,
    tokens: *const u32,
    n: usize,
) -> FastslowStatus {
    guard(|| {
        let a = non_null(agent, "agent")?;
        let tokens = slice(tokens, n, "tokens")?;
        agent_lock(a)?.notice(tokens)?;
        Ok(())
    })
}

/// A new episode: instruction, history, cache and tick count are cleared;
/// set an instruction before the next tick.
///
/// # Safety
/// `agent` is live.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_reset(agent: *mut FastslowAgent) -> FastslowStatus {
    guard(|| {
        agent_lock(non_null(agent, "agent")?)?.reset();
        Ok(())
    })
}

/// Between ticks, after a tick's output is used: records the next expert
/// tick ahead where the backend does that (wgpu with
/// `FASTSLOW_WGPU_RECORD_AHEAD=1`), so that the tick's own path is its
/// input writes and one submit; nothing on the other backends. Optional:
/// a tick not prepared runs as usual.
///
/// # Safety
/// `agent` is live.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_prepare(agent: *mut FastslowAgent) -> FastslowStatus {
    guard(|| {
        agent_lock(non_null(agent, "agent")?)?.prepare()?;
        Ok(())
    })
}

/// Blocks until the agent's slow system has nothing queued or running (its
/// results are taken by the next tick); returns at once in sync execution.
///
/// # Safety
/// `agent` is live.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_wait_slow_idle(
    agent: *mut FastslowAgent,
) -> FastslowStatus {
    guard(|| {
        agent_lock(non_null(agent, "agent")?)?.wait_slow_idle();
        Ok(())
    })
}

/// Why the agent is degraded (the last slow-system failure, until a rebuild
/// succeeds), or NULL when it is healthy. The text stays valid until the
/// next call of this function on this thread.
///
/// # Safety
/// `agent` is live.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_degraded(agent: *mut FastslowAgent) -> *const c_char {
    let mut message = None;
    let status = guard(|| {
        message = agent_lock(non_null(agent, "agent")?)?.degraded();
        Ok(())
    });
    match message {
        Some(m) if status == FASTSLOW_OK => DEGRADED.with(|d| {
            *d.borrow_mut() = c_string(&m);
            d.borrow().as_ptr()
        }),
        _ => std::ptr::null(),
    }
}

fn reason_code(work: &SlowWork) -> u32 {
    let reason = match work {
        SlowWork::Rebuild(r) | SlowWork::Recompute(Some(r)) => r.to_string(),
        _ => return FASTSLOW_REASON_NONE,
    };
    match reason.as_str() {
        "instruction" => FASTSLOW_REASON_INSTRUCTION,
        "notice" => FASTSLOW_REASON_NOTICE,
        "episode-end" => FASTSLOW_REASON_EPISODE_END,
        "window-cap" => FASTSLOW_REASON_WINDOW_CAP,
        "retry" => FASTSLOW_REASON_RETRY,
        _ => FASTSLOW_REASON_OTHER,
    }
}

fn tick_info(out: &TickOutput) -> FastslowTickInfo {
    let ms = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let mut backbone_waypoints = [f32::NAN; 10];
    if let Some(w) = &out.backbone_waypoints {
        for (dst, src) in backbone_waypoints.iter_mut().zip(w.iter().flatten()) {
            *dst = *src;
        }
    }
    let t = &out.times;
    FastslowTickInfo {
        tick: out.tick,
        fresh: out.fresh,
        slow: u32::from(out.slow.code()),
        slow_reason: reason_code(&out.slow),
        visible_frames: out.visible_frames as u64,
        staleness_ticks: out.staleness_ticks,
        staleness_ms: out.staleness_ms,
        command_tick: out.command_tick.map_or(-1, |t| t as i64),
        command_age_ms: out.command_age_ms,
        end_prob: out.end_prob.unwrap_or(f32::NAN),
        has_backbone_waypoints: out.backbone_waypoints.is_some(),
        backbone_waypoints,
        snapshot_version: out.snapshot_version,
        latency_ms: out.latency_ms,
        deadline_missed: out.deadline_missed,
        slow_busy: out.slow_busy,
        completed: to_u32(out.completed.len()),
        degraded: out.degraded.is_some(),
        expert_ms: ms(t.expert_ms),
        append_ms: ms(t.append_ms),
        rebuild_ms: ms(t.rebuild_ms),
        recompute_ms: ms(t.recompute_ms),
        heads_ms: ms(t.heads_ms),
        total_ms: t.total_ms,
    }
}

fn ego_state(ego: Option<&FastslowEgo>, n_waypoints: usize) -> Result<EgoState, Failure> {
    let Some(e) = ego else {
        return Ok(EgoState::default());
    };
    let prev_waypoints = if e.prev_waypoints.is_null() {
        None
    } else {
        // SAFETY: the caller promises 2 * n_waypoints readable floats.
        let p = unsafe { std::slice::from_raw_parts(e.prev_waypoints, 2 * n_waypoints) };
        Some(p.chunks_exact(2).map(|w| [w[0], w[1]]).collect())
    };
    Ok(EgoState {
        prev_waypoints,
        control: e.control,
        speed: e.speed,
        target: e.target,
    })
}

unsafe fn tick_with(
    agent: *mut FastslowAgent,
    frame: &[f32],
    ego: *const FastslowEgo,
    waypoints: *mut f32,
    waypoints_len: usize,
    info: *mut FastslowTickInfo,
) -> Result<(), Failure> {
    let a = non_null(agent, "agent")?;
    let mut agent = agent_lock(a)?;
    let n = agent.n_waypoints();
    if waypoints.is_null() {
        return Err(input("`waypoints` is NULL"));
    }
    if waypoints_len < 2 * n {
        return Err(input(format!(
            "`waypoints` holds {waypoints_len} floats, the model writes {} ({n} waypoints x 2)",
            2 * n
        )));
    }
    let ego = ego_state(ego.as_ref(), n)?;
    let out = agent.tick(frame, &ego)?;
    let dst = std::slice::from_raw_parts_mut(waypoints, 2 * n);
    for (d, s) in dst.iter_mut().zip(out.waypoints.iter().flatten()) {
        *d = *s;
    }
    if let Some(info) = info.as_mut() {
        *info = tick_info(&out);
    }
    Ok(())
}

/// One 50 ms tick. `frame` holds the current frame's visual tokens, `n_visual`
/// rows of `hidden_size` floats (`frame_len` of `fastslow_model_info`); `ego`
/// may be NULL (all zeros); the command's `n_waypoints` (x, y) pairs, metres
/// in the ego frame, are written to `waypoints` (`waypoints_len` floats, at
/// least `2 * n_waypoints`); `info` may be NULL.
///
/// # Safety
/// `agent` is live; each pointer is NULL where allowed or valid for its length.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_tick(
    agent: *mut FastslowAgent,
    frame: *const f32,
    frame_len: usize,
    ego: *const FastslowEgo,
    waypoints: *mut f32,
    waypoints_len: usize,
    info: *mut FastslowTickInfo,
) -> FastslowStatus {
    guard(|| {
        let frame = slice(frame, frame_len, "frame")?;
        tick_with(agent, frame, ego, waypoints, waypoints_len, info)
    })
}

/// `fastslow_agent_tick` with the frame in IEEE half precision (the bits, as
/// `uint16_t`), as TensorRT and most fp16 pipelines produce it.
///
/// # Safety
/// As `fastslow_agent_tick`.
#[no_mangle]
pub unsafe extern "C" fn fastslow_agent_tick_f16(
    agent: *mut FastslowAgent,
    frame: *const u16,
    frame_len: usize,
    ego: *const FastslowEgo,
    waypoints: *mut f32,
    waypoints_len: usize,
    info: *mut FastslowTickInfo,
) -> FastslowStatus {
    guard(|| {
        let bits = slice(frame, frame_len, "frame")?;
        let frame: Vec<f32> = bits
            .iter()
            .map(|&b| half::f16::from_bits(b).to_f32())
            .collect();
        tick_with(agent, &frame, ego, waypoints, waypoints_len, info)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        unsafe { CStr::from_ptr(fastslow_last_error()) }
            .to_str()
            .unwrap()
            .to_string()
    }

    #[test]
    fn a_panic_becomes_a_status_and_a_message() {
        let status = guard(|| panic!("boom {}", 7));
        assert_eq!(status, FASTSLOW_ERR_PANIC);
        assert_eq!(last_error(), "internal error (panic): boom 7");
        assert_eq!(guard(|| Ok(())), FASTSLOW_OK);
        assert_eq!(last_error(), "");
    }

    #[test]
    fn null_arguments_are_input_errors() {
        let mut m: *mut FastslowModel = std::ptr::null_mut();
        let s = unsafe { fastslow_model_load(std::ptr::null(), std::ptr::null(), &mut m) };
        assert_eq!(s, FASTSLOW_ERR_INPUT);
        assert_eq!(last_error(), "`path` is NULL");
        let s = unsafe { fastslow_agent_reset(std::ptr::null_mut()) };
        assert_eq!(s, FASTSLOW_ERR_INPUT);
        assert_eq!(last_error(), "`agent` is NULL");
        let s = unsafe { fastslow_agent_config_default(std::ptr::null_mut()) };
        assert_eq!(s, FASTSLOW_ERR_INPUT);
    }

    #[test]
    fn a_poisoned_agent_refuses_calls() {
        let model = DynModel::synthetic(fastslow::synth::Preset::Tiny, 0, BackendKind::Cpu)
            .expect("tiny model");
        let agent = FastslowAgent {
            inner: Mutex::new(DynAgent::new(&model, AgentConfig::default()).unwrap()),
        };
        let _ = catch_unwind(AssertUnwindSafe(|| {
            let _held = agent.inner.lock().unwrap();
            panic!("mid-tick");
        }));
        let p = &agent as *const FastslowAgent as *mut FastslowAgent;
        let s = unsafe { fastslow_agent_set_instruction(p, [1u32].as_ptr(), 1) };
        assert_eq!(s, FASTSLOW_ERR_PANIC);
        assert!(last_error().contains("panicked in an earlier call"));
    }
}
