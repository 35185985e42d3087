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
//! Execution is synchronous: an append scheduled for a tick completes before
//! the expert reads, so staleness in `fastslow` runs 0..K-1 ticks.

use crate::backend::{Backend, DeviceTensor};
use crate::cache::{FrameRef, KvCache};
use crate::error::{EngineError, Result};
use crate::model::{ExpertWorkspace, HeadsOut, HeadsWorkspace, Model, Workspace};
use std::collections::VecDeque;
use std::sync::Arc;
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
}

impl std::fmt::Display for Invalidation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Invalidation::Instruction => "instruction",
            Invalidation::Notice => "notice",
            Invalidation::EpisodeEnd => "episode-end",
            Invalidation::WindowCap => "window-cap",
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

#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    pub mode: Mode,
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
        Ok(())
    }

    /// Cache positions: instruction + notice + cap frames.
    pub fn capacity(&self, tokens_per_frame: usize) -> usize {
        self.max_instruction_tokens + self.max_notice_tokens + self.window_cap * tokens_per_frame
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

#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    pub tick: u64,
    /// The command's waypoints, `(x, y)` in metres, ego frame.
    pub waypoints: Vec<[f32; 2]>,
    /// Computed at this tick (`false`: replayed from an earlier tick).
    pub fresh: bool,
    pub slow: SlowWork,
    /// Frames the computation behind this command saw.
    pub visible_frames: usize,
    /// Ticks between the newest frame behind this command and now.
    pub staleness_ticks: u64,
    /// `end_predictor` probability, where the backbone ran this tick.
    pub end_prob: Option<f32>,
    /// `waypoints_predictor`'s waypoints, where the backbone ran this tick.
    pub backbone_waypoints: Option<[[f32; 2]; 5]>,
    pub snapshot_version: u64,
    pub times: StageTimes,
}

struct Frame {
    tick: u64,
    tokens: Arc<[f32]>,
}

struct Command {
    waypoints: Vec<[f32; 2]>,
    tick: u64,
    staleness: u64,
    visible_frames: usize,
}

