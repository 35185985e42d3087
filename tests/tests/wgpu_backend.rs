//! The wgpu backend against the CPU reference, on whatever adapter wgpu
//! finds (Mesa's lavapipe on a machine without a GPU): every op at small
//! shapes (the tiny preset, the HF fixture's head_dim 16, odd tails) in
//! the adapter's storage precision and in f32, the split-buffer paths under
//! a small buffer limit, and end to end on the tiny preset (prefill hidden
//! states, the expert on that cache, monolithic vs incremental, a 200-tick
//! replay). Without an adapter it prints `SKIPPED: no wgpu adapter` and
//! passes, except where `CI` or `FASTSLOW_REQUIRE_WGPU=1` is set: there an
//! absent adapter fails.

use fastslow::backend::{Act, AttnShape, Backend};
use fastslow::synth::{self, Preset};
use fastslow::wgpu::WgpuBackend;
use fastslow::Model;
use fastslow_kernels_wgsl::{GpuOptions, Reduce, Storage};
use fastslow_tests::ops::{Checker, OP_TOL};

fn required() -> bool {
    let set = |k: &str| {
        std::env::var(k)
            .ok()
            .is_some_and(|v| !v.is_empty() && v != "0" && v != "false")
    };
    set("CI") || set("FASTSLOW_REQUIRE_WGPU")
}

/// The backend with `opts`, or `None` (after saying so) where there is no
/// adapter and none is required. An adapter whose device fails (lost, or
/// refusing the limits) is a failure, never a skip: on the H100 a lost
/// device once turned eleven tests into skips (session 18).
fn backend_with(opts: &GpuOptions) -> Option<WgpuBackend> {
    match WgpuBackend::with_options(opts) {
        Ok(b) => Some(b),
        Err(e) if required() => {
            panic!("no usable wgpu adapter, and CI or FASTSLOW_REQUIRE_WGPU=1 requires one: {e}")
        }
        // WgpuError::NoAdapter's text.
        Err(e) if e.to_string().contains("no wgpu adapter") => {
            println!("SKIPPED: no wgpu adapter ({e})");
            None
        }
        Err(e) => panic!("the wgpu adapter is there but its device failed: {e}"),
    }
}

fn backend() -> Option<WgpuBackend> {
    backend_with(&GpuOptions::default())
}

const TINY: AttnShape = AttnShape {
    heads: 4,
    kv_heads: 2,
    head_dim: 32,
};
const FIXTURE: AttnShape = AttnShape {
    heads: 4,
    kv_heads: 2,
    head_dim: 16,
};

fn report(c: &Checker<'_, WgpuBackend>, what: &str) {
    let worst = c
        .results
        .iter()
        .max_by(|a, b| a.rel_l2.total_cmp(&b.rel_l2))
        .unwrap();
    println!(
        "{what}: {} op checks on {} passed; worst {} at {:.2e} (tolerance {OP_TOL:e})",
        c.results.len(),
        c.b.name(),
        worst.op,
        worst.rel_l2
    );
}

/// Every op at small shapes (the suite of `Checker::all` without LLaMA-7B).
fn small_suite(c: &mut Checker<'_, WgpuBackend>) {
    for (rows, cols) in [(1, 64), (4, 128), (10, 512), (37, 128), (3, 172)] {
        c.rmsnorm(rows, cols);
    }
    c.gather_add(10, 64);
    c.write_rows_concat(40, 4, 128);
    c.gather_add(40, 128);
    c.gather_add(7, 10);
    c.gather_add(5, 172); // vec4 loads in f32 storage, scalar ones in packed f16
                          // A run of more rows than a dispatch's grid takes (65535 on lavapipe
                          // and NVIDIA): two dispatches.
    c.gather_add(70_000, 4);
    let acts = [Act::None, Act::Relu, Act::Silu];
    for n in [1, 2, 4, 5, 10, 16, 17, 40] {
        for (i, (in_f, out_f)) in [(128, 256), (172, 64), (64, 172), (16, 64), (10, 7)]
            .into_iter()
            .enumerate()
        {
            c.linear(n, in_f, out_f, (i + n) % 2 == 0, acts[(i + n) % 3]);
        }
    }
    // The heads' and the expert's shapes, with their epilogues.
    for (in_f, out_f, bias, act) in [
        (128, 128, true, Act::Relu),
        (128, 10, true, Act::None),
        (128, 2, true, Act::None),
        (16, 64, true, Act::Silu),
        (64, 2, true, Act::None),
        (64, 192, false, Act::None),
    ] {
        for n in [1, 4, 5, 10] {
            c.linear(n, in_f, out_f, bias, act);
        }
    }
    for (in_f, d_ff) in [(128, 344), (64, 172), (32, 88), (18, 30)] {
        for n in [1, 4, 10, 16, 17, 40] {
            c.swiglu(n, in_f, d_ff);
        }
    }
    // The layers' residual and pre-norm projections (accumulate epilogue).
    for (n, in_f, out_f) in [(1, 128, 128), (10, 64, 128), (17, 172, 64), (40, 344, 128)] {
        c.linear_residual(n, in_f, out_f);
        c.rmsnorm_projection(n, out_f, in_f, false);
    }
    for (n, in_f, d_ff) in [(4, 128, 344), (17, 64, 172)] {
        c.rmsnorm_projection(n, in_f, d_ff, true);
    }
    // Long rows on few outputs: 64 and 128 lanes a row where the backend
    // allows them (`skinny_lanes`; 2048 halves are 256 words of 8, 512 of 4).
    for n in [1, 4, 10, 16] {
        c.linear(n, 2048, 24, n % 2 == 0, acts[n % 3]);
        c.linear(n, 4096, 9, false, Act::None);
        c.swiglu(n, 2048, 20);
    }
    c.linear_residual(10, 2048, 40);
    c.rmsnorm_projection(10, 2048, 40, false);
    c.rmsnorm_projection(4, 2048, 20, true);
    // A residual projection handing its rows to the next pre-norm projection.
    c.residual_then_prenorm(10, 128, 64, 192, false);
    c.residual_then_prenorm(4, 344, 128, 344, true);
    attention_suite(c);
}

