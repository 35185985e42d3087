//! fastslow's portable backend: `.wgsl` sources run through wgpu. This crate
//! knows device buffers, shapes and launches, nothing of the model or the
//! schedule; `fastslow::wgpu` adapts it to the engine's backend trait.
//!
//! - [`gpu`]: adapter selection (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME`), the
//!   device, row-chunked buffers, the one pending command encoder that every
//!   op records into, the argument ring and the caches of pipelines and bind
//!   groups.
//! - [`shaders`]: the WGSL sources (`src/*.wgsl`, one kernel family per file)
//!   and the preludes that pick the storage type (f16 or f32).
//! - [`ops`]: one launch function per kernel family.
//!
//! The device is opened in `device.rs` (with or without Vulkan's robust
//! buffer access). `wgpu` itself is re-exported, for the adapter's types.

mod device;
pub mod gpu;
pub mod ops;
pub mod shaders;

pub use gpu::{Buf, DevTensor, Gpu, GpuOptions, ProfileTotals, Recorded, Storage};
pub use shaders::Reduce;
pub use wgpu;

/// Errors of the wgpu kernels.
#[derive(Debug, thiserror::Error)]
pub enum WgpuError {
    /// No adapter, or none matching `WGPU_BACKEND` / `WGPU_ADAPTER_NAME`.
    #[error("no wgpu adapter: {0}")]
    NoAdapter(String),
    /// Requesting the device failed, or the device reported an error.
    #[error("wgpu device: {0}")]
    Device(String),
    /// Arguments that do not fit the kernel (shape, size or limit).
    #[error("wgpu shape mismatch: {0}")]
    Shape(String),
}

pub type Result<T, E = WgpuError> = std::result::Result<T, E>;
