//! The bodies of the fuzz targets (`fuzz/fuzz_targets/*.rs`, run with
//! `cargo +nightly fuzz run <target>`), shared with the stable test that
//! replays every file of `fuzz/corpus/<target>/` (`tests/tests/fuzz_corpus.rs`).
//!
//! Each target takes arbitrary bytes, hands them to the parser the engine
//! uses on that kind of file, and checks what a successful parse promises
//! (offsets inside the data, lengths that agree with shapes, values inside
//! the vocabulary, ...). A parser may refuse anything; it may not panic,
//! hang or allocate more than the input justifies.
//!
//! | target | input | parser |
//! |---|---|---|
//! | `safetensors_header` | a whole safetensors file | `SafeTensorsFile::from_bytes` / `parse_bytes` |
//! | `shard_index` | `model.safetensors.index.json` | `TensorStore::from_index`, then `Checkpoint::from_parts` |
//! | `config_json` | `config.json` | `BackboneConfig::from_json`, then `Checkpoint::from_parts` |
//! | `expert_metadata` | the `fastslow.expert` metadata string | `ExpertConfig::from_metadata` via `Checkpoint::from_parts` |
//! | `prefill_input` | a `prefill --input` file | `inputs::read_prefill_input` |
//! | `episode` | a `replay --episode` file | `inputs::read_episode` |
//!
//! The checkpoint parts the index, config and metadata targets validate
//! against are the tiny preset's, held in memory (zeros in F16; values do
//! not matter to validation).

use fastslow::cache::{plan, FrameRef};
use fastslow::checkpoint::{CheckpointParts, ModelConfig, EXPERT_FILE};
use fastslow::cli::inputs::{self, InputFile};
use fastslow::synth::{self, Preset};
use fastslow::Checkpoint;
use fastslow_loader::{
    BackboneConfig, DType, LoadError, SafeTensorsFile, TensorStore, EXPERT_METADATA_KEY,
};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// The body of one fuzz target.
pub type Target = fn(&[u8]);

/// The fuzz targets, by the name of their `fuzz/fuzz_targets/<name>.rs` and
/// `fuzz/corpus/<name>/`.
pub const TARGETS: [(&str, Target); 6] = [
    ("safetensors_header", safetensors_header),
    ("shard_index", shard_index),
    ("config_json", config_json),
    ("expert_metadata", expert_metadata),
    ("prefill_input", prefill_input),
    ("episode", episode),
];

/// `fuzz/corpus/` of this repository.
pub fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus")
}

/// The directory the in-memory checkpoint pretends to live in.
const DIR: &str = "fuzz-checkpoint";

/// Bytes of a safetensors file: `tensors` (name, dtype, shape, data) in
/// order, with `metadata` when given, exactly as the writer lays them out.
pub fn safetensors_bytes(
    metadata: Option<&BTreeMap<String, String>>,
    tensors: &[(String, DType, Vec<usize>, Vec<u8>)],
) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    if let Some(m) = metadata {
        header.insert("__metadata__".into(), json!(m));
    }
    let mut offset = 0;
    for (name, dtype, shape, data) in tensors {
        header.insert(
            name.clone(),
            json!({"dtype": dtype.as_str(), "shape": shape, "data_offsets": [offset, offset + data.len()]}),
        );
        offset += data.len();
    }
    let mut text = serde_json::to_vec(&Value::Object(header)).unwrap();
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    for (_, _, _, data) in tensors {
        out.extend_from_slice(data);
    }
    out
}

/// The tiny preset's tensors, zeros in F16: (backbone, expert).
type Tensors = Vec<(String, DType, Vec<usize>, Vec<u8>)>;

fn tiny_tensors() -> (Tensors, Tensors) {
    let (bb, ex) = synth::plan(&Preset::Tiny.config());
    let zeros = |plans: Vec<synth::TensorPlan>| -> Tensors {
        plans
            .into_iter()
            .map(|p| {
                let n: usize = p.shape.iter().product();
                (p.name, DType::F16, p.shape, vec![0u8; 2 * n])
            })
            .collect()
    };
    (zeros(bb), zeros(ex))
}

