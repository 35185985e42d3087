//! The in-graph trace (`FASTSLOW_CUDA_TRACE=1`): where a captured tick's
//! time goes, kernel by kernel, without taking the graph apart.
//!
//! With the switch every source is compiled with `FASTSLOW_TRACE`
//! (`launch_order.cuh`): thread 0 of block 0 of every kernel stamps the
//! global timer right after its dependent-launch wait into one device
//! buffer that every module's `fastslow_trace` points at (`[0]`: the count,
//! then the stamps in the order the kernels passed their waits, which is the
//! launch order, since each waits for the one before). The host keeps the
//! names of the launches of each timed run (eager ones as they are made, a
//! graph's from its capture, appended at each replay), and when the run is
//! resolved it pairs them with the stamps: each kernel's share is the time
//! from its stamp to the next kernel's, i.e. from the moment its first block
//! could start work to the moment the next one could: its critical path and
//! the boundary after it, overlap included. The last kernel's share and the
//! run's edges (the timer's start to the first stamp, the last kernel to the
//! timer's end) are one row of their own.
//!
//! It perturbs what it times a little (one atomic a kernel, on block 0's
//! path), and `%globaltimer` may tick in steps of up to a microsecond on
//! some parts, so single stamps are coarse; the means over many runs and
//! layers are not.

use crate::profile::KernelTimes;
use crate::DevBuf;
use std::sync::Mutex;

/// Stamps the buffer holds (a tick is about 240 kernels, an append 200).
pub(crate) const TRACE_CAP: usize = 1 << 16;

/// A launch of a timed run: the kernel's name and grid.
pub(crate) type Mark = (&'static str, (u32, u32, u32));

/// The device buffer every module's `fastslow_trace` points at, and the
/// host's side; one a context, shared by its streams' handles.
pub(crate) struct TraceState {
    /// `[count, stamp 0, stamp 1, ...]`, u64 each.
    pub buf: DevBuf,
    pub tracer: Mutex<Tracer>,
}

#[derive(Default)]
pub(crate) struct Tracer {
    /// A timer is open: launches and replays are noted.
    open: bool,
    /// The open run's launches, in order.
    run: Vec<Mark>,
    /// The launches of the capture in progress.
    captured: Vec<Mark>,
    /// Runs whose stamps did not match their launches (not counted).
    mismatched: u64,
    totals: KernelTimes,
}

impl Tracer {
    /// A timer was started (the device's count was just reset).
    pub fn begin(&mut self) {
        self.run.clear();
        self.open = true;
    }

    /// A launch: into the capture in progress, or into the open run.
    pub fn launched(&mut self, mark: Mark, capturing: bool) {
        if capturing {
            self.captured.push(mark);
        } else if self.open {
            self.run.push(mark);
        }
    }

    /// The capture ended: its launches, for its graph to replay.
    pub fn take_captured(&mut self) -> Vec<Mark> {
        std::mem::take(&mut self.captured)
    }

    /// A graph of these launches was replayed.
    pub fn replayed(&mut self, marks: &[Mark]) {
        if self.open {
            self.run.extend_from_slice(marks);
        }
    }

    /// The open run, `run_ns` long by the timer's events, with the stamps
    /// read back: into the totals.
    pub fn resolve(&mut self, stamps: &[u64], count: u64, run_ns: f64) {
        if !self.open {
            return;
        }
        self.open = false;
        let n = self.run.len();
        if count as usize != n || n == 0 || n > stamps.len() {
            self.mismatched += 1;
            return;
        }
        for (i, &(kernel, (x, y, z))) in self.run.iter().enumerate().take(n - 1) {
            let ns = stamps[i + 1].saturating_sub(stamps[i]) as f64;
            self.totals.add(format!("{kernel} {x}x{y}x{z}"), ns);
        }
        let spanned = stamps[n - 1].saturating_sub(stamps[0]) as f64;
        self.totals.between_ns += (run_ns - spanned).max(0.0);
        self.totals.runs += 1;
    }

    /// The totals so far and the runs not counted, and a fresh start.
    pub fn take(&mut self) -> (KernelTimes, u64) {
        (
            std::mem::take(&mut self.totals),
            std::mem::take(&mut self.mismatched),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tracer() -> Tracer {
        Tracer::default()
    }

    #[test]
    fn each_kernel_gets_the_time_to_the_next_stamp() {
        let mut t = tracer();
        // A graph of two kernels captured, then a run: an eager launch and a replay.
        t.launched(("a", (1, 1, 1)), true);
        t.launched(("b", (2, 1, 1)), true);
        let graph = t.take_captured();
        t.launched(("ignored", (1, 1, 1)), false); // no run open
        t.begin();
        t.launched(("c", (3, 1, 1)), false);
        t.replayed(&graph);
        t.resolve(&[100, 150, 400], 3, 1000.0);
        let (k, mismatched) = t.take();
        assert_eq!((k.runs, mismatched), (1, 0));
        assert_eq!(
            k.rows,
            vec![
                ("c 3x1x1".to_string(), 50.0, 1),
                ("a 1x1x1".to_string(), 250.0, 1)
            ]
        );
        // The last kernel and the run's edges: 1000 - (400 - 100).
        assert_eq!(k.between_ns, 700.0);
    }

    #[test]
    fn a_run_whose_stamps_do_not_match_is_not_counted() {
        let mut t = tracer();
        t.begin();
        t.launched(("a", (1, 1, 1)), false);
        t.launched(("b", (1, 1, 1)), false);
        t.resolve(&[1, 2, 3], 3, 10.0);
        let (k, mismatched) = t.take();
        assert_eq!((k.runs, mismatched), (0, 1));
    }
}
