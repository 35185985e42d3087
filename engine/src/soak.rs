//! A long run of the agent (`fastslow soak`): many ticks with every kind of
//! rebuild (window cap, instruction change, notice, reset), sampling the
//! process's resident memory (`/proc/self/statm`) and the device's free
//! memory ([`Backend::free_memory`]) as it goes, and checking after every
//! tick that the published cache never holds more than the window cap.
//! Memory is bounded when the samples after a warm-up are flat.

use crate::agent::{Agent, AgentConfig, EgoState, SlowWork};
use crate::backend::Backend;
use crate::error::Result;
use crate::model::Model;
use crate::synth::Rng;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

/// The script of a soak run.
#[derive(Debug, Clone, PartialEq)]
pub struct SoakConfig {
    pub ticks: u64,
    /// A new instruction every this many ticks (0: never).
    pub instruction_every: u64,
    /// A notice every this many ticks (0: never).
    pub notice_every: u64,
    /// A reset (new episode) every this many ticks (0: never).
    pub reset_every: u64,
    /// Memory is sampled every this many ticks (and at the first and last).
    pub sample_every: u64,
    /// Samples before this tick are the warm-up (allocator and caches fill).
    pub warmup_ticks: u64,
    pub seed: u64,
}

impl Default for SoakConfig {
    fn default() -> Self {
        SoakConfig {
            ticks: 100_000,
            instruction_every: 5_000,
            notice_every: 1_000,
            reset_every: 25_000,
            sample_every: 1_000,
            warmup_ticks: 10_000,
            seed: 11,
        }
    }
}

/// One memory sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub tick: u64,
    /// Resident set of this process (bytes).
    pub rss: u64,
    /// The device's free memory (bytes), where the backend tells.
    pub device_free: Option<u64>,
}

/// What a soak run saw.
#[derive(Debug, Clone, PartialEq)]
pub struct SoakReport {
    pub ticks: u64,
    pub wall_s: f64,
    pub appends: u64,
    /// Rebuilds by reason (`window-cap`, `instruction`, ...), recomputes too.
    pub rebuilds: BTreeMap<String, u64>,
    pub resets: u64,
    pub window_cap: usize,
    /// Positions of each cache buffer.
    pub capacity: usize,
    /// The most frames and positions any tick saw published.
    pub max_frames: usize,
    pub max_positions: usize,
    /// Ticks whose published cache held more than the window cap (or more
    /// positions than the capacity): must be empty.
    pub violations: Vec<String>,
    pub samples: Vec<Sample>,
    pub warmup_ticks: u64,
}

/// The resident set of this process in bytes (Linux `/proc/self/statm`).
pub fn rss_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * page_size())
}

fn page_size() -> u64 {
    #[cfg(unix)]
    {
        // SAFETY: sysconf only reads a system constant.
        let n = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        if n > 0 {
            return n as u64;
        }
    }
    4096
}

/// Least-squares slope of `y` over `x`.
fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if points.len() < 2 {
        return 0.0;
    }
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (num, den) = points.iter().fold((0.0, 0.0), |(a, b), (x, y)| {
        (a + (x - mx) * (y - my), b + (x - mx) * (x - mx))
    });
    if den == 0.0 {
        0.0
    } else {
        num / den
    }
}

/// Resident memory after the warm-up: `(min, max, first, last, slope in
/// bytes per 100,000 ticks)`; `None` with fewer than two such samples.
pub fn flatness(
    samples: &[Sample],
    warmup_ticks: u64,
    of: impl Fn(&Sample) -> Option<u64>,
) -> Option<(u64, u64, u64, u64, f64)> {
    let after: Vec<(u64, u64)> = samples
        .iter()
        .filter(|s| s.tick >= warmup_ticks)
        .filter_map(|s| Some((s.tick, of(s)?)))
        .collect();
    if after.len() < 2 {
        return None;
    }
    let min = after.iter().map(|s| s.1).min()?;
    let max = after.iter().map(|s| s.1).max()?;
    let pts: Vec<(f64, f64)> = after.iter().map(|&(t, v)| (t as f64, v as f64)).collect();
    Some((
        min,
        max,
        after[0].1,
        after[after.len() - 1].1,
        slope(&pts) * 1e5,
    ))
}

