//! Broken checkpoints: a valid tiny checkpoint from `synth`, then copies
//! with one thing wrong each. `Checkpoint::open` must report the exact
//! problems, naming the file (and the tensor), all of them at once, and must
//! never panic.

use fastslow::checkpoint::{WeightSource, BACKBONE_STEM, CONFIG_FILE, EXPERT_FILE};
use fastslow::synth::{self, Preset};
use fastslow::{Checkpoint, ModelConfig};
use fastslow_loader::{
    write_safetensors, DType, LoadError, Problem, SafeTensorsFile, TensorHeader,
    EXPERT_METADATA_KEY,
};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

// ---------------------------------------------------------------- helpers

fn tiny() -> ModelConfig {
    Preset::Tiny.config()
}

/// A fresh, valid tiny checkpoint.
fn checkpoint(dtype: DType) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    synth::write_checkpoint(d.path(), &tiny(), 3, dtype).unwrap();
    d
}

fn open_err(dir: &Path) -> LoadError {
    match Checkpoint::open(dir) {
        Ok(ck) => panic!("{} opened: {:?}", dir.display(), ck.config),
        Err(e) => e,
    }
}

fn index_path(dir: &Path) -> PathBuf {
    dir.join(format!("{BACKBONE_STEM}.safetensors.index.json"))
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn write_json(p: &Path, v: &Value) {
    std::fs::write(p, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// The shard files, sorted by name.
fn shards(dir: &Path) -> Vec<PathBuf> {
    let idx = read_json(&index_path(dir));
    let mut names: Vec<String> = idx["weight_map"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    names.sort();
    names.dedup();
    names.into_iter().map(|n| dir.join(n)).collect()
}

/// The shard the index assigns `tensor` to.
fn shard_of(dir: &Path, tensor: &str) -> PathBuf {
    let idx = read_json(&index_path(dir));
    dir.join(idx["weight_map"][tensor].as_str().unwrap())
}

type Tensors = Vec<(TensorHeader, Vec<u8>)>;

/// Everything a safetensors file holds, owned.
fn read_st(p: &Path) -> (BTreeMap<String, String>, Tensors) {
    let f = SafeTensorsFile::open(p).unwrap();
    let tensors = f
        .tensors()
        .keys()
        .map(|name| {
            let t = f.get(name).unwrap();
            (
                TensorHeader::new(name.clone(), t.dtype, t.shape),
                t.bytes.to_vec(),
            )
        })
        .collect();
    (f.metadata().clone(), tensors)
}

fn write_st(p: &Path, meta: &BTreeMap<String, String>, tensors: &Tensors) {
    let refs: Vec<(TensorHeader, &[u8])> = tensors
        .iter()
        .map(|(h, b)| (h.clone(), b.as_slice()))
        .collect();
    write_safetensors(p, meta, &refs).unwrap();
}

/// Adds `name` to `shard` and to the index.
fn add_backbone_tensor(dir: &Path, shard: &Path, name: &str, shape: &[usize]) {
    let (meta, mut t) = read_st(shard);
    let n: usize = shape.iter().product();
    t.push((TensorHeader::new(name, DType::F32, shape), vec![0u8; n * 4]));
    write_st(shard, &meta, &t);
    let mut idx = read_json(&index_path(dir));
    idx["weight_map"][name] = shard.file_name().unwrap().to_str().unwrap().into();
    write_json(&index_path(dir), &idx);
}

fn problems_on<'a>(err: &'a LoadError, needle: &str) -> Vec<&'a Problem> {
    err.problems
        .iter()
        .filter(|p| p.message.contains(needle))
        .collect()
}

/// Asserts exactly one problem contains `needle`, about `file` and `tensor`,
/// and that the error's Display names them.
fn assert_problem(err: &LoadError, file: &Path, tensor: Option<&str>, needle: &str) {
    let hits: Vec<&Problem> = err
        .problems
        .iter()
        .filter(|p| {
            p.message.contains(needle)
                && p.tensor.as_deref() == tensor
                && p.file.as_deref() == Some(file)
        })
        .collect();
    assert_eq!(
        hits.len(),
        1,
        "expected one problem {needle:?} on {} / {tensor:?}, got:\n{err}",
        file.display()
    );
    let shown = err.to_string();
    let line = match tensor {
        Some(t) => format!("{}: tensor `{t}`: ", file.display()),
        None => format!("{}: ", file.display()),
    };
    assert!(
        shown.contains(&format!("{line}{}", hits[0].message)),
        "{shown}"
    );
}

// ------------------------------------------------------------ the good one

#[test]
fn a_synthetic_checkpoint_opens() {
    let d = checkpoint(DType::F32);
    let ck = Checkpoint::open(d.path()).unwrap();
    assert_eq!(ck.config, tiny());
    assert_eq!(ck.names.prefix, "model.");
    assert!(ck.backbone.files().len() >= 2, "synth writes shards");
    assert_eq!(ck.backbone.len(), 1 + 4 * 9 + 1 + 8);
    assert_eq!(ck.expert.len(), 8 + 4 * 9 + 5);
    let [(bn, bp, bb), (en, ep, eb)] = ck.sizes();
    assert_eq!((bn, en), (46, 49));
    assert_eq!((bb, eb), (4 * bp, 4 * ep));
    // embed + 4 layers + norm + heads (0.826M, as `inspect` says).
    let per_layer = 128 + 128 * 128 + 2 * 64 * 128 + 128 * 128 + 128 + 3 * 344 * 128;
    let heads = (128 * 128 + 128 + 10 * 128 + 10) + (128 * 128 + 128 + 2 * 128 + 2);
    assert_eq!(bp, 512 * 128 + 4 * per_layer + 128 + heads);
    assert_eq!(bp, 826_252);
    assert_eq!(ck.dtype_counts(), BTreeMap::from([(DType::F32, 95)]));
}

// ------------------------------------------------------------ the shards

#[test]
fn absent_shard() {
    let d = checkpoint(DType::F32);
    let s = shards(d.path())[1].clone();
    std::fs::remove_file(&s).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(
        &err,
        &s,
        None,
        &format!(
            "shard named by {} is absent",
            index_path(d.path()).display()
        ),
    );
}

#[test]
fn truncated_shard() {
    let d = checkpoint(DType::F32);
    let s = shards(d.path())[0].clone();
    let full = std::fs::read(&s).unwrap();
    std::fs::write(&s, &full[..full.len() / 2]).unwrap();
    let err = open_err(d.path());
    assert!(!err.problems.is_empty());
    for p in &err.problems {
        assert_eq!(p.file.as_deref(), Some(&*s), "{p}");
        assert!(p.tensor.is_some(), "{p}");
        assert!(
            p.message
                .starts_with("truncated or out of bounds: data_offsets ["),
            "{p}"
        );
    }
    let data_len = full.len() / 2 - 8 - u64::from_le_bytes(full[..8].try_into().unwrap()) as usize;
    assert!(err
        .to_string()
        .contains(&format!("end past the data region of {data_len} bytes")));

    // Cut inside the length prefix.
    std::fs::write(&s, &full[..5]).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(
        &err,
        &s,
        None,
        "truncated: the file is 5 bytes, shorter than the 8-byte header length",
    );

    // Cut inside the header.
    std::fs::write(&s, &full[..40]).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(&err, &s, None, "truncated: the header claims ");
}

#[test]
fn corrupt_shard_header() {
    let d = checkpoint(DType::F32);
    let s = shards(d.path())[1].clone();
    let mut bytes = std::fs::read(&s).unwrap();
    bytes[8..16].copy_from_slice(b"not json");
    std::fs::write(&s, &bytes).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(&err, &s, None, "bad header: not valid JSON (");

    // A header length beyond the limit.
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&s, &bytes).unwrap();
    let err = open_err(d.path());
    assert_problem(
        &err,
        &s,
        None,
        &format!("bad header: it claims {} bytes", u64::MAX),
    );
}

#[test]
fn corrupt_index() {
    let d = checkpoint(DType::F32);
    let idx = index_path(d.path());
    std::fs::write(&idx, "{\"weight_map\": ").unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(&err, &idx, None, "bad index: not valid JSON (");
}

#[test]
fn index_and_shards_disagree() {
    let d = checkpoint(DType::F32);
    let idx = index_path(d.path());
    let mut v = read_json(&idx);
    let norm_shard = shard_of(d.path(), "model.norm.weight");
    v["weight_map"]
        .as_object_mut()
        .unwrap()
        .remove("model.norm.weight");
    v["weight_map"]["model.ghost.weight"] =
        norm_shard.file_name().unwrap().to_str().unwrap().into();
    write_json(&idx, &v);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 2, "{err}");
    assert_problem(
        &err,
        &norm_shard,
        Some("model.norm.weight"),
        &format!("in this shard but not named by {}", idx.display()),
    );
    assert_problem(
        &err,
        &norm_shard,
        Some("model.ghost.weight"),
        &format!("named by {} but not in this shard", idx.display()),
    );
}

