//! Hostile input for the loader: hand-crafted safetensors bytes, shard
//! indexes, `config.json` files and expert metadata. Every case checks the
//! exact problem message and that the error names the file (and the tensor,
//! where there is one). Nothing here may panic.

use fastslow_loader::{
    temp_path, write_safetensors, BackboneConfig, DType, ExpertConfig, LoadError, Problem,
    SafeTensorsFile, SafeTensorsWriter, TensorHeader, TensorSpec, TensorStore, MAX_HEADER_BYTES,
};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

// ---------------------------------------------------------------- helpers

/// One header entry with arbitrary (possibly inconsistent) values.
struct Entry<'a> {
    name: &'a str,
    dtype: &'a str,
    shape: &'a [u64],
    offsets: [u64; 2],
}

fn e<'a>(name: &'a str, dtype: &'a str, shape: &'a [u64], offsets: [u64; 2]) -> Entry<'a> {
    Entry {
        name,
        dtype,
        shape,
        offsets,
    }
}

/// The JSON header of `entries` (plus `__metadata__` when given).
fn header_json(entries: &[Entry<'_>], metadata: Option<Value>) -> Value {
    let mut m = serde_json::Map::new();
    if let Some(md) = metadata {
        m.insert("__metadata__".into(), md);
    }
    for en in entries {
        m.insert(
            en.name.into(),
            json!({"dtype": en.dtype, "shape": en.shape, "data_offsets": en.offsets}),
        );
    }
    Value::Object(m)
}

/// 8-byte length, the header bytes as given, then `data_len` data bytes
/// (counting 0, 1, 2, ...).
fn raw(header: &[u8], data_len: usize) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header);
    v.extend((0..data_len).map(|i| i as u8));
    v
}

/// A safetensors file of `entries` with a `data_len`-byte data region.
fn st(entries: &[Entry<'_>], metadata: Option<Value>, data_len: usize) -> Vec<u8> {
    raw(
        serde_json::to_string(&header_json(entries, metadata))
            .unwrap()
            .as_bytes(),
        data_len,
    )
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn open_err(path: &Path) -> LoadError {
    match SafeTensorsFile::open(path) {
        Ok(f) => panic!("{} opened, with tensors {:?}", path.display(), f.tensors()),
        Err(e) => e,
    }
}

/// The one problem whose message contains `needle`; panics listing all of them otherwise.
fn find<'a>(err: &'a LoadError, needle: &str) -> &'a Problem {
    let hits: Vec<&Problem> = err
        .problems
        .iter()
        .filter(|p| p.message.contains(needle))
        .collect();
    assert_eq!(
        hits.len(),
        1,
        "expected exactly one problem containing {needle:?}, got:\n{err}"
    );
    hits[0]
}

/// Asserts that `err` holds a problem with message containing `needle`,
/// about `file` and `tensor`, and that the error's Display names both.
fn assert_problem(err: &LoadError, file: &Path, tensor: Option<&str>, needle: &str) {
    let p = find(err, needle);
    assert_eq!(p.file.as_deref(), Some(file), "file of {p}");
    assert_eq!(p.tensor.as_deref(), tensor, "tensor of {p}");
    let shown = err.to_string();
    assert!(
        shown.contains(&file.display().to_string()),
        "{shown:?} does not name {}",
        file.display()
    );
    if let Some(t) = tensor {
        assert!(
            shown.contains(&format!("tensor `{t}`")),
            "{shown:?} does not name tensor {t}"
        );
    }
    assert!(shown.contains(needle), "{shown:?} lacks {needle:?}");
}

/// A file with exactly one problem, `needle`, on `tensor`.
fn assert_only(err: &LoadError, file: &Path, tensor: Option<&str>, needle: &str) {
    assert_eq!(err.problems.len(), 1, "{err}");
    assert_problem(err, file, tensor, needle);
    // One problem is shown on one line, `path: [tensor `t`: ]message`.
    let shown = err.to_string();
    assert!(!shown.contains('\n'), "{shown:?}");
    assert!(shown.starts_with(&file.display().to_string()), "{shown:?}");
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

// ------------------------------------------------- single-file framing

#[test]
fn empty_file() {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "empty.safetensors", b"");
    assert_only(
        &open_err(&p),
        &p,
        None,
        "truncated: the file is empty (no 8-byte header length)",
    );
}

#[test]
fn shorter_than_the_length_prefix() {
    let d = tempfile::tempdir().unwrap();
    let p = write(d.path(), "short.safetensors", &[1, 2, 3, 4, 5]);
    assert_only(
        &open_err(&p),
        &p,
        None,
        "truncated: the file is 5 bytes, shorter than the 8-byte header length",
    );
    // parse_bytes agrees with open.
    let e = SafeTensorsFile::parse_bytes(&p, &[0; 7]).unwrap_err();
    assert_only(
        &e,
        &p,
        None,
        "truncated: the file is 7 bytes, shorter than the 8-byte header length",
    );
}

#[test]
fn header_length_over_the_limit_is_refused_before_allocating() {
    let d = tempfile::tempdir().unwrap();
    // A 16-byte file claiming a header just over the limit, and one claiming
    // u64::MAX: both are refused from the length alone (a reader that
    // allocated first would abort on the second).
    for claim in [MAX_HEADER_BYTES + 1, u64::MAX] {
        let mut bytes = claim.to_le_bytes().to_vec();
        bytes.extend_from_slice(b"{}      ");
        let p = write(d.path(), "huge.safetensors", &bytes);
        assert_only(
            &open_err(&p),
            &p,
            None,
            &format!("bad header: it claims {claim} bytes, over the {MAX_HEADER_BYTES}-byte limit"),
        );
    }
}

#[test]
fn header_length_past_end_of_file() {
    let d = tempfile::tempdir().unwrap();
    let mut bytes = 100u64.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{\"a\": 1}  ");
    let p = write(d.path(), "cut.safetensors", &bytes);
    assert_only(
        &open_err(&p),
        &p,
        None,
        "truncated: the header claims 100 bytes but only 10 follow the length",
    );
}

#[test]
fn header_not_json() {
    let d = tempfile::tempdir().unwrap();
    for header in [&b"{\"a\": "[..], b"\xff\xfe\x00garbage", b"        "] {
        let p = write(d.path(), "notjson.safetensors", &raw(header, 4));
        let err = open_err(&p);
        assert_only(&err, &p, None, "bad header: not valid JSON (");
    }
}

#[test]
fn header_json_not_an_object() {
    let d = tempfile::tempdir().unwrap();
    for header in ["[1, 2, 3]", "\"F32\"", "42", "null"] {
        let p = write(d.path(), "array.safetensors", &raw(header.as_bytes(), 0));
        assert_only(
            &open_err(&p),
            &p,
            None,
            "bad header: the JSON header is not an object",
        );
    }
}

