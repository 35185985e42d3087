//! Backend-erased handles: one model and one agent type over the CPU, CUDA
//! and wgpu backends, so that the C ABI ([`crate`]) and the Python package
//! (`python/`) pick the backend with a string at run time instead of a type
//! parameter. Everything here is a thin dispatch to the engine's
//! [`fastslow::Model`] and [`fastslow::Agent`]; errors are the engine's.

use fastslow::agent::{Agent, AgentConfig, EgoState, TickOutput};
use fastslow::backend::Backend;
use fastslow::checkpoint::{Checkpoint, ModelConfig, WeightSource};
use fastslow::cpu::CpuBackend;
use fastslow::cuda::CudaBackend;
use fastslow::synth::{self, Preset};
use fastslow::wgpu::WgpuBackend;
use fastslow::{EngineError, Model, Result};
use fastslow_loader::DType;
use std::path::Path;
use std::sync::Arc;

/// Which backend a model runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendKind {
    /// The f32 CPU reference.
    Cpu,
    /// Hand-written CUDA kernels on this device ordinal.
    Cuda(usize),
    /// WGSL kernels on the wgpu adapter that `WGPU_BACKEND` / `WGPU_ADAPTER_NAME` choose.
    Wgpu,
}

impl std::str::FromStr for BackendKind {
    type Err = EngineError;
    fn from_str(s: &str) -> Result<BackendKind> {
        match s {
            "cpu" => Ok(BackendKind::Cpu),
            "cuda" => Ok(BackendKind::Cuda(0)),
            "wgpu" => Ok(BackendKind::Wgpu),
            _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(ordinal)) => Ok(BackendKind::Cuda(ordinal)),
                _ => Err(EngineError::input(format!(
                    "unknown backend `{s}` (cpu, cuda, cuda:N or wgpu)"
                ))),
            },
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BackendKind::Cpu => f.write_str("cpu"),
            BackendKind::Cuda(0) => f.write_str("cuda"),
            BackendKind::Cuda(i) => write!(f, "cuda:{i}"),
            BackendKind::Wgpu => f.write_str("wgpu"),
        }
    }
}

/// The engine's error classes, as the bindings report them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Bad arguments or tick input: a token past the vocabulary, a frame of the wrong width.
    Input,
    /// An unusable checkpoint or file (the message names the file, the tensor and the problem).
    Load,
    /// A device failure: no driver, a failed launch.
    Backend,
    /// An allocation the device cannot hold, refused before it was made
    /// (the message gives the bytes needed and free).
    OutOfMemory,
}

impl ErrorKind {
    pub fn of(e: &EngineError) -> ErrorKind {
        if matches!(e, EngineError::Input(_)) {
            ErrorKind::Input
        } else if matches!(e, EngineError::Load(_) | EngineError::Io { .. }) {
            ErrorKind::Load
        } else if matches!(e, EngineError::OutOfMemory { .. }) {
            ErrorKind::OutOfMemory
        } else {
            ErrorKind::Backend
        }
    }
}

enum Models {
    Cpu(Arc<Model<CpuBackend>>),
    Cuda(Arc<Model<CudaBackend>>),
    Wgpu(Arc<Model<WgpuBackend>>),
}

/// A model on one backend, shared by any number of agents.
pub struct DynModel {
    models: Models,
    kind: BackendKind,
    device: String,
    source: String,
}

impl std::fmt::Debug for DynModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DynModel")
            .field("backend", &self.kind)
            .field("device", &self.device)
            .field("source", &self.source)
            .finish()
    }
}

fn upload<B: Backend>(backend: B, src: &dyn WeightSource, cfg: &ModelConfig) -> Result<Model<B>> {
    let model = Model::load(backend, src, cfg)?;
    model.backend.synchronize()?;
    Ok(model)
}

