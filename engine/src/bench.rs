//! `fastslow bench`: per-stage latency on any backend, each stage next to its
//! floor: the bytes it must move over the copy bandwidth and the FLOPs it
//! must do over the matrix rate, both measured in the same run on the same
//! device with the backend's own ops (a device-to-device copy; its own
//! GEMM). Timed with the backend's timers (CUDA events) after warm-up.

use crate::backend::{Act, Backend, DeviceTensor, HostWork};
use crate::cache::{plan, FrameRef};
use crate::checkpoint::ModelConfig;
use crate::error::{EngineError, Result};
use crate::model::{LayerWeights, Model, Piece, Workspace};
use crate::synth::Rng;
use serde::Serialize;

/// Bytes that must move and FLOPs that must be done by one stage.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize)]
pub struct Cost {
    pub bytes: f64,
    pub flops: f64,
}

/// Parameters of one backbone layer, of all layers, and of the expert.
fn params(c: &ModelConfig) -> (f64, f64, f64, f64) {
    let b = &c.backbone;
    let (h, qw, kvw) = (
        b.hidden_size as f64,
        (b.num_attention_heads * b.head_dim) as f64,
        (b.num_key_value_heads * b.head_dim) as f64,
    );
    let layer = h * (qw + 2.0 * kvw) + qw * h + 3.0 * h * b.intermediate_size as f64 + 2.0 * h;
    let heads = 2.0 * (h * h + h) + h * 12.0 + 12.0;
    let e = &c.expert;
    let (d, eq, ekv) = (
        e.d_model as f64,
        (e.heads * e.head_dim) as f64,
        (e.kv_heads * e.head_dim) as f64,
    );
    let elayer = d * (eq + 2.0 * ekv) + eq * d + 3.0 * d * e.d_ff as f64 + 2.0 * d;
    let expert = e.layers as f64 * elayer
        + d * (e.state_dim as f64 + d + 2.0)
        + d * (h + 1.0)
        + (e.tokens() + e.n_waypoints) as f64 * d
        + d * (d + 1.0)
        + 2.0 * d
        + 2.0;
    (layer, b.num_hidden_layers as f64 * layer, heads, expert)
}

/// Cache bytes per position (keys and values, all layers, fp16).
fn cache_bytes_per_pos(c: &ModelConfig, value_bytes: f64) -> f64 {
    let b = &c.backbone;
    2.0 * (b.num_hidden_layers * b.num_key_value_heads * b.head_dim) as f64 * value_bytes
}

/// The floors of each stage at `n_cached` cache positions (fp16 storage).
pub struct Costs;

impl Costs {
    /// The expert's tick: its weights once, the visible cache once.
    pub fn expert(c: &ModelConfig, n_visible: usize) -> Cost {
        let (_, _, _, p) = params(c);
        let e = &c.expert;
        let attn = 4.0
            * (e.layers * e.heads * e.head_dim) as f64
            * e.tokens() as f64
            * (n_visible + e.tokens()) as f64;
        Cost {
            bytes: 2.0 * p + cache_bytes_per_pos(c, 2.0) * n_visible as f64,
            flops: 2.0 * p * e.tokens() as f64 + attn,
        }
    }

    /// The expert's attention of one layer over `n_visible` positions.
    pub fn expert_attention_layer(c: &ModelConfig, n_visible: usize) -> Cost {
        let e = &c.expert;
        Cost {
            bytes: cache_bytes_per_pos(c, 2.0) / c.backbone.num_hidden_layers as f64
                * n_visible as f64,
            flops: 4.0 * (e.heads * e.head_dim) as f64 * e.tokens() as f64 * n_visible as f64,
        }
    }

    /// `n` new tokens after `start` cached ones: the layer weights once, the
    /// cache read once and the new keys and values written once.
    pub fn backbone(c: &ModelConfig, start: usize, n: usize) -> Cost {
        let (_, layers, _, _) = params(c);
        let b = &c.backbone;
        let attn = 2.0
            * (b.num_hidden_layers * b.num_attention_heads * b.head_dim) as f64
            * n as f64
            * (2 * start + n) as f64;
        Cost {
            bytes: 2.0 * layers + cache_bytes_per_pos(c, 2.0) * (start + n) as f64,
            flops: 2.0 * layers * n as f64 + attn,
        }
    }

    pub fn heads(c: &ModelConfig) -> Cost {
        let (_, _, p, _) = params(c);
        Cost {
            bytes: 2.0 * p,
            flops: 2.0 * p,
        }
    }
}

/// Median, p90, p99 of `samples` (ms).
#[derive(Debug, Clone, Copy, Serialize, serde::Deserialize)]
pub struct Timing {
    pub median_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    /// The fastest run (0 in reports made before it was recorded).
    #[serde(default)]
    pub min_ms: f64,
    pub runs: usize,
    /// The median of the device's own time where the timing is wall clock
    /// and the backend has device timestamps (wgpu): the difference to
    /// `median_ms` is host recording, submitting and waiting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device_median_ms: Option<f64>,
    /// The host's recording and submitting, mean a run, where the backend
    /// counts it ([`Backend::host_work`]: wgpu).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host: Option<HostWork>,
}

impl Timing {
    pub fn of(mut samples: Vec<f64>) -> Timing {
        samples.sort_by(|a, b| a.total_cmp(b));
        let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
        Timing {
            median_ms: at(0.5),
            p90_ms: at(0.9),
            p99_ms: at(0.99),
            min_ms: samples[0],
            runs: samples.len(),
            device_median_ms: None,
            host: None,
        }
    }

    /// Every figure times `factor` (a per-layer share of a whole-stack run).
    pub fn scaled(self, factor: f64) -> Timing {
        Timing {
            median_ms: self.median_ms * factor,
            p90_ms: self.p90_ms * factor,
            p99_ms: self.p99_ms * factor,
            min_ms: self.min_ms * factor,
            runs: self.runs,
            device_median_ms: self.device_median_ms.map(|d| d * factor),
            host: self.host.map(|h| h.scaled(factor)),
        }
    }
}