#[test]
fn entry_fields_missing_or_malformed() {
    let d = tempfile::tempdir().unwrap();
    let cases: [(Value, &str); 9] = [
        (json!(7), "bad header: entry is not an object"),
        (
            json!({"shape": [2], "data_offsets": [0, 8]}),
            "bad header: no `dtype` string",
        ),
        (
            json!({"dtype": 32, "shape": [2], "data_offsets": [0, 8]}),
            "bad header: no `dtype` string",
        ),
        (
            json!({"dtype": "F32", "data_offsets": [0, 8]}),
            "bad header: no `shape` array",
        ),
        (
            json!({"dtype": "F32", "shape": [-2], "data_offsets": [0, 8]}),
            "bad header: `shape` holds something other than non-negative integers",
        ),
        (
            json!({"dtype": "F32", "shape": [2.5], "data_offsets": [0, 8]}),
            "bad header: `shape` holds something other than non-negative integers",
        ),
        (
            json!({"dtype": "F32", "shape": [2]}),
            "bad header: no `data_offsets` pair",
        ),
        (
            json!({"dtype": "F32", "shape": [2], "data_offsets": [0, 4, 8]}),
            "bad header: no `data_offsets` pair",
        ),
        (
            json!({"dtype": "F32", "shape": [2], "data_offsets": [0, "8"]}),
            "bad header: `data_offsets` are not non-negative integers",
        ),
    ];
    for (entry, msg) in cases {
        let header = serde_json::to_vec(&json!({ "w": entry })).unwrap();
        let p = write(d.path(), "entry.safetensors", &raw(&header, 8));
        assert_only(&open_err(&p), &p, Some("w"), msg);
    }
}

#[test]
fn unsupported_dtype_strings() {
    let d = tempfile::tempdir().unwrap();
    for dtype in ["F8_E4M3", "Q4", "f32", "", "COMPLEX64"] {
        let p = write(
            d.path(),
            "dtype.safetensors",
            &st(&[e("w", dtype, &[2], [0, 2])], None, 2),
        );
        assert_only(
            &open_err(&p),
            &p,
            Some("w"),
            &format!("unsupported dtype {dtype}"),
        );
    }
}

#[test]
fn byte_length_disagrees_with_dtype_and_shape() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "len.safetensors",
        &st(&[e("w", "F32", &[3], [0, 8])], None, 8),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("w"),
        "8 bytes disagree with dtype F32 and shape [3] (12 bytes expected)",
    );
    // BF16 [2, 2] is 8 bytes, not 16.
    let p = write(
        d.path(),
        "len2.safetensors",
        &st(&[e("x", "BF16", &[2, 2], [0, 16])], None, 16),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("x"),
        "16 bytes disagree with dtype BF16 and shape [2, 2] (8 bytes expected)",
    );
}

#[test]
fn data_offsets_past_the_data_region() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "trunc.safetensors",
        &st(
            &[e("a", "F32", &[2], [0, 8]), e("b", "F32", &[2], [8, 16])],
            None,
            12,
        ),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("b"),
        "truncated or out of bounds: data_offsets [8, 16] end past the data region of 12 bytes",
    );
}

#[test]
fn data_offsets_run_backwards() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "back.safetensors",
        &st(&[e("w", "F16", &[2], [8, 4])], None, 8),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("w"),
        "data_offsets [8, 4] run backwards",
    );
}

#[test]
fn overlapping_tensors() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "overlap.safetensors",
        &st(
            &[e("a", "F32", &[2], [0, 8]), e("b", "F32", &[2], [4, 12])],
            None,
            12,
        ),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("b"),
        "data_offsets [4, 12] overlap tensor `a` at [0, 8]",
    );
    // Two tensors on the very same bytes overlap too; empty tensors share
    // no bytes and may sit anywhere.
    let p = write(
        d.path(),
        "same.safetensors",
        &st(
            &[
                e("a", "F32", &[2], [0, 8]),
                e("b", "F32", &[2], [0, 8]),
                e("empty", "F32", &[0], [4, 4]),
            ],
            None,
            8,
        ),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("b"),
        "data_offsets [0, 8] overlap tensor `a` at [0, 8]",
    );
}

#[test]
fn shape_overflow() {
    let d = tempfile::tempdir().unwrap();
    // The element count overflows.
    let big = [u64::MAX / 2, 4];
    let p = write(
        d.path(),
        "numel.safetensors",
        &st(&[e("w", "F32", &big, [0, 8])], None, 8),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("w"),
        &format!("shape {big:?} overflows"),
    );
    // The count fits but the byte length does not.
    let big = [1u64 << 62];
    let p = write(
        d.path(),
        "bytes.safetensors",
        &st(&[e("w", "F32", &big, [0, 8])], None, 8),
    );
    assert_only(
        &open_err(&p),
        &p,
        Some("w"),
        &format!("shape {big:?} overflows"),
    );
}

#[test]
fn metadata_must_be_a_string_map() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "meta.safetensors",
        &st(
            &[e("w", "F32", &[1], [0, 4])],
            Some(json!({"format": "pt", "n": 1})),
            4,
        ),
    );
    assert_only(
        &open_err(&p),
        &p,
        None,
        "bad header: __metadata__ value of `n` is not a string",
    );
    let p = write(
        d.path(),
        "meta2.safetensors",
        &st(&[e("w", "F32", &[1], [0, 4])], Some(json!(["pt"])), 4),
    );
    assert_only(
        &open_err(&p),
        &p,
        None,
        "bad header: __metadata__ is not an object",
    );
}

#[test]
fn several_problems_are_reported_together() {
    let d = tempfile::tempdir().unwrap();
    let p = write(
        d.path(),
        "many.safetensors",
        &st(
            &[
                e("good", "F32", &[2], [0, 8]),
                e("dtype", "Q4", &[2], [8, 10]),
                e("len", "F32", &[3], [8, 16]),
                e("past", "F16", &[8], [16, 32]),
                e("backwards", "F32", &[1], [12, 8]),
                e("overlap", "F32", &[1], [4, 8]),
            ],
            Some(json!({"k": [1]})),
            24,
        ),
    );
    let err = open_err(&p);
    assert!(err.problems.len() >= 2, "{err}");
    assert_eq!(err.problems.len(), 6, "{err}");
    assert_problem(&err, &p, Some("dtype"), "unsupported dtype Q4");
    assert_problem(
        &err,
        &p,
        Some("len"),
        "8 bytes disagree with dtype F32 and shape [3] (12 bytes expected)",
    );
    assert_problem(
        &err,
        &p,
        Some("past"),
        "data_offsets [16, 32] end past the data region of 24 bytes",
    );
    assert_problem(
        &err,
        &p,
        Some("backwards"),
        "data_offsets [12, 8] run backwards",
    );
    assert_problem(
        &err,
        &p,
        Some("overlap"),
        "data_offsets [4, 8] overlap tensor `good` at [0, 8]",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad header: __metadata__ value of `k` is not a string",
    );
    let shown = err.to_string();
    assert!(shown.starts_with("6 problems found:\n  - "), "{shown}");
    assert_eq!(shown.lines().count(), 7, "{shown}");
}

#[test]
fn a_missing_file_is_named() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("nowhere.safetensors");
    assert_only(&open_err(&p), &p, None, "cannot open: ");
}

