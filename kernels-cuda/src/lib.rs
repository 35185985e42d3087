//! fastslow's CUDA kernels: CUDA C sources (`src/*.cu`, one kernel family a
//! file) compiled with NVRTC for the device's own architecture when a
//! [`Gpu`] starts, and their launch wrappers. This crate knows device
//! buffers, shapes and launches, nothing of the model or the schedule.
//!
//! Conventions shared by every kernel: tensors are row-major, one token a
//! row; storage is fp16 (`__half`), accumulation fp32; a weight matrix is
//! `[out, in]`; device pointers travel as raw `u64` so that a launch can
//! point into the middle of a buffer (a cache layer, a row offset). Every
//! launch goes on the [`Gpu`]'s one non-null stream, so a tick can be
//! captured into a CUDA graph.
//!
//! Nothing here needs a GPU to compile: [`compile_all`] runs NVRTC alone,
//! which is how CI checks every source for sm_86 and sm_90.

// Launch wrappers take every pointer and size of their kernel.
#![allow(clippy::too_many_arguments)]

mod compile;
mod gpu;
pub mod ops;
mod profile;
mod staging;
mod trace;

pub use compile::{
    compile_all, compile_all_with, compile_source, compile_source_with, cuda_include_dirs,
    nvrtc_available, Source, BENCH_SOURCES, EXPERT_ATTENTION_SHAPES, SOURCES, SWITCHED_SOURCES,
};
pub use gpu::{driver_available, DevBuf, Gpu, GpuGraph, Timer};
pub use profile::KernelTimes;
pub use staging::{Fill, Staging};
pub use trace::{BlockRow, BlockTimes};

/// Errors of the CUDA backend. None of them panics.
#[derive(Debug, thiserror::Error)]
pub enum CudaError {
    #[error("no CUDA driver: {0}")]
    NoDriver(String),
    #[error("NVRTC is not available: {0}")]
    NoNvrtc(String),
    #[error("NVRTC could not compile {source_name} for {arch}:\n{log}")]
    Compile {
        source_name: String,
        arch: String,
        log: String,
    },
    #[error("CUDA driver: {0}")]
    Driver(#[from] cudarc::driver::DriverError),
    #[error("{0}")]
    Shape(String),
}

pub type Result<T, E = CudaError> = std::result::Result<T, E>;

/// Activation codes shared with the kernels (`act` argument).
pub const ACT_NONE: i32 = 0;
pub const ACT_RELU: i32 = 1;
pub const ACT_SILU: i32 = 2;