/// The causal and the expert attention at the suite's shapes.
fn attention_suite<B: Backend>(c: &mut Checker<'_, B>) {
    for shape in [TINY, FIXTURE] {
        c.causal(shape, 0, 1);
        c.causal(shape, 0, 40);
        c.causal(shape, 20, 4);
        c.causal(shape, 37, 17);
        c.causal(shape, 130, 3);
        c.expert(shape, 300, &[0, 1, 5, 64, 137, 300], 10);
    }
    c.expert(TINY, 64, &[0, 3, 64], 16);
    c.expert(FIXTURE, 64, &[0, 17], 1);
    // Head dims whose vec4 count is not a multiple of 4 (the split
    // attention's score tail; the causal attention takes divisors of 128),
    // and one whose rows are no whole packed load (4: the scalar load).
    for head_dim in [20, 8, 4] {
        let odd = AttnShape {
            heads: 2,
            kv_heads: 1,
            head_dim,
        };
        if 128 % head_dim == 0 {
            c.causal(odd, 20, 4);
        }
        c.expert(odd, 64, &[0, 29], 10);
    }
}

/// One configuration of the row attention under test.
#[derive(Clone, Copy)]
struct RowCase {
    storage: Option<Storage>,
    pairs: bool,
    threads: usize,
    loads: usize,
    late_sum: bool,
    /// Workgroup-tree reductions instead of the adapter's default.
    tree: bool,
    /// The scores by shuffles.
    shuffle: bool,
    /// The next block's keys loaded with this block's values.
    pipeline: bool,
    /// The expert's keys in splits of about this many cache positions,
    /// merged (0: none).
    split_keys: usize,
}

const ROW_BASE: RowCase = RowCase {
    storage: None,
    pairs: false,
    threads: 128,
    loads: 16,
    late_sum: false,
    tree: false,
    shuffle: false,
    pipeline: false,
    split_keys: 0,
};

/// The attention by row (`row_attention.wgsl`, `FASTSLOW_WGPU_ROW_CAUSAL`
/// and `FASTSLOW_WGPU_ROW_EXPERT`), one row a workgroup and two
/// (`FASTSLOW_WGPU_ROW_PAIRS`: odd row counts leave a workgroup's second
/// row empty), 128, 256 and 512 threads a workgroup
/// (`FASTSLOW_WGPU_ROW_THREADS`: blocks of up to 256 keys, most of them
/// past the keys at the short lengths), the softmax's sum a block or once
/// at the end (`FASTSLOW_WGPU_ROW_LATE_SUM`), with subgroup and with
/// workgroup-tree reductions, 16 loads a thread a block and
/// fewer (`FASTSLOW_WGPU_ROW_LOADS`), the scores by shuffles
/// (`FASTSLOW_WGPU_ROW_SHUFFLE`), the next block's keys loaded early
/// (`FASTSLOW_WGPU_ROW_PIPELINE`), the expert's keys in splits
/// (`FASTSLOW_WGPU_ROW_SPLIT_KEYS`): the attention checks in the
/// adapter's storage (packed loads of 8 halves where it has f16) and in
/// f32 (loads of 4), and at LLaMA-7B's heads (blocks of 128 keys at 16
/// loads and 128 threads).
#[test]
fn wgpu_attention_by_row_matches_the_cpu_reference() {
    let f32s = Some(Storage::F32);
    let base = ROW_BASE;
    for case in [
        base,
        RowCase {
            storage: f32s,
            ..base
        },
        RowCase {
            pairs: true,
            ..base
        },
        RowCase {
            storage: f32s,
            pairs: true,
            ..base
        },
        RowCase { loads: 8, ..base },
        RowCase {
            pairs: true,
            loads: 4,
            ..base
        },
        RowCase {
            threads: 256,
            ..base
        },
        RowCase {
            storage: f32s,
            threads: 256,
            ..base
        },
        RowCase {
            threads: 512,
            loads: 8,
            ..base
        },
        RowCase {
            storage: f32s,
            threads: 512,
            loads: 4,
            ..base
        },
        RowCase {
            late_sum: true,
            ..base
        },
        RowCase {
            pairs: true,
            loads: 8,
            late_sum: true,
            ..base
        },
        RowCase {
            storage: f32s,
            threads: 256,
            late_sum: true,
            ..base
        },
        RowCase {
            storage: f32s,
            tree: true,
            ..base
        },
        RowCase {
            storage: f32s,
            pairs: true,
            late_sum: true,
            tree: true,
            ..base
        },
        RowCase {
            shuffle: true,
            ..base
        },
        RowCase {
            storage: f32s,
            threads: 256,
            shuffle: true,
            ..base
        },
        RowCase {
            threads: 512,
            loads: 8,
            shuffle: true,
            ..base
        },
        RowCase {
            loads: 4,
            shuffle: true,
            ..base
        },
        // Two rows a workgroup by shuffles: each row its own scatter and
        // max over the same loads (odd row counts leave a second row empty).
        RowCase {
            pairs: true,
            shuffle: true,
            ..base
        },
        RowCase {
            storage: f32s,
            pairs: true,
            loads: 4,
            shuffle: true,
            ..base
        },
        RowCase {
            pairs: true,
            shuffle: true,
            pipeline: true,
            ..base
        },
        // The next block's keys early: blocks of 128, 64 and 32 keys
        // (several blocks a row at every length here), each path.
        RowCase {
            pipeline: true,
            ..base
        },
        RowCase {
            storage: f32s,
            loads: 8,
            pipeline: true,
            ..base
        },
        RowCase {
            pairs: true,
            loads: 4,
            late_sum: true,
            pipeline: true,
            ..base
        },
        RowCase {
            shuffle: true,
            pipeline: true,
            ..base
        },
        RowCase {
            storage: f32s,
            threads: 256,
            shuffle: true,
            pipeline: true,
            ..base
        },
        // The expert's keys in splits, merged: at 24 positions a split more
        // splits than keys at the short lengths (empty splits), blocks cut
        // short by a split's end at every length; the shuffled path and the
        // workgroup-memory one.
        RowCase {
            split_keys: 24,
            shuffle: true,
            ..base
        },
        RowCase {
            storage: f32s,
            split_keys: 64,
            late_sum: true,
            tree: true,
            ..base
        },
    ] {
        let RowCase {
            storage,
            pairs,
            threads,
            loads,
            late_sum,
            tree,
            shuffle,
            pipeline,
            split_keys,
        } = case;
        let Some(b) = backend_with(&GpuOptions {
            storage,
            reduce: tree.then_some(Reduce::Workgroup),
            row_causal: Some(true),
            row_expert: Some(true),
            row_pairs: Some(pairs),
            row_threads: Some(threads),
            row_loads: Some(loads),
            row_late_sum: Some(late_sum),
            row_shuffle: Some(shuffle),
            row_pipeline: Some(pipeline),
            row_split_keys: Some(split_keys),
            ..GpuOptions::default()
        }) else {
            return;
        };
        // A shape asked for on an adapter without the workgroup memory (or
        // the threads) falls back to one row of 128 threads: a failure
        // here (lavapipe and NVIDIA have the room), not a silent pass of
        // the narrow kernel.
        assert_eq!(
            (b.gpu.row_pairs, b.gpu.row_threads),
            (pairs, threads),
            "{}: {} bytes of workgroup memory, {} threads",
            b.name(),
            b.gpu.limits.max_compute_workgroup_storage_size,
            b.gpu.limits.max_compute_invocations_per_workgroup
        );
        if shuffle {
            // Which shapes take the shuffles: a key row's threads within
            // the least subgroup (lavapipe's 8: head_dim up to 64 with
            // packed loads, 32 with vec4; the GPU's 32: all).
            assert_eq!(
                b.gpu.row_shuffle,
                if b.gpu.reduce == Reduce::Subgroup {
                    b.gpu.info.subgroup_min_size as usize
                } else {
                    0
                }
            );
        }
        let mut c = Checker::new(&b, 0x20a);
        attention_suite(&mut c);
        let llama = AttnShape {
            heads: 32,
            kv_heads: 32,
            head_dim: 128,
        };
        c.causal(llama, 203, 4);
        c.expert(llama, 448, &[0, 200, 440], 10);
        // Heads of 64: 8 threads a key row with packed loads, so lavapipe's
        // subgroups of 8 take the shuffles' widest step it can (the GPU's
        // 32 take LLaMA's 16 above).
        let half = AttnShape {
            heads: 4,
            kv_heads: 2,
            head_dim: 64,
        };
        c.causal(half, 150, 4);
        c.expert(half, 300, &[0, 137, 290], 10);
        let rows = if pairs { "two rows" } else { "one row" };
        let sum = if shuffle {
            format!(
                ", scores by shuffles over up to {} lanes",
                b.gpu.row_shuffle
            )
        } else if late_sum {
            ", the sum at the end".to_string()
        } else {
            String::new()
        };
        let reductions = b.gpu.reduce.as_str();
        let early = if pipeline {
            ", the next block's keys early"
        } else {
            ""
        };
        let split = if split_keys > 0 {
            format!(", the expert's keys in splits of {split_keys} positions")
        } else {
            String::new()
        };
        let what = format!(
            "attention by row, {rows} a workgroup of {threads} threads, {loads} loads a block{sum}{early}{split}, {reductions} reductions"
        );
        report(&c, &format!("{what}, {}", b.name()));
    }
}