#[test]
fn every_truncation_of_a_valid_file_is_an_error_not_a_panic() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("ok.safetensors");
    let a = f32_bytes(&[1.0, 2.0, 3.0]);
    let b = [7u8, 8, 9, 10];
    write_safetensors(
        &p,
        &BTreeMap::from([("format".to_string(), "pt".to_string())]),
        &[
            (TensorHeader::new("a", DType::F32, &[3]), &a),
            (TensorHeader::new("b", DType::U8, &[2, 2]), &b),
        ],
    )
    .unwrap();
    let full = std::fs::read(&p).unwrap();
    assert!(SafeTensorsFile::parse_bytes(&p, &full).is_ok());
    for n in 0..full.len() {
        let err = SafeTensorsFile::parse_bytes(&p, &full[..n])
            .expect_err(&format!("prefix of {n} bytes parsed"));
        assert!(
            err.problems.iter().all(|q| q.message.contains("truncated")),
            "prefix of {n} bytes: {err}"
        );
        assert!(err.problems.iter().all(|q| q.file.as_deref() == Some(&*p)));
    }
    // Same through the file system for a few lengths, including the empty file.
    for n in [0, 3, 8, 9, full.len() - 1] {
        let q = write(d.path(), "cut.safetensors", &full[..n]);
        let err = open_err(&q);
        assert!(err.to_string().contains("truncated"), "{n}: {err}");
    }
}

#[test]
fn corrupted_bytes_never_panic() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("ok.safetensors");
    let a = f32_bytes(&[1.0, 2.0, 3.0, 4.0]);
    write_safetensors(
        &p,
        &BTreeMap::new(),
        &[(TensorHeader::new("a", DType::F32, &[2, 2]), &a)],
    )
    .unwrap();
    let full = std::fs::read(&p).unwrap();
    let header_end = 8 + u64::from_le_bytes(full[..8].try_into().unwrap()) as usize;
    let mut errors = 0;
    for i in 0..header_end {
        for v in [0u8, b'9', b'"', b'{', b'-', 0xff] {
            let mut bytes = full.clone();
            bytes[i] = v;
            if let Err(e) = SafeTensorsFile::parse_bytes(&p, &bytes) {
                errors += 1;
                assert!(!e.problems.is_empty());
                assert!(e.to_string().contains(&p.display().to_string()), "{e}");
            }
        }
    }
    assert!(errors > header_end, "only {errors} corruptions were caught");
}

// --------------------------------------------------------------- shards

/// A valid two-shard checkpoint: `a`, `b` in shard 1 and `c` in shard 2.
fn sharded(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let s1 = dir.join("model-00001-of-00002.safetensors");
    let s2 = dir.join("model-00002-of-00002.safetensors");
    let v = f32_bytes(&[1.0, 2.0]);
    write_safetensors(
        &s1,
        &BTreeMap::new(),
        &[
            (TensorHeader::new("a", DType::F32, &[2]), &v),
            (TensorHeader::new("b", DType::F32, &[2]), &v),
        ],
    )
    .unwrap();
    write_safetensors(
        &s2,
        &BTreeMap::new(),
        &[(TensorHeader::new("c", DType::F32, &[1, 2]), &v)],
    )
    .unwrap();
    let index = write_index(
        dir,
        json!({"metadata": {"total_size": 24}, "weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
        }}),
    );
    (index, s1, s2)
}

fn write_index(dir: &Path, v: Value) -> PathBuf {
    let p = dir.join("model.safetensors.index.json");
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    p
}

fn index_err(index: &Path) -> LoadError {
    match TensorStore::open_index(index) {
        Ok(s) => panic!("opened, with {:?}", s.names().collect::<Vec<_>>()),
        Err(e) => e,
    }
}

#[test]
fn a_valid_sharded_store_opens() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, s2) = sharded(d.path());
    let s = TensorStore::open_index(&index).unwrap();
    assert_eq!(s.names().collect::<Vec<_>>(), ["a", "b", "c"]);
    assert_eq!(s.files().len(), 2);
    let c = s.require("c").unwrap();
    assert_eq!(c.file, s2.as_path());
    assert_eq!(c.shape, &[1, 2]);
    assert_eq!(c.to_f32().unwrap(), [1.0, 2.0]);
    // open_dir prefers the index.
    let s = TensorStore::open_dir(d.path(), "model").unwrap();
    assert_eq!(s.len(), 3);
    let err = s.require("zzz").unwrap_err();
    assert_eq!(err.problems[0].tensor.as_deref(), Some("zzz"));
    assert_eq!(err.problems[0].message, "missing");
}

#[test]
fn shard_named_by_the_index_is_absent() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, s2) = sharded(d.path());
    std::fs::remove_file(&s2).unwrap();
    let err = index_err(&index);
    assert_only(
        &err,
        &s2,
        None,
        &format!("shard named by {} is absent", index.display()),
    );
}

#[test]
fn index_names_a_tensor_not_in_its_shard() {
    let d = tempfile::tempdir().unwrap();
    let (index, s1, _) = sharded(d.path());
    write_index(
        d.path(),
        json!({"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
            "ghost": "model-00001-of-00002.safetensors",
        }}),
    );
    assert_only(
        &index_err(&index),
        &s1,
        Some("ghost"),
        &format!("named by {} but not in this shard", index.display()),
    );
}

#[test]
fn shard_holds_a_tensor_the_index_does_not_name() {
    let d = tempfile::tempdir().unwrap();
    let (index, s1, _) = sharded(d.path());
    write_index(
        d.path(),
        json!({"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
        }}),
    );
    assert_only(
        &index_err(&index),
        &s1,
        Some("b"),
        &format!("in this shard but not named by {}", index.display()),
    );
}

#[test]
fn tensor_stored_in_a_shard_the_index_does_not_assign() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, s2) = sharded(d.path());
    let v = f32_bytes(&[1.0, 2.0]);
    write_safetensors(
        &s2,
        &BTreeMap::new(),
        &[
            (TensorHeader::new("a", DType::F32, &[2]), &v),
            (TensorHeader::new("c", DType::F32, &[1, 2]), &v),
        ],
    )
    .unwrap();
    assert_only(
        &index_err(&index),
        &s2,
        Some("a"),
        &format!(
            "also stored here, but {} names shard `model-00001-of-00002.safetensors`",
            index.display()
        ),
    );
}

#[test]
fn index_not_json() {
    let d = tempfile::tempdir().unwrap();
    let index = d.path().join("model.safetensors.index.json");
    std::fs::write(&index, "{\"weight_map\": {").unwrap();
    assert_only(
        &index_err(&index),
        &index,
        None,
        "bad index: not valid JSON (",
    );
}

#[test]
fn index_without_weight_map() {
    let d = tempfile::tempdir().unwrap();
    for v in [
        json!({"metadata": {"total_size": 0}}),
        json!({"weight_map": ["a"]}),
        json!([1]),
    ] {
        let index = write_index(d.path(), v);
        assert_only(
            &index_err(&index),
            &index,
            None,
            "bad index: no `weight_map` object",
        );
    }
}

#[test]
fn shard_names_must_be_plain_file_names() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, _) = sharded(d.path());
    for bad in [
        "../model-00002-of-00002.safetensors",
        "sub/model.safetensors",
        "/etc/passwd",
        "..\\x.safetensors",
        "..",
    ] {
        write_index(
            d.path(),
            json!({"weight_map": {
                "a": "model-00001-of-00002.safetensors",
                "b": "model-00001-of-00002.safetensors",
                "c": bad,
            }}),
        );
        // Shard 2 is no longer named, so it is not opened: one problem.
        let err = index_err(&index);
        assert_only(
            &err,
            &index,
            Some("c"),
            &format!("bad index: shard `{bad}` is not a file name in the checkpoint directory"),
        );
    }
    write_index(
        d.path(),
        json!({"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": 2,
        }}),
    );
    assert_only(
        &index_err(&index),
        &index,
        Some("c"),
        "bad index: shard name is not a string",
    );
}

