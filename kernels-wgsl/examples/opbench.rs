//! Times each kernel alone at the tiny preset's shapes on the default
//! adapter: `cargo run -p fastslow-kernels-wgsl --example opbench --profile test`.
use fastslow_kernels_wgsl::ops::{self, AttnGeom, KvLayer};
use fastslow_kernels_wgsl::{Gpu, GpuOptions};
use std::time::Instant;

fn time(gpu: &Gpu, name: &str, reps: usize, mut f: impl FnMut()) {
    f();
    gpu.synchronize().unwrap();
    let t = Instant::now();
    for _ in 0..reps {
        f();
    }
    gpu.synchronize().unwrap();
    let us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
    println!("{name:<48} {us:>9.1} us");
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
    println!("{}", gpu.name());
    let t = |r, c| {
        let x = gpu.tensor(r, c, false).unwrap();
        gpu.write_rows(&x, 0, &vec![0.01; r * c]).unwrap();
        x
    };
    let reps = 50;
    let x = t(10, 64);
    let w = t(64, 64);
    let o = t(10, 64);
    time(&gpu, "empty submit+wait", reps, || {
        gpu.synchronize().unwrap()
    });
    time(&gpu, "rmsnorm [10, 64]", reps, || {
        ops::rmsnorm(&gpu, &x, &w, 1e-6, &o).unwrap()
    });
    time(&gpu, "add [10, 64]", reps, || {
        ops::add(&gpu, &o, &x).unwrap()
    });
    let (xa, ya) = (t(1000, 64), t(1000, 64));
    time(&gpu, "add [1000, 64]", reps, || {
        ops::add(&gpu, &xa, &ya).unwrap()
    });
    let (xb, yb) = (t(10000, 64), t(10000, 64));
    time(&gpu, "add [10000, 64]", reps, || {
        ops::add(&gpu, &xb, &yb).unwrap()
    });
    let wqkv = t(256, 64);
    let qkv = t(10, 256);
    time(&gpu, "linear n 10 [64 -> 256]", reps, || {
        ops::linear(&gpu, &x, &wqkv, None, 0, &qkv).unwrap()
    });
    let wgu = t(344, 64);
    let f = t(10, 172);
    time(&gpu, "swiglu n 10 [64 -> 172]", reps, || {
        ops::swiglu(&gpu, &x, &wgu, &f).unwrap()
    });
    let wd = t(64, 172);
    time(&gpu, "linear n 10 [172 -> 64]", reps, || {
        ops::linear(&gpu, &f, &wd, None, 0, &o).unwrap()
    });
    let g = AttnGeom {
        heads: 4,
        kv_heads: 2,
        head_dim: 32,
    };
    let cap = 200;
    let k = gpu.buffer((2 * 32 * cap * 4) as u64, "k").unwrap();
    let v = gpu.buffer((2 * 32 * cap * 4) as u64, "v").unwrap();
    gpu.write_raw(&k, 0, &vec![0u8; k.size as usize]).unwrap();
    gpu.write_raw(&v, 0, &vec![0u8; v.size as usize]).unwrap();
    let vis = gpu.buffer(4, "vis").unwrap();
    gpu.write_raw(&vis, 0, &104u32.to_le_bytes()).unwrap();
    let sc = ops::expert_scratch(&gpu, g, cap).unwrap();
    let att = t(10, 128);
    let kvl = || KvLayer {
        k: &k,
        v: &v,
        capacity: cap,
    };
    time(&gpu, "expert_attention 10 q over 104", reps, || {
        ops::expert_attention(&gpu, &qkv, g, kvl(), &vis, &sc, &att).unwrap()
    });
    gpu.write_raw(&vis, 0, &0u32.to_le_bytes()).unwrap();
    time(&gpu, "expert_attention 10 q over 0", reps, || {
        ops::expert_attention(&gpu, &qkv, g, kvl(), &vis, &sc, &att).unwrap()
    });
    gpu.write_raw(&vis, 0, &200u32.to_le_bytes()).unwrap();
    time(&gpu, "expert_attention 10 q over 200", reps, || {
        ops::expert_attention(&gpu, &qkv, g, kvl(), &vis, &sc, &att).unwrap()
    });
    let inv = gpu.buffer(64, "inv").unwrap();
    gpu.write_raw(&inv, 0, &[0u8; 64]).unwrap();
    let x4 = t(4, 128);
    let w4 = t(256, 128);
    let q4 = t(4, 256);
    let a4 = t(4, 128);
    time(&gpu, "linear n 4 [128 -> 256]", reps, || {
        ops::linear(&gpu, &x4, &w4, None, 0, &q4).unwrap()
    });
    time(&gpu, "rope_kv_append 4 rows", reps, || {
        ops::rope_kv_append(&gpu, &q4, g, &inv, kvl(), 100).unwrap()
    });
    time(&gpu, "causal_attention 4 rows at 100", reps, || {
        ops::causal_attention(&gpu, &q4, g, kvl(), 100, &a4).unwrap()
    });
    let xp = t(104, 128);
    let wp = t(256, 128);
    let qp = t(104, 256);
    let ap = t(104, 128);
    time(&gpu, "linear n 104 [128 -> 256] (tiled)", 10, || {
        ops::linear(&gpu, &xp, &wp, None, 0, &qp).unwrap()
    });
    time(&gpu, "causal_attention 104 rows at 0", 10, || {
        ops::causal_attention(&gpu, &qp, g, kvl(), 0, &ap).unwrap()
    });
    let wgu2 = t(688, 128);
    let fp = t(104, 344);
    time(&gpu, "swiglu n 104 [128 -> 344] (tiled)", 10, || {
        ops::swiglu(&gpu, &xp, &wgu2, &fp).unwrap()
    });
    let s = gpu.stats();
    println!("{s:?}");
}
