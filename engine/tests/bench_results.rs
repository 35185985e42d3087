//! `fastslow bench --out DIR` and `fastslow bench-plot`: the bench on the
//! tiny preset on the CPU through the library writes `results.json` with
//! every field, and both figures as SVG and as valid PNG (signature, chunk
//! CRCs, the zlib stream's Adler-32, the decoded size); the CLI writes and
//! redraws the same files; `demo --model` and `replay` print their start-up
//! time by phase. No timing is asserted.

mod common;
use common::{fastslow, s, stderr, stdout};
use fastslow::bench::{self, BenchConfig};
use fastslow::figures;
use fastslow::synth::{self, Preset, Rng};
use fastslow::{CpuBackend, Model};
use fastslow_loader::{write_safetensors, DType, TensorHeader};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

// ------------------------------------------------------------ PNG check

/// CRC-32 bit by bit (independent of the encoder's table).
fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 == 1 {
                (c >> 1) ^ 0xedb8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn adler32(data: &[u8]) -> u32 {
    let (mut a, mut b) = (1u64, 0u64);
    for &x in data {
        a = (a + x as u64) % 65521;
        b = (b + a) % 65521;
    }
    ((b << 16) | a) as u32
}

fn be32(b: &[u8]) -> u32 {
    u32::from_be_bytes(b[..4].try_into().unwrap())
}

/// Checks a PNG file chunk by chunk and decodes its image data; returns
/// `(width, height, colour type)`.
fn check_png(path: &Path) -> (u32, u32, u8) {
    let d = std::fs::read(path).unwrap();
    let name = path.display();
    assert_eq!(
        &d[..8],
        &[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a],
        "{name}: signature"
    );
    let mut i = 8;
    let mut kinds = Vec::new();
    let (mut ihdr, mut plte, mut idat) = (Vec::new(), Vec::new(), Vec::new());
    while i < d.len() {
        let len = be32(&d[i..]) as usize;
        let kind: [u8; 4] = d[i + 4..i + 8].try_into().unwrap();
        let data = &d[i + 8..i + 8 + len];
        let crc = be32(&d[i + 8 + len..]);
        assert_eq!(
            crc,
            crc32(&d[i + 4..i + 8 + len]),
            "{name}: CRC of chunk {}",
            String::from_utf8_lossy(&kind)
        );
        match &kind {
            b"IHDR" => ihdr = data.to_vec(),
            b"PLTE" => plte = data.to_vec(),
            b"IDAT" => idat.extend_from_slice(data),
            _ => {}
        }
        kinds.push(kind);
        i += 12 + len;
    }
    assert_eq!(i, d.len(), "{name}: trailing bytes");
    assert_eq!(kinds.first(), Some(b"IHDR"), "{name}");
    assert_eq!(kinds.last(), Some(b"IEND"), "{name}");
    assert_eq!(ihdr.len(), 13);
    let (w, h) = (be32(&ihdr), be32(&ihdr[4..]));
    let (depth, ctype) = (ihdr[8], ihdr[9]);
    assert_eq!(depth, 8, "{name}: bit depth");
    assert!(ctype == 2 || ctype == 3, "{name}: colour type {ctype}");
    assert_eq!(&ihdr[10..], &[0, 0, 0], "{name}: methods, interlace");
    if ctype == 3 {
        assert!(
            !plte.is_empty() && plte.len() % 3 == 0 && plte.len() <= 768,
            "{name}"
        );
    }

    // zlib: header, stored deflate blocks, Adler-32 of the decoded data.
    assert_eq!(idat[0] & 0x0f, 8, "{name}: deflate");
    assert_eq!(
        (idat[0] as u32 * 256 + idat[1] as u32) % 31,
        0,
        "{name}: FCHECK"
    );
    assert_eq!(idat[1] & 0x20, 0, "{name}: no preset dictionary");
    let mut p = 2;
    let mut raw = Vec::new();
    loop {
        let header = idat[p];
        assert_eq!(header >> 1 & 3, 0, "{name}: a stored block");
        let len = u16::from_le_bytes([idat[p + 1], idat[p + 2]]);
        let nlen = u16::from_le_bytes([idat[p + 3], idat[p + 4]]);
        assert_eq!(len, !nlen, "{name}: LEN and NLEN");
        raw.extend_from_slice(&idat[p + 5..p + 5 + len as usize]);
        p += 5 + len as usize;
        if header & 1 == 1 {
            break;
        }
    }
    assert_eq!(be32(&idat[p..]), adler32(&raw), "{name}: Adler-32");
    assert_eq!(p + 4, idat.len(), "{name}: bytes after the zlib stream");
    let bpp = if ctype == 3 { 1 } else { 3 };
    assert_eq!(
        raw.len(),
        h as usize * (1 + w as usize * bpp),
        "{name}: decoded size"
    );
    let colours = plte.len() / 3;
    for row in raw.chunks(1 + w as usize * bpp) {
        assert!(row[0] <= 4, "{name}: filter type {}", row[0]);
        if ctype == 3 {
            assert!(row[1..].iter().all(|&ix| (ix as usize) < colours), "{name}");
        }
    }
    (w, h, ctype)
}

fn check_figures(dir: &Path) {
    for name in figures::FIGURES {
        let svg = std::fs::read_to_string(dir.join(format!("{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg xmlns"), "{name}.svg");
        assert!(svg.trim_end().ends_with("</svg>"), "{name}.svg");
        let (w, h, _) = check_png(&dir.join(format!("{name}.png")));
        assert!(
            svg.contains(&format!(r#"width="{w}" height="{h}""#)),
            "{name}: the SVG and the PNG have one size"
        );
    }
}

// ------------------------------------------------------------ tests

#[test]
fn library_bench_writes_results_json_and_valid_plots() {
    let cfg = Preset::Tiny.config();
    let w = synth::in_memory(&cfg, 0, DType::F16);
    let model = Model::load(CpuBackend, &w, &cfg).unwrap();
    let bc = BenchConfig {
        histories: vec![2, 3],
        instruction_tokens: 8,
        warmup: 1,
        runs: 2,
        stages: vec![],
    };
    let mut report = bench::run(&model, &bc).unwrap();
    report
        .stamp("fastslow bench --preset tiny --history 2,3 --runs 2")
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let written = figures::write_results(&report, &out).unwrap();
    assert_eq!(written.len(), 5, "{written:?}");

    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    for key in ["backend", "card", "driver", "date_utc", "host", "command"] {
        assert!(json[key].is_string(), "{key}: {}", json[key]);
    }
    for key in ["backend", "card", "date_utc", "host"] {
        assert!(!json[key].as_str().unwrap().is_empty(), "{key} is empty");
    }
    let date = json["date_utc"].as_str().unwrap();
    assert_eq!(date.len(), 20, "{date}");
    assert!(date.ends_with('Z') && date.as_bytes()[10] == b'T', "{date}");
    assert_eq!(
        json["command"],
        "fastslow bench --preset tiny --history 2,3 --runs 2"
    );
    for key in ["copy_gbps", "matrix_tflops", "instruction_tokens"] {
        assert!(json[key].is_number(), "{key}");
    }
    let stages = json["stages"].as_array().unwrap();
    // Five stages at each of two histories, the heads, and the expert's
    // four projections from DRAM and from L2.
    assert_eq!(stages.len(), 19);
    for st in stages {
        for key in [
            "stage",
            "history_frames",
            "bytes_floor_ms",
            "flops_floor_ms",
            "ratio",
        ] {
            assert!(!st[key].is_null(), "{key} in {st}");
        }
        for key in ["median_ms", "p90_ms", "p99_ms", "runs"] {
            assert!(st["timing"][key].is_number(), "timing.{key} in {st}");
        }
        assert_eq!(st["timing"]["runs"], 2);
        for key in ["bytes", "flops"] {
            assert!(st["cost"][key].is_number(), "cost.{key} in {st}");
        }
    }
    for stage in bench::STAGES {
        // A stage's rows are named for it (the projections' by it and the matrix).
        assert!(
            stages
                .iter()
                .any(|s| s["stage"].as_str().unwrap().starts_with(stage)),
            "{stage}"
        );
    }
    let schedules = json["schedules"].as_array().unwrap();
    let modes: Vec<&str> = schedules
        .iter()
        .map(|m| m["mode"].as_str().unwrap())
        .collect();
    assert_eq!(modes, ["fastslow", "legacy", "frameskip"]);
    for m in schedules {
        for key in ["k", "replay_period", "first_agent_tick"] {
            assert!(m[key].is_number(), "{key}");
        }
        let ticks = m["ticks"].as_array().unwrap();
        assert_eq!(ticks.len(), figures::TIMELINE_TICKS);
        for t in ticks {
            assert!(t["tick"].is_number() && t["slow"].is_string());
            assert!(t["expert"].is_boolean() && t["fresh"].is_boolean());
        }
    }
    // It reads back as a report.
    let back: bench::Report =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(back.stages.len(), 19);
    assert_eq!(back.schedules, report.schedules);

    check_figures(&out);
    let svg = std::fs::read_to_string(out.join("latency_vs_history.svg")).unwrap();
    assert!(svg.contains("50 ms tick budget"), "the budget is drawn");
    assert!(svg.contains("legacy: full recompute"), "{svg}");
    let svg = std::fs::read_to_string(out.join("timeline.svg")).unwrap();
    for mode in ["fastslow", "legacy", "frameskip", "replay", "fresh"] {
        assert!(svg.contains(&format!(">{mode}<")), "{mode} missing");
    }
    // The timeline uses the longest history at most 40 frames.
    assert!(svg.contains("stage medians at 3 frames"));
}

#[test]
fn cli_bench_out_and_bench_plot() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let json = dir.path().join("bench.json");
    let o = fastslow(&[
        "bench",
        "--preset",
        "tiny",
        "--history",
        "2",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--stages",
        "append,expert tick,legacy,LMDrive",
        "--out",
        s(&out),
        "--json",
        s(&json),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("results.json"), "{}", stdout(&o));
    check_figures(&out);
    // --json writes the same report.
    let a: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let b: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(a, b);
    let command = a["command"].as_str().unwrap();
    assert!(
        command.contains("bench --preset tiny --history 2"),
        "{command}"
    );
    assert!(
        command.contains("'append,expert tick,legacy,LMDrive'"),
        "{command}"
    );

    // bench-plot draws the same figures from the JSON alone.
    let again = dir.path().join("again");
    let o = fastslow(&[
        "bench-plot",
        s(&out.join("results.json")),
        "--out",
        s(&again),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    check_figures(&again);
    for name in figures::FIGURES {
        for ext in ["svg", "png"] {
            let f = format!("{name}.{ext}");
            assert_eq!(
                std::fs::read(out.join(&f)).unwrap(),
                std::fs::read(again.join(&f)).unwrap(),
                "{f} differs when redrawn"
            );
        }
    }
    assert!(!again.join("results.json").exists());

    // A report from before the new fields (the checked-in H100 run) plots too.
    let h100 = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/runs/2026-12-14-h100-bench-llama7b.json");
    let old = dir.path().join("h100");
    let o = fastslow(&["bench-plot", s(&h100), "--out", s(&old)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    check_figures(&old);
    let svg = std::fs::read_to_string(old.join("timeline.svg")).unwrap();
    assert!(svg.contains("at 40 frames"), "the 40-frame medians");

    // Not a report: exit 2, nothing written.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{}").unwrap();
    let none = dir.path().join("none");
    let o = fastslow(&["bench-plot", s(&bad), "--out", s(&none)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("not a bench report"), "{}", stderr(&o));
    assert!(!none.exists());
}

/// A short episode for the tiny preset.
fn write_episode(path: &Path, ticks: usize) {
    let hidden = Preset::Tiny.config().backbone.hidden_size;
    let f32s = |v: Vec<f32>| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let instruction: Vec<u8> = [1i32, 5, 9, 13]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let tensors = [
        (
            TensorHeader::new("instruction", DType::I32, &[4]),
            instruction,
        ),
        (
            TensorHeader::new("frames", DType::F32, &[ticks, 4, hidden]),
            f32s(Rng::new(3).vec(ticks * 4 * hidden, 1.0)),
        ),
        (
            TensorHeader::new("speed", DType::F32, &[ticks]),
            f32s(vec![3.0; ticks]),
        ),
        (
            TensorHeader::new("target", DType::F32, &[ticks, 2]),
            f32s(vec![10.0; 2 * ticks]),
        ),
        (
            TensorHeader::new("control", DType::F32, &[ticks, 3]),
            f32s(vec![0.0; 3 * ticks]),
        ),
    ];
    let refs: Vec<(TensorHeader, &[u8])> = tensors
        .iter()
        .map(|(h, b)| (h.clone(), b.as_slice()))
        .collect();
    write_safetensors(path, &BTreeMap::new(), &refs).unwrap();
}

#[test]
fn demo_and_replay_print_the_time_to_the_first_tick() {
    let m = tempfile::tempdir().unwrap();
    synth::write_checkpoint(m.path(), &Preset::Tiny.config(), 5, DType::F16).unwrap();
    let startup = |out: &str| -> String {
        let lines: Vec<&str> = out.lines().filter(|l| l.starts_with("startup: ")).collect();
        assert_eq!(lines.len(), 1, "{out}");
        lines[0].to_string()
    };

    let o = fastslow(&["demo", "--model", s(m.path()), "--ticks", "3", "--quiet"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("checkpoint "), "{}", stdout(&o));
    let line = startup(&stdout(&o));
    for phase in [
        "s from process start to the first tick's command: ",
        "start + backend open ",
        "memory map + validation ",
        "upload (",
        "B/s) ",
        "agent setup ",
        "first tick ",
    ] {
        assert!(line.contains(phase), "{phase:?} missing: {line}");
    }

    // Without --model: the in-memory weights instead of the checkpoint.
    let o = fastslow(&["demo", "--ticks", "2", "--quiet"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let line = startup(&stdout(&o));
    assert!(line.contains("random weights built in memory "), "{line}");
    assert!(!line.contains("memory map"), "{line}");

    let io = tempfile::tempdir().unwrap();
    let ep = io.path().join("episode.safetensors");
    write_episode(&ep, 5);
    let o = fastslow(&[
        "replay",
        "--model",
        s(m.path()),
        "--episode",
        s(&ep),
        "--output",
        s(&io.path().join("out.safetensors")),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let line = startup(&stdout(&o));
    for phase in [
        "memory map + validation ",
        "episode read + validation ",
        "upload (",
        "first tick ",
    ] {
        assert!(line.contains(phase), "{phase:?} missing: {line}");
    }
}
