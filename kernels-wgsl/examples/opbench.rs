//! Times each kernel alone on the default adapter, at the tiny preset's
//! shapes or (`SHAPES=llama7b`) at LLaMA-7B's and its expert's, and prints
//! the time per launch next to the bytes it must move and the rate that
//! implies:
//!
//!     cargo run --release -p fastslow-kernels-wgsl --example opbench
//!     SHAPES=llama7b STORAGE=f32 cargo run --release -p fastslow-kernels-wgsl --example opbench
//!
//! Each op is recorded `reps` times into one submit. Where the adapter has
//! device timestamps the time is the device's own (the host's recording
//! excluded), else the wall clock; the column says which.
use fastslow_kernels_wgsl::ops::{self, AttnGeom, KvLayer};
use fastslow_kernels_wgsl::{DevTensor, Gpu, GpuOptions};
use std::time::Instant;

struct Bench<'a> {
    gpu: &'a Gpu,
    /// Bytes of one stored value.
    value_bytes: f64,
}

impl Bench<'_> {
    /// `f` once (pipelines are built there), then `reps` times, timed.
    /// `values` is what one launch must read and write, in stored values;
    /// `flops` its multiply-adds times two (0 where it is a copy).
    fn time(&self, name: &str, values: f64, flops: f64, reps: usize, mut f: impl FnMut()) {
        f();
        self.gpu.synchronize().unwrap();
        self.gpu.timestamp_start();
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        self.gpu.timestamp_end();
        self.gpu.synchronize().unwrap();
        let wall_us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
        let device = self.gpu.timestamp_ms().unwrap();
        let (us, clock) = match device {
            Some(ms) => (ms * 1e3 / reps as f64, "device"),
            None => (wall_us, "wall"),
        };
        let gbps = values * self.value_bytes / (us * 1e-6) / 1e9;
        let tflops = flops / (us * 1e-6) / 1e12;
        println!(
            "{name:<52} {us:>10.1} us ({clock}; wall {wall_us:.1})  {gbps:>8.1} GB/s  {tflops:>7.3} TFLOP/s"
        );
    }

    fn tensor(&self, rows: usize, cols: usize) -> DevTensor {
        let x = self.gpu.tensor(rows, cols, false).unwrap();
        let vals: Vec<f32> = (0..rows * cols)
            .map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 1e-4)
            .collect();
        self.gpu.write_rows(&x, 0, &vals).unwrap();
        x
    }

    /// A skinny or tiled projection `[n, in_f] -> [n, out_f]` (tiled above 16 rows).
    fn linear(&self, n: usize, in_f: usize, out_f: usize, reps: usize) {
        self.linear_over(n, in_f, out_f, 1, reps);
    }

    /// [`Bench::linear`] cycling over `copies` weight matrices: 1 reads the
    /// same weights every launch (from L2 where they fit), 32 reads each
    /// layer's from DRAM, as the tick does.
    fn linear_over(&self, n: usize, in_f: usize, out_f: usize, copies: usize, reps: usize) {
        let x = self.tensor(n, in_f);
        let ws: Vec<DevTensor> = (0..copies).map(|_| self.tensor(out_f, in_f)).collect();
        let o = self.tensor(n, out_f);
        let kind = if n <= 16 { "skinny" } else { "tiled" };
        let values = (out_f * in_f + n * (in_f + out_f)) as f64;
        let mut i = 0;
        self.time(
            &format!(
                "linear {kind} n {n} [{in_f} -> {out_f}]{}",
                if copies > 1 { ", 32 weights" } else { "" }
            ),
            values,
            (2 * n * in_f * out_f) as f64,
            reps,
            || {
                let w = &ws[i % copies];
                i += 1;
                ops::linear(self.gpu, &x, w, None, 0, &o).unwrap()
            },
        );
    }

    /// SwiGLU over the stacked gate and up projections `[n, in_f] -> [n, d_ff]`.
    fn swiglu(&self, n: usize, in_f: usize, d_ff: usize, reps: usize) {
        self.swiglu_over(n, in_f, d_ff, 1, reps);
    }

    /// [`Bench::swiglu`] cycling over `copies` weight matrices.
    fn swiglu_over(&self, n: usize, in_f: usize, d_ff: usize, copies: usize, reps: usize) {
        let x = self.tensor(n, in_f);
        let ws: Vec<DevTensor> = (0..copies).map(|_| self.tensor(2 * d_ff, in_f)).collect();
        let o = self.tensor(n, d_ff);
        let values = (2 * d_ff * in_f + n * (in_f + d_ff)) as f64;
        let mut i = 0;
        self.time(
            &format!(
                "swiglu n {n} [{in_f} -> 2 x {d_ff}]{}",
                if copies > 1 { ", 32 weights" } else { "" }
            ),
            values,
            (4 * n * in_f * d_ff) as f64,
            reps,
            || {
                let w = &ws[i % copies];
                i += 1;
                ops::swiglu(self.gpu, &x, w, &o).unwrap()
            },
        );
    }

    fn rmsnorm(&self, n: usize, d: usize, reps: usize) {
        self.rmsnorm_named(&format!("rmsnorm [{n}, {d}]"), n, d, reps);
    }

    fn rmsnorm_named(&self, name: &str, n: usize, d: usize, reps: usize) {
        let (x, w, o) = (self.tensor(n, d), self.tensor(1, d), self.tensor(n, d));
        self.time(name, (2 * n * d + d) as f64, 0.0, reps, || {
            ops::rmsnorm(self.gpu, &x, &w, 1e-6, &o).unwrap()
        });
    }

    fn gather(&self, rows: usize, cols: usize, reps: usize) {
        let (src, dst) = (self.tensor(rows, cols), self.tensor(rows, cols));
        let all: Vec<usize> = (0..rows).collect();
        self.time(
            &format!("gather_rows [{rows}, {cols}] (the copy ceiling)"),
            (2 * rows * cols) as f64,
            0.0,
            reps,
            || ops::gather_rows(self.gpu, &src, &all, &dst, 0).unwrap(),
        );
    }

    /// The backbone's causal attention of `n` new rows at position `start`
    /// (their keys already in the cache), by the split kernels (as the
    /// append runs it, up to 16 rows) and by one workgroup a (row, head).
    fn causal_attention(&self, g: AttnGeom, n: usize, start: usize, capacity: usize, reps: usize) {
        let kv_values = g.kv_heads * capacity * g.head_dim;
        let (k, v) = (self.tensor(1, kv_values), self.tensor(1, kv_values));
        let qkv = self.tensor(n, (g.heads + 2 * g.kv_heads) * g.head_dim);
        let out = self.tensor(n, g.heads * g.head_dim);
        let scratch = ops::expert_scratch(self.gpu, g, capacity).unwrap();
        let kv = || KvLayer {
            k: k.single("k").unwrap(),
            v: v.single("v").unwrap(),
            capacity,
        };
        let values = (2 * g.kv_heads * (start + n) * g.head_dim) as f64;
        let flops = (4 * n * g.heads * (start + n) * g.head_dim) as f64;
        for (how, sc) in [("split", Some(&scratch)), ("per row", None)] {
            self.time(
                &format!("causal_attention {n} rows at {start} ({how})"),
                values,
                flops,
                reps,
                || ops::causal_attention(self.gpu, &qkv, g, kv(), start, sc, &out).unwrap(),
            );
        }
    }

    /// The expert's attention: `n_q` queries over `visible` cache positions
    /// of a cache of `capacity` (which sets the splits), cycling over
    /// `layers` caches: 1 reads the same one every launch (from L2 where it
    /// fits), 32 reads each layer's from DRAM, as the tick does.
    fn expert_attention(
        &self,
        g: AttnGeom,
        n_q: usize,
        capacity: usize,
        visible: &[u32],
        layers: usize,
        reps: usize,
    ) {
        let kv_values = g.kv_heads * capacity * g.head_dim;
        let caches: Vec<(DevTensor, DevTensor)> = (0..layers)
            .map(|_| (self.tensor(1, kv_values), self.tensor(1, kv_values)))
            .collect();
        let qkv = self.tensor(n_q, (g.heads + 2 * g.kv_heads) * g.head_dim);
        let out = self.tensor(n_q, g.heads * g.head_dim);
        let vis = self.gpu.buffer(4, "visible").unwrap();
        let scratch = ops::expert_scratch(self.gpu, g, capacity).unwrap();
        for &nv in visible {
            self.gpu.write_raw(&vis, 0, &nv.to_le_bytes()).unwrap();
            let values = (2 * g.kv_heads * nv as usize * g.head_dim) as f64;
            let mut layer = 0;
            self.time(
                &format!(
                    "expert_attention {n_q} q over {nv} of {capacity}, {} splits{}",
                    scratch.splits,
                    if layers > 1 { ", 32 caches" } else { "" }
                ),
                values,
                (4 * n_q * g.heads * (nv as usize + n_q) * g.head_dim) as f64,
                reps,
                || {
                    let (k, v) = &caches[layer % layers];
                    layer += 1;
                    let kv = KvLayer {
                        k: k.single("k").unwrap(),
                        v: v.single("v").unwrap(),
                        capacity,
                    };
                    ops::expert_attention(self.gpu, &qkv, g, kv, &vis, &scratch, &out).unwrap()
                },
            );
        }
    }
}

