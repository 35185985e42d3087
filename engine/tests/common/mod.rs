//! Helpers shared by the engine's integration tests: running the
//! `fastslow` binary and reading what it printed.

use std::path::Path;
use std::process::{Command, Output};

/// Runs the `fastslow` binary with `args` (logs quiet), waiting for it.
pub fn fastslow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fastslow"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("the fastslow binary runs")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