/// Options out of their range are refused with the setting named, before
/// any kernel runs (an adapter is needed: they are checked after its choice).
#[test]
fn wgpu_refuses_out_of_range_options() {
    // The adapter first (skips, or fails in CI, as every test here).
    if backend().is_none() {
        return;
    }
    let cases = [
        (
            GpuOptions {
                skinny_rows: Some(3),
                ..GpuOptions::default()
            },
            "skinny_rows (FASTSLOW_WGPU_SKINNY_ROWS) 3: 1, 2 or 4",
        ),
        (
            GpuOptions {
                skinny_rows_short: Some(8),
                ..GpuOptions::default()
            },
            "skinny_rows_short (FASTSLOW_WGPU_SKINNY_ROWS_SHORT) 8: 1, 2 or 4",
        ),
        (
            GpuOptions {
                skinny_steps: Some(3),
                ..GpuOptions::default()
            },
            "skinny_steps (FASTSLOW_WGPU_SKINNY_STEPS) 3: 1, 2, 4 or 8",
        ),
        (
            GpuOptions {
                skinny_steps_few: Some(16),
                ..GpuOptions::default()
            },
            "skinny_steps_few (FASTSLOW_WGPU_SKINNY_STEPS_FEW) 16: 1, 2, 4 or 8",
        ),
        (
            GpuOptions {
                row_loads: Some(5),
                ..GpuOptions::default()
            },
            "row_loads (FASTSLOW_WGPU_ROW_LOADS) 5: 4, 8 or 16",
        ),
        (
            GpuOptions {
                row_threads: Some(64),
                ..GpuOptions::default()
            },
            "row_threads (FASTSLOW_WGPU_ROW_THREADS) 64: 128, 256 or 512",
        ),
        (
            GpuOptions {
                row_pairs: Some(true),
                row_threads: Some(256),
                ..GpuOptions::default()
            },
            "take 128 threads, not 256",
        ),
        (
            GpuOptions {
                row_split_keys: Some(64),
                row_threads: Some(256),
                ..GpuOptions::default()
            },
            "takes one row and 128 threads a workgroup, not one row and 256",
        ),
        (
            GpuOptions {
                skinny_lanes: Some(48),
                ..GpuOptions::default()
            },
            "skinny_lanes (FASTSLOW_WGPU_SKINNY_LANES) 48: 32, 64 or 128",
        ),
        (
            GpuOptions {
                skinny_lane_words: Some(5),
                ..GpuOptions::default()
            },
            "skinny_lane_words (FASTSLOW_WGPU_SKINNY_LANE_WORDS) 5: 4, 8 or 16",
        ),
    ];
    for (opts, says) in cases {
        match WgpuBackend::with_options(&opts) {
            Ok(_) => panic!("{says}: accepted"),
            Err(e) => assert!(e.to_string().contains(says), "{e} (expected {says:?})"),
        }
    }
}

#[test]
fn wgpu_ops_match_the_cpu_reference() {
    let Some(b) = backend() else { return };
    let mut c = Checker::new(&b, 0x5eed);
    small_suite(&mut c);
    report(&c, "adapter storage");
    let stats = b.gpu.stats();
    println!(
        "{} dispatches in {} submits, {} pipelines, {} cached bind groups",
        stats.dispatches, stats.submits, stats.pipelines, stats.bind_groups
    );
}