// ------------------------------------------------------------ the expert

#[test]
fn absent_expert() {
    let d = checkpoint(DType::F32);
    let p = d.path().join(EXPERT_FILE);
    std::fs::remove_file(&p).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(
        &err,
        &p,
        None,
        "absent: the action expert's weights are needed",
    );
}

#[test]
fn expert_without_metadata() {
    let d = checkpoint(DType::F32);
    let p = d.path().join(EXPERT_FILE);
    let (mut meta, t) = read_st(&p);
    assert!(meta.remove(EXPERT_METADATA_KEY).is_some());
    write_st(&p, &meta, &t);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(
        &err,
        &p,
        None,
        "no `fastslow.expert` entry in the safetensors __metadata__",
    );
}

#[test]
fn expert_metadata_not_json() {
    let d = checkpoint(DType::F32);
    let p = d.path().join(EXPERT_FILE);
    let (mut meta, t) = read_st(&p);
    meta.insert(EXPERT_METADATA_KEY.into(), "{\"layers\": 4,".into());
    write_st(&p, &meta, &t);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(&err, &p, None, "bad `fastslow.expert` metadata: ");
}

#[test]
fn expert_disagrees_with_the_backbone() {
    let d = checkpoint(DType::F32);
    let p = d.path().join(EXPERT_FILE);
    let (mut meta, t) = read_st(&p);
    let mut e = tiny().expert;
    e.layers = 3;
    e.state_dim = 15;
    meta.insert(EXPERT_METADATA_KEY.into(), e.to_metadata());
    write_st(&p, &meta, &t);
    let err = open_err(d.path());
    assert_problem(
        &err,
        &p,
        None,
        "expert `layers` is 3 but the backbone has 4: the expert reads the backbone's cache layer by layer",
    );
    assert_problem(
        &err,
        &p,
        None,
        "expert `state_dim` is 15 but the state vector [prev waypoints (10), control (3), speed (1), target (2)] has 16",
    );
    // The expert's fourth layer is now unexpected, and state_in.0 has the wrong shape.
    let unexpected = problems_on(&err, "unexpected tensor");
    assert_eq!(unexpected.len(), 9, "{err}");
    assert!(unexpected.iter().all(|q| q
        .tensor
        .as_deref()
        .unwrap()
        .starts_with("expert.layers.3.")));
    assert_problem(
        &err,
        &p,
        Some("expert.state_in.0.weight"),
        "shape [64, 16], expected [64, 15]",
    );
    assert_eq!(err.problems.len(), 2 + 9 + 1, "{err}");
}