impl SoakReport {
    /// Host resident memory after the warm-up (see [`flatness`]).
    pub fn rss_flatness(&self) -> Option<(u64, u64, u64, u64, f64)> {
        flatness(&self.samples, self.warmup_ticks, |s| Some(s.rss))
    }

    /// Device free memory after the warm-up (see [`flatness`]).
    pub fn device_flatness(&self) -> Option<(u64, u64, u64, u64, f64)> {
        flatness(&self.samples, self.warmup_ticks, |s| s.device_free)
    }

    /// The report as text, one finding a line.
    pub fn summary(&self) -> String {
        let mb = |b: u64| b as f64 / (1 << 20) as f64;
        let rebuilds: Vec<String> = self
            .rebuilds
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        let mut s = format!(
            "{} ticks in {:.1} s ({:.2} ms a tick): {} appends, rebuilds {} ({}), {} resets\n",
            self.ticks,
            self.wall_s,
            self.wall_s * 1e3 / self.ticks.max(1) as f64,
            self.appends,
            self.rebuilds.values().sum::<u64>(),
            rebuilds.join(", "),
            self.resets
        );
        s += &format!(
            "cache: window cap {} frames, capacity {} positions a buffer; most published: {} frames, {} positions; {}\n",
            self.window_cap,
            self.capacity,
            self.max_frames,
            self.max_positions,
            if self.violations.is_empty() {
                "never past the cap".to_string()
            } else {
                format!("{} ticks past it", self.violations.len())
            }
        );
        let first = self.samples.first();
        for (what, flat, at_start) in [
            ("host RSS", self.rss_flatness(), first.map(|s| s.rss)),
            (
                "backend free memory",
                self.device_flatness(),
                first.and_then(|s| s.device_free),
            ),
        ] {
            match flat {
                Some((min, max, from, to, slope)) => {
                    s += &format!(
                        "{what} (MiB, {} samples): {:.1} at tick 0; after tick {}: {:.1} then min {:.1} / max {:.1} (spread {}), {:.1} at the end, slope {:+.3} MiB per 100k ticks\n",
                        self.samples.len(),
                        at_start.map_or(f64::NAN, mb),
                        self.warmup_ticks,
                        mb(from),
                        mb(min),
                        mb(max),
                        crate::memory::human(max - min),
                        mb(to),
                        slope / (1 << 20) as f64
                    )
                }
                None => s += &format!("{what}: not measured\n"),
            }
        }
        s
    }
}

