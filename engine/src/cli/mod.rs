//! The `fastslow` command line: `demo`, `synth`, `inspect`, `prefill`,
//! `replay`, `bench`, `bench-table`, `bench-plot`.

pub mod demo;
pub mod inputs;
pub mod realtime;
pub mod soak;
pub mod startup;
pub mod summary;

use crate::agent::{Agent, AgentConfig, EgoState, Mode, TickOutput};
use crate::backend::{Backend, DeviceTensor};
use crate::cache::{plan, FrameRef};
use crate::checkpoint::Checkpoint;
use crate::cpu::CpuBackend;
use crate::error::{EngineError, Result};
use crate::model::{Model, Workspace};
use crate::synth::{self, Preset};
use clap::{Parser, Subcommand, ValueEnum};
use fastslow_loader::{write_safetensors, DType, TensorHeader};
use inputs::InputFile;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Parser, Debug)]
#[command(
    name = "fastslow",
    version,
    about = "Asynchronous fast-slow VLA inference for closed-loop driving"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BackendArg {
    /// The f32 CPU reference.
    Cpu,
    /// Hand-written CUDA kernels (device 0).
    Cuda,
    /// WGSL kernels through wgpu (any GPU, or a CPU adapter such as lavapipe);
    /// WGPU_BACKEND and WGPU_ADAPTER_NAME choose the adapter.
    Wgpu,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    Fastslow,
    Legacy,
    Frameskip,
}

