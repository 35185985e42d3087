//! fastslow: asynchronous fast-slow inference for vision-language-action
//! driving agents (a frozen LLaMA backbone caching its KV state every K ticks,
//! a small action expert reading that cache at every 50 ms tick).
//!
//! - [`backend`]: the op trait every backend implements; [`cpu`]: the reference;
//!   [`cuda`]: hand-written CUDA kernels; [`wgpu`]: WGSL kernels on any adapter.
//! - [`bench`](mod@bench): per-stage timings next to their bandwidth and FLOP floors;
//!   [`figures`]: its `results.json` and plots, drawn by [`plot`] (a small
//!   scene rendered to SVG and to PNG, with its own encoder and font).
//! - [`model`]: the backbone, the LMDrive heads and the expert, written once.
//! - [`cache`]: the double-buffered KV cache with published lengths.
//! - [`agent`]: the per-tick schedule of the `fastslow`, `legacy` and `frameskip` modes.
//! - [`checkpoint`]: opening and validating a checkpoint directory; [`synth`]: random ones.

pub mod agent;
pub mod backend;
pub mod bench;
pub mod cache;
pub mod checkpoint;
pub mod cli;
pub mod cpu;
pub mod cuda;
pub mod error;
pub mod figures;
pub mod gate;
pub mod memory;
pub mod model;
pub mod plot;
pub mod slow;
pub mod soak;
pub mod synth;
pub mod upload;
pub mod wgpu;

pub use agent::{
    Agent, AgentConfig, EgoState, Execution, Invalidation, Mode, SlowWork, TickOutput,
};
pub use backend::Backend;
pub use checkpoint::{Checkpoint, ModelConfig};
pub use cpu::CpuBackend;
pub use error::{EngineError, Result};
pub use model::Model;
