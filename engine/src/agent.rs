//! The agent: one `tick` per 50 ms simulation step.
//!
//! - `fastslow` (the paper's): every K ticks the current frame is appended to
//!   the backbone's cache (or the cache is rebuilt on an invalidation); the
//!   expert runs at every tick on the cache as published.
//! - `legacy` (LMDrive's public agent): every second tick a full recompute
//!   over the instruction and the frame history, waypoints from
//!   `waypoints_predictor`; the ticks in between replay the last command.
//! - `frameskip` (the paper's ablation): the fastslow cache schedule, but the
//!   expert runs only every second tick and the others replay.
//!
//! All modes keep the same frame history: frames on the K-tick grid (the
//! grid restarts at every rebuild), plus the current frame in a recompute.
//! Invalidation events (instruction change, notice, episode end) take effect
//! at the next tick; the window cap is checked when a frame joins the history.
//!
//! Execution ([`Execution`]):
//! - `Sync`: the slow system's work scheduled for a tick runs inline and
//!   completes before the expert reads, so staleness in `fastslow` runs
//!   0..K-1 ticks.
//! - `Async`: the same schedule, but appends, rebuilds, legacy recomputes and
//!   the LMDrive heads run on a worker thread with its own backend handle
//!   ([`crate::slow`]); `tick` never waits for them. The expert reads the last
//!   published cache state ([`crate::cache`]): an append becomes visible once
//!   it completed, a rebuild once it swapped; meanwhile ticks run on the old
//!   state, and every [`TickOutput`] says which state it read and how old its
//!   newest frame is, in ticks and in wall-clock milliseconds. Legacy uses a
//!   recompute's command from the first tick after it finished.
//!
//! Degradation: a slow-system failure (out of memory, non-finite hidden
//! states, a failed launch) publishes nothing; ticks keep running on the last
//! good state, every output names the failure in `degraded`, and the next
//! scheduled slow work (the next K-grid tick, or an invalidation) is a rebuild
//! from the history, which clears it on success. Bad tick input (wrong
//! shapes, NaN or infinity in the frame or the ego state) is refused with an
//! error and changes nothing.

use crate::backend::Backend;
use crate::cache::{ContextFrame, KvCache, Published, ReadLease};
use crate::error::{EngineError, Result};
use crate::gate::CriticalGate;
use crate::model::{ExpertWorkspace, Model};
use crate::slow::{Done, Executor, FaultHook, FaultSlot, Job, JobInput, JobMeta, Outcome, Worker};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    FastSlow,
    Legacy,
    FrameSkip,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Mode, String> {
        match s {
            "fastslow" => Ok(Mode::FastSlow),
            "legacy" => Ok(Mode::Legacy),
            "frameskip" => Ok(Mode::FrameSkip),
            _ => Err(format!(
                "unknown mode `{s}` (fastslow, legacy or frameskip)"
            )),
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::FastSlow => "fastslow",
            Mode::Legacy => "legacy",
            Mode::FrameSkip => "frameskip",
        })
    }
}

/// Why the history was invalidated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalidation {
    Instruction,
    Notice,
    EpisodeEnd,
    WindowCap,
    /// A slow-system job failed: the next schedule rebuilds from the history.
    Retry,
}

impl std::fmt::Display for Invalidation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Invalidation::Instruction => "instruction",
            Invalidation::Notice => "notice",
            Invalidation::EpisodeEnd => "episode-end",
            Invalidation::WindowCap => "window-cap",
            Invalidation::Retry => "retry",
        })
    }
}

/// What the slow system did this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlowWork {
    None,
    /// The current frame was appended to the cache.
    Append,
    /// The cache was rebuilt from scratch.
    Rebuild(Invalidation),
    /// Legacy: full recompute over the history (after an invalidation, if any).
    Recompute(Option<Invalidation>),
}

impl SlowWork {
    /// The `appended` code of `replay`'s output: 0 none, 1 append, 2 rebuild, 3 recompute.
    pub fn code(&self) -> u8 {
        match self {
            SlowWork::None => 0,
            SlowWork::Append => 1,
            SlowWork::Rebuild(_) => 2,
            SlowWork::Recompute(_) => 3,
        }
    }
}

