//! fastslow's portable backend: `.wgsl` sources run through wgpu. This crate
//! knows device buffers, shapes and launches, nothing of the model or the
//! schedule.
//!
//! Status: skeleton. The kernels are issue 4; until then the engine runs on
//! the CPU reference backend only.
