//! fastslow's CUDA backend: `.cu` sources compiled with NVRTC and launched
//! through cudarc. This crate knows device buffers, shapes and launches,
//! nothing of the model or the schedule.
//!
//! Status: skeleton. The kernels are issue 3; until then the engine runs on
//! the CPU reference backend only.