/// What the checkpoint targets validate against, built once per process.
struct Fixture {
    /// Two shards of the tiny backbone and one broken file, by file name.
    shards: BTreeMap<String, Arc<[u8]>>,
    /// The whole tiny backbone in one file.
    backbone: Arc<[u8]>,
    /// The expert file with the tiny metadata.
    expert: Arc<[u8]>,
    /// The expert's tensors with metadata left to fill in.
    expert_tensors: Tensors,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let (bb, ex) = tiny_tensors();
        let meta = |extra: Option<String>| {
            let mut m = BTreeMap::from([("format".to_string(), "pt".to_string())]);
            if let Some(e) = extra {
                m.insert(EXPERT_METADATA_KEY.to_string(), e);
            }
            m
        };
        let half = bb.len() / 2;
        let mut shards = BTreeMap::new();
        shards.insert(
            "model-00001-of-00002.safetensors".to_string(),
            Arc::from(safetensors_bytes(Some(&meta(None)), &bb[..half])),
        );
        shards.insert(
            "model-00002-of-00002.safetensors".to_string(),
            Arc::from(safetensors_bytes(Some(&meta(None)), &bb[half..])),
        );
        // A shard cut inside its header.
        let whole = safetensors_bytes(None, &bb[..2]);
        shards.insert("broken.safetensors".to_string(), Arc::from(&whole[..40]));
        let expert_meta = Preset::Tiny.config().expert.to_metadata();
        Fixture {
            shards,
            backbone: Arc::from(safetensors_bytes(Some(&meta(None)), &bb)),
            expert: Arc::from(safetensors_bytes(Some(&meta(Some(expert_meta))), &ex)),
            expert_tensors: ex,
        }
    })
}

fn tiny_config() -> Result<BackboneConfig, LoadError> {
    Ok(Preset::Tiny.config().backbone)
}

fn expert_store() -> Result<TensorStore, LoadError> {
    let dir = Path::new(DIR);
    SafeTensorsFile::from_bytes(&dir.join(EXPERT_FILE), fixture().expert.clone())
        .map(TensorStore::from_file)
}

fn backbone_store() -> Result<TensorStore, LoadError> {
    let path = Path::new(DIR).join("model.safetensors");
    SafeTensorsFile::from_bytes(&path, fixture().backbone.clone()).map(TensorStore::from_file)
}

/// Validates the parts; on success, what the checkpoint promises.
fn check_checkpoint(parts: CheckpointParts) {
    match Checkpoint::from_parts(Path::new(DIR), parts) {
        Ok(ck) => {
            assert!(ck.config.compat_problems(Path::new(EXPERT_FILE)).is_empty());
            let [(bn, _, _), (en, _, _)] = ck.sizes();
            assert!(bn > 0 && en > 0);
        }
        Err(e) => assert_error(&e),
    }
}

/// What every refusal promises: at least one problem, each naming something.
fn assert_error(e: &LoadError) {
    assert!(!e.problems.is_empty());
    for p in &e.problems {
        assert!(!p.message.is_empty());
        assert!(p.file.is_some() || p.tensor.is_some(), "{p}");
    }
    let _ = e.to_string();
}

/// A whole safetensors file.
pub fn safetensors_header(data: &[u8]) {
    let path = Path::new("fuzz.safetensors");
    let header = SafeTensorsFile::parse_bytes(path, data);
    let file = SafeTensorsFile::from_bytes(path, data);
    match (header, file) {
        (Ok(h), Ok(f)) => {
            assert_eq!(&h.tensors, f.tensors());
            assert_eq!(&h.metadata, f.metadata());
            let header_len = u64::from_le_bytes(data[..8].try_into().unwrap()) as usize;
            let data_len = data.len() - 8 - header_len;
            let mut spans = Vec::new();
            for (name, info) in f.tensors() {
                assert!(info.begin <= info.end && info.end <= data_len, "{name}");
                let t = f.get(name).unwrap();
                assert_eq!(t.bytes.len(), t.numel() * t.dtype.size(), "{name}");
                if let Ok(v) = t.to_f32() {
                    assert_eq!(v.len(), t.numel());
                } else if let Ok(v) = t.to_i64() {
                    assert_eq!(v.len(), t.numel());
                }
                if info.end > info.begin {
                    spans.push((info.begin, info.end));
                }
            }
            spans.sort();
            assert!(spans.windows(2).all(|w| w[0].1 <= w[1].0), "overlap");
            // As an input file it is checked, never trusted.
            let store = TensorStore::from_file(f);
            let _ = store.check(&[fastslow_loader::TensorSpec::new("w", &[2, 2])], &|_| {
                false
            });
        }
        (Err(a), Err(b)) => {
            assert_eq!(a, b);
            assert_error(&a);
        }
        (a, b) => panic!("parse_bytes and from_bytes disagree: {a:?} vs {b:?}"),
    }
}