impl DynModel {
    /// Opens and validates a checkpoint directory (what `fastslow inspect`
    /// checks), then uploads it to `backend`.
    pub fn load(dir: &Path, backend: BackendKind) -> Result<DynModel> {
        let ck = Checkpoint::open(dir)?;
        let cfg = ck.config.clone();
        Self::from_weights(&ck, &cfg, backend, dir.display().to_string())
    }

    /// A random model of a preset built in memory (f32 weights, the same as
    /// `fastslow synth --preset P --seed S` writes): for tests and demos.
    pub fn synthetic(preset: Preset, seed: u64, backend: BackendKind) -> Result<DynModel> {
        let cfg = preset.config();
        let weights = synth::in_memory(&cfg, seed, DType::F32);
        Self::from_weights(
            &weights,
            &cfg,
            backend,
            format!("{preset:?} preset, seed {seed}").to_lowercase(),
        )
    }

    /// Uploads weights already validated against `cfg`.
    pub fn from_weights(
        src: &dyn WeightSource,
        cfg: &ModelConfig,
        backend: BackendKind,
        source: String,
    ) -> Result<DynModel> {
        let (models, device) = match backend {
            BackendKind::Cpu => {
                let m = upload(CpuBackend, src, cfg)?;
                let name = m.backend.name();
                (Models::Cpu(Arc::new(m)), name)
            }
            BackendKind::Cuda(ordinal) => {
                let m = upload(CudaBackend::new(ordinal)?, src, cfg)?;
                let name = m.backend.name();
                (Models::Cuda(Arc::new(m)), name)
            }
            BackendKind::Wgpu => {
                let m = upload(WgpuBackend::new()?, src, cfg)?;
                let name = m.backend.name();
                (Models::Wgpu(Arc::new(m)), name)
            }
        };
        Ok(DynModel {
            models,
            kind: backend,
            device,
            source,
        })
    }

    pub fn config(&self) -> &ModelConfig {
        match &self.models {
            Models::Cpu(m) => &m.config,
            Models::Cuda(m) => &m.config,
            Models::Wgpu(m) => &m.config,
        }
    }

    pub fn backend(&self) -> BackendKind {
        self.kind
    }

    /// The backend's own name ("cpu", "cuda:0 NVIDIA H100 ...", the wgpu adapter).
    pub fn device(&self) -> &str {
        &self.device
    }

    /// Where the weights came from (a directory, or the preset).
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Values of one frame: `n_visual * hidden_size`.
    pub fn frame_len(&self) -> usize {
        let c = self.config();
        c.expert.n_visual * c.backbone.hidden_size
    }
}

// Boxed: the agents differ in size by backend.
enum Agents {
    Cpu(Box<Agent<CpuBackend>>),
    Cuda(Box<Agent<CudaBackend>>),
    Wgpu(Box<Agent<WgpuBackend>>),
}

/// Runs `$body` with `$a` bound to the agent of whichever backend it is on.
macro_rules! dispatch {
    ($agents:expr, $a:ident => $body:expr) => {
        match $agents {
            Agents::Cpu($a) => $body,
            Agents::Cuda($a) => $body,
            Agents::Wgpu($a) => $body,
        }
    };
}

/// One agent (its own cache and schedule) on a model.
pub struct DynAgent {
    agents: Agents,
    frame_len: usize,
    n_waypoints: usize,
}

impl std::fmt::Debug for DynAgent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DynAgent")
            .field("config", self.config())
            .finish()
    }
}

impl DynAgent {
    /// A new agent on `model` (which it keeps alive).
    pub fn new(model: &DynModel, cfg: AgentConfig) -> Result<DynAgent> {
        let agents = match &model.models {
            Models::Cpu(m) => Agents::Cpu(Box::new(Agent::new(m.clone(), cfg)?)),
            Models::Cuda(m) => Agents::Cuda(Box::new(Agent::new(m.clone(), cfg)?)),
            Models::Wgpu(m) => Agents::Wgpu(Box::new(Agent::new(m.clone(), cfg)?)),
        };
        Ok(DynAgent {
            agents,
            frame_len: model.frame_len(),
            n_waypoints: model.config().expert.n_waypoints,
        })
    }