#[test]
fn shard_names_that_are_the_directory_itself() {
    // "" and "." join to the checkpoint directory itself. They are not file
    // names in the directory and should be refused like "..".
    let d = tempfile::tempdir().unwrap();
    let (index, _, _) = sharded(d.path());
    for bad in ["", "."] {
        write_index(
            d.path(),
            json!({"weight_map": {
                "a": "model-00001-of-00002.safetensors",
                "b": "model-00001-of-00002.safetensors",
                "c": bad,
            }}),
        );
        let err = index_err(&index);
        // "" and "." would name the directory itself: refused like a path.
        assert_only(
            &err,
            &index,
            Some("c"),
            &format!("bad index: shard `{bad}` is not a file name in the checkpoint directory"),
        );
    }
}

#[test]
fn problems_of_every_shard_are_reported_together() {
    let d = tempfile::tempdir().unwrap();
    let (index, s1, s2) = sharded(d.path());
    std::fs::remove_file(&s2).unwrap();
    let full = std::fs::read(&s1).unwrap();
    std::fs::write(&s1, &full[..full.len() - 3]).unwrap();
    let s3 = d.path().join("model-00003-of-00003.safetensors");
    write_index(
        d.path(),
        json!({"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
            "d": "model-00003-of-00003.safetensors",
            "e": "sub/x.safetensors",
        }}),
    );
    let err = index_err(&index);
    assert_eq!(err.problems.len(), 4, "{err}");
    let absent = format!("shard named by {} is absent", index.display());
    assert!(err
        .problems
        .iter()
        .any(|p| p.file.as_deref() == Some(&*s2) && p.message == absent));
    assert!(err
        .problems
        .iter()
        .any(|p| p.file.as_deref() == Some(&*s3) && p.message == absent));
    assert_problem(
        &err,
        &s1,
        Some("b"),
        "truncated or out of bounds: data_offsets [8, 16] end past the data region of 13 bytes",
    );
    assert_problem(
        &err,
        &index,
        Some("e"),
        "bad index: shard `sub/x.safetensors` is not a file name",
    );
}

#[test]
fn open_dir_without_any_weights() {
    let d = tempfile::tempdir().unwrap();
    let err = TensorStore::open_dir(d.path(), "model").unwrap_err();
    assert_only(
        &err,
        d.path(),
        None,
        "no `model.safetensors` nor `model.safetensors.index.json` in this directory",
    );
    // A single file is used when there is no index.
    let v = f32_bytes(&[5.0]);
    write_safetensors(
        &d.path().join("model.safetensors"),
        &BTreeMap::new(),
        &[(TensorHeader::new("w", DType::F32, &[1]), &v)],
    )
    .unwrap();
    let s = TensorStore::open_dir(d.path(), "model").unwrap();
    assert_eq!(s.names().collect::<Vec<_>>(), ["w"]);
    assert_eq!(s.get("w").unwrap().to_f32().unwrap(), [5.0]);
}

// --------------------------------------------------------------- config

fn tiny_config() -> Value {
    json!({
        "hidden_size": 128,
        "intermediate_size": 344,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "rms_norm_eps": 1e-5,
        "vocab_size": 512,
        "max_position_embeddings": 1024,
    })
}

fn config_err(v: &Value) -> (PathBuf, LoadError) {
    let path = PathBuf::from("/ck/config.json");
    let text = serde_json::to_string(v).unwrap();
    match BackboneConfig::from_json(&path, &text) {
        Ok(c) => panic!("{v} parsed as {c:?}"),
        Err(e) => (path, e),
    }
}

fn config_ok(v: &Value) -> BackboneConfig {
    BackboneConfig::from_json(Path::new("config.json"), &serde_json::to_string(v).unwrap())
        .unwrap_or_else(|e| panic!("{v}: {e}"))
}

#[test]
fn config_defaults() {
    let mut v = tiny_config();
    v.as_object_mut().unwrap().remove("num_key_value_heads");
    v.as_object_mut().unwrap().remove("rms_norm_eps");
    v.as_object_mut().unwrap().remove("max_position_embeddings");
    let c = config_ok(&v);
    assert_eq!(c.num_key_value_heads, 4);
    assert_eq!(c.head_dim, 32);
    assert_eq!(c.rms_norm_eps, 1e-6);
    assert_eq!(c.rope_theta, 10000.0);
    assert_eq!(c.rope_linear_factor, 1.0);
    assert_eq!(c.max_position_embeddings, 2048);
    let c = config_ok(&tiny_config());
    assert_eq!(
        (c.hidden_size, c.intermediate_size, c.num_hidden_layers),
        (128, 344, 4)
    );
    assert_eq!((c.num_attention_heads, c.num_key_value_heads), (4, 2));
    assert_eq!((c.vocab_size, c.max_position_embeddings), (512, 1024));
    assert_eq!(c.rms_norm_eps, 1e-5);
    // `null` counts as absent.
    let mut v = tiny_config();
    v["rope_scaling"] = Value::Null;
    v["num_key_value_heads"] = Value::Null;
    let c = config_ok(&v);
    assert_eq!((c.num_key_value_heads, c.rope_linear_factor), (4, 1.0));
}

#[test]
fn config_missing_required_key() {
    for key in [
        "hidden_size",
        "intermediate_size",
        "num_hidden_layers",
        "num_attention_heads",
        "vocab_size",
    ] {
        let mut v = tiny_config();
        v.as_object_mut().unwrap().remove(key);
        let (p, err) = config_err(&v);
        assert_problem(&err, &p, None, &format!("bad config: `{key}` is missing"));
    }
    // Two missing keys: both reported.
    let mut v = tiny_config();
    v.as_object_mut().unwrap().remove("hidden_size");
    v.as_object_mut().unwrap().remove("vocab_size");
    let (p, err) = config_err(&v);
    assert_eq!(err.problems.len(), 2, "{err}");
    assert_problem(&err, &p, None, "bad config: `hidden_size` is missing");
    assert_problem(&err, &p, None, "bad config: `vocab_size` is missing");
}

#[test]
fn config_value_not_a_number() {
    let mut v = tiny_config();
    v["hidden_size"] = json!("128");
    v["rope_theta"] = json!([1]);
    let (p, err) = config_err(&v);
    assert_eq!(err.problems.len(), 2, "{err}");
    assert_problem(
        &err,
        &p,
        None,
        "bad config: `hidden_size` is \"128\", not a number",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad config: `rope_theta` is [1], not a number",
    );
}

#[test]
fn config_not_json() {
    let p = Path::new("/ck/config.json");
    let err = BackboneConfig::from_json(p, "{\"hidden_size\": 12").unwrap_err();
    assert_only(&err, p, None, "bad config: not valid JSON (");
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("config.json");
    let err = BackboneConfig::from_file(&missing).unwrap_err();
    assert_only(&err, &missing, None, "cannot read: ");
}

