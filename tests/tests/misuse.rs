//! API misuse of the agent: each is a typed error with an exact message, in
//! both executions, never a panic, and leaves the agent as it was (the next
//! good tick is the one that would have come). `schedule.rs`'s
//! `api_misuse_is_a_typed_error_and_changes_nothing` runs the same calls in
//! one sequence; here each has its own test and its exact text.

use fastslow::checkpoint::ModelConfig;
use fastslow::synth::Preset;
use fastslow::{Agent, AgentConfig, EgoState, EngineError, Execution, Invalidation, SlowWork};
use fastslow_tests::{random_frames, tiny_model, tiny_model_with};

fn agents() -> Vec<(Agent<fastslow::CpuBackend>, Vec<f32>)> {
    [Execution::Sync, Execution::Async]
        .into_iter()
        .map(|execution| {
            let model = tiny_model(31);
            let frame = random_frames(&model, 1, 2).remove(0);
            let cfg = AgentConfig {
                execution,
                ..AgentConfig::default()
            };
            (Agent::new(model, cfg).unwrap(), frame)
        })
        .collect()
}

/// The `Input` error's message; any other outcome fails.
fn input_error<T: std::fmt::Debug>(r: fastslow::Result<T>) -> String {
    match r {
        Err(EngineError::Input(m)) => m,
        other => panic!("expected EngineError::Input, got {other:?}"),
    }
}

/// The first good tick after the misuse is tick 0 and rebuilds for the instruction.
fn first_tick_is_untouched(agent: &mut Agent<fastslow::CpuBackend>, frame: &[f32]) {
    let out = agent.tick(frame, &EgoState::default()).unwrap();
    assert_eq!(
        (out.tick, out.slow),
        (0, SlowWork::Rebuild(Invalidation::Instruction))
    );
    agent.wait_slow_idle();
    let out = agent.tick(frame, &EgoState::default()).unwrap();
    assert_eq!(out.tick, 1);
}

#[test]
fn tick_before_set_instruction() {
    for (mut agent, frame) in agents() {
        let e = agent.tick(&frame, &EgoState::default()).unwrap_err();
        assert!(e.is_user_error());
        assert_eq!(e.to_string(), "invalid input: tick before set_instruction");
        assert_eq!(
            input_error(agent.tick(&frame, &EgoState::default())),
            "tick before set_instruction"
        );
        assert_eq!(
            input_error(agent.notice(&[1, 2])),
            "notice before set_instruction"
        );
        // After a reset, the instruction is needed again.
        agent.set_instruction(&[1, 5]).unwrap();
        agent.tick(&frame, &EgoState::default()).unwrap();
        agent.reset();
        assert_eq!(
            input_error(agent.tick(&frame, &EgoState::default())),
            "tick before set_instruction"
        );
        agent.set_instruction(&[1, 5]).unwrap();
        first_tick_is_untouched(&mut agent, &frame);
    }
}

#[test]
fn a_frame_of_the_wrong_width() {
    for (mut agent, frame) in agents() {
        agent.set_instruction(&[1, 5, 9]).unwrap();
        for len in [0, 1, 511, 513, 4 * 512] {
            let bad: Vec<f32> = frame.iter().cycle().take(len).copied().collect();
            assert_eq!(
                input_error(agent.tick(&bad, &EgoState::default())),
                format!("frame has {len} values, expected 512 (4 visual tokens x 128)")
            );
        }
        let mut nan = frame.clone();
        nan[300] = f32::NAN;
        assert_eq!(
            input_error(agent.tick(&nan, &EgoState::default())),
            "frame value 300 is NaN"
        );
        let wrong_waypoints = EgoState {
            prev_waypoints: Some(vec![[0.0; 2]; 6]),
            ..EgoState::default()
        };
        assert_eq!(
            input_error(agent.tick(&frame, &wrong_waypoints)),
            "prev_waypoints has 6 waypoints, expected 5"
        );
        first_tick_is_untouched(&mut agent, &frame);
    }
}