pub struct Agent<B: Backend> {
    model: Arc<Model<B>>,
    cfg: AgentConfig,
    cache: KvCache<B>,
    expert_ws: ExpertWorkspace<B>,
    heads_ws: HeadsWorkspace<B>,
    instruction: Option<Vec<u32>>,
    /// Notice tokens and the index of the history frame they precede.
    notice: Option<(Vec<u32>, usize)>,
    history: VecDeque<Frame>,
    pending: Option<Invalidation>,
    tick: u64,
    /// Tick of the last rebuild: the append grid is `(tick - grid_origin) % k == 0`.
    grid_origin: u64,
    last: Option<Command>,
    own_waypoints: Vec<[f32; 2]>,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// The LMDrive heads at row `row` of the final hidden states.
fn run_heads<B: Backend>(
    model: &Model<B>,
    hidden: &B::Tensor,
    row: usize,
    ws: &mut HeadsWorkspace<B>,
    times: &mut StageTimes,
) -> Result<HeadsOut> {
    let t0 = Instant::now();
    let heads = model.heads.run_in(&model.backend, hidden, &[row], ws)?;
    times.heads_ms = Some(ms(t0));
    Ok(heads)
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
        let cache = KvCache::new(&model, capacity)?;
        let expert_ws = model.expert.workspace(&model.backend)?;
        let heads_ws = model.heads.workspace(&model.backend, 1)?;
        let n_wp = model.config.expert.n_waypoints;
        Ok(Agent {
            model,
            cfg,
            cache,
            expert_ws,
            heads_ws,
            instruction: None,
            notice: None,
            history: VecDeque::new(),
            pending: None,
            tick: 0,
            grid_origin: 0,
            last: None,
            own_waypoints: vec![[0.0; 2]; n_wp],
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
        self.instruction = Some(tokens.to_vec());
        self.history.clear();
        self.notice = None;
        self.pending = Some(Invalidation::Instruction);
        Ok(())
    }

    /// A runtime notice: inserted after the frames seen so far; the cache is
    /// rebuilt at the next tick. A later notice replaces an earlier one.
    pub fn notice(&mut self, tokens: &[u32]) -> Result<()> {
        if self.instruction.is_none() {
            return Err(EngineError::input("notice before set_instruction"));
        }
        self.check_tokens(tokens, "notice", self.cfg.max_notice_tokens)?;
        self.notice = Some((tokens.to_vec(), self.history.len()));
        if !matches!(
            self.pending,
            Some(Invalidation::Instruction | Invalidation::EpisodeEnd)
        ) {
            self.pending = Some(Invalidation::Notice);
        }
        Ok(())
    }

    /// A new episode: instruction, history, cache and tick count are cleared;
    /// `set_instruction` must come before the next tick.
    pub fn reset(&mut self) {
        self.instruction = None;
        self.notice = None;
        self.history.clear();
        self.pending = None;
        self.tick = 0;
        self.grid_origin = 0;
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

    /// One simulation tick.
    pub fn tick(&mut self, frame: &[f32], ego: &EgoState) -> Result<TickOutput> {
        let start = Instant::now();
        if self.instruction.is_none() {
            return Err(EngineError::input("tick before set_instruction"));
        }
        self.check_tick_input(frame, ego)?;
        let t = self.tick;
        let mut times = StageTimes::default();

        // Slow system: history bookkeeping, then append, rebuild or recompute.
        let invalidation = self.pending.take();
        let on_grid =
            invalidation.is_some() || (t - self.grid_origin).is_multiple_of(self.cfg.k as u64);
        let mut cap_hit = false;
        let mut in_history = false;
        if on_grid {
            if invalidation.is_none() && self.history.len() >= self.cfg.window_cap {
                let drop = self.history.len() + 1 - self.cfg.keep_on_cap;
                self.history.drain(..drop);
                if let Some((_, at)) = &mut self.notice {
                    *at = at.saturating_sub(drop);
                }
                cap_hit = true;
            }
            self.history.push_back(Frame {
                tick: t,
                tokens: Arc::from(frame),
            });
            in_history = true;
        }

        let mut slow = SlowWork::None;
        let mut legacy_command = None;
        let mut heads = None;
        let model = self.model.clone();
        match self.cfg.mode {
            Mode::FastSlow | Mode::FrameSkip => {
                if let Some(reason) = invalidation.or(cap_hit.then_some(Invalidation::WindowCap)) {
                    let t0 = Instant::now();
                    let ws = self.rebuild_from_history(None)?;
                    model.backend.synchronize()?;
                    times.rebuild_ms = Some(ms(t0));
                    let row = self
                        .cache
                        .layout(self.cache.snapshot().buffer)
                        .frame_ends
                        .last()
                        .expect("the current frame")
                        - 1;
                    heads = Some(run_heads(
                        &model,
                        &ws.h,
                        row,
                        &mut self.heads_ws,
                        &mut times,
                    )?);
                    self.grid_origin = t;
                    slow = SlowWork::Rebuild(reason);
                } else if on_grid {
                    let t0 = Instant::now();
                    let ws = self.cache.append(
                        &model,
                        FrameRef {
                            tick: t,
                            tokens: frame,
                        },
                    )?;
                    model.backend.synchronize()?;
                    times.append_ms = Some(ms(t0));
                    heads = Some(run_heads(
                        &model,
                        &ws.h,
                        ws.h.rows() - 1,
                        &mut self.heads_ws,
                        &mut times,
                    )?);
                    slow = SlowWork::Append;
                }
            }
            Mode::Legacy => {
                if invalidation.is_some() || cap_hit {
                    self.grid_origin = t;
                }
                if t.is_multiple_of(self.cfg.replay_period as u64) || self.last.is_none() {
                    let t0 = Instant::now();
                    // Off the grid, the current frame joins the recompute only.
                    let extra = (!in_history).then(|| Frame {
                        tick: t,
                        tokens: Arc::from(frame),
                    });
                    let ws = self.rebuild_from_history(extra.as_ref())?;
                    model.backend.synchronize()?;
                    times.recompute_ms = Some(ms(t0));
                    let layout = self.cache.layout(self.cache.snapshot().buffer);
                    let (row, visible_frames) = (
                        layout.frame_ends.last().expect("the current frame") - 1,
                        layout.frames(),
                    );
                    let h = run_heads(&model, &ws.h, row, &mut self.heads_ws, &mut times)?;
                    legacy_command = Some(Command {
                        waypoints: h.waypoints[0].to_vec(),
                        tick: t,
                        staleness: 0,
                        visible_frames,
                    });
                    heads = Some(h);
                    slow = SlowWork::Recompute(
                        invalidation.or(cap_hit.then_some(Invalidation::WindowCap)),
                    );
                }
            }
        }
        let end_prob = heads.as_ref().map(|h| h.end_prob(0));
        let backbone_waypoints = heads.as_ref().map(|h| h.waypoints[0]);
        if end_prob.is_some_and(|p| p > self.cfg.end_threshold) {
            // LMDrive resets its history on an episode boundary.
            self.history.clear();
            self.notice = None;
            self.pending = Some(Invalidation::EpisodeEnd);
        }

        // Fast system.
        let snapshot = self.cache.snapshot();
        let command = match self.cfg.mode {
            Mode::Legacy => legacy_command,
            Mode::FastSlow | Mode::FrameSkip => {
                let due = self.cfg.mode == Mode::FastSlow
                    || t.is_multiple_of(self.cfg.replay_period as u64)
                    || self.last.is_none();
                if due {
                    let t0 = Instant::now();
                    let c = self.run_expert(t, frame, ego)?;
                    times.expert_ms = Some(ms(t0));
                    Some(c)
                } else {
                    None
                }
            }
        };
        let fresh = command.is_some();
        if let Some(c) = command {
            self.last = Some(c);
        }
        let last = self
            .last
            .as_ref()
            .expect("a command exists after the first tick");
        let out = TickOutput {
            tick: t,
            waypoints: last.waypoints.clone(),
            fresh,
            slow,
            visible_frames: last.visible_frames,
            staleness_ticks: (t - last.tick) + last.staleness,
            end_prob,
            backbone_waypoints,
            snapshot_version: snapshot.version,
            times: StageTimes {
                total_ms: ms(start),
                ..times
            },
        };
        self.tick += 1;
        Ok(out)
    }

    /// Rebuilds the cache from the instruction, the notice and the history
    /// (plus `extra`, the current frame of a legacy recompute when off-grid).
    fn rebuild_from_history(&mut self, extra: Option<&Frame>) -> Result<Workspace<B>> {
        let frames: Vec<FrameRef<'_>> = self
            .history
            .iter()
            .chain(extra)
            .map(|f| FrameRef {
                tick: f.tick,
                tokens: &f.tokens,
            })
            .collect();
        let instruction = self.instruction.as_deref().expect("checked by tick");
        let notice = self.notice.as_ref().map(|(t, at)| (t.as_slice(), *at));
        let model = self.model.clone();
        self.cache.rebuild(&model, instruction, &frames, notice)
    }

    fn run_expert(&mut self, t: u64, frame: &[f32], ego: &EgoState) -> Result<Command> {
        let snap = self.cache.snapshot();
        let layout = self.cache.layout(snap.buffer);
        let frames = snap.frames.saturating_sub(self.cfg.visible_lag_frames);
        let n_visible = layout.prefix_len(frames);
        let newest = if frames == 0 {
            None
        } else {
            Some(layout.frame_ticks[frames - 1])
        };
        let prev = ego.prev_waypoints.as_deref().unwrap_or(&self.own_waypoints);
        let mut state: Vec<f32> = prev.iter().flatten().copied().collect();
        state.extend_from_slice(&ego.control);
        state.push(ego.speed);
        state.extend_from_slice(&ego.target);
        let model = &self.model;
        let waypoints = model.expert.forward(
            &model.backend,
            &state,
            frame,
            self.cache.buffer(snap.buffer),
            n_visible,
            &mut self.expert_ws,
        )?;
        self.own_waypoints.copy_from_slice(&waypoints);
        Ok(Command {
            waypoints,
            tick: t,
            // With nothing visible but the instruction, the context is as old as the episode.
            staleness: newest.map_or(t, |n| t - n),
            visible_frames: frames,
        })
    }
}
