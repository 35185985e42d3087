//! The Python package end to end: builds the abi3 wheel of `python/` with
//! maturin, installs it into a temporary directory and runs `python/tests`
//! with pytest against it: the bindings, the reference CARLA agent and the
//! LMDrive converter.
//!
//! The wheel is built with the settings of the `test` profile into the test
//! run's target directory, with the features that `cargo test --workspace`
//! unifies (python/Cargo.toml lists the ones the package alone would not
//! get): after that command has compiled, cargo reuses its engine and
//! dependencies and compiles only PyO3, numpy and the module itself. (Cargo
//! does not hold the build directory's lock while test binaries run.) Run
//! alone (`cargo test -p fastslow-tests --test python_package`), cargo
//! resolves the test's own build differently, and the wheel build reuses
//! only what an earlier `cargo test --workspace` left in target/debug.
//!
//! Needs python3 with maturin, pytest and numpy (`.ci/run` installs them);
//! the converter's tests also use torch (and transformers, where present).
//! Without the Python tools the test says SKIPPED, except in CI (`CI=true`),
//! where it fails.

use fastslow::synth::{self, Preset};
use fastslow_loader::DType;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The wheel's profile: the `dev` profile (its output directory is the test
/// run's, target/debug) with the settings of the `test` profile (Cargo.toml),
/// so that the crates this build shares with `cargo test --workspace` are
/// that run's, already compiled. (`--profile test` would not do: maturin runs
/// `cargo rustc`, which builds a test harness under that name.) Then, for
/// crates that nothing else in the workspace uses: PyO3's proc macros
/// unoptimized (optimized, they take half a minute longer to build on 2
/// cores) and the module without debug info.
const WHEEL_CONFIG: [&str; 5] = [
    "profile.dev.opt-level=2",
    "profile.dev.package.pyo3-build-config.opt-level=0",
    "profile.dev.package.pyo3-macros-backend.opt-level=0",
    "profile.dev.package.pyo3-macros.opt-level=0",
    r#"profile.dev.package.fastslow-python.strip="debuginfo""#,
];

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn output(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"))
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The first missing Python tool, if any.
fn missing_tool() -> Option<String> {
    let checks = [
        ("maturin", vec!["-m", "maturin", "--version"]),
        ("pytest", vec!["-m", "pytest", "--version"]),
        ("numpy", vec!["-c", "import numpy"]),
    ];
    for (what, args) in checks {
        match Command::new(python()).args(&args).output() {
            Ok(o) if o.status.success() => {}
            _ => return Some(format!("{} {what}", python())),
        }
    }
    None
}

/// The `fastslow` binary of this build, when cargo built it (a workspace test run does).
fn fastslow_bin() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let bin = exe.parent()?.parent()?.join("fastslow");
    bin.exists().then_some(bin)
}

#[test]
fn python_package_builds_and_passes_its_tests() {
    if let Some(tool) = missing_tool() {
        let msg = format!("{tool} is not available (.ci/run installs maturin, pytest and numpy)");
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{msg}");
        }
        println!("SKIPPED: {msg}");
        return;
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("tiny");
    synth::write_checkpoint(&ckpt, &Preset::Tiny.config(), 0, DType::F16).unwrap();

    let wheels = tmp.path().join("wheels");
    let build = output(
        Command::new(python())
            .args(["-m", "maturin", "build", "--locked", "--profile", "dev"])
            .args(WHEEL_CONFIG.iter().flat_map(|c| ["--config", c]))
            .arg("-m")
            .arg(repo.join("python/Cargo.toml"))
            .arg("-i")
            .arg(python())
            .arg("--out")
            .arg(&wheels)
            .current_dir(repo),
    );
    let build_log = text(&build);
    assert!(build.status.success(), "maturin build failed:\n{build_log}");
    // What the build compiled: with `cargo test --workspace`, PyO3, numpy,
    // their dependencies and the module (python/Cargo.toml says why).
    let compiled: Vec<&str> = build_log
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("Compiling "))
        .collect();
    println!(
        "the wheel build compiled {} crates: {}",
        compiled.len(),
        compiled.join(", ")
    );
    let wheel = std::fs::read_dir(&wheels)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .expect("a wheel");
    let name = wheel.file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.contains("-abi3-"), "not an abi3 wheel: {name}");

    let site = tmp.path().join("site");
    let install = output(
        Command::new(python())
            .args(["-m", "pip", "install", "--quiet", "--no-deps", "--no-index"])
            .args(["--disable-pip-version-check", "--target"])
            .arg(&site)
            .arg(&wheel),
    );
    assert!(
        install.status.success(),
        "pip install failed:\n{}",
        text(&install)
    );

    // From a directory without the package sources, so that the installed wheel is tested.
    let mut pytest = Command::new(python());
    pytest
        .args(["-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider"])
        .arg(repo.join("python/tests"))
        .current_dir(tmp.path())
        .env("PYTHONPATH", &site)
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .env("FASTSLOW_TINY_CKPT", &ckpt);
    if let Some(bin) = fastslow_bin() {
        pytest.env("FASTSLOW_BIN", bin);
    }
    let run = output(&mut pytest);
    let log = text(&run);
    println!("{name}\n{log}");
    assert!(run.status.success(), "pytest failed:\n{log}");
    assert!(log.contains(" passed"), "pytest ran no test:\n{log}");
}