fn main() {
    let storage = match std::env::var("STORAGE").as_deref() {
        Ok("f32") => Some(fastslow_kernels_wgsl::Storage::F32),
        _ => None,
    };
    let gpu = Gpu::new(&GpuOptions {
        storage,
        ..GpuOptions::default()
    })
    .unwrap();
    let b = Bench {
        gpu: &gpu,
        value_bytes: gpu.storage.bytes() as f64,
    };
    let llama7b = std::env::var("SHAPES").as_deref() == Ok("llama7b");
    println!(
        "{} at the {} shapes",
        gpu.name(),
        if llama7b { "llama7b" } else { "tiny" }
    );
    let t = Instant::now();
    b.time("empty submit + wait", 0.0, 0.0, 20, || {
        gpu.synchronize().unwrap()
    });
    if llama7b {
        // The expert (hidden 512, 10 query rows, LLaMA-7B's 32 heads of 128).
        b.rmsnorm(10, 512, 50);
        b.linear(10, 512, 3 * 4096, 50);
        b.linear(10, 4096, 512, 50);
        b.swiglu(10, 512, 1376, 50);
        b.linear(10, 1376, 512, 50);
        // The same from 32 layers' weights (DRAM), as the tick reads them.
        b.linear_over(10, 512, 3 * 4096, 32, 64);
        b.linear_over(10, 4096, 512, 32, 64);
        b.swiglu_over(10, 512, 1376, 32, 64);
        b.linear_over(10, 1376, 512, 32, 64);
        let g = AttnGeom {
            heads: 32,
            kv_heads: 32,
            head_dim: 128,
        };
        // As the tick reads it at 40 frames (the bench's capacity 208 at
        // --history 40, 448 at 40,100): the same cache each launch, then
        // 32 layers' caches from DRAM; 0 visible is the fixed cost.
        b.expert_attention(g, 10, 512, &[0, 200, 440], 1, 50);
        b.expert_attention(g, 10, 208, &[200], 1, 50);
        b.expert_attention(g, 10, 208, &[200], 32, 64);
        b.expert_attention(g, 10, 448, &[200], 32, 64);
        b.causal_attention(g, 4, 196, 512, 50);
        // The backbone's append (4 rows) and a prefill's projection.
        b.rmsnorm(4, 4096, 50);
        b.linear(4, 4096, 3 * 4096, 10);
        b.linear(4, 4096, 4096, 10);
        b.swiglu(4, 4096, 11008, 10);
        b.linear(4, 11008, 4096, 10);
        b.linear(200, 4096, 4096, 3);
        b.gather(16384, 4096, 10);
    } else {
        b.rmsnorm(10, 64, 50);
        b.linear(10, 64, 256, 50);
        b.swiglu(10, 64, 172, 50);
        b.linear(10, 172, 64, 50);
        b.linear(4, 128, 256, 50);
        let g = AttnGeom {
            heads: 4,
            kv_heads: 2,
            head_dim: 32,
        };
        b.expert_attention(g, 10, 200, &[0, 104, 200], 1, 50);
        b.causal_attention(g, 4, 100, 200, 50);
        b.linear(104, 128, 256, 10);
        b.swiglu(104, 128, 344, 10);
        // A prefill-sized tile grid (the tiny shapes' are one or two tiles).
        b.linear(200, 1024, 1024, 3);
        b.swiglu(200, 1024, 1024, 3);
        b.gather(10000, 64, 50);
    }
    // The dispatch floor: one tiny op after another on the same output
    // (a barrier between each two), recorded whole before one submit, so
    // that the device, not the host's recording, is the slower side (the
    // rows above submit as they record, where the adapter is a GPU: for
    // their small ops they time the host; FASTSLOW_WGPU_SUBMIT_EVERY=0
    // times them all this way).
    let chain_gpu = Gpu::new(&GpuOptions {
        storage,
        submit_every: Some(0),
        ..GpuOptions::default()
    })
    .unwrap();
    let chain = Bench {
        gpu: &chain_gpu,
        value_bytes: b.value_bytes,
    };
    chain.rmsnorm_named("dispatch floor: rmsnorm [1, 64], one submit", 1, 64, 1000);
    println!(
        "{:?}; {:.1} s in all",
        gpu.stats(),
        t.elapsed().as_secs_f64()
    );
}