/// Drives `model` for `soak.ticks` ticks under `cfg`: a random frame stream,
/// an instruction change, a notice and a reset on their periods.
pub fn run<B: Backend>(
    model: Arc<Model<B>>,
    cfg: &AgentConfig,
    soak: &SoakConfig,
) -> Result<SoakReport> {
    let c = model.config.clone();
    let (hidden, nv) = (c.backbone.hidden_size, c.expert.n_visual);
    let vocab = c.backbone.vocab_size as u64;
    let mut rng = Rng::new(soak.seed);
    let mut tokens = |n: usize| -> Vec<u32> {
        std::iter::once(1)
            .chain((1..n).map(|_| 2 + (rng.next_u64() % (vocab.max(3) - 2)) as u32))
            .collect()
    };
    let instructions = [tokens(12), tokens(9)];
    let notice = tokens(6);
    // A pool of frames, cycled (the agent copies a frame only when it joins
    // the history; the pool itself is allocated once).
    let mut frame_rng = Rng::new(soak.seed ^ 0x5eed);
    let pool: Vec<Vec<f32>> = (0..32).map(|_| frame_rng.vec(nv * hidden, 1.0)).collect();

    let backend = &model.backend;
    let mut agent = Agent::new(model.clone(), cfg.clone())?;
    agent.set_instruction(&instructions[0])?;
    let capacity = agent.cache().capacity();
    let mut report = SoakReport {
        ticks: soak.ticks,
        wall_s: 0.0,
        appends: 0,
        rebuilds: BTreeMap::new(),
        resets: 0,
        window_cap: cfg.window_cap,
        capacity,
        max_frames: 0,
        max_positions: 0,
        violations: Vec::new(),
        samples: Vec::with_capacity((soak.ticks / soak.sample_every.max(1)) as usize + 2),
        warmup_ticks: soak.warmup_ticks,
    };
    let sample = |tick: u64| -> Result<Sample> {
        Ok(Sample {
            tick,
            rss: rss_bytes().unwrap_or(0),
            device_free: backend.free_memory()?,
        })
    };
    let every = |n: u64, t: u64| n > 0 && t > 0 && t.is_multiple_of(n);
    let ego = EgoState {
        prev_waypoints: None,
        control: [0.0, 0.4, 0.0],
        speed: 5.0,
        target: [20.0, 1.0],
    };
    let t0 = Instant::now();
    let mut instruction = 0;
    let mut episode_tick = 0u64;
    for t in 0..soak.ticks {
        if soak.sample_every > 0 && t.is_multiple_of(soak.sample_every) {
            report.samples.push(sample(t)?);
        }
        if every(soak.reset_every, t) {
            agent.reset();
            agent.set_instruction(&instructions[instruction])?;
            report.resets += 1;
            episode_tick = 0;
        } else if every(soak.instruction_every, t) {
            instruction = 1 - instruction;
            agent.set_instruction(&instructions[instruction])?;
        } else if every(soak.notice_every, t) {
            agent.notice(&notice)?;
        }
        let out = agent.tick(&pool[(t % pool.len() as u64) as usize], &ego)?;
        agent.prepare()?;
        episode_tick += 1;
        match out.slow {
            SlowWork::Append => report.appends += 1,
            SlowWork::Rebuild(r) | SlowWork::Recompute(Some(r)) => {
                *report.rebuilds.entry(r.to_string()).or_insert(0) += 1
            }
            SlowWork::Recompute(None) => {
                *report.rebuilds.entry("recompute".to_string()).or_insert(0) += 1
            }
            SlowWork::None => {}
        }
        let published = agent.cache().snapshot();
        let frames = published
            .frames
            .max(out.visible_frames)
            .max(out.context.frames.len());
        let positions = published.len.max(out.context.layout.len());
        report.max_frames = report.max_frames.max(frames);
        report.max_positions = report.max_positions.max(positions);
        if (frames > cfg.window_cap || positions > capacity) && report.violations.len() < 100 {
            report.violations.push(format!(
                "tick {t} (tick {episode_tick} of its episode): {frames} frames, {positions} positions published (cap {}, capacity {capacity})",
                cfg.window_cap
            ));
        }
    }
    agent.wait_slow_idle();
    report.wall_s = t0.elapsed().as_secs_f64();
    report.samples.push(sample(soak.ticks)?);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slope_and_flatness() {
        assert_eq!(slope(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]), 2.0);
        assert_eq!(slope(&[(0.0, 1.0)]), 0.0);
        let samples: Vec<Sample> = (0..10)
            .map(|i| Sample {
                tick: i * 1000,
                rss: if i < 3 { 100 * i } else { 1000 + (i % 2) },
                device_free: None,
            })
            .collect();
        let (min, max, first, last, _) = flatness(&samples, 3000, |s| Some(s.rss)).unwrap();
        assert_eq!((min, max, first, last), (1000, 1001, 1001, 1001));
        assert!(flatness(&samples, 3000, |s| s.device_free).is_none());
        assert!(rss_bytes().unwrap() > 0);
    }
}