#[test]
fn expert_heads_disagree_with_the_backbone() {
    let d = checkpoint(DType::F32);
    let p = d.path().join(EXPERT_FILE);
    let (mut meta, t) = read_st(&p);
    let mut e = tiny().expert;
    e.kv_heads = 4;
    meta.insert(EXPERT_METADATA_KEY.into(), e.to_metadata());
    write_st(&p, &meta, &t);
    let err = open_err(d.path());
    assert_problem(
        &err,
        &p,
        None,
        "expert `kv_heads` is 4 but the backbone has 2",
    );
    // k_proj and v_proj of each layer: [64, 64] stored, [128, 64] expected.
    assert_eq!(
        problems_on(&err, "shape [64, 64], expected [128, 64]").len(),
        8,
        "{err}"
    );
    assert_eq!(err.problems.len(), 9, "{err}");
}

// ------------------------------------------------------------ config.json

#[test]
fn config_with_the_wrong_hidden_size() {
    let d = checkpoint(DType::F32);
    let cp = d.path().join(CONFIG_FILE);
    let mut v = read_json(&cp);
    v["hidden_size"] = 256.into();
    write_json(&cp, &v);
    let err = open_err(d.path());
    // embed, 9 per layer, norm, 3 of each head (the last bias is [10] / [2]
    // either way), and the expert's visual_in.
    assert_eq!(err.problems.len(), 1 + 4 * 9 + 1 + 6 + 1, "{err}");
    assert!(err
        .problems
        .iter()
        .all(|p| p.message.starts_with("shape [") && p.message.contains("], expected [")));
    assert!(err.to_string().starts_with("45 problems found:\n  - "));
    let embed = shard_of(d.path(), "model.embed_tokens.weight");
    assert_problem(
        &err,
        &embed,
        Some("model.embed_tokens.weight"),
        "shape [512, 128], expected [512, 256]",
    );
    let q = shard_of(d.path(), "model.layers.2.self_attn.k_proj.weight");
    assert_problem(
        &err,
        &q,
        Some("model.layers.2.self_attn.k_proj.weight"),
        "shape [64, 128], expected [64, 256]",
    );
    let down = shard_of(d.path(), "model.layers.3.mlp.down_proj.weight");
    assert_problem(
        &err,
        &down,
        Some("model.layers.3.mlp.down_proj.weight"),
        "shape [128, 344], expected [256, 344]",
    );
    let wp = shard_of(d.path(), "waypoints_predictor.2.weight");
    assert_problem(
        &err,
        &wp,
        Some("waypoints_predictor.2.weight"),
        "shape [10, 128], expected [10, 256]",
    );
    assert_problem(
        &err,
        &d.path().join(EXPERT_FILE),
        Some("expert.visual_in.weight"),
        "shape [64, 128], expected [64, 256]",
    );
}

