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
}