/// One row of the report.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct StageReport {
    pub stage: String,
    pub history_frames: usize,
    pub timing: Timing,
    pub cost: Cost,
    /// Bytes over the measured copy bandwidth (ms).
    pub bytes_floor_ms: f64,
    /// FLOPs over the measured matrix rate (ms).
    pub flops_floor_ms: f64,
    /// Median over the larger floor.
    pub ratio: f64,
}

impl StageReport {
    /// A stage's timing next to its floors at the measured ceilings.
    pub fn new(
        stage: &str,
        history_frames: usize,
        timing: Timing,
        cost: Cost,
        copy_gbps: f64,
        matrix_tflops: f64,
    ) -> Self {
        let bytes_floor_ms = cost.bytes / (copy_gbps * 1e9) * 1e3;
        let flops_floor_ms = cost.flops / (matrix_tflops * 1e12) * 1e3;
        StageReport {
            stage: stage.into(),
            history_frames,
            timing,
            cost,
            bytes_floor_ms,
            flops_floor_ms,
            ratio: timing.median_ms / bytes_floor_ms.max(flops_floor_ms),
        }
    }

    /// The bandwidth (GB/s) and matrix rate (TFLOP/s) the median implies.
    pub fn achieved(&self) -> (f64, f64) {
        let secs = self.timing.median_ms * 1e-3;
        (self.cost.bytes / secs / 1e9, self.cost.flops / secs / 1e12)
    }
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Report {
    pub backend: String,
    /// The device's name (the GPU, or the CPU model), from the backend.
    #[serde(default)]
    pub card: String,
    /// Its driver, from the backend ("" where it has none).
    #[serde(default)]
    pub driver: String,
    /// When the run ended, UTC, `YYYY-MM-DDTHH:MM:SSZ` ([`Report::stamp`]).
    #[serde(default)]
    pub date_utc: String,
    /// The machine's host name.
    #[serde(default)]
    pub host: String,
    /// The exact command line that produced the report.
    #[serde(default)]
    pub command: String,
    /// Device-to-device copy, bytes read plus written, GB/s.
    pub copy_gbps: f64,
    /// The backend's own GEMM on a large square problem, TFLOP/s.
    pub matrix_tflops: f64,
    pub instruction_tokens: usize,
    pub stages: Vec<StageReport>,
    /// One simulated second of the agent in each mode (what runs at which
    /// tick), for the timeline figure; empty in reports made before it was
    /// recorded ([`crate::figures`] then simulates it).
    #[serde(default)]
    pub schedules: Vec<crate::figures::ModeSchedule>,
    /// The tick with and without slow work in flight ([`non_blocking`]);
    /// empty where it was not measured.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub non_blocking: Vec<StageReport>,
}

/// Times `f` `runs` times after `warmup` untimed runs.
pub fn time<B: Backend>(
    b: &B,
    warmup: usize,
    runs: usize,
    f: impl FnMut() -> Result<()>,
) -> Result<Timing> {
    time_between(b, warmup, runs, f, || Ok(()))
}

/// `op(i)` for each `i < count`, in one graph where the backend has graphs
/// (as the tick runs its kernels: one after the other, overlapping where the
/// backend lets them), timed as one run and divided by `count`.
fn time_per_call<B: Backend>(
    b: &B,
    cfg: &BenchConfig,
    count: usize,
    mut op: impl FnMut(usize) -> Result<()>,
) -> Result<Timing> {
    let mut all = || -> Result<()> { (0..count).try_for_each(&mut op) };
    // Once directly first: lazy device allocations must not happen inside a capture.
    all()?;
    let all = std::cell::RefCell::new(all);
    let graph = b.capture(&mut *all.borrow_mut())?;
    // A graph used up by its replay (wgpu's recorded work) is recorded
    // again between runs, outside the timer.
    Ok(time_between(
        b,
        cfg.warmup,
        cfg.runs,
        || match &graph {
            Some(g) if b.graph_ready(g) => b.replay(g),
            _ => (*all.borrow_mut())(),
        },
        || match &graph {
            Some(g) if !b.graph_ready(g) => b.rearm(g, &mut *all.borrow_mut()),
            _ => Ok(()),
        },
    )?
    .scaled(1.0 / count as f64))
}

/// [`time`] with `between` run after every run, outside the timer (the
/// expert tick's `prepare`: what an agent does between ticks).
pub fn time_between<B: Backend>(
    b: &B,
    warmup: usize,
    runs: usize,
    mut f: impl FnMut() -> Result<()>,
    mut between: impl FnMut() -> Result<()>,
) -> Result<Timing> {
    for _ in 0..warmup {
        f()?;
        between()?;
    }
    b.synchronize()?;
    // A profile (where the backend keeps one) of these runs only.
    let _ = b.profile_report();
    let host_before = b.host_work();
    let mut samples = Vec::with_capacity(runs);
    let mut device = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = b.start_timer()?;
        f()?;
        samples.push(b.elapsed_ms(&t)?);
        device.extend(b.last_device_ms());
        between()?;
    }
    let mut timing = Timing::of(samples);
    if device.len() == runs && runs > 0 {
        timing.device_median_ms = Some(Timing::of(device).median_ms);
    }
    if let (Some(before), Some(after)) = (host_before, b.host_work()) {
        timing.host = Some(after.per_run_since(before, runs));
    }
    Ok(timing)
}

