//! `fastslow replay --realtime`: the ticks paced at the tick period of wall
//! clock, as in a vehicle, so that the slow system's results (in `async`
//! execution, the default there) are used only once they are done; one
//! report row per mode: the fraction of ticks with fresh control, the age of
//! the command used (median and max), deadline misses against the budget,
//! and the staleness histogram.

use super::summary::quantile;
use crate::agent::{Execution, Mode, TickOutput};
use crate::error::Result;
use std::time::{Duration, Instant};

/// Runs `ticks` ticks of `tick`, tick `t` starting `t * tick_ms` after the
/// first (sleeping until then). A tick that overruns its period delays the
/// next one, which then starts at once: no burst catches up.
pub fn paced(
    ticks: usize,
    tick_ms: f64,
    mut tick: impl FnMut(usize) -> Result<TickOutput>,
) -> Result<(Vec<TickOutput>, usize)> {
    let period = Duration::from_secs_f64(tick_ms / 1e3);
    let mut outs = Vec::with_capacity(ticks);
    let mut late = 0;
    let mut next = Instant::now();
    for t in 0..ticks {
        let now = Instant::now();
        if now < next {
            std::thread::sleep(next - now);
        } else if t > 0 && now > next + period / 10 {
            late += 1;
        }
        next = next.max(now) + period;
        outs.push(tick(t)?);
    }
    Ok((outs, late))
}

/// What one mode did in real time.
#[derive(Debug, Clone)]
pub struct ModeReport {
    pub mode: Mode,
    pub execution: Execution,
    pub ticks: usize,
    /// Ticks that started late (the one before overran its period).
    pub late_starts: usize,
    /// Ticks whose command was new (computed at the tick, or finished since
    /// the last one).
    pub fresh: usize,
    /// Age of the command used at each tick (ms, from the start of the tick
    /// it was computed from to the end of the tick using it): median, max.
    pub age_ms: (f64, f64),
    /// The same in ticks.
    pub age_ticks: (u64, u64),
    /// Ticks without a command yet (stand still).
    pub no_command: usize,
    pub budget_ms: f64,
    pub deadline_misses: usize,
    /// Tick latency: median, p99, max (ms).
    pub latency_ms: (f64, f64, f64),
    /// `(staleness in ticks, count)`, every value seen.
    pub staleness: Vec<(u64, usize)>,
    /// Staleness in ms: median, max.
    pub staleness_ms: (f64, f64),
    pub degraded: usize,
}

impl ModeReport {
    pub fn of(
        mode: Mode,
        execution: Execution,
        budget_ms: f64,
        outs: &[TickOutput],
        late_starts: usize,
    ) -> ModeReport {
        let with_command: Vec<&TickOutput> =
            outs.iter().filter(|o| o.command_tick.is_some()).collect();
        let mut ages: Vec<f64> = with_command.iter().map(|o| o.command_age_ms).collect();
        let mut age_ticks: Vec<u64> = with_command
            .iter()
            .map(|o| o.tick - o.command_tick.unwrap_or(o.tick))
            .collect();
        age_ticks.sort();
        let mut lat: Vec<f64> = outs.iter().map(|o| o.latency_ms).collect();
        let mut st_ms: Vec<f64> = outs.iter().map(|o| o.staleness_ms).collect();
        let mut hist = std::collections::BTreeMap::new();
        for o in outs {
            *hist.entry(o.staleness_ticks).or_insert(0usize) += 1;
        }
        let q = |v: &mut Vec<f64>, p| quantile(v, p).unwrap_or(0.0);
        ModeReport {
            mode,
            execution,
            ticks: outs.len(),
            late_starts,
            fresh: outs.iter().filter(|o| o.fresh).count(),
            age_ms: (q(&mut ages, 0.5), q(&mut ages, 1.0)),
            age_ticks: (
                age_ticks.get(age_ticks.len() / 2).copied().unwrap_or(0),
                age_ticks.last().copied().unwrap_or(0),
            ),
            no_command: outs.len() - with_command.len(),
            budget_ms,
            deadline_misses: outs.iter().filter(|o| o.deadline_missed).count(),
            latency_ms: (q(&mut lat, 0.5), q(&mut lat, 0.99), q(&mut lat, 1.0)),
            staleness: hist.into_iter().collect(),
            staleness_ms: (q(&mut st_ms, 0.5), q(&mut st_ms, 1.0)),
            degraded: outs.iter().filter(|o| o.degraded.is_some()).count(),
        }
    }

    /// The staleness histogram as `ticks:count` pairs.
    pub fn histogram(&self) -> String {
        self.staleness
            .iter()
            .map(|(s, n)| format!("{s}:{n}"))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// The per-mode table of a real-time replay.
pub fn print(tick_ms: f64, reports: &[ModeReport]) {
    let Some(first) = reports.first() else {
        return;
    };
    println!(
        "real time: ticks paced at {tick_ms} ms of wall clock, {} execution, deadline budget {} ms; slow results used only once done",
        first.execution, first.budget_ms
    );
    println!(
        "{:<10} {:>6} {:>14} {:>10} {:>16} {:>22} {:>16} {:>8}  staleness histogram (ticks:count)",
        "mode",
        "fresh",
        "cmd age ms",
        "age ticks",
        "deadline misses",
        "latency ms med/p99/max",
        "staleness ms",
        "degraded"
    );
    for r in reports {
        println!(
            "{:<10} {:>5.1}% {:>6.1} / {:>5.1} {:>4} / {:>3} {:>9} / {:<5} {:>6.2} / {:>6.2} / {:>6.2} {:>6.1} / {:>7.1} {:>8}  {}",
            r.mode.to_string(),
            100.0 * r.fresh as f64 / r.ticks.max(1) as f64,
            r.age_ms.0,
            r.age_ms.1,
            r.age_ticks.0,
            r.age_ticks.1,
            r.deadline_misses,
            r.ticks,
            r.latency_ms.0,
            r.latency_ms.1,
            r.latency_ms.2,
            r.staleness_ms.0,
            r.staleness_ms.1,
            r.degraded,
            r.histogram()
        );
        if r.no_command > 0 || r.late_starts > 0 {
            println!(
                "{:<10} {} ticks before the first command (stand still), {} ticks started late",
                "", r.no_command, r.late_starts
            );
        }
    }
}
