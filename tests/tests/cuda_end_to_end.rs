//! The CUDA backend end to end on the tiny preset against the CPU reference:
//! prefill hidden states (relative L2 under 5e-3), a 200-tick fastslow replay
//! (waypoints), and the golden equivalence (monolithic prefill against
//! incremental appends) on the CUDA path, reported in millimetres. Skips,
//! saying so, without a CUDA driver.

use fastslow::backend::Backend;
use fastslow::cache::{plan, FrameRef};
use fastslow::cuda::CudaBackend;
use fastslow::model::{Piece, Workspace};
use fastslow::synth::{self, Preset};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Model};
use fastslow_tests::{random_frames, random_state, random_tokens, rel_l2};
use std::sync::Arc;

const PREFILL_TOL: f64 = 5e-3;

fn cuda() -> Option<CudaBackend> {
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine");
        return None;
    }
    Some(CudaBackend::new(0).expect("a CUDA device"))
}

fn models(b: CudaBackend) -> (Arc<Model<CpuBackend>>, Arc<Model<CudaBackend>>) {
    let cfg = Preset::Tiny.config();
    // fp16 weights on both sides: the CPU converts them to f32 exactly.
    let w = synth::in_memory(&cfg, 31, fastslow_loader::DType::F16);
    (
        Arc::new(Model::load(CpuBackend, &w, &cfg).unwrap()),
        Arc::new(Model::load(b, &w, &cfg).unwrap()),
    )
}

fn prefill<B: Backend>(
    m: &Model<B>,
    instr: &[u32],
    frames: &[Vec<f32>],
) -> (B::Kv, Vec<f32>, usize) {
    let refs: Vec<FrameRef<'_>> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| FrameRef {
            tick: i as u64,
            tokens: f,
        })
        .collect();
    let (pieces, layout) = plan(instr, &refs, None, 4);
    let b = &m.backend;
    let mut kv = b.alloc_kv(m.kv_shape(layout.len() + 8)).unwrap();
    let mut ws = Workspace::new(b, &m.backbone.stack, layout.len()).unwrap();
    m.backbone.forward(b, &pieces, &mut kv, 0, &mut ws).unwrap();
    (kv, b.read(&ws.h).unwrap(), layout.len())
}

fn expert<B: Backend>(m: &Model<B>, kv: &B::Kv, n: usize) -> Vec<f32> {
    let state = random_state(16, 3);
    let frame = random_frames_like(m, 4);
    let mut ws = m.expert.workspace(&m.backend).unwrap();
    m.expert
        .forward(&m.backend, &state, &frame, kv, n, &mut ws)
        .unwrap()
        .into_iter()
        .flatten()
        .collect()
}

fn random_frames_like<B: Backend>(m: &Model<B>, seed: u64) -> Vec<f32> {
    let mut rng = synth::Rng::new(seed);
    rng.vec(
        m.config.expert.n_visual * m.config.backbone.hidden_size,
        1.0,
    )
}

#[test]
fn cuda_prefill_replay_and_golden_match_the_cpu() {
    let Some(b) = cuda() else { return };
    let (cpu, gpu) = models(b);
    let instr = random_tokens(40, 512, 1);
    let frames = random_frames(&cpu, 40, 2);

    // Prefill of 40 instruction tokens and 40 frames.
    let (kv_c, h_c, n) = prefill(&cpu, &instr, &frames);
    let (kv_g, h_g, _) = prefill(&gpu, &instr, &frames);
    let e = rel_l2(&h_g, &h_c);
    println!("prefill ({n} tokens) hidden states, cuda vs cpu: relative L2 {e:.2e} (tolerance {PREFILL_TOL:e})");
    assert!(e < PREFILL_TOL);
    let (wc, wg) = (expert(&cpu, &kv_c, n), expert(&gpu, &kv_g, n));
    println!(
        "expert on those caches: relative L2 {:.2e}",
        rel_l2(&wg, &wc)
    );
    assert!(rel_l2(&wg, &wc) < PREFILL_TOL);

    // Golden equivalence on the CUDA path: monolithic vs incremental.
    let g = &gpu.backend;
    let mut kv_i = g.alloc_kv(gpu.kv_shape(n + 8)).unwrap();
    let refs = [FrameRef {
        tick: 0,
        tokens: &frames[0],
    }];
    let (pieces, l0) = plan(&instr, &refs, None, 4);
    let mut ws = Workspace::new(g, &gpu.backbone.stack, l0.len()).unwrap();
    gpu.backbone
        .forward(g, &pieces, &mut kv_i, 0, &mut ws)
        .unwrap();
    let mut ws4 = Workspace::new(g, &gpu.backbone.stack, 4).unwrap();
    let mut len = l0.len();
    for f in &frames[1..] {
        gpu.backbone
            .forward(g, &[Piece::Embeds(f)], &mut kv_i, len, &mut ws4)
            .unwrap();
        len += 4;
    }
    let (wm, wi) = (expert(&gpu, &kv_g, n), expert(&gpu, &kv_i, n));
    let mm = wm
        .iter()
        .zip(&wi)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
        * 1000.0;
    println!("golden on cuda: largest waypoint difference monolithic vs incremental {mm:.3} mm (paper's bound 4 mm)");
    assert!(mm < 4.0);

    // 200-tick replay, fastslow, teacher-forced state so both agents see the same inputs.
    let run = |agent: &mut dyn FnMut(&[f32], &EgoState) -> Vec<f32>| -> Vec<Vec<f32>> {
        let frames = random_frames(&cpu, 200, 9);
        (0..200)
            .map(|t| {
                let ego = EgoState {
                    prev_waypoints: Some(vec![[0.5 * t as f32 / 200.0, 0.1]; 5]),
                    control: [0.0, 0.4, 0.0],
                    speed: 5.0,
                    target: [20.0, 1.0],
                };
                agent(&frames[t], &ego)
            })
            .collect()
    };
    let cfg = AgentConfig {
        window_cap: 16,
        keep_on_cap: 6,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let mut ac = Agent::new(cpu.clone(), cfg.clone()).unwrap();
    let mut ag = Agent::new(gpu.clone(), cfg).unwrap();
    ac.set_instruction(&instr[..12]).unwrap();
    ag.set_instruction(&instr[..12]).unwrap();
    let oc = run(&mut |f, e| {
        ac.tick(f, e)
            .unwrap()
            .waypoints
            .into_iter()
            .flatten()
            .collect()
    });
    let og = run(&mut |f, e| {
        ag.tick(f, e)
            .unwrap()
            .waypoints
            .into_iter()
            .flatten()
            .collect()
    });
    let flat = |v: &Vec<Vec<f32>>| v.iter().flatten().copied().collect::<Vec<f32>>();
    let e = rel_l2(&flat(&og), &flat(&oc));
    let worst = flat(&og)
        .iter()
        .zip(flat(&oc))
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    println!("200-tick replay, cuda vs cpu agent: waypoints relative L2 {e:.2e}, largest difference {:.2} mm", worst * 1000.0);
    assert!(e < PREFILL_TOL);
}