/// A backend's per-kernel profile as a table ([`Backend::profile_report`]):
/// `heading`, then one line a label (kernel and grid), the most time
/// first: launches a run, us a run, us a launch, share of the profiled
/// time; then the total. `rows` are (label, total nanoseconds, launches)
/// over `runs` runs.
pub fn time_table(heading: &str, runs: u64, rows: &[(String, f64, u64)]) -> String {
    let per_run = runs.max(1) as f64;
    let total: f64 = rows.iter().map(|r| r.1).sum();
    let mut sorted: Vec<&(String, f64, u64)> = rows.iter().collect();
    sorted.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut out = format!(
        "  {heading}, mean of {runs} profiled runs:\n  {:<52} {:>9} {:>11} {:>11} {:>6}\n",
        "kernel", "per run", "us a run", "us each", "share"
    );
    for (label, ns, n) in sorted {
        out += &format!(
            "  {:<52} {:>9.1} {:>11.2} {:>11.2} {:>5.1}%\n",
            label,
            *n as f64 / per_run,
            ns / per_run * 1e-3,
            ns / (*n).max(1) as f64 * 1e-3,
            100.0 * ns / total.max(f64::MIN_POSITIVE)
        );
    }
    out += &format!(
        "  {:<52} {:>9.1} {:>11.2}",
        "all",
        rows.iter().map(|r| r.2).sum::<u64>() as f64 / per_run,
        total / per_run * 1e-3
    );
    out
}

/// `--against`'s settings: comma-joined `VAR=VALUE` pairs.
pub fn parse_settings(text: &str) -> Result<Vec<(String, String)>> {
    text.split(',')
        .filter(|p| !p.trim().is_empty())
        .map(|p| match p.trim().split_once('=') {
            Some((k, v)) if !k.is_empty() && !k.contains(char::is_whitespace) => {
                Ok((k.to_string(), v.to_string()))
            }
            _ => Err(EngineError::input(format!(
                "--against {text:?}: {p:?} is not VAR=VALUE"
            ))),
        })
        .collect::<Result<Vec<_>>>()
        .and_then(|v| {
            if v.is_empty() {
                Err(EngineError::input("--against names no setting"))
            } else {
                Ok(v)
            }
        })
}

/// `f` with `settings` in the process's environment, which is as before
/// afterwards, whatever `f` returned. For making a backend whose switches
/// are read when it is made, from the main thread before any work starts
/// (no other thread reads the environment then).
pub fn with_settings<T, E>(
    settings: &[(String, String)],
    f: impl FnOnce() -> std::result::Result<T, E>,
) -> Result<T>
where
    EngineError: From<E>,
{
    let before: Vec<(String, Option<std::ffi::OsString>)> = settings
        .iter()
        .map(|(k, _)| (k.clone(), std::env::var_os(k)))
        .collect();
    for (k, v) in settings {
        std::env::set_var(k, v);
    }
    let out = f();
    for (k, v) in before {
        match v {
            Some(v) => std::env::set_var(&k, v),
            None => std::env::remove_var(&k),
        }
    }
    Ok(out?)
}

/// The A/B table of `bench --against`: for every stage and history the
/// median over the rounds of A's and of B's medians, the median of the
/// rounds' B/A and its range, then both sides' copy ceilings.
pub fn ab_table(against: &str, a: &[Report], b: &[Report]) -> String {
    let median = |mut v: Vec<f64>| {
        v.sort_by(|x, y| x.total_cmp(y));
        match v.len() {
            0 => f64::NAN,
            n if n % 2 == 1 => v[n / 2],
            n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
        }
    };
    let mut s = format!(
        "A/B over {} rounds, B = {against}:\n{:<32} {:>5} {:>10} {:>10} {:>7} {:>17}\n",
        a.len().min(b.len()),
        "stage",
        "hist",
        "A ms",
        "B ms",
        "B/A",
        "rounds' B/A"
    );
    let Some(first) = a.first() else {
        return s;
    };
    for row in &first.stages {
        let (stage, h) = (row.stage.as_str(), row.history_frames);
        let pairs: Vec<(f64, f64)> = a
            .iter()
            .zip(b)
            .filter_map(|(ra, rb)| Some((ra.median_ms(stage, h)?, rb.median_ms(stage, h)?)))
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let ratios: Vec<f64> = pairs.iter().map(|(x, y)| y / x).collect();
        let (lo, hi) = ratios
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &r| {
                (l.min(r), h.max(r))
            });
        s += &format!(
            "{:<32} {:>5} {:>10.4} {:>10.4} {:>7.4} {:>8.4}-{:<8.4}\n",
            stage,
            h,
            median(pairs.iter().map(|p| p.0).collect()),
            median(pairs.iter().map(|p| p.1).collect()),
            median(ratios),
            lo,
            hi
        );
    }
    let ceilings = |r: &[Report]| median(r.iter().map(|x| x.copy_gbps).collect());
    s += &format!(
        "copy ceilings (median of the rounds): A {} GB/s, B {} GB/s\n",
        sig3(ceilings(a)),
        sig3(ceilings(b))
    );
    s
}

/// `v` with three significant digits and no exponent (2321, 92.3, 0.314):
/// the rates span a CPU adapter's fractions of a GB/s to an H100's TB/s.
fn sig3(v: f64) -> String {
    let decimals = if !v.is_finite() || v == 0.0 || v.abs() >= 100.0 {
        0
    } else {
        (2.0 - v.abs().log10().floor()).clamp(0.0, 6.0) as usize
    };
    format!("{v:.decimals$}")
}

/// How long [`ceilings`] runs each of its ops before timing it.
const CEILING_WARMUP: std::time::Duration = std::time::Duration::from_millis(200);

/// Runs `f` until `wall` has passed (at least once), waiting for the device
/// after each run so that the time is the device's, not the queue's.
fn warm_for<B: Backend>(
    b: &B,
    wall: std::time::Duration,
    mut f: impl FnMut() -> Result<()>,
) -> Result<()> {
    let start = std::time::Instant::now();
    loop {
        f()?;
        b.synchronize()?;
        if start.elapsed() >= wall {
            return Ok(());
        }
    }
}