impl From<ModeArg> for Mode {
    fn from(m: ModeArg) -> Mode {
        match m {
            ModeArg::Fastslow => Mode::FastSlow,
            ModeArg::Legacy => Mode::Legacy,
            ModeArg::Frameskip => Mode::FrameSkip,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExecutionArg {
    /// The slow system's work inline, before the tick's expert.
    Sync,
    /// The slow system on a worker thread; ticks never wait.
    Async,
}

impl From<ExecutionArg> for crate::agent::Execution {
    fn from(e: ExecutionArg) -> crate::agent::Execution {
        match e {
            ExecutionArg::Sync => crate::agent::Execution::Sync,
            ExecutionArg::Async => crate::agent::Execution::Async,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    Tiny,
    Llama7b,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DTypeArg {
    F16,
    Bf16,
    F32,
}

impl From<DTypeArg> for DType {
    fn from(d: DTypeArg) -> DType {
        match d {
            DTypeArg::F16 => DType::F16,
            DTypeArg::Bf16 => DType::BF16,
            DTypeArg::F32 => DType::F32,
        }
    }
}

/// Schedule options shared by `demo` and `replay`.
#[derive(clap::Args, Debug, Clone)]
pub struct ScheduleArgs {
    #[arg(long, value_enum, default_value = "fastslow")]
    pub mode: ModeArg,
    /// Ticks between cache appends.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
    /// Frames the cache holds before a rebuild.
    #[arg(long, default_value_t = 40)]
    pub window_cap: usize,
    /// Frames kept (the current one included) on a window-cap rebuild.
    #[arg(long, default_value_t = 20)]
    pub keep_on_cap: usize,
    /// end_predictor probability above which the history resets.
    #[arg(long, default_value_t = 0.75)]
    pub end_threshold: f32,
    /// A tick whose measured latency is above this budget (ms) missed its deadline.
    #[arg(long, default_value_t = 50.0)]
    pub deadline_ms: f64,
}

impl ScheduleArgs {
    pub fn agent_config(&self) -> AgentConfig {
        AgentConfig {
            mode: self.mode.into(),
            k: self.k,
            window_cap: self.window_cap,
            keep_on_cap: self.keep_on_cap,
            end_threshold: self.end_threshold,
            deadline_ms: self.deadline_ms,
            ..AgentConfig::default()
        }
    }
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Drive a scripted 200-tick episode on a small random model built in memory (or a checkpoint).
    Demo {
        /// Checkpoint directory to drive instead of the in-memory tiny model.
        #[arg(long)]
        model: Option<PathBuf>,
        #[command(flatten)]
        schedule: ScheduleArgs,
        #[arg(long, default_value_t = 200)]
        ticks: usize,
        /// Seed of the random model and the scripted inputs.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
        /// Where the slow system runs: inline (sync) or on its own thread (async).
        #[arg(long, value_enum, default_value = "sync")]
        execution: ExecutionArg,
        /// Print only the summary.
        #[arg(long)]
        quiet: bool,
    },
    /// Write a random checkpoint in the real formats.
    Synth {
        #[arg(long, value_enum)]
        preset: PresetArg,
        /// Directory to write (created if absent).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "f16")]
        dtype: DTypeArg,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Validate a checkpoint and print its config and sizes, or every problem.
    Inspect {
        /// Checkpoint directory.
        dir: PathBuf,
        /// Also read every weight and refuse NaN or infinity, naming each tensor.
        #[arg(long)]
        check_values: bool,
    },
    /// Run the backbone over a whole input sequence.
    Prefill {
        /// Checkpoint directory.
        #[arg(long)]
        model: PathBuf,
        /// safetensors with `instruction` I32 `[T]`, `frames` `[F, 4, hidden]`, optional `notice` I32 `[M]` and `notice_frame` I32 `[1]`.
        #[arg(long)]
        input: PathBuf,
        /// safetensors written with `hidden` F32 [N, hidden], `waypoints` [F, 5, 2], `end_logits` [F, 2].
        #[arg(long)]
        output: PathBuf,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
    },
    /// Per-stage latency next to each stage's bandwidth and FLOP floors.
    Bench {
        /// Checkpoint directory (or use --preset).
        #[arg(long, conflicts_with = "preset")]
        model: Option<PathBuf>,
        /// A random model of this preset built in memory (fp16).
        #[arg(long, value_enum)]
        preset: Option<PresetArg>,
        /// History lengths in frames.
        #[arg(long, value_delimiter = ',', default_value = "10,20,40,100")]
        history: Vec<usize>,
        #[arg(long, default_value_t = 40)]
        instruction_tokens: usize,
        #[arg(long, default_value_t = 100)]
        runs: usize,
        #[arg(long, default_value_t = 10)]
        warmup: usize,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write DIR/results.json and the plots (latency_vs_history, timeline; SVG and PNG).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Only these stages (name prefixes, e.g. `expert,append`); all by default.
        #[arg(long, value_delimiter = ',')]
        stages: Vec<String>,
        /// Also time the whole tick with and without an append or rebuild in
        /// flight, async and sync (`--non-blocking false` skips it).
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        non_blocking: bool,
        /// An A/B in one process: a second backend and model made with these
        /// settings in the environment (comma-joined `VAR=VALUE`, e.g.
        /// `FASTSLOW_ATTN_READY=1`), the two timed in alternating rounds
        /// (A B, B A, ...), then each stage's medians and B/A per round.
        #[arg(long, value_name = "VAR=VALUE,...")]
        against: Option<String>,
        /// Rounds of the A/B (`--against`).
        #[arg(long, default_value_t = 4)]
        rounds: usize,
    },
    /// Print a `bench --json` report as a Markdown table.
    BenchTable {
        /// The JSON written by `fastslow bench --json`.
        json: PathBuf,
    },
    /// Draw a bench report's plots (SVG and PNG) from its JSON.
    BenchPlot {
        /// The JSON written by `fastslow bench` (`--out DIR`'s results.json, or `--json`).
        json: PathBuf,
        /// Directory to write the plots into (created if absent).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// A long run (100,000 ticks by default) with every kind of rebuild: host
    /// and device memory sampled as it goes, the cache checked against the window cap.
    Soak {
        /// Checkpoint directory to drive instead of the in-memory tiny model.
        #[arg(long)]
        model: Option<PathBuf>,
        #[command(flatten)]
        schedule: ScheduleArgs,
        #[arg(long, value_enum, default_value = "sync")]
        execution: ExecutionArg,
        #[arg(long, default_value_t = 100_000)]
        ticks: u64,
        /// A new instruction every this many ticks (0: never).
        #[arg(long, default_value_t = 5_000)]
        instruction_every: u64,
        /// A notice every this many ticks (0: never).
        #[arg(long, default_value_t = 1_000)]
        notice_every: u64,
        /// A reset (new episode) every this many ticks (0: never).
        #[arg(long, default_value_t = 25_000)]
        reset_every: u64,
        /// Memory is sampled every this many ticks.
        #[arg(long, default_value_t = 1_000)]
        sample_every: u64,
        /// Samples before this tick are the warm-up.
        #[arg(long, default_value_t = 10_000)]
        warmup: u64,
        #[arg(long, default_value_t = 11)]
        seed: u64,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
    },
    /// Run the agent over a recorded episode, tick by tick.
    Replay {
        /// Checkpoint directory.
        #[arg(long)]
        model: PathBuf,
        /// safetensors with `instruction` I32 `[T]`, `frames` `[ticks, 4, hidden]`, `speed` `[ticks]`, `target` `[ticks, 2]`, `control` `[ticks, 3]`, optional `prev_waypoints` `[ticks, 5, 2]`.
        #[arg(long)]
        episode: PathBuf,
        /// safetensors written with `waypoints`, `visible_frames`, `appended` (0 none, 1 append, 2 rebuild, 3 recompute), `end_prob`.
        #[arg(long)]
        output: PathBuf,
        #[command(flatten)]
        schedule: ScheduleArgs,
        /// Open-loop protocol: the expert sees the cache only up to the frame D frames back.
        #[arg(long, default_value_t = 0)]
        staleness: usize,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendArg,
        /// Where the slow system runs (default: sync; with --realtime, async).
        #[arg(long, value_enum)]
        execution: Option<ExecutionArg>,
        /// Pace the ticks at --tick-ms of wall clock, as in a vehicle: slow
        /// results are used only once done. Runs every mode of --modes and
        /// reports per mode the fresh-control fraction, the command's age,
        /// deadline misses and the staleness histogram; OUT holds --mode's run.
        #[arg(long)]
        realtime: bool,
        /// The tick period of --realtime (ms).
        #[arg(long, default_value_t = 50.0)]
        tick_ms: f64,
        /// The modes --realtime compares (--mode's run is among them).
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "fastslow,legacy,frameskip"
        )]
        modes: Vec<ModeArg>,
    },
}

/// Runs `$body` with `$b` bound to the chosen backend, opened here.
macro_rules! with_backend {
    ($arg:expr, |$b:ident| $body:expr) => {
        match $arg {
            BackendArg::Cpu => {
                let $b = CpuBackend;
                $body
            }
            BackendArg::Cuda => {
                let $b = crate::cuda::CudaBackend::new(0)?;
                $body
            }
            BackendArg::Wgpu => {
                let $b = crate::wgpu::WgpuBackend::new()?;
                $body
            }
        }
    };
}

/// Two backends of the kind `arg` names, the second made with `settings`
/// in the environment (its switches are read when it is made), bound to
/// `a` and `b` for `body` (`bench --against`).
macro_rules! with_backend_pair {
    ($arg:expr, $settings:expr, |$a:ident, $b:ident| $body:expr) => {
        match $arg {
            BackendArg::Cpu => {
                let $a = CpuBackend;
                let $b =
                    crate::bench::with_settings($settings, || Ok::<_, EngineError>(CpuBackend))?;
                $body
            }
            BackendArg::Cuda => {
                let $a = crate::cuda::CudaBackend::new(0)?;
                let $b =
                    crate::bench::with_settings($settings, || crate::cuda::CudaBackend::new(0))?;
                $body
            }
            BackendArg::Wgpu => {
                let $a = crate::wgpu::WgpuBackend::new()?;
                let $b = crate::bench::with_settings($settings, crate::wgpu::WgpuBackend::new)?;
                $body
            }
        }
    };
}

/// Runs one command.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo {
            model,
            schedule,
            ticks,
            seed,
            backend,
            execution,
            quiet,
        } => {
            let cfg = AgentConfig {
                execution: execution.into(),
                ..schedule.agent_config()
            };
            with_backend!(backend, |b| demo::run(
                b,
                model.as_deref(),
                &cfg,
                ticks,
                seed,
                quiet
            ))
        }
        Command::Synth {
            preset,
            out,
            dtype,
            seed,
        } => {
            let preset = match preset {
                PresetArg::Tiny => Preset::Tiny,
                PresetArg::Llama7b => Preset::Llama7b,
            };
            let cfg = preset.config();
            let t0 = std::time::Instant::now();
            synth::write_checkpoint(&out, &cfg, seed, dtype.into())?;
            let ck = Checkpoint::open(&out)?;
            let [(_, bp, bb), (_, ep, eb)] = ck.sizes();
            println!(
                "wrote {} ({:?}, {}, seed {seed}) in {:.1} s: backbone {:.1}M params / {:.1} MB, expert {:.1}M params / {:.1} MB",
                out.display(),
                preset,
                DType::from(dtype),
                t0.elapsed().as_secs_f64(),
                bp as f64 / 1e6,
                bb as f64 / 1e6,
                ep as f64 / 1e6,
                eb as f64 / 1e6
            );
            Ok(())
        }
        Command::Inspect { dir, check_values } => inspect(&dir, check_values),
        Command::BenchTable { json } => {
            print!("{}", read_report(&json)?.markdown());
            Ok(())
        }
        Command::BenchPlot { json, out } => {
            let report = read_report(&json)?;
            for path in crate::figures::write_plots(&report, &out)? {
                println!("wrote {}", path.display());
            }
            Ok(())
        }
        Command::Bench {
            model,
            preset,
            history,
            instruction_tokens,
            runs,
            warmup,
            backend,
            json,
            out,
            stages,
            non_blocking,
            against,
            rounds,
        } => {
            let cfg = crate::bench::BenchConfig {
                histories: history,
                instruction_tokens,
                warmup,
                runs,
                stages,
            };
            if let Some(against) = against {
                let settings = crate::bench::parse_settings(&against)?;
                return with_backend_pair!(backend, &settings, |a, b| bench_ab(
                    (a, b),
                    model.as_deref(),
                    preset,
                    &cfg,
                    (&against, rounds),
                    json.as_deref(),
                ));
            }
            with_backend!(backend, |b| bench(
                b,
                model.as_deref(),
                preset,
                &cfg,
                json.as_deref(),
                out.as_deref(),
                non_blocking
            ))
        }
        Command::Prefill {
            model,
            input,
            output,
            backend,
        } => with_backend!(backend, |b| prefill(b, &model, &input, &output)),
        Command::Soak {
            model,
            schedule,
            execution,
            ticks,
            instruction_every,
            notice_every,
            reset_every,
            sample_every,
            warmup,
            seed,
            backend,
        } => {
            let cfg = AgentConfig {
                execution: execution.into(),
                ..schedule.agent_config()
            };
            let script = crate::soak::SoakConfig {
                ticks,
                instruction_every,
                notice_every,
                reset_every,
                sample_every,
                warmup_ticks: warmup,
                seed,
            };
            with_backend!(backend, |b| soak::run(b, model.as_deref(), &cfg, &script))
        }
        Command::Replay {
            model,
            episode,
            output,
            schedule,
            staleness,
            backend,
            execution,
            realtime,
            tick_ms,
            modes,
        } => {
            let default = if realtime {
                ExecutionArg::Async
            } else {
                ExecutionArg::Sync
            };
            let cfg = AgentConfig {
                visible_lag_frames: staleness,
                execution: execution.unwrap_or(default).into(),
                ..schedule.agent_config()
            };
            if !(tick_ms > 0.0 && tick_ms.is_finite()) {
                return Err(EngineError::input(format!(
                    "--tick-ms {tick_ms}: the tick period must be a positive number of milliseconds"
                )));
            }
            let pacing = realtime.then(|| Pacing {
                tick_ms,
                modes: modes.into_iter().map(Mode::from).collect(),
            });
            with_backend!(backend, |b| replay(
                b,
                &model,
                &episode,
                &output,
                cfg,
                pacing.as_ref()
            ))
        }
    }
}

/// A weight source that advances a progress bar by the bytes of each tensor
/// the model fetches (drawn on stderr when it is a terminal).
struct WithProgress<'a> {
    inner: &'a Checkpoint,
    bar: indicatif::ProgressBar,
}

impl crate::checkpoint::WeightSource for WithProgress<'_> {
    fn tensor(&self, name: &str) -> Option<fastslow_loader::TensorView<'_>> {
        let t = self.inner.tensor(name)?;
        self.bar.inc(t.bytes.len() as u64);
        Some(t)
    }
    fn backbone_names(&self) -> crate::model::names::BackboneNames {
        self.inner.backbone_names()
    }
    fn dtype_counts(&self) -> BTreeMap<DType, usize> {
        self.inner.dtype_counts()
    }
}