#[test]
fn config_unsupported_rope_type() {
    for key in ["rope_scaling", "rope_parameters"] {
        let mut v = tiny_config();
        v[key] = json!({"rope_type": "dynamic", "factor": 2.0});
        let (p, err) = config_err(&v);
        assert_only(
            &err,
            &p,
            None,
            &format!(
                "bad config: `{key}` type `dynamic` is not supported (only linear scaling is)"
            ),
        );
    }
    let mut v = tiny_config();
    v["rope_scaling"] = json!({"type": "yarn", "factor": 4.0});
    let (p, err) = config_err(&v);
    assert_only(
        &err,
        &p,
        None,
        "bad config: `rope_scaling` type `yarn` is not supported",
    );
}

#[test]
fn config_linear_rope_without_factor() {
    for rs in [
        json!({"type": "linear"}),
        json!({"rope_type": "linear", "factor": 0.0}),
        json!({"rope_type": "linear", "factor": -2.0}),
        json!({"rope_type": "linear", "factor": "2"}),
    ] {
        let mut v = tiny_config();
        v["rope_scaling"] = rs;
        let (p, err) = config_err(&v);
        assert_only(
            &err,
            &p,
            None,
            "bad config: `rope_scaling` is linear but has no positive `factor`",
        );
    }
}

#[test]
fn config_heads_not_a_multiple_of_kv_heads() {
    let mut v = tiny_config();
    v["num_attention_heads"] = json!(6);
    v["num_key_value_heads"] = json!(4);
    v["hidden_size"] = json!(192);
    let (p, err) = config_err(&v);
    assert_only(
        &err,
        &p,
        None,
        "bad config: num_attention_heads 6 is not a multiple of num_key_value_heads 4",
    );
}

#[test]
fn config_geometry_problems() {
    let mut v = tiny_config();
    v["num_hidden_layers"] = json!(0);
    v["head_dim"] = json!(33);
    v["rms_norm_eps"] = json!(0.0);
    let (p, err) = config_err(&v);
    assert_eq!(err.problems.len(), 3, "{err}");
    assert_problem(
        &err,
        &p,
        None,
        "bad config: `num_hidden_layers` must be positive",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad config: head_dim 33 must be even for rotary",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad config: rms_norm_eps must be positive and rope_theta above 1",
    );
}

#[test]
fn config_negative_count() {
    let mut v = tiny_config();
    v["vocab_size"] = json!(-512);
    let (p, err) = config_err(&v);
    assert_only(
        &err,
        &p,
        None,
        "bad config: `vocab_size` is -512, not a whole number of at most 2^53",
    );
}

#[test]
fn config_counts_must_be_whole_numbers() {
    let mut v = tiny_config();
    v["num_hidden_layers"] = json!(4.5);
    let path = Path::new("/ck/config.json");
    let r = BackboneConfig::from_json(path, &serde_json::to_string(&v).unwrap());
    // A count that is not a whole number is a problem naming the key and the value.
    let err = r.expect_err("4.5 layers accepted");
    assert_problem(&err, path, None, "`num_hidden_layers` is 4.5");
}

#[test]
fn rope_parameters_of_transformers_5_parse() {
    let mut v = tiny_config();
    v["rope_parameters"] = json!({"rope_type": "linear", "factor": 2.0, "rope_theta": 500000.0});
    let c = config_ok(&v);
    assert_eq!(c.rope_linear_factor, 2.0);
    assert_eq!(c.rope_theta, 500000.0);
    // Default rope in the new spelling still carries theta.
    let mut v = tiny_config();
    v["rope_parameters"] = json!({"rope_type": "default", "rope_theta": 1e6});
    let c = config_ok(&v);
    assert_eq!((c.rope_linear_factor, c.rope_theta), (1.0, 1e6));
}

#[test]
fn old_rope_scaling_parses() {
    let mut v = tiny_config();
    v["rope_scaling"] = json!({"type": "linear", "factor": 4.0});
    let c = config_ok(&v);
    assert_eq!(c.rope_linear_factor, 4.0);
    assert_eq!(c.rope_theta, 10000.0);
    v["rope_theta"] = json!(250000.0);
    let c = config_ok(&v);
    assert_eq!((c.rope_linear_factor, c.rope_theta), (4.0, 250000.0));
}

#[test]
fn config_round_trips_through_hf_json() {
    let mut v = tiny_config();
    v["rope_scaling"] = json!({"type": "linear", "factor": 2.0});
    let c = config_ok(&v);
    let again = config_ok(&c.to_hf_json("float16"));
    assert_eq!(c, again);
}

// -------------------------------------------------------- expert config

fn expert_json() -> Value {
    json!({
        "layers": 4, "d_model": 64, "d_ff": 172, "heads": 4, "kv_heads": 2,
        "head_dim": 32, "n_waypoints": 5, "n_visual": 4, "state_dim": 16,
        "rms_norm_eps": 1e-6,
    })
}

fn expert_err(v: Option<&str>) -> (PathBuf, LoadError) {
    let p = PathBuf::from("/ck/expert.safetensors");
    match ExpertConfig::from_metadata(&p, v) {
        Ok(c) => panic!("parsed {c:?}"),
        Err(e) => (p, e),
    }
}

#[test]
fn expert_metadata_parses() {
    let p = Path::new("expert.safetensors");
    let c = ExpertConfig::from_metadata(p, Some(&expert_json().to_string())).unwrap();
    assert_eq!((c.layers, c.d_model, c.d_ff), (4, 64, 172));
    assert_eq!((c.heads, c.kv_heads, c.head_dim), (4, 2, 32));
    assert_eq!((c.n_waypoints, c.n_visual, c.state_dim), (5, 4, 16));
    assert_eq!(c.tokens(), 10);
    let again = ExpertConfig::from_metadata(p, Some(&c.to_metadata())).unwrap();
    assert_eq!(c, again);
}

#[test]
fn expert_metadata_missing() {
    let (p, err) = expert_err(None);
    assert_only(
        &err,
        &p,
        None,
        "no `fastslow.expert` entry in the safetensors __metadata__",
    );
}

#[test]
fn expert_metadata_bad_json() {
    let (p, err) = expert_err(Some("{layers: 4"));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: key must be a string",
    );
    let (p, err) = expert_err(Some("[4, 64]"));
    assert_only(&err, &p, None, "bad `fastslow.expert` metadata: ");
}

#[test]
fn expert_metadata_unknown_or_missing_field() {
    let mut v = expert_json();
    v["dropout"] = json!(0.1);
    let (p, err) = expert_err(Some(&v.to_string()));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: unknown field `dropout`",
    );
    let mut v = expert_json();
    v.as_object_mut().unwrap().remove("d_ff");
    let (p, err) = expert_err(Some(&v.to_string()));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: missing field `d_ff`",
    );
    let mut v = expert_json();
    v["heads"] = json!(-4);
    let (p, err) = expert_err(Some(&v.to_string()));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: invalid value",
    );
}

