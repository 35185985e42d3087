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
//!
//! `FASTSLOW_CUDA_TRACE=blocks` adds the block trace (`FASTSLOW_TRACE_BLOCKS`):
//! every block of the kernels that hold a `BlockTrace` (the skinny
//! projections and the expert attention) writes a record as it ends: when
//! it became resident, passed its wait, reached its two own phases, ended,
//! and which launch it belongs to (the stamp index its block 0 published).
//! [`BlockTimes`] puts each launch's blocks against its stamp: how many were
//! resident before it (their pre-wait work overlapped the kernel before),
//! when the last one arrived, when the median and the last one ended, and
//! how long from the last end to the next kernel's stamp (the boundary).
//! It perturbs more than the stamps: one more atomic a block, at its end.

use crate::profile::KernelTimes;
use crate::DevBuf;
use std::sync::Mutex;

/// Stamps the buffer holds (a tick is about 240 kernels, an append 200).
pub(crate) const TRACE_CAP: usize = 1 << 16;

/// Block records the block trace's buffer holds (a tick writes about 90,000).
pub(crate) const BLOCK_CAP: usize = 1 << 18;

/// Words of a block record (`launch_order.cuh`'s `BlockTrace`): resident,
/// past the wait, phase 2, phase 3 (0: not reached), end, the launch's
/// stamp index, the SM, the block's linear index.
pub(crate) const BLOCK_WORDS: usize = 8;

/// The block trace of the timed runs since it was last taken, a row for
/// each kernel and grid, in the order first seen. Times are nanoseconds
/// from the launch's stamp (its block 0 past the wait), summed over launches.
#[derive(Debug, Clone, Default)]
pub struct BlockTimes {
    pub runs: u64,
    pub rows: Vec<BlockRow>,
}

/// One kernel and grid of [`BlockTimes`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BlockRow {
    pub label: String,
    /// Launches with records.
    pub launches: u64,
    /// Blocks of those launches (their grids).
    pub grid_blocks: u64,
    /// Records found for them.
    pub blocks: u64,
    /// Blocks resident before their launch's stamp.
    pub early: u64,
    /// The last block to become resident, the median block's end and the
    /// last block's end.
    pub last_entry_ns: f64,
    pub median_end_ns: f64,
    pub last_end_ns: f64,
    /// The last block's end to the next kernel's stamp, and the launches
    /// that had a next kernel.
    pub boundary_ns: f64,
    pub boundary_launches: u64,
    /// The median block's phases 2 and 3, and the launches that had them.
    pub phase2_ns: f64,
    pub phase3_ns: f64,
    pub phase_launches: u64,
}

impl BlockTimes {
    /// The rows as a table, microseconds from each launch's stamp, means
    /// over its launches (phases: the expert attention's, `BlockTrace`'s
    /// 2 and 3 in expert_attention.cu).
    pub fn table(&self) -> String {
        let us = |ns: f64, n: u64| ns / n.max(1) as f64 * 1e-3;
        let mut out = format!(
            "  block trace (FASTSLOW_CUDA_TRACE=blocks), {} runs; us from each launch's stamp (its block 0 past the wait), mean of its launches:\n  {:<46} {:>8} {:>9} {:>7} {:>10} {:>10} {:>9} {:>10} {:>15}\n",
            self.runs,
            "kernel",
            "launches",
            "recorded",
            "early",
            "last in",
            "median end",
            "last end",
            "to next",
            "phases 2 / 3"
        );
        for r in &self.rows {
            let phases = if r.phase_launches > 0 {
                format!(
                    "{:.2} / {:.2}",
                    us(r.phase2_ns, r.phase_launches),
                    us(r.phase3_ns, r.phase_launches)
                )
            } else {
                "-".into()
            };
            out += &format!(
                "  {:<46} {:>8} {:>8.0}% {:>6.0}% {:>10.2} {:>10.2} {:>9.2} {:>10.2} {:>15}\n",
                r.label,
                r.launches,
                100.0 * r.blocks as f64 / r.grid_blocks.max(1) as f64,
                100.0 * r.early as f64 / r.blocks.max(1) as f64,
                us(r.last_entry_ns, r.launches),
                us(r.median_end_ns, r.launches),
                us(r.last_end_ns, r.launches),
                us(r.boundary_ns, r.boundary_launches),
                phases
            );
        }
        out.pop();
        out
    }