/// Measured copy bandwidth (GB/s, read + write) and matrix rate (TFLOP/s),
/// from the device's own time where the backend has timestamps (wgpu; the
/// wall clock around one submit added a third to the copy on the H200),
/// else the timing's (CUDA events, the CPU's clock).
pub fn ceilings<B: Backend>(b: &B, copy_values: usize, gemm: usize) -> Result<(f64, f64)> {
    let cols = 4096;
    let rows = copy_values / cols;
    let src = b.alloc(rows, cols)?;
    let mut dst = b.alloc(rows, cols)?;
    let all: Vec<usize> = (0..rows).collect();
    // A card idles at low clocks and ramps up over tens of milliseconds:
    // three warm-up copies (about 1 ms on an H200) left the rate anywhere
    // from 2.4 to 3.0 TB/s between processes (session 11), and every floor
    // with it. Warm up for a fixed wall time instead.
    warm_for(b, CEILING_WARMUP, || b.gather_rows(&src, &all, &mut dst, 0))?;
    let t = time(b, 3, 20, || b.gather_rows(&src, &all, &mut dst, 0))?;
    let value_bytes = b.value_bytes() as f64;
    let copy_ms = t.device_median_ms.unwrap_or(t.median_ms);
    let rate = |ms: f64| 2.0 * (rows * cols) as f64 * value_bytes / (ms * 1e-3) / 1e9;
    let copy = rate(copy_ms);
    // The copies' own spread: whether a process's ceiling moves because its
    // copies do, or from one process to the next (sessions 23-25: 1.9-2.7
    // TB/s between processes on one card, the stages' times steady).
    if t.device_median_ms.is_none() && t.min_ms > 0.0 {
        tracing::info!(
            "copy ceiling: median of {} copies {} GB/s, fastest {}, p90 {}",
            t.runs,
            sig3(copy),
            sig3(rate(t.min_ms)),
            sig3(rate(t.p90_ms))
        );
    }

    let mut rng = Rng::new(1);
    let mut x = b.alloc(gemm, gemm)?;
    let mut w = b.alloc(gemm, gemm)?;
    let vals = rng.vec(gemm * gemm, 0.1);
    b.write_rows(&mut x, 0, &vals)?;
    b.write_rows(&mut w, 0, &vals)?;
    let mut out = b.alloc(gemm, gemm)?;
    warm_for(b, CEILING_WARMUP, || {
        b.linear(&x, &w, None, Act::None, &mut out)
    })?;
    let t = time(b, 2, 10, || b.linear(&x, &w, None, Act::None, &mut out))?;
    let gemm_ms = t.device_median_ms.unwrap_or(t.median_ms);
    let tflops = 2.0 * (gemm as f64).powi(3) / (gemm_ms * 1e-3) / 1e12;
    Ok((copy, tflops))
}

pub struct BenchConfig {
    pub histories: Vec<usize>,
    pub instruction_tokens: usize,
    pub warmup: usize,
    pub runs: usize,
    /// Only the stages whose name starts with one of these (all when empty).
    pub stages: Vec<String>,
}

/// The stages `run` times, in order. "expert projections" times each of
/// the expert layer's four projections alone (rows `expert projections
/// qkv`, `... o_proj`, `... gate/up`, `... down`: every layer's weights in
/// turn, as in the tick; and each `(L2)`: one layer's 32 times, so that its
/// weights stay in L2), at no history (they read no cache).
pub const STAGES: [&str; 7] = [
    "prefill / rebuild",
    "legacy full recompute",
    "append (1 frame)",
    "expert tick",
    "expert attention (1 layer)",
    "expert projections",
    "LMDrive heads",
];

impl BenchConfig {
    fn wants(&self, stage: &str) -> bool {
        self.stages.is_empty() || self.stages.iter().any(|s| stage.starts_with(s.as_str()))
    }
}