/// `model.safetensors.index.json` over two good shards and a broken one.
pub fn shard_index(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let dir = Path::new(DIR);
    let index = dir.join("model.safetensors.index.json");
    let shards = &fixture().shards;
    let mut opened = Vec::new();
    let store = TensorStore::from_index(&index, text, &mut |path| {
        assert_eq!(path.parent(), Some(dir), "{}", path.display());
        opened.push(path.to_path_buf());
        let name = path.file_name()?.to_str()?;
        let bytes = shards.get(name)?;
        Some(SafeTensorsFile::from_bytes(path, bytes.clone()))
    });
    let mut unique = opened.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), opened.len(), "a shard was opened twice");
    match store {
        Ok(store) => {
            for name in store.names() {
                assert!(store.get(name).is_some(), "{name}");
            }
            check_checkpoint(CheckpointParts {
                config: tiny_config(),
                backbone: Ok(store),
                expert: Some(expert_store()),
            });
        }
        Err(e) => assert_error(&e),
    }
}

/// `config.json` against the tiny backbone and expert.
pub fn config_json(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new(DIR).join("config.json");
    let config = BackboneConfig::from_json(&path, text);
    if let Ok(c) = &config {
        // What the engine writes for a config, it reads back the same.
        let again = serde_json::to_string(&c.to_hf_json("float16")).unwrap();
        assert_eq!(BackboneConfig::from_json(&path, &again).as_ref(), Ok(c));
    }
    check_checkpoint(CheckpointParts {
        config,
        backbone: backbone_store(),
        expert: Some(expert_store()),
    });
}

/// The expert's `fastslow.expert` metadata, in an expert file with the tiny
/// expert's tensors, against the tiny backbone.
pub fn expert_metadata(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let meta = BTreeMap::from([(EXPERT_METADATA_KEY.to_string(), text.to_string())]);
    let bytes = safetensors_bytes(Some(&meta), &fixture().expert_tensors);
    let path = Path::new(DIR).join(EXPERT_FILE);
    let expert = SafeTensorsFile::from_bytes(&path, bytes).map(TensorStore::from_file);
    check_checkpoint(CheckpointParts {
        config: tiny_config(),
        backbone: backbone_store(),
        expert: Some(expert),
    });
}

/// The geometry the input files are read against: the tiny preset narrowed
/// to hidden 8, so that a frame is 32 values and a few-kilobyte input holds
/// many (the readers use only `hidden_size`, `n_visual`, `n_waypoints` and
/// `vocab_size`).
pub fn input_config() -> ModelConfig {
    let mut c = Preset::Tiny.config();
    c.backbone.hidden_size = 8;
    c
}

/// A `prefill --input` file.
pub fn prefill_input(data: &[u8]) {
    let c = input_config();
    let path = Path::new("fuzz-prefill.safetensors");
    let read = InputFile::from_bytes(path, data).and_then(|f| inputs::read_prefill_input(f, &c));
    let input = match read {
        Ok(input) => input,
        Err(e) => return assert_error(&e),
    };
    let per_frame = c.expert.n_visual * c.backbone.hidden_size;
    let vocab = c.backbone.vocab_size as u32;
    assert!(!input.instruction.is_empty());
    assert!(input.instruction.iter().all(|&t| t < vocab));
    assert_eq!(input.frames.len() % per_frame, 0);
    assert!(input.frames.iter().all(|v| v.is_finite()));
    let n_frames = input.frames.len() / per_frame;
    if let Some((tokens, at)) = &input.notice {
        assert!(*at <= n_frames);
        assert!(tokens.iter().all(|&t| t < vocab));
    }
    // What `prefill` does next with it.
    let refs: Vec<FrameRef<'_>> = input
        .frames
        .chunks_exact(per_frame)
        .enumerate()
        .map(|(i, t)| FrameRef {
            tick: i as u64,
            tokens: t,
        })
        .collect();
    let (pieces, layout) = plan(
        &input.instruction,
        &refs,
        input.notice.as_ref().map(|(t, i)| (t.as_slice(), *i)),
        c.expert.n_visual,
    );
    let notice_len = input.notice.as_ref().map_or(0, |(t, _)| t.len());
    assert_eq!(
        layout.len(),
        input.instruction.len() + notice_len + n_frames * c.expert.n_visual
    );
    assert_eq!(layout.frames(), n_frames);
    assert!(pieces.len() <= 2 + n_frames);
}

