//! Every op of every device backend against the CPU reference (see
//! `fastslow_tests::ops`). Skips, saying so, where the device is absent.

use fastslow::cuda::CudaBackend;
use fastslow_kernels_cuda::ops::expert_stack::StackOptions;
use fastslow_tests::ops::{Checker, OP_TOL};

#[test]
fn cuda_ops_match_the_cpu_reference() {
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine; the CUDA ops were not run (the NVRTC compile test still checks every source)");
        return;
    }
    let b = CudaBackend::new(0).expect("a CUDA device");
    let mut c = Checker::new(&b, 0x5eed);
    c.all();
    let worst = c
        .results
        .iter()
        .max_by(|a, b| a.rel_l2.total_cmp(&b.rel_l2))
        .unwrap();
    for r in &c.results {
        println!("{:<90} rel L2 {:.2e}", r.op, r.rel_l2);
    }
    println!(
        "{} op checks on {} passed; worst {} at {:.2e} (tolerance {OP_TOL:e})",
        c.results.len(),
        fastslow::Backend::name(&b),
        worst.op,
        worst.rel_l2
    );
}

/// The expert's layers as one persistent kernel (`expert_stack.cu`, switched
/// on here whatever `FASTSLOW_EXPERT_STACK` says) against the CPU's layers
/// op by op and against the CUDA ops themselves; it must run fused at every
/// shape it takes, and the tiny preset's (d_ff 172) must fall back.
#[test]
fn cuda_expert_stack_matches_the_cpu_reference() {
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine; the fused expert stack was not run (the NVRTC compile test still checks its source)");
        return;
    }
    // Both grid barriers (FASTSLOW_STACK_BARRIER=count: the counting one),
    // with cache splits and with one item a head (FASTSLOW_STACK_SPLITS=1),
    // each ring: the consumer's own copies and the producer warp's
    // (FASTSLOW_STACK_PRODUCER=1).
    for producer_warp in [false, true] {
        for (counting, whole_heads) in [(false, false), (true, false), (true, true)] {
            check_stack(StackOptions {
                counting_barrier: counting,
                whole_heads,
                producer_warp,
            });
        }
    }
}

fn check_stack(options: StackOptions) {
    let mut b = CudaBackend::new(0).expect("a CUDA device");
    b.fused_expert = true;
    b.stack_options = options;
    let mut c = Checker::new(&b, 0x57ac);
    let fused = c.expert_stacks();
    for r in &c.results {
        if r.op.starts_with("expert_stack") {
            println!("{:<140} rel L2 {:.2e}", r.op, r.rel_l2);
        }
    }
    assert_eq!(fused, [true, true, true, false], "which shapes ran fused");
    println!("{options:?}: passed");
}

/// The expert attention's cluster kernel (with the resident kernel off) at
/// every cluster size it may take (`FASTSLOW_ATTN_CLUSTER_BLOCKS`, set here
/// on the handle whatever the environment says): 2, 3 and 5 blocks (1, 2 and 4 cache splits, so up to
/// 1088 keys in one split) and the occupancy's fit, on LLaMA-7B's heads at
/// lengths that leave splits empty, split unevenly and fill the cache.
#[test]
fn cuda_ops_at_every_expert_cluster_size_match_the_cpu_reference() {
    use fastslow::backend::AttnShape;
    use fastslow_kernels_cuda::ops::attention::ClusterBlocks;
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine; the cluster sizes were not run (the NVRTC compile test still checks the source)");
        return;
    }
    let llama = AttnShape {
        heads: 32,
        kv_heads: 32,
        head_dim: 128,
    };
    let mut b = CudaBackend::new(0).expect("a CUDA device");
    // The resident kernel (on by default on sm_90) would take these shapes.
    b.gpu.attn_resident = 0;
    if !b.gpu.attn_cluster {
        println!("SKIPPED: no thread block clusters on this device (sm_90 and newer, FASTSLOW_ATTN_CLUSTER not 0); the global merge runs instead");
        return;
    }
    for blocks in [
        ClusterBlocks::AtMost(2),
        ClusterBlocks::AtMost(3),
        ClusterBlocks::AtMost(5),
        ClusterBlocks::Fit,
    ] {
        // Each check makes its caches, and so its scratch, after this.
        b.gpu.attn_cluster_blocks = blocks;
        let mut c = Checker::new(&b, 0xc1u64);
        c.expert(llama, 1088, &[0, 5, 137, 416, 1088], 10);
        let worst = c.results.iter().map(|r| r.rel_l2).fold(0.0f64, f64::max);
        println!(
            "clusters of {blocks}: {} checks passed, worst rel L2 {worst:.2e} (tolerance {OP_TOL:e})",
            c.results.len()
        );
    }
}

