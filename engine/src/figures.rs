//! The benchmark's figures and `results.json`, from a [`Report`]:
//!
//! - `latency_vs_history`: per-step model latency against history length,
//!   legacy full recompute against the fastslow tick (the expert, the
//!   one-frame append, and the tick's cost with the append amortized over
//!   K ticks), medians with whiskers to p99, and the 50 ms tick budget (the
//!   paper's Figure 5, left);
//! - `timeline`: one simulated second (20 ticks of 50 ms) of each mode, laid
//!   out from the measured stage medians at one history length: what runs
//!   when, which ticks get fresh control and which replay (the paper's
//!   Figure 1).
//!
//! Each figure is one [`Scene`] written as SVG and PNG. What runs at which
//! tick is not assumed here: it is recorded from the real [`Agent`] in each
//! mode ([`record_schedules`], on a minute model on the CPU, since the
//! schedule depends on the mode and K, not on the weights), and a report
//! carries it, so `fastslow bench-plot` redraws the same figure from the
//! JSON alone.

use crate::agent::{Agent, AgentConfig, EgoState, Mode, SlowWork};
use crate::bench::Report;
use crate::checkpoint::ModelConfig;
use crate::cpu::CpuBackend;
use crate::error::{EngineError, Result};
use crate::model::Model;
use crate::plot::{font, Anchor, Color, Scene, Stroke};
use fastslow_loader::{BackboneConfig, DType, ExpertConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The control period (20 Hz).
pub const TICK_MS: f64 = 50.0;
/// Ticks in the timeline: one simulated second.
pub const TIMELINE_TICKS: usize = 20;
/// The history length the timeline prefers (the training window and the
/// paper's Table 3); otherwise the longest measured below it.
pub const TIMELINE_HISTORY: usize = 40;

/// What one tick ran.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TickPlan {
    /// Tick within the window (0-based).
    pub tick: u64,
    /// The slow system's work: `none`, `append`, `rebuild` or `recompute`.
    pub slow: String,
    /// Whether the action expert ran.
    pub expert: bool,
    /// Whether the command was computed at this tick (else replayed).
    pub fresh: bool,
}

/// A window of ticks of one mode, as the agent ran them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModeSchedule {
    pub mode: String,
    /// Ticks between appends.
    pub k: usize,
    /// Legacy and frameskip compute every this many ticks.
    pub replay_period: usize,
    /// The agent's tick at which the window starts (after the episode's first rebuild).
    pub first_agent_tick: u64,
    pub ticks: Vec<TickPlan>,
}

/// A model with the real structure and almost no size: the schedule is
/// the same on any weights.
fn minute_config() -> ModelConfig {
    ModelConfig {
        backbone: BackboneConfig {
            hidden_size: 16,
            intermediate_size: 32,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 8,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            rope_linear_factor: 1.0,
            vocab_size: 16,
            max_position_embeddings: 512,
        },
        expert: ExpertConfig {
            layers: 1,
            d_model: 16,
            d_ff: 32,
            heads: 2,
            kv_heads: 1,
            head_dim: 8,
            n_waypoints: 5,
            n_visual: 4,
            state_dim: 16,
            rms_norm_eps: 1e-6,
        },
    }
}

/// Runs the [`Agent`] in each mode with its default schedule (K = 4, the
/// window cap, replay every second tick) and records [`TIMELINE_TICKS`]
/// ticks in steady state: from tick 2K on, after the episode's first
/// rebuild. Episode-end detection is off (threshold 1), since random
/// weights would fire it at random. Quiet: the minute model's load is not
/// logged.
pub fn record_schedules() -> Result<Vec<ModeSchedule>> {
    tracing::subscriber::with_default(tracing::subscriber::NoSubscriber::new(), schedules)
}