/// A report written by `fastslow bench`.
fn read_report(json: &Path) -> Result<crate::bench::Report> {
    let text = std::fs::read_to_string(json).map_err(|source| EngineError::Io {
        path: json.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text)
        .map_err(|e| EngineError::input(format!("{}: not a bench report ({e})", json.display())))
}

/// Uploads a validated checkpoint with a progress bar.
fn load_model<B: Backend>(backend: B, ck: &Checkpoint) -> Result<Model<B>> {
    let total: usize = ck.sizes().iter().map(|(_, _, bytes)| bytes).sum();
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "loading {bar:40} {bytes}/{total_bytes} {bytes_per_sec} {eta}",
        )
        .expect("a valid template"),
    );
    let model = Model::load(
        backend,
        &WithProgress {
            inner: ck,
            bar: bar.clone(),
        },
        &ck.config,
    );
    bar.finish_and_clear();
    model
}

fn bench<B: Backend>(
    backend: B,
    dir: Option<&Path>,
    preset: Option<PresetArg>,
    cfg: &crate::bench::BenchConfig,
    json: Option<&Path>,
    out: Option<&Path>,
    non_blocking: bool,
) -> Result<()> {
    if cfg.runs == 0 || cfg.histories.is_empty() {
        return Err(EngineError::input(
            "bench needs at least one run and one history length",
        ));
    }
    let t0 = std::time::Instant::now();
    let model = bench_model(backend, dir, preset)?;
    println!("model loaded in {:.1} s", t0.elapsed().as_secs_f64());
    let mut report = crate::bench::run(&model, cfg)?;
    if non_blocking {
        let model = Arc::new(model);
        report.non_blocking =
            crate::bench::non_blocking(&model, cfg, report.copy_gbps, report.matrix_tflops)?;
    }
    report.stamp(&crate::figures::command_line(std::env::args()))?;
    if let Some(dir) = out {
        for path in crate::figures::write_results(&report, dir)? {
            println!("wrote {}", path.display());
        }
    }
    if let Some(path) = json {
        write_json(path, &report)?;
    }
    Ok(())
}

