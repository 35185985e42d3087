//! Device time by kernel of the timed runs (`FASTSLOW_CUDA_PROFILE=1`,
//! [`Gpu::set_profile`](crate::Gpu::set_profile)): while a [`Timer`](crate::Timer)
//! is open, every launch on the stream gets an event just before it and one
//! just after it, and [`Gpu::elapsed_ms`](crate::Gpu::elapsed_ms) adds each
//! kernel's time (its start event to its end event) to a total keyed by
//! kernel and grid, and the rest of the run (the device waiting for the
//! host's next launch, copies, fills) to one total of its own.
//!
//! The events serialize the kernels: a kernel starts only after the one
//! before it has ended (no programmatic dependent launch across an event),
//! and the engine runs a profiled tick eagerly, not as a captured graph. So
//! each kernel's time is its own whole duration, from DRAM as it is in the
//! tick (unlike ncu, which flushes the caches and replays a kernel alone),
//! and the profile's sum is above the graph's time by what the overlap
//! saves.

use crate::Result;
use cudarc::driver::{sys, CudaContext, CudaEvent, CudaStream};
use std::sync::Arc;

/// The profile summed over the timed runs since it was last taken.
#[derive(Debug, Clone, Default)]
pub struct KernelTimes {
    /// Timed runs summed.
    pub runs: u64,
    /// (kernel name and grid, total nanoseconds, launches), in the order
    /// first seen.
    pub rows: Vec<(String, f64, u64)>,
    /// Nanoseconds of the runs outside every kernel: between the timer's
    /// start and the first kernel, between kernels, after the last.
    pub between_ns: f64,
}

impl KernelTimes {
    pub(crate) fn add(&mut self, label: String, ns: f64) {
        match self.rows.iter_mut().find(|r| r.0 == label) {
            Some(row) => {
                row.1 += ns;
                row.2 += 1;
            }
            None => self.rows.push((label, ns, 1)),
        }
    }
}

/// The events of the open run and the totals.
pub(crate) struct Profiler {
    /// (before, after) a launch; reused from run to run, grown as needed.
    pool: Vec<(CudaEvent, CudaEvent)>,
    /// The open run's launches: kernel name and grid, in order.
    marks: Vec<(&'static str, (u32, u32, u32))>,
    /// A timer is open: launches are marked.
    open: bool,
    totals: KernelTimes,
}

impl Profiler {
    pub fn new() -> Profiler {
        Profiler {
            pool: Vec::new(),
            marks: Vec::new(),
            open: false,
            totals: KernelTimes::default(),
        }
    }

    /// A timer was started: the launches from now on belong to a new run
    /// (the marks of one that was never resolved are dropped).
    pub fn begin(&mut self) {
        self.marks.clear();
        self.open = true;
    }

    /// Records the event before a launch; `None` when no run is open.
    pub fn before(
        &mut self,
        ctx: &Arc<CudaContext>,
        stream: &CudaStream,
        kernel: &'static str,
        grid: (u32, u32, u32),
    ) -> Result<Option<usize>> {
        if !self.open {
            return Ok(None);
        }
        let i = self.marks.len();
        if i == self.pool.len() {
            let timed = Some(sys::CUevent_flags::CU_EVENT_DEFAULT);
            self.pool
                .push((ctx.new_event(timed)?, ctx.new_event(timed)?));
        }
        self.pool[i].0.record(stream)?;
        self.marks.push((kernel, grid));
        Ok(Some(i))
    }

    /// Records the event after launch `i` (from [`Profiler::before`]).
    pub fn after(&mut self, i: usize, stream: &CudaStream) -> Result<()> {
        Ok(self.pool[i].1.record(stream)?)
    }

    /// The run from `start` to `end` (both complete) into the totals.
    pub fn resolve(&mut self, start: &CudaEvent, end: &CudaEvent) -> Result<()> {
        if !self.open {
            return Ok(());
        }
        self.open = false;
        let ns = |a: &CudaEvent, b: &CudaEvent| -> Result<f64> {
            Ok(f64::from(a.elapsed_ms(b)?.max(0.0)) * 1e6)
        };
        let mut previous = start;
        for (i, &(kernel, (x, y, z))) in self.marks.iter().enumerate() {
            let (before, after) = &self.pool[i];
            self.totals.between_ns += ns(previous, before)?;
            self.totals
                .add(format!("{kernel} {x}x{y}x{z}"), ns(before, after)?);
            previous = after;
        }
        self.totals.between_ns += ns(previous, end)?;
        self.totals.runs += 1;
        self.marks.clear();
        Ok(())
    }

    /// The totals so far, and a fresh start.
    pub fn take(&mut self) -> KernelTimes {
        std::mem::take(&mut self.totals)
    }
}