fn schedules() -> Result<Vec<ModeSchedule>> {
    let cfg = minute_config();
    let weights = crate::synth::in_memory(&cfg, 3, DType::F32);
    let model = Arc::new(Model::load(CpuBackend, &weights, &cfg)?);
    let frame = vec![0.5f32; cfg.expert.n_visual * cfg.backbone.hidden_size];
    let mut out = Vec::new();
    for mode in [Mode::FastSlow, Mode::Legacy, Mode::FrameSkip] {
        let agent_cfg = AgentConfig {
            mode,
            end_threshold: 1.0,
            ..AgentConfig::default()
        };
        let first = 2 * agent_cfg.k as u64;
        let mut agent = Agent::new(model.clone(), agent_cfg.clone())?;
        agent.set_instruction(&[1, 2, 3])?;
        let mut ticks = Vec::new();
        for t in 0..first + TIMELINE_TICKS as u64 {
            let o = agent.tick(&frame, &EgoState::default())?;
            if t >= first {
                ticks.push(TickPlan {
                    tick: t - first,
                    slow: match o.slow {
                        SlowWork::None => "none",
                        SlowWork::Append => "append",
                        SlowWork::Rebuild(_) => "rebuild",
                        SlowWork::Recompute(_) => "recompute",
                    }
                    .into(),
                    expert: o.times.expert_ms.is_some(),
                    fresh: o.fresh,
                });
            }
        }
        out.push(ModeSchedule {
            mode: mode.to_string(),
            k: agent_cfg.k,
            replay_period: agent_cfg.replay_period,
            first_agent_tick: first,
            ticks,
        });
    }
    Ok(out)
}

// ------------------------------------------------------------ stamps

/// Now, UTC, as `YYYY-MM-DDTHH:MM:SSZ`.
pub fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    utc_string(secs)
}

