//! The CUDA backend end to end on the tiny preset against the CPU reference
//! (`fastslow_tests::end_to_end`: prefill, expert, golden equivalence in
//! millimetres, a 200-tick replay). Skips, saying so, without a CUDA driver.

use fastslow::cuda::CudaBackend;

#[test]
fn cuda_prefill_replay_and_golden_match_the_cpu() {
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine");
        return;
    }
    fastslow_tests::end_to_end::against_cpu(CudaBackend::new(0).expect("a CUDA device"));
}

/// `Execution::Async` on the card: the slow system on a second stream of
/// the same context racing the ticks; every tick against the CPU expert on
/// the state it reports (within the kernels' tolerance). 2000 ticks by
/// default; `FASTSLOW_STRESS_TICKS=100000` is issue 6's full stress run
/// (`scripts/device.sh stress`).
#[test]
fn cuda_async_ticks_match_the_cpu_on_their_snapshots() {
    if !fastslow_kernels_cuda::driver_available() {
        println!("SKIPPED: no CUDA driver on this machine");
        return;
    }
    fastslow_tests::async_check::async_against_cpu(
        CudaBackend::new(0).expect("a CUDA device"),
        std::env::var("FASTSLOW_STRESS_TICKS")
            .ok()
            .map(|v| v.parse().expect("FASTSLOW_STRESS_TICKS: a tick count"))
            .unwrap_or(2000),
    );
}
