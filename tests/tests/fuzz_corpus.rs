//! CI's replay of the fuzz corpus: every file of `fuzz/corpus/<target>/`
//! (the seeds and what `cargo fuzz` kept), and every regression input of
//! `fuzz/regressions/<target>/`, goes through the same target body as the
//! fuzzer runs (`fastslow_tests::fuzz`), on stable Rust. A panic in any of
//! them fails the test naming the file.

use fastslow_tests::fuzz::{corpus_dir, seeds, TARGETS};
use std::path::{Path, PathBuf};

fn files(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .collect();
    v.sort();
    v
}

/// Runs `body` on `data`; the panic message, if it panicked.
fn run(body: fn(&[u8]), data: &[u8]) -> Option<String> {
    std::panic::catch_unwind(|| body(data)).err().map(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default()
    })
}

#[test]
fn every_corpus_file_goes_through_its_target_without_a_panic() {
    let root = corpus_dir();
    let regressions = root.join("../regressions");
    let mut failures = Vec::new();
    for (target, body) in TARGETS {
        let mut inputs = files(&root.join(target));
        assert!(
            !inputs.is_empty(),
            "no corpus for target `{target}` under {}",
            root.display()
        );
        inputs.extend(files(&regressions.join(target)));
        for path in &inputs {
            let data = std::fs::read(path).unwrap();
            if let Some(msg) = run(body, &data) {
                failures.push(format!("{target}: {}: {msg}", path.display()));
            }
        }
        println!("{target}: {} inputs", inputs.len());
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn the_seeds_are_in_the_corpus() {
    let root = corpus_dir();
    for (target, name, bytes) in seeds() {
        let path = root.join(target).join(&name);
        let stored = std::fs::read(&path).unwrap_or_else(|e| {
            panic!(
                "{}: {e} (regenerate with `cargo test -p fastslow-tests --test fuzz_corpus -- --ignored`)",
                path.display()
            )
        });
        assert!(stored == bytes, "{} differs from its seed", path.display());
    }
}

/// Writes the seed corpus (`fuzz/corpus/<target>/seed-*`).
#[test]
#[ignore]
fn write_seed_corpus() {
    let root = corpus_dir();
    for (target, name, bytes) in seeds() {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), bytes).unwrap();
    }
}