/// The f32-storage variant of every kernel (the one adapters without
/// SHADER_F16 run), wherever the adapter defaulted to f16, with the
/// workgroup-tree reductions (the ones adapters without SUBGROUP run),
/// wherever the adapter defaulted to subgroups, the causal attention's
/// staged scores (off by default), the skinny steps the adapter does not
/// take by default (paired on a GPU, single on a CPU adapter), each op in
/// a compute pass of its own (one shared pass by default), long skinny
/// rows on up to 128 lanes (32 by default) and short ones on 32 (16 by
/// default), the split attention in splits of 128 cache positions (24 by
/// default: fewer splits, at most 8), the append's causal attention
/// through the split kernels (a workgroup a (row, head) by default), and a
/// submit after every 3 dispatches (none forced by default).
#[test]
fn wgpu_ops_match_the_cpu_reference_in_f32_storage_with_workgroup_reductions() {
    // The skinny steps the adapter does not take by default.
    let Some(default) = backend() else { return };
    let steps = if default.gpu.skinny_steps == 1 { 2 } else { 1 };
    drop(default);
    let Some(b) = backend_with(&GpuOptions {
        storage: Some(Storage::F32),
        reduce: Some(Reduce::Workgroup),
        causal_staged: Some(true),
        skinny_steps: Some(steps),
        shared_pass: Some(false),
        split_keys: Some(128),
        skinny_lanes: Some(128),
        skinny_min_lanes: Some(32),
        append_split: Some(true),
        submit_every: Some(3),
        // Four rows a thread in every projection, however small.
        skinny_rows: Some(4),
        skinny_rows_short: Some(4),
        skinny_min_groups: Some(1),
        ..GpuOptions::default()
    }) else {
        return;
    };
    assert!(b.name().ends_with("f32"), "{}", b.name());
    assert_eq!(b.gpu.skinny_steps, steps);
    assert!(!b.gpu.shared_pass);
    assert_eq!(b.gpu.reduce, Reduce::Workgroup);
    let mut c = Checker::new(&b, 0xf32);
    small_suite(&mut c);
    let stats = b.gpu.stats();
    assert!(
        stats.submits >= stats.dispatches / 3,
        "a submit every 3 dispatches: {stats:?}"
    );
    let what = format!(
        "f32 storage, workgroup reductions, staged causal scores, skinny steps of {steps}, 32 to 128 lanes and four rows a thread, a pass an op, splits of 128 positions, the append through the split kernels, a submit every 3 dispatches"
    );
    report(&c, &what);
}

/// Fewer lanes a skinny row, more rows a workgroup
/// (`FASTSLOW_WGPU_SKINNY_LANE_WORDS`, `FASTSLOW_WGPU_SKINNY_MIN_LANES=8`):
/// 8 lanes a row make 16 row groups, so a workgroup's epilogue has more
/// (row group, token) sums than threads from 9 tokens on (two a thread);
/// the fused norm, SwiGLU, the residual projections, 1 to 16 tokens, rows
/// of 8 and 16 lanes, in the adapter's storage and in f32, and with the
/// lane shuffles asked for (taken only where a row's lanes cover its
/// tokens).
#[test]
fn wgpu_skinny_short_lanes_match_the_cpu_reference() {
    // (storage, load words a lane at least, shuffled lane sums)
    // (With the shuffles asked for, one token takes them and 10 and 16 the
    // workgroup's sums.)
    for (storage, words, shuffle) in [(None, 8, true), (Some(Storage::F32), 16, false)] {
        let Some(b) = backend_with(&GpuOptions {
            storage,
            skinny_min_lanes: Some(8),
            skinny_lane_words: Some(words),
            skinny_shuffle: Some(shuffle),
            ..GpuOptions::default()
        }) else {
            return;
        };
        // The expert's 512-wide rows take 8 lanes at every storage here.
        let row_words = 512 / b.gpu.vector_load().values();
        let lanes = fastslow_kernels_wgsl::ops::skinny_lanes(
            row_words,
            b.gpu.skinny_min_lanes,
            b.gpu.skinny_lanes,
            b.gpu.skinny_lane_words,
        );
        assert_eq!(lanes, 8, "{row_words} load words a row");
        let mut c = Checker::new(&b, 0x1a4e);
        for n in [1, 10, 16] {
            c.linear(n, 512, 300, n % 2 == 0, Act::Silu);
            c.linear(n, 1376, 40, false, Act::None);
            c.rmsnorm_projection(n, 512, 200, false);
            c.rmsnorm_projection(n, 512, 96, true);
            c.linear_residual(n, 1376, 64);
        }
        c.swiglu(9, 512, 344);
        report(
            &c,
            &format!("skinny rows of at least {words} load words a lane from 8 lanes, shuffles {shuffle}"),
        );
    }
}

/// Several weight loads a row a skinny lane in flight
/// (`FASTSLOW_WGPU_SKINNY_STEPS`): 2, 4 and 8, in the adapter's storage and
/// in f32, the small suite's projections and rows long enough for full
/// batches with a partial last one (512 words of 8 halves on 32 lanes: two
/// full batches of 8; 172: a batch of 4 or 8 cut short), one and two rows
/// a thread; the loads a thread holds capped at 16 (8 steps of one row, 4
/// of two rows or of gate and up, 2 of four); and 8 steps only on the
/// grids of fewer than 256 workgroups (`FASTSLOW_WGPU_SKINNY_STEPS_FEW`:
/// every shape here but the 4096-row ones). (Two steps, the GPU default,
/// run in the f32 suite above on lavapipe.)
#[test]
fn wgpu_skinny_steps_match_the_cpu_reference() {
    // (storage, steps, steps on few workgroups, rows a thread, the fewest
    // workgroups of a wide grid)
    for (storage, steps, few, rows, min_groups) in [
        (None, 4, 4, 2, 1),
        (None, 1, 8, 1, 256),
        (Some(Storage::F32), 8, 8, 2, 1),
    ] {
        let Some(b) = backend_with(&GpuOptions {
            storage,
            skinny_steps: Some(steps),
            skinny_steps_few: Some(few),
            skinny_rows: Some(rows),
            skinny_min_groups: Some(min_groups),
            ..GpuOptions::default()
        }) else {
            return;
        };
        assert_eq!((b.gpu.skinny_steps, b.gpu.skinny_steps_few), (steps, few));
        let wide = 1000;
        assert_eq!(b.gpu.steps_a_row(1, false, wide), steps);
        assert_eq!(b.gpu.steps_a_row(2, true, wide), steps.min(4));
        assert_eq!(b.gpu.steps_a_row(4, true, wide), steps.min(2));
        let on_few = if min_groups > 1 { few } else { steps };
        assert_eq!(b.gpu.steps_a_row(1, false, 128), on_few);
        let mut c = Checker::new(&b, 0x57e9);
        for n in [1, 4, 10, 17] {
            for (in_f, out_f) in [(128, 256), (172, 64), (64, 172), (10, 7)] {
                c.linear(n, in_f, out_f, n % 2 == 0, Act::Relu);
            }
            c.swiglu(n, 128, 344);
            c.swiglu(n, 18, 30);
        }
        for n in [1, 4, 10] {
            c.linear(n, 4096, 64, n == 4, Act::None);
            c.linear(n, 1376, 40, false, Act::Silu);
            c.linear_residual(n, 4096, 32);
            // 4096 rows of 32 lanes: 1024 workgroups, the wide grid's steps.
            c.linear(n, 512, 4096, false, Act::None);
            c.swiglu(n, 1376, 24);
            c.swiglu(n, 4096, 16);
            c.rmsnorm_projection(n, 1376, 48, false);
        }
        report(
            &c,
            &format!(
                "skinny steps of {steps} ({few} on few workgroups), up to {rows} rows a thread"
            ),
        );
    }
}

