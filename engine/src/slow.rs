//! The slow system's work: appends, rebuilds and legacy recomputes, each
//! followed by the LMDrive heads, run by an `Executor` either inline on the
//! ticking thread ([`crate::agent::Execution::Sync`]) or by a `Worker`
//! thread with its own backend handle ([`crate::backend::Backend::fork`]:
//! its own CUDA stream, wgpu recorder, CPU thread pool), so that a tick
//! never waits for it ([`crate::agent::Execution::Async`]).
//!
//! A job publishes into the [`KvCache`] only after its work is complete
//! (the backend synchronized) and its hidden states were checked finite; a
//! failed job publishes nothing, and the executor then skips appends until a
//! rebuild succeeds, so that a published state is always a whole, exact
//! prefix of the history it was built from.

use crate::agent::SlowWork;
use crate::backend::{Backend, DeviceTensor};
use crate::cache::{plan_context, ContextFrame, KvCache, Published};
use crate::error::{EngineError, Result};
use crate::model::{HeadsOut, HeadsWorkspace, Model, Piece, Workspace};
use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Instant;

/// Where the slow system asks the fault hook before a job runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultSite {
    Append,
    Rebuild,
    /// A legacy full recompute.
    Recompute,
}

/// A failure the fault hook injects into one slow-system job (tests of
/// degradation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// The device runs out of memory allocating the job's buffers: the job
    /// fails before it writes anything.
    OutOfMemory,
    /// The newest frame of the job comes out of the backbone non-finite
    /// (this value, NaN or an infinity, enters it): its keys and values
    /// reach the cache buffer past the published length (an append) or in
    /// the inactive buffer (a rebuild), and the check of the hidden states
    /// must keep them unpublished.
    NonFinite(f32),
    /// A kernel launch fails after the job's kernels wrote the cache (past
    /// the published length, or the inactive buffer).
    LaunchFailure,
}

/// Asked before every slow-system job with the job's site and the tick it
/// was scheduled at; `Some(fault)` makes that job fail so.
pub type FaultHook = Arc<dyn Fn(FaultSite, u64) -> Option<Fault> + Send + Sync>;

/// The hook, shared between the agent and its executor.
pub(crate) type FaultSlot = Arc<Mutex<Option<FaultHook>>>;

/// What a job computes from.
pub(crate) enum JobInput {
    /// One frame, appended to the published state.
    Append(ContextFrame),
    /// A prefill of the whole sequence into the other buffer (a rebuild, or
    /// a legacy recompute with the current frame last).
    Prefill {
        instruction: Arc<[u32]>,
        notice: Option<(Arc<[u32]>, usize)>,
        frames: Vec<ContextFrame>,
    },
}

/// What a job is, without its input.
#[derive(Debug, Clone)]
pub(crate) struct JobMeta {
    pub work: SlowWork,
    /// The tick that scheduled it.
    pub tick: u64,
    /// The episode it belongs to (an end signal from an older one is moot).
    pub episode: u64,
    /// The cache's generation when it was scheduled: a job of an older one
    /// (a reset came between) is not run, or not published.
    pub generation: u64,
    pub submitted: Instant,
}

pub(crate) struct Job {
    pub meta: JobMeta,
    pub input: JobInput,
}

pub(crate) enum Outcome {
    /// Published as `context`; the heads at its newest frame.
    Published {
        context: Arc<Published>,
        heads: HeadsOut,
    },
    /// Not run: a job failed before it, and only a rebuild can restore an
    /// exact cache.
    Skipped,
    /// Ran, but the cache was cleared meanwhile (a reset): not published.
    Discarded,
    Failed(String),
    /// Inside [`Executor::run`] only: what a job returned.
    Ran(Result<Option<(Arc<Published>, HeadsOut)>>),
}

/// A finished job.
pub(crate) struct Done {
    pub meta: JobMeta,
    pub outcome: Outcome,
    pub started: Instant,
    pub finished: Instant,
    /// The backbone's work, to the end of its synchronize (ms).
    pub work_ms: f64,
    pub heads_ms: Option<f64>,
}

