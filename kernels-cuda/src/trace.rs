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
//! projections and the expert attention) writes a record as it ends, at
//! the slot of its launch (the stamp index its block 0 published) and its
//! block: when it became resident and ended (the global timer), and its
//! SM's cycles at its four own phases, put on the global timeline at the
//! clock the run's blocks give.
//! [`BlockTimes`] puts each launch's blocks against its stamp: how many were
//! resident before it (their pre-wait work overlapped the kernel before),
//! when the last one arrived, when the median and the last one ended, and
//! how long from the last end to the next kernel's stamp (the boundary).
//! It perturbs more than the stamps: two global-timer reads and a few
//! stores a block.

use crate::profile::KernelTimes;
use crate::DevBuf;
use std::sync::Mutex;

/// Stamps the buffer holds (a tick is about 240 kernels, an append 200).
pub(crate) const TRACE_CAP: usize = 1 << 16;

/// The block trace's slots: launches of a run and blocks of a launch that
/// get a record (a tick is about 170 launches, an append 200; the expert's
/// grids are at most 384 blocks, the append's 688).
pub(crate) const BLOCK_LAUNCHES: usize = 256;
pub(crate) const BLOCKS_PER_LAUNCH: usize = 1024;

/// Words of a block record (`launch_order.cuh`'s `BlockTrace`, 8 a
/// record): the global timer when the block became resident (0: no record)
/// and when it ended; its SM's cycle counter then, at phases 2 to 5 (0: not
/// reached) and at its end.
pub(crate) const BLOCK_WORDS: usize = 8;
const ENTRY_NS: usize = 0;
const END_NS: usize = 1;
const ENTRY_CYCLES: usize = 2;
const PHASE_CYCLES: usize = 3;
const END_CYCLES: usize = 7;

/// The block trace of the timed runs since it was last taken, a row for
/// each kernel, grid and next kernel, in the order first seen. Times are nanoseconds
/// from the launch's stamp (its block 0 past the wait), summed over launches.
#[derive(Debug, Clone, Default)]
pub struct BlockTimes {
    pub runs: u64,
    pub rows: Vec<BlockRow>,
    /// The SM clock each run's records gave (cycles over global-timer
    /// nanoseconds, every block's span), summed over the runs.
    pub clock_ghz: f64,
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
    /// The median block's and the last block's residency (how many of a
    /// grid start only as the kernel before leaves), the median block's end
    /// and the last block's end.
    pub median_entry_ns: f64,
    pub last_entry_ns: f64,
    pub median_end_ns: f64,
    pub last_end_ns: f64,
    /// The last block's end to the next kernel's stamp, and the launches
    /// that had a next kernel.
    pub boundary_ns: f64,
    pub boundary_launches: u64,
    /// The median over the blocks that reached it of phases 2 to 5, and
    /// the launches where any block did.
    pub phase_ns: [f64; 4],
    pub phase_launches: [u64; 4],
}

impl BlockTimes {
    /// The rows as a table, microseconds from each launch's stamp, means
    /// over its launches (each kernel's phases: where its `trace_phase`
    /// calls are, linear_skinny.cu and expert_attention.cu).
    pub fn table(&self) -> String {
        let us = |ns: f64, n: u64| ns / n.max(1) as f64 * 1e-3;
        let mut out = format!(
            "  block trace (FASTSLOW_CUDA_TRACE=blocks), {} runs, phases at the SM clock of {:.3} GHz; us from each launch's stamp (its block 0 past the wait), mean of its launches:\n  {:<76} {:>8} {:>9} {:>7} {:>9} {:>8} {:>27} {:>10} {:>9} {:>8}\n",
            self.runs,
            self.clock_ghz / self.runs.max(1) as f64,
            "kernel",
            "launches",
            "recorded",
            "early",
            "median in",
            "last in",
            "median phases 2 / 3 / 4 / 5",
            "median end",
            "last end",
            "to next"
        );
        for r in &self.rows {
            let phases: Vec<String> = (0..4)
                .map(|k| {
                    if r.phase_launches[k] > 0 {
                        format!("{:.2}", us(r.phase_ns[k], r.phase_launches[k]))
                    } else {
                        "-".into()
                    }
                })
                .collect();
            out += &format!(
                "  {:<76} {:>8} {:>8.0}% {:>6.0}% {:>9.2} {:>8.2} {:>27} {:>10.2} {:>9.2} {:>8.2}\n",
                r.label,
                r.launches,
                100.0 * r.blocks as f64 / r.grid_blocks.max(1) as f64,
                100.0 * r.early as f64 / r.blocks.max(1) as f64,
                us(r.median_entry_ns, r.launches),
                us(r.last_entry_ns, r.launches),
                phases.join(" / "),
                us(r.median_end_ns, r.launches),
                us(r.last_end_ns, r.launches),
                us(r.boundary_ns, r.boundary_launches),
            );
        }
        out.pop();
        out
    }