/// The skinny projections' lane sums by subgroup shuffles
/// (`FASTSLOW_WGPU_SKINNY_SHUFFLE`): the small suite in the adapter's
/// storage and in f32, 16 to 128 lanes a row and one or four rows a thread.
/// On lavapipe (subgroups of 8) every row spans 2 to 16 butterfly blocks,
/// summed across in workgroup memory; on a GPU with subgroups of 32 the
/// 16- and 32-lane rows take none.
#[test]
fn wgpu_skinny_shuffles_match_the_cpu_reference() {
    for (storage, rows) in [(None, 1), (Some(Storage::F32), 4)] {
        let Some(b) = backend_with(&GpuOptions {
            storage,
            skinny_shuffle: Some(true),
            skinny_lanes: Some(128),
            skinny_min_lanes: Some(16),
            skinny_rows: Some(rows),
            skinny_rows_short: Some(rows),
            skinny_min_groups: Some(1),
            ..GpuOptions::default()
        }) else {
            return;
        };
        if b.gpu.reduce != Reduce::Subgroup {
            println!(
                "SKIPPED: {} has no subgroup reductions, so no shuffles",
                b.name()
            );
            assert_eq!(b.gpu.skinny_shuffle, 0);
            return;
        }
        let least = b.gpu.info.subgroup_min_size as usize;
        assert_eq!(b.gpu.skinny_shuffle, least, "{}", b.name());
        let mut c = Checker::new(&b, 0x5f1);
        small_suite(&mut c);
        report(
            &c,
            &format!("skinny lanes summed by shuffles over {least}, {rows} rows a thread"),
        );
    }
}

/// Open file descriptors of this process (Linux; 0 elsewhere).
fn open_fds() -> usize {
    std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count())
}

/// Backends made and dropped one after another in one process each open
/// (and compute right, checked on some), and what a dropped backend held
/// is released. On NVIDIA's Vulkan driver about 30 instances made and
/// destroyed in one process left no adapter at all (sessions 18 and 19):
/// the backend keeps one instance for the process, and this is the check
/// on a GPU (lavapipe passes either way: it leaks nothing).
#[test]
fn wgpu_backends_come_and_go_in_one_process() {
    const CYCLES: usize = 40;
    let mut fds_settled = 0;
    let mut checked = 0;
    let mut name = String::new();
    for i in 0..CYCLES {
        let Some(b) = backend() else { return };
        // A subgroup reduction and the expert attention (by row with
        // shuffles on GPU adapters: subgroup ids) on the first cycle and
        // every tenth to the last (the pipelines' builds are most of a
        // cycle on lavapipe).
        if i % 10 == 9 || i == 0 {
            let mut c = Checker::new(&b, 0xc0 + i as u64);
            c.rmsnorm(3, 1000);
            c.expert(FIXTURE, 64, &[0, 17, 64], 10);
            checked += 1;
        }
        name = b.name().to_string();
        drop(b);
        // The first few cycles may open what a driver keeps for good.
        if i == 4 {
            fds_settled = open_fds();
        }
    }
    let fds = open_fds();
    println!(
        "{CYCLES} backends made and dropped on {name}: every one opened, {checked} of them \
         (the first, then every tenth up to the last) matched the CPU; {fds} open files after the last, \
         {fds_settled} after the fifth"
    );
    assert!(
        fds <= fds_settled + 2,
        "dropped backends leave files open: {fds_settled} after the fifth, {fds} after the last"
    );
}

/// Subgroup reductions are the default where the adapter has them (lavapipe
/// does), and asking for them where it has not is an error, not a panic.
#[test]
fn wgpu_reduces_with_subgroups_where_the_adapter_has_them() {
    let Some(b) = backend() else { return };
    let has = b.gpu.has_subgroups;
    println!("{}: reductions {}", b.name(), b.gpu.reduce.as_str());
    if std::env::var("FASTSLOW_WGPU_SUBGROUPS").as_deref() != Ok("0") {
        assert_eq!(b.gpu.reduce == Reduce::Subgroup, has);
    }
    if b.gpu.reduce == Reduce::Subgroup {
        // The op checks of the default suite ran these; one more at a row
        // length that is no multiple of any subgroup size.
        let mut c = Checker::new(&b, 0x5b);
        c.rmsnorm(3, 1000);
        report(&c, "subgroup reductions");
    }
}

/// Weights and gather sources larger than the buffer limit are split into
/// whole-row buffers: projections and the fused SwiGLU dispatch per chunk
/// (gate and up rows in different chunks), the gather per chunk.
#[test]
fn wgpu_split_buffers_match_the_cpu_reference() {
    let Some(b) = backend_with(&GpuOptions {
        max_buffer_bytes: Some(32 << 10),
        // Also the adapter's storage with 64 and 128 lanes a long row, 16
        // a short one.
        skinny_lanes: Some(128),
        skinny_min_lanes: Some(16),
        // Two rows a thread in every projection; and submits after 2, 4,
        // 8, ... dispatches.
        skinny_rows: Some(2),
        skinny_rows_short: Some(2),
        skinny_min_groups: Some(1),
        submit_every: Some(2),
        submit_grow: Some(true),
        ..GpuOptions::default()
    }) else {
        return;
    };
    // Activations (at most 8192 values) stay whole in f16 and f32; the
    // weights and the gather source do not.
    let mut c = Checker::new(&b, 0xc4);
    c.gather_add(200, 128);
    c.rmsnorm(100, 172);
    for n in [1, 5, 16, 17] {
        c.linear(n, 128, 256, true, Act::Silu);
        c.linear(n, 172, 300, false, Act::None);
        c.swiglu(n, 128, 344);
    }
    // Long rows (their activations within the 8192 values that stay whole).
    for n in [1, 2] {
        c.linear(n, 4096, 3, true, Act::Relu);
        c.linear(2 * n, 2048, 12, false, Act::None);
        c.swiglu(2 * n, 2048, 6);
    }
    let mut w = b.alloc(300, 172).unwrap();
    b.write_rows(&mut w, 0, &vec![0.5; 300 * 172]).unwrap();
    assert!(
        w.t.chunks.len() > 1,
        "a [300, 172] tensor under a 32 KiB limit is split"
    );
    report(&c, "split buffers");
}

