//! A device backend end to end on the tiny preset against the CPU reference
//! (the same checks for every backend): prefill hidden states and the expert
//! on that cache (relative L2 under [`END_TO_END_TOL`]), the golden
//! equivalence (monolithic prefill against incremental appends) on the
//! device path, reported in millimetres (the paper's bound is 4 mm), and a
//! 200-tick fastslow replay of both agents.

use crate::{random_frames, random_state, random_tokens, rel_l2};
use fastslow::backend::Backend;
use fastslow::cache::{plan, FrameRef};
use fastslow::model::{Piece, Workspace};
use fastslow::synth::{self, Preset};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Model};
use std::sync::Arc;

pub const END_TO_END_TOL: f64 = 5e-3;

/// Prefill of `[instruction | frames]` into a fresh cache (a few positions
/// spare); returns the cache, the final hidden states and the length.
pub fn prefill<B: Backend>(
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
    let (pieces, layout) = plan(instr, &refs, None, m.config.expert.n_visual);
    let b = &m.backend;
    let mut kv = b.alloc_kv(m.kv_shape(layout.len() + 8)).unwrap();
    let mut ws = Workspace::new(b, &m.backbone.stack, layout.len()).unwrap();
    m.backbone.forward(b, &pieces, &mut kv, 0, &mut ws).unwrap();
    (kv, b.read(&ws.h).unwrap(), layout.len())
}

/// The expert's waypoints on `kv[0..n]` with a fixed random state and frame.
pub fn expert<B: Backend>(m: &Model<B>, kv: &B::Kv, n: usize) -> Vec<f32> {
    let state = random_state(m.config.expert.state_dim, 3);
    let frame = synth::Rng::new(4).vec(
        m.config.expert.n_visual * m.config.backbone.hidden_size,
        1.0,
    );
    let mut ws = m.expert.workspace(&m.backend).unwrap();
    m.expert
        .forward(&m.backend, &state, &frame, kv, n, &mut ws)
        .unwrap()
        .into_iter()
        .flatten()
        .collect()
}

/// Runs every check, printing each number next to its bound.
pub fn against_cpu<B: Backend>(device: B) {
    let cfg = Preset::Tiny.config();
    // fp16 weights on both sides: the CPU converts them to f32 exactly.
    let w = synth::in_memory(&cfg, 31, fastslow_loader::DType::F16);
    let cpu = Arc::new(Model::load(CpuBackend, &w, &cfg).unwrap());
    let gpu = Arc::new(Model::load(device, &w, &cfg).unwrap());
    let name = gpu.backend.name();
    let instr = random_tokens(40, cfg.backbone.vocab_size, 1);
    let frames = random_frames(&cpu, 40, 2);

    let (kv_c, h_c, n) = prefill(&cpu, &instr, &frames);
    let (kv_g, h_g, _) = prefill(&gpu, &instr, &frames);
    let e = rel_l2(&h_g, &h_c);
    println!("prefill ({n} tokens) hidden states, {name} vs cpu: relative L2 {e:.2e} (tolerance {END_TO_END_TOL:e})");
    assert!(e < END_TO_END_TOL);
    let e = rel_l2(&expert(&gpu, &kv_g, n), &expert(&cpu, &kv_c, n));
    println!("expert on those caches: relative L2 {e:.2e}");
    assert!(e < END_TO_END_TOL);

    // Golden equivalence on the device: instruction and one frame, then appends.
    let g = &gpu.backend;
    let mut kv_i = g.alloc_kv(gpu.kv_shape(n + 8)).unwrap();
    let (pieces, first) = plan(
        &instr,
        &[FrameRef {
            tick: 0,
            tokens: &frames[0],
        }],
        None,
        4,
    );
    let mut ws = Workspace::new(g, &gpu.backbone.stack, first.len()).unwrap();
    gpu.backbone
        .forward(g, &pieces, &mut kv_i, 0, &mut ws)
        .unwrap();
    let mut ws4 = Workspace::new(g, &gpu.backbone.stack, 4).unwrap();
    let mut len = first.len();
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
    println!("golden on {name}: largest waypoint difference monolithic vs incremental {mm:.3} mm (paper's bound 4 mm)");
    assert!(mm < 4.0);

    // 200-tick replay, teacher-forced state so both agents see the same inputs.
    let replay_frames = random_frames(&cpu, 200, 9);
    let agent_cfg = AgentConfig {
        window_cap: 16,
        keep_on_cap: 6,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let replay = |agent: &mut dyn FnMut(&[f32], &EgoState) -> Vec<f32>| -> Vec<f32> {
        (0..200)
            .flat_map(|t| {
                let ego = EgoState {
                    prev_waypoints: Some(vec![[0.5 * t as f32 / 200.0, 0.1]; 5]),
                    control: [0.0, 0.4, 0.0],
                    speed: 5.0,
                    target: [20.0, 1.0],
                };
                agent(&replay_frames[t], &ego)
            })
            .collect()
    };
    let mut ac = Agent::new(cpu.clone(), agent_cfg.clone()).unwrap();
    let mut ag = Agent::new(gpu.clone(), agent_cfg).unwrap();
    ac.set_instruction(&instr[..12]).unwrap();
    ag.set_instruction(&instr[..12]).unwrap();
    let oc = replay(&mut |f, e| {
        ac.tick(f, e)
            .unwrap()
            .waypoints
            .into_iter()
            .flatten()
            .collect()
    });
    let t0 = std::time::Instant::now();
    let og = replay(&mut |f, e| {
        let out = ag.tick(f, e).unwrap();
        // Between ticks, as an agent's loop does (wgpu's recording ahead).
        ag.prepare().unwrap();
        out.waypoints.into_iter().flatten().collect()
    });
    let ms_per_tick = t0.elapsed().as_secs_f64() * 1e3 / 200.0;
    let e = rel_l2(&og, &oc);
    let worst = og
        .iter()
        .zip(&oc)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    println!(
        "200-tick replay, {name} vs cpu agent: waypoints relative L2 {e:.2e}, largest difference {:.2} mm ({ms_per_tick:.2} ms a tick)",
        worst * 1000.0
    );
    assert!(e < END_TO_END_TOL);
}