#[test]
fn expert_metadata_zero_field() {
    let mut v = expert_json();
    v["layers"] = json!(0);
    let (p, err) = expert_err(Some(&v.to_string()));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `layers` must be positive",
    );
    let mut v = expert_json();
    v["d_model"] = json!(0);
    v["n_visual"] = json!(0);
    v["rms_norm_eps"] = json!(0.0);
    let (p, err) = expert_err(Some(&v.to_string()));
    assert_eq!(err.problems.len(), 3, "{err}");
    assert_problem(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `d_model` must be positive",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `n_visual` must be positive",
    );
    assert_problem(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `rms_norm_eps` must be positive",
    );
}

// --------------------------------------------------------- store checks

#[test]
fn store_check_reports_everything_in_one_call() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("w.safetensors");
    let six = f32_bytes(&[0.0; 6]);
    let three = f32_bytes(&[0.0; 3]);
    let ints = [0u8; 8];
    let half = [0u8; 4];
    write_safetensors(
        &p,
        &BTreeMap::new(),
        &[
            (TensorHeader::new("ok", DType::F32, &[2, 3]), &six),
            (TensorHeader::new("ok_f16", DType::F16, &[2]), &half),
            (TensorHeader::new("ok_bf16", DType::BF16, &[2]), &half),
            (TensorHeader::new("short", DType::F32, &[3]), &three),
            (TensorHeader::new("ints", DType::I32, &[2]), &ints),
            (TensorHeader::new("extra", DType::F32, &[3]), &three),
            (
                TensorHeader::new("lm_head.weight", DType::F32, &[3]),
                &three,
            ),
        ],
    )
    .unwrap();
    let s = TensorStore::open_file(&p).unwrap();
    let specs = [
        TensorSpec::new("ok", &[2, 3]),
        TensorSpec::new("ok_f16", &[2]),
        TensorSpec::new("ok_bf16", &[2]),
        TensorSpec::new("short", &[4]),
        TensorSpec::new("ints", &[2]),
        TensorSpec::new("absent", &[5, 7]),
    ];
    let problems = s.check(&specs, &|n| n == "lm_head.weight");
    let err = LoadError { problems };
    assert_eq!(err.problems.len(), 4, "{err}");
    assert_problem(&err, &p, Some("short"), "shape [3], expected [4]");
    assert_problem(
        &err,
        &p,
        Some("ints"),
        "unsupported dtype I32 for a weight (F16, BF16 or F32 expected)",
    );
    assert_problem(&err, &p, Some("absent"), "missing (expected shape [5, 7])");
    assert_problem(&err, &p, Some("extra"), "unexpected tensor");
    assert!(!err.to_string().contains("lm_head"), "{err}");

    // Without the allowance the ignored name is unexpected too.
    let problems = s.check(&specs, &|_| false);
    assert_eq!(problems.len(), 5);
    assert!(
        problems
            .iter()
            .any(|q| q.tensor.as_deref() == Some("lm_head.weight")
                && q.message == "unexpected tensor")
    );

    // A tensor both of the wrong dtype and the wrong shape gets both problems.
    let problems = s.check(&[TensorSpec::new("ints", &[3])], &|_| true);
    let msgs: Vec<&str> = problems.iter().map(|q| q.message.as_str()).collect();
    assert_eq!(
        msgs,
        [
            "unsupported dtype I32 for a weight (F16, BF16 or F32 expected)",
            "shape [2], expected [3]"
        ]
    );
    assert_eq!(
        s.dtype_counts(),
        BTreeMap::from([
            (DType::F16, 1),
            (DType::BF16, 1),
            (DType::F32, 4),
            (DType::I32, 1)
        ])
    );
}

#[test]
fn tensor_views_refuse_the_wrong_kind() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("v.safetensors");
    let ints: Vec<u8> = [3i32, -4].iter().flat_map(|v| v.to_le_bytes()).collect();
    write_safetensors(
        &p,
        &BTreeMap::new(),
        &[(TensorHeader::new("ids", DType::I32, &[2]), &ints)],
    )
    .unwrap();
    let f = SafeTensorsFile::open(&p).unwrap();
    let t = f.require("ids").unwrap();
    assert_eq!(t.to_i64().unwrap(), [3, -4]);
    let err = t.to_f32().unwrap_err();
    assert_only(&err, &p, Some("ids"), "dtype I32 is not a float type");
    let err = f.require("nope").unwrap_err();
    assert_only(&err, &p, Some("nope"), "missing");
}

// --------------------------------------------------------------- writer

#[test]
fn writer_dropped_before_finish_leaves_nothing() {
    let d = tempfile::tempdir().unwrap();
    let target = d.path().join("out.safetensors");
    let tmp = temp_path(&target);
    assert_eq!(tmp.parent(), target.parent());
    let headers = vec![
        TensorHeader::new("a", DType::F32, &[2]),
        TensorHeader::new("b", DType::U8, &[3]),
    ];
    {
        let mut w = SafeTensorsWriter::create(&target, &BTreeMap::new(), headers.clone()).unwrap();
        assert_eq!(w.next_header().unwrap().name, "a");
        assert!(tmp.exists(), "the temporary file is where it should be");
        w.write_next(&f32_bytes(&[1.0, 2.0])).unwrap();
        // Wrong length: refused, nothing written.
        let e = w.write_next(&[1, 2]).unwrap_err();
        assert!(
            e.to_string()
                .contains("tensor `b`: 2 bytes given, 3 declared"),
            "{e}"
        );
    }
    let left: Vec<_> = std::fs::read_dir(d.path()).unwrap().collect();
    assert!(left.is_empty(), "{left:?}");

    // finish with tensors missing fails and leaves nothing either.
    let mut w = SafeTensorsWriter::create(&target, &BTreeMap::new(), headers).unwrap();
    w.write_next(&f32_bytes(&[1.0, 2.0])).unwrap();
    let e = w.finish().unwrap_err();
    assert!(e.to_string().contains("1 of 2 tensors written"), "{e}");
    let left: Vec<_> = std::fs::read_dir(d.path()).unwrap().collect();
    assert!(left.is_empty(), "{left:?}");

    // A failed rewrite keeps the old file as it was.
    let old = f32_bytes(&[9.0]);
    write_safetensors(
        &target,
        &BTreeMap::new(),
        &[(TensorHeader::new("old", DType::F32, &[1]), &old)],
    )
    .unwrap();
    let before = std::fs::read(&target).unwrap();
    let w = SafeTensorsWriter::create(
        &target,
        &BTreeMap::new(),
        vec![TensorHeader::new("new", DType::F32, &[1])],
    )
    .unwrap();
    drop(w);
    assert_eq!(std::fs::read(&target).unwrap(), before);
    assert!(!tmp.exists());
    let names: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["out.safetensors"]);
}