#[test]
fn wgpu_names_its_adapter_and_precision() {
    let Some(b) = backend() else { return };
    let name = b.name();
    println!("backend: {name}");
    assert!(name.starts_with("wgpu "), "{name}");
    assert!(name.ends_with(" f16") || name.ends_with(" f32"), "{name}");
    assert!(b.capture(&mut || Ok(())).unwrap().is_none());
}

#[test]
fn wgpu_without_a_matching_adapter_is_an_error_not_a_panic() {
    let Some(_) = backend() else { return };
    // A name no adapter has (as WGPU_ADAPTER_NAME would give it): the
    // constructor fails with a clear message.
    let r = WgpuBackend::with_options(&GpuOptions {
        adapter_name: Some("no-such-adapter-fastslow".into()),
        ..GpuOptions::default()
    });
    let msg = r.err().expect("no adapter is named so").to_string();
    println!("{msg}");
    assert!(msg.contains("no wgpu adapter"), "{msg}");
}

#[test]
fn wgpu_prefill_replay_and_golden_match_the_cpu() {
    let Some(b) = backend() else { return };
    fastslow_tests::end_to_end::against_cpu(b);
}

/// Latency of the tiny preset's stages on this adapter, printed next to
/// their floors by the engine's own bench (no assertion on time).
#[test]
fn wgpu_tiny_stage_timings() {
    let Some(b) = backend() else { return };
    let cfg = Preset::Tiny.config();
    let w = synth::in_memory(&cfg, 5, fastslow_loader::DType::F16);
    let m = Model::load(b, &w, &cfg).unwrap();
    let report = fastslow::bench::run(
        &m,
        &fastslow::bench::BenchConfig {
            histories: vec![16],
            instruction_tokens: 40,
            warmup: 3,
            runs: 20,
            stages: vec![],
        },
    )
    .unwrap();
    for s in &report.stages {
        println!(
            "timing on {}: {} (history {}): median {:.3} ms, p90 {:.3} ms",
            report.backend, s.stage, s.history_frames, s.timing.median_ms, s.timing.p90_ms
        );
    }
}

/// The speed comparison on a GPU machine: `fastslow bench`'s stages
/// at LLaMA-7B geometry (random fp16 weights), on wgpu and then on CUDA in
/// the same process. Heavy (two 13.5 GB uploads): run it by name with
/// `--ignored` where a GPU is present.
#[test]
#[ignore]
fn wgpu_and_cuda_llama7b_bench() {
    let Some(b) = backend() else { return };
    let cfg = Preset::Llama7b.config();
    let t0 = std::time::Instant::now();
    let w = synth::in_memory(&cfg, 5, fastslow_loader::DType::F16);
    println!(
        "random llama7b weights in {:.0} s",
        t0.elapsed().as_secs_f64()
    );
    let bench = fastslow::bench::BenchConfig {
        histories: vec![40],
        instruction_tokens: 40,
        warmup: 3,
        runs: 20,
        stages: vec![],
    };
    {
        let m = Model::load(b, &w, &cfg).unwrap();
        fastslow::bench::run(&m, &bench).unwrap();
    }
    if fastslow_kernels_cuda::driver_available() {
        let c = fastslow::cuda::CudaBackend::new(0).unwrap();
        let m = Model::load(c, &w, &cfg).unwrap();
        fastslow::bench::run(&m, &bench).unwrap();
    }
}

/// `Execution::Async` on this adapter: the slow system on a forked handle
/// (its own recorder on the same device and queue) racing the ticks; every
/// tick against the CPU expert on the state it reports.
#[test]
fn wgpu_async_ticks_match_the_cpu_on_their_snapshots() {
    let Some(b) = backend() else { return };
    fastslow_tests::async_check::async_against_cpu(b, 300);
}

/// Where the adapter has device timestamps (lavapipe does), the bench's
/// timings carry the device's own time beside the wall clock: positive and
/// never more than the wall-clock time around the same work; and the
/// host's recording and submitting a run.
#[test]
fn wgpu_timings_carry_device_time_where_the_adapter_has_timestamps() {
    let Some(b) = backend() else { return };
    if !b.gpu.has_timestamps() {
        println!(
            "SKIPPED: {} has no TIMESTAMP_QUERY_INSIDE_ENCODERS",
            b.name()
        );
        return;
    }
    let (rows, cols) = (64, 1024);
    let src = b.alloc(rows, cols).unwrap();
    let mut dst = b.alloc(rows, cols).unwrap();
    let all: Vec<usize> = (0..rows).collect();
    let t = fastslow::bench::time(&b, 2, 5, || b.gather_rows(&src, &all, &mut dst, 0)).unwrap();
    let device = t.device_median_ms.expect("device time with timestamps");
    println!(
        "gather of {rows} x {cols} on {}: {:.3} ms wall, {device:.3} ms on the device",
        b.name(),
        t.median_ms
    );
    assert!(device > 0.0 && device <= t.median_ms, "{t:?}");
    let stats = b.gpu.stats();
    assert!(stats.record_ms > 0.0 && stats.submit_ms > 0.0, "{stats:?}");
    // Finishing the encoders is part of submitting.
    assert!(
        stats.finish_ms > 0.0 && stats.finish_ms <= stats.submit_ms,
        "{stats:?}"
    );
    // The host's side, per run: one gather a run (one dispatch here, the
    // rows in order being one copy), and at least one submit a run (the
    // timer's end waits for the work).
    let host = t.host.expect("wgpu counts its host work");
    assert_eq!(host.dispatches, 1.0, "{host:?}");
    assert!(
        host.submits >= 1.0
            && host.record_ms > 0.0
            && host.submit_ms > 0.0
            && host.finish_ms <= host.submit_ms,
        "{host:?}"
    );
}