/// Seconds since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ` (proleptic
/// Gregorian calendar; H. Hinnant's `civil_from_days`).
pub fn utc_string(secs: i64) -> String {
    let (days, rem) = (secs.div_euclid(86400), secs.rem_euclid(86400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// This machine's host name ("unknown" if it cannot be had).
pub fn host_name() -> String {
    #[cfg(unix)]
    {
        let mut buf = [0u8; 256];
        // SAFETY: the buffer is writable for its length; the name is cut at its NUL.
        if unsafe { libc::gethostname(buf.as_mut_ptr() as *mut libc::c_char, buf.len()) } == 0 {
            let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
            let name = String::from_utf8_lossy(&buf[..end]).trim().to_string();
            if !name.is_empty() {
                return name;
            }
        }
    }
    std::env::var("HOSTNAME")
        .or_else(|_| std::env::var("COMPUTERNAME"))
        .unwrap_or_else(|_| "unknown".into())
}

/// Arguments as one shell command line (each quoted where a shell would
/// split or expand it).
pub fn command_line(args: impl IntoIterator<Item = String>) -> String {
    args.into_iter()
        .map(|a| {
            let plain = !a.is_empty()
                && a.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-./=,:+@%".contains(c));
            if plain {
                a
            } else {
                format!("'{}'", a.replace('\'', r"'\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

// ------------------------------------------------------------ files

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> EngineError + '_ {
    move |source| EngineError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Names of the figures, without extension.
pub const FIGURES: [&str; 2] = ["latency_vs_history", "timeline"];

/// Writes every figure into `dir` (created if absent) as `.svg` and
/// `.png`; returns the paths written.
pub fn write_plots(report: &Report, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let schedules = if report.schedules.is_empty() {
        record_schedules()?
    } else {
        report.schedules.clone()
    };
    let scenes = [
        (FIGURES[0], latency_vs_history(report)),
        (FIGURES[1], timeline(report, &schedules)),
    ];
    let mut written = Vec::new();
    for (name, scene) in scenes {
        let svg = dir.join(format!("{name}.svg"));
        fastslow_loader::write_text_atomic(&svg, &scene.to_svg()).map_err(io_err(&svg))?;
        let png = dir.join(format!("{name}.png"));
        std::fs::write(&png, scene.to_png()).map_err(io_err(&png))?;
        written.extend([svg, png]);
    }
    Ok(written)
}

/// Writes `dir/results.json` (the whole report) and every figure.
pub fn write_results(report: &Report, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let json = dir.join("results.json");
    let text = serde_json::to_string_pretty(report).expect("a report serializes");
    fastslow_loader::write_text_atomic(&json, &text).map_err(io_err(&json))?;
    let mut written = vec![json];
    written.extend(write_plots(report, dir)?);
    Ok(written)
}

// ------------------------------------------------------------ drawing

const INK: Color = Color(30, 30, 30);
const MUTED: Color = Color(110, 110, 110);
const GRID: Color = Color(225, 225, 225);
const BUDGET: Color = Color(200, 30, 30);
// Okabe-Ito colours, distinguishable with colour-blindness.
const LEGACY: Color = Color(213, 94, 0);
const EXPERT: Color = Color(0, 114, 178);
const APPEND: Color = Color(0, 158, 115);
const HEADS: Color = Color(230, 159, 0);
const REBUILD: Color = Color(204, 121, 167);
const FRESH: Color = Color(86, 180, 233);
const REPLAY: Color = Color(222, 222, 222);
const BAND: Color = Color(247, 247, 247);

/// The device, driver and date, as one line.
fn device_line(r: &Report) -> String {
    let mut parts = vec![];
    if !r.card.is_empty() && !r.backend.contains(&r.card) {
        parts.push(r.card.clone());
    }
    parts.push(r.backend.clone());
    if !r.driver.is_empty() {
        parts.push(format!("driver {}", r.driver));
    }
    if !r.date_utc.is_empty() {
        parts.push(r.date_utc.clone());
    }
    if !r.host.is_empty() {
        parts.push(format!("host {}", r.host));
    }
    parts.join(" | ")
}

/// `text` cut to `max` characters (with "..." where cut).
fn fit(text: &str, max: usize) -> String {
    if text.chars().count() <= max {
        text.to_string()
    } else {
        let cut: String = text.chars().take(max.saturating_sub(3)).collect();
        cut + "..."
    }
}

/// A step of 1, 2 or 5 times a power of ten giving about `target` steps over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    if span <= 0.0 || !span.is_finite() {
        return 1.0;
    }
    let raw = span / target;
    let mag = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw * 0.999)
        .unwrap_or(10.0 * mag)
}

/// A tick label: as few decimals as the step needs.
fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

fn ms_label(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.1}")
    } else if v >= 0.1 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// One series of the latency plot: `(history, median, p99)` by history.
fn series(r: &Report, stage: &str) -> Vec<(f64, f64, f64)> {
    let mut v: Vec<(f64, f64, f64)> = r
        .stages
        .iter()
        .filter(|s| s.stage == stage)
        .map(|s| (s.history_frames as f64, s.timing.median_ms, s.timing.p99_ms))
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    v
}

/// `(min, max)` of the medians of a series.
fn median_range(s: &[(f64, f64, f64)]) -> String {
    let lo = s.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = s.iter().map(|p| p.1).fold(0.0, f64::max);
    if (hi - lo).abs() < 0.0005 * hi.max(1e-9) || s.len() == 1 {
        format!("{} ms", ms_label(hi))
    } else {
        format!("{}-{} ms", ms_label(lo), ms_label(hi))
    }
}

/// The paper's Figure 5 (left) from the report's sweep.
pub fn latency_vs_history(r: &Report) -> Scene {
    let (w, h) = (900u32, 600u32);
    let mut sc = Scene::new(w, h);
    let (left, right, top, bottom) = (80.0f32, w as f32 - 30.0, 70.0f32, 440.0f32);
    sc.text(
        (left, 28.0),
        "Per-step model latency vs history length",
        2,
        INK,
        Anchor::Start,
    );
    sc.text(
        (left, 48.0),
        &fit(&device_line(r), 135),
        1,
        MUTED,
        Anchor::Start,
    );

    let legacy = series(r, "legacy full recompute");
    let expert = series(r, "expert tick");
    let append = series(r, "append (1 frame)");
    let heads = r.median_ms("LMDrive heads", 0).unwrap_or(0.0);
    let k = r.schedules.first().map_or(4, |s| s.k) as f64;
    // The fastslow tick with the append (and the heads after it) spread over K ticks.
    let amortized: Vec<(f64, f64, f64)> = expert
        .iter()
        .filter_map(|&(hist, med, _)| {
            let a = append.iter().find(|p| p.0 == hist)?;
            let v = med + (a.1 + heads) / k;
            Some((hist, v, v))
        })
        .collect();

    let all = [&legacy, &expert, &append];
    let max_h = all
        .iter()
        .flat_map(|s| s.iter().map(|p| p.0))
        .fold(0.0, f64::max);
    let max_ms = all
        .iter()
        .flat_map(|s| s.iter().map(|p| p.2))
        .fold(0.0, f64::max);
    let x_step = nice_step(max_h.max(1.0), 5.0);
    let x_max = ((max_h.max(1.0) * 1.05) / x_step).ceil() * x_step;
    let y_top = max_ms.max(TICK_MS * 1.15) * 1.05;
    let y_step = nice_step(y_top, 6.0);
    let y_max = (y_top / y_step).ceil() * y_step;
    let px = |hist: f64| left + (hist / x_max) as f32 * (right - left);
    let py = |ms: f64| bottom - (ms / y_max) as f32 * (bottom - top);

    // Grid and axes.
    let mut v = 0.0;
    while v <= y_max + 1e-9 {
        let y = py(v).round() + 0.5;
        sc.line((left, y), (right, y), GRID, 1.0);
        sc.text(
            (left - 8.0, y + 3.5),
            &tick_label(v, y_step),
            1,
            INK,
            Anchor::End,
        );
        v += y_step;
    }
    let mut v = 0.0;
    while v <= x_max + 1e-9 {
        let x = px(v).round() + 0.5;
        sc.line((x, top), (x, bottom), GRID, 1.0);
        sc.line((x, bottom), (x, bottom + 5.0), INK, 1.0);
        sc.text(
            (x, bottom + 18.0),
            &tick_label(v, x_step),
            1,
            INK,
            Anchor::Middle,
        );
        v += x_step;
    }
    sc.line((left + 0.5, top), (left + 0.5, bottom + 0.5), INK, 1.0);
    sc.line((left, bottom + 0.5), (right, bottom + 0.5), INK, 1.0);
    sc.text(
        ((left + right) / 2.0, bottom + 40.0),
        "history length (frames of 4 visual tokens)",
        1,
        INK,
        Anchor::Middle,
    );
    sc.vertical_text(
        (left - 45.0, (top + bottom) / 2.0),
        "ms per step (median)",
        1,
        INK,
    );

    // The tick budget.
    let yb = py(TICK_MS).round() + 0.5;
    sc.dashed((left, yb), (right, yb), BUDGET, 2.0, (8.0, 5.0));
    sc.text(
        (left + 6.0, yb - 6.0),
        "50 ms tick budget (20 Hz)",
        1,
        BUDGET,
        Anchor::Start,
    );

    let draw = |sc: &mut Scene,
                s: &[(f64, f64, f64)],
                c: Color,
                dash: Option<(f32, f32)>,
                labels: bool| {
        if s.is_empty() {
            return;
        }
        let pts: Vec<(f32, f32)> = s.iter().map(|p| (px(p.0), py(p.1))).collect();
        if pts.len() > 1 {
            sc.polyline(pts.clone(), c, 2.0, dash);
        }
        for (p, &(x, y)) in s.iter().zip(&pts) {
            if dash.is_none() {
                // Whisker from the median to p99.
                let y99 = py(p.2);
                if y - y99 > 1.0 {
                    sc.line((x, y), (x, y99), c, 1.0);
                    sc.line((x - 3.0, y99), (x + 3.0, y99), c, 1.0);
                }
                sc.circle(
                    (x, y),
                    3.5,
                    Some(c),
                    Some(Stroke {
                        color: Color::WHITE,
                        width: 1.0,
                    }),
                );
            }
            if labels {
                sc.text((x + 6.0, y - 6.0), &ms_label(p.1), 1, c, Anchor::Start);
            }
        }
    };
    draw(&mut sc, &legacy, LEGACY, None, true);
    draw(&mut sc, &append, APPEND, None, true);
    draw(&mut sc, &amortized, EXPERT, Some((6.0, 4.0)), false);
    draw(&mut sc, &expert, EXPERT, None, false);

    // Legend, below the axis title.
    let entries: Vec<(Color, bool, String)> = [
        (
            LEGACY,
            false,
            &legacy,
            "legacy: full recompute over the history, every step (+ heads)".to_string(),
        ),
        (
            EXPERT,
            false,
            &expert,
            "fastslow: expert tick, every tick".to_string(),
        ),
        (
            APPEND,
            false,
            &append,
            "fastslow: append of one frame, every K ticks".to_string(),
        ),
        (
            EXPERT,
            true,
            &amortized,
            format!("fastslow per tick: expert + (append + heads) / K, K = {k}"),
        ),
    ]
    .into_iter()
    .filter(|e| !e.2.is_empty())
    .map(|(c, dashed, s, label)| (c, dashed, format!("{label}: {}", median_range(s))))
    .collect();
    let ly = bottom + 66.0;
    for (i, (c, dashed, label)) in entries.iter().enumerate() {
        let y = ly + 17.0 * i as f32;
        if *dashed {
            sc.dashed((left, y - 3.5), (left + 28.0, y - 3.5), *c, 2.0, (6.0, 4.0));
        } else {
            sc.line((left, y - 3.5), (left + 28.0, y - 3.5), *c, 2.0);
            sc.circle((left + 14.0, y - 3.5), 3.5, Some(*c), None);
        }
        sc.text((left + 38.0, y), label, 1, INK, Anchor::Start);
    }
    if entries.is_empty() {
        sc.text(
            ((left + right) / 2.0, (top + bottom) / 2.0),
            "no expert, append or recompute timings in this report",
            2,
            MUTED,
            Anchor::Middle,
        );
    }
    let runs = r.stages.first().map_or(0, |s| s.timing.runs);
    sc.text(
        (left, h as f32 - 12.0),
        &fit(
            &format!(
                "markers: median of {runs} runs, whiskers to p99; {} instruction tokens{}",
                r.instruction_tokens,
                if r.command.is_empty() {
                    String::new()
                } else {
                    format!("; {}", r.command)
                }
            ),
            135,
        ),
        1,
        MUTED,
        Anchor::Start,
    );
    sc
}

/// The history length the timeline uses: [`TIMELINE_HISTORY`] if measured,
/// else the longest below it, else the shortest.
fn timeline_history(r: &Report) -> Option<usize> {
    let mut hs: Vec<usize> = r
        .stages
        .iter()
        .filter(|s| s.stage != "LMDrive heads")
        .map(|s| s.history_frames)
        .collect();
    hs.sort();
    hs.dedup();
    hs.iter()
        .rev()
        .find(|&&h| h <= TIMELINE_HISTORY)
        .or(hs.first())
        .copied()
}

/// One piece of work on the timeline.
struct Work {
    start: f64,
    ms: f64,
    color: Color,
}

/// Lays out one mode's window: each tick's work runs in order (slow work,
/// the heads after an append or rebuild, then the expert), starting at its
/// tick or when the previous tick's work ends, whichever is later
/// (synchronous execution). Returns the work, and for each tick the time
/// its work ended.
fn lay_out(s: &ModeSchedule, t: &StageTimes) -> (Vec<Work>, Vec<Option<f64>>) {
    let mut work = Vec::new();
    let mut ends = Vec::new();
    let mut cursor = 0.0f64;
    for p in &s.ticks {
        let mut at = cursor.max(p.tick as f64 * TICK_MS);
        let mut pieces = Vec::new();
        match p.slow.as_str() {
            "append" => pieces.extend([(t.append, APPEND), (t.heads, HEADS)]),
            "rebuild" => pieces.extend([(t.rebuild, REBUILD), (t.heads, HEADS)]),
            "recompute" => pieces.push((t.recompute, LEGACY)),
            _ => {}
        }
        if p.expert {
            pieces.push((t.expert, EXPERT));
        }
        let busy = !pieces.is_empty();
        for (ms, color) in pieces {
            work.push(Work {
                start: at,
                ms,
                color,
            });
            at += ms;
        }
        ends.push(busy.then_some(at));
        cursor = at;
    }
    (work, ends)
}

/// Stage medians the timeline lays out (ms; 0 where not timed).
struct StageTimes {
    expert: f64,
    append: f64,
    heads: f64,
    recompute: f64,
    rebuild: f64,
}

fn ordinal(n: usize) -> String {
    match n {
        1 => "every tick".into(),
        2 => "every 2nd tick".into(),
        3 => "every 3rd tick".into(),
        n => format!("every {n}th tick"),
    }
}

/// The paper's Figure 1 from the report's medians and the agent's schedules.
pub fn timeline(r: &Report, schedules: &[ModeSchedule]) -> Scene {
    let lane_h = 84.0f32;
    let lanes_top = 84.0f32;
    let (w, h) = (
        1200u32,
        (lanes_top + lane_h * schedules.len() as f32 + 140.0) as u32,
    );
    let mut sc = Scene::new(w, h);
    let (left, right) = (170.0f32, w as f32 - 200.0);
    let span = TIMELINE_TICKS as f64 * TICK_MS;
    let px = |ms: f64| left + (ms / span) as f32 * (right - left);
    let hist = timeline_history(r);
    let at = |stage: &str| hist.and_then(|h| r.median_ms(stage, h));
    let times = StageTimes {
        expert: at("expert tick").unwrap_or(0.0),
        append: at("append (1 frame)").unwrap_or(0.0),
        heads: r.median_ms("LMDrive heads", 0).unwrap_or(0.0),
        recompute: at("legacy full recompute").unwrap_or(0.0),
        rebuild: at("prefill / rebuild").unwrap_or(0.0),
    };
    sc.text(
        (12.0, 28.0),
        &format!(
            "One simulated second ({} ticks of 50 ms) per mode, stage medians{}",
            TIMELINE_TICKS,
            hist.map_or(String::new(), |h| format!(" at {h} frames"))
        ),
        2,
        INK,
        Anchor::Start,
    );
    sc.text(
        (12.0, 48.0),
        &fit(&device_line(r), 195),
        1,
        MUTED,
        Anchor::Start,
    );

    let lanes_bottom = lanes_top + lane_h * schedules.len() as f32;
    // Tick boundaries and numbers.
    sc.text((left - 8.0, lanes_top - 8.0), "tick", 1, MUTED, Anchor::End);
    for t in 0..=TIMELINE_TICKS {
        let x = px(t as f64 * TICK_MS).round() + 0.5;
        sc.line((x, lanes_top), (x, lanes_bottom), GRID, 1.0);
        if t < TIMELINE_TICKS {
            let mid = px((t as f64 + 0.5) * TICK_MS);
            sc.text(
                (mid, lanes_top - 8.0),
                &t.to_string(),
                1,
                MUTED,
                Anchor::Middle,
            );
        }
    }
    for (i, s) in schedules.iter().enumerate() {
        let y0 = lanes_top + lane_h * i as f32;
        if i % 2 == 1 {
            sc.fill_rect(0.0, y0, w as f32, lane_h, BAND);
            for t in 0..=TIMELINE_TICKS {
                let x = px(t as f64 * TICK_MS).round() + 0.5;
                sc.line((x, y0), (x, y0 + lane_h), GRID, 1.0);
            }
        }
        let (name, d1, d2) = match s.mode.as_str() {
            "fastslow" => (
                "fastslow".to_string(),
                "expert every tick,".to_string(),
                format!("append every {} ticks", s.k),
            ),
            "legacy" => (
                "legacy".to_string(),
                format!("recompute {},", ordinal(s.replay_period)),
                "replay in between".to_string(),
            ),
            "frameskip" => (
                "frameskip".to_string(),
                format!("expert {},", ordinal(s.replay_period)),
                format!("append every {} ticks", s.k),
            ),
            other => (other.to_string(), String::new(), String::new()),
        };
        sc.text((12.0, y0 + 26.0), &name, 2, INK, Anchor::Start);
        sc.text((12.0, y0 + 44.0), &d1, 1, MUTED, Anchor::Start);
        sc.text((12.0, y0 + 56.0), &d2, 1, MUTED, Anchor::Start);

        let (work, ends) = lay_out(s, &times);
        let (bar_y, bar_h) = (y0 + 12.0, 30.0);
        // Work past the window's end is cut there (marked by an arrow).
        for wk in work.iter().filter(|wk| wk.start < span) {
            let x0 = px(wk.start);
            let width = (px((wk.start + wk.ms).min(span)) - x0).max(2.0);
            sc.fill_rect(x0, bar_y, width, bar_h, wk.color);
            if wk.start + wk.ms > span {
                let (xe, ym) = (px(span), bar_y + bar_h / 2.0);
                sc.polyline(
                    vec![(xe + 2.0, ym - 8.0), (xe + 10.0, ym), (xe + 2.0, ym + 8.0)],
                    wk.color,
                    2.0,
                    None,
                );
            }
        }
        // Work that ends past its tick's 50 ms.
        let mut late = 0;
        for (p, end) in s.ticks.iter().zip(&ends) {
            let budget_end = (p.tick + 1) as f64 * TICK_MS;
            if let Some(e) = end.filter(|e| *e > budget_end + 1e-9) {
                late += 1;
                if budget_end < span {
                    let x0 = px(budget_end);
                    let x1 = px(e.min(span));
                    sc.fill_rect(x0, bar_y + bar_h + 2.0, (x1 - x0).max(2.0), 3.0, BUDGET);
                }
            }
        }
        // Fresh or replayed command at each tick.
        let strip_y = y0 + 52.0;
        for p in &s.ticks {
            let x0 = px(p.tick as f64 * TICK_MS) + 1.5;
            let x1 = px((p.tick + 1) as f64 * TICK_MS) - 1.5;
            let (fill, label, ink) = if p.fresh {
                (FRESH, "fresh", INK)
            } else {
                (REPLAY, "replay", MUTED)
            };
            sc.fill_rect(x0, strip_y, x1 - x0, 18.0, fill);
            if font::text_width(label, 1) as f32 <= x1 - x0 - 2.0 {
                sc.text(
                    ((x0 + x1) / 2.0, strip_y + 13.0),
                    label,
                    1,
                    ink,
                    Anchor::Middle,
                );
            }
        }
        let fresh = s.ticks.iter().filter(|p| p.fresh).count();
        let busiest = s
            .ticks
            .iter()
            .map(|p| tick_cost(p, &times))
            .fold(0.0, f64::max);
        let total: f64 = s.ticks.iter().map(|p| tick_cost(p, &times)).sum();
        let rx = right + 20.0;
        sc.text(
            (rx, y0 + 24.0),
            &format!("fresh control {fresh}/{}", s.ticks.len()),
            1,
            INK,
            Anchor::Start,
        );
        sc.text(
            (rx, y0 + 38.0),
            &format!("busiest tick {} ms", ms_label(busiest)),
            1,
            INK,
            Anchor::Start,
        );
        sc.text(
            (rx, y0 + 52.0),
            &format!("model {} ms/s", ms_label(total / (span / 1000.0))),
            1,
            INK,
            Anchor::Start,
        );
        sc.text(
            (rx, y0 + 66.0),
            &format!("past 50 ms: {late} ticks"),
            1,
            if late > 0 { BUDGET } else { INK },
            Anchor::Start,
        );
    }

    // Time axis.
    sc.line(
        (left, lanes_bottom + 0.5),
        (right, lanes_bottom + 0.5),
        INK,
        1.0,
    );
    let mut t = 0.0;
    while t <= span + 1e-9 {
        let x = px(t).round() + 0.5;
        sc.line((x, lanes_bottom), (x, lanes_bottom + 5.0), INK, 1.0);
        sc.text(
            (x, lanes_bottom + 18.0),
            &format!("{t:.0}"),
            1,
            INK,
            Anchor::Middle,
        );
        t += 100.0;
    }
    sc.text(
        ((left + right) / 2.0, lanes_bottom + 36.0),
        "time (ms): a tick every 50 ms; its work starts at the tick, or when the previous tick's work ends",
        1,
        INK,
        Anchor::Middle,
    );

    // Legend.
    let slows: Vec<&str> = schedules
        .iter()
        .flat_map(|s| s.ticks.iter().map(|p| p.slow.as_str()))
        .collect();
    let timed = |v: f64| {
        if v > 0.0 {
            format!("{} ms", ms_label(v))
        } else {
            "not timed".into()
        }
    };
    let mut entries = vec![(EXPERT, format!("expert tick {}", timed(times.expert)))];
    if slows.contains(&"append") {
        entries.push((APPEND, format!("append {}", timed(times.append))));
    }
    if slows.contains(&"append") || slows.contains(&"rebuild") {
        entries.push((HEADS, format!("LMDrive heads {}", timed(times.heads))));
    }
    if slows.contains(&"rebuild") {
        entries.push((REBUILD, format!("rebuild {}", timed(times.rebuild))));
    }
    if slows.contains(&"recompute") {
        entries.push((
            LEGACY,
            format!("full recompute + heads {}", timed(times.recompute)),
        ));
    }
    entries.push((FRESH, "fresh control".into()));
    entries.push((REPLAY, "replayed command".into()));
    entries.push((BUDGET, "work past its tick's 50 ms".into()));
    let mut x = left;
    let mut y = lanes_bottom + 62.0;
    for (c, label) in entries {
        let wd = 22.0 + font::text_width(&label, 1) as f32 + 22.0;
        if x + wd > w as f32 - 10.0 {
            x = left;
            y += 18.0;
        }
        sc.fill_rect(x, y - 9.0, 14.0, 10.0, c);
        sc.text((x + 20.0, y), &label, 1, INK, Anchor::Start);
        x += wd;
    }
    let first = schedules.first().map_or(0, |s| s.first_agent_tick);
    sc.text(
        (left, h as f32 - 12.0),
        &fit(
            &format!(
                "schedule recorded from the agent (ticks {first}..{} of an episode, steady state); bars shorter than 2 px are drawn 2 px wide",
                first + TIMELINE_TICKS as u64 - 1
            ),
            160,
        ),
        1,
        MUTED,
        Anchor::Start,
    );
    sc
}

/// Model milliseconds one tick spends.
fn tick_cost(p: &TickPlan, t: &StageTimes) -> f64 {
    let slow = match p.slow.as_str() {
        "append" => t.append + t.heads,
        "rebuild" => t.rebuild + t.heads,
        "recompute" => t.recompute,
        _ => 0.0,
    };
    slow + if p.expert { t.expert } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_are_utc_calendar_dates() {
        assert_eq!(utc_string(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_string(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_string(1_781_425_889), "2026-06-14T08:31:29Z");
        assert_eq!(utc_string(4_107_542_399), "2100-02-28T23:59:59Z");
    }

    #[test]
    fn command_lines_quote_what_a_shell_would_split() {
        let args = [
            "fastslow",
            "bench",
            "--history",
            "10,20",
            "--out",
            "my dir",
            "it's",
        ];
        assert_eq!(
            command_line(args.iter().map(|s| s.to_string())),
            r"fastslow bench --history 10,20 --out 'my dir' 'it'\''s'"
        );
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(100.0, 5.0), 20.0);
        assert_eq!(nice_step(57.5, 6.0), 10.0);
        assert_eq!(nice_step(0.3, 6.0), 0.05);
        assert_eq!(tick_label(0.15, 0.05), "0.15");
    }

    #[test]
    fn the_agent_schedules_are_the_modes_of_design_md() {
        let s = record_schedules().unwrap();
        let modes: Vec<&str> = s.iter().map(|m| m.mode.as_str()).collect();
        assert_eq!(modes, ["fastslow", "legacy", "frameskip"]);
        for m in &s {
            assert_eq!(m.ticks.len(), TIMELINE_TICKS);
        }
        let fs = &s[0];
        assert!(fs.ticks.iter().all(|p| p.fresh && p.expert));
        let appends: Vec<u64> = fs
            .ticks
            .iter()
            .filter(|p| p.slow == "append")
            .map(|p| p.tick)
            .collect();
        assert_eq!(appends, [0, 4, 8, 12, 16]);
        let legacy = &s[1];
        for p in &legacy.ticks {
            assert_eq!(p.fresh, p.tick % 2 == 0);
            assert_eq!(p.slow == "recompute", p.tick % 2 == 0);
            assert!(!p.expert);
        }
        let skip = &s[2];
        for p in &skip.ticks {
            assert_eq!(p.fresh, p.tick % 2 == 0);
            assert_eq!(p.expert, p.tick % 2 == 0);
            assert_eq!(p.slow == "append", p.tick % 4 == 0);
        }
    }

    #[test]
    fn late_work_pushes_the_next_tick() {
        let s = ModeSchedule {
            mode: "legacy".into(),
            k: 4,
            replay_period: 2,
            first_agent_tick: 0,
            ticks: (0..4)
                .map(|t| TickPlan {
                    tick: t,
                    slow: if t % 2 == 0 { "recompute" } else { "none" }.into(),
                    expert: false,
                    fresh: t % 2 == 0,
                })
                .collect(),
        };
        let times = StageTimes {
            expert: 1.0,
            append: 2.0,
            heads: 0.5,
            recompute: 120.0,
            rebuild: 3.0,
        };
        let (work, ends) = lay_out(&s, &times);
        assert_eq!(work.len(), 2);
        // Tick 0's 120 ms run past tick 2's start: tick 2 waits for it.
        assert_eq!(work[1].start, 120.0);
        assert_eq!(ends, [Some(120.0), None, Some(240.0), None]);
    }
}
