//! Every op of every device backend against the CPU reference (see
//! `fastslow_tests::ops`). Skips, saying so, where the device is absent.

use fastslow::cuda::CudaBackend;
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

/// The harness itself, CPU against CPU on the small shapes: every check runs
/// and reports exact agreement (guards against a harness that compares nothing).
#[test]
fn the_harness_runs_on_the_cpu_backend() {
    use fastslow::backend::{Act, AttnShape};
    let b = fastslow::CpuBackend;
    let mut c = Checker::new(&b, 7);
    c.rmsnorm(4, 128);
    c.gather_add(10, 64);
    c.linear(5, 172, 64, true, Act::Silu);
    c.swiglu(3, 64, 172);
    c.linear_residual(3, 172, 64);
    c.rmsnorm_projection(4, 128, 96, false);
    c.rmsnorm_projection(2, 64, 172, true);
    let tiny = AttnShape {
        heads: 4,
        kv_heads: 2,
        head_dim: 32,
    };
    c.causal(tiny, 40, 4);
    c.expert(tiny, 128, &[0, 3, 100], 10);
    assert!(c.results.len() > 20, "{} checks", c.results.len());
    assert!(
        c.results.iter().all(|r| r.rel_l2 == 0.0),
        "{:?}",
        c.results.iter().find(|r| r.rel_l2 != 0.0)
    );
}
