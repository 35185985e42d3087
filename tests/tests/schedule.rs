//! The agent's schedule: appends exactly every K ticks, rebuilds exactly on
//! the four invalidation events, staleness never above K-1 in `fastslow`,
//! legacy recomputing every second tick and replaying in between, frameskip
//! running the expert every second tick on the fastslow cache schedule.

use fastslow::agent::{Invalidation as Inv, SlowWork};
use fastslow::{Agent, AgentConfig, EgoState, EngineError, Mode, TickOutput};
use fastslow_tests::{random_frames, random_tokens, tiny_model};

const INSTRUCTION_AT: usize = 97;
const NOTICE_AT: usize = 171;

/// Drives `ticks` ticks with an instruction change and a notice.
fn drive(cfg: AgentConfig, ticks: usize) -> Vec<TickOutput> {
    let model = tiny_model(21);
    let vocab = model.config.backbone.vocab_size;
    let frames = random_frames(&model, ticks, 22);
    let mut agent = Agent::new(model, cfg).unwrap();
    agent.set_instruction(&random_tokens(7, vocab, 1)).unwrap();
    let ego = EgoState::default();
    (0..ticks)
        .map(|t| {
            if t == INSTRUCTION_AT {
                agent.set_instruction(&random_tokens(5, vocab, 2)).unwrap();
            }
            if t == NOTICE_AT {
                agent.notice(&random_tokens(4, vocab, 3)).unwrap();
            }
            agent.tick(&frames[t], &ego).unwrap()
        })
        .collect()
}

/// What the schedule must be, written from DESIGN.md section 3 independently
/// of the agent: `(slow work, frames in the cache)` per tick.
fn expected_fastslow(cfg: &AgentConfig, ticks: usize) -> Vec<(SlowWork, usize)> {
    let (mut origin, mut frames) = (0usize, 0usize);
    (0..ticks)
        .map(|t| {
            let event = match t {
                0 | INSTRUCTION_AT => Some(Inv::Instruction),
                NOTICE_AT => Some(Inv::Notice),
                _ => None,
            };
            let work = if let Some(e) = event {
                frames = if e == Inv::Instruction { 1 } else { frames + 1 };
                origin = t;
                SlowWork::Rebuild(e)
            } else if (t - origin) % cfg.k == 0 {
                if frames >= cfg.window_cap {
                    frames = cfg.keep_on_cap;
                    origin = t;
                    SlowWork::Rebuild(Inv::WindowCap)
                } else {
                    frames += 1;
                    SlowWork::Append
                }
            } else {
                SlowWork::None
            };
            (work, frames)
        })
        .collect()
}

#[test]
fn fastslow_appends_every_k_and_rebuilds_on_each_event() {
    for k in [1usize, 3, 4] {
        let cfg = AgentConfig {
            k,
            window_cap: 10,
            keep_on_cap: 4,
            end_threshold: 1.0,
            ..AgentConfig::default()
        };
        let outs = drive(cfg.clone(), 240);
        let want = expected_fastslow(&cfg, 240);
        let mut seen = std::collections::BTreeSet::new();
        for (t, (out, (work, frames))) in outs.iter().zip(&want).enumerate() {
            assert_eq!(out.slow, *work, "k {k}, tick {t}");
            assert_eq!(out.visible_frames, *frames, "k {k}, tick {t}");
            assert!(out.fresh, "fastslow computes every tick");
            assert!(
                out.staleness_ticks < k as u64,
                "k {k}, tick {t}: staleness {}",
                out.staleness_ticks
            );
            assert_eq!(
                out.end_prob.is_some(),
                *work != SlowWork::None,
                "heads run after every append and rebuild"
            );
            assert!(out.times.expert_ms.is_some());
            if let SlowWork::Rebuild(r) = work {
                seen.insert(format!("{r}"));
            }
        }
        assert_eq!(
            seen.len(),
            3,
            "instruction, notice and window-cap rebuilds all happen: {seen:?}"
        );
        assert_eq!(
            outs.iter().map(|o| o.staleness_ticks).max().unwrap(),
            k as u64 - 1
        );
    }
}

