//! Criterion benchmarks of every stage (expert tick, one-frame append,
//! prefill / rebuild, legacy full recompute, the LMDrive heads, and a whole
//! tick of each mode) on every backend present: the CPU reference on the
//! tiny preset always; CUDA on the llama7b preset where a driver is present;
//! wgpu where an adapter is present: llama7b on a GPU, the tiny preset on a
//! CPU adapter (lavapipe).
//! Absent backends are named as skipped. `fastslow bench` gives the same
//! stages next to their floors; these are for tracking changes over time.

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use fastslow::backend::Backend;
use fastslow::cache::{plan, FrameRef};
use fastslow::model::{Piece, Workspace};
use fastslow::synth::{self, Preset, Rng};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Mode, Model};
use std::sync::Arc;

/// History of the timed stages, in frames (the paper's 40-frame window is
/// too slow for the CPU reference to sample well).
fn history(preset: Preset) -> usize {
    match preset {
        Preset::Tiny => 10,
        Preset::Llama7b => 40,
    }
}

fn stages<B: Backend>(c: &mut Criterion, backend: B, preset: Preset) {
    let cfg = preset.config();
    let weights = synth::in_memory(&cfg, 1, fastslow_loader::DType::F16);
    let model = Arc::new(Model::load(backend, &weights, &cfg).unwrap());
    drop(weights);
    let b = &model.backend;
    let group_name = format!("{:?} on {}", preset, b.name());
    let nv = cfg.expert.n_visual;
    let mut rng = Rng::new(2);
    let h = history(preset);
    let frames: Vec<Vec<f32>> = (0..=h)
        .map(|_| rng.vec(nv * cfg.backbone.hidden_size, 1.0))
        .collect();
    let instr: Vec<u32> = (1..41).collect();
    let refs: Vec<FrameRef<'_>> = frames[..h]
        .iter()
        .map(|f| FrameRef { tick: 0, tokens: f })
        .collect();
    let (pieces, layout) = plan(&instr, &refs, None, nv);
    let n = layout.len();
    let mut kv = b.alloc_kv(model.kv_shape(n + 2 * nv)).unwrap();
    let mut ws = Workspace::new(b, &model.backbone.stack, n).unwrap();
    let mut ws_frame = Workspace::new(b, &model.backbone.stack, nv).unwrap();
    let mut heads_ws = model.heads.workspace(b, 1).unwrap();
    let mut ews = model.expert.workspace(b).unwrap();
    let state = rng.vec(cfg.expert.state_dim, 1.0);

    let mut g = c.benchmark_group(group_name);
    g.sample_size(20);
    // A backend whose prefill takes over 0.1 s (wgpu through Vulkan: 6.3 s on
    // the H200 with the tiled GEMM v1) is sampled flat, 10 samples of one
    // iteration each, so that the group's legacy and frameskip ticks (a
    // prefill each) end within a device call. Timed on its second run (the
    // first builds pipelines).
    let mut prefill = || {
        model
            .backbone
            .forward(b, &pieces, &mut kv, 0, &mut ws)
            .unwrap();
        b.synchronize().unwrap()
    };
    prefill();
    let once = std::time::Instant::now();
    prefill();
    if once.elapsed().as_secs_f64() > 0.1 {
        g.sample_size(10).sampling_mode(SamplingMode::Flat);
    }
    g.bench_function(format!("prefill / rebuild ({h} frames)"), |bench| {
        bench.iter(&mut prefill)
    });
    g.bench_function(
        format!("legacy full recompute ({h} frames + heads)"),
        |bench| {
            bench.iter(|| {
                model
                    .backbone
                    .forward(b, &pieces, &mut kv, 0, &mut ws)
                    .unwrap();
                model
                    .heads
                    .run_in(b, &ws.h, &[n - 1], &mut heads_ws)
                    .unwrap()
            })
        },
    );
    g.bench_function("append 1 frame", |bench| {
        bench.iter(|| {
            model
                .backbone
                .forward(b, &[Piece::Embeds(&frames[h])], &mut kv, n, &mut ws_frame)
                .unwrap();
            b.synchronize().unwrap()
        })
    });
    g.bench_function("LMDrive heads", |bench| {
        bench.iter(|| {
            model
                .heads
                .run_in(b, &ws_frame.h, &[nv - 1], &mut heads_ws)
                .unwrap()
        })
    });
    g.bench_function("expert tick", |bench| {
        bench.iter(|| {
            model
                .expert
                .forward(b, &state, &frames[0], &kv, n + nv, &mut ews)
                .unwrap()
        })
    });
    for mode in [Mode::FastSlow, Mode::Legacy, Mode::FrameSkip] {
        let mut agent = Agent::new(
            model.clone(),
            AgentConfig {
                mode,
                ..AgentConfig::default()
            },
        )
        .unwrap();
        agent.set_instruction(&instr).unwrap();
        let ego = EgoState::default();
        let mut t = 0;
        g.bench_function(
            format!("whole tick, {mode} (schedule amortised)"),
            |bench| {
                bench.iter(|| {
                    t += 1;
                    agent.tick(&frames[t % frames.len()], &ego).unwrap()
                })
            },
        );
    }
    g.finish();
}

fn all_backends(c: &mut Criterion) {
    stages(c, CpuBackend, Preset::Tiny);
    if fastslow_kernels_cuda::driver_available() {
        match fastslow::cuda::CudaBackend::new(0) {
            Ok(b) => stages(c, b, Preset::Llama7b),
            Err(e) => println!("skipped: cuda ({e})"),
        }
    } else {
        println!("skipped: cuda (no CUDA driver on this machine)");
    }
    // llama7b on a GPU adapter; the tiny preset on a CPU one (lavapipe).
    match fastslow::wgpu::WgpuBackend::new() {
        Ok(b) if b.is_cpu_adapter() => stages(c, b, Preset::Tiny),
        Ok(b) => stages(c, b, Preset::Llama7b),
        Err(e) => println!("skipped: wgpu ({e})"),
    }
}

criterion_group!(benches, all_backends);
criterion_main!(benches);