#[test]
fn config_missing_or_broken() {
    let d = checkpoint(DType::F32);
    let cp = d.path().join(CONFIG_FILE);
    std::fs::remove_file(&cp).unwrap();
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(&err, &cp, None, "cannot read: ");

    std::fs::write(&cp, "{\"hidden_size\": 128, \"vocab_size\": \"big\"}").unwrap();
    let err = open_err(d.path());
    assert_problem(
        &err,
        &cp,
        None,
        "bad config: `intermediate_size` is missing",
    );
    assert_problem(
        &err,
        &cp,
        None,
        "bad config: `vocab_size` is \"big\", not a number",
    );
}

#[test]
fn config_with_fewer_layers_than_the_expert() {
    let d = checkpoint(DType::F32);
    let cp = d.path().join(CONFIG_FILE);
    let mut v = read_json(&cp);
    v["num_hidden_layers"] = 3.into();
    write_json(&cp, &v);
    let err = open_err(d.path());
    assert_problem(
        &err,
        &d.path().join(EXPERT_FILE),
        None,
        "expert `layers` is 4 but the backbone has 3",
    );
    let unexpected = problems_on(&err, "unexpected tensor");
    assert_eq!(unexpected.len(), 9, "{err}");
    for p in unexpected {
        let t = p.tensor.as_deref().unwrap();
        assert!(t.starts_with("model.layers.3."), "{p}");
        assert_eq!(p.file.as_deref(), Some(&*shard_of(d.path(), t)));
    }
    assert_eq!(err.problems.len(), 10, "{err}");
}

#[test]
fn absurd_config_counts_are_problems_not_panics() {
    let d = checkpoint(DType::F32);
    let cp = d.path().join(CONFIG_FILE);
    let mut v = read_json(&cp);
    // heads * head_dim overflows usize: 2^62 * 8.
    v["num_attention_heads"] = (1u64 << 62).into();
    v["num_key_value_heads"] = (1u64 << 62).into();
    v["head_dim"] = 8.into();
    write_json(&cp, &v);
    // The expected shapes multiply these counts: the config is refused with a
    // problem naming config.json before anything multiplies them.
    let r = std::panic::catch_unwind(|| Checkpoint::open(d.path()).map(|_| ()));
    let err = r
        .expect("Checkpoint::open panicked on a config.json with huge head counts")
        .expect_err("opened");
    assert!(
        err.problems
            .iter()
            .any(|p| p.file.as_deref() == Some(&*cp) && p.message.starts_with("bad config: ")),
        "{err}"
    );
}