/// Every stage at every history length.
pub fn run<B: Backend>(model: &Model<B>, cfg: &BenchConfig) -> Result<Report> {
    if let Some(bad) = cfg
        .stages
        .iter()
        .find(|p| !STAGES.iter().any(|s| s.starts_with(p.as_str())))
    {
        return Err(EngineError::input(format!(
            "--stages {bad:?} names no stage (stages: {})",
            STAGES.join(", ")
        )));
    }
    let b = &model.backend;
    let c = &model.config;
    let big = c.backbone.hidden_size >= 2048;
    let (copy_gbps, matrix_tflops) = if big {
        ceilings(b, 1 << 28, 8192)?
    } else {
        ceilings(b, 1 << 22, 512)?
    };
    tracing::info!(
        "ceilings on {}: copy {} GB/s, matrix {} TFLOP/s",
        b.name(),
        sig3(copy_gbps),
        sig3(matrix_tflops)
    );
    let mut stages = Vec::new();
    let mut report = |stage: &str, h: usize, timing: Timing, cost: Cost| {
        let row = StageReport::new(stage, h, timing, cost, copy_gbps, matrix_tflops);
        let (gbps, tflops) = row.achieved();
        println!(
            "{:<28} {:>4} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>6.2}x {:>8} GB/s {:>7} TFLOP/s",
            row.stage,
            h,
            timing.median_ms,
            timing.p99_ms,
            row.bytes_floor_ms,
            row.flops_floor_ms,
            row.ratio,
            sig3(gbps),
            sig3(tflops)
        );
        if let Some(d) = timing.device_median_ms {
            println!(
                "{:<28} {:>4} {:>9.3} on the device (timestamps); {:.3} ms of the median outside it",
                "",
                "",
                d,
                timing.median_ms - d
            );
        }
        if let Some(h) = timing.host {
            println!(
                "{:<28} {:>4} host a run: {:.0} dispatches in {:.1} submits, recording {:.3} ms, submitting {:.3} ms ({:.3} of it finishing the encoders)",
                "", "", h.dispatches, h.submits, h.record_ms, h.submit_ms, h.finish_ms
            );
        }
        if let Some(profile) = b.profile_report() {
            println!("{profile}");
        }
        stages.push(row);
    };
    println!(
        "fastslow bench on {}: copy {} GB/s (read + write), matrix {} TFLOP/s (fastslow's GEMM), {} runs after {} warm-up",
        b.name(),
        sig3(copy_gbps),
        sig3(matrix_tflops),
        cfg.runs,
        cfg.warmup
    );
    println!(
        "{:<28} {:>4} {:>9} {:>9} {:>9} {:>9} {:>7} {:>13} {:>15}",
        "stage",
        "hist",
        "median",
        "p99",
        "bytes fl",
        "flop fl",
        "ratio",
        "implied bw",
        "implied rate"
    );

    let nv = c.expert.n_visual;
    let hidden = c.backbone.hidden_size;
    let mut rng = Rng::new(7);
    let instruction: Vec<u32> = (0..cfg.instruction_tokens)
        .map(|i| 1 + (i as u32 * 7919) % (c.backbone.vocab_size as u32 - 1))
        .collect();
    let max_h = *cfg.histories.iter().max().unwrap_or(&0);
    let frames: Vec<Vec<f32>> = (0..=max_h).map(|_| rng.vec(nv * hidden, 1.0)).collect();
    let capacity = cfg.instruction_tokens + (max_h + 2) * nv;
    let mut kv = b.alloc_kv(model.kv_shape(capacity))?;
    let mut ws_append = Workspace::new(b, &model.backbone.stack, nv)?;
    let mut ews = model.expert.workspace(b)?;
    let mut heads_ws = model.heads.workspace(b, 1)?;
    let state = rng.vec(c.expert.state_dim, 1.0);

    for &h in &cfg.histories {
        let refs: Vec<FrameRef<'_>> = frames[..h]
            .iter()
            .map(|f| FrameRef { tick: 0, tokens: f })
            .collect();
        let (pieces, layout) = plan(&instruction, &refs, None, nv);
        let n = layout.len();
        let mut ws = Workspace::new(b, &model.backbone.stack, n)?;
        if cfg.wants("prefill / rebuild") {
            let t = time(b, cfg.warmup.min(3), cfg.runs, || {
                model.backbone.forward(b, &pieces, &mut kv, 0, &mut ws)
            })?;
            report("prefill / rebuild", h, t, Costs::backbone(c, 0, n));
        }

        if cfg.wants("legacy full recompute") {
            // Legacy: a full recompute over the history plus the current frame, and the heads.
            let refs1: Vec<FrameRef<'_>> = frames[..=h]
                .iter()
                .map(|f| FrameRef { tick: 0, tokens: f })
                .collect();
            let (pieces1, layout1) = plan(&instruction, &refs1, None, nv);
            let mut ws1 = Workspace::new(b, &model.backbone.stack, layout1.len())?;
            let last = layout1.len() - 1;
            let t = time(b, cfg.warmup.min(3), cfg.runs, || {
                model.backbone.forward(b, &pieces1, &mut kv, 0, &mut ws1)?;
                model
                    .heads
                    .run_in(b, &ws1.h, &[last], &mut heads_ws)
                    .map(|_| ())
            })?;
            let mut cost = Costs::backbone(c, 0, layout1.len());
            let hc = Costs::heads(c);
            cost.bytes += hc.bytes;
            cost.flops += hc.flops;
            report("legacy full recompute", h, t, cost);
        }

        // Restore the history in the cache, then append one frame after it
        // (every run rewrites the same positions).
        model.backbone.forward(b, &pieces, &mut kv, 0, &mut ws)?;
        if cfg.wants("append (1 frame)") {
            let t = time(b, cfg.warmup, cfg.runs, || {
                model
                    .backbone
                    .forward(b, &[Piece::Embeds(&frames[h])], &mut kv, n, &mut ws_append)
            })?;
            report("append (1 frame)", h, t, Costs::backbone(c, n, nv));
        }

        if cfg.wants("expert tick") {
            // The agent's `prepare` between ticks (wgpu recording ahead):
            // outside the timer, as it is outside an agent's tick.
            let ews = std::cell::RefCell::new(&mut ews);
            let t = time_between(
                b,
                cfg.warmup,
                cfg.runs,
                || {
                    model
                        .expert
                        .forward(b, &state, &frames[h], &kv, n, &mut ews.borrow_mut())
                        .map(|_| ())
                },
                || model.expert.prepare(b, &kv, &mut ews.borrow_mut()),
            )?;
            report("expert tick", h, t, Costs::expert(c, n));
        }
        if !cfg.wants("expert attention (1 layer)") {
            continue;
        }

        let shape = model.expert.stack.shape;
        let qkv = b.alloc(c.expert.tokens(), shape.qkv_width())?;
        let mut out = b.alloc(c.expert.tokens(), shape.q_width())?;
        let visible = b.alloc_scalar()?;
        b.set_scalar(&visible, n)?;
        // One layer's attention as it runs in the tick: every layer's (each
        // reads its own part of the cache, so nothing stays in L2).
        let layers = c.backbone.num_hidden_layers;
        let t = time_per_call(b, cfg, layers, |layer| {
            b.expert_attention(&qkv, shape, &kv, layer, &visible, &mut out)
        })?;
        report(
            "expert attention (1 layer)",
            h,
            t,
            Costs::expert_attention_layer(c, n),
        );
        drop(ws);
    }
    if cfg.wants("expert projections") {
        let stack = &model.expert.stack;
        let tokens = c.expert.tokens();
        let mut ws = Workspace::new(b, stack, tokens)?;
        // Random activations (the expert's residual rows and the attention's
        // and FFN's outputs): the values do not change the time, but zeros
        // would normalize to nothing.
        b.write_rows(&mut ws.x, 0, &rng.vec(tokens * stack.width, 1.0))?;
        b.write_rows(
            &mut ws.attn,
            0,
            &rng.vec(tokens * stack.shape.q_width(), 1.0),
        )?;
        b.write_rows(&mut ws.ffn, 0, &rng.vec(tokens * stack.d_ff, 1.0))?;
        let layers = stack.layers.len();
        for (name, weights) in [
            ("expert projections qkv", 0),
            ("expert projections o_proj", 1),
            ("expert projections gate/up", 2),
            ("expert projections down", 3),
        ] {
            let l0 = &stack.layers[0];
            let w = [&l0.wqkv, &l0.wo, &l0.w_gate_up, &l0.w_down][weights];
            let params = (w.rows() * w.cols()) as f64;
            let cost = Cost {
                bytes: 2.0 * params,
                flops: 2.0 * params * tokens as f64,
            };
            // Each as the tick runs it (x, h, qkv, attn and ffn stand in
            // for the layer's activations; their values do not matter).
            let mut project = |l: &LayerWeights<B>| -> Result<()> {
                let Workspace {
                    x,
                    h,
                    qkv,
                    attn,
                    ffn,
                } = &mut ws;
                match weights {
                    0 => b.rmsnorm_linear(x, &l.attn_norm, stack.eps, &l.wqkv, h, qkv),
                    1 => b.linear_residual(attn, &l.wo, x),
                    2 => b.rmsnorm_swiglu(x, &l.ffn_norm, stack.eps, &l.w_gate_up, h, ffn),
                    _ => b.linear_residual(ffn, &l.w_down, x),
                }
            };
            let t = time_per_call(b, cfg, layers, |i| project(&stack.layers[i]))?;
            report(name, 0, t, cost);
            let t = time_per_call(b, cfg, layers, |_| project(&stack.layers[0]))?;
            report(&format!("{name} (L2)"), 0, t, cost);
        }
    }
    if cfg.wants("LMDrive heads") {
        let t = time(b, cfg.warmup, cfg.runs, || {
            model
                .heads
                .run_in(b, &ws_append.h, &[nv - 1], &mut heads_ws)
                .map(|_| ())
        })?;
        report("LMDrive heads", 0, t, Costs::heads(c));
    }
    let _ = ws_append.h.rows();
    let device = b.device_info();
    Ok(Report {
        backend: b.name(),
        card: device.card,
        driver: device.driver,
        date_utc: String::new(),
        host: String::new(),
        command: String::new(),
        schedules: Vec::new(),
        non_blocking: Vec::new(),
        copy_gbps,
        matrix_tflops,
        instruction_tokens: cfg.instruction_tokens,
        stages,
    })
}