impl std::fmt::Display for SlowWork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SlowWork::None => f.write_str("-"),
            SlowWork::Append => f.write_str("append"),
            SlowWork::Rebuild(r) => write!(f, "rebuild({r})"),
            SlowWork::Recompute(None) => f.write_str("recompute"),
            SlowWork::Recompute(Some(r)) => write!(f, "recompute({r})"),
        }
    }
}

/// Where the slow system's work runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Execution {
    /// Inline, before the expert of the tick that scheduled it.
    #[default]
    Sync,
    /// On a worker thread with its own backend handle; ticks never wait.
    Async,
}

impl std::str::FromStr for Execution {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Execution, String> {
        match s {
            "sync" => Ok(Execution::Sync),
            "async" => Ok(Execution::Async),
            _ => Err(format!("unknown execution `{s}` (sync or async)")),
        }
    }
}

impl std::fmt::Display for Execution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Execution::Sync => "sync",
            Execution::Async => "async",
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    pub mode: Mode,
    pub execution: Execution,
    /// A tick whose measured latency is above this budget (ms) missed its deadline.
    pub deadline_ms: f64,
    /// Ticks between appends.
    pub k: usize,
    /// Frames the cache may hold (the training window).
    pub window_cap: usize,
    /// Frames kept (the current one included) when the cap forces a rebuild.
    pub keep_on_cap: usize,
    /// `end_predictor` probability above which the history resets.
    pub end_threshold: f32,
    /// Longest instruction accepted (tokens); sizes the cache.
    pub max_instruction_tokens: usize,
    /// Longest notice accepted (tokens); sizes the cache.
    pub max_notice_tokens: usize,
    /// The open-loop staleness protocol: the expert sees the cache only up to
    /// the frame this many frames back (0 in deployment).
    pub visible_lag_frames: usize,
    /// Legacy and frameskip compute every this many ticks and replay between.
    pub replay_period: usize,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            mode: Mode::FastSlow,
            execution: Execution::Sync,
            deadline_ms: 50.0,
            k: 4,
            window_cap: 40,
            keep_on_cap: 20,
            end_threshold: 0.75,
            max_instruction_tokens: 64,
            max_notice_tokens: 32,
            visible_lag_frames: 0,
            replay_period: 2,
        }
    }
}

impl AgentConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(EngineError::input(m));
        if self.k == 0 || self.replay_period == 0 {
            return bad("k and the replay period must be at least 1".into());
        }
        if self.window_cap == 0 || self.keep_on_cap == 0 || self.keep_on_cap > self.window_cap {
            return bad(format!(
                "window cap {} and frames kept on a cap rebuild {} must satisfy 1 <= kept <= cap",
                self.window_cap, self.keep_on_cap
            ));
        }
        if !(self.end_threshold > 0.0 && self.end_threshold <= 1.0) {
            return bad(format!(
                "end threshold {} must be in (0, 1]",
                self.end_threshold
            ));
        }
        if self.max_instruction_tokens == 0 {
            return bad("max instruction tokens must be at least 1".into());
        }
        if !(self.deadline_ms > 0.0 && self.deadline_ms.is_finite()) {
            return bad(format!(
                "the deadline budget {} ms must be a positive number",
                self.deadline_ms
            ));
        }
        Ok(())
    }

    /// Cache positions: instruction + notice + cap frames.
    pub fn capacity(&self, tokens_per_frame: usize) -> usize {
        // Saturating: an absurd window cap is refused by `Agent::new`, not overflowed.
        self.max_instruction_tokens
            .saturating_add(self.max_notice_tokens)
            .saturating_add(self.window_cap.saturating_mul(tokens_per_frame))
    }
}

/// What the vehicle reports at a tick (the expert's state token).
#[derive(Debug, Clone, PartialEq)]
pub struct EgoState {
    /// Teacher-forced previous waypoints; `None`: the agent feeds back its own
    /// previous prediction (zeros before the first).
    pub prev_waypoints: Option<Vec<[f32; 2]>>,
    /// The previous command: steer, throttle, brake.
    pub control: [f32; 3],
    pub speed: f32,
    /// Target point `(x, y)` in the ego frame.
    pub target: [f32; 2],
}

