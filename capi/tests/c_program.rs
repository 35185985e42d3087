//! The C ABI end to end: writes a tiny random checkpoint (the `tiny` preset,
//! as `fastslow synth --preset tiny` does), compiles `tests/c/agent_test.c`
//! against `include/fastslow.h` and `libfastslow_capi.so` with the system C
//! compiler, runs it, and replays its main episode in-process through
//! `fastslow::Agent`: every waypoint the C program printed must be the same
//! float. The header also has to compile as C++.

use fastslow::agent::{Agent, AgentConfig, EgoState};
use fastslow::checkpoint::Checkpoint;
use fastslow::cpu::CpuBackend;
use fastslow::synth::{self, Preset};
use fastslow::Model;
use fastslow_loader::DType;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

/// The directory cargo put this test's binary and the crate's cdylib in
/// (`target/<profile>/deps`: a test build does not copy the library up).
fn artifact_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    exe.parent().expect("deps dir").to_path_buf()
}

fn compiler(var: &str, default: &str) -> String {
    std::env::var(var).unwrap_or_else(|_| default.to_string())
}

fn run(cmd: &mut Command) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn make_frame(t: usize) -> Vec<f32> {
    (0..512)
        .map(|i| ((i * 7 + t * 13) % 101) as f32 / 101.0 - 0.5)
        .collect()
}

#[test]
fn c_program_drives_the_tiny_preset() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let include = crate_dir.join("../include");
    let lib_dir = artifact_dir();
    let lib = lib_dir.join("libfastslow_capi.so");
    assert!(
        lib.exists(),
        "{} was not built (crate-type cdylib)",
        lib.display()
    );
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("tiny");
    synth::write_checkpoint(&ckpt, &Preset::Tiny.config(), 0, DType::F16).unwrap();

    // The header alone, as C++ (extern "C" guards, no C-only constructs).
    let cxx = compiler("CXX", "c++");
    if Command::new(&cxx)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
    {
        let hpp = tmp.path().join("header_check.cpp");
        std::fs::write(&hpp, "#include \"fastslow.h\"\nint main() { return fastslow_abi_version() == FASTSLOW_ABI_VERSION ? 0 : 1; }\n").unwrap();
        run(Command::new(&cxx)
            .args([
                "-std=c++17",
                "-Wall",
                "-Wextra",
                "-Werror",
                "-fsyntax-only",
                "-I",
            ])
            .arg(&include)
            .arg(&hpp));
    } else {
        println!("SKIPPED: the header as C++ (no `{cxx}`)");
    }

    let exe = tmp.path().join("agent_test");
    run(Command::new(compiler("CC", "cc"))
        .args([
            "-std=c11",
            "-Wall",
            "-Wextra",
            "-Wpedantic",
            "-Werror",
            "-O1",
            "-I",
        ])
        .arg(&include)
        .arg(crate_dir.join("tests/c/agent_test.c"))
        .arg("-o")
        .arg(&exe)
        .arg("-L")
        .arg(&lib_dir)
        .arg(format!("-Wl,-rpath,{}", lib_dir.display()))
        .args(["-lfastslow_capi", "-lm"]));
    // cargo puts target/<profile> (where a `cargo build` leaves its own copy
    // of the library) on LD_LIBRARY_PATH, which the loader searches before
    // the rpath: this test's library comes first.
    let search = std::env::var("LD_LIBRARY_PATH").unwrap_or_default();
    let stdout = run(Command::new(&exe)
        .arg(&ckpt)
        .env("LD_LIBRARY_PATH", format!("{}:{search}", lib_dir.display())));
    let last = stdout.lines().last().unwrap_or_default();
    assert!(last.ends_with(" passed, 0 failed"), "{stdout}");
    let passed: usize = last.split(' ').next().unwrap().parse().unwrap();
    assert!(passed > 100, "{stdout}");

    // The same episode in-process: the C program's waypoints, float for float.
    let ck = Checkpoint::open(&ckpt).unwrap();
    let model = Arc::new(Model::load(CpuBackend, &ck, &ck.config).unwrap());
    let mut agent = Agent::new(model, AgentConfig::default()).unwrap();
    agent.set_instruction(&[1, 17, 42, 99, 7]).unwrap();
    let ticks: Vec<&str> = stdout.lines().filter(|l| l.starts_with("tick ")).collect();
    assert_eq!(ticks.len(), 12, "{stdout}");
    for (t, line) in ticks.iter().enumerate() {
        let ego = EgoState {
            speed: 0.5 * t as f32,
            target: [5.0, 0.25 * t as f32],
            ..EgoState::default()
        };
        let out = agent.tick(&make_frame(t), &ego).unwrap();
        if t == 5 {
            agent.notice(&[1, 300, 301]).unwrap();
        }
        let fields: Vec<&str> = line.split(' ').collect();
        assert_eq!(fields[3], out.slow.code().to_string(), "{line}");
        assert_eq!(fields[7], out.visible_frames.to_string(), "{line}");
        assert_eq!(fields[9], out.staleness_ticks.to_string(), "{line}");
        let printed: Vec<f32> = fields[11..].iter().map(|v| v.parse().unwrap()).collect();
        let want: Vec<f32> = out.waypoints.iter().flatten().copied().collect();
        assert_eq!(printed, want, "tick {t}: C and Rust differ\n{line}");
    }
}