impl Report {
    /// Stamps what a reader needs besides the numbers: the date (UTC, now),
    /// the host, the command line given, and the agent's schedule in each
    /// mode for the timeline figure.
    pub fn stamp(&mut self, command: &str) -> Result<()> {
        self.date_utc = crate::figures::utc_now();
        self.host = crate::figures::host_name();
        self.command = command.to_string();
        self.schedules = crate::figures::record_schedules()?;
        Ok(())
    }

    /// The median of `stage` at `history` frames, if it was timed.
    pub fn median_ms(&self, stage: &str, history: usize) -> Option<f64> {
        self.stages
            .iter()
            .find(|r| r.stage == stage && r.history_frames == history)
            .map(|r| r.timing.median_ms)
    }

    /// The report as a Markdown table (what docs/PERFORMANCE.md shows).
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "{}: copy {} GB/s (read + write), matrix {} TFLOP/s, {} instruction tokens\n\n",
            self.backend,
            sig3(self.copy_gbps),
            sig3(self.matrix_tflops),
            self.instruction_tokens
        );
        if !self.card.is_empty() {
            s += &format!(
                "card {}, driver {}, {} on host {}\n\n",
                self.card,
                if self.driver.is_empty() {
                    "unknown"
                } else {
                    &self.driver
                },
                self.date_utc,
                self.host
            );
        }
        if !self.command.is_empty() {
            s += &format!("    {}\n\n", self.command);
        }
        s += "| stage | history | median ms | p90 ms | p99 ms | runs | bytes | bytes floor ms | FLOP floor ms | ratio | implied |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|---|\n";
        for r in &self.stages {
            let t = &r.timing;
            let (bw, rate) = r.achieved();
            let implied = if r.bytes_floor_ms >= r.flops_floor_ms {
                format!("{} GB/s", sig3(bw))
            } else {
                format!("{} TFLOP/s", sig3(rate))
            };
            s += &format!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {} | {:.3} GB | {:.3} | {:.3} | {:.2}x | {} |\n",
                r.stage, r.history_frames, t.median_ms, t.p90_ms, t.p99_ms, t.runs, r.cost.bytes / 1e9, r.bytes_floor_ms, r.flops_floor_ms, r.ratio, implied
            );
        }
        let device: Vec<String> = self
            .stages
            .iter()
            .filter_map(|r| {
                let d = r.timing.device_median_ms?;
                Some(format!(
                    "| {} | {} | {:.3} | {:.3} | {:.3} |\n",
                    r.stage,
                    r.history_frames,
                    r.timing.median_ms,
                    d,
                    r.timing.median_ms - d
                ))
            })
            .collect();
        if !device.is_empty() {
            s += "\nThe medians above are wall clock; the device's own time (timestamps) beside them:\n\n";
            s += "| stage | history | median ms | on the device ms | outside it ms |\n";
            s += "|---|---|---|---|---|\n";
            s += &device.concat();
        }
        if let Some(first) = self.non_blocking.first() {
            s += &format!(
                "\nThe whole tick (wall clock) at {} frames of history, with and without slow work in flight (the target: async p99 within 10 % of idle):\n\n",
                first.history_frames
            );
            s += "| tick | median ms | p90 ms | p99 ms | runs | p99 against idle |\n";
            s += "|---|---|---|---|---|---|\n";
            for r in &self.non_blocking {
                let t = &r.timing;
                let against = p99_against_idle(&self.non_blocking, r)
                    .map(|pct| format!("{pct:+.1} %"))
                    .unwrap_or_default();
                s += &format!(
                    "| {} | {:.3} | {:.3} | {:.3} | {} | {} |\n",
                    r.stage, t.median_ms, t.p90_ms, t.p99_ms, t.runs, against
                );
            }
        }
        s
    }
}

/// The stages [`non_blocking`] reports, in order.
pub const NON_BLOCKING_STAGES: [&str; 5] = [
    "tick, async, idle",
    "tick, async, append in flight",
    "tick, async, rebuild in flight",
    "tick, sync, with its append",
    "tick, sync, with its rebuild",
];