/// A job's backbone time (to the end of its synchronize) and heads time (ms).
#[derive(Default)]
struct JobTimes {
    work_ms: f64,
    heads_ms: Option<f64>,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// Runs jobs against the shared cache with its own buffers (and, on a
/// worker, its own backend handle).
pub(crate) struct Executor<B: Backend> {
    model: Arc<Model<B>>,
    cache: Arc<KvCache<B>>,
    /// The forked handle of a worker; `None`: the model's own (inline).
    own: Option<B>,
    /// One frame's rows: the append workspace.
    append_ws: Workspace<B>,
    heads_ws: HeadsWorkspace<B>,
    faults: FaultSlot,
    /// A job failed; appends wait for a successful rebuild.
    broken: bool,
}

impl<B: Backend> Executor<B> {
    pub fn new(
        model: Arc<Model<B>>,
        cache: Arc<KvCache<B>>,
        own: Option<B>,
        faults: FaultSlot,
    ) -> Result<Self> {
        let b = own.as_ref().unwrap_or(&model.backend);
        let append_ws = Workspace::new(b, &model.backbone.stack, model.config.expert.n_visual)?;
        let heads_ws = model.heads.workspace(b, 1)?;
        Ok(Executor {
            model,
            cache,
            own,
            append_ws,
            heads_ws,
            faults,
            broken: false,
        })
    }

    fn backend(&self) -> &B {
        self.own.as_ref().unwrap_or(&self.model.backend)
    }

    pub fn run(&mut self, job: Job) -> Done {
        let started = Instant::now();
        let site = match job.meta.work {
            SlowWork::Append => FaultSite::Append,
            SlowWork::Recompute(_) => FaultSite::Recompute,
            _ => FaultSite::Rebuild,
        };
        let fault = {
            let hook = self.faults.lock().unwrap_or_else(|p| p.into_inner());
            hook.as_ref().and_then(|h| h(site, job.meta.tick))
        };
        let mut times = JobTimes::default();
        let outcome = match job.input {
            JobInput::Append(_) if self.broken => Outcome::Skipped,
            JobInput::Append(frame) => {
                let _span = tracing::debug_span!("append", tick = job.meta.tick).entered();
                Outcome::Ran(self.append(frame, job.meta.generation, fault, &mut times))
            }
            JobInput::Prefill {
                instruction,
                notice,
                frames,
            } => {
                let _span = match site {
                    FaultSite::Recompute => {
                        tracing::debug_span!("recompute", tick = job.meta.tick)
                    }
                    _ => tracing::debug_span!("rebuild", tick = job.meta.tick),
                }
                .entered();
                Outcome::Ran(self.prefill(
                    job.meta.generation,
                    instruction,
                    notice,
                    frames,
                    fault,
                    &mut times,
                ))
            }
        };
        let outcome = match outcome {
            Outcome::Skipped => Outcome::Skipped,
            Outcome::Ran(Ok(Some((context, heads)))) => {
                self.broken = false;
                Outcome::Published { context, heads }
            }
            Outcome::Ran(Ok(None)) => Outcome::Discarded,
            Outcome::Ran(Err(e)) => {
                self.broken = true;
                tracing::warn!(
                    "slow system: {} of tick {} failed: {e}",
                    job.meta.work,
                    job.meta.tick
                );
                Outcome::Failed(e.to_string())
            }
            other => other,
        };
        Done {
            meta: job.meta,
            outcome,
            started,
            finished: Instant::now(),
            work_ms: times.work_ms,
            heads_ms: times.heads_ms,
        }
    }

    /// The finite check of a job's final hidden states, and the heads at `row`.
    fn check_and_heads(
        model: &Model<B>,
        b: &B,
        heads_ws: &mut HeadsWorkspace<B>,
        h: &B::Tensor,
        row: usize,
        what: &str,
        heads_ms: &mut Option<f64>,
    ) -> Result<HeadsOut> {
        let values = b.read(h)?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(EngineError::Backend(format!(
                "{what}: the backbone's hidden state is {} at row {} (of {}): nothing published",
                values[i],
                i / h.cols().max(1),
                h.rows()
            )));
        }
        let t0 = Instant::now();
        let _span = tracing::debug_span!("heads").entered();
        let heads = model.heads.run_in(b, h, &[row], heads_ws)?;
        *heads_ms = Some(ms(t0));
        Ok(heads)
    }

    fn append(
        &mut self,
        frame: ContextFrame,
        generation: u64,
        fault: Option<Fault>,
        times: &mut JobTimes,
    ) -> Result<Option<(Arc<Published>, HeadsOut)>> {
        let t0 = Instant::now();
        let rows = self.model.config.expert.n_visual;
        let Some(slot) = self.cache.append_slot(rows, generation)? else {
            return Ok(None);
        };
        if fault == Some(Fault::OutOfMemory) {
            return Err(EngineError::Backend(
                "out of memory (injected fault) before the append".into(),
            ));
        }
        let poisoned;
        let tokens: &[f32] = match fault {
            Some(Fault::NonFinite(v)) => {
                let mut t = frame.tokens.to_vec();
                t[0] = v;
                poisoned = t;
                &poisoned
            }
            _ => &frame.tokens,
        };
        let b = self.own.as_ref().unwrap_or(&self.model.backend);
        self.model.backbone.forward_shared(
            b,
            &[Piece::Embeds(tokens)],
            self.cache.buffer(slot.buffer),
            slot.start,
            &mut self.append_ws,
        )?;
        b.synchronize()?;
        times.work_ms = ms(t0);
        let heads = Self::check_and_heads(
            &self.model,
            b,
            &mut self.heads_ws,
            &self.append_ws.h,
            rows - 1,
            "append",
            &mut times.heads_ms,
        )?;
        if fault == Some(Fault::LaunchFailure) {
            return Err(EngineError::Backend(
                "kernel launch failed (injected fault) after the append wrote the cache".into(),
            ));
        }
        // The work is complete (synchronized above; the heads read back after it).
        Ok(self
            .cache
            .publish_append(&slot, frame, rows)
            .map(|p| (p, heads)))
    }