impl Default for EgoState {
    fn default() -> Self {
        EgoState {
            prev_waypoints: None,
            control: [0.0; 3],
            speed: 0.0,
            target: [0.0; 2],
        }
    }
}

/// Wall-clock milliseconds per stage; `None` where the stage did not run.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub expert_ms: Option<f64>,
    pub append_ms: Option<f64>,
    pub rebuild_ms: Option<f64>,
    pub recompute_ms: Option<f64>,
    pub heads_ms: Option<f64>,
    pub total_ms: f64,
}

/// What became of one slow-system job (reported by the tick that learned it).
#[derive(Debug, Clone, PartialEq)]
pub enum JobOutcome {
    /// Published as this cache version.
    Published(u64),
    /// Failed: nothing published; the agent is degraded until a retry succeeds.
    Failed(String),
    /// Not run: an earlier job failed and only a rebuild restores an exact cache.
    Skipped,
    /// Ran, but a reset cleared the cache meanwhile: not published.
    Discarded,
}

/// A slow-system job that finished.
#[derive(Debug, Clone, PartialEq)]
pub struct Completion {
    pub work: SlowWork,
    /// The tick that scheduled it.
    pub scheduled_tick: u64,
    pub outcome: JobOutcome,
    /// Its backbone work (to the end of its synchronize) and its heads, ms.
    pub work_ms: f64,
    pub heads_ms: Option<f64>,
    /// From its scheduling to its start (queued behind other work), and to
    /// its end, wall clock (ms).
    pub queued_ms: f64,
    pub turnaround_ms: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    pub tick: u64,
    /// The command's waypoints, `(x, y)` in metres, ego frame. All zeros
    /// (stand still) while no command exists yet (`command_tick` is `None`:
    /// a legacy agent before its first recompute finished, in `Async`).
    pub waypoints: Vec<[f32; 2]>,
    /// Computed at this tick, or (a legacy recompute in `Async`) finished
    /// since the last tick; `false`: replayed from an earlier tick.
    pub fresh: bool,
    /// The slow work this tick scheduled (in `Sync`, also did).
    pub slow: SlowWork,
    /// Frames the computation behind this command saw.
    pub visible_frames: usize,
    /// Ticks between the newest frame behind this command and now (with no
    /// frame visible, the ticks since the episode began).
    pub staleness_ticks: u64,
    /// The same age in wall-clock milliseconds, from that frame's tick to the
    /// end of this one.
    pub staleness_ms: f64,
    /// The tick whose input the command was computed from (`None`: no command yet).
    pub command_tick: Option<u64>,
    /// Wall-clock age of the command at the end of this tick (ms): from the
    /// start of the tick it was computed at.
    pub command_age_ms: f64,
    /// `end_predictor` probability, where a backbone result arrived this tick.
    pub end_prob: Option<f32>,
    /// `waypoints_predictor`'s waypoints, where a backbone result arrived this tick.
    pub backbone_waypoints: Option<[[f32; 2]; 5]>,
    /// Version of the cache state behind the command (`context.version`).
    pub snapshot_version: u64,
    /// The cache state behind the command, exactly: its buffer, layout,
    /// instruction, notice and frames (a recompute against it gives this
    /// command's waypoints).
    pub context: Arc<Published>,
    /// Measured wall-clock latency of this `tick` call (ms; `times.total_ms`).
    pub latency_ms: f64,
    /// `latency_ms` above the configured budget ([`AgentConfig::deadline_ms`]).
    pub deadline_missed: bool,
    /// Slow-system work was queued or running while the expert ran (`Async`).
    pub slow_busy: bool,
    /// Jobs that finished since the last tick (in `Sync`: this tick's).
    pub completed: Vec<Completion>,
    /// Why the agent is degraded (the last slow-system failure), until a
    /// rebuild succeeds.
    pub degraded: Option<String>,
    pub times: StageTimes,
}