/// A `replay --episode` file.
pub fn episode(data: &[u8]) {
    let c = input_config();
    let path = Path::new("fuzz-episode.safetensors");
    let read = InputFile::from_bytes(path, data).and_then(|f| inputs::read_episode(f, &c));
    let ep = match read {
        Ok(ep) => ep,
        Err(e) => return assert_error(&e),
    };
    let ticks = ep.ticks();
    let per_frame = c.expert.n_visual * c.backbone.hidden_size;
    assert_eq!(ep.frames.len(), ticks * per_frame);
    assert_eq!(ep.target.len(), 2 * ticks);
    assert_eq!(ep.control.len(), 3 * ticks);
    if let Some(p) = &ep.prev_waypoints {
        assert_eq!(p.len(), 2 * c.expert.n_waypoints * ticks);
    }
    let vocab = c.backbone.vocab_size as u32;
    assert!(ep.instruction.iter().all(|&t| t < vocab));
    for v in [&ep.frames, &ep.speed, &ep.target, &ep.control] {
        assert!(v.iter().all(|x| x.is_finite()));
    }
}

/// Small valid and near-valid inputs of every target: the seed corpus
/// (`fuzz/corpus/<target>/seed-*`, written by the ignored test
/// `fuzz_corpus::write_seed_corpus`).
pub fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut add = |target: &'static str, name: &str, bytes: Vec<u8>| {
        out.push((target, format!("seed-{name}"), bytes));
    };
    let f32s = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let f16s = |v: &[f32]| -> Vec<u8> {
        v.iter()
            .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
            .collect()
    };
    let i32s = |v: &[i32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let t = |name: &str, dtype: DType, shape: &[usize], data: Vec<u8>| {
        (name.to_string(), dtype, shape.to_vec(), data)
    };

    // safetensors_header
    let meta = BTreeMap::from([("format".to_string(), "pt".to_string())]);
    add(
        "safetensors_header",
        "mixed",
        safetensors_bytes(
            Some(&meta),
            &[
                t("a", DType::F32, &[2, 2], f32s(&[1.0, -2.0, 3.5, 0.0])),
                t("b", DType::F16, &[3], f16s(&[1.0, 2.0, 3.0])),
                t("c", DType::BF16, &[1], vec![0x80, 0x3f]),
                t("d", DType::I32, &[2], i32s(&[7, -1])),
                t("e", DType::U8, &[0, 4], vec![]),
                t("f", DType::I64, &[1], 5i64.to_le_bytes().to_vec()),
            ],
        ),
    );
    add(
        "safetensors_header",
        "bare",
        safetensors_bytes(None, &[t("w", DType::F32, &[2, 2], f32s(&[0.0; 4]))]),
    );
    let mut overlap = br#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F16","shape":[4],"data_offsets":[4,12]}}"#.to_vec();
    let mut file = (overlap.len() as u64).to_le_bytes().to_vec();
    file.append(&mut overlap);
    file.extend_from_slice(&[0u8; 12]);
    add("safetensors_header", "overlap", file);
    let mut huge =
        br#"{"w":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,4]}}"#.to_vec();
    let mut file = (huge.len() as u64).to_le_bytes().to_vec();
    file.append(&mut huge);
    file.extend_from_slice(&[0u8; 4]);
    add("safetensors_header", "huge-shape", file);

    // shard_index
    let (bb, _) = tiny_tensors();
    let half = bb.len() / 2;
    let mut map = serde_json::Map::new();
    for (i, (name, _, _, _)) in bb.iter().enumerate() {
        let shard = if i < half { 1 } else { 2 };
        map.insert(
            name.clone(),
            format!("model-0000{shard}-of-00002.safetensors").into(),
        );
    }
    let index = json!({"metadata": {"total_size": 1}, "weight_map": map});
    add(
        "shard_index",
        "tiny",
        serde_json::to_vec_pretty(&index).unwrap(),
    );
    let mut broken = index.clone();
    broken["weight_map"]["model.norm.weight"] = "broken.safetensors".into();
    broken["weight_map"]["model.ghost.weight"] = "absent.safetensors".into();
    add(
        "shard_index",
        "broken",
        serde_json::to_vec_pretty(&broken).unwrap(),
    );
    add(
        "shard_index",
        "twice",
        br#"{"weight_map": {"model.norm.weight": "model-00001-of-00002.safetensors", "model.norm.weight": "model-00002-of-00002.safetensors", "x": "../up.safetensors"}}"#.to_vec(),
    );

    // config_json
    let tiny = Preset::Tiny.config();
    add(
        "config_json",
        "tiny",
        serde_json::to_vec_pretty(&tiny.backbone.to_hf_json("float16")).unwrap(),
    );
    add(
        "config_json",
        "llama7b-rope",
        serde_json::to_vec_pretty(&json!({
            "hidden_size": 4096, "intermediate_size": 11008, "num_hidden_layers": 32,
            "num_attention_heads": 32, "vocab_size": 32000, "rms_norm_eps": 1e-5,
            "rope_scaling": {"type": "linear", "factor": 2.0},
            "rope_parameters": {"rope_type": "default", "rope_theta": 500000.0}
        }))
        .unwrap(),
    );
    add(
        "config_json",
        "absurd",
        br#"{"hidden_size": 1, "intermediate_size": 1, "num_hidden_layers": 1000000000000, "num_attention_heads": 1, "head_dim": 2, "vocab_size": 1e300}"#.to_vec(),
    );

    // expert_metadata
    add(
        "expert_metadata",
        "tiny",
        tiny.expert.to_metadata().into_bytes(),
    );
    add(
        "expert_metadata",
        "llama7b",
        Preset::Llama7b.config().expert.to_metadata().into_bytes(),
    );
    add(
        "expert_metadata",
        "absurd",
        br#"{"layers": 100000000000000, "d_model": 64, "d_ff": 172, "heads": 4, "kv_heads": 2, "head_dim": 32, "n_waypoints": 5, "n_visual": 4, "state_dim": 16, "rms_norm_eps": 1e-6}"#.to_vec(),
    );

    // prefill_input and episode, in the narrowed geometry (a frame is 4 x 8).
    let c = input_config();
    let (nv, h) = (c.expert.n_visual, c.backbone.hidden_size);
    let frames = |n: usize| -> Vec<f32> { (0..n * nv * h).map(|i| (i % 7) as f32 - 3.0).collect() };
    add(
        "prefill_input",
        "plain",
        safetensors_bytes(
            None,
            &[
                t("instruction", DType::I32, &[3], i32s(&[1, 5, 9])),
                t("frames", DType::F16, &[2, nv, h], f16s(&frames(2))),
            ],
        ),
    );
    add(
        "prefill_input",
        "notice",
        safetensors_bytes(
            None,
            &[
                t("instruction", DType::I32, &[2], i32s(&[1, 511])),
                t("frames", DType::F32, &[3, nv, h], f32s(&frames(3))),
                t("notice", DType::I32, &[2], i32s(&[4, 4])),
                t("notice_frame", DType::I32, &[1], i32s(&[2])),
            ],
        ),
    );
    add(
        "prefill_input",
        "bad",
        safetensors_bytes(
            None,
            &[
                t(
                    "instruction",
                    DType::I64,
                    &[1],
                    600i64.to_le_bytes().to_vec(),
                ),
                t(
                    "frames",
                    DType::BF16,
                    &[1, nv, h + 1],
                    vec![0; 2 * nv * (h + 1)],
                ),
                t("notice", DType::I32, &[1], i32s(&[-1])),
            ],
        ),
    );
    let ticks = 3;
    add(
        "episode",
        "teacher",
        safetensors_bytes(
            None,
            &[
                t("instruction", DType::I32, &[2], i32s(&[1, 7])),
                t("frames", DType::F16, &[ticks, nv, h], f16s(&frames(ticks))),
                t("speed", DType::F32, &[ticks], f32s(&[1.0, 2.0, 3.0])),
                t("target", DType::F32, &[ticks, 2], f32s(&[10.0; 6])),
                t("control", DType::F16, &[ticks, 3], f16s(&[0.5; 9])),
                t(
                    "prev_waypoints",
                    DType::F32,
                    &[ticks, 5, 2],
                    f32s(&[0.25; 30]),
                ),
            ],
        ),
    );
    add(
        "episode",
        "bad",
        safetensors_bytes(
            None,
            &[
                t("instruction", DType::F32, &[1], f32s(&[1.0])),
                t("frames", DType::F32, &[2, nv, h], f32s(&frames(2))),
                t("speed", DType::F32, &[3], f32s(&[f32::NAN, 1.0, 2.0])),
                t("target", DType::F32, &[2, 3], f32s(&[0.0; 6])),
            ],
        ),
    );
    out
}