/// The non-blocking figure: the agent's whole tick (wall clock, the expert
/// and its read-back included) with and without an append or a rebuild in
/// flight on the slow system's own handle (`Async`: its own CUDA stream,
/// wgpu recorder, CPU pool), next to `Sync` ticks that do their append or
/// rebuild themselves. The history is the largest of `cfg.histories` up to
/// 40 frames (the training window). Every second tick (K = 2) schedules the
/// slow work and the one after is idle, so both samples see the same cache
/// length; before each tick the slow system is left to finish, so that the
/// work in flight is the tick's own, and the ticks are paced (an idle gap as
/// long as the last tick before each). A rebuild comes from the window cap
/// (cap = kept = the history: one frame dropped per rebuild). In-flight samples
/// count only where the work was still running when the expert started.
pub fn non_blocking<B: Backend>(
    model: &std::sync::Arc<Model<B>>,
    cfg: &BenchConfig,
    copy_gbps: f64,
    matrix_tflops: f64,
) -> Result<Vec<StageReport>> {
    use crate::agent::{Agent, AgentConfig, EgoState, Execution, SlowWork};
    let c = &model.config;
    let h = cfg
        .histories
        .iter()
        .copied()
        .filter(|&h| h <= 40)
        .max()
        .unwrap_or(40)
        .max(2);
    let runs = cfg.runs.max(2);
    let mut rng = Rng::new(11);
    let nv = c.expert.n_visual;
    let frames: Vec<Vec<f32>> = (0..8)
        .map(|_| rng.vec(nv * c.backbone.hidden_size, 1.0))
        .collect();
    let instruction: Vec<u32> = (0..cfg.instruction_tokens.clamp(1, 64))
        .map(|i| 1 + (i as u32 * 7919) % (c.backbone.vocab_size as u32 - 1))
        .collect();
    let ego = EgoState::default();
    // (execution, rebuilds) -> (samples with the slow work, idle samples).
    let measure = |execution: Execution, rebuild: bool| -> Result<(Vec<f64>, Vec<f64>)> {
        let agent_cfg = AgentConfig {
            execution,
            k: 2,
            window_cap: if rebuild {
                h
            } else {
                h + cfg.warmup + runs + 2
            },
            keep_on_cap: if rebuild { h } else { 1 },
            end_threshold: 1.0,
            max_instruction_tokens: instruction.len(),
            max_notice_tokens: 1,
            ..AgentConfig::default()
        };
        let mut agent = Agent::new(model.clone(), agent_cfg)?;
        agent.set_instruction(&instruction)?;
        let (mut busy, mut idle) = (Vec::new(), Vec::new());
        let mut t = 0usize;
        // Fill the history, then warm up, then measure.
        while agent.cache().snapshot().frames < h || t < 2 * h {
            agent.wait_slow_idle();
            agent.tick(&frames[t % frames.len()], &ego)?;
            t += 1;
        }
        // Paced ticks: after each, an idle gap as long as the tick (a
        // vehicle's 50 ms ticks leave far more), the regime the slow system
        // yields to ticks in (`crate::gate`).
        let mut last_ms = 0.0;
        for i in 0..2 * (cfg.warmup + runs) {
            agent.wait_slow_idle();
            std::thread::sleep(std::time::Duration::from_secs_f64(last_ms / 1e3));
            let out = agent.tick(&frames[t % frames.len()], &ego)?;
            agent.prepare()?;
            last_ms = out.latency_ms;
            t += 1;
            if i < 2 * cfg.warmup {
                continue;
            }
            let ms = out.latency_ms;
            let wanted = if rebuild {
                matches!(out.slow, SlowWork::Rebuild(_))
            } else {
                out.slow == SlowWork::Append
            };
            match (out.slow, execution) {
                (SlowWork::None, _) => idle.push(ms),
                (_, Execution::Sync) if wanted => busy.push(ms),
                (_, Execution::Async) if wanted && out.slow_busy => busy.push(ms),
                _ => {}
            }
        }
        agent.wait_slow_idle();
        Ok((busy, idle))
    };
    let (append_async, idle_a) = measure(Execution::Async, false)?;
    let (rebuild_async, idle_r) = measure(Execution::Async, true)?;
    let (append_sync, _) = measure(Execution::Sync, false)?;
    let (rebuild_sync, _) = measure(Execution::Sync, true)?;
    let idle: Vec<f64> = idle_a.into_iter().chain(idle_r).collect();
    let n_visible = cfg.instruction_tokens.clamp(1, 64) + h * nv;
    let cost = Costs::expert(c, n_visible);
    let row = |stage: &str, samples: Vec<f64>| -> Option<StageReport> {
        if samples.is_empty() {
            return None;
        }
        let timing = Timing::of(samples);
        Some(StageReport::new(
            stage,
            h,
            timing,
            cost,
            copy_gbps,
            matrix_tflops,
        ))
    };
    let rows: Vec<StageReport> = NON_BLOCKING_STAGES
        .iter()
        .zip([idle, append_async, rebuild_async, append_sync, rebuild_sync])
        .filter_map(|(stage, samples)| row(stage, samples))
        .collect();
    println!(
        "non-blocking: the whole tick (wall clock) at {h} frames of history, K = 2, every second tick with its slow work:"
    );
    println!(
        "{:<32} {:>9} {:>9} {:>9} {:>6}",
        "stage", "median", "p90", "p99", "runs"
    );
    for r in &rows {
        println!(
            "{:<32} {:>9.3} {:>9.3} {:>9.3} {:>6}",
            r.stage, r.timing.median_ms, r.timing.p90_ms, r.timing.p99_ms, r.timing.runs
        );
    }
    // The async rows with slow work in flight.
    for r in rows
        .iter()
        .filter(|r| NON_BLOCKING_STAGES[1..3].contains(&r.stage.as_str()))
    {
        if let Some(pct) = p99_against_idle(&rows, r) {
            println!(
                "  {}: p99 {pct:+.1}% against idle (the target: within 10%)",
                r.stage
            );
        }
    }
    Ok(rows)
}