#[test]
fn a_notice_longer_than_the_reserved_capacity() {
    for (mut agent, frame) in agents() {
        agent.set_instruction(&[1, 5, 9]).unwrap();
        let max = agent.config().max_notice_tokens;
        assert_eq!(max, 32);
        assert_eq!(
            input_error(agent.notice(&vec![3; max + 1])),
            "notice has 33 tokens, more than the 32 reserved in the cache"
        );
        assert_eq!(input_error(agent.notice(&[])), "notice is empty");
        assert_eq!(
            input_error(agent.notice(&[3, 512])),
            "notice: token id 512 is outside the vocabulary of 512"
        );
        // The instruction has its own reserve.
        assert_eq!(
            input_error(agent.set_instruction(&[1; 65])),
            "instruction has 65 tokens, more than the 64 reserved in the cache"
        );
        // None of them was taken: the instruction stands, no notice is pending.
        first_tick_is_untouched(&mut agent, &frame);
        // A notice of exactly the reserve is accepted and rebuilds.
        agent.notice(&vec![3; max]).unwrap();
        agent.wait_slow_idle();
        let out = agent.tick(&frame, &EgoState::default()).unwrap();
        assert_eq!(out.slow, SlowWork::Rebuild(Invalidation::Notice));
    }
}

#[test]
fn absurd_agent_configs_are_errors_not_overflows() {
    let model = tiny_model(31);
    for (cfg, want) in [
        (
            AgentConfig {
                window_cap: usize::MAX,
                keep_on_cap: 1,
                ..AgentConfig::default()
            },
            format!(
                "the cache needs {} positions (64 instruction + 32 notice + {} frames x 4) but the backbone has max_position_embeddings 1024",
                usize::MAX,
                usize::MAX
            ),
        ),
        (
            AgentConfig {
                max_notice_tokens: usize::MAX,
                ..AgentConfig::default()
            },
            format!(
                "the cache needs {} positions (64 instruction + {} notice + 40 frames x 4) but the backbone has max_position_embeddings 1024",
                usize::MAX,
                usize::MAX
            ),
        ),
        (
            AgentConfig {
                k: 0,
                ..AgentConfig::default()
            },
            "k and the replay period must be at least 1".to_string(),
        ),
    ] {
        let r = Agent::new(model.clone(), cfg);
        assert_eq!(input_error(r.map(|_| ())), want);
    }
}

/// The tiny model with a position limit that lets the window cap ask for
/// more cache than the machine has.
fn unbounded_positions() -> ModelConfig {
    let mut c = Preset::Tiny.config();
    c.backbone.max_position_embeddings = 1 << 50;
    c
}

#[test]
fn a_cache_that_does_not_fit_the_device_is_refused_with_the_numbers() {
    let model = tiny_model_with(unbounded_positions(), 31);
    // 2 buffers x 4 layers x 2 kv heads x 32 x (keys, values) x 4 bytes = 4 KiB
    // a position: 2^32 frames of 4 positions ask for 64 TiB.
    let cfg = AgentConfig {
        window_cap: 1 << 32,
        ..AgentConfig::default()
    };
    let positions = 64 + 32 + (1u64 << 34);
    let needed = positions * 4096;
    let free_before = fastslow::memory::host_available().expect("Linux says");
    let err = Agent::new(model.clone(), cfg).map(|_| ()).unwrap_err();
    let EngineError::OutOfMemory {
        needed: n,
        free,
        ref what,
        ref device,
    } = err
    else {
        panic!("expected OutOfMemory, got {err:?}");
    };
    assert_eq!(n, needed);
    assert!(free < needed && free > 0, "{free}");
    // The same machine, within what other processes took meanwhile.
    assert!(
        free.abs_diff(free_before) < 1 << 30,
        "{free} vs {free_before}"
    );
    assert_eq!(
        what,
        &format!("the KV cache (2 buffers x 4 layers x 2 kv heads x {positions} positions x 32 head dim x keys and values x 4 bytes)")
    );
    assert!(device.starts_with("cpu"), "{device}");
    assert!(err.is_user_error());
    let shown = err.to_string();
    assert_eq!(
        shown,
        format!(
            "{what} needs {needed} bytes (64.0 TiB) but {device} has {free} bytes ({}) free",
            fastslow::memory::human(free)
        )
    );
    // A cap that fits is accepted on the same model.
    let cfg = AgentConfig {
        window_cap: 100,
        ..AgentConfig::default()
    };
    assert_eq!(Agent::new(model, cfg).unwrap().cache().capacity(), 496);
}