// ------------------------------------------------------------ tensors

#[test]
fn unexpected_tensors_and_ignored_ones() {
    let d = checkpoint(DType::F32);
    let s = shards(d.path()).last().unwrap().clone();
    // lm_head.weight and rotary inv_freq buffers are allowed and ignored.
    add_backbone_tensor(d.path(), &s, "lm_head.weight", &[512, 128]);
    add_backbone_tensor(
        d.path(),
        &s,
        "model.layers.0.self_attn.rotary_emb.inv_freq",
        &[16],
    );
    let ck = Checkpoint::open(d.path()).unwrap();
    assert!(ck.backbone.contains("lm_head.weight"));
    assert_eq!(ck.backbone.len(), 46 + 2);
    drop(ck);

    // A bias LLaMA has not, and a stray expert tensor, are unexpected.
    add_backbone_tensor(d.path(), &s, "model.layers.1.self_attn.q_proj.bias", &[128]);
    let ep = d.path().join(EXPERT_FILE);
    let (meta, mut t) = read_st(&ep);
    t.push((
        TensorHeader::new("expert.extra", DType::F32, &[2]),
        vec![0; 8],
    ));
    write_st(&ep, &meta, &t);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 2, "{err}");
    assert_problem(
        &err,
        &s,
        Some("model.layers.1.self_attn.q_proj.bias"),
        "unexpected tensor",
    );
    assert_problem(&err, &ep, Some("expert.extra"), "unexpected tensor");
}

#[test]
fn integer_weights_and_missing_tensors() {
    let d = checkpoint(DType::F32);
    let s = shard_of(d.path(), "model.norm.weight");
    let (meta, mut t) = read_st(&s);
    for (h, _) in t.iter_mut() {
        if h.name == "model.norm.weight" {
            h.dtype = DType::I32;
        }
    }
    write_st(&s, &meta, &t);
    let ep = d.path().join(EXPERT_FILE);
    let (meta, mut t) = read_st(&ep);
    t.retain(|(h, _)| h.name != "expert.queries");
    write_st(&ep, &meta, &t);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 2, "{err}");
    assert_problem(
        &err,
        &s,
        Some("model.norm.weight"),
        "unsupported dtype I32 for a weight (F16, BF16 or F32 expected)",
    );
    assert_problem(
        &err,
        &ep,
        Some("expert.queries"),
        "missing (expected shape [5, 64])",
    );
}

#[test]
fn problems_of_every_file_are_reported_together() {
    let d = checkpoint(DType::F32);
    let ep = d.path().join(EXPERT_FILE);
    std::fs::remove_file(&ep).unwrap();
    let s = shards(d.path())[0].clone();
    std::fs::write(&s, b"").unwrap();
    let cp = d.path().join(CONFIG_FILE);
    let mut v = read_json(&cp);
    v.as_object_mut().unwrap().remove("vocab_size");
    write_json(&cp, &v);
    let err = open_err(d.path());
    assert_eq!(err.problems.len(), 3, "{err}");
    assert_problem(
        &err,
        &ep,
        None,
        "absent: the action expert's weights are needed",
    );
    assert_problem(
        &err,
        &s,
        None,
        "truncated: the file is empty (no 8-byte header length)",
    );
    assert_problem(&err, &cp, None, "bad config: `vocab_size` is missing");
}