/// With profiling on (`GpuOptions::profile`, `FASTSLOW_WGPU_PROFILE=1`),
/// every dispatch of a timed run gets a timestamp: the profile counts each
/// dispatch of each run under its kernel and grid, a write in the middle of
/// a run (which submits the work before it) starts a row of its own (the
/// wait for the next submit), and a run's times add up to no more than the
/// slowest run's time. Without profiling there is none.
#[test]
fn wgpu_profile_times_every_dispatch_of_a_timed_run() {
    let Some(plain) = backend() else { return };
    assert!(plain.profile_report().is_none());
    let b = match WgpuBackend::with_options(&GpuOptions {
        profile: Some(true),
        ..GpuOptions::default()
    }) {
        Ok(b) => b,
        Err(e) => {
            // The only refusal left once an adapter opened.
            assert!(e.to_string().contains("timestamps inside passes"), "{e}");
            println!("SKIPPED: {} cannot profile: {e}", plain.name());
            return;
        }
    };
    let (rows, cols, runs) = (64, 1024, 4);
    let src = b.alloc(rows, cols).unwrap();
    let mut dst = b.alloc(rows, cols).unwrap();
    let mut x = b.alloc(rows, cols).unwrap();
    let mut input = b.alloc(1, cols).unwrap();
    let all: Vec<usize> = (0..rows).collect();
    let t = fastslow::bench::time(&b, 1, runs, || {
        b.gather_rows(&src, &all, &mut dst, 0)?;
        b.write_rows(&mut input, 0, &vec![0.25; cols])?;
        b.add(&mut x, &dst)?;
        b.add(&mut x, &dst)
    })
    .unwrap();
    let p = b.gpu.profile_take().expect("profiling");
    fastslow_tests::check_profile(
        "device time by dispatch",
        p.runs,
        &p.rows,
        runs as u64,
        &[
            ("gather ", 1),
            ("add ", 2),
            (fastslow_kernels_wgsl::gpu::NEW_SUBMIT_MARK, 1),
        ],
    );
    // The profile's mean a run against the slowest run's wall time (the
    // p99 of 4 runs): every profiled interval lies inside its run, whose
    // device time is inside its wall time. Not the device median: on a
    // loaded host one run's wait for the host's next submit can be larger
    // than the other runs' whole device time, and it counts in the mean.
    let per_run_ms: f64 = p.rows.iter().map(|r| r.1).sum::<f64>() * 1e-6 / runs as f64;
    assert!(t.device_median_ms.is_some(), "profiling implies timestamps");
    assert!(
        per_run_ms > 0.0 && per_run_ms <= 1.5 * t.p99_ms,
        "profile {per_run_ms} ms a run, the slowest run {} ms",
        t.p99_ms
    );
    // Taken: the totals start again.
    assert_eq!(b.gpu.profile_take().unwrap().runs, 0);
}

/// A submit every N dispatches (`FASTSLOW_WGPU_SUBMIT_EVERY`), and with
/// `FASTSLOW_WGPU_SUBMIT_GROW` after N, then 2N, 4N, ... dispatches from
/// the host's last wait: the submits counted, and the result the same.
#[test]
fn wgpu_submits_every_n_dispatches_or_after_growing_runs() {
    let expect = [(0, false, 0), (2, false, 7), (2, true, 3)];
    let mut results = Vec::new();
    for (every, grow, submits) in expect {
        let Some(b) = backend_with(&GpuOptions {
            submit_every: Some(every),
            submit_grow: Some(grow),
            ..GpuOptions::default()
        }) else {
            return;
        };
        let mut x = b.alloc(2, 64).unwrap();
        let mut y = b.alloc(2, 64).unwrap();
        let vals: Vec<f32> = (0..128).map(|i| (i % 7) as f32 * 0.25 - 0.5).collect();
        b.write_rows(&mut x, 0, &vals).unwrap();
        b.write_rows(&mut y, 0, &vals).unwrap();
        b.synchronize().unwrap();
        let before = b.gpu.stats().submits;
        // 14 dispatches: every 2 -> 7 submits; 2, 4, 8 -> after 2, 6, 14.
        for _ in 0..14 {
            b.add(&mut x, &y).unwrap();
        }
        let forced = b.gpu.stats().submits - before;
        assert_eq!(forced, submits, "every {every}, grow {grow}");
        results.push(b.read(&x).unwrap());
    }
    // x + 14 y = 15 y, the same whichever way it was submitted.
    for r in &results {
        assert_eq!(r, &results[0]);
    }
    let want: Vec<f32> = (0..128)
        .map(|i| 15.0 * ((i % 7) as f32 * 0.25 - 0.5))
        .collect();
    assert_eq!(results[0], want);
}

/// The small suite on a backend opened with `opts` (after `check` of
/// what the backend took of them), reported as `what`; nothing without an
/// adapter.
fn small_suite_with(opts: &GpuOptions, seed: u64, what: &str, check: impl FnOnce(&WgpuBackend)) {
    let Some(b) = backend_with(opts) else {
        return;
    };
    check(&b);
    let mut c = Checker::new(&b, seed);
    small_suite(&mut c);
    report(&c, what);
}

/// A Vulkan device opened without robust buffer access
/// (`GpuOptions::robust_access`: the device made by `vkCreateDevice` with
/// wgpu's own extensions and features less the two robust accesses, then
/// handed to wgpu) computes every op of the small suite as the CPU does:
/// no shader reads or writes past its bindings.
#[test]
fn wgpu_ops_without_robust_access_match_the_cpu_reference() {
    let opts = GpuOptions {
        robust_access: Some(false),
        ..GpuOptions::default()
    };
    small_suite_with(&opts, 0x70b5, "no robust buffer access", |b| {
        let vulkan = b.gpu.info.backend == fastslow_kernels_wgsl::wgpu::Backend::Vulkan;
        assert_eq!(
            b.gpu.robust_access, !vulkan,
            "robust access off on Vulkan only"
        );
    });
}

/// The shaders built with wgpu's runtime checks (index clamps, loop
/// bounding counters, division guards: `GpuOptions::shader_checks`; off by
/// default, so the rest of the suite runs without them) compute every op
/// of the small suite as the CPU does, as they do without.
#[test]
fn wgpu_ops_with_shader_checks_match_the_cpu_reference() {
    let opts = GpuOptions {
        shader_checks: Some(true),
        ..GpuOptions::default()
    };
    small_suite_with(&opts, 0x5ec4, "shaders with runtime checks", |b| {
        assert!(b.gpu.shader_checks)
    });
}

