//! Per-stage latency and schedule summaries of a run of ticks.

use crate::agent::{SlowWork, TickOutput};

/// Median, 99th percentile, mean and count of `samples` (ms).
pub fn stats(samples: &mut [f64]) -> Option<(f64, f64, f64, usize)> {
    if samples.is_empty() {
        return None;
    }
    samples.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
    let mean = samples.iter().sum::<f64>() / samples.len() as f64;
    Some((at(0.5), at(0.99), mean, samples.len()))
}

/// The `q` quantile (0 to 1) of `samples`, sorting them; `None` when empty.
pub fn quantile(samples: &mut [f64], q: f64) -> Option<f64> {
    if samples.is_empty() {
        return None;
    }
    samples.sort_by(|a, b| a.total_cmp(b));
    Some(samples[((samples.len() - 1) as f64 * q).round() as usize])
}

/// Every tick's telemetry in one line: measured latency, deadline misses,
/// staleness in ticks and milliseconds, cache versions read, degraded ticks.
pub fn telemetry(outs: &[TickOutput]) -> String {
    let mut lat: Vec<f64> = outs.iter().map(|o| o.latency_ms).collect();
    let mut st: Vec<f64> = outs.iter().map(|o| o.staleness_ticks as f64).collect();
    let mut st_ms: Vec<f64> = outs.iter().map(|o| o.staleness_ms).collect();
    let mut versions: Vec<u64> = outs.iter().map(|o| o.snapshot_version).collect();
    versions.dedup();
    let q = |v: &mut Vec<f64>, p| quantile(v, p).unwrap_or(0.0);
    format!(
        "telemetry: tick latency median {:.3} ms, p99 {:.3} ms; {} deadline misses; staleness median {} / max {} ticks ({:.1} / {:.1} ms); {} cache versions read; {} ticks degraded",
        q(&mut lat, 0.5),
        q(&mut lat, 0.99),
        outs.iter().filter(|o| o.deadline_missed).count(),
        q(&mut st, 0.5),
        q(&mut st, 1.0),
        q(&mut st_ms, 0.5),
        q(&mut st_ms, 1.0),
        versions.len(),
        outs.iter().filter(|o| o.degraded.is_some()).count()
    )
}

pub fn print(outs: &[TickOutput]) {
    println!("stage latency (ms, wall clock):   median      p99     mean    count");
    type Stage = (&'static str, fn(&TickOutput) -> Option<f64>);
    let stages: [Stage; 6] = [
        ("expert tick", |o| o.times.expert_ms),
        ("append (1 frame)", |o| o.times.append_ms),
        ("rebuild", |o| o.times.rebuild_ms),
        ("legacy recompute", |o| o.times.recompute_ms),
        ("LMDrive heads", |o| o.times.heads_ms),
        ("whole tick", |o| Some(o.times.total_ms)),
    ];
    for (name, get) in stages {
        let mut v: Vec<f64> = outs.iter().filter_map(get).collect();
        if let Some((med, p99, mean, n)) = stats(&mut v) {
            println!("  {name:<30} {med:8.3} {p99:8.3} {mean:8.3} {n:8}");
        }
    }
    let count = |f: fn(&SlowWork) -> bool| outs.iter().filter(|o| f(&o.slow)).count();
    let fresh = outs.iter().filter(|o| o.fresh).count();
    let max_stale = outs.iter().map(|o| o.staleness_ticks).max().unwrap_or(0);
    println!(
        "schedule: {} ticks, {fresh} fresh ({:.0}%), {} appends, {} rebuilds, {} recomputes, max staleness {max_stale} ticks",
        outs.len(),
        100.0 * fresh as f64 / outs.len().max(1) as f64,
        count(|s| matches!(s, SlowWork::Append)),
        count(|s| matches!(s, SlowWork::Rebuild(_))),
        count(|s| matches!(s, SlowWork::Recompute(_))),
    );
    println!("{}", telemetry(outs));
}