/// The expert attention with every block's keys resident in shared memory
/// (`FASTSLOW_ATTN_RESIDENT`, set here on the handle whatever the
/// environment says) at 2 tiles and the most the device holds, each
/// on 4 and 8 warps (`FASTSLOW_ATTN_RESIDENT_WARPS`): one
/// block a head (no merge) up to 128 / 256 keys, several merged past that,
/// on LLaMA-7B's heads and on the other head_dims whose rows fit one tile.
#[test]
fn cuda_ops_with_resident_expert_keys_match_the_cpu_reference() {
    use fastslow::backend::AttnShape;
    use fastslow_kernels_cuda::ops::attention::{expert_splits, resident_blocks, AttnGeom};
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine; the resident expert attention was not run (the NVRTC compile test still checks the source)");
        return;
    }
    let mut b = CudaBackend::new(0).expect("a CUDA device");
    let most = b.gpu.attn_resident_max;
    let mut tiles: Vec<usize> = [2, most]
        .into_iter()
        .filter(|&t| t >= 1 && t <= most)
        .collect();
    tiles.dedup();
    if tiles.is_empty() {
        println!("SKIPPED: this device's shared memory a block holds no resident tile");
        return;
    }
    let shapes = [
        (
            AttnShape {
                heads: 32,
                kv_heads: 32,
                head_dim: 128,
            },
            1088,
            10,
            vec![0, 5, 200, 257, 440, 1088],
        ),
        (
            AttnShape {
                heads: 32,
                kv_heads: 32,
                head_dim: 128,
            },
            448,
            10,
            vec![5, 257, 440, 448],
        ),
        (
            AttnShape {
                heads: 8,
                kv_heads: 4,
                head_dim: 64,
            },
            600,
            8,
            vec![0, 63, 300, 600],
        ),
        (
            AttnShape {
                heads: 4,
                kv_heads: 4,
                head_dim: 32,
            },
            300,
            1,
            vec![1, 129, 300],
        ),
        (
            AttnShape {
                heads: 2,
                kv_heads: 2,
                head_dim: 16,
            },
            200,
            16,
            vec![0, 70, 200],
        ),
    ];
    // Every shape at the fewest and the most tiles, LLaMA-7B's on both warp
    // counts at each (the default's 4 tiles of 4 warps also run in
    // cuda_ops_match_the_cpu_reference on sm_90); on sm_90 and newer each
    // again with the blocks of a head as one cluster
    // (FASTSLOW_ATTN_RESIDENT_CLUSTER: where 2 to 8 blocks a head), and with
    // block 1 pushing into block 0 (FASTSLOW_ATTN_RESIDENT_PUSH: where 2).
    let sm90 = b
        .gpu
        .arch
        .trim_start_matches("sm_")
        .parse::<u32>()
        .unwrap_or(0)
        >= 90;
    let cluster_runs: &[(bool, bool)] = if sm90 {
        &[(false, false), (true, false), (true, true)]
    } else {
        &[(false, false)]
    };
    for (t, warps, (cluster, push)) in tiles
        .iter()
        .flat_map(|&t| [(t, 4), (t, 8)])
        .flat_map(|(t, w)| cluster_runs.iter().map(move |&c| (t, w, c)))
    {
        b.gpu.attn_resident = t;
        b.gpu.attn_resident_warps = warps;
        b.gpu.attn_resident_cluster = cluster;
        b.gpu.attn_resident_push = push;
        let every_shape = (t == tiles[0] && warps == 4) || (t == most && warps == 8);
        for (shape, capacity, n_q, visible) in
            shapes
                .iter()
                .take(if every_shape { shapes.len() } else { 1 })
        {
            let geom = AttnGeom {
                heads: shape.heads,
                kv_heads: shape.kv_heads,
                head_dim: shape.head_dim,
            };
            let splits = expert_splits(b.gpu.sm_count, geom.kv_heads, *capacity);
            let taken = resident_blocks(&b.gpu, geom, *n_q, *capacity, splits);
            assert!(
                taken.is_some(),
                "{t} tiles must take {shape:?} over {capacity} (splits {splits})"
            );
            let mut c = Checker::new(&b, 0x7e5u64 + t as u64);
            c.expert(*shape, *capacity, visible, *n_q);
            let worst = c.results.iter().map(|r| r.rel_l2).fold(0.0f64, f64::max);
            let mode = taken.map_or(0, |(_, n)| {
                fastslow_kernels_cuda::ops::attention::resident_cluster_mode(cluster, push, n)
            });
            let merge = match (taken, mode) {
                (Some((_, 1)), _) => "none",
                (_, 2) => "pushed into block 0",
                (_, 1) => "through a cluster",
                _ => "through L2",
            };
            println!(
                "{t} tiles a block of {warps} warps, {:?} blocks a head (merge {merge}), {shape:?} over {capacity}: {} checks passed, worst rel L2 {worst:.2e} (tolerance {OP_TOL:e})",
                taken.map(|(_, n)| n),
                c.results.len()
            );
        }
    }
}

