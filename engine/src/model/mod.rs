//! The models, written once against [`Backend`]: the backbone (slow system)
//! with LMDrive's heads, and the action expert (fast system).

pub mod backbone;
pub mod expert;
pub mod mlp;
pub mod names;
pub mod transformer;

use crate::backend::{Backend, KvShape};
use crate::checkpoint::{ModelConfig, WeightSource};
use crate::error::Result;
pub use backbone::{Backbone, HeadsOut, HeadsWorkspace, LmdriveHeads, Piece};
pub use expert::{Expert, ExpertWorkspace};
pub use transformer::{LayerWeights, Workspace};

/// Everything loaded on one backend.
pub struct Model<B: Backend> {
    pub backend: B,
    pub config: ModelConfig,
    pub backbone: Backbone<B>,
    pub heads: LmdriveHeads<B>,
    pub expert: Expert<B>,
}

impl<B: Backend> Model<B> {
    /// Uploads every weight from `src` (already validated against `config`).
    pub fn load(backend: B, src: &dyn WeightSource, config: &ModelConfig) -> Result<Self> {
        let counts: Vec<String> = src
            .dtype_counts()
            .iter()
            .map(|(d, n)| format!("{n} {d}"))
            .collect();
        tracing::info!(
            "loading weights ({}) onto {}; {}",
            counts.join(", "),
            backend.name(),
            storage_note(backend.value_bytes(), &src.dtype_counts())
        );
        let backbone = Backbone::load(&backend, src, &config.backbone)?;
        let heads = LmdriveHeads::load(&backend, src)?;
        let expert = Expert::load(&backend, src, &config.expert, config.backbone.hidden_size)?;
        backend.finish_uploads()?;
        Ok(Model {
            backend,
            config: config.clone(),
            backbone,
            heads,
            expert,
        })
    }

    /// The shape of one KV cache buffer of `capacity` positions.
    pub fn kv_shape(&self, capacity: usize) -> KvShape {
        let c = &self.config.backbone;
        KvShape {
            layers: c.num_hidden_layers,
            kv_heads: c.num_key_value_heads,
            head_dim: c.head_dim,
            capacity,
        }
    }
}

fn storage_note(
    value_bytes: usize,
    counts: &std::collections::BTreeMap<fastslow_loader::DType, usize>,
) -> String {
    let stored: Vec<&str> = counts.keys().map(|d| d.as_str()).collect();
    let target = if value_bytes == 4 { "F32" } else { "F16" };
    if stored == [target] {
        format!("stored as {target}, no conversion")
    } else {
        format!(
            "converting {} to {target}: the backend stores {target} and accumulates in f32",
            stored.join("/")
        )
    }
}