#[test]
fn episode_end_resets_the_history_at_the_next_tick() {
    // A threshold below every probability: each backbone run signals an end.
    let cfg = AgentConfig {
        k: 4,
        end_threshold: 1e-6,
        ..AgentConfig::default()
    };
    let outs = drive(cfg, 12);
    assert_eq!(outs[0].slow, SlowWork::Rebuild(Inv::Instruction));
    for o in &outs[1..] {
        assert_eq!(
            o.slow,
            SlowWork::Rebuild(Inv::EpisodeEnd),
            "tick {}",
            o.tick
        );
        assert_eq!(o.visible_frames, 1);
        assert_eq!(o.staleness_ticks, 0);
    }
    // And a threshold of 1 never resets.
    let outs = drive(
        AgentConfig {
            end_threshold: 1.0,
            ..AgentConfig::default()
        },
        40,
    );
    assert!(outs
        .iter()
        .all(|o| o.slow != SlowWork::Rebuild(Inv::EpisodeEnd)));
}

#[test]
fn legacy_recomputes_every_second_tick_and_replays_in_between() {
    let cfg = AgentConfig {
        mode: Mode::Legacy,
        k: 4,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let outs = drive(cfg, 120);
    let (mut history, mut origin) = (0usize, 0usize);
    for (t, o) in outs.iter().enumerate() {
        if t == 0 || t == INSTRUCTION_AT {
            // The history resets and the K grid restarts at the change.
            (history, origin) = (0, t);
        }
        let grid = (t - origin) % 4 == 0;
        if grid {
            history += 1;
        }
        if t % 2 == 0 {
            assert!(
                matches!(o.slow, SlowWork::Recompute(_)),
                "tick {t}: {}",
                o.slow
            );
            assert!(o.fresh);
            assert_eq!(o.staleness_ticks, 0);
            assert!(o.times.recompute_ms.is_some() && o.times.expert_ms.is_none());
            // The history on the K grid, plus the current frame when off-grid.
            assert_eq!(o.visible_frames, history + usize::from(!grid), "tick {t}");
            assert_eq!(
                o.waypoints.to_vec(),
                o.backbone_waypoints.unwrap().to_vec(),
                "legacy drives on waypoints_predictor"
            );
        } else {
            assert_eq!(o.slow, SlowWork::None, "tick {t}");
            assert!(!o.fresh);
            assert_eq!(o.staleness_ticks, 1);
            assert_eq!(
                o.waypoints,
                outs[t - 1].waypoints,
                "odd ticks replay the previous command"
            );
        }
    }
}

#[test]
fn frameskip_runs_the_expert_every_second_tick_on_the_fastslow_cache() {
    let base = AgentConfig {
        k: 4,
        window_cap: 10,
        keep_on_cap: 4,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let fast = drive(base.clone(), 200);
    let skip = drive(
        AgentConfig {
            mode: Mode::FrameSkip,
            ..base
        },
        200,
    );
    for (t, (f, s)) in fast.iter().zip(&skip).enumerate() {
        assert_eq!(f.slow, s.slow, "same cache schedule at tick {t}");
        if t % 2 == 0 {
            assert!(s.fresh && s.times.expert_ms.is_some());
        } else {
            assert!(!s.fresh && s.times.expert_ms.is_none());
            assert_eq!(s.waypoints, skip[t - 1].waypoints);
            assert_eq!(s.staleness_ticks, skip[t - 1].staleness_ticks + 1);
        }
    }
}

#[test]
fn api_misuse_is_a_typed_error_and_changes_nothing() {
    let model = tiny_model(23);
    let c = model.config.clone();
    let frame = &random_frames(&model, 1, 1)[0];
    let mut agent = Agent::new(model, AgentConfig::default()).unwrap();
    let ego = EgoState::default();
    let msg = |e: EngineError| {
        assert!(e.is_user_error(), "{e}");
        e.to_string()
    };
    assert!(msg(agent.tick(frame, &ego).unwrap_err()).contains("tick before set_instruction"));
    assert!(msg(agent.notice(&[1, 2]).unwrap_err()).contains("notice before set_instruction"));
    assert!(msg(agent.set_instruction(&[]).unwrap_err()).contains("empty"));
    assert!(msg(agent.set_instruction(&[3; 65]).unwrap_err()).contains("more than the 64 reserved"));
    assert!(msg(agent
        .set_instruction(&[1, c.backbone.vocab_size as u32])
        .unwrap_err())
    .contains("outside the vocabulary"));
    agent.set_instruction(&[1, 5, 9]).unwrap();
    assert!(msg(agent.notice(&[3; 33]).unwrap_err()).contains("more than the 32 reserved"));
    assert!(msg(agent.tick(&frame[1..], &ego).unwrap_err()).contains("expected 512"));
    let mut bad = frame.clone();
    bad[7] = f32::NAN;
    assert!(msg(agent.tick(&bad, &ego).unwrap_err()).contains("frame value 7 is NaN"));
    let bad_ego = EgoState {
        speed: f32::INFINITY,
        ..EgoState::default()
    };
    assert!(msg(agent.tick(frame, &bad_ego).unwrap_err()).contains("NaN or infinity"));
    let short = EgoState {
        prev_waypoints: Some(vec![[0.0; 2]; 4]),
        ..EgoState::default()
    };
    assert!(msg(agent.tick(frame, &short).unwrap_err()).contains("expected 5"));
    // None of that moved the schedule: the first good tick is tick 0 and rebuilds.
    let out = agent.tick(frame, &ego).unwrap();
    assert_eq!(
        (out.tick, out.slow),
        (0, SlowWork::Rebuild(Inv::Instruction))
    );
    // Bad configs are refused.
    let model = tiny_model(23);
    for cfg in [
        AgentConfig {
            k: 0,
            ..AgentConfig::default()
        },
        AgentConfig {
            keep_on_cap: 41,
            ..AgentConfig::default()
        },
        AgentConfig {
            end_threshold: 0.0,
            ..AgentConfig::default()
        },
        AgentConfig {
            window_cap: 400,
            ..AgentConfig::default()
        },
    ] {
        assert!(Agent::new(model.clone(), cfg).is_err());
    }
}

#[test]
fn appends_publish_after_writing_and_rebuilds_swap_buffers() {
    use fastslow::backend::Backend;
    let model = tiny_model(24);
    let frames = random_frames(&model, 10, 5);
    let mut agent = Agent::new(
        model.clone(),
        AgentConfig {
            k: 1,
            end_threshold: 1.0,
            ..AgentConfig::default()
        },
    )
    .unwrap();
    agent.set_instruction(&[1, 4, 8, 15]).unwrap();
    let ego = EgoState::default();
    agent.tick(&frames[0], &ego).unwrap();
    let s0 = agent.cache().snapshot();
    let before = model
        .backend
        .read_kv(agent.cache().buffer(s0.buffer), 0, s0.len)
        .unwrap();
    let out = agent.tick(&frames[1], &ego).unwrap();
    assert_eq!(out.slow, SlowWork::Append);
    let s1 = agent.cache().snapshot();
    assert_eq!(
        (s1.buffer, s1.len, s1.frames),
        (s0.buffer, s0.len + 4, s0.frames + 1)
    );
    assert!(s1.version > s0.version);
    // What a reader of the old snapshot sees did not change.
    assert_eq!(
        model
            .backend
            .read_kv(agent.cache().buffer(s0.buffer), 0, s0.len)
            .unwrap(),
        before
    );

    agent.notice(&[2, 3]).unwrap();
    let old = model
        .backend
        .read_kv(agent.cache().buffer(s1.buffer), 0, s1.len)
        .unwrap();
    let out = agent.tick(&frames[2], &ego).unwrap();
    assert_eq!(out.slow, SlowWork::Rebuild(Inv::Notice));
    let s2 = agent.cache().snapshot();
    assert_eq!(
        s2.buffer,
        1 - s1.buffer,
        "a rebuild writes the other buffer and swaps"
    );
    assert_eq!(s2.len, s1.len + 2 + 4);
    assert_eq!(
        model
            .backend
            .read_kv(agent.cache().buffer(s1.buffer), 0, s1.len)
            .unwrap(),
        old,
        "the old buffer is intact"
    );
}