/// The harness itself, CPU against CPU on the small shapes: every check runs
/// and reports exact agreement (guards against a harness that compares nothing).
#[test]
fn the_harness_runs_on_the_cpu_backend() {
    use fastslow::backend::{Act, AttnShape};
    let b = fastslow::CpuBackend;
    let mut c = Checker::new(&b, 7);
    c.rmsnorm(4, 128);
    c.gather_add(10, 64);
    c.write_rows_concat(3, 2, 64);
    c.linear(5, 172, 64, true, Act::Silu);
    c.swiglu(3, 64, 172);
    c.linear_residual(3, 172, 64);
    c.rmsnorm_projection(4, 128, 96, false);
    c.rmsnorm_projection(2, 64, 172, true);
    c.residual_then_prenorm(3, 172, 64, 96, false);
    c.residual_then_prenorm(2, 64, 64, 172, true);
    let tiny = AttnShape {
        heads: 4,
        kv_heads: 2,
        head_dim: 32,
    };
    c.causal(tiny, 40, 4);
    c.expert(tiny, 128, &[0, 3, 100], 10);
    assert!(
        !c.expert_stack(tiny, 64, 96, 2, 10, 64, &[0, 40]),
        "the CPU has no fused stack"
    );
    assert!(c.results.len() > 20, "{} checks", c.results.len());
    assert!(
        c.results.iter().all(|r| r.rel_l2 == 0.0),
        "{:?}",
        c.results.iter().find(|r| r.rel_l2 != 0.0)
    );
}

/// Weight uploads through the page-locked staging slots (`staged_upload`):
/// an F16 tensor of 80 MB (four pieces through three 24 MiB slots, so the
/// slots are reused) and an F32 + BF16 stack, read back equal to the values
/// rounded to fp16, bit for bit; after `finish_uploads` freed the slots, the
/// next upload makes them again.
#[test]
fn cuda_staged_upload_round_trips() {
    use fastslow::checkpoint::{MemoryWeights, WeightSource};
    use fastslow::Backend;
    use fastslow_loader::DType;
    use half::{bf16, f16};
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine; the staged upload was not run");
        return;
    }
    let mut b = CudaBackend::new(0).expect("a CUDA device");
    b.staged_upload = true;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 8.0
    };
    let cols = 4096;
    let big: Vec<f16> = (0..10_240 * cols).map(|_| f16::from_f32(next())).collect();
    let big_bytes: Vec<u8> = big.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut w = MemoryWeights {
        tensors: Default::default(),
    };
    w.tensors
        .insert("big".into(), (DType::F16, vec![10_240, cols], big_bytes));
    for round in 0..2 {
        let t = b.upload(&w.tensor("big").unwrap()).unwrap();
        let back = b.read(&t).unwrap();
        assert!(
            back.iter()
                .zip(&big)
                .all(|(g, w)| g.to_bits() == w.to_f32().to_bits()),
            "round {round}: the F16 tensor came back changed"
        );
        let a: Vec<f32> = (0..700 * cols).map(|_| next()).collect();
        let c: Vec<bf16> = (0..300 * cols).map(|_| bf16::from_f32(next())).collect();
        let a_bytes: Vec<u8> = a.iter().flat_map(|v| v.to_le_bytes()).collect();
        let c_bytes: Vec<u8> = c.iter().flat_map(|v| v.to_le_bytes()).collect();
        w.tensors
            .insert("a".into(), (DType::F32, vec![700, cols], a_bytes));
        w.tensors
            .insert("c".into(), (DType::BF16, vec![300, cols], c_bytes));
        let t = b
            .upload_stacked(&[w.tensor("a").unwrap(), w.tensor("c").unwrap()])
            .unwrap();
        let want: Vec<f32> = a
            .iter()
            .map(|&v| f16::from_f32(v).to_f32())
            .chain(c.iter().map(|v| f16::from_f32(v.to_f32()).to_f32()))
            .collect();
        let back = b.read(&t).unwrap();
        assert_eq!(back.len(), want.len());
        assert!(
            back.iter()
                .zip(&want)
                .all(|(g, w)| g.to_bits() == w.to_bits()),
            "round {round}: the F32 + BF16 stack came back changed"
        );
        b.finish_uploads().unwrap();
    }
    println!(
        "staged uploads on {}: 80 MB F16 and a 16 MB F32 + BF16 stack, twice, equal bit for bit",
        b.name()
    );
}
