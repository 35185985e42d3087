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
//! does not hold the build directory's lock while test binaries run.)
//!
//! Needs python3 with maturin, pytest and numpy (`.ci/run` installs them);
//! the converter's tests also use torch (and transformers, where present).
//! Without the Python tools the test says SKIPPED, except in CI (`CI=true`),
//! where it fails.

use fastslow::synth::{self, Preset};
use fastslow_loader::DType;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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
            .args(["-m", "maturin", "build", "--locked"])
            // The settings of the `test` profile (Cargo.toml) under the `dev`
            // profile's name and output directory: the crates that this
            // build shares with `cargo test --workspace` are the test run's,
            // already compiled, in target/debug. (`--profile test` would not
            // do: maturin runs `cargo rustc`, which builds a test harness
            // under that name.)
            .args(["--profile", "dev", "--config", "profile.dev.opt-level=2"])
            .arg("-m")
            .arg(repo.join("python/Cargo.toml"))
            .arg("-i")
            .arg(python())
            .arg("--out")
            .arg(&wheels)
            .current_dir(repo),
    );
    assert!(
        build.status.success(),
        "maturin build failed:\n{}",
        text(&build)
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
