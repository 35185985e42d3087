//! Bounded memory: long runs of the agent (`fastslow::soak`) with every kind
//! of rebuild never publish more than the window cap, and the process's
//! resident memory stays flat once warmed up. CI runs a short soak in both
//! executions; the 100,000-tick run is ignored by default (minutes on two
//! cores):
//!
//!     cargo test --release -p fastslow-tests --test bounded_memory -- --ignored --nocapture
//!
//! (`FASTSLOW_SOAK_TICKS` changes its length, `FASTSLOW_SOAK_EXECUTION=async`
//! its execution; `fastslow soak` is the same run from the command line, on
//! any backend.)

use fastslow::soak::{self, SoakConfig};
use fastslow::{AgentConfig, Execution};
use fastslow_tests::tiny_model;

const MIB: u64 = 1 << 20;

#[test]
fn a_short_soak_never_passes_the_window_cap() {
    for execution in [Execution::Sync, Execution::Async] {
        let cfg = AgentConfig {
            execution,
            ..AgentConfig::default()
        };
        let script = SoakConfig {
            ticks: 1_500,
            instruction_every: 600,
            notice_every: 250,
            reset_every: 1_100,
            sample_every: 100,
            warmup_ticks: 500,
            seed: 3,
        };
        let r = soak::run(tiny_model(41), &cfg, &script).unwrap();
        println!("{execution}:\n{}", r.summary());
        assert!(r.violations.is_empty(), "{:?}", r.violations);
        assert_eq!(r.max_frames, cfg.window_cap, "the cap was reached");
        assert!(r.max_positions <= r.capacity);
        for kind in ["window-cap", "instruction", "notice"] {
            assert!(
                r.rebuilds.get(kind).copied().unwrap_or(0) > 0,
                "{kind}: {:?}",
                r.rebuilds
            );
        }
        assert_eq!(r.resets, 1);
        let (min, max, _, _, _) = r.rss_flatness().unwrap();
        assert!(max - min < 32 * MIB, "RSS spread {} MiB", (max - min) / MIB);
    }
}

#[test]
#[ignore]
fn soak_100k_ticks_flat_host_memory() {
    let ticks = std::env::var("FASTSLOW_SOAK_TICKS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let execution = match std::env::var("FASTSLOW_SOAK_EXECUTION").as_deref() {
        Ok("async") => Execution::Async,
        _ => Execution::Sync,
    };
    let cfg = AgentConfig {
        execution,
        ..AgentConfig::default()
    };
    let script = SoakConfig {
        ticks,
        warmup_ticks: ticks / 10,
        ..SoakConfig::default()
    };
    let r = soak::run(tiny_model(41), &cfg, &script).unwrap();
    println!("{execution}: {}", r.summary());
    assert!(r.violations.is_empty(), "{:?}", r.violations);
    assert_eq!(r.max_frames, cfg.window_cap);
    let (min, max, _, _, slope) = r.rss_flatness().unwrap();
    assert!(
        max - min < 8 * MIB,
        "RSS spread {:.2} MiB",
        (max - min) as f64 / MIB as f64
    );
    assert!(
        slope.abs() < 4.0 * MIB as f64,
        "RSS slope {:.2} MiB per 100k ticks",
        slope / MIB as f64
    );
}