/// `value` as pretty JSON at `path`, whole or not at all.
fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("reports serialize");
    fastslow_loader::write_text_atomic(path, &text).map_err(|source| EngineError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// `bench --against`: backend A as the environment is, B made under the
/// settings; both load the same model, then `rounds` rounds time every
/// stage on each in turn (A then B, then B then A, ...), so that both see
/// the same card, clocks and copy ceiling. Prints each round's rows, then
/// the A/B table ([`crate::bench::ab_table`]); `json`: both sides' reports.
fn bench_ab<B: Backend>(
    (a, b): (B, B),
    dir: Option<&Path>,
    preset: Option<PresetArg>,
    cfg: &crate::bench::BenchConfig,
    (against, rounds): (&str, usize),
    json: Option<&Path>,
) -> Result<()> {
    if cfg.runs == 0 || cfg.histories.is_empty() || rounds == 0 {
        return Err(EngineError::input(
            "bench --against needs at least one run, one history length and one round",
        ));
    }
    let t0 = std::time::Instant::now();
    let models = [bench_model(a, dir, preset)?, bench_model(b, dir, preset)?];
    println!(
        "models A and B loaded in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let names = ["A (as the environment is)", against];
    let mut reports: [Vec<crate::bench::Report>; 2] = [Vec::new(), Vec::new()];
    for round in 0..rounds {
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for side in order {
            println!("=== round {} of {rounds}, {}", round + 1, names[side]);
            reports[side].push(crate::bench::run(&models[side], cfg)?);
        }
    }
    print!(
        "{}",
        crate::bench::ab_table(against, &reports[0], &reports[1])
    );
    if let Some(path) = json {
        let both = serde_json::json!({
            "command": crate::figures::command_line(std::env::args()),
            "against": against,
            "a": reports[0],
            "b": reports[1],
        });
        write_json(path, &both)?;
    }
    Ok(())
}

/// The bench's model: the checkpoint in `dir`, else the preset built in
/// memory (fp16, seed 0: the same weights every time).
fn bench_model<B: Backend>(
    backend: B,
    dir: Option<&Path>,
    preset: Option<PresetArg>,
) -> Result<Model<B>> {
    match (dir, preset) {
        (Some(dir), _) => {
            let ck = Checkpoint::open(dir)?;
            load_model(backend, &ck)
        }
        (None, p) => {
            let preset = if p == Some(PresetArg::Llama7b) {
                Preset::Llama7b
            } else {
                Preset::Tiny
            };
            let mc = preset.config();
            let w = synth::in_memory(&mc, 0, DType::F16);
            Model::load(backend, &w, &mc)
        }
    }
}

fn inspect(dir: &Path, check_values: bool) -> Result<()> {
    let ck = Checkpoint::open(dir)?;
    if check_values {
        fastslow_loader::LoadError::check(ck.check_values())?;
    }
    let b = &ck.config.backbone;
    let e = &ck.config.expert;
    println!("checkpoint {}: valid", dir.display());
    println!(
        "backbone: {} layers, hidden {}, ffn {}, {} heads ({} kv) x {}, vocab {}, eps {:e}, rope theta {} (linear factor {}), max positions {}",
        b.num_hidden_layers, b.hidden_size, b.intermediate_size, b.num_attention_heads, b.num_key_value_heads, b.head_dim,
        b.vocab_size, b.rms_norm_eps, b.rope_theta, b.rope_linear_factor, b.max_position_embeddings
    );
    println!(
        "expert:   {} layers, d_model {}, d_ff {}, {} heads ({} kv) x {}, {} waypoints, {} visual tokens, state {}",
        e.layers, e.d_model, e.d_ff, e.heads, e.kv_heads, e.head_dim, e.n_waypoints, e.n_visual, e.state_dim
    );
    let [(bn, bp, bb), (en, ep, eb)] = ck.sizes();
    let dtypes = |s: &fastslow_loader::TensorStore| {
        s.dtype_counts()
            .iter()
            .map(|(d, n)| format!("{n} {d}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!(
        "backbone + heads: {bn} tensors ({}) in {} file(s), {:.3}M parameters, {:.1} MB",
        dtypes(&ck.backbone),
        ck.backbone.files().len(),
        bp as f64 / 1e6,
        bb as f64 / 1e6
    );
    println!(
        "expert:           {en} tensors ({}), {:.3}M parameters, {:.1} MB",
        dtypes(&ck.expert),
        ep as f64 / 1e6,
        eb as f64 / 1e6
    );
    println!(
        "tensor names: {}",
        if ck.names.prefix.is_empty() {
            "bare LlamaModel (no `model.` prefix)"
        } else {
            "LlamaForCausalLM (`model.` prefix)"
        }
    );
    if check_values {
        println!(
            "values: all {} parameters finite (no NaN or infinity)",
            bp + ep
        );
    }
    Ok(())
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn i32_bytes(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// `replay --realtime`: the tick period and the modes compared.
pub struct Pacing {
    pub tick_ms: f64,
    pub modes: Vec<Mode>,
}

/// A real-time replay's per-tick telemetry, as output tensors.
fn telemetry_tensors(outs: &[TickOutput]) -> Vec<(TensorHeader, Vec<u8>)> {
    let n = outs.len();
    let f = |name: &str, v: Vec<f32>| (TensorHeader::new(name, DType::F32, &[n]), f32_bytes(&v));
    let i = |name: &str, v: Vec<i32>| (TensorHeader::new(name, DType::I32, &[n]), i32_bytes(&v));
    let u = |name: &str, v: Vec<u8>| (TensorHeader::new(name, DType::U8, &[n]), v);
    vec![
        f(
            "latency_ms",
            outs.iter().map(|o| o.latency_ms as f32).collect(),
        ),
        u(
            "deadline_missed",
            outs.iter().map(|o| u8::from(o.deadline_missed)).collect(),
        ),
        u("fresh", outs.iter().map(|o| u8::from(o.fresh)).collect()),
        f(
            "command_age_ms",
            outs.iter().map(|o| o.command_age_ms as f32).collect(),
        ),
        i(
            "staleness_ticks",
            outs.iter().map(|o| o.staleness_ticks as i32).collect(),
        ),
        f(
            "staleness_ms",
            outs.iter().map(|o| o.staleness_ms as f32).collect(),
        ),
        i(
            "snapshot_version",
            outs.iter().map(|o| o.snapshot_version as i32).collect(),
        ),
    ]
}

/// Writes output tensors atomically (a temporary file renamed into place).
fn write_output(path: &Path, tensors: Vec<(TensorHeader, Vec<u8>)>) -> Result<()> {
    let refs: Vec<(TensorHeader, &[u8])> = tensors
        .iter()
        .map(|(h, b)| (h.clone(), b.as_slice()))
        .collect();
    write_safetensors(path, &BTreeMap::new(), &refs).map_err(|source| EngineError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// `fastslow prefill`: the backbone over `[instruction | frames (notice)]`.
pub fn prefill<B: Backend>(
    backend: B,
    model_dir: &Path,
    input: &Path,
    output: &Path,
) -> Result<()> {
    // Validate the checkpoint and the input before uploading any weight.
    let ck = Checkpoint::open(model_dir)?;
    let c = ck.config.clone();
    let (hidden, nv) = (c.backbone.hidden_size, c.expert.n_visual);
    let inputs::PrefillInput {
        instruction,
        frames,
        notice,
    } = inputs::read_prefill_input(InputFile::open(input)?, &c)?;

    let frame_refs: Vec<FrameRef<'_>> = frames
        .chunks_exact(nv * hidden)
        .enumerate()
        .map(|(i, t)| FrameRef {
            tick: i as u64,
            tokens: t,
        })
        .collect();
    let (pieces, layout) = plan(
        &instruction,
        &frame_refs,
        notice.as_ref().map(|(t, i)| (t.as_slice(), *i)),
        nv,
    );
    let n = layout.len();
    if n > c.backbone.max_position_embeddings {
        return Err(EngineError::input(format!(
            "{}: the sequence has {n} positions, more than max_position_embeddings {}",
            input.display(),
            c.backbone.max_position_embeddings
        )));
    }
    let model = load_model(backend, &ck)?;
    let b = &model.backend;
    crate::memory::check_kv_fits(b, model.kv_shape(n), 1)?;
    let mut kv = b.alloc_kv(model.kv_shape(n))?;
    let mut ws = Workspace::new(b, &model.backbone.stack, n)?;
    let t0 = std::time::Instant::now();
    model.backbone.forward(b, &pieces, &mut kv, 0, &mut ws)?;
    let heads = model.heads.run(b, &ws.h, &layout.frame_last_tokens())?;
    b.synchronize()?;
    let elapsed = t0.elapsed();
    let h = b.read(&ws.h)?;
    let nf = layout.frames();
    let wp: Vec<f32> = heads
        .waypoints
        .iter()
        .flatten()
        .flatten()
        .copied()
        .collect();
    let end: Vec<f32> = heads.end_logits.iter().flatten().copied().collect();
    write_output(
        output,
        vec![
            (
                TensorHeader::new("hidden", DType::F32, &[n, ws.h.cols()]),
                f32_bytes(&h),
            ),
            (
                TensorHeader::new("waypoints", DType::F32, &[nf, 5, 2]),
                f32_bytes(&wp),
            ),
            (
                TensorHeader::new("end_logits", DType::F32, &[nf, 2]),
                f32_bytes(&end),
            ),
        ],
    )?;
    println!(
        "prefill on {}: {n} tokens ({} instruction, {nf} frames{}) in {:.2} ms -> {}",
        b.name(),
        instruction.len(),
        notice.as_ref().map_or(String::new(), |(t, i)| format!(
            ", notice of {} before frame {i}",
            t.len()
        )),
        elapsed.as_secs_f64() * 1e3,
        output.display()
    );
    Ok(())
}

/// `fastslow replay`: the agent over a recorded episode.
pub fn replay<B: Backend>(
    backend: B,
    model_dir: &Path,
    episode: &Path,
    output: &Path,
    cfg: AgentConfig,
    pacing: Option<&Pacing>,
) -> Result<()> {
    let mut startup = startup::Startup::begin("start + backend open");
    let ck = Checkpoint::open(model_dir)?;
    startup.phase("memory map + validation");
    let c = ck.config.clone();
    let (hidden, nv, nw) = (
        c.backbone.hidden_size,
        c.expert.n_visual,
        c.expert.n_waypoints,
    );
    let inputs::Episode {
        instruction,
        frames,
        speed,
        target,
        control,
        prev_waypoints: prev,
    } = inputs::read_episode(InputFile::open(episode)?, &c)?;
    let ticks = speed.len();
    startup.phase("episode read + validation");

    let model = Arc::new(load_model(backend, &ck)?);
    model.backend.synchronize()?;
    startup.phase("upload");
    let bytes: usize = ck.sizes().iter().map(|(_, _, b)| b).sum();
    startup.annotate_last(|secs| startup::rate(bytes, secs));
    let ego_at = |t: usize| EgoState {
        prev_waypoints: prev.as_ref().map(|p| {
            p[t * nw * 2..(t + 1) * nw * 2]
                .chunks_exact(2)
                .map(|c| [c[0], c[1]])
                .collect()
        }),
        control: [control[3 * t], control[3 * t + 1], control[3 * t + 2]],
        speed: speed[t],
        target: [target[2 * t], target[2 * t + 1]],
    };
    let frame_at = |t: usize| &frames[t * nv * hidden..(t + 1) * nv * hidden];
    let new_agent = |cfg: &AgentConfig| -> Result<Agent<B>> {
        let mut agent = Agent::new(model.clone(), cfg.clone())?;
        agent.set_instruction(&instruction).map_err(|e| {
            EngineError::input(format!("{}: tensor `instruction`: {e}", episode.display()))
        })?;
        Ok(agent)
    };
    let mut agent = new_agent(&cfg)?;
    startup.phase("agent setup");
    let (outs, late) = {
        let mut tick = |t: usize| -> Result<TickOutput> {
            let out = agent.tick(frame_at(t), &ego_at(t))?;
            if t == 0 {
                startup.phase("first tick");
            }
            // Between ticks: the next tick recorded ahead (wgpu).
            agent.prepare()?;
            Ok(out)
        };
        match pacing {
            Some(p) => realtime::paced(ticks, p.tick_ms, &mut tick)?,
            None => ((0..ticks).map(&mut tick).collect::<Result<Vec<_>>>()?, 0),
        }
    };
    drop(agent);
    let wp: Vec<f32> = outs
        .iter()
        .flat_map(|o| o.waypoints.iter().flatten().copied())
        .collect();
    let visible: Vec<i32> = outs.iter().map(|o| o.visible_frames as i32).collect();
    let appended: Vec<u8> = outs.iter().map(|o| o.slow.code()).collect();
    let end: Vec<f32> = outs
        .iter()
        .map(|o| o.end_prob.unwrap_or(f32::NAN))
        .collect();
    write_output(
        output,
        vec![
            (
                TensorHeader::new("waypoints", DType::F32, &[ticks, nw, 2]),
                f32_bytes(&wp),
            ),
            (
                TensorHeader::new("visible_frames", DType::I32, &[ticks]),
                i32_bytes(&visible),
            ),
            (TensorHeader::new("appended", DType::U8, &[ticks]), appended),
            (
                TensorHeader::new("end_prob", DType::F32, &[ticks]),
                f32_bytes(&end),
            ),
        ]
        .into_iter()
        .chain(
            pacing
                .map(|_| telemetry_tensors(&outs))
                .into_iter()
                .flatten(),
        )
        .collect(),
    )?;
    println!(
        "replay on {} ({} mode, k {}, staleness {}): {ticks} ticks -> {} ({} execution{})",
        model.backend.name(),
        cfg.mode,
        cfg.k,
        cfg.visible_lag_frames,
        output.display(),
        cfg.execution,
        if pacing.is_some() { ", real time" } else { "" }
    );
    if ticks > 0 {
        println!("{}", startup.line());
    }
    summary::print(&outs);
    if let Some(p) = pacing {
        let mut reports = Vec::new();
        for &mode in &p.modes {
            if mode == cfg.mode {
                reports.push(realtime::ModeReport::of(
                    mode,
                    cfg.execution,
                    cfg.deadline_ms,
                    &outs,
                    late,
                ));
                continue;
            }
            let mode_cfg = AgentConfig {
                mode,
                ..cfg.clone()
            };
            let mut agent = new_agent(&mode_cfg)?;
            let (o, late) = realtime::paced(ticks, p.tick_ms, |t| {
                let out = agent.tick(frame_at(t), &ego_at(t))?;
                agent.prepare()?;
                Ok(out)
            })?;
            reports.push(realtime::ModeReport::of(
                mode,
                cfg.execution,
                cfg.deadline_ms,
                &o,
                late,
            ));
        }
        if !p.modes.contains(&cfg.mode) {
            reports.insert(
                0,
                realtime::ModeReport::of(cfg.mode, cfg.execution, cfg.deadline_ms, &outs, late),
            );
        }
        realtime::print(p.tick_ms, &reports);
    }
    Ok(())
}
