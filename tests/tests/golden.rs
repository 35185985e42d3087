//! Golden equivalence (the paper's Section 3.3): a monolithic prefill and an
//! incremental one (prefill, then one-frame appends) give the same cache, the
//! same hidden states and the same expert waypoints, because rotary phases
//! depend only on absolute positions and attention is causal. The CPU
//! reference is f32: relative difference under 1e-5.
//!
//! And staleness: the expert on a prefix of the cache equals the expert on a
//! backbone that only ever saw that prefix.

use fastslow::backend::Backend;
use fastslow::cache::{plan, FrameRef};
use fastslow::model::{Piece, Workspace};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Model};
use fastslow_tests::{random_frames, random_state, random_tokens, rel_l2, tiny_model};

const TOL: f64 = 1e-5;

type Kv = <CpuBackend as Backend>::Kv;

fn prefill(
    model: &Model<CpuBackend>,
    instr: &[u32],
    frames: &[Vec<f32>],
    notice: Option<(&[u32], usize)>,
) -> (Kv, Vec<f32>, usize) {
    let refs: Vec<FrameRef<'_>> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| FrameRef {
            tick: i as u64,
            tokens: f,
        })
        .collect();
    let (pieces, layout) = plan(instr, &refs, notice, 4);
    let b = &model.backend;
    let mut kv = b.alloc_kv(model.kv_shape(layout.len())).unwrap();
    let mut ws = Workspace::new(b, &model.backbone.stack, layout.len()).unwrap();
    model
        .backbone
        .forward(b, &pieces, &mut kv, 0, &mut ws)
        .unwrap();
    (kv, b.read(&ws.h).unwrap(), layout.len())
}

fn expert(model: &Model<CpuBackend>, kv: &Kv, n_visible: usize, seed: u64) -> Vec<f32> {
    let b = &model.backend;
    let c = &model.config;
    let state = random_state(c.expert.state_dim, seed);
    let frame = &random_frames(model, 1, seed + 1)[0];
    let mut ws = model.expert.workspace(b).unwrap();
    model
        .expert
        .forward(b, &state, frame, kv, n_visible, &mut ws)
        .unwrap()
        .into_iter()
        .flatten()
        .collect()
}

fn all_kv(model: &Model<CpuBackend>, kv: &Kv, len: usize) -> Vec<f32> {
    (0..model.config.backbone.num_hidden_layers)
        .flat_map(|l| {
            let (k, v) = model.backend.read_kv(kv, l, len).unwrap();
            k.into_iter().chain(v)
        })
        .collect()
}

#[test]
fn monolithic_prefill_equals_incremental_appends() {
    let model = tiny_model(11);
    let vocab = model.config.backbone.vocab_size;
    let instr = random_tokens(10, vocab, 5);
    let notice = random_tokens(5, vocab, 6);
    let frames = random_frames(&model, 9, 7);
    let b = &model.backend;
    let mut largest = 0f64;

    // With and without a notice between frames 3 and 4.
    for notice in [None, Some((notice.as_slice(), 4usize))] {
        let (kv_m, hidden_m, n) = prefill(&model, &instr, &frames, notice);

        // Incremental: instruction and the first frame, then one piece at a time.
        let (mut kv_i, mut hidden_i, mut len) = {
            let (kv0, h0, n0) = prefill(&model, &instr, &frames[..1], None);
            let mut kv = b.alloc_kv(model.kv_shape(n)).unwrap();
            // Re-run the first prefill straight into the full-size buffer.
            let refs = [FrameRef {
                tick: 0,
                tokens: &frames[0],
            }];
            let (pieces, _) = plan(&instr, &refs, None, 4);
            let mut ws = Workspace::new(b, &model.backbone.stack, n0).unwrap();
            model
                .backbone
                .forward(b, &pieces, &mut kv, 0, &mut ws)
                .unwrap();
            assert_eq!(b.read(&ws.h).unwrap(), h0);
            drop(kv0);
            (kv, h0, n0)
        };
        for (j, f) in frames.iter().enumerate().skip(1) {
            let mut pieces = vec![];
            if let Some((t, at)) = notice {
                if at == j {
                    pieces.push(Piece::Tokens(t));
                }
            }
            pieces.push(Piece::Embeds(f));
            let rows = pieces
                .iter()
                .map(|p| p.len(model.config.backbone.hidden_size))
                .sum();
            let mut ws = Workspace::new(b, &model.backbone.stack, rows).unwrap();
            model
                .backbone
                .forward(b, &pieces, &mut kv_i, len, &mut ws)
                .unwrap();
            hidden_i.extend(b.read(&ws.h).unwrap());
            len += rows;
        }
        assert_eq!(len, n);

        let pairs = [
            (
                "cache (all layers)",
                all_kv(&model, &kv_i, n),
                all_kv(&model, &kv_m, n),
            ),
            ("hidden states", hidden_i.clone(), hidden_m.clone()),
            (
                "expert waypoints",
                expert(&model, &kv_i, n, 99),
                expert(&model, &kv_m, n, 99),
            ),
        ];
        for (what, inc, mono) in pairs {
            let e = rel_l2(&inc, &mono);
            println!(
                "notice {:>5}: {what}: relative difference {e:.2e}",
                notice.is_some()
            );
            largest = largest.max(e);
            assert!(e < TOL, "{what}: {e:.3e}");
        }
    }
    println!(
        "largest relative difference, monolithic vs incremental: {largest:.2e} (bound {TOL:e})"
    );
}

