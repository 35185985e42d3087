//! Time from process start to the first tick, phase by phase: what
//! `fastslow demo` and `fastslow replay` print as their `startup:` line.
//!
//! "Process start" is the first instant `main` marks
//! ([`mark_process_start`]); the program's own start-up before `main` is
//! not counted. The phases are consecutive, so they add up to the total:
//! starting the process and opening the backend (for CUDA: the context and
//! NVRTC compiling every kernel), memory-mapping and validating the
//! checkpoint (headers, names, shapes, dtypes; no tensor data is read),
//! reading the inputs, uploading (where the mapped weights are first read
//! from the page cache or the disk, converted and copied to the device),
//! setting up the agent (cache, workspaces), and the first tick.

use std::sync::OnceLock;
use std::time::Instant;

static START: OnceLock<Instant> = OnceLock::new();

/// Marks the process start; the first call wins (`main` makes it first).
pub fn mark_process_start() -> Instant {
    *START.get_or_init(Instant::now)
}

/// Phases since process start, in order.
pub struct Startup {
    last: Instant,
    phases: Vec<(String, f64)>,
}

impl Startup {
    /// Starts the account: the time from process start to now is the phase
    /// `first` (what the program did before this command's own work).
    pub fn begin(first: &str) -> Startup {
        let start = mark_process_start();
        let now = Instant::now();
        Startup {
            last: now,
            phases: vec![(first.to_string(), (now - start).as_secs_f64())],
        }
    }

    /// Ends a phase named `what` now; returns its seconds.
    pub fn phase(&mut self, what: impl Into<String>) -> f64 {
        let now = Instant::now();
        let secs = (now - self.last).as_secs_f64();
        self.last = now;
        self.phases.push((what.into(), secs));
        secs
    }

    /// Renames the last phase (to add what only its duration tells, a rate).
    pub fn annotate_last(&mut self, with: impl FnOnce(f64) -> String) {
        if let Some((name, secs)) = self.phases.last_mut() {
            *name = format!("{name} ({})", with(*secs));
        }
    }

    pub fn total(&self) -> f64 {
        self.phases.iter().map(|(_, s)| s).sum()
    }

    /// `startup: T s from process start to the first tick's command: phase
    /// s, phase s, ...`.
    pub fn line(&self) -> String {
        let parts: Vec<String> = self
            .phases
            .iter()
            .map(|(name, s)| format!("{name} {s:.3} s"))
            .collect();
        format!(
            "startup: {:.3} s from process start to the first tick's command: {}",
            self.total(),
            parts.join(", ")
        )
    }
}

/// `(bytes, seconds)` as "13.48 GB at 1.14 GB/s" (MB below a gigabyte).
pub fn rate(bytes: usize, secs: f64) -> String {
    let (unit, div) = if bytes >= 1_000_000_000 {
        ("GB", 1e9)
    } else {
        ("MB", 1e6)
    };
    let b = bytes as f64 / div;
    format!("{b:.2} {unit} at {:.2} {unit}/s", b / secs.max(1e-9))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_add_up_to_the_total() {
        mark_process_start();
        let mut s = Startup::begin("start");
        s.phase("memory map + validation");
        s.phase("upload");
        s.annotate_last(|secs| rate(2_000_000_000, secs.max(1.0)));
        let line = s.line();
        assert!(line.starts_with("startup: "), "{line}");
        assert!(line.contains("start "), "{line}");
        assert!(line.contains("memory map + validation "), "{line}");
        assert!(line.contains("upload (2.00 GB at "), "{line}");
        assert_eq!(rate(2_500_000, 0.5), "2.50 MB at 5.00 MB/s");
        let sum: f64 = s.phases.iter().map(|p| p.1).sum();
        assert_eq!(sum, s.total());
    }
}