    fn prefill(
        &mut self,
        generation: u64,
        instruction: Arc<[u32]>,
        notice: Option<(Arc<[u32]>, usize)>,
        frames: Vec<ContextFrame>,
        fault: Option<Fault>,
        times: &mut JobTimes,
    ) -> Result<Option<(Arc<Published>, HeadsOut)>> {
        let t0 = Instant::now();
        let nv = self.model.config.expert.n_visual;
        let poisoned: Option<Vec<f32>> = match (fault, frames.last()) {
            (Some(Fault::NonFinite(v)), Some(f)) => {
                let mut t = f.tokens.to_vec();
                t[0] = v;
                Some(t)
            }
            _ => None,
        };
        let (mut pieces, layout) = plan_context(
            &instruction,
            &frames,
            notice.as_ref().map(|(t, at)| (&t[..], *at)),
            nv,
        );
        if let (Some(p), Some(last)) = (&poisoned, pieces.last_mut()) {
            *last = Piece::Embeds(p);
        }
        self.cache.check_fits(&layout)?;
        let n = layout.len();
        let Some(slot) = self.cache.rebuild_slot_in(generation) else {
            return Ok(None);
        };
        if fault == Some(Fault::OutOfMemory) {
            return Err(EngineError::Backend(format!(
                "out of memory (injected fault) allocating the {n}-row rebuild workspace"
            )));
        }
        let b = self.own.as_ref().unwrap_or(&self.model.backend);
        let mut ws = Workspace::new(b, &self.model.backbone.stack, n)?;
        self.model.backbone.forward_shared(
            b,
            &pieces,
            self.cache.buffer(slot.buffer),
            0,
            &mut ws,
        )?;
        b.synchronize()?;
        times.work_ms = ms(t0);
        drop(pieces);
        let row = layout.frame_ends.last().map_or(n, |e| *e) - 1;
        let heads = Self::check_and_heads(
            &self.model,
            b,
            &mut self.heads_ws,
            &ws.h,
            row,
            "rebuild",
            &mut times.heads_ms,
        )?;
        if fault == Some(Fault::LaunchFailure) {
            return Err(EngineError::Backend(
                "kernel launch failed (injected fault) after the rebuild wrote the inactive buffer"
                    .into(),
            ));
        }
        let state = Published {
            layout,
            instruction: Some(instruction),
            notice: notice.map(|(t, _)| t),
            frames,
            ..Published::default()
        };
        Ok(self.cache.publish_rebuild(slot, state).map(|p| (p, heads)))
    }
}

/// The queue between the ticking thread and the worker.
#[derive(Default)]
struct Queue {
    jobs: VecDeque<Job>,
    /// The job the worker runs now.
    running: Option<JobMeta>,
    done: Vec<Done>,
    shutdown: bool,
    /// Jobs dropped from the queue before they started (a newer rebuild or
    /// recompute covers them).
    superseded: u64,
}

