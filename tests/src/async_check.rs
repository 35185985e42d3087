//! Checks of the asynchronous runtime shared by the CPU tests and the
//! device backends: an independent synchronous cache that follows the
//! states the ticks report ([`Reference`]), and [`async_against_cpu`], an
//! `Async` agent on a device backend whose every tick is compared with the
//! CPU expert recomputed on exactly the state that tick reports.

use crate::{random_frames, random_tokens, rel_l2};
use fastslow::backend::Backend;
use fastslow::cache::{plan, Published};
use fastslow::cpu::CpuKv;
use fastslow::model::{ExpertWorkspace, Piece, Workspace};
use fastslow::synth::{self, Preset, Rng};
use fastslow::{Agent, AgentConfig, CpuBackend, EgoState, Execution, Model, TickOutput};
use std::sync::Arc;

/// The bit patterns of waypoints (bit-for-bit comparisons).
pub fn bits(w: &[[f32; 2]]) -> Vec<u32> {
    w.iter().flatten().map(|v| v.to_bits()).collect()
}

/// The expert's state vector, as the agent builds it from `ego`.
pub fn state_of(ego: &EgoState) -> Vec<f32> {
    let mut s: Vec<f32> = ego
        .prev_waypoints
        .as_ref()
        .expect("the tests pass explicit previous waypoints")
        .iter()
        .flatten()
        .copied()
        .collect();
    s.extend(ego.control);
    s.push(ego.speed);
    s.extend(ego.target);
    s
}

/// A random teacher-forced ego state.
pub fn random_ego(rng: &mut Rng) -> EgoState {
    EgoState {
        prev_waypoints: Some((0..5).map(|_| [rng.symmetric(), rng.symmetric()]).collect()),
        control: [0.1 * rng.symmetric(), 0.5, 0.0],
        speed: 4.0 + rng.symmetric(),
        target: [20.0, rng.symmetric()],
    }
}

/// An independent, synchronous cache that follows the states the ticks
/// report: extended by appends where the new state extends the one it
/// holds, rebuilt from scratch otherwise.
pub struct Reference {
    model: Arc<Model<CpuBackend>>,
    kv: CpuKv,
    /// The state it holds (`None`: nothing yet).
    holds: Option<Published>,
    append_ws: Workspace<CpuBackend>,
    ews: ExpertWorkspace<CpuBackend>,
    /// Prefills and appends it ran.
    pub rebuilds: usize,
    pub appends: usize,
}

impl Reference {
    pub fn new(model: &Arc<Model<CpuBackend>>, capacity: usize) -> Reference {
        let b = &model.backend;
        Reference {
            model: model.clone(),
            kv: b.alloc_kv(model.kv_shape(capacity)).unwrap(),
            holds: None,
            append_ws: Workspace::new(b, &model.backbone.stack, model.config.expert.n_visual)
                .unwrap(),
            ews: model.expert.workspace(b).unwrap(),
            rebuilds: 0,
            appends: 0,
        }
    }

    /// Makes the reference cache hold exactly `p`'s content (checking that
    /// `p`'s layout is the one its content plans to).
    pub fn follow(&mut self, p: &Published) {
        let nv = self.model.config.expert.n_visual;
        let Some(instruction) = &p.instruction else {
            assert!(p.frames.is_empty() && p.layout.is_empty(), "an empty state");
            return;
        };
        let refs = p.frame_refs();
        let (pieces, layout) = plan(instruction, &refs, p.notice_ref(), nv);
        assert_eq!(layout, p.layout, "version {}: layout vs content", p.version);
        let extends = self.holds.as_ref().filter(|h| {
            let k = h.frames.len();
            h.instruction == p.instruction
                && h.notice == p.notice
                && h.layout.notice == p.layout.notice
                && k <= p.frames.len()
                && h.frames[..] == p.frames[..k]
                && h.layout.frame_ends[..] == p.layout.frame_ends[..k]
        });
        let b = &self.model.backend;
        match extends {
            Some(h) => {
                let k = h.frames.len();
                let mut start = h.layout.len();
                for f in &p.frames[k..] {
                    self.model
                        .backbone
                        .forward(
                            b,
                            &[Piece::Embeds(&f.tokens)],
                            &mut self.kv,
                            start,
                            &mut self.append_ws,
                        )
                        .unwrap();
                    start += nv;
                    self.appends += 1;
                }
            }
            None => {
                let mut ws = Workspace::new(b, &self.model.backbone.stack, layout.len()).unwrap();
                self.model
                    .backbone
                    .forward(b, &pieces, &mut self.kv, 0, &mut ws)
                    .unwrap();
                self.rebuilds += 1;
            }
        }
        self.holds = Some(p.clone());
    }

    /// The expert, synchronously, against the state `out` reports (with
    /// `lag` frames hidden, the open-loop protocol).
    pub fn expert_values(
        &mut self,
        out: &TickOutput,
        ego: &EgoState,
        frame: &[f32],
        lag: usize,
    ) -> Vec<[f32; 2]> {
        let p = &out.context;
        self.follow(p);
        let frames = p.frames.len().saturating_sub(lag);
        assert_eq!(out.visible_frames, frames, "tick {}", out.tick);
        let n_visible = p.layout.prefix_len(frames);
        self.model
            .expert
            .forward(
                &self.model.backend,
                &state_of(ego),
                frame,
                &self.kv,
                n_visible,
                &mut self.ews,
            )
            .unwrap()
    }