#[test]
fn write_safetensors_round_trips() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("rt.safetensors");
    let f16v: Vec<u8> = [1.5f32, -2.0, 65504.0]
        .iter()
        .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
        .collect();
    let bf16v: Vec<u8> = [0.5f32, -3.0, 1e30, 7.0]
        .iter()
        .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
        .collect();
    let f32v = f32_bytes(&[0.25, -1.0, 3.5, 1e-7, 2.0, -0.0]);
    let i32v: Vec<u8> = [i32::MIN, -1, 0, 7, i32::MAX]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let u8v = [0u8, 1, 2, 3, 255];
    let meta = BTreeMap::from([
        ("format".to_string(), "pt".to_string()),
        ("note".to_string(), "{\"json\": [1, 2]}".to_string()),
    ]);
    // An odd-sized tensor first, so later offsets are not aligned by luck.
    write_safetensors(
        &p,
        &meta,
        &[
            (TensorHeader::new("u8", DType::U8, &[5]), &u8v),
            (TensorHeader::new("f16", DType::F16, &[3]), &f16v),
            (TensorHeader::new("bf16", DType::BF16, &[2, 2]), &bf16v),
            (TensorHeader::new("f32", DType::F32, &[2, 1, 3]), &f32v),
            (TensorHeader::new("i32", DType::I32, &[5]), &i32v),
            (TensorHeader::new("empty", DType::F32, &[0, 4]), &[]),
        ],
    )
    .unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!(header_len % 8, 0, "header of {header_len} bytes");
    assert_eq!(
        bytes.len(),
        8 + header_len + 5 + 6 + 8 + 24 + 20,
        "data region is exactly the tensors"
    );

    let f = SafeTensorsFile::open(&p).unwrap();
    assert_eq!(f.metadata(), &meta);
    assert_eq!(f.file_bytes(), bytes.len());
    assert_eq!(f.tensors().len(), 6);
    let t = f.require("f16").unwrap();
    assert_eq!((t.dtype, t.shape), (DType::F16, &[3][..]));
    assert_eq!(t.to_f32().unwrap(), [1.5, -2.0, 65504.0]);
    assert_eq!(t.bytes, &f16v[..]);
    let t = f.require("bf16").unwrap();
    assert_eq!((t.dtype, t.shape), (DType::BF16, &[2, 2][..]));
    let vals = t.to_f32().unwrap();
    assert_eq!(vals[0..2], [0.5, -3.0]);
    assert_eq!(vals[3], 7.0);
    assert!((vals[2] / 1e30 - 1.0).abs() < 1e-2);
    let t = f.require("f32").unwrap();
    assert_eq!((t.dtype, t.shape), (DType::F32, &[2, 1, 3][..]));
    let vals = t.to_f32().unwrap();
    assert_eq!(vals, [0.25, -1.0, 3.5, 1e-7, 2.0, -0.0]);
    assert!(vals[5].is_sign_negative());
    assert_eq!(
        t.to_f16().unwrap()[..3],
        [0.25f32, -1.0, 3.5].map(half::f16::from_f32)
    );
    let t = f.require("i32").unwrap();
    assert_eq!((t.dtype, t.shape), (DType::I32, &[5][..]));
    assert_eq!(
        t.to_i64().unwrap(),
        [i32::MIN as i64, -1, 0, 7, i32::MAX as i64]
    );
    let t = f.require("u8").unwrap();
    assert_eq!((t.dtype, t.shape), (DType::U8, &[5][..]));
    assert_eq!(t.to_i64().unwrap(), [0, 1, 2, 3, 255]);
    let t = f.require("empty").unwrap();
    assert_eq!((t.numel(), t.bytes.len()), (0, 0));
    // Offsets follow the write order, back to back.
    let offs: Vec<(usize, usize)> = ["u8", "f16", "bf16", "f32", "i32"]
        .iter()
        .map(|n| (f.tensors()[*n].begin, f.tensors()[*n].end))
        .collect();
    assert_eq!(offs, [(0, 5), (5, 11), (11, 19), (19, 43), (43, 63)]);

    // Nothing but the file is left in the directory.
    let names: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["rt.safetensors"]);

    // Without metadata there is no `__metadata__` entry, and the header is
    // still aligned.
    let q = d.path().join("bare.safetensors");
    write_safetensors(
        &q,
        &BTreeMap::new(),
        &[(TensorHeader::new("x", DType::U8, &[1]), &[42])],
    )
    .unwrap();
    let bytes = std::fs::read(&q).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    assert_eq!(header_len % 8, 0);
    let header = std::str::from_utf8(&bytes[8..8 + header_len]).unwrap();
    assert!(!header.contains("__metadata__"), "{header}");
    let f = SafeTensorsFile::open(&q).unwrap();
    assert!(f.metadata().is_empty());
    assert_eq!(f.require("x").unwrap().bytes, [42]);
}

// ------------------------------------- names given twice, sizes and counts

#[test]
fn a_tensor_named_twice_in_a_header() {
    let d = tempfile::tempdir().unwrap();
    // serde_json keeps the last of two equal keys: the reader must not.
    let header = br#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]},"a":{"dtype":"F16","shape":[2],"data_offsets":[0,4]},"a":{"dtype":"U8","shape":[4],"data_offsets":[0,4]}}"#;
    let p = write(d.path(), "twice.safetensors", &raw(header, 8));
    assert_only(
        &open_err(&p),
        &p,
        Some("a"),
        "bad header: this tensor name is given twice",
    );
    // The same through parse_bytes and from_bytes.
    let bytes = raw(header, 8);
    let e = SafeTensorsFile::parse_bytes(&p, &bytes).unwrap_err();
    assert_eq!(e, open_err(&p));
    let e = SafeTensorsFile::from_bytes(&p, bytes).unwrap_err();
    assert_eq!(e, open_err(&p));
}

#[test]
fn metadata_given_twice_or_with_a_key_twice() {
    let d = tempfile::tempdir().unwrap();
    let header = br#"{"__metadata__":{"format":"pt","k":"1","k":"2"},"w":{"dtype":"U8","shape":[1],"data_offsets":[0,1]}}"#;
    let p = write(d.path(), "mkey.safetensors", &raw(header, 1));
    assert_only(
        &open_err(&p),
        &p,
        None,
        "bad header: __metadata__ key `k` is given twice",
    );
    let header = br#"{"__metadata__":{"format":"pt"},"w":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"__metadata__":{"x":"y"}}"#;
    let p = write(d.path(), "meta2.safetensors", &raw(header, 1));
    assert_only(
        &open_err(&p),
        &p,
        None,
        "bad header: __metadata__ is given twice",
    );
}

#[test]
fn an_in_memory_file_is_validated_like_one_on_disk() {
    let d = tempfile::tempdir().unwrap();
    let bytes = st(
        &[e("w", "F32", &[2], [0, 8]), e("bad", "F32", &[3], [8, 16])],
        None,
        16,
    );
    let p = write(d.path(), "mem.safetensors", &bytes);
    let from_disk = open_err(&p);
    let in_memory = SafeTensorsFile::from_bytes(&p, bytes).unwrap_err();
    assert_eq!(from_disk, in_memory);
    assert_only(
        &in_memory,
        &p,
        Some("bad"),
        "8 bytes disagree with dtype F32 and shape [3] (12 bytes expected)",
    );
    let ok = SafeTensorsFile::from_bytes(&p, st(&[e("w", "F32", &[2], [0, 8])], None, 8)).unwrap();
    assert_eq!(ok.require("w").unwrap().bytes, [0, 1, 2, 3, 4, 5, 6, 7]);
}

