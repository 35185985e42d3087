//! Per-stage latency of the CPU reference on the tiny preset: expert tick,
//! one-frame append, prefill of a 10-frame history, the LMDrive heads, and a
//! whole fastslow tick. (Device backends join here with their issues.)

use criterion::{criterion_group, criterion_main, Criterion};
use fastslow::backend::Backend;
use fastslow::cache::{plan, FrameRef};
use fastslow::model::{Piece, Workspace};
use fastslow::synth::{self, Preset, Rng};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Model};
use std::sync::Arc;

fn stages(c: &mut Criterion) {
    let cfg = Preset::Tiny.config();
    let model = Arc::new(
        Model::load(
            CpuBackend,
            &synth::in_memory(&cfg, 1, fastslow_loader::DType::F32),
            &cfg,
        )
        .unwrap(),
    );
    let b = &model.backend;
    let fw = cfg.expert.n_visual * cfg.backbone.hidden_size;
    let mut rng = Rng::new(2);
    let frames: Vec<Vec<f32>> = (0..11).map(|_| rng.vec(fw, 1.0)).collect();
    let instr: Vec<u32> = (1..41).collect();
    let refs: Vec<FrameRef<'_>> = frames[..10]
        .iter()
        .map(|f| FrameRef { tick: 0, tokens: f })
        .collect();
    let (pieces, layout) = plan(&instr, &refs, None, 4);
    let n = layout.len();
    let mut kv = b.alloc_kv(model.kv_shape(n + 4)).unwrap();
    let mut ws = Workspace::new(b, &model.backbone.stack, n).unwrap();

    let mut g = c.benchmark_group("cpu-tiny");
    g.bench_function("prefill 40 tokens + 10 frames", |bench| {
        bench.iter(|| {
            model
                .backbone
                .forward(b, &pieces, &mut kv, 0, &mut ws)
                .unwrap()
        })
    });
    let mut ws4 = Workspace::new(b, &model.backbone.stack, 4).unwrap();
    g.bench_function("append 1 frame", |bench| {
        bench.iter(|| {
            model
                .backbone
                .forward(b, &[Piece::Embeds(&frames[10])], &mut kv, n, &mut ws4)
                .unwrap()
        })
    });
    g.bench_function("LMDrive heads", |bench| {
        bench.iter(|| model.heads.run(b, &ws4.h, &[3]).unwrap())
    });
    let mut ews = model.expert.workspace(b).unwrap();
    let state = rng.vec(cfg.expert.state_dim, 1.0);
    g.bench_function("expert tick", |bench| {
        bench.iter(|| {
            model
                .expert
                .forward(b, &state, &frames[0], &kv, n + 4, &mut ews)
                .unwrap()
        })
    });
    let mut agent = Agent::new(model.clone(), AgentConfig::default()).unwrap();
    agent.set_instruction(&instr).unwrap();
    let ego = EgoState::default();
    let mut t = 0;
    g.bench_function("fastslow tick (amortised append)", |bench| {
        bench.iter(|| {
            t += 1;
            agent.tick(&frames[t % 11], &ego).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
