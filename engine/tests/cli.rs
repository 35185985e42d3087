//! The `fastslow` binary end to end: `synth`, `inspect`, `prefill`, `replay`
//! and `demo`. Bad input to any command gives one message naming the file,
//! the tensor and the problem, exit status 2, and no output file (nor a
//! temporary one) left behind.

mod common;
use common::{fastslow, s, stderr, stdout};
use fastslow::synth::{self, Preset, Rng};
use fastslow_loader::{write_safetensors, DType, SafeTensorsFile, TensorHeader};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

const HIDDEN: usize = 128;
const VOCAB: i32 = 512;

// ---------------------------------------------------------------- helpers

/// A tiny f32 checkpoint, written through the library.
fn model() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    synth::write_checkpoint(d.path(), &Preset::Tiny.config(), 5, DType::F32).unwrap();
    d
}

/// A test's scratch: `in/` for inputs, `out/` for outputs (which must stay
/// empty when a command fails).
struct Scratch {
    _dir: tempfile::TempDir,
    input: PathBuf,
    out: PathBuf,
}

fn scratch() -> Scratch {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in");
    let out = d.path().join("out");
    std::fs::create_dir(&input).unwrap();
    std::fs::create_dir(&out).unwrap();
    Scratch {
        _dir: d,
        input,
        out,
    }
}

fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// One input tensor: name, dtype, shape, little-endian bytes.
type Input = (&'static str, DType, Vec<usize>, Vec<u8>);

fn ints(name: &'static str, v: &[i32]) -> Input {
    (
        name,
        DType::I32,
        vec![v.len()],
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

fn floats(name: &'static str, shape: &[usize], v: &[f32]) -> Input {
    assert_eq!(shape.iter().product::<usize>(), v.len());
    (
        name,
        DType::F32,
        shape.to_vec(),
        v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    )
}

fn write_input(path: &Path, tensors: &[Input]) {
    let refs: Vec<(TensorHeader, &[u8])> = tensors
        .iter()
        .map(|(n, d, sh, b)| (TensorHeader::new(*n, *d, sh), b.as_slice()))
        .collect();
    write_safetensors(path, &BTreeMap::new(), &refs).unwrap();
}

fn tokens(n: usize, seed: u64) -> Vec<i32> {
    let mut rng = Rng::new(seed);
    std::iter::once(1)
        .chain((1..n).map(|_| 2 + (rng.next_u64() % (VOCAB as u64 - 2)) as i32))
        .collect()
}

fn frame_values(n: usize, seed: u64) -> Vec<f32> {
    Rng::new(seed).vec(n * 4 * HIDDEN, 1.0)
}

/// A good prefill input: `t` instruction tokens and `f` frames.
fn prefill_input(t: usize, f: usize) -> Vec<Input> {
    vec![
        ints("instruction", &tokens(t, 11)),
        floats("frames", &[f, 4, HIDDEN], &frame_values(f, 12)),
    ]
}

struct Tensor {
    dtype: DType,
    shape: Vec<usize>,
    f32s: Vec<f32>,
    ints: Vec<i64>,
}

fn read_output(path: &Path) -> BTreeMap<String, Tensor> {
    let f = SafeTensorsFile::open(path).unwrap();
    f.tensors()
        .keys()
        .map(|n| {
            let t = f.get(n).unwrap();
            (
                n.clone(),
                Tensor {
                    dtype: t.dtype,
                    shape: t.shape.to_vec(),
                    f32s: t.to_f32().unwrap_or_default(),
                    ints: t.to_i64().unwrap_or_default(),
                },
            )
        })
        .collect()
}

/// Asserts a failed command: status 2, one `error:` message naming the file,
/// the tensor (when given) and the problem, nothing on stdout saying it
/// succeeded, and an empty output directory.
fn assert_refused(o: &Output, file: &Path, tensor: Option<&str>, problem: &str, out_dir: &Path) {
    let err = stderr(o);
    assert_eq!(
        o.status.code(),
        Some(2),
        "stderr: {err}\nstdout: {}",
        stdout(o)
    );
    let line = match tensor {
        Some(t) => format!("{}: tensor `{t}`: {problem}", file.display()),
        None => format!("{}: {problem}", file.display()),
    };
    assert!(err.contains(&line), "{line:?} not in stderr:\n{err}");
    assert_eq!(
        err.matches("error:").count(),
        1,
        "one error message expected:\n{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        entries(out_dir).is_empty(),
        "left behind: {:?}",
        entries(out_dir)
    );
}

fn run_prefill(model: &Path, input: &Path, output: &Path) -> Output {
    fastslow(&[
        "prefill",
        "--model",
        s(model),
        "--input",
        s(input),
        "--output",
        s(output),
    ])
}

// ---------------------------------------------------------------- synth, inspect

#[test]
fn synth_then_inspect() {
    let d = tempfile::tempdir().unwrap();
    let ck = d.path().join("ck");
    let o = fastslow(&[
        "synth",
        "--preset",
        "tiny",
        "--out",
        s(&ck),
        "--dtype",
        "f32",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.starts_with(&format!("wrote {} (Tiny, F32, seed 0)", ck.display())),
        "{out}"
    );
    assert!(
        out.contains("backbone 0.8M params / 3.3 MB, expert 0.2M params / 1.0 MB"),
        "{out}"
    );
    let mut files = entries(&ck);
    files.retain(|f| !f.starts_with("model-"));
    assert_eq!(
        files,
        [
            "config.json",
            "expert.safetensors",
            "model.safetensors.index.json"
        ]
    );
    assert!(
        entries(&ck)
            .iter()
            .filter(|f| f.starts_with("model-"))
            .count()
            >= 2,
        "sharded"
    );

    let o = fastslow(&["inspect", s(&ck)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains(&format!("checkpoint {}: valid", ck.display())),
        "{out}"
    );
    assert!(
        out.contains("backbone: 4 layers, hidden 128, ffn 344, 4 heads (2 kv) x 32, vocab 512"),
        "{out}"
    );
    assert!(
        out.contains("expert:   4 layers, d_model 64, d_ff 172, 4 heads (2 kv) x 32, 5 waypoints, 4 visual tokens, state 16"),
        "{out}"
    );
    assert!(
        out.contains(
            "backbone + heads: 46 tensors (46 F32) in 3 file(s), 0.826M parameters, 3.3 MB"
        ),
        "{out}"
    );
    assert!(
        out.contains("expert:           49 tensors (49 F32), 0.250M parameters, 1.0 MB"),
        "{out}"
    );
    assert!(out.contains("LlamaForCausalLM (`model.` prefix)"), "{out}");

    // F16 halves the bytes, not the parameters.
    let ck16 = d.path().join("ck16");
    let o = fastslow(&[
        "synth",
        "--preset",
        "tiny",
        "--out",
        s(&ck16),
        "--seed",
        "9",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("(Tiny, F16, seed 9)"), "{}", stdout(&o));
    let out = stdout(&fastslow(&["inspect", s(&ck16)]));
    assert!(out.contains("46 tensors (46 F16)"), "{out}");
    assert!(out.contains("0.826M parameters, 1.7 MB"), "{out}");
}

#[test]
fn inspect_a_broken_checkpoint_prints_every_problem() {
    let m = model();
    let idx: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(m.path().join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    let shard = m
        .path()
        .join(idx["weight_map"]["model.norm.weight"].as_str().unwrap());
    std::fs::remove_file(&shard).unwrap();
    let expert = m.path().join("expert.safetensors");
    std::fs::remove_file(&expert).unwrap();
    let o = fastslow(&["inspect", s(m.path())]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(!stdout(&o).contains("valid"), "{}", stdout(&o));
    let err = stderr(&o);
    assert!(err.contains("error: 2 problems found:"), "{err}");
    assert!(
        err.contains(&format!(
            "  - {}: shard named by {} is absent",
            shard.display(),
            m.path().join("model.safetensors.index.json").display()
        )),
        "{err}"
    );
    assert!(
        err.contains(&format!(
            "  - {}: absent: the action expert's weights are needed",
            expert.display()
        )),
        "{err}"
    );

    // Not a directory at all.
    let missing = m.path().join("nope");
    let o = fastslow(&["inspect", s(&missing)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains(&format!(
            "error: {}: not a checkpoint directory",
            missing.display()
        )),
        "{}",
        stderr(&o)
    );
}

// ---------------------------------------------------------------- prefill

#[test]
fn prefill_writes_hidden_waypoints_and_end_logits() {
    let m = model();
    let sc = scratch();
    let (t, f) = (6, 3);
    let input = sc.input.join("in.safetensors");
    write_input(&input, &prefill_input(t, f));
    let output = sc.out.join("out.safetensors");
    let o = run_prefill(m.path(), &input, &output);
    assert!(o.status.success(), "{}", stderr(&o));
    let n = t + 4 * f;
    assert!(
        stdout(&o).contains(&format!("{n} tokens ({t} instruction, {f} frames)")),
        "{}",
        stdout(&o)
    );
    assert_eq!(entries(&sc.out), ["out.safetensors"]);
    let out = read_output(&output);
    assert_eq!(
        out.keys().collect::<Vec<_>>(),
        ["end_logits", "hidden", "waypoints"]
    );
    let h = &out["hidden"];
    assert_eq!(
        (h.dtype, h.shape.as_slice()),
        (DType::F32, &[n, HIDDEN][..])
    );
    let w = &out["waypoints"];
    assert_eq!((w.dtype, w.shape.as_slice()), (DType::F32, &[f, 5, 2][..]));
    let e = &out["end_logits"];
    assert_eq!((e.dtype, e.shape.as_slice()), (DType::F32, &[f, 2][..]));
    for t in out.values() {
        assert!(t.f32s.iter().all(|v| v.is_finite()));
        assert!(t.f32s.iter().any(|v| *v != 0.0));
    }
    // Distinct positions give distinct hidden states.
    assert_ne!(h.f32s[..HIDDEN], h.f32s[HIDDEN..2 * HIDDEN]);

    // Deterministic: the same input gives the same bytes.
    let again = sc.out.join("again.safetensors");
    assert!(run_prefill(m.path(), &input, &again).status.success());
    assert_eq!(
        std::fs::read(&output).unwrap(),
        std::fs::read(&again).unwrap()
    );

    // F16 frames are accepted and give nearly the same result.
    let mut inp = prefill_input(t, f);
    let vals = frame_values(f, 12);
    inp[1] = (
        "frames",
        DType::F16,
        vec![f, 4, HIDDEN],
        vals.iter()
            .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
            .collect(),
    );
    let in16 = sc.input.join("in16.safetensors");
    write_input(&in16, &inp);
    let out16 = sc.out.join("out16.safetensors");
    let o = run_prefill(m.path(), &in16, &out16);
    assert!(o.status.success(), "{}", stderr(&o));
    let h16 = &read_output(&out16)["hidden"].f32s;
    let num: f32 = h16.iter().zip(&h.f32s).map(|(a, b)| (a - b).powi(2)).sum();
    let den: f32 = h.f32s.iter().map(|b| b * b).sum();
    let rel = (num / den).sqrt();
    assert!(rel < 1e-2, "relative difference {rel}");
    // The instruction rows do not see the frames at all.
    assert_eq!(h16[..t * HIDDEN], h.f32s[..t * HIDDEN]);
}

#[test]
fn prefill_with_a_notice() {
    let m = model();
    let sc = scratch();
    let (t, f, mlen) = (5, 3, 2);
    let plain = sc.input.join("plain.safetensors");
    write_input(&plain, &prefill_input(t, f));
    let mut inp = prefill_input(t, f);
    inp.push(ints("notice", &tokens(mlen, 13)));
    inp.push(ints("notice_frame", &[1]));
    let with = sc.input.join("notice.safetensors");
    write_input(&with, &inp);
    let (o1, o2) = (sc.out.join("plain.st"), sc.out.join("notice.st"));
    let r = run_prefill(m.path(), &plain, &o1);
    assert!(r.status.success(), "{}", stderr(&r));
    let r = run_prefill(m.path(), &with, &o2);
    assert!(r.status.success(), "{}", stderr(&r));
    assert!(
        stdout(&r).contains(&format!(
            "{} tokens ({t} instruction, {f} frames, notice of {mlen} before frame 1)",
            t + 4 * f + mlen
        )),
        "{}",
        stdout(&r)
    );
    let (a, b) = (read_output(&o1), read_output(&o2));
    let n = t + 4 * f + mlen;
    assert_eq!(b["hidden"].shape, [n, HIDDEN]);
    assert_eq!(b["waypoints"].shape, [f, 5, 2]);
    assert_eq!(b["end_logits"].shape, [f, 2]);
    // Causal: the instruction and frame 0 come before the notice and are
    // unchanged; frame 1 onwards sees it.
    let before = (t + 4) * HIDDEN;
    let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= 1e-4);
    assert!(close(
        &a["hidden"].f32s[..before],
        &b["hidden"].f32s[..before]
    ));
    assert!(close(
        &a["waypoints"].f32s[..10],
        &b["waypoints"].f32s[..10]
    ));
    assert!(!close(
        &a["waypoints"].f32s[10..],
        &b["waypoints"].f32s[10..]
    ));
    // The rows of frames 1 and 2 moved by `mlen` positions and changed.
    let tail = |h: &Tensor, skip: usize| h.f32s[(t + 4 + skip) * HIDDEN..].to_vec();
    assert!(!close(&tail(&a["hidden"], 0), &tail(&b["hidden"], mlen)));
}

#[test]
fn prefill_refuses_bad_inputs() {
    let m = model();
    let sc = scratch();
    let output = sc.out.join("out.safetensors");
    let path = sc.input.join("bad.safetensors");
    let good = || prefill_input(4, 2);
    let check = |tensors: Vec<Input>, tensor: Option<&str>, problem: &str| {
        write_input(&path, &tensors);
        let o = run_prefill(m.path(), &path, &output);
        assert_refused(&o, &path, tensor, problem, &sc.out);
    };

    // Missing frames.
    let mut t = good();
    t.remove(1);
    check(t, Some("frames"), "missing");

    // Frames of the wrong width.
    let mut t = good();
    t[1] = floats("frames", &[2, 4, 64], &frame_values(1, 1));
    check(t, Some("frames"), "shape [2, 4, 64], expected [F, 4, 128]");

    // Four visual tokens per frame, not three.
    let mut t = good();
    t[1] = floats("frames", &[2, 3, 128], &vec![0.5; 2 * 3 * 128]);
    check(t, Some("frames"), "shape [2, 3, 128], expected [F, 4, 128]");

    // Integer frames.
    let mut t = good();
    t[1] = (
        "frames",
        DType::I32,
        vec![2, 4, HIDDEN],
        vec![0; 2 * 4 * HIDDEN * 4],
    );
    check(t, Some("frames"), "dtype I32, expected F16 or BF16 or F32");

    // Float instruction.
    let mut t = good();
    t[0] = floats("instruction", &[2], &[1.0, 2.0]);
    check(t, Some("instruction"), "dtype F32, expected I32 or I64");

    // A token id past the vocabulary, and a negative one.
    let mut t = good();
    t[0] = ints("instruction", &[1, 7, VOCAB]);
    check(
        t,
        Some("instruction"),
        "token id 512 is outside the vocabulary of 512",
    );
    let mut t = good();
    t.push(ints("notice", &[-3]));
    t.push(ints("notice_frame", &[1]));
    check(
        t,
        Some("notice"),
        "token id -3 is outside the vocabulary of 512",
    );

    // Notice without notice_frame.
    let mut t = good();
    t.push(ints("notice", &[5, 6]));
    check(t, None, "`notice` and `notice_frame` go together");

    // notice_frame out of range, or of the wrong shape.
    let mut t = good();
    t.push(ints("notice", &[5, 6]));
    t.push(ints("notice_frame", &[3]));
    check(t, Some("notice_frame"), "3 is not a frame index in 0..=2");
    let mut t = good();
    t.push(ints("notice", &[5, 6]));
    t.push(ints("notice_frame", &[-1]));
    check(t, Some("notice_frame"), "-1 is not a frame index in 0..=2");
    let mut t = good();
    t.push(ints("notice", &[5, 6]));
    t.push(ints("notice_frame", &[0, 1]));
    check(t, Some("notice_frame"), "shape [2], expected [1]");

    // NaN and infinity in the frames.
    let mut t = good();
    let mut v = frame_values(2, 3);
    v[7] = f32::NAN;
    t[1] = floats("frames", &[2, 4, HIDDEN], &v);
    check(t, Some("frames"), "value 7 is NaN");
    let mut t = good();
    let mut v = frame_values(2, 3);
    v[600] = f32::NEG_INFINITY;
    t[1] = floats("frames", &[2, 4, HIDDEN], &v);
    check(t, Some("frames"), "value 600 is -inf");

    // An empty instruction.
    let mut t = good();
    t[0] = ints("instruction", &[]);
    check(t, Some("instruction"), "is empty");

    // Several problems at once: all reported in the one message.
    write_input(
        &path,
        &[
            ints("instruction", &[1, 9999]),
            ("frames", DType::U8, vec![1, 4, HIDDEN], vec![0; 4 * HIDDEN]),
            ints("notice_frame", &[0]),
        ],
    );
    let o = run_prefill(m.path(), &path, &output);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(err.contains("error: 2 problems found:"), "{err}");
    assert!(
        err.contains("tensor `frames`: dtype U8, expected F16 or BF16 or F32"),
        "{err}"
    );
    assert!(
        err.contains("`notice` and `notice_frame` go together"),
        "{err}"
    );
    assert!(entries(&sc.out).is_empty());

    // A truncated input file.
    write_input(&path, &good());
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let o = run_prefill(m.path(), &path, &output);
    assert_refused(
        &o,
        &path,
        Some("frames"),
        "truncated or out of bounds: data_offsets [",
        &sc.out,
    );
    // Cut inside the header.
    std::fs::write(&path, &bytes[..20]).unwrap();
    let o = run_prefill(m.path(), &path, &output);
    assert_refused(&o, &path, None, "truncated: the header claims ", &sc.out);

    // An input file that does not exist.
    let nowhere = sc.input.join("nowhere.safetensors");
    let o = run_prefill(m.path(), &nowhere, &output);
    assert_refused(&o, &nowhere, None, "cannot open: ", &sc.out);

    // The inputs are left as they were.
    assert_eq!(entries(&sc.input), ["bad.safetensors"]);
}

#[test]
fn prefill_with_a_broken_model_writes_nothing() {
    let m = model();
    let sc = scratch();
    let input = sc.input.join("in.safetensors");
    write_input(&input, &prefill_input(3, 1));
    let expert = m.path().join("expert.safetensors");
    let bytes = std::fs::read(&expert).unwrap();
    std::fs::write(&expert, &bytes[..bytes.len() / 2]).unwrap();
    let o = run_prefill(m.path(), &input, &sc.out.join("out.safetensors"));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("{}: tensor `expert.", expert.display())),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("end past the data region"),
        "{}",
        stderr(&o)
    );
    assert!(entries(&sc.out).is_empty());
}

#[test]
fn an_unavailable_backend_is_a_clear_error() {
    let m = model();
    let sc = scratch();
    let input = sc.input.join("in.safetensors");
    write_input(&input, &prefill_input(3, 1));
    let output = sc.out.join("out.safetensors");
    // cuda needs a driver, which this machine may lack.
    let mut cases = vec![];
    if !fastslow_kernels_cuda::driver_available() {
        cases.push((
            "cuda",
            1,
            "error: backend: no CUDA driver: libcuda.so.1 could not be loaded",
        ));
    }
    for (backend, code, msg) in cases {
        let o = fastslow(&[
            "prefill",
            "--model",
            s(m.path()),
            "--input",
            s(&input),
            "--output",
            s(&output),
            "--backend",
            backend,
        ]);
        assert_eq!(o.status.code(), Some(code), "{}", stderr(&o));
        assert!(stderr(&o).contains(msg), "{}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
        assert!(entries(&sc.out).is_empty());
        let o = fastslow(&["demo", "--ticks", "3", "--backend", backend]);
        assert_eq!(o.status.code(), Some(code));
        assert!(stderr(&o).contains(msg), "{}", stderr(&o));
        assert!(!stdout(&o).contains("schedule:"), "{}", stdout(&o));
    }
}

// ---------------------------------------------------------------- replay

fn episode(ticks: usize) -> Vec<Input> {
    let speed: Vec<f32> = (0..ticks).map(|t| 3.0 + 0.1 * t as f32).collect();
    let target: Vec<f32> = (0..ticks)
        .flat_map(|t| [20.0 - 0.2 * t as f32, 0.3])
        .collect();
    let control: Vec<f32> = (0..ticks).flat_map(|_| [0.0, 0.5, 0.0]).collect();
    vec![
        ints("instruction", &tokens(8, 21)),
        floats("frames", &[ticks, 4, HIDDEN], &frame_values(ticks, 22)),
        floats("speed", &[ticks], &speed),
        floats("target", &[ticks, 2], &target),
        floats("control", &[ticks, 3], &control),
    ]
}

fn run_replay(model: &Path, ep: &Path, output: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "replay",
        "--model",
        s(model),
        "--episode",
        s(ep),
        "--output",
        s(output),
    ];
    args.extend_from_slice(extra);
    fastslow(&args)
}

#[test]
fn replay_fastslow_and_legacy() {
    let m = model();
    let sc = scratch();
    let ep = sc.input.join("episode.safetensors");
    write_input(&ep, &episode(30));

    let output = sc.out.join("fastslow.safetensors");
    let o = run_replay(m.path(), &ep, &output, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("(fastslow mode, k 4, staleness 0): 30 ticks"),
        "{text}"
    );
    assert!(
        text.contains("schedule: 30 ticks, 30 fresh (100%), 7 appends, 1 rebuilds, 0 recomputes, max staleness 3 ticks"),
        "{text}"
    );
    let out = read_output(&output);
    assert_eq!(
        out.keys().collect::<Vec<_>>(),
        ["appended", "end_prob", "visible_frames", "waypoints"]
    );
    let w = &out["waypoints"];
    assert_eq!((w.dtype, w.shape.as_slice()), (DType::F32, &[30, 5, 2][..]));
    assert!(w.f32s.iter().all(|v| v.is_finite()));
    // The expert runs every tick with a new state: waypoints change each tick.
    for t in 1..30 {
        assert_ne!(
            w.f32s[t * 10..t * 10 + 10],
            w.f32s[(t - 1) * 10..t * 10],
            "tick {t}"
        );
    }
    let v = &out["visible_frames"];
    assert_eq!((v.dtype, v.shape.as_slice()), (DType::I32, &[30][..]));
    let want: Vec<i64> = (0..30).map(|t| t / 4 + 1).collect();
    assert_eq!(v.ints, want);
    let a = &out["appended"];
    assert_eq!((a.dtype, a.shape.as_slice()), (DType::U8, &[30][..]));
    let want: Vec<i64> = (0..30)
        .map(|t| match t {
            0 => 2,
            t if t % 4 == 0 => 1,
            _ => 0,
        })
        .collect();
    assert_eq!(a.ints, want);
    let e = &out["end_prob"];
    assert_eq!((e.dtype, e.shape.as_slice()), (DType::F32, &[30][..]));
    for (t, (p, code)) in e.f32s.iter().zip(&a.ints).enumerate() {
        if *code == 0 {
            assert!(p.is_nan(), "tick {t}: {p}");
        } else {
            assert!((0.0..=0.75).contains(p), "tick {t}: {p}");
        }
    }

    // Legacy: a full recompute on even ticks, the last command replayed on odd ones.
    let legacy = sc.out.join("legacy.safetensors");
    let o = run_replay(m.path(), &ep, &legacy, &["--mode", "legacy"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("schedule: 30 ticks, 15 fresh (50%), 0 appends, 0 rebuilds, 15 recomputes, max staleness 1 ticks"),
        "{}",
        stdout(&o)
    );
    let out = read_output(&legacy);
    let codes: Vec<i64> = (0..30).map(|t| if t % 2 == 0 { 3 } else { 0 }).collect();
    assert_eq!(out["appended"].ints, codes);
    let w = &out["waypoints"].f32s;
    assert_eq!(out["waypoints"].shape, [30, 5, 2]);
    for t in (1..30).step_by(2) {
        assert_eq!(
            w[t * 10..t * 10 + 10],
            w[(t - 1) * 10..t * 10],
            "tick {t} replays"
        );
    }
    for (t, p) in out["end_prob"].f32s.iter().enumerate() {
        assert_eq!(p.is_nan(), t % 2 == 1, "tick {t}: {p}");
    }
    // Recomputes see the cached grid frames plus the current one.
    let vis: Vec<i64> = (0..30)
        .map(|t| {
            let r = t - t % 2;
            r / 4 + 1 + i64::from(r % 4 != 0)
        })
        .collect();
    assert_eq!(out["visible_frames"].ints, vis);

    // Frameskip: the fastslow cache schedule, the expert every second tick.
    let fs = sc.out.join("frameskip.safetensors");
    let o = run_replay(m.path(), &ep, &fs, &["--mode", "frameskip"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = read_output(&fs);
    assert_eq!(out["appended"].ints, want);
    let w = &out["waypoints"].f32s;
    for t in (1..30).step_by(2) {
        assert_eq!(
            w[t * 10..t * 10 + 10],
            w[(t - 1) * 10..t * 10],
            "tick {t} replays"
        );
    }

    assert_eq!(
        entries(&sc.out),
        [
            "fastslow.safetensors",
            "frameskip.safetensors",
            "legacy.safetensors"
        ]
    );
}

#[test]
fn replay_refuses_bad_episodes() {
    let m = model();
    let sc = scratch();
    let ep = sc.input.join("episode.safetensors");
    let output = sc.out.join("out.safetensors");
    let check = |tensors: Vec<Input>, tensor: Option<&str>, problem: &str| {
        write_input(&ep, &tensors);
        let o = run_replay(m.path(), &ep, &output, &[]);
        assert_refused(&o, &ep, tensor, problem, &sc.out);
    };

    // speed of the wrong length.
    let mut t = episode(30);
    t[2] = floats("speed", &[29], &[1.0; 29]);
    check(
        t,
        Some("speed"),
        "shape [29], expected [ticks] (with T = 8, ticks = 30)",
    );

    // target with three columns.
    let mut t = episode(30);
    t[3] = floats("target", &[30, 3], &[0.0; 90]);
    check(t, Some("target"), "shape [30, 3], expected [ticks, 2]");

    // control missing.
    let mut t = episode(30);
    t.remove(4);
    check(t, Some("control"), "missing");

    // NaN speed.
    let mut t = episode(30);
    let mut sp = vec![2.0f32; 30];
    sp[12] = f32::NAN;
    t[2] = floats("speed", &[30], &sp);
    check(t, Some("speed"), "value 12 is NaN");

    // Token past the vocabulary.
    let mut t = episode(30);
    t[0] = ints("instruction", &[1, 600]);
    check(
        t,
        Some("instruction"),
        "token id 600 is outside the vocabulary of 512",
    );

    // An unknown backend is a usage error.
    write_input(&ep, &episode(30));
    let o = run_replay(m.path(), &ep, &output, &["--backend", "tpu"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("invalid value 'tpu'"), "{}", stderr(&o));
    assert!(entries(&sc.out).is_empty());
}

// ---------------------------------------------------------------- demo

#[test]
fn demo_quiet_prints_the_summary() {
    let o = fastslow(&["demo", "--ticks", "20", "--quiet"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.starts_with("fastslow demo on cpu"), "{out}");
    assert!(out.contains("mode fastslow, k 4, 20 ticks"), "{out}");
    let schedule: Vec<&str> = out.lines().filter(|l| l.starts_with("schedule:")).collect();
    assert_eq!(
        schedule,
        ["schedule: 20 ticks, 20 fresh (100%), 4 appends, 1 rebuilds, 0 recomputes, max staleness 3 ticks"],
        "{out}"
    );
    // Quiet: no per-tick table.
    assert!(!out.contains("first waypoint"), "{out}");
    assert!(out.lines().count() < 12, "{out}");
    assert!(out.contains("expert tick"), "{out}");

    let o = fastslow(&["demo", "--ticks", "20", "--quiet", "--mode", "legacy"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("schedule: 20 ticks, 10 fresh (50%), 0 appends, 0 rebuilds, 10 recomputes, max staleness 1 ticks"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn bad_arguments_exit_2() {
    // clap's own usage errors also exit with status 2.
    let o = fastslow(&["prefill", "--model", "x"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--input"), "{}", stderr(&o));
    let o = fastslow(&["demo", "--mode", "turbo"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("turbo"), "{}", stderr(&o));
}

// ---------------------------------------------------------------- bench

/// `bench --against`: both backends load the model, the rounds alternate,
/// the A/B table closes the output and the JSON holds both sides' reports.
#[test]
fn bench_against_times_both_sides_in_alternating_rounds() {
    let sc = scratch();
    let json = sc.out.join("ab.json");
    let mut args: Vec<&str> =
        "bench --preset tiny --history 2 --runs 2 --warmup 1 --non-blocking false \
                               --rounds 2 --against FASTSLOW_CLI_TEST_SETTING=1"
            .split_whitespace()
            .collect();
    args.extend(["--stages", "expert tick", "--json", s(&json)]);
    let o = fastslow(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    let rounds: Vec<&str> = out.lines().filter(|l| l.starts_with("=== round")).collect();
    assert_eq!(
        rounds,
        [
            "=== round 1 of 2, A (as the environment is)",
            "=== round 1 of 2, FASTSLOW_CLI_TEST_SETTING=1",
            "=== round 2 of 2, FASTSLOW_CLI_TEST_SETTING=1",
            "=== round 2 of 2, A (as the environment is)",
        ],
        "{out}"
    );
    assert!(
        out.contains("A/B over 2 rounds, B = FASTSLOW_CLI_TEST_SETTING=1:"),
        "{out}"
    );
    let row = out
        .lines()
        .rev()
        .find(|l| l.starts_with("expert tick"))
        .expect("the A/B row");
    assert_eq!(row.split_whitespace().count(), 7, "{row}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["against"], "FASTSLOW_CLI_TEST_SETTING=1");
    for side in ["a", "b"] {
        assert_eq!(v[side].as_array().map(Vec::len), Some(2), "{side}");
    }
    // A setting that is not VAR=VALUE: refused before anything loads.
    let o = fastslow(&["bench", "--preset", "tiny", "--against", "FASTSLOW_X"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("is not VAR=VALUE"), "{}", stderr(&o));
}

#[test]
fn bench_json_round_trips_into_the_table() {
    let sc = scratch();
    let json = sc.out.join("bench.json");
    let o = fastslow(&[
        "bench",
        "--preset",
        "tiny",
        "--history",
        "2,3",
        "--runs",
        "3",
        "--warmup",
        "1",
        "--json",
        s(&json),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for stage in [
        "prefill / rebuild",
        "legacy full recompute",
        "append (1 frame)",
        "expert tick",
        "expert attention (1 layer)",
        "expert projections qkv (L2)",
        "LMDrive heads",
    ] {
        assert!(
            stdout(&o).contains(stage),
            "{stage} missing:\n{}",
            stdout(&o)
        );
    }
    let o = fastslow(&["bench-table", s(&json)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let table = stdout(&o);
    // 5 stages at each of 2 histories, the heads and the expert's four
    // projections from DRAM and from L2; then the rows of the
    // non-blocking table, one for each the report holds: idle and both sync
    // rows always, an async row only where its slow work was still running
    // when some tick's expert started (on a loaded host an append of the
    // tiny preset can end first in all 3 runs).
    let rows = |prefix: &str| {
        table
            .lines()
            .filter(|l| l.starts_with(prefix) && !l.starts_with("| stage"))
            .count()
    };
    assert_eq!(rows("| ") - rows("| tick"), 19, "{table}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let non_blocking = report["non_blocking"]
        .as_array()
        .expect("non_blocking rows");
    assert_eq!(rows("| tick, "), non_blocking.len(), "{table}");
    for row in [
        "| tick, async, idle |",
        "| tick, sync, with its append |",
        "| tick, sync, with its rebuild |",
    ] {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
    assert!(table.contains("| append (1 frame) | 3 |"), "{table}");
    // The checked-in H100 report parses too.
    let h100 = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/runs/2026-12-14-h100-bench-llama7b.json");
    let o = fastslow(&["bench-table", s(&h100)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("NVIDIA H100"), "{}", stdout(&o));
}

// ------------------------------------------------- inspect --check-values

/// Overwrites value `i` of the F32 tensor `name` of the safetensors file `path`.
fn poison(path: &Path, name: &str, i: usize, v: f32) {
    let begin = SafeTensorsFile::open(path).unwrap().tensors()[name].begin;
    let mut bytes = std::fs::read(path).unwrap();
    let data = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let at = data + begin + 4 * i;
    bytes[at..at + 4].copy_from_slice(&v.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn inspect_check_values_names_every_tensor_with_nan_or_infinity() {
    let m = model();
    // A clean checkpoint passes, and says it looked.
    let o = fastslow(&["inspect", "--check-values", s(m.path())]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("values: all 1075982 parameters finite (no NaN or infinity)"),
        "{}",
        stdout(&o)
    );

    let idx: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(m.path().join("model.safetensors.index.json")).unwrap(),
    )
    .unwrap();
    let up = "model.layers.2.mlp.up_proj.weight";
    let shard = m.path().join(idx["weight_map"][up].as_str().unwrap());
    poison(&shard, up, 17, f32::NAN);
    poison(&shard, up, 40_000, f32::INFINITY);
    let expert = m.path().join("expert.safetensors");
    poison(&expert, "expert.head.2.bias", 1, f32::NEG_INFINITY);

    // Without the flag the values are not read: the checkpoint is valid.
    let o = fastslow(&["inspect", s(m.path())]);
    assert!(o.status.success(), "{}", stderr(&o));

    let o = fastslow(&["inspect", "--check-values", s(m.path())]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(stdout(&o), "", "nothing is printed as valid");
    assert_eq!(
        stderr(&o),
        format!(
            "error: 2 problems found:\n  - {}: tensor `{up}`: non-finite values: 2 of 44032, the first at index 17 (NaN)\n  - {}: tensor `expert.head.2.bias`: non-finite values: 1 of 2, the first at index 1 (-inf)\n",
            shard.display(),
            expert.display()
        )
    );
}

#[test]
fn replay_refuses_a_cache_that_does_not_fit_with_the_numbers() {
    // A config whose position limit lets `--window-cap` ask for 64 TiB of cache.
    let m = model();
    let cp = m.path().join("config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cp).unwrap()).unwrap();
    config["max_position_embeddings"] = (1u64 << 50).into();
    std::fs::write(&cp, config.to_string()).unwrap();
    let sc = scratch();
    let ep = sc.input.join("episode.safetensors");
    write_input(&ep, &episode(4));
    let output = sc.out.join("out.safetensors");
    let o = run_replay(m.path(), &ep, &output, &["--window-cap", "4294967296"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    let positions = 64 + 32 + (1u64 << 34);
    let want = format!(
        "error: the KV cache (2 buffers x 4 layers x 2 kv heads x {positions} positions x 32 head dim x keys and values x 4 bytes) needs {} bytes (64.0 TiB) but cpu",
        positions * 4096
    );
    assert!(err.starts_with(&want), "{want:?} does not start\n{err}");
    assert!(
        err.contains(" bytes free\n") || err.contains(") free\n"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(entries(&sc.out).is_empty(), "{:?}", entries(&sc.out));
    // The cap the config allows runs.
    let o = run_replay(m.path(), &ep, &output, &["--window-cap", "100"]);
    assert!(o.status.success(), "{}", stderr(&o));
}

// ---------------------------------------------------------------- real time

#[test]
fn replay_realtime_paces_the_ticks_and_reports_every_mode() {
    let m = model();
    let sc = scratch();
    let ep = sc.input.join("episode.safetensors");
    write_input(&ep, &episode(24));
    let output = sc.out.join("realtime.safetensors");
    let t0 = std::time::Instant::now();
    let o = run_replay(m.path(), &ep, &output, &["--realtime", "--tick-ms", "20"]);
    let took = t0.elapsed();
    assert!(o.status.success(), "{}", stderr(&o));
    // Three modes of 24 ticks at 20 ms each.
    assert!(took.as_millis() >= 3 * 23 * 20, "{took:?}");
    let text = stdout(&o);
    println!("{text}");
    assert!(text.contains("(async execution, real time)"), "{text}");
    assert!(
        text.contains(
            "real time: ticks paced at 20 ms of wall clock, async execution, deadline budget 50 ms"
        ),
        "{text}"
    );
    for mode in ["fastslow", "legacy", "frameskip"] {
        let row = text
            .lines()
            .find(|l| l.starts_with(&format!("{mode:<10} ")))
            .unwrap_or_else(|| panic!("no {mode} row:\n{text}"));
        // The staleness histogram sums to the ticks.
        let counts: usize = row
            .split_whitespace()
            .filter_map(|w| w.split_once(':'))
            .map(|(_, n)| n.parse::<usize>().unwrap())
            .sum();
        assert_eq!(counts, 24, "{row}");
    }
    assert!(text.contains("telemetry: tick latency median"), "{text}");
    let out = read_output(&output);
    for key in [
        "latency_ms",
        "deadline_missed",
        "fresh",
        "command_age_ms",
        "staleness_ticks",
        "staleness_ms",
        "snapshot_version",
    ] {
        assert_eq!(out[key].shape, [24], "{key}");
    }
    // fastslow: the expert every tick; the cache catches up within a tick
    // of each append at this pace.
    assert!(out["fresh"].ints.iter().all(|&f| f == 1));
    assert!(
        out["staleness_ticks"].ints.iter().all(|&s| s < 8),
        "{:?}",
        out["staleness_ticks"].ints
    );
    assert!(out["waypoints"].f32s.iter().all(|v| v.is_finite()));

    // A bad period is refused.
    let o = run_replay(m.path(), &ep, &output, &["--realtime", "--tick-ms", "0"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--tick-ms 0"), "{}", stderr(&o));
}

#[test]
fn demo_runs_async_with_telemetry() {
    let o = fastslow(&["demo", "--ticks", "30", "--quiet", "--execution", "async"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("mode fastslow, k 4, 30 ticks, async execution"),
        "{out}"
    );
    assert!(
        out.contains("schedule: 30 ticks, 30 fresh (100%), 7 appends, 1 rebuilds"),
        "{out}"
    );
    assert!(out.contains("0 ticks degraded"), "{out}");
}

#[test]
fn bench_reports_the_tick_with_and_without_slow_work_in_flight() {
    let sc = scratch();
    let json = sc.out.join("bench.json");
    let o = fastslow(&[
        "bench",
        "--preset",
        "tiny",
        "--history",
        "3",
        "--runs",
        "4",
        "--warmup",
        "1",
        "--stages",
        "expert tick",
        "--json",
        s(&json),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stdout(&o);
    // The in-flight rows count only ticks whose expert started while the
    // work still ran (almost all of them; a row with none is left out).
    for stage in [
        "tick, async, idle",
        "tick, sync, with its append",
        "tick, sync, with its rebuild",
    ] {
        assert!(text.contains(stage), "{stage} missing:\n{text}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = report["non_blocking"].as_array().unwrap();
    assert!(rows.len() >= 3, "{rows:?}");
    assert!(rows.iter().all(|r| r["history_frames"] == 3));
    // bench-table has them too, each async row with its p99 against idle.
    let o = fastslow(&["bench-table", s(&json)]);
    let table = stdout(&o);
    assert!(table.contains("| tick | median ms |"), "{table}");
    assert!(
        table
            .lines()
            .filter(|l| l.starts_with("| tick, async, ") && !l.contains("idle"))
            .all(|l| l.trim_end().ends_with("% |")),
        "{table}"
    );
    // And it can be skipped.
    let o = fastslow(&[
        "bench",
        "--preset",
        "tiny",
        "--history",
        "3",
        "--runs",
        "2",
        "--warmup",
        "0",
        "--stages",
        "expert tick",
        "--non-blocking",
        "false",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stdout(&o).contains("non-blocking"), "{}", stdout(&o));
}