    /// One run's records against its launches and stamps.
    pub(crate) fn add_run(&mut self, run: &[Mark], stamps: &[u64], records: &[[u64; BLOCK_WORDS]]) {
        let n = run.len().min(stamps.len());
        let mut by_launch: Vec<Vec<&[u64; BLOCK_WORDS]>> = vec![Vec::new(); n];
        for r in records {
            if let Some(v) = by_launch.get_mut(r[5] as usize) {
                v.push(r);
            }
        }
        for (j, recs) in by_launch.iter().enumerate() {
            if recs.is_empty() {
                continue;
            }
            let (kernel, (x, y, z)) = run[j];
            let label = format!("{kernel} {x}x{y}x{z}");
            let at = stamps[j] as f64;
            let rel = |t: u64| t as f64 - at;
            let median = |mut v: Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let ends: Vec<f64> = recs.iter().map(|r| rel(r[4])).collect();
            let last_end = ends.iter().copied().fold(f64::MIN, f64::max);
            let row = match self.rows.iter_mut().position(|r| r.label == label) {
                Some(i) => &mut self.rows[i],
                None => {
                    self.rows.push(BlockRow {
                        label,
                        ..Default::default()
                    });
                    self.rows.last_mut().unwrap()
                }
            };
            row.launches += 1;
            row.grid_blocks += u64::from(x) * u64::from(y) * u64::from(z);
            row.blocks += recs.len() as u64;
            row.early += recs.iter().filter(|r| r[0] < stamps[j]).count() as u64;
            row.last_entry_ns += recs.iter().map(|r| rel(r[0])).fold(f64::MIN, f64::max);
            row.median_end_ns += median(ends);
            row.last_end_ns += last_end;
            if j + 1 < n {
                row.boundary_ns += stamps[j + 1] as f64 - at - last_end;
                row.boundary_launches += 1;
            }
            let phased: Vec<_> = recs.iter().filter(|r| r[2] != 0 && r[3] != 0).collect();
            if !phased.is_empty() {
                row.phase2_ns += median(phased.iter().map(|r| rel(r[2])).collect());
                row.phase3_ns += median(phased.iter().map(|r| rel(r[3])).collect());
                row.phase_launches += 1;
            }
        }
        self.runs += 1;
    }
}

/// A launch of a timed run: the kernel's name and grid.
pub(crate) type Mark = (&'static str, (u32, u32, u32));

/// The device buffer every module's `fastslow_trace` points at, and the
/// host's side; one a context, shared by its streams' handles.
pub(crate) struct TraceState {
    /// `[count, stamp 0, stamp 1, ...]`, u64 each.
    pub buf: DevBuf,
    /// With the block trace: `[count, 7 words unused, record 0, ...]`
    /// (`fastslow_blocks`, [`BLOCK_WORDS`] u64 a record).
    pub blocks: Option<DevBuf>,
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
    /// The block trace's totals (`FASTSLOW_CUDA_TRACE=blocks`).
    blocks: BlockTimes,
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
    /// and the block records (if the block trace is on) read back: into the
    /// totals.
    pub fn resolve(
        &mut self,
        stamps: &[u64],
        count: u64,
        run_ns: f64,
        records: Option<&[[u64; BLOCK_WORDS]]>,
    ) {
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
        if let Some(records) = records {
            self.blocks.add_run(&self.run, stamps, records);
        }
    }

    /// The totals so far and the runs not counted, and a fresh start.
    pub fn take(&mut self) -> (KernelTimes, u64) {
        (
            std::mem::take(&mut self.totals),
            std::mem::take(&mut self.mismatched),
        )
    }

    /// The block trace's totals so far, and a fresh start.
    pub fn take_blocks(&mut self) -> BlockTimes {
        std::mem::take(&mut self.blocks)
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
        t.resolve(&[100, 150, 400], 3, 1000.0, None);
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
    fn block_records_are_put_against_their_launch_stamp() {
        let mut t = tracer();
        t.begin();
        t.launched(("a", (2, 1, 1)), false);
        t.launched(("b", (3, 1, 1)), false);
        // a: stamps at 1000; its two blocks resident at 900 (early) and
        // 1100, ending at 1500 and 1700. b: stamp 2000, one of its three
        // blocks recorded, with phases.
        let rec = |entry, wait, p2, p3, end, seq| [entry, wait, p2, p3, end, seq, 0, 0];
        let records = [
            rec(900, 1000, 0, 0, 1500, 0),
            rec(1100, 1100, 0, 0, 1700, 0),
            rec(1900, 2000, 2100, 2200, 2500, 1),
            rec(5, 5, 5, 5, 5, 7), // no such launch: dropped
        ];
        t.resolve(&[1000, 2000], 2, 5000.0, Some(&records));
        let b = t.take_blocks();
        assert_eq!(b.runs, 1);
        let a = &b.rows[0];
        assert_eq!(
            (
                a.label.as_str(),
                a.launches,
                a.grid_blocks,
                a.blocks,
                a.early
            ),
            ("a 2x1x1", 1, 2, 2, 1)
        );
        assert_eq!(
            (a.last_entry_ns, a.median_end_ns, a.last_end_ns),
            (100.0, 700.0, 700.0)
        );
        assert_eq!(
            (a.boundary_ns, a.boundary_launches, a.phase_launches),
            (300.0, 1, 0)
        );
        let bb = &b.rows[1];
        assert_eq!(
            (bb.grid_blocks, bb.blocks, bb.early, bb.boundary_launches),
            (3, 1, 1, 0)
        );
        assert_eq!(
            (bb.phase2_ns, bb.phase3_ns, bb.last_end_ns),
            (100.0, 200.0, 500.0)
        );
    }

    #[test]
    fn a_run_whose_stamps_do_not_match_is_not_counted() {
        let mut t = tracer();
        t.begin();
        t.launched(("a", (1, 1, 1)), false);
        t.launched(("b", (1, 1, 1)), false);
        t.resolve(&[1, 2, 3], 3, 10.0, None);
        let (k, mismatched) = t.take();
        assert_eq!((k.runs, mismatched), (0, 1));
    }
}
