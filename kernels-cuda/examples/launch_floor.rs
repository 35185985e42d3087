//! What a chain of dependent kernels costs a kernel on this card, apart from
//! the work in it: the floor under any op-by-op expert tick (about 224
//! dependent kernels: 7 a layer, 32 layers). Each row times a CUDA graph of
//! 224 launches of `chain_step` (launch_floor.cu: wait for the kernel before,
//! read what it wrote, write for the next), median of 30 replays, divided by
//! the launches; with programmatic dependent launch on and off (sm_90), and
//! with each block also streaming a few KB no kernel read before (one DRAM
//! round trip a kernel, as a projection has) after or before its wait.
//! `cargo run --release -p fastslow-kernels-cuda --example launch_floor`
//! (`scripts/device.sh launchfloor` runs the built example).

use cudarc::driver::LaunchConfig;
use fastslow_kernels_cuda::{launch, DevBuf, Gpu, BENCH_SOURCES};

const CHAIN: usize = 224;
const THREADS: u32 = 128;
const REPLAYS: usize = 30;

struct Row {
    what: &'static str,
    /// Blocks an SM (0: one block in all).
    blocks_per_sm: u32,
    /// 16-byte loads a thread of the cold range (x 2 KB a block at 128 threads).
    cold_loads: i32,
    early: i32,
}

impl Row {
    /// The grid on `sms` SMs (0 blocks an SM: one block).
    fn blocks(&self, sms: usize) -> u32 {
        (self.blocks_per_sm * sms as u32).max(1)
    }

    /// Bytes of the cold range one kernel reads.
    fn cold_bytes(&self, sms: usize) -> u64 {
        self.blocks(sms) as u64 * self.cold_loads as u64 * THREADS as u64 * 16
    }
}

const ROWS: &[Row] = &[
    Row {
        what: "1 block",
        blocks_per_sm: 0,
        cold_loads: 0,
        early: 0,
    },
    Row {
        what: "a block an SM",
        blocks_per_sm: 1,
        cold_loads: 0,
        early: 0,
    },
    Row {
        what: "4 blocks an SM",
        blocks_per_sm: 4,
        cold_loads: 0,
        early: 0,
    },
    Row {
        what: "a block an SM, 4 KB cold a block after the wait",
        blocks_per_sm: 1,
        cold_loads: 2,
        early: 0,
    },
    Row {
        what: "a block an SM, 16 KB cold a block after the wait",
        blocks_per_sm: 1,
        cold_loads: 8,
        early: 0,
    },
    Row {
        what: "a block an SM, 16 KB cold a block before the wait",
        blocks_per_sm: 1,
        cold_loads: 8,
        early: 1,
    },
    Row {
        what: "4 blocks an SM, 16 KB cold a block after the wait",
        blocks_per_sm: 4,
        cold_loads: 8,
        early: 0,
    },
];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Microseconds a kernel of the chain, median over the replays.
fn time_chain(gpu: &Gpu, bufs: &[DevBuf; 2], cold: &DevBuf, row: &Row, graph: bool) -> f64 {
    let blocks = row.blocks(gpu.sm_count);
    let cfg = LaunchConfig {
        grid_dim: (blocks, 1, 1),
        block_dim: (THREADS, 1, 1),
        shared_mem_bytes: 0,
    };
    let cold_step = row.cold_bytes(gpu.sm_count);
    assert!(
        cold_step * CHAIN as u64 <= cold.bytes as u64,
        "cold range too small"
    );
    let issue = || -> fastslow_kernels_cuda::Result<()> {
        for i in 0..CHAIN {
            let (src, dst) = (bufs[i % 2].ptr, bufs[(i + 1) % 2].ptr);
            let cold_at = cold.ptr + i as u64 * cold_step;
            let (loads, early) = (row.cold_loads, row.early);
            launch!(gpu, "chain_step", cfg; src, dst, cold_at, loads, early)?;
        }
        Ok(())
    };
    let captured = graph.then(|| gpu.capture(issue).expect("capture"));
    let run = || match &captured {
        Some(g) => g.replay().expect("replay"),
        None => issue().expect("launch"),
    };
    for _ in 0..3 {
        run();
    }
    gpu.sync().expect("sync");
    let times = (0..REPLAYS)
        .map(|_| {
            let t = gpu.timer().expect("timer");
            run();
            gpu.elapsed_ms(&t).expect("elapsed") as f64
        })
        .collect();
    median(times) * 1e3 / CHAIN as f64
}

fn main() {
    let mut gpu = Gpu::new(0).unwrap_or_else(|e| panic!("{e}"));
    gpu.load_sources(BENCH_SOURCES)
        .unwrap_or_else(|e| panic!("{e}"));
    println!("{} ({}, {} SMs)", gpu.name, gpu.arch, gpu.sm_count);
    let max_threads = 4 * gpu.sm_count * THREADS as usize;
    let bufs = [
        gpu.alloc(16 * max_threads).unwrap(),
        gpu.alloc(16 * max_threads).unwrap(),
    ];
    for b in &bufs {
        gpu.memset(b, 0).unwrap();
    }
    let cold = gpu.alloc(CHAIN * max_threads * 8 * 16).unwrap();
    gpu.memset(&cold, 0).unwrap();
    gpu.sync().unwrap();
    let pdl_here = gpu.pdl;
    println!("{CHAIN} dependent kernels of {THREADS} threads a block, a CUDA graph each; us a kernel, median of {REPLAYS}");
    for row in ROWS {
        let cold_bytes = row.cold_bytes(gpu.sm_count);
        let mut cells = Vec::new();
        for pdl in [true, false] {
            if pdl && !pdl_here {
                continue;
            }
            gpu.pdl = pdl;
            let us = time_chain(&gpu, &bufs, &cold, row, true);
            let rate = if cold_bytes > 0 {
                format!(" ({:.0} GB/s of cold bytes)", cold_bytes as f64 / us / 1e3)
            } else {
                String::new()
            };
            cells.push(format!(
                "PDL {}: {us:.2} us{rate}",
                if pdl { "on" } else { "off" }
            ));
        }
        println!("{:<52} {}", row.what, cells.join(", "));
    }
    gpu.pdl = pdl_here;
    let us = time_chain(&gpu, &bufs, &cold, &ROWS[1], false);
    println!(
        "{:<52} launched one by one, no graph: {us:.2} us",
        ROWS[1].what
    );
}