struct Shared {
    q: Mutex<Queue>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Queue> {
        self.q.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The slow system's thread: takes jobs in order, runs them on its own
/// backend handle and its own thread pool, and hands back what finished.
pub(crate) struct Worker {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl Worker {
    /// Forks the model's backend, starts the thread, and waits until its
    /// executor is ready (its buffers allocated on its own handle).
    /// Its threads yield to `gate`'s sections (the agent's ticks).
    pub fn start<B: Backend>(
        model: Arc<Model<B>>,
        cache: Arc<KvCache<B>>,
        faults: FaultSlot,
        gate: Arc<crate::gate::CriticalGate>,
    ) -> Result<Worker> {
        let own = model.backend.fork()?;
        let shared = Arc::new(Shared {
            q: Mutex::new(Queue::default()),
            wake: Condvar::new(),
        });
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("fastslow-slow".into())
            .spawn(move || {
                // The slow system's CPU work goes on a pool of its own (half
                // the cores): the tick's parallel ops never queue behind it.
                let threads = std::thread::available_parallelism()
                    .map_or(1, |n| n.get() / 2)
                    .max(1);
                // Every thread of it yields to the agent's ticks (`gate`;
                // `FASTSLOW_TICK_GATE=0` turns that off, for comparisons).
                let gate =
                    (std::env::var("FASTSLOW_TICK_GATE").as_deref() != Ok("0")).then_some(gate);
                crate::gate::yield_to(gate.clone());
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("fastslow-slow-{i}"))
                    .start_handler(move |_| crate::gate::yield_to(gate.clone()))
                    .build();
                let setup = pool
                    .map_err(|e| EngineError::Backend(format!("slow system thread pool: {e}")))
                    .and_then(|pool| {
                        let exec = pool.install(|| {
                            own.enter_thread()?;
                            Executor::new(model, cache, Some(own), faults)
                        })?;
                        Ok((pool, exec))
                    });
                let (pool, mut exec) = match setup {
                    Ok(v) => {
                        let _ = ready_tx.send(Ok(()));
                        v
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                drop(ready_tx);
                loop {
                    let job = {
                        let mut q = s.lock();
                        loop {
                            if q.shutdown {
                                return;
                            }
                            if let Some(job) = q.jobs.pop_front() {
                                q.running = Some(job.meta.clone());
                                break job;
                            }
                            q = s.wake.wait(q).unwrap_or_else(|p| p.into_inner());
                        }
                    };
                    let meta = job.meta.clone();
                    let started = Instant::now();
                    let done = pool.install(|| {
                        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                            exec.backend().enter_thread()?;
                            Ok::<_, EngineError>(exec.run(job))
                        }))
                    });
                    let done = match done {
                        Ok(Ok(d)) => d,
                        Ok(Err(e)) => failed(meta, started, e.to_string()),
                        Err(panic) => {
                            exec.broken = true;
                            let msg = panic
                                .downcast_ref::<String>()
                                .cloned()
                                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                                .unwrap_or_else(|| "a panic".into());
                            failed(meta, started, format!("the slow system panicked: {msg}"))
                        }
                    };
                    let mut q = s.lock();
                    q.running = None;
                    q.done.push(done);
                    drop(q);
                    s.wake.notify_all();
                }
            })
            .map_err(|e| EngineError::Backend(format!("starting the slow system's thread: {e}")))?;
        let worker = Worker {
            shared,
            thread: Some(thread),
        };
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(worker),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(EngineError::Backend(
                "the slow system's thread ended before it was ready".into(),
            )),
        }
    }

    /// Queues `job`. A rebuild drops the appends and rebuilds still queued
    /// (it covers them); a recompute drops queued recomputes (the newest
    /// wins). Returns how many it dropped.
    pub fn submit(&self, job: Job) -> usize {
        let mut q = self.shared.lock();
        let before = q.jobs.len();
        match job.meta.work {
            SlowWork::Rebuild(_) => q.jobs.clear(),
            SlowWork::Recompute(_) => q
                .jobs
                .retain(|j| !matches!(j.meta.work, SlowWork::Recompute(_))),
            _ => {}
        }
        let dropped = before - q.jobs.len();
        q.superseded += dropped as u64;
        q.jobs.push_back(job);
        drop(q);
        self.shared.wake.notify_all();
        dropped
    }

    /// Everything that finished since the last call.
    pub fn drain(&self) -> Vec<Done> {
        std::mem::take(&mut self.shared.lock().done)
    }

    /// What runs now, and how many jobs wait behind it.
    pub fn busy(&self) -> (Option<SlowWork>, usize) {
        let q = self.shared.lock();
        (q.running.as_ref().map(|m| m.work), q.jobs.len())
    }

    /// Drops every queued job (a reset); the running one finishes.
    pub fn cancel_queued(&self) {
        let mut q = self.shared.lock();
        let n = q.jobs.len() as u64;
        q.superseded += n;
        q.jobs.clear();
    }

    pub fn superseded(&self) -> u64 {
        self.shared.lock().superseded
    }

    /// Blocks until nothing is queued or running.
    pub fn wait_idle(&self) {
        let mut q = self.shared.lock();
        while q.running.is_some() || !q.jobs.is_empty() {
            q = self.shared.wake.wait(q).unwrap_or_else(|p| p.into_inner());
        }
    }
}

fn failed(meta: JobMeta, started: Instant, msg: String) -> Done {
    Done {
        meta,
        outcome: Outcome::Failed(msg),
        started,
        finished: Instant::now(),
        work_ms: ms(started),
        heads_ms: None,
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.shared.lock().shutdown = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