#[test]
fn index_names_a_tensor_twice() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, _) = sharded(d.path());
    // `a` twice, once per shard: which shard holds it is ambiguous.
    std::fs::write(
        &index,
        r#"{"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
            "a": "model-00002-of-00002.safetensors"
        }}"#,
    )
    .unwrap();
    assert_only(
        &index_err(&index),
        &index,
        Some("a"),
        "bad index: `weight_map` names this tensor 2 times",
    );
    // Twice to the same shard is refused as well.
    std::fs::write(
        &index,
        r#"{"weight_map": {
            "a": "model-00001-of-00002.safetensors",
            "a": "model-00001-of-00002.safetensors",
            "b": "model-00001-of-00002.safetensors",
            "c": "model-00002-of-00002.safetensors",
            "a": "model-00001-of-00002.safetensors"
        }}"#,
    )
    .unwrap();
    assert_only(
        &index_err(&index),
        &index,
        Some("a"),
        "bad index: `weight_map` names this tensor 3 times",
    );
}

#[test]
fn index_with_two_weight_maps() {
    let d = tempfile::tempdir().unwrap();
    let (index, _, _) = sharded(d.path());
    std::fs::write(
        &index,
        r#"{"weight_map": {"a": "model-00001-of-00002.safetensors"}, "weight_map": {}}"#,
    )
    .unwrap();
    assert_only(
        &index_err(&index),
        &index,
        None,
        "bad index: `weight_map` is given twice",
    );
}

#[test]
fn an_index_with_shards_in_memory() {
    // `from_index` is what `open_index` runs, with the shards given by the caller.
    let d = tempfile::tempdir().unwrap();
    let (index, s1, s2) = sharded(d.path());
    let text = std::fs::read_to_string(&index).unwrap();
    let (b1, b2) = (std::fs::read(&s1).unwrap(), std::fs::read(&s2).unwrap());
    let mut asked = Vec::new();
    let s = TensorStore::from_index(&index, &text, &mut |p| {
        asked.push(p.to_path_buf());
        let bytes = if p == s1 { b1.clone() } else { b2.clone() };
        Some(SafeTensorsFile::from_bytes(p, bytes))
    })
    .unwrap();
    assert_eq!(asked, [s1.clone(), s2.clone()]);
    assert_eq!(s.names().collect::<Vec<_>>(), ["a", "b", "c"]);
    let err = TensorStore::from_index(&index, &text, &mut |_| None).unwrap_err();
    let absent = format!("shard named by {} is absent", index.display());
    assert_eq!(err.problems.len(), 2, "{err}");
    for (p, s) in err.problems.iter().zip([&s1, &s2]) {
        assert_eq!(
            (p.file.as_deref(), p.message.as_str()),
            (Some(s.as_path()), absent.as_str())
        );
    }
}

/// A sparse file of `len` bytes (no disk used).
fn sparse(path: &Path, len: u64) {
    std::fs::File::create(path).unwrap().set_len(len).unwrap();
}

#[test]
fn config_and_index_over_the_size_limit_are_not_read() {
    let d = tempfile::tempdir().unwrap();
    let cp = d.path().join("config.json");
    sparse(&cp, fastslow_loader::MAX_CONFIG_BYTES + 1);
    let err = BackboneConfig::from_file(&cp).unwrap_err();
    assert_only(
        &err,
        &cp,
        None,
        &format!(
            "cannot read: the file is {} bytes, over the {}-byte limit",
            fastslow_loader::MAX_CONFIG_BYTES + 1,
            fastslow_loader::MAX_CONFIG_BYTES
        ),
    );
    let ip = d.path().join("model.safetensors.index.json");
    sparse(&ip, 1 << 40);
    assert_only(
        &index_err(&ip),
        &ip,
        None,
        &format!(
            "cannot read: the file is {} bytes, over the {}-byte limit",
            1u64 << 40,
            fastslow_loader::MAX_INDEX_BYTES
        ),
    );
    // Not UTF-8.
    std::fs::write(&cp, b"{\"hidden_size\": \xff}").unwrap();
    assert_only(
        &BackboneConfig::from_file(&cp).unwrap_err(),
        &cp,
        None,
        "cannot read: not UTF-8 text (invalid byte at offset 16)",
    );
}

#[cfg(unix)]
#[test]
fn a_config_that_never_ends_is_not_read_to_the_end() {
    // /dev/zero reports 0 bytes and never ends: reading stops past the limit.
    let err = BackboneConfig::from_file(Path::new("/dev/zero")).unwrap_err();
    assert_only(
        &err,
        Path::new("/dev/zero"),
        None,
        &format!(
            "cannot read: the file holds more than the {}-byte limit",
            fastslow_loader::MAX_CONFIG_BYTES
        ),
    );
}

#[test]
fn config_key_given_twice() {
    let p = Path::new("/ck/config.json");
    let text = r#"{"hidden_size": 128, "intermediate_size": 344, "num_hidden_layers": 4,
        "num_attention_heads": 4, "vocab_size": 512, "hidden_size": 4096}"#;
    assert_only(
        &BackboneConfig::from_json(p, text).unwrap_err(),
        p,
        None,
        "bad config: `hidden_size` is given twice",
    );
}

#[test]
fn layer_counts_no_checkpoint_could_hold_are_refused() {
    // 10^12 layers of width 1 pass every product bound, but listing their
    // tensors would take terabytes: refused from the count.
    let mut v = tiny_config();
    v["hidden_size"] = json!(1);
    v["head_dim"] = json!(2);
    v["num_attention_heads"] = json!(1);
    v["num_key_value_heads"] = json!(1);
    v["num_hidden_layers"] = json!(1_000_000_000_000u64);
    let (p, err) = config_err(&v);
    assert_only(
        &err,
        &p,
        None,
        "bad config: `num_hidden_layers` is 1000000000000, more than the 4096 layers accepted",
    );
    v["num_hidden_layers"] = json!(fastslow_loader::MAX_LAYERS);
    assert_eq!(config_ok(&v).num_hidden_layers, 4096);

    let mut m = expert_json();
    m["layers"] = json!(100_000_000_000_000u64);
    let text = m.to_string();
    let (p, err) = expert_err(Some(&text));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `layers` is 100000000000000, more than the 4096 layers accepted",
    );
}

#[test]
fn float_fields_that_do_not_survive_f32_are_refused() {
    // Parsed as f64, stored as f32: 1e-50 would become 0 (a rotary scale
    // that divides by zero) and 1e39 infinity.
    for (key, v) in [
        ("rms_norm_eps", 1e-50),
        ("rms_norm_eps", 1e39),
        ("rope_theta", 1e39),
    ] {
        let mut c = tiny_config();
        c[key] = json!(v);
        let (p, err) = config_err(&c);
        assert_only(
            &err,
            &p,
            None,
            "bad config: rms_norm_eps must be positive and rope_theta above 1",
        );
    }
    for (factor, shown) in [(1e-50, "0"), (1e39, "inf")] {
        let mut c = tiny_config();
        c["rope_scaling"] = json!({"type": "linear", "factor": factor});
        let (p, err) = config_err(&c);
        assert_only(
            &err,
            &p,
            None,
            &format!("bad config: the linear rope scaling factor is {shown} in f32: it must be positive and finite"),
        );
    }
    let mut m = expert_json();
    m["rms_norm_eps"] = json!(1e39);
    let text = m.to_string();
    let (p, err) = expert_err(Some(&text));
    assert_only(
        &err,
        &p,
        None,
        "bad `fastslow.expert` metadata: `rms_norm_eps` must be positive",
    );
}
