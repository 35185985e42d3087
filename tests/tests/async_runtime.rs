//! The asynchronous runtime (`Execution::Async`): the slow system on its own
//! thread and backend handle, the expert on the last published cache state.
//!
//! - The stress test: 100,000 ticks with appends, rebuilds (window cap,
//!   instruction changes, notices, episode ends) and resets racing the ticks;
//!   every tick's waypoints equal, bit for bit, the expert recomputed
//!   synchronously against an independently built cache of exactly the state
//!   the tick reports (a torn read, a state mixing two buffers, or a state
//!   published before its writer finished would differ).
//! - Faults (out of memory, NaN and infinite hidden states, a failed launch)
//!   in appends, rebuilds and legacy recomputes, in both executions: ticks
//!   keep running on the last good state, `degraded` names the failure, the
//!   next schedule retries and clears it.
//! - Bad tick input is refused with a clear error and changes nothing.
//! - A rebuild waits for a lease on its target buffer; a tick never waits.

use fastslow::agent::{Completion, JobOutcome};
use fastslow::backend::Backend;
use fastslow::cache::{plan, KvCache, Published};
use fastslow::checkpoint::ModelConfig;
use fastslow::slow::{Fault, FaultHook, FaultSite};
use fastslow::synth::{Preset, Rng};
use fastslow::{Agent, AgentConfig, EgoState, Execution, Invalidation, Mode, SlowWork, TickOutput};
use fastslow_loader::{BackboneConfig, ExpertConfig};
use fastslow_tests::async_check::{bits, random_ego, Reference};
use fastslow_tests::{random_frames, random_tokens, tiny_model, tiny_model_with};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// A smaller geometry than the tiny preset (hidden 64, 2 layers, one kv
/// head; expert d_model 32), so that 100,000 ticks plus their synchronous
/// recomputation run in a minute or two on two cores. The runtime's code
/// paths do not depend on the sizes.
fn micro_config() -> ModelConfig {
    ModelConfig {
        backbone: BackboneConfig {
            hidden_size: 64,
            intermediate_size: 128,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 32,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            rope_linear_factor: 1.0,
            vocab_size: 128,
            max_position_embeddings: 512,
        },
        expert: ExpertConfig {
            layers: 2,
            d_model: 32,
            d_ff: 64,
            heads: 2,
            kv_heads: 1,
            head_dim: 32,
            n_waypoints: 5,
            n_visual: 4,
            state_dim: 16,
            rms_norm_eps: 1e-6,
        },
    }
}