/// The command the vehicle drives on, and what it was computed from.
struct Command {
    waypoints: Vec<[f32; 2]>,
    /// The tick whose input it was computed from, and that tick's start.
    tick: u64,
    at: Instant,
    visible_frames: usize,
    /// The newest frame behind it: its tick and wall clock.
    newest: Option<(u64, Instant)>,
    context: Arc<Published>,
}

enum Slow<B: Backend> {
    Inline(Box<Executor<B>>),
    Worker(Worker),
}

pub struct Agent<B: Backend> {
    model: Arc<Model<B>>,
    cfg: AgentConfig,
    cache: Arc<KvCache<B>>,
    slow: Slow<B>,
    faults: FaultSlot,
    expert_ws: ExpertWorkspace<B>,
    instruction: Option<Arc<[u32]>>,
    /// Notice tokens and the index of the history frame they precede.
    notice: Option<(Arc<[u32]>, usize)>,
    history: VecDeque<ContextFrame>,
    pending: Option<Invalidation>,
    /// A slow-system job failed: the next schedule rebuilds.
    retry: bool,
    degraded: Option<String>,
    tick: u64,
    /// Tick of the last rebuild: the append grid is `(tick - grid_origin) % k == 0`.
    grid_origin: u64,
    /// Counts instruction changes, resets and episode ends: an end signal
    /// from an older episode's job is moot.
    episode: u64,
    /// Wall clock of the episode's first tick.
    episode_start: Option<Instant>,
    last: Option<Command>,
    own_waypoints: Vec<[f32; 2]>,
    /// The empty state (no command yet).
    empty: Arc<Published>,
    /// Open while a tick's expert runs; the slow-system threads yield to it.
    gate: Arc<CriticalGate>,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

fn ms_between(from: Instant, to: Instant) -> f64 {
    to.saturating_duration_since(from).as_secs_f64() * 1e3
}

/// What the slow system reported into the current tick.
#[derive(Default)]
struct SlowReport {
    end_prob: Option<f32>,
    backbone_waypoints: Option<[[f32; 2]; 5]>,
    completed: Vec<Completion>,
    /// A legacy recompute's command was adopted.
    fresh_command: bool,
}

impl<B: Backend> Agent<B> {
    pub fn new(model: Arc<Model<B>>, cfg: AgentConfig) -> Result<Self> {
        cfg.validate()?;
        let n_visual = model.config.expert.n_visual;
        let capacity = cfg.capacity(n_visual);
        if capacity > model.config.backbone.max_position_embeddings {
            return Err(EngineError::input(format!(
                "the cache needs {capacity} positions ({} instruction + {} notice + {} frames x {n_visual}) but the backbone has max_position_embeddings {}",
                cfg.max_instruction_tokens, cfg.max_notice_tokens, cfg.window_cap, model.config.backbone.max_position_embeddings
            )));
        }
        let cache = Arc::new(KvCache::new(&model, capacity)?);
        let expert_ws = model.expert.workspace(&model.backend)?;
        // Everything the other handle will touch exists on the device.
        model.backend.synchronize()?;
        let faults: FaultSlot = Arc::new(Mutex::new(None));
        let gate = Arc::new(CriticalGate::default());
        let slow = match cfg.execution {
            Execution::Sync => Slow::Inline(Box::new(Executor::new(
                model.clone(),
                cache.clone(),
                None,
                faults.clone(),
            )?)),
            Execution::Async => Slow::Worker(Worker::start(
                model.clone(),
                cache.clone(),
                faults.clone(),
                gate.clone(),
            )?),
        };
        let n_wp = model.config.expert.n_waypoints;
        let empty = cache.published();
        Ok(Agent {
            model,
            cfg,
            cache,
            slow,
            faults,
            expert_ws,
            instruction: None,
            notice: None,
            history: VecDeque::new(),
            pending: None,
            retry: false,
            degraded: None,
            tick: 0,
            grid_origin: 0,
            episode: 0,
            episode_start: None,
            last: None,
            own_waypoints: vec![[0.0; 2]; n_wp],
            empty,
            gate,
        })
    }

    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    pub fn model(&self) -> &Arc<Model<B>> {
        &self.model
    }