    pub fn config(&self) -> &AgentConfig {
        dispatch!(&self.agents, a => a.config())
    }

    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    pub fn n_waypoints(&self) -> usize {
        self.n_waypoints
    }

    /// A new instruction: the history is dropped, the cache rebuilt at the next tick.
    pub fn set_instruction(&mut self, tokens: &[u32]) -> Result<()> {
        dispatch!(&mut self.agents, a => a.set_instruction(tokens))
    }

    /// A runtime notice, inserted after the frames seen so far.
    pub fn notice(&mut self, tokens: &[u32]) -> Result<()> {
        dispatch!(&mut self.agents, a => a.notice(tokens))
    }

    /// A new episode: instruction, history, cache and tick count cleared.
    pub fn reset(&mut self) {
        dispatch!(&mut self.agents, a => a.reset())
    }

    /// One 50 ms tick: `frame` is the current frame's `n_visual x hidden` visual tokens.
    pub fn tick(&mut self, frame: &[f32], ego: &EgoState) -> Result<TickOutput> {
        dispatch!(&mut self.agents, a => a.tick(frame, ego))
    }

    /// Between ticks: the next expert tick recorded ahead where the backend
    /// does that (wgpu with `FASTSLOW_WGPU_RECORD_AHEAD=1`).
    pub fn prepare(&mut self) -> Result<()> {
        dispatch!(&mut self.agents, a => a.prepare())
    }

    /// Slow-system work queued or running now (always `false` in `Sync`).
    pub fn slow_busy(&self) -> bool {
        dispatch!(&self.agents, a => a.slow_busy())
    }

    /// The last slow-system failure, until a rebuild succeeds.
    pub fn degraded(&self) -> Option<String> {
        dispatch!(&self.agents, a => a.degraded().map(str::to_string))
    }

    /// Blocks until the slow system has nothing queued or running.
    pub fn wait_slow_idle(&self) {
        dispatch!(&self.agents, a => a.wait_slow_idle())
    }
}

/// Token ids from a signed source (Python ints, C arrays): negative or
/// past `u32` ids are refused here; the agent checks the vocabulary.
pub fn token_ids(what: &str, ids: &[i64]) -> Result<Vec<u32>> {
    ids.iter()
        .map(|&t| {
            u32::try_from(t)
                .map_err(|_| EngineError::input(format!("{what}: token id {t} is not a valid id")))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backend_names_round_trip() {
        for s in ["cpu", "cuda", "cuda:3", "wgpu"] {
            let k: BackendKind = s.parse().unwrap();
            assert_eq!(k.to_string(), s);
        }
        let e = "tpu".parse::<BackendKind>().unwrap_err().to_string();
        assert!(e.contains("unknown backend `tpu`"), "{e}");
        assert!("cuda:x".parse::<BackendKind>().is_err());
    }

    #[test]
    fn tiny_agent_ticks_through_the_handles() {
        let model = DynModel::synthetic(Preset::Tiny, 0, BackendKind::Cpu).unwrap();
        assert_eq!(model.frame_len(), 4 * 128);
        let mut agent = DynAgent::new(&model, AgentConfig::default()).unwrap();
        drop(model);
        let err = agent.tick(&[0.0; 512], &EgoState::default()).unwrap_err();
        assert_eq!(ErrorKind::of(&err), ErrorKind::Input);
        agent.set_instruction(&[1, 5, 9]).unwrap();
        let out = agent.tick(&[0.1; 512], &EgoState::default()).unwrap();
        assert_eq!(out.waypoints.len(), 5);
        assert!(out.waypoints.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(token_ids("x", &[1, 2]).unwrap(), vec![1, 2]);
        assert!(token_ids("x", &[-1]).is_err());
    }
}