/// Argument blocks kept by content (`FASTSLOW_WGPU_ARGS_KEPT`): the small
/// suite with them; a run repeated with the same arguments writes none the
/// second time; and a stream of distinct blocks past the argument buffer's
/// capacity (a ring of 64 KiB here: the host waits for the device and
/// starts the buffer over) still computes every op with its own arguments.
#[test]
fn wgpu_kept_arguments_match_the_cpu_reference() {
    let ring = 64 << 10;
    let Some(b) = backend_with(&GpuOptions {
        args_kept: Some(true),
        args_ring: Some(ring),
        ..GpuOptions::default()
    }) else {
        return;
    };
    assert!(b.gpu.args_kept);
    let mut c = Checker::new(&b, 0xa125);
    small_suite(&mut c);
    report(&c, "kept argument blocks");

    let mut x = b.alloc(2, 64).unwrap();
    let mut y = b.alloc(2, 64).unwrap();
    let vals: Vec<f32> = (0..128).map(|i| (i % 5) as f32 * 0.5 - 1.0).collect();
    b.write_rows(&mut x, 0, &vals).unwrap();
    b.write_rows(&mut y, 0, &vals).unwrap();
    b.synchronize().unwrap();
    let run = |x: &mut _| {
        for _ in 0..4 {
            b.add(x, &y).unwrap();
        }
        b.synchronize().unwrap();
    };
    run(&mut x);
    let written = b.gpu.stats().args_written;
    run(&mut x);
    assert_eq!(
        b.gpu.stats().args_written,
        written,
        "the same run again writes no argument block"
    );
    let got = b.read(&x).unwrap();
    let want: Vec<f32> = vals.iter().map(|v| 9.0 * v).collect();
    assert_eq!(got, want);

    // Distinct blocks (each norm's eps) past the ring: kept blocks are
    // written once each until the store starts over, so more bytes than
    // the ring holds means it did; every norm has its own eps.
    let mut w = b.alloc(1, 64).unwrap();
    b.write_rows(&mut w, 0, &[1.0; 64]).unwrap();
    let mut out = b.alloc(2, 64).unwrap();
    let before = b.gpu.stats().args_written;
    let n = 10_000;
    for i in 0..n {
        b.rmsnorm(&x, &w, 1e-6 * (1 + i) as f32, &mut out).unwrap();
    }
    let written = b.gpu.stats().args_written - before;
    assert!(
        written > ring,
        "{written} bytes of arguments for {n} distinct blocks, a ring of {ring}"
    );
    let eps = 1e-6 * n as f32;
    let got = b.read(&out).unwrap();
    let xs = b.read(&x).unwrap();
    for (row_x, row_got) in xs.chunks(64).zip(got.chunks(64)) {
        let ms = row_x.iter().map(|v| v * v).sum::<f32>() / 64.0;
        for (v, g) in row_x.iter().zip(row_got) {
            let want = v / (ms + eps).sqrt();
            assert!(
                (g - want).abs() <= 2e-3 * want.abs().max(1.0),
                "{g} against {want}"
            );
        }
    }
    // A block kept before the store started over is written anew.
    run(&mut x);
    let want: Vec<f32> = vals.iter().map(|v| 13.0 * v).collect();
    assert_eq!(b.read(&x).unwrap(), want);
}

/// The expert tick recorded ahead (`GpuOptions::record_ahead`: its work a
/// command buffer of its own, recorded between ticks by `Expert::prepare`
/// and submitted whole by the tick) computes the same waypoints, bit for
/// bit, as the tick recorded as it runs, over ticks with new inputs and
/// visible lengths; a prepared tick is two submits (its recorded work, then
/// the read of its waypoints), and a tick not prepared runs directly.
#[test]
fn wgpu_ticks_recorded_ahead_match_the_ticks_recorded_as_they_run() {
    use fastslow_tests::{async_check::bits, end_to_end, random_state, random_tokens};
    let Some(direct) = backend_with(&GpuOptions {
        record_ahead: Some(false),
        ..GpuOptions::default()
    }) else {
        return;
    };
    let Some(ahead) = backend_with(&GpuOptions {
        record_ahead: Some(true),
        ..GpuOptions::default()
    }) else {
        return;
    };
    assert!(ahead.gpu.record_ahead && !direct.gpu.record_ahead);
    let cfg = Preset::Tiny.config();
    let w = synth::in_memory(&cfg, 7, fastslow_loader::DType::F16);
    let md = Model::load(direct, &w, &cfg).unwrap();
    let ma = Model::load(ahead, &w, &cfg).unwrap();
    let e = &cfg.expert;
    let frame_values = e.n_visual * cfg.backbone.hidden_size;
    let frames: Vec<Vec<f32>> = (0..6)
        .map(|i| synth::Rng::new(40 + i).vec(frame_values, 1.0))
        .collect();
    let instr = random_tokens(12, cfg.backbone.vocab_size, 1);
    let (kvd, _, n) = end_to_end::prefill(&md, &instr, &frames);
    let (kva, _, _) = end_to_end::prefill(&ma, &instr, &frames);
    let mut wsd = md.expert.workspace(&md.backend).unwrap();
    let mut wsa = ma.expert.workspace(&ma.backend).unwrap();
    let unprepared = 5;
    for t in 0..9u64 {
        let state = random_state(e.state_dim, 100 + t);
        let frame = synth::Rng::new(200 + t).vec(frame_values, 1.0);
        let visible = n - (t as usize % 3) * e.n_visual;
        let want = md
            .expert
            .forward(&md.backend, &state, &frame, &kvd, visible, &mut wsd)
            .unwrap();
        let before = ma.backend.gpu.stats();
        let got = ma
            .expert
            .forward(&ma.backend, &state, &frame, &kva, visible, &mut wsa)
            .unwrap();
        let after = ma.backend.gpu.stats();
        assert_eq!(bits(&got), bits(&want), "tick {t}: waypoints");
        if t >= 1 && t != unprepared + 1 {
            // Tick 0 runs its work as it records it, then records it ahead
            // (the first tick on a cache buffer); every prepared tick after
            // it replays: its recorded work's submit, then the read's.
            assert_eq!(after.submits - before.submits, 2, "tick {t}: submits");
            assert_eq!(
                after.dispatches, before.dispatches,
                "tick {t}: recorded ahead"
            );
        }
        if t == unprepared + 1 {
            assert!(
                after.dispatches > before.dispatches,
                "tick {t}: ran directly"
            );
        }
        if t != unprepared {
            ma.expert.prepare(&ma.backend, &kva, &mut wsa).unwrap();
        }
    }
    println!(
        "9 expert ticks on {}, recorded ahead and as they run: the same waypoints, bit for bit",
        ma.backend.name()
    );
}
