//! The persistent expert kernel alone (`expert_stack.cu`) at LLaMA-7B's
//! expert shapes on random weights: its time per launch (CUDA events,
//! median of 50) with the bandwidth it implies, then one traced launch:
//! where a layer's time goes, phase by phase and barrier by barrier. Both
//! grid barriers and both rings (the consumer's own copies, v3, and the
//! producer warp's, v4), at 40 and 100 frames of history.
//! `cargo run --release -p fastslow-kernels-cuda --example stack_trace`
//! (`scripts/device.sh stack` runs the built example).

use fastslow_kernels_cuda::ops::attention::AttnGeom;
use fastslow_kernels_cuda::ops::expert_stack::{
    chunks_a_layer, ExpertStack, LayerPtrs, StackGeom, StackOptions,
};
use fastslow_kernels_cuda::{DevBuf, Gpu};

const LAYERS: usize = 32;
const TOKENS: usize = 10;
const WIDTH: usize = 512;
const D_FF: usize = 1376;
const CAPACITY: usize = 1088;

/// `n` fp16 values, uniform in (-scale, scale), from a fixed seed.
fn random_f16(n: usize, scale: f32, seed: u64) -> Vec<u16> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let u = (s >> 40) as f32 / (1u64 << 24) as f32;
            half::f16::from_f32((2.0 * u - 1.0) * scale).to_bits()
        })
        .collect()
}

fn filled(gpu: &Gpu, n: usize, scale: f32, seed: u64) -> DevBuf {
    let buf = gpu.alloc(2 * n).expect("device memory");
    gpu.upload(&buf, 0, &random_f16(n, scale, seed))
        .expect("upload");
    buf
}

fn main() {
    let gpu = Gpu::new(0).unwrap_or_else(|e| panic!("{e}"));
    let attn = AttnGeom {
        heads: 32,
        kv_heads: 32,
        head_dim: 128,
    };
    let geom = StackGeom {
        layers: LAYERS,
        tokens: TOKENS,
        width: WIDTH,
        d_ff: D_FF,
        attn,
        eps_bits: 1e-6f32.to_bits(),
    };
    let q_w = attn.heads * attn.head_dim;
    // Every layer its own buffers (so that nothing stays in L2), one layer's
    // random values each.
    let inv = |n: usize| 1.0 / (n as f32).sqrt();
    let shapes = [
        (WIDTH, 1.0),
        (attn.qkv_width() * WIDTH, inv(WIDTH)),
        (WIDTH * q_w, inv(q_w)),
        (WIDTH, 1.0),
        (2 * D_FF * WIDTH, inv(WIDTH)),
        (WIDTH * D_FF, inv(D_FF)),
    ];
    let host: Vec<Vec<u16>> = shapes
        .iter()
        .enumerate()
        .map(|(i, &(n, s))| random_f16(n, s, 7 + i as u64))
        .collect();
    let mut weights = Vec::new();
    let mut ptrs: Vec<LayerPtrs> = Vec::new();
    for _ in 0..LAYERS {
        let bufs: Vec<DevBuf> = host
            .iter()
            .map(|h| {
                let b = gpu.alloc(2 * h.len()).expect("device memory");
                gpu.upload(&b, 0, h).expect("upload");
                b
            })
            .collect();
        let mut p = [0u64; 6];
        for (slot, b) in p.iter_mut().zip(&bufs) {
            *slot = b.ptr;
        }
        ptrs.push(p);
        weights.push(bufs);
    }
    let weight_bytes: usize = 2 * LAYERS * shapes.iter().map(|s| s.0).sum::<usize>();
    let cache = LAYERS * attn.kv_heads * CAPACITY * attn.head_dim;
    let (k, v) = (filled(&gpu, cache, 1.0, 3), filled(&gpu, cache, 1.0, 5));
    let x = filled(&gpu, TOKENS * WIDTH, 1.0, 11);
    let (qkv, out, ffn) = (
        gpu.alloc(2 * TOKENS * attn.qkv_width()).unwrap(),
        gpu.alloc(2 * TOKENS * q_w).unwrap(),
        gpu.alloc(2 * TOKENS * D_FF).unwrap(),
    );
    let visible = gpu.alloc(4).unwrap();
    println!("{} ({}, {} SMs)", gpu.name, gpu.arch, gpu.sm_count);
    for (counting_barrier, whole_heads, producer_warp) in [
        (false, false, false),
        (true, false, false),
        (true, true, false),
        (false, false, true),
        (true, false, true),
    ] {
        let options = StackOptions {
            counting_barrier,
            whole_heads,
            producer_warp,
        };
        let prepare = || {
            ExpertStack::new(&gpu, geom, &ptrs, CAPACITY, options).unwrap_or_else(|e| panic!("{e}"))
        };
        let mut stack = prepare();
        println!(
            "=== {options:?}: {} blocks, {} ring slots, {} KB shared memory, {} splits a head",
            stack.blocks,
            stack.slots,
            stack.smem_bytes / 1024,
            stack.splits
        );
        for frames in [40usize, 100] {
            let nv = 40 + 4 * frames;
            gpu.upload(&visible, 0, &[nv as i32]).unwrap();
            let run =
                |s: &ExpertStack| s.run(&gpu, &x, &qkv, &out, &ffn, &k, &v, &visible).unwrap();
            for _ in 0..5 {
                run(&stack);
            }
            gpu.sync().unwrap();
            let mut times = Vec::new();
            for _ in 0..50 {
                let t = gpu.timer().unwrap();
                run(&stack);
                times.push(gpu.elapsed_ms(&t).unwrap() as f64);
            }
            times.sort_by(f64::total_cmp);
            let ms = times[times.len() / 2];
            let bytes = weight_bytes + 2 * 2 * LAYERS * attn.kv_heads * nv * attn.head_dim;
            println!(
                "{frames} frames ({nv} cached positions): {ms:.3} ms median of 50 (p90 {:.3}), {:.1} MB -> {:.0} GB/s",
                times[45],
                bytes as f64 / 1e6,
                bytes as f64 / ms / 1e6
            );
            stack.enable_trace(&gpu).unwrap();
            run(&stack);
            let trace = stack.last_trace(&gpu).unwrap().expect("traced");
            print!("{trace}");
            // A phase's critical path over the busiest block's chunks in it:
            // what a chunk costs where the phase is the ring's.
            let chunks = chunks_a_layer(&geom, stack.blocks, stack.splits, nv);
            println!(
                "  chunks of the busiest block {chunks:?}; us a chunk {:?}",
                trace
                    .phase_us
                    .iter()
                    .zip(chunks)
                    .map(|(us, n)| if n > 0 {
                        (us / n as f64 * 100.0).round() / 100.0
                    } else {
                        0.0
                    })
                    .collect::<Vec<_>>()
            );
            stack = prepare(); // untraced again for the next length
        }
    }
    drop(weights);
}