    /// One run's records (`[launch][block]`, [`BLOCKS_PER_LAUNCH`] a launch)
    /// against its launches and stamps. A block's cycle marks are put on the
    /// global timeline from its entry at the run's clock: the sum of every
    /// block's cycles from entry to end over the sum of its global-timer
    /// nanoseconds (each span is a few microseconds of a timer that may step
    /// in one; their sum is not). A run without a usable clock is skipped.
    pub(crate) fn add_run(&mut self, run: &[Mark], stamps: &[u64], records: &[[u64; BLOCK_WORDS]]) {
        let n = run.len().min(stamps.len());
        let present = |r: &&[u64; BLOCK_WORDS]| {
            r[ENTRY_NS] != 0 && r[END_NS] >= r[ENTRY_NS] && r[END_CYCLES] >= r[ENTRY_CYCLES]
        };
        let used = &records[..(n * BLOCKS_PER_LAUNCH).min(records.len())];
        let (cycles, ns) = used.iter().filter(present).fold((0.0, 0.0), |(c, t), r| {
            (
                c + (r[END_CYCLES] - r[ENTRY_CYCLES]) as f64,
                t + (r[END_NS] - r[ENTRY_NS]) as f64,
            )
        });
        let per_ns = cycles / ns;
        if !(per_ns.is_finite() && per_ns > 0.0) {
            return;
        }
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        for (j, launch) in used.chunks(BLOCKS_PER_LAUNCH).enumerate() {
            let recs: Vec<&[u64; BLOCK_WORDS]> = launch.iter().filter(present).collect();
            if recs.is_empty() {
                continue;
            }
            let (kernel, (x, y, z)) = run[j];
            // By what comes next too: one kernel and grid may close
            // different boundaries (the expert's o_proj and down).
            let label = match run.get(j + 1).filter(|_| j + 1 < n) {
                Some((next, _)) => format!("{kernel} {x}x{y}x{z}, then {next}"),
                None => format!("{kernel} {x}x{y}x{z}"),
            };
            let at = stamps[j] as f64;
            // Nanoseconds from the stamp of a block's cycle mark.
            let mark = |r: &[u64; BLOCK_WORDS], cycles: u64| {
                r[ENTRY_NS] as f64 + (cycles as f64 - r[ENTRY_CYCLES] as f64) / per_ns - at
            };
            let ends: Vec<f64> = recs.iter().map(|r| mark(r, r[END_CYCLES])).collect();
            let last_end = ends.iter().copied().fold(f64::MIN, f64::max);
            let row = match self.rows.iter().position(|r| r.label == label) {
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
            row.early += recs.iter().filter(|r| r[ENTRY_NS] < stamps[j]).count() as u64;
            let entries: Vec<f64> = recs.iter().map(|r| r[ENTRY_NS] as f64 - at).collect();
            row.last_entry_ns += entries.iter().copied().fold(f64::MIN, f64::max);
            row.median_entry_ns += median(entries);
            row.median_end_ns += median(ends);
            row.last_end_ns += last_end;
            if j + 1 < n {
                row.boundary_ns += stamps[j + 1] as f64 - at - last_end;
                row.boundary_launches += 1;
            }
            for k in 0..4 {
                let reached: Vec<f64> = recs
                    .iter()
                    .filter(|r| r[PHASE_CYCLES + k] != 0)
                    .map(|r| mark(r, r[PHASE_CYCLES + k]))
                    .collect();
                if !reached.is_empty() {
                    row.phase_ns[k] += median(reached);
                    row.phase_launches[k] += 1;
                }
            }
        }
        self.runs += 1;
        self.clock_ghz += per_ns;
    }
}

/// A launch of a timed run: the kernel's name and grid.
pub(crate) type Mark = (&'static str, (u32, u32, u32));

/// The device buffer every module's `fastslow_trace` points at, and the
/// host's side; one a context, shared by its streams' handles.
pub(crate) struct TraceState {
    /// `[count, stamp 0, stamp 1, ...]`, u64 each.
    pub buf: DevBuf,
    /// With the block trace: [`BLOCK_LAUNCHES`] x [`BLOCKS_PER_LAUNCH`]
    /// records of [`BLOCK_WORDS`] u64 (`fastslow_blocks`), zeroed before
    /// each timed run.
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
        // An SM clock of 2 cycles a nanosecond. a: stamp at 1000; its two
        // blocks resident at 900 (early) and 1100, ending 600 ns later.
        // b: stamp 2000, one of its three blocks recorded, resident at
        // 1900, phases 2 and 3 at 200 and 300 ns after that, ending at 600.
        let rec = |entry: u64, c0: u64, p2: u64, p3: u64| {
            let at = |ns: u64| c0 + 2 * ns;
            let phase = |ns: u64| if ns == 0 { 0 } else { at(ns) };
            [entry, entry + 600, c0, phase(p2), phase(p3), 0, 0, at(600)]
        };
        let mut records = vec![[0u64; BLOCK_WORDS]; 2 * BLOCKS_PER_LAUNCH];
        records[0] = rec(900, 5_000, 0, 0);
        records[1] = rec(1100, 70_000, 0, 0);
        records[BLOCKS_PER_LAUNCH + 2] = rec(1900, 123, 200, 300);
        t.resolve(&[1000, 2000], 2, 5000.0, Some(&records));
        let b = t.take_blocks();
        assert_eq!(b.runs, 1);
        assert_eq!(b.clock_ghz, 2.0);
        let a = &b.rows[0];
        assert_eq!(
            (
                a.label.as_str(),
                a.launches,
                a.grid_blocks,
                a.blocks,
                a.early
            ),
            ("a 2x1x1, then b", 1, 2, 2, 1)
        );
        // Resident at -100 and 100 from the stamp, ends at 1500 and 1700:
        // the median (the upper one of two) and the last of each.
        assert_eq!(
            (
                a.median_entry_ns,
                a.last_entry_ns,
                a.median_end_ns,
                a.last_end_ns
            ),
            (100.0, 100.0, 700.0, 700.0)
        );
        assert_eq!((a.boundary_ns, a.boundary_launches), (300.0, 1));
        assert_eq!(a.phase_launches, [0; 4]);
        let bb = &b.rows[1];
        assert_eq!(
            (bb.grid_blocks, bb.blocks, bb.early, bb.boundary_launches),
            (3, 1, 1, 0)
        );
        assert_eq!(bb.phase_ns, [100.0, 200.0, 0.0, 0.0]);
        assert_eq!(bb.phase_launches, [1, 1, 0, 0]);
        assert_eq!(bb.last_end_ns, 500.0);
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