    pub fn cache(&self) -> &KvCache<B> {
        &self.cache
    }

    /// Why the agent is degraded (the last slow-system failure, until a
    /// rebuild succeeds).
    pub fn degraded(&self) -> Option<&str> {
        self.degraded.as_deref()
    }

    /// Installs (or removes) the hook asked before every slow-system job;
    /// tests inject failures with it.
    pub fn set_fault_hook(&mut self, hook: Option<FaultHook>) {
        *self.faults.lock().unwrap_or_else(|p| p.into_inner()) = hook;
    }

    /// Slow-system work queued or running now (always `false` in `Sync`).
    pub fn slow_busy(&self) -> bool {
        match &self.slow {
            Slow::Inline(_) => false,
            Slow::Worker(w) => {
                let (running, queued) = w.busy();
                running.is_some() || queued > 0
            }
        }
    }

    /// Queued jobs dropped before they ran because a newer rebuild or
    /// recompute covered them (or a reset).
    pub fn superseded_jobs(&self) -> u64 {
        match &self.slow {
            Slow::Inline(_) => 0,
            Slow::Worker(w) => w.superseded(),
        }
    }

    /// Blocks until the slow system has nothing queued or running (its
    /// results are taken by the next tick).
    pub fn wait_slow_idle(&self) {
        if let Slow::Worker(w) = &self.slow {
            w.wait_idle();
        }
    }

    fn check_tokens(&self, tokens: &[u32], what: &str, max: usize) -> Result<()> {
        if tokens.is_empty() {
            return Err(EngineError::input(format!("{what} is empty")));
        }
        if tokens.len() > max {
            return Err(EngineError::input(format!(
                "{what} has {} tokens, more than the {max} reserved in the cache",
                tokens.len()
            )));
        }
        let vocab = self.model.config.backbone.vocab_size;
        if let Some(bad) = tokens.iter().find(|&&t| t as usize >= vocab) {
            return Err(EngineError::input(format!(
                "{what}: token id {bad} is outside the vocabulary of {vocab}"
            )));
        }
        Ok(())
    }

    /// A new instruction: the history is dropped and the cache rebuilt at the next tick.
    pub fn set_instruction(&mut self, tokens: &[u32]) -> Result<()> {
        self.check_tokens(tokens, "instruction", self.cfg.max_instruction_tokens)?;
        self.instruction = Some(Arc::from(tokens));
        self.history.clear();
        self.notice = None;
        self.pending = Some(Invalidation::Instruction);
        self.episode += 1;
        Ok(())
    }

    /// A runtime notice: inserted after the frames seen so far; the cache is
    /// rebuilt at the next tick. A later notice replaces an earlier one.
    pub fn notice(&mut self, tokens: &[u32]) -> Result<()> {
        if self.instruction.is_none() {
            return Err(EngineError::input("notice before set_instruction"));
        }
        self.check_tokens(tokens, "notice", self.cfg.max_notice_tokens)?;
        self.notice = Some((Arc::from(tokens), self.history.len()));
        if !matches!(
            self.pending,
            Some(Invalidation::Instruction | Invalidation::EpisodeEnd)
        ) {
            self.pending = Some(Invalidation::Notice);
        }
        Ok(())
    }

    /// A new episode: instruction, history, cache and tick count are cleared;
    /// `set_instruction` must come before the next tick. In `Async`, queued
    /// slow work is dropped and the running job's result is not published.
    pub fn reset(&mut self) {
        if let Slow::Worker(w) = &self.slow {
            w.cancel_queued();
        }
        self.instruction = None;
        self.notice = None;
        self.history.clear();
        self.pending = None;
        self.retry = false;
        self.degraded = None;
        self.tick = 0;
        self.grid_origin = 0;
        self.episode += 1;
        self.episode_start = None;
        self.last = None;
        self.own_waypoints.iter_mut().for_each(|w| *w = [0.0; 2]);
        self.cache.clear();
    }