    /// [`Self::expert_values`] as bit patterns.
    pub fn expert(
        &mut self,
        out: &TickOutput,
        ego: &EgoState,
        frame: &[f32],
        lag: usize,
    ) -> Vec<u32> {
        bits(&self.expert_values(out, ego, frame, lag))
    }
}

/// An `Async` agent on `device` (the tiny preset, fp16 weights on both
/// sides) for `ticks` ticks with appends, window-cap rebuilds, notices,
/// instruction changes and a reset racing the ticks: every tick's waypoints
/// against the CPU expert recomputed on exactly the state the tick reports
/// (a torn read, a state mixing two buffers, or one published before the
/// device finished writing it would be far off: unwritten cache is NaN).
pub fn async_against_cpu<B: Backend>(device: B, ticks: usize) {
    let cfg = Preset::Tiny.config();
    let w = synth::in_memory(&cfg, 5, fastslow_loader::DType::F16);
    let cpu = Arc::new(Model::load(CpuBackend, &w, &cfg).unwrap());
    let gpu = Arc::new(Model::load(device, &w, &cfg).unwrap());
    let name = gpu.backend.name();
    let vocab = cfg.backbone.vocab_size;
    let agent_cfg = AgentConfig {
        execution: Execution::Async,
        window_cap: 8,
        keep_on_cap: 4,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let mut agent = Agent::new(gpu.clone(), agent_cfg.clone()).unwrap();
    let mut reference = Reference::new(&cpu, agent_cfg.capacity(cfg.expert.n_visual));
    let frames = random_frames(&cpu, 64, 7);
    let mut rng = Rng::new(8);
    agent.set_instruction(&random_tokens(11, vocab, 1)).unwrap();
    let (mut got, mut want) = (Vec::new(), Vec::new());
    let (mut worst_rel, mut worst_mm, mut busy) = (0f64, 0f32, 0usize);
    let mut versions = std::collections::BTreeSet::new();
    let mut latency = Vec::new();
    // FASTSLOW_STRESS_PROGRESS=1: a line at ticks 1, 2, 4, ... and every tenth
    // of the run, so that a run cut short (under a sanitizer) shows how far it got.
    let progress = std::env::var_os("FASTSLOW_STRESS_PROGRESS").is_some();
    let started = std::time::Instant::now();
    for i in 0..ticks {
        if progress && (i.is_power_of_two() || i % (ticks / 10).max(1) == 0) {
            eprintln!(
                "{name}: async tick {i} of {ticks} at {:.1} s",
                started.elapsed().as_secs_f64()
            );
        }
        if i == ticks / 2 {
            agent.reset();
            agent.set_instruction(&random_tokens(6, vocab, 2)).unwrap();
        } else if i % 97 == 50 {
            agent
                .set_instruction(&random_tokens(3 + i % 9, vocab, i as u64))
                .unwrap();
        } else if i % 23 == 11 {
            agent.notice(&random_tokens(4, vocab, i as u64)).unwrap();
        }
        let frame = &frames[rng.next_u64() as usize % frames.len()];
        let ego = random_ego(&mut rng);
        let out = agent.tick(frame, &ego).unwrap();
        // Between ticks, as an agent's loop does (wgpu's recording ahead).
        agent.prepare().unwrap();
        assert!(
            out.degraded.is_none(),
            "{name} tick {i}: {:?}",
            out.degraded
        );
        let g: Vec<f32> = out.waypoints.iter().flatten().copied().collect();
        let c: Vec<f32> = reference
            .expert_values(&out, &ego, frame, 0)
            .into_iter()
            .flatten()
            .collect();
        let rel = rel_l2(&g, &c);
        let mm = g
            .iter()
            .zip(&c)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max)
            * 1000.0;
        assert!(
            rel < 0.05,
            "{name} tick {i}: waypoints relative L2 {rel:.2e} ({mm:.1} mm) from the CPU on version {} ({} frames)",
            out.snapshot_version,
            out.visible_frames
        );
        worst_rel = worst_rel.max(rel);
        worst_mm = worst_mm.max(mm);
        busy += usize::from(out.slow_busy);
        versions.insert(out.snapshot_version);
        latency.push(out.latency_ms);
        got.extend(g);
        want.extend(c);
    }
    agent.wait_slow_idle();
    latency.sort_by(f64::total_cmp);
    let e = rel_l2(&got, &want);
    println!(
        "{ticks} async ticks on {name}: {} cache versions, {busy} ticks with slow work in flight, {} superseded jobs; waypoints vs the CPU on the same snapshots: relative L2 {e:.2e} overall, worst tick {worst_rel:.2e} ({worst_mm:.2} mm); tick latency median {:.3} ms, p99 {:.3} ms",
        versions.len(),
        agent.superseded_jobs(),
        latency[latency.len() / 2],
        latency[(latency.len() - 1) * 99 / 100]
    );
    assert!(e < crate::end_to_end::END_TO_END_TOL, "{e:.3e}");
}
