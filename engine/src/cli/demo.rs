//! `fastslow demo`: the embedded default. A small random model (the `tiny`
//! preset, built in memory), or a checkpoint given with `--model`, drives a
//! scripted episode with an instruction change and a runtime notice; one
//! line per tick, then the time from process start to the first tick and a
//! latency summary.

use super::startup::{self, Startup};
use crate::agent::{Agent, AgentConfig, EgoState};
use crate::backend::Backend;
use crate::checkpoint::Checkpoint;
use crate::error::Result;
use crate::model::Model;
use crate::synth::{self, Preset, Rng};
use fastslow_loader::DType;
use std::path::Path;
use std::sync::Arc;

/// Tick at which the instruction changes, and at which a notice arrives.
pub const INSTRUCTION_CHANGE_TICK: usize = 80;
pub const NOTICE_TICK: usize = 130;

pub fn run<B: Backend>(
    backend: B,
    model_dir: Option<&Path>,
    cfg: &AgentConfig,
    ticks: usize,
    seed: u64,
    quiet: bool,
) -> Result<()> {
    let mut started = Startup::begin("start + backend open");
    let (model, what) = match model_dir {
        Some(dir) => {
            let ck = Checkpoint::open(dir)?;
            started.phase("memory map + validation");
            let model = super::load_model(backend, &ck)?;
            model.backend.synchronize()?;
            started.phase("upload");
            let bytes: usize = ck.sizes().iter().map(|(_, _, b)| b).sum();
            started.annotate_last(|secs| startup::rate(bytes, secs));
            (model, format!("checkpoint {}", dir.display()))
        }
        None => {
            let model_cfg = Preset::Tiny.config();
            let weights = synth::in_memory(&model_cfg, seed, DType::F32);
            started.phase("random weights built in memory");
            let model = Model::load(backend, &weights, &model_cfg)?;
            model.backend.synchronize()?;
            started.phase("upload");
            (model, "tiny preset".to_string())
        }
    };
    let model = Arc::new(model);
    let model_cfg = model.config.clone();
    let mut agent = Agent::new(model.clone(), cfg.clone())?;
    let hidden = model_cfg.backbone.hidden_size;
    let n_visual = model_cfg.expert.n_visual;
    let mut rng = Rng::new(seed ^ 0xde30);
    let vocab = model_cfg.backbone.vocab_size as u64;
    let mut tokens = |n: usize| -> Vec<u32> {
        // BOS, then random ids.
        std::iter::once(1)
            .chain((1..n).map(|_| 2 + (rng.next_u64() % (vocab - 2)) as u32))
            .collect()
    };
    let first = tokens(12);
    let second = tokens(9);
    let notice = tokens(6);
    let mut frame_rng = Rng::new(seed ^ 0xf4a3e);
    // A slowly drifting scene: each frame is the last plus a little noise.
    let mut frame = frame_rng.vec(n_visual * hidden, 1.0);

    println!(
        "fastslow demo on {}: {what} (hidden {hidden}, {} layers; expert d_model {}), mode {}, k {}, {ticks} ticks, {} execution",
        model.backend.name(),
        model_cfg.backbone.num_hidden_layers,
        model_cfg.expert.d_model,
        cfg.mode,
        cfg.k,
        cfg.execution
    );
    println!("instruction change at tick {INSTRUCTION_CHANGE_TICK}, notice at tick {NOTICE_TICK}");
    if !quiet {
        println!(
            "{:>5} {:>9} {:>6} {:>5} {:>22} {:>6}  first waypoint (x, y)  latency  cache",
            "tick", "mode", "frames", "stale", "slow system", "fresh"
        );
    }
    agent.set_instruction(&first)?;
    started.phase("agent setup");
    let mut outs = Vec::with_capacity(ticks);
    for t in 0..ticks {
        if t == INSTRUCTION_CHANGE_TICK {
            agent.set_instruction(&second)?;
        }
        if t == NOTICE_TICK {
            agent.notice(&notice)?;
        }
        for v in frame.iter_mut() {
            *v = 0.95 * *v + 0.31 * frame_rng.symmetric();
        }
        let ego = EgoState {
            prev_waypoints: None,
            control: [0.0, 0.5, 0.0],
            speed: 4.0 + (t as f32 * 0.05).sin(),
            target: [20.0, 0.5 * (t as f32 * 0.01).cos()],
        };
        let out = agent.tick(&frame, &ego)?;
        agent.prepare()?;
        if t == 0 {
            started.phase("first tick");
        }
        if !quiet {
            println!(
                "{:>5} {:>9} {:>6} {:>5} {:>22} {:>6}  ({:+.4}, {:+.4})  {:>6.2} ms  v{}{}{}",
                t,
                cfg.mode.to_string(),
                out.visible_frames,
                out.staleness_ticks,
                out.slow.to_string(),
                if out.fresh { "yes" } else { "replay" },
                out.waypoints[0][0],
                out.waypoints[0][1],
                out.latency_ms,
                out.snapshot_version,
                if out.deadline_missed {
                    "  deadline missed"
                } else {
                    ""
                },
                out.degraded
                    .as_deref()
                    .map_or(String::new(), |d| format!("  degraded: {d}"))
            );
        }
        outs.push(out);
    }
    if ticks > 0 {
        println!("{}", started.line());
    }
    crate::cli::summary::print(&outs);
    Ok(())
}