#[test]
fn agent_appends_build_the_same_cache_as_one_prefill() {
    let model = tiny_model(12);
    let instr = random_tokens(8, model.config.backbone.vocab_size, 1);
    let frames = random_frames(&model, 12, 2);
    let cfg = AgentConfig {
        k: 1,
        ..AgentConfig::default()
    };
    let mut agent = Agent::new(model.clone(), cfg).unwrap();
    agent.set_instruction(&instr).unwrap();
    let ego = EgoState {
        prev_waypoints: Some(vec![[0.5, -0.25]; 5]),
        control: [0.1, 0.4, 0.0],
        speed: 3.0,
        target: [12.0, 1.0],
    };
    let mut last = None;
    for f in &frames {
        last = Some(agent.tick(f, &ego).unwrap());
    }
    let last = last.unwrap();
    assert_eq!(last.visible_frames, frames.len());

    let (kv_m, _, n) = prefill(&model, &instr, &frames, None);
    let snap = agent.cache().snapshot();
    assert_eq!(snap.len, n);
    let e = rel_l2(
        &all_kv(&model, agent.cache().buffer(snap.buffer), n),
        &all_kv(&model, &kv_m, n),
    );
    println!("agent cache vs monolithic prefill: relative difference {e:.2e}");
    assert!(e < TOL);

    // The agent's last expert output equals the expert on the monolithic cache.
    let b = &model.backend;
    let mut state: Vec<f32> = ego
        .prev_waypoints
        .clone()
        .unwrap()
        .into_iter()
        .flatten()
        .collect();
    state.extend(ego.control);
    state.push(ego.speed);
    state.extend(ego.target);
    let mut ws = model.expert.workspace(b).unwrap();
    let want: Vec<f32> = model
        .expert
        .forward(b, &state, frames.last().unwrap(), &kv_m, n, &mut ws)
        .unwrap()
        .into_iter()
        .flatten()
        .collect();
    let got: Vec<f32> = last.waypoints.into_iter().flatten().collect();
    let e = rel_l2(&got, &want);
    println!("agent waypoints vs monolithic: relative difference {e:.2e}");
    assert!(e < TOL);
}

#[test]
fn expert_on_a_cache_prefix_equals_expert_on_a_backbone_that_saw_only_the_prefix() {
    let model = tiny_model(13);
    let instr = random_tokens(9, model.config.backbone.vocab_size, 3);
    let frames = random_frames(&model, 6, 4);
    let (kv_full, _, _) = prefill(&model, &instr, &frames, None);
    let mut largest = 0f64;
    let mut outputs = Vec::new();
    for k in 0..=frames.len() {
        let (kv_prefix, _, n_k) = prefill(&model, &instr, &frames[..k], None);
        let on_prefix_of_full = expert(&model, &kv_full, n_k, 42);
        let on_short = expert(&model, &kv_prefix, n_k, 42);
        let e = rel_l2(&on_prefix_of_full, &on_short);
        largest = largest.max(e);
        assert!(e < 1e-6, "prefix of {k} frames: {e:.3e}");
        outputs.push(on_short);
    }
    // Visibility matters: different prefixes give different waypoints.
    for w in outputs.windows(2) {
        assert!(rel_l2(&w[0], &w[1]) > 1e-4, "the expert ignores the cache");
    }
    println!("expert on cache prefix vs on a backbone that saw only the prefix: largest relative difference {largest:.2e}");
}

#[test]
fn open_loop_staleness_shows_the_expert_an_older_prefix() {
    let model = tiny_model(14);
    let instr = random_tokens(6, model.config.backbone.vocab_size, 8);
    let frames = random_frames(&model, 24, 9);
    let ego = EgoState {
        prev_waypoints: Some(vec![[1.0, 0.0]; 5]),
        ..EgoState::default()
    };
    for lag in [0usize, 1, 3] {
        let cfg = AgentConfig {
            k: 1,
            visible_lag_frames: lag,
            ..AgentConfig::default()
        };
        let mut agent = Agent::new(model.clone(), cfg).unwrap();
        agent.set_instruction(&instr).unwrap();
        for (t, f) in frames.iter().enumerate() {
            let out = agent.tick(f, &ego).unwrap();
            let in_cache = t + 1;
            assert_eq!(
                out.visible_frames,
                in_cache.saturating_sub(lag),
                "tick {t}, lag {lag}"
            );
            let expected_staleness = if in_cache > lag { lag as u64 } else { t as u64 };
            assert_eq!(
                out.staleness_ticks, expected_staleness,
                "tick {t}, lag {lag}"
            );
        }
    }
}