    fn check_tick_input(&self, frame: &[f32], ego: &EgoState) -> Result<()> {
        let c = &self.model.config;
        let want = c.expert.n_visual * c.backbone.hidden_size;
        if frame.len() != want {
            return Err(EngineError::input(format!(
                "frame has {} values, expected {want} ({} visual tokens x {})",
                frame.len(),
                c.expert.n_visual,
                c.backbone.hidden_size
            )));
        }
        if let Some(i) = frame.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::input(format!(
                "frame value {i} is {}",
                frame[i]
            )));
        }
        if let Some(p) = &ego.prev_waypoints {
            if p.len() != c.expert.n_waypoints {
                return Err(EngineError::input(format!(
                    "prev_waypoints has {} waypoints, expected {}",
                    p.len(),
                    c.expert.n_waypoints
                )));
            }
        }
        let scalars = ego.control.iter().chain([&ego.speed]).chain(&ego.target);
        let wps = ego.prev_waypoints.iter().flatten().flatten();
        if scalars.chain(wps).any(|v| !v.is_finite()) {
            return Err(EngineError::input("ego state holds NaN or infinity"));
        }
        Ok(())
    }

    /// Between ticks, after a tick's output is used: where the backend
    /// records captured work ahead (wgpu with `FASTSLOW_WGPU_RECORD_AHEAD`),
    /// records the next expert tick now, so that its path is its input
    /// writes and one submit of a finished command buffer; nothing on the
    /// other backends. A tick not prepared runs its work directly.
    pub fn prepare(&mut self) -> Result<()> {
        if self.cfg.mode == Mode::Legacy {
            return Ok(());
        }
        let cache = self.cache.clone();
        let lease = cache.read();
        let model = &self.model;
        model
            .expert
            .prepare(&model.backend, lease.kv(), &mut self.expert_ws)
    }

    /// One simulation tick.
    ///
    /// Bad input (no instruction yet, a frame or ego state of the wrong shape
    /// or holding NaN or infinity) is refused before anything changes. A
    /// slow-system failure is not an error: the tick runs on the last good
    /// cache state and reports `degraded`. An error of the expert itself is
    /// returned, after this tick's slow work was scheduled.
    pub fn tick(&mut self, frame: &[f32], ego: &EgoState) -> Result<TickOutput> {
        let start = Instant::now();
        if self.instruction.is_none() {
            return Err(EngineError::input("tick before set_instruction"));
        }
        self.check_tick_input(frame, ego)?;
        let t = self.tick;
        let _span = tracing::debug_span!("tick", tick = t).entered();
        let episode_start = *self.episode_start.get_or_insert(start);
        let mut times = StageTimes::default();
        let mut report = SlowReport::default();

        // What the slow system finished since the last tick.
        if let Slow::Worker(w) = &self.slow {
            for done in w.drain() {
                self.apply(done, &mut report, &mut times);
            }
        }

        // Slow system: history bookkeeping, then append, rebuild or recompute.
        let slow = {
            let _span = tracing::debug_span!("schedule").entered();
            self.schedule(t, start, frame, &mut report, &mut times)
        };
        self.tick += 1;

        // Fast system.
        let mut expert_ran = false;
        let mut slow_busy = false;
        let due = match self.cfg.mode {
            Mode::Legacy => false,
            Mode::FastSlow => true,
            Mode::FrameSkip => {
                t.is_multiple_of(self.cfg.replay_period as u64) || self.last.is_none()
            }
        };
        if due {
            let _span = tracing::debug_span!("expert").entered();
            slow_busy = self.slow_busy();
            let t0 = Instant::now();
            let cache = self.cache.clone();
            let lease = cache.read();
            let c = self.run_expert(t, start, frame, ego, &lease)?;
            drop(lease);
            times.expert_ms = Some(ms(t0));
            self.last = Some(c);
            expert_ran = true;
        }
        let fresh = expert_ran || report.fresh_command;
        let end = Instant::now();
        let latency_ms = ms_between(start, end);
        let (waypoints, command_tick, command_age_ms, visible_frames, newest, context) =
            match &self.last {
                Some(c) => (
                    c.waypoints.clone(),
                    Some(c.tick),
                    ms_between(c.at, end),
                    c.visible_frames,
                    c.newest,
                    c.context.clone(),
                ),
                None => (
                    vec![[0.0f32; 2]; self.model.config.expert.n_waypoints],
                    None,
                    0.0,
                    0,
                    None,
                    self.empty.clone(),
                ),
            };
        let (staleness_ticks, staleness_ms) = match newest {
            Some((tick, at)) => (t - tick, ms_between(at, end)),
            // With no frame behind the command, the context is as old as the episode.
            None => (t, ms_between(episode_start, end)),
        };
        Ok(TickOutput {
            tick: t,
            waypoints,
            fresh,
            slow,
            visible_frames,
            staleness_ticks,
            staleness_ms,
            command_tick,
            command_age_ms,
            end_prob: report.end_prob,
            backbone_waypoints: report.backbone_waypoints,
            snapshot_version: context.version,
            context,
            latency_ms,
            deadline_missed: latency_ms > self.cfg.deadline_ms,
            slow_busy,
            completed: report.completed,
            degraded: self.degraded.clone(),
            times: StageTimes {
                total_ms: latency_ms,
                ..times
            },
        })
    }

    /// This tick's slow work: which (the same schedule in both executions),
    /// then run inline (`Sync`) or queued on the worker (`Async`).
    fn schedule(
        &mut self,
        t: u64,
        start: Instant,
        frame: &[f32],
        report: &mut SlowReport,
        times: &mut StageTimes,
    ) -> SlowWork {
        let invalidation = self.pending.take();
        let on_grid =
            invalidation.is_some() || (t - self.grid_origin).is_multiple_of(self.cfg.k as u64);
        let mut cap_hit = false;
        let mut current = None;
        if on_grid {
            // The cap holds for every frame that joins, a notice's rebuild included.
            if self.history.len() >= self.cfg.window_cap {
                let drop = self.history.len() + 1 - self.cfg.keep_on_cap;
                self.history.drain(..drop);
                if let Some((_, at)) = &mut self.notice {
                    *at = at.saturating_sub(drop);
                }
                cap_hit = true;
            }
            let f = ContextFrame {
                tick: t,
                observed: start,
                tokens: Arc::from(frame),
            };
            self.history.push_back(f.clone());
            current = Some(f);
        }
        let reason = invalidation.or(cap_hit.then_some(Invalidation::WindowCap));
        let (work, input) = match self.cfg.mode {
            Mode::FastSlow | Mode::FrameSkip => {
                let reason = reason.or((on_grid && self.retry).then_some(Invalidation::Retry));
                if let Some(reason) = reason {
                    self.grid_origin = t;
                    self.retry = false;
                    (SlowWork::Rebuild(reason), Some(self.prefill_input(None)))
                } else if let Some(f) = current {
                    (SlowWork::Append, Some(JobInput::Append(f)))
                } else {
                    (SlowWork::None, None)
                }
            }
            Mode::Legacy => {
                if reason.is_some() {
                    self.grid_origin = t;
                }
                self.retry = false;
                if t.is_multiple_of(self.cfg.replay_period as u64) || self.last.is_none() {
                    // Off the grid, the current frame joins the recompute only.
                    let extra = current.is_none().then(|| ContextFrame {
                        tick: t,
                        observed: start,
                        tokens: Arc::from(frame),
                    });
                    (SlowWork::Recompute(reason), Some(self.prefill_input(extra)))
                } else {
                    (SlowWork::None, None)
                }
            }
        };
        if let Some(input) = input {
            let job = Job {
                meta: JobMeta {
                    work,
                    tick: t,
                    episode: self.episode,
                    generation: self.cache.generation(),
                    submitted: start,
                },
                input,
            };
            match &mut self.slow {
                Slow::Inline(exec) => {
                    let done = exec.run(job);
                    self.apply(done, report, times);
                }
                Slow::Worker(w) => {
                    w.submit(job);
                }
            }
        }
        work
    }

    /// A prefill of the instruction, the notice and the history (plus
    /// `extra`, the current frame of a legacy recompute when off-grid).
    fn prefill_input(&self, extra: Option<ContextFrame>) -> JobInput {
        JobInput::Prefill {
            instruction: self.instruction.clone().expect("checked by tick"),
            notice: self.notice.clone(),
            frames: self.history.iter().cloned().chain(extra).collect(),
        }
    }

    /// Takes in a finished job: its heads (and an episode end), a legacy
    /// command, or its failure.
    fn apply(&mut self, done: Done, report: &mut SlowReport, times: &mut StageTimes) {
        let meta = &done.meta;
        let outcome = match done.outcome {
            Outcome::Published { context, heads } => {
                self.degraded = None;
                let version = context.version;
                let end_prob = heads.end_prob(0);
                report.end_prob = Some(end_prob);
                report.backbone_waypoints = Some(heads.waypoints[0]);
                match meta.work {
                    SlowWork::Append => times.append_ms = Some(done.work_ms),
                    SlowWork::Rebuild(_) => times.rebuild_ms = Some(done.work_ms),
                    SlowWork::Recompute(_) => times.recompute_ms = Some(done.work_ms),
                    SlowWork::None => {}
                }
                times.heads_ms = done.heads_ms;
                if let SlowWork::Recompute(_) = meta.work {
                    // The legacy command, used from now on (unless a newer one is in use).
                    if self.last.as_ref().is_none_or(|l| l.tick <= meta.tick) {
                        let newest = context.frames.last().map(|f| (f.tick, f.observed));
                        self.last = Some(Command {
                            waypoints: heads.waypoints[0].to_vec(),
                            tick: meta.tick,
                            at: meta.submitted,
                            visible_frames: context.frames.len(),
                            newest,
                            context,
                        });
                        report.fresh_command = true;
                    }
                }
                if end_prob > self.cfg.end_threshold && meta.episode == self.episode {
                    // LMDrive resets its history on an episode boundary.
                    self.history.clear();
                    self.notice = None;
                    self.pending = Some(Invalidation::EpisodeEnd);
                    self.episode += 1;
                }
                JobOutcome::Published(version)
            }
            Outcome::Failed(msg) => {
                // A job of an earlier episode failing is moot: the new one
                // starts with a rebuild.
                if meta.episode == self.episode {
                    self.degraded = Some(format!(
                        "{} scheduled at tick {} failed: {msg}",
                        meta.work, meta.tick
                    ));
                    self.retry = true;
                }
                JobOutcome::Failed(msg)
            }
            Outcome::Skipped => JobOutcome::Skipped,
            Outcome::Discarded | Outcome::Ran(_) => JobOutcome::Discarded,
        };
        report.completed.push(Completion {
            work: meta.work,
            scheduled_tick: meta.tick,
            outcome,
            work_ms: done.work_ms,
            heads_ms: done.heads_ms,
            queued_ms: ms_between(meta.submitted, done.started),
            turnaround_ms: ms_between(meta.submitted, done.finished),
        });
    }

    fn run_expert(
        &mut self,
        t: u64,
        start: Instant,
        frame: &[f32],
        ego: &EgoState,
        lease: &ReadLease<'_, B>,
    ) -> Result<Command> {
        let p = &lease.published;
        let frames = p.frames.len().saturating_sub(self.cfg.visible_lag_frames);
        let n_visible = p.layout.prefix_len(frames);
        let newest = frames
            .checked_sub(1)
            .map(|i| (p.frames[i].tick, p.frames[i].observed));
        let prev = ego.prev_waypoints.as_deref().unwrap_or(&self.own_waypoints);
        let mut state: Vec<f32> = prev.iter().flatten().copied().collect();
        state.extend_from_slice(&ego.control);
        state.push(ego.speed);
        state.extend_from_slice(&ego.target);
        let model = &self.model;
        // The tick is latency-critical: the slow system's threads hold back
        // their next op or launch while it runs (`gate`).
        let section = self.gate.enter();
        let waypoints = model.expert.forward(
            &model.backend,
            &state,
            frame,
            lease.kv(),
            n_visible,
            &mut self.expert_ws,
        );
        drop(section);
        let waypoints = waypoints?;
        self.own_waypoints.copy_from_slice(&waypoints);
        Ok(Command {
            waypoints,
            tick: t,
            at: start,
            visible_frames: frames,
            newest,
            context: p.clone(),
        })
    }
}