/// How much `row`'s p99 exceeds the idle async tick's among `rows`, in
/// percent (`None` for the idle row itself, or with no idle row).
fn p99_against_idle(rows: &[StageReport], row: &StageReport) -> Option<f64> {
    let idle = rows.iter().find(|r| r.stage == NON_BLOCKING_STAGES[0])?;
    (row.stage != idle.stage).then(|| 100.0 * (row.timing.p99_ms / idle.timing.p99_ms - 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A report of one stage at one history, `median` ms.
    fn one_stage(median: f64, copy_gbps: f64) -> Report {
        let timing = Timing::of(vec![median]);
        let cost = Cost {
            bytes: 1e9,
            flops: 0.0,
        };
        Report {
            backend: "test".into(),
            card: String::new(),
            driver: String::new(),
            date_utc: String::new(),
            host: String::new(),
            command: String::new(),
            copy_gbps,
            matrix_tflops: 1.0,
            instruction_tokens: 40,
            stages: vec![StageReport::new(
                "expert tick",
                40,
                timing,
                cost,
                copy_gbps,
                1.0,
            )],
            schedules: Vec::new(),
            non_blocking: Vec::new(),
        }
    }

    /// `bench --against`: medians over the rounds (an even count averages
    /// the middle two), B/A paired by round, and the rounds' range.
    #[test]
    fn the_ab_table_pairs_the_rounds() {
        let a: Vec<Report> = [1.0, 1.2, 1.1, 0.9]
            .iter()
            .map(|&m| one_stage(m, 2000.0))
            .collect();
        let b: Vec<Report> = [0.9, 1.2, 1.0, 0.9]
            .iter()
            .map(|&m| one_stage(m, 2400.0))
            .collect();
        let t = ab_table("FASTSLOW_X=1", &a, &b);
        let row = t.lines().find(|l| l.starts_with("expert tick")).expect(&t);
        let f: Vec<&str> = row.split_whitespace().collect();
        // stage (two words), hist, A, B, B/A, range.
        assert_eq!(f[2], "40");
        assert_eq!(f[3], "1.0500"); // (1.0 + 1.1) / 2
        assert_eq!(f[4], "0.9500"); // (0.9 + 1.0) / 2
                                    // Ratios 0.9, 1.0, 0.909.., 1.0: the median (0.909 + 1.0) / 2.
        assert_eq!(f[5], "0.9545");
        assert_eq!(f[6], "0.9000-1.0000");
        assert!(t.contains("A 2000 GB/s, B 2400 GB/s"), "{t}");
        assert!(t.starts_with("A/B over 4 rounds, B = FASTSLOW_X=1:"), "{t}");
    }

    #[test]
    fn against_takes_var_value_pairs() {
        let s = parse_settings("FASTSLOW_A=1,FASTSLOW_B=ride").unwrap();
        assert_eq!(
            s,
            [
                ("FASTSLOW_A".to_string(), "1".to_string()),
                ("FASTSLOW_B".to_string(), "ride".to_string())
            ]
        );
        assert!(parse_settings("FASTSLOW_A").is_err());
        assert!(parse_settings("=1").is_err());
        assert!(parse_settings(",").is_err());
    }

    #[test]
    fn settings_hold_only_while_the_backend_is_made() {
        let k = "FASTSLOW_BENCH_TEST_SETTING";
        std::env::remove_var(k);
        let settings = [(k.to_string(), "7".to_string())];
        let seen =
            with_settings(&settings, || Ok::<_, EngineError>(std::env::var(k).ok())).unwrap();
        assert_eq!(seen.as_deref(), Some("7"));
        assert!(std::env::var_os(k).is_none());
    }

    #[test]
    fn rates_keep_three_significant_digits() {
        let cases = [
            (2321.4, "2321"),
            (308.2, "308"),
            (92.34, "92.3"),
            (1.054, "1.05"),
            (0.3141, "0.314"),
            (0.0, "0"),
        ];
        for (v, want) in cases {
            assert_eq!(sig3(v), want, "{v}");
        }
    }

    /// The profile table: the most time first, per-run means, the shares and
    /// the total.
    #[test]
    fn time_table_sorts_by_time_and_means_over_runs() {
        let rows = vec![
            ("small 1x1x1".to_string(), 2_000.0, 2),
            ("big 8x1x1".to_string(), 18_000.0, 2),
        ];
        let t = super::time_table("device time", 2, &rows);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines[0], "  device time, mean of 2 profiled runs:");
        let fields = |l: &str| l.split_whitespace().map(str::to_string).collect::<Vec<_>>();
        assert_eq!(
            fields(lines[2]),
            ["big", "8x1x1", "1.0", "9.00", "9.00", "90.0%"]
        );
        assert_eq!(
            fields(lines[3]),
            ["small", "1x1x1", "1.0", "1.00", "1.00", "10.0%"]
        );
        assert_eq!(fields(lines[4]), ["all", "2.0", "10.00"]);
    }

    /// `bench-table` on a committed H100 report: the non-blocking rows come
    /// with their p99 against idle, as the bench printed them in that run.
    #[test]
    fn markdown_has_the_non_blocking_rows() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/runs/2026-12-15-h100-bench-pdl1-tc1-fuse0.json"
        );
        let report: super::Report =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let md = report.markdown();
        assert!(
            md.contains("| expert tick | 40 | 1.110 | 1.117 | 1.122 | 100 |"),
            "{md}"
        );
        assert!(md.contains("at 40 frames of history"), "{md}");
        assert!(
            md.contains("| tick, async, idle | 1.347 | 1.461 | 1.537 | 200 |  |"),
            "{md}"
        );
        assert!(
            md.contains(
                "| tick, async, append in flight | 1.968 | 2.061 | 2.121 | 100 | +38.0 % |"
            ),
            "{md}"
        );
    }
}