#[test]
fn async_stress_every_tick_equals_a_synchronous_recompute_of_its_snapshot() {
    let ticks: usize = std::env::var("FASTSLOW_STRESS_TICKS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let model = tiny_model_with(micro_config(), 31);
    let vocab = model.config.backbone.vocab_size;
    let frames = random_frames(&model, 257, 32);
    let cfg = AgentConfig {
        execution: Execution::Async,
        k: 4,
        // A small window: cap rebuilds every few dozen ticks.
        window_cap: 12,
        keep_on_cap: 5,
        // end_predictor on these random weights: median 0.07, 99th
        // percentile 0.23: about one append in fifty ends the episode.
        end_threshold: 0.2,
        max_instruction_tokens: 16,
        max_notice_tokens: 8,
        ..AgentConfig::default()
    };
    let mut agent = Agent::new(model.clone(), cfg.clone()).unwrap();
    let mut reference = Reference::new(&model, cfg.capacity(4));
    let mut rng = Rng::new(33);
    agent.set_instruction(&random_tokens(9, vocab, 1)).unwrap();
    let (mut last_version, mut versions) = (0u64, 0usize);
    let (mut busy, mut published, mut events) = (0usize, 0usize, [0usize; 3]);
    let mut rebuild_reasons = std::collections::BTreeMap::new();
    let mut staleness_max = 0u64;
    let mut end_probs = Vec::new();
    let (mut in_ticks, mut in_reference) = (Duration::ZERO, Duration::ZERO);
    let t0 = Instant::now();
    for i in 0..ticks {
        // Events racing the slow system's work (which never waits for them).
        let r = rng.next_u64() % 1000;
        if r < 3 {
            agent
                .set_instruction(&random_tokens(
                    2 + (rng.next_u64() % 14) as usize,
                    vocab,
                    rng.next_u64(),
                ))
                .unwrap();
            events[0] += 1;
        } else if r < 7 {
            agent
                .notice(&random_tokens(
                    1 + (rng.next_u64() % 8) as usize,
                    vocab,
                    rng.next_u64(),
                ))
                .unwrap();
            events[1] += 1;
        } else if r < 8 {
            agent.reset();
            agent
                .set_instruction(&random_tokens(5, vocab, i as u64))
                .unwrap();
            events[2] += 1;
        }
        let frame = &frames[rng.next_u64() as usize % frames.len()];
        let ego = random_ego(&mut rng);
        let t1 = Instant::now();
        let out = agent.tick(frame, &ego).unwrap();
        let t2 = Instant::now();
        let want = reference.expert(&out, &ego, frame, 0);
        in_ticks += t2 - t1;
        in_reference += t2.elapsed();
        assert_eq!(
            bits(&out.waypoints),
            want,
            "tick {i} (agent tick {}): waypoints differ from the synchronous recompute against version {} ({} frames)",
            out.tick,
            out.snapshot_version,
            out.visible_frames
        );
        // The telemetry is consistent with the state it names.
        assert!(out.fresh && out.command_tick == Some(out.tick));
        assert_eq!(out.snapshot_version, out.context.version);
        assert!(
            out.snapshot_version >= last_version,
            "versions never go back"
        );
        if out.snapshot_version != last_version {
            versions += 1;
            last_version = out.snapshot_version;
        }
        match out.context.frames.last() {
            Some(f) => assert_eq!(out.staleness_ticks, out.tick - f.tick),
            None => assert_eq!(out.staleness_ticks, out.tick),
        }
        assert!(out.staleness_ms >= 0.0 && out.latency_ms > 0.0);
        assert!(out.degraded.is_none(), "{:?}", out.degraded);
        staleness_max = staleness_max.max(out.staleness_ticks);
        end_probs.extend(out.end_prob);
        busy += usize::from(out.slow_busy);
        for c in &out.completed {
            assert!(
                !matches!(c.outcome, JobOutcome::Failed(_)),
                "tick {i}: {c:?}"
            );
            if let JobOutcome::Published(_) = c.outcome {
                published += 1;
                if let SlowWork::Rebuild(reason) = c.work {
                    *rebuild_reasons.entry(reason.to_string()).or_insert(0) += 1;
                }
            }
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "time in the agent's ticks {:.1} s, in the synchronous recomputation {:.1} s",
        in_ticks.as_secs_f64(),
        in_reference.as_secs_f64()
    );
    end_probs.sort_by(f32::total_cmp);
    let q = |f: f64| end_probs[((end_probs.len() - 1) as f64 * f) as usize];
    println!(
        "end_prob quantiles 0/50/90/99/100%: {} {} {} {} {}",
        q(0.0),
        q(0.5),
        q(0.9),
        q(0.99),
        q(1.0)
    );
    println!(
        "{ticks} ticks in {secs:.1} s: {versions} cache versions read, {published} jobs published ({rebuild_reasons:?} rebuilds), {} superseded; {busy} ticks ran with slow work in flight; {} instruction changes, {} notices, {} resets; the reference appended {} frames and rebuilt {} times; max staleness {staleness_max} ticks",
        agent.superseded_jobs(),
        events[0],
        events[1],
        events[2],
        reference.appends,
        reference.rebuilds
    );
    // The race was real: slow work was in flight during a good share of the
    // ticks, and every kind of rebuild happened.
    assert!(busy > ticks / 50, "{busy} busy ticks");
    for reason in ["instruction", "notice", "window-cap", "episode-end"] {
        assert!(
            rebuild_reasons.contains_key(reason),
            "no {reason} rebuild: {rebuild_reasons:?}"
        );
    }
    assert!(versions > ticks / 8);
}

/// Holds each slow-system job until the tick that scheduled it returned
/// (the fault hook is asked at a job's start): in `Async`, every tick then
/// reads the state published by the jobs of the ticks before it, exactly,
/// so that both executions have the same schedule, one tick apart.
#[derive(Clone, Default)]
struct Gate(Arc<(Mutex<Option<u64>>, Condvar)>);

impl Gate {
    fn wait_for(&self, tick: u64) {
        let (m, cv) = &*self.0;
        let mut released = m.lock().unwrap();
        let deadline = Instant::now() + Duration::from_secs(20);
        while released.is_none_or(|r| r < tick) && Instant::now() < deadline {
            released = cv
                .wait_timeout(released, Duration::from_millis(50))
                .unwrap()
                .0;
        }
    }

    fn release(&self, tick: u64) {
        let (m, cv) = &*self.0;
        *m.lock().unwrap() = Some(tick);
        cv.notify_all();
    }
}

/// Drives the tiny model with `fault` injected into the job of kind `site`
/// scheduled at tick `at`, recording every tick, its reference check and
/// the published state (checked free of non-finite values).
fn run_with_fault(
    execution: Execution,
    mode: Mode,
    site: FaultSite,
    fault: Fault,
    at: u64,
    ticks: usize,
    persistent: bool,
) -> Vec<TickOutput> {
    let model = tiny_model(41);
    let vocab = model.config.backbone.vocab_size;
    let frames = random_frames(&model, ticks, 42);
    let cfg = AgentConfig {
        execution,
        mode,
        k: 4,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let mut agent = Agent::new(model.clone(), cfg.clone()).unwrap();
    let asked = Arc::new(AtomicU64::new(0));
    let seen = asked.clone();
    let gate = Gate::default();
    let g = gate.clone();
    let hook: FaultHook = Arc::new(move |s, tick| {
        if execution == Execution::Async {
            g.wait_for(tick);
        }
        if s == site && (tick == at || (persistent && tick >= at)) {
            seen.fetch_add(1, Ordering::Relaxed);
            Some(fault)
        } else {
            None
        }
    });
    agent.set_fault_hook(Some(hook));
    agent.set_instruction(&random_tokens(7, vocab, 1)).unwrap();
    let mut reference = Reference::new(&model, cfg.capacity(4));
    let mut rng = Rng::new(43);
    let mut outs = Vec::new();
    for (t, frame) in frames.iter().enumerate() {
        let ego = random_ego(&mut rng);
        let out = agent.tick(frame, &ego).unwrap();
        gate.release(t as u64);
        agent.wait_slow_idle();
        if mode != Mode::Legacy && out.command_tick == Some(out.tick) {
            let want = reference.expert(&out, &ego, frame, 0);
            assert_eq!(bits(&out.waypoints), want, "tick {t}");
        }
        // Nothing non-finite is ever published.
        let snap = agent.cache().snapshot();
        for layer in 0..model.config.backbone.num_hidden_layers {
            let (k, v) = model
                .backend
                .read_kv(agent.cache().buffer(snap.buffer), layer, snap.len)
                .unwrap();
            assert!(
                k.iter().chain(&v).all(|x| x.is_finite()),
                "tick {t}: a non-finite value in the published cache"
            );
        }
        assert!(out.waypoints.iter().flatten().all(|v| v.is_finite()));
        outs.push(out);
    }
    assert!(asked.load(Ordering::Relaxed) > 0, "the fault was injected");
    outs
}

fn failures(outs: &[TickOutput]) -> Vec<(u64, &Completion)> {
    outs.iter()
        .flat_map(|o| o.completed.iter().map(move |c| (o.tick, c)))
        .filter(|(_, c)| matches!(c.outcome, JobOutcome::Failed(_)))
        .collect()
}

#[test]
fn slow_system_faults_degrade_and_recover_on_the_next_schedule() {
    let faults = [
        (Fault::OutOfMemory, "out of memory"),
        (Fault::NonFinite(f32::NAN), "hidden state is NaN"),
        (Fault::NonFinite(f32::INFINITY), "hidden state is"),
        (Fault::LaunchFailure, "kernel launch failed"),
    ];
    for execution in [Execution::Sync, Execution::Async] {
        for (site, at) in [(FaultSite::Rebuild, 0u64), (FaultSite::Append, 8)] {
            for (fault, message) in faults {
                let what = format!("{execution:?} {site:?} {fault:?}");
                let outs = run_with_fault(execution, Mode::FastSlow, site, fault, at, 40, false);
                let failed = failures(&outs);
                assert_eq!(failed.len(), 1, "{what}: {failed:?}");
                let (learned, c) = failed[0];
                assert_eq!(c.scheduled_tick, at, "{what}");
                let JobOutcome::Failed(msg) = &c.outcome else {
                    unreachable!()
                };
                assert!(msg.contains(message), "{what}: {msg}");
                // In Sync the failure is known at the tick itself; in Async
                // the tick after (each tick's job finished before the next).
                let lag = u64::from(execution == Execution::Async);
                assert_eq!(learned, at + lag, "{what}");
                // Until the retry publishes: degraded, naming the failure, on
                // the last good state (no publish in between).
                let fail_tick = learned as usize;
                let version = outs[fail_tick].snapshot_version;
                let retry = outs
                    .iter()
                    .position(|o| o.slow == SlowWork::Rebuild(Invalidation::Retry))
                    .unwrap_or_else(|| panic!("{what}: no retry"));
                // The retry is the next K-grid tick after the failure was learned.
                let next_grid = (learned / 4 + 1) * 4;
                assert_eq!(retry as u64, next_grid, "{what}");
                let recovered = retry + lag as usize;
                for o in &outs[fail_tick..recovered] {
                    let reason = o.degraded.as_deref().unwrap_or_else(|| {
                        panic!("{what}: tick {} is not flagged degraded", o.tick)
                    });
                    assert!(reason.contains(message), "{what}: {reason}");
                    assert!(
                        reason.contains(&format!("scheduled at tick {at}")),
                        "{reason}"
                    );
                    if execution == Execution::Sync || o.tick > learned {
                        assert_eq!(o.snapshot_version, version, "{what}: tick {}", o.tick);
                    }
                    assert!(o.fresh, "the expert keeps running");
                }
                // Appends after the failed one wait for the retry (skipped, in Async).
                for o in &outs[recovered..] {
                    assert!(
                        o.degraded.is_none(),
                        "{what}: tick {} {:?}",
                        o.tick,
                        o.degraded
                    );
                }
                let last = outs.last().unwrap();
                // After the retry, the cache holds the whole history again.
                assert_eq!(last.visible_frames, 40 / 4, "{what}");
                println!(
                    "{what}: failed at tick {at}, learned at {learned}, retried at {retry}: {msg}"
                );
            }
        }
    }
}

#[test]
fn a_persistent_fault_keeps_the_ticks_running_and_retries_every_schedule() {
    // Every rebuild fails, from the first: the expert drives on the empty
    // cache, every K-grid tick retries, nothing is ever published.
    for execution in [Execution::Sync, Execution::Async] {
        let outs = run_with_fault(
            execution,
            Mode::FastSlow,
            FaultSite::Rebuild,
            Fault::LaunchFailure,
            0,
            24,
            true,
        );
        let retries: Vec<u64> = outs
            .iter()
            .filter(|o| o.slow == SlowWork::Rebuild(Invalidation::Retry))
            .map(|o| o.tick)
            .collect();
        assert_eq!(retries, [4, 8, 12, 16, 20], "{execution:?}");
        assert_eq!(failures(&outs).len(), 6, "{execution:?}");
        assert!(outs[1..].iter().all(|o| o.degraded.is_some()));
        assert!(outs
            .iter()
            .all(|o| o.visible_frames == 0 && o.fresh && o.context.instruction.is_none()));
        // Every grid tick is a retry: no append is scheduled, none skipped.
        assert!(outs.iter().all(|o| o.slow != SlowWork::Append));
    }
    // Appends failing for good: each grid tick after the first failure is a
    // retry rebuild (which succeeds), and the append after it fails again.
    for execution in [Execution::Sync, Execution::Async] {
        let outs = run_with_fault(
            execution,
            Mode::FastSlow,
            FaultSite::Append,
            Fault::OutOfMemory,
            4,
            24,
            true,
        );
        let slow: Vec<SlowWork> = (0..6).map(|g| outs[4 * g].slow).collect();
        assert_eq!(
            slow,
            [
                SlowWork::Rebuild(Invalidation::Instruction),
                SlowWork::Append,
                SlowWork::Rebuild(Invalidation::Retry),
                SlowWork::Append,
                SlowWork::Rebuild(Invalidation::Retry),
                SlowWork::Append,
            ],
            "{execution:?}"
        );
        // The retries publish the whole history: frames 0, 4, 8 at tick 8.
        let lag = usize::from(execution == Execution::Async);
        assert_eq!(outs[8 + lag].visible_frames, 3, "{execution:?}");
        assert!(outs[8 + lag].degraded.is_none());
        assert!(outs[12 + lag].degraded.is_some());
    }
}

#[test]
fn a_failed_legacy_recompute_replays_the_last_command() {
    for execution in [Execution::Sync, Execution::Async] {
        let outs = run_with_fault(
            execution,
            Mode::Legacy,
            FaultSite::Recompute,
            Fault::NonFinite(f32::NAN),
            6,
            16,
            false,
        );
        let lag = usize::from(execution == Execution::Async);
        let t = 6 + lag;
        assert!(outs[t].degraded.as_deref().unwrap().contains("NaN"));
        assert!(!outs[t].fresh, "{execution:?}: replays");
        assert_eq!(outs[t].waypoints, outs[t - 1].waypoints);
        assert_eq!(outs[t].command_tick, Some(4), "the last good recompute");
        // The next recompute (tick 8) succeeds and clears it.
        assert!(outs[8 + lag].degraded.is_none(), "{execution:?}");
        assert!(outs[8 + lag].fresh);
        assert_eq!(outs[8 + lag].command_tick, Some(8));
    }
}

#[test]
fn bad_tick_input_is_refused_and_changes_nothing() {
    for execution in [Execution::Sync, Execution::Async] {
        let model = tiny_model(51);
        let frames = random_frames(&model, 30, 52);
        let cfg = AgentConfig {
            execution,
            end_threshold: 1.0,
            ..AgentConfig::default()
        };
        let ego = EgoState {
            prev_waypoints: Some(vec![[0.5, 0.0]; 5]),
            ..EgoState::default()
        };
        let drive = |poison: bool| -> Vec<TickOutput> {
            let mut agent = Agent::new(model.clone(), cfg.clone()).unwrap();
            let gate = Gate::default();
            let g = gate.clone();
            agent.set_fault_hook(Some(Arc::new(move |_, tick| {
                if execution == Execution::Async {
                    g.wait_for(tick);
                }
                None
            })));
            agent.set_instruction(&[1, 7, 9, 11]).unwrap();
            let mut outs = Vec::new();
            for (t, f) in frames.iter().enumerate() {
                if poison && t % 3 == 1 {
                    let version = agent.cache().snapshot();
                    let mut nan = f.clone();
                    nan[t] = f32::NAN;
                    let mut inf = f.clone();
                    inf[0] = f32::NEG_INFINITY;
                    let bad_ego = |mut e: EgoState, i: usize| {
                        match i {
                            0 => e.speed = f32::NAN,
                            1 => e.target[1] = f32::INFINITY,
                            2 => e.control[0] = f32::NAN,
                            3 => e.prev_waypoints = Some(vec![[f32::NAN, 0.0]; 5]),
                            _ => e.prev_waypoints = Some(vec![[0.0; 2]; 3]),
                        }
                        e
                    };
                    let mut refused = vec![
                        agent.tick(&nan, &ego).unwrap_err(),
                        agent.tick(&inf, &ego).unwrap_err(),
                        agent.tick(&f[1..], &ego).unwrap_err(),
                        agent
                            .tick(&[f.as_slice(), &[0.0]].concat(), &ego)
                            .unwrap_err(),
                    ];
                    for i in 0..5 {
                        refused.push(agent.tick(f, &bad_ego(ego.clone(), i)).unwrap_err());
                    }
                    let messages: Vec<String> = refused
                        .iter()
                        .map(|e| {
                            assert!(e.is_user_error(), "{e}");
                            e.to_string()
                        })
                        .collect();
                    assert!(messages[0].contains(&format!("frame value {t} is NaN")));
                    assert!(messages[1].contains("frame value 0 is -inf"));
                    assert!(messages[2].contains("frame has 511 values, expected 512"));
                    assert!(messages[3].contains("frame has 513 values"));
                    for m in &messages[4..8] {
                        assert!(m.contains("ego state holds NaN or infinity"), "{m}");
                    }
                    assert!(messages[8].contains("prev_waypoints has 3 waypoints, expected 5"));
                    // Nothing reached the cache or the slow system.
                    assert!(!agent.slow_busy());
                    assert_eq!(agent.cache().snapshot(), version);
                }
                outs.push(agent.tick(f, &ego).unwrap());
                gate.release(t as u64);
                agent.wait_slow_idle();
            }
            outs
        };
        let clean = drive(false);
        let poisoned = drive(true);
        for (a, b) in clean.iter().zip(&poisoned) {
            assert_eq!(
                (a.tick, a.slow, a.visible_frames, a.staleness_ticks),
                (b.tick, b.slow, b.visible_frames, b.staleness_ticks),
                "{execution:?}"
            );
            assert_eq!(
                bits(&a.waypoints),
                bits(&b.waypoints),
                "{execution:?} tick {}",
                a.tick
            );
        }
    }
}

#[test]
fn a_rebuild_waits_for_a_lease_on_its_target_and_readers_never_wait() {
    let model = tiny_model(61);
    let cache = Arc::new(KvCache::new(&model, 64).unwrap());
    let state = |tokens: &[u32]| Published {
        layout: plan(tokens, &[], None, 4).1,
        instruction: Some(Arc::from(tokens)),
        ..Published::default()
    };
    // Publish buffer 1, then take a lease on it (a tick in flight).
    let slot = cache.rebuild_slot();
    assert_eq!(slot.buffer, 1);
    cache.publish_rebuild(slot, state(&[1, 2])).unwrap();
    let lease = cache.read();
    assert_eq!(lease.published.buffer, 1);
    // The next rebuild targets buffer 0 (free), publishes, and swaps.
    let slot = cache.rebuild_slot();
    assert_eq!(slot.buffer, 0);
    cache.publish_rebuild(slot, state(&[1, 2, 3])).unwrap();
    // The one after targets buffer 1, still leased: it waits.
    let writer = {
        let cache = cache.clone();
        std::thread::spawn(move || {
            let t0 = Instant::now();
            let slot = cache.rebuild_slot();
            (slot.buffer, t0.elapsed())
        })
    };
    std::thread::sleep(Duration::from_millis(200));
    // Meanwhile readers take leases on the active buffer without waiting.
    let t0 = Instant::now();
    for _ in 0..1000 {
        let l = cache.read();
        assert_eq!(l.published.buffer, 0);
    }
    assert!(t0.elapsed() < Duration::from_millis(100));
    assert!(
        !writer.is_finished(),
        "the rebuild did not wait for the lease"
    );
    drop(lease);
    let (buffer, waited) = writer.join().unwrap();
    assert_eq!(buffer, 1);
    assert!(waited >= Duration::from_millis(150), "{waited:?}");
    // A clear makes a writer's publish a no-op.
    let slot = cache.rebuild_slot();
    cache.clear();
    assert!(cache.publish_rebuild(slot, state(&[4])).is_none());
    assert!(cache.published().instruction.is_none());
}

#[test]
fn async_ticks_run_on_the_old_state_while_a_rebuild_runs() {
    // A slow rebuild (the hook sleeps before it): ticks go on, on the state
    // published before, and adopt the new one at the first tick after it.
    let model = tiny_model_with(Preset::Tiny.config(), 71);
    let frames = random_frames(&model, 80, 72);
    let cfg = AgentConfig {
        execution: Execution::Async,
        end_threshold: 1.0,
        ..AgentConfig::default()
    };
    let mut agent = Agent::new(model.clone(), cfg).unwrap();
    let hook: FaultHook = Arc::new(|site, tick| {
        if site == FaultSite::Rebuild && tick == 20 {
            std::thread::sleep(Duration::from_millis(300));
        }
        None
    });
    agent.set_fault_hook(Some(hook));
    agent.set_instruction(&[1, 5, 6]).unwrap();
    let ego = EgoState {
        prev_waypoints: Some(vec![[0.0; 2]; 5]),
        ..EgoState::default()
    };
    let mut outs = Vec::new();
    for (t, f) in frames.iter().enumerate() {
        if t < 20 {
            agent.wait_slow_idle();
        }
        if t == 20 {
            agent.notice(&[3, 4]).unwrap();
        }
        outs.push(agent.tick(f, &ego).unwrap());
        if t >= 20 {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    assert_eq!(outs[20].slow, SlowWork::Rebuild(Invalidation::Notice));
    let before = outs[20].snapshot_version;
    let swapped = outs
        .iter()
        .position(|o| {
            o.completed
                .iter()
                .any(|c| c.work == SlowWork::Rebuild(Invalidation::Notice))
        })
        .unwrap();
    assert!(swapped > 25, "the rebuild took 300 ms: tick {swapped}");
    // The expert reads a state as soon as it is published; the tick thread
    // learns of the job at its next tick: the same tick or the one before.
    let adopted = outs
        .iter()
        .position(|o| o.snapshot_version != before && o.tick > 20)
        .unwrap();
    assert!(
        adopted == swapped || adopted + 1 == swapped,
        "{adopted} {swapped}"
    );
    for o in &outs[21..adopted] {
        assert_eq!(o.snapshot_version, before, "tick {}", o.tick);
        assert!(o.slow_busy && o.fresh);
        assert!(o.context.notice.is_none());
        // Honest staleness: the newest frame behind the command is tick 16's
        // (tick 20's is in the rebuild).
        assert_eq!(o.staleness_ticks, o.tick - 16);
        assert!(o.staleness_ms >= 20.0 * (o.tick - 20) as f64);
        assert!(o.latency_ms < 250.0, "a tick waited: {} ms", o.latency_ms);
    }
    assert!(outs[adopted].context.notice.is_some());
    let c = outs[swapped]
        .completed
        .iter()
        .find(|c| c.work == SlowWork::Rebuild(Invalidation::Notice))
        .unwrap();
    assert!(c.turnaround_ms >= 300.0, "{c:?}");
    println!(
        "rebuild of tick 20 ran {:.0} ms; ticks 21..{adopted} read version {before}; tick latency max {:.2} ms meanwhile",
        c.turnaround_ms,
        outs[21..adopted]
            .iter()
            .map(|o| o.latency_ms)
            .fold(0.0, f64::max)
    );
}

#[test]
fn a_notice_on_a_full_window_keeps_the_cache_within_the_cap() {
    // Longest instruction and notice: a rebuild of cap + 1 frames would not fit.
    let model = tiny_model(81);
    let frames = random_frames(&model, 12, 82);
    for execution in [Execution::Sync, Execution::Async] {
        let cfg = AgentConfig {
            execution,
            k: 1,
            window_cap: 3,
            keep_on_cap: 2,
            end_threshold: 1.0,
            max_instruction_tokens: 4,
            max_notice_tokens: 2,
            ..AgentConfig::default()
        };
        let mut agent = Agent::new(model.clone(), cfg.clone()).unwrap();
        agent.set_instruction(&[1, 2, 3, 4]).unwrap();
        let ego = EgoState::default();
        for (t, f) in frames.iter().enumerate() {
            if t == 3 || t == 7 {
                agent.notice(&[5, 6]).unwrap();
            }
            let out = agent.tick(f, &ego).unwrap();
            agent.wait_slow_idle();
            assert!(
                out.degraded.is_none(),
                "{execution:?} tick {t}: {:?}",
                out.degraded
            );
            if t == 3 || t == 7 {
                assert_eq!(out.slow, SlowWork::Rebuild(Invalidation::Notice));
            }
            let p = agent.cache().published();
            assert!(p.frames.len() <= cfg.window_cap, "{execution:?} tick {t}");
            assert!(p.layout.len() <= agent.cache().capacity());
        }
        let p = agent.cache().published();
        assert_eq!(p.notice.as_deref(), Some(&[5u32, 6][..]));
    }
}
