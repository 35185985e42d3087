//! Files and configs that claim huge sizes are refused before anything of
//! that size is allocated. A counting allocator (per thread) records the
//! largest single allocation and the peak growth of live bytes while each
//! hostile input is parsed: both must stay tiny next to what the input
//! claims.

use fastslow::checkpoint::{CheckpointParts, EXPERT_FILE};
use fastslow::cli::inputs::{self, InputFile};
use fastslow::synth::Preset;
use fastslow::{Agent, AgentConfig, Checkpoint, EngineError};
use fastslow_loader::{BackboneConfig, SafeTensorsFile, TensorStore, EXPERT_METADATA_KEY};
use fastslow_tests::fuzz::{input_config, safetensors_bytes};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::path::Path;

struct Counting;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn grew(bytes: usize) {
    // `try_with`: a thread being torn down has no counters left; skip it.
    let _ = LIVE.try_with(|l| {
        let now = l.get() + bytes;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
    let _ = LARGEST.try_with(|m| m.set(m.get().max(bytes)));
}

fn shrank(bytes: usize) {
    let _ = LIVE.try_with(|l| l.set(l.get().saturating_sub(bytes)));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        shrank(layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        shrank(layout.size());
        grew(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f`; its result, the largest single allocation it made and the peak
/// growth of this thread's live bytes.
fn measured<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    LARGEST.with(|m| m.set(0));
    let out = f();
    let peak = PEAK.with(|p| p.get()) - base;
    (out, LARGEST.with(|m| m.get()), peak)
}

/// Asserts `f` fails with a problem containing `needle`, allocating at most
/// `limit` bytes at once and `limit` in all.
fn refused_small(what: &str, limit: usize, needle: &str, f: impl FnOnce() -> Result<(), String>) {
    let (r, largest, peak) = measured(f);
    let err = r.expect_err(what);
    assert!(err.contains(needle), "{what}: {needle:?} not in {err}");
    assert!(
        largest <= limit && peak <= limit,
        "{what}: largest allocation {largest} bytes, peak {peak} bytes (limit {limit})"
    );
    println!("{what}: refused; largest allocation {largest} bytes, peak growth {peak} bytes");
}

fn header_file(header: &str, data: usize) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header.as_bytes());
    v.extend(std::iter::repeat_n(0u8, data));
    v
}

#[test]
fn safetensors_headers_claiming_huge_shapes() {
    let p = Path::new("huge.safetensors");
    // 2^64 elements, 2^66 bytes: overflow.
    let bytes = header_file(
        r#"{"w":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,8]}}"#,
        8,
    );
    refused_small("shape overflowing", 16 << 10, "overflows", || {
        SafeTensorsFile::parse_bytes(p, &bytes)
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
    // 2^40 elements (4 TiB) backed by 8 bytes.
    let bytes = header_file(
        r#"{"w":{"dtype":"F32","shape":[1048576,1048576],"data_offsets":[0,8]}}"#,
        8,
    );
    refused_small(
        "4 TiB shape",
        16 << 10,
        "8 bytes disagree with dtype F32 and shape [1048576, 1048576] (4398046511104 bytes expected)",
        || {
            SafeTensorsFile::from_bytes(p, bytes.clone())
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    // Offsets claiming 2^60 bytes past the data.
    let bytes = header_file(
        r#"{"w":{"dtype":"U8","shape":[1152921504606846976],"data_offsets":[0,1152921504606846976]}}"#,
        8,
    );
    refused_small(
        "offsets past the data",
        16 << 10,
        "end past the data region",
        || {
            SafeTensorsFile::parse_bytes(p, &bytes)
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    // A header length of 2^64 - 1.
    let mut bytes = u64::MAX.to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    refused_small(
        "header length",
        1 << 10,
        "over the 104857600-byte limit",
        || {
            SafeTensorsFile::parse_bytes(p, &bytes)
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
}

#[test]
fn input_files_claiming_huge_frames() {
    let c = input_config();
    let p = Path::new("input.safetensors");
    // 2^40 frames claimed, 16 bytes stored.
    let bytes = header_file(
        r#"{"instruction":{"dtype":"I32","shape":[1],"data_offsets":[0,4]},"frames":{"dtype":"F32","shape":[1099511627776,4,8],"data_offsets":[4,16]}}"#,
        16,
    );
    refused_small(
        "prefill frames",
        16 << 10,
        "disagree with dtype F32",
        || {
            InputFile::from_bytes(p, bytes.clone())
                .and_then(|f| inputs::read_prefill_input(f, &c))
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    refused_small(
        "episode frames",
        16 << 10,
        "disagree with dtype F32",
        || {
            InputFile::from_bytes(p, bytes.clone())
                .and_then(|f| inputs::read_episode(f, &c))
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
}

/// The tiny checkpoint's parts (zeros in F16) with `config` and the expert
/// metadata `expert_meta`: were the counts trusted, the tensor lists built
/// from them would be enormous.
fn tiny_parts(
    config: Result<BackboneConfig, fastslow_loader::LoadError>,
    expert_meta: &str,
) -> CheckpointParts {
    let (bb, ex) = fastslow::synth::plan(&Preset::Tiny.config());
    let zeros = |plans: Vec<fastslow::synth::TensorPlan>| -> Vec<_> {
        plans
            .into_iter()
            .map(|p| {
                let n: usize = p.shape.iter().product();
                (
                    p.name,
                    fastslow_loader::DType::F16,
                    p.shape,
                    vec![0u8; 2 * n],
                )
            })
            .collect()
    };
    let meta = BTreeMap::from([(EXPERT_METADATA_KEY.to_string(), expert_meta.to_string())]);
    let expert = SafeTensorsFile::from_bytes(
        Path::new(EXPERT_FILE),
        safetensors_bytes(Some(&meta), &zeros(ex)),
    )
    .map(TensorStore::from_file);
    let backbone = SafeTensorsFile::from_bytes(
        Path::new("model.safetensors"),
        safetensors_bytes(None, &zeros(bb)),
    )
    .map(TensorStore::from_file);
    assert!(backbone.is_ok() && expert.is_ok());
    CheckpointParts {
        config,
        backbone,
        expert: Some(expert),
    }
}

#[test]
fn configs_claiming_huge_counts() {
    let tiny_expert = Preset::Tiny.config().expert.to_metadata();
    // 10^12 layers of width 1: every product bound holds, the tensor list
    // would not fit any machine.
    let text = r#"{"hidden_size": 1, "intermediate_size": 1, "num_hidden_layers": 1000000000000,
        "num_attention_heads": 1, "head_dim": 2, "vocab_size": 2}"#;
    let parts = || {
        tiny_parts(
            BackboneConfig::from_json(Path::new("config.json"), text),
            &tiny_expert,
        )
    };
    let parts = parts();
    refused_small(
        "10^12 backbone layers",
        1 << 20,
        "more than the 4096 layers accepted",
        || {
            Checkpoint::from_parts(Path::new("ck"), parts)
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    // An expert of 10^14 layers next to a valid backbone config.
    let meta = tiny_expert.replace("\"layers\":4", "\"layers\":100000000000000");
    assert_ne!(meta, tiny_expert);
    let parts = tiny_parts(Ok(Preset::Tiny.config().backbone), &meta);
    refused_small(
        "10^14 expert layers",
        1 << 20,
        "more than the 4096 layers accepted",
        || {
            Checkpoint::from_parts(Path::new("ck"), parts)
                .map(|_| ())
                .map_err(|e| e.to_string())
        },
    );
    // Vocabulary x hidden of 2^60.
    let text = r#"{"hidden_size": 1073741824, "intermediate_size": 1, "num_hidden_layers": 1,
        "num_attention_heads": 1, "vocab_size": 1073741824}"#;
    refused_small("2^60 embedding", 64 << 10, "is implausibly large", || {
        BackboneConfig::from_json(Path::new("config.json"), text)
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
}

#[test]
fn a_cache_claiming_more_than_the_machine_is_not_allocated() {
    let mut mc = Preset::Tiny.config();
    mc.backbone.max_position_embeddings = 1 << 50;
    let model = fastslow_tests::tiny_model_with(mc, 5);
    let cfg = AgentConfig {
        window_cap: 1 << 32,
        ..AgentConfig::default()
    };
    // 64 TiB of cache: refused with a few kilobytes allocated.
    refused_small(
        "64 TiB cache",
        64 << 10,
        "needs 70368744570880 bytes",
        || match Agent::new(model, cfg) {
            Ok(_) => Ok(()),
            Err(e @ EngineError::OutOfMemory { .. }) => Err(e.to_string()),
            Err(e) => panic!("{e}"),
        },
    );
}