#[test]
fn not_a_directory() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("nothing");
    let err = open_err(&p);
    assert_eq!(err.problems.len(), 1);
    assert_problem(&err, &p, None, "not a checkpoint directory");
    let err = open_err(d.path());
    // An empty directory: every file is missing, each said once.
    assert_problem(&err, &d.path().join(CONFIG_FILE), None, "cannot read: ");
    assert_problem(
        &err,
        d.path(),
        None,
        "no `model.safetensors` nor `model.safetensors.index.json` in this directory",
    );
    assert_problem(
        &err,
        &d.path().join(EXPERT_FILE),
        None,
        "absent: the action expert's weights are needed",
    );
    assert_eq!(err.problems.len(), 3, "{err}");
}

// ------------------------------------------------------------ layouts and dtypes

#[test]
fn single_file_bare_llama_model_names() {
    let d = checkpoint(DType::F32);
    let mut all: Tensors = Vec::new();
    for s in shards(d.path()) {
        all.extend(read_st(&s).1);
        std::fs::remove_file(s).unwrap();
    }
    std::fs::remove_file(index_path(d.path())).unwrap();
    for (h, _) in all.iter_mut() {
        if let Some(bare) = h.name.strip_prefix("model.") {
            h.name = bare.to_string();
        }
    }
    write_st(&d.path().join("model.safetensors"), &BTreeMap::new(), &all);
    let ck = Checkpoint::open(d.path()).unwrap();
    assert_eq!(ck.names.prefix, "");
    assert_eq!(ck.backbone.files().len(), 1);
    assert!(ck.backbone.contains("embed_tokens.weight"));
    assert!(ck.backbone.contains("waypoints_predictor.0.weight"));
    assert_eq!(ck.config, tiny());
}

#[test]
fn f16_and_bf16_checkpoints_load_with_the_same_config() {
    let d32 = checkpoint(DType::F32);
    let d16 = checkpoint(DType::F16);
    let dbf = checkpoint(DType::BF16);
    let c32 = Checkpoint::open(d32.path()).unwrap();
    let c16 = Checkpoint::open(d16.path()).unwrap();
    let cbf = Checkpoint::open(dbf.path()).unwrap();
    assert_eq!(c16.config, c32.config);
    assert_eq!(cbf.config, c32.config);
    assert_eq!(c16.dtype_counts(), BTreeMap::from([(DType::F16, 95)]));
    assert_eq!(cbf.dtype_counts(), BTreeMap::from([(DType::BF16, 95)]));
    let [(_, p32, b32), (_, e32, _)] = c32.sizes();
    let [(_, p16, b16), (_, e16, _)] = c16.sizes();
    assert_eq!((p16, e16), (p32, e32));
    assert_eq!(b16 * 2, b32);
    assert_eq!(
        read_json(&d16.path().join(CONFIG_FILE))["torch_dtype"],
        "float16"
    );
    assert_eq!(
        read_json(&dbf.path().join(CONFIG_FILE))["torch_dtype"],
        "bfloat16"
    );
    // Same values up to the storage precision.
    for name in [
        "model.layers.1.self_attn.q_proj.weight",
        "model.norm.weight",
    ] {
        let a = c32.backbone.get(name).unwrap().to_f32().unwrap();
        for (ck, tol) in [(&c16, 1e-3f32), (&cbf, 8e-3)] {
            let b = ck.backbone.get(name).unwrap().to_f32().unwrap();
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(&b) {
                assert!(
                    (x - y).abs() <= tol * x.abs().max(1e-2),
                    "{name}: {x} vs {y}"
                );
            }
        }
    }
}

#[test]
fn mixed_dtypes_are_accepted() {
    let d = checkpoint(DType::F32);
    let s = shards(d.path())[0].clone();
    let (meta, t) = read_st(&s);
    let t: Tensors = t
        .into_iter()
        .map(|(h, b)| {
            let v: Vec<u8> = b
                .chunks_exact(4)
                .flat_map(|c| {
                    half::f16::from_f32(f32::from_le_bytes(c.try_into().unwrap())).to_le_bytes()
                })
                .collect();
            (TensorHeader::new(h.name, DType::F16, &h.shape), v)
        })
        .collect();
    let n16 = t.len();
    write_st(&s, &meta, &t);
    let ck = Checkpoint::open(d.path()).unwrap();
    assert_eq!(
        ck.dtype_counts(),
        BTreeMap::from([(DType::F16, n16), (DType::F32, 95 - n16)])
    );
}
