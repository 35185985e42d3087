//! A checkpoint directory: `config.json`, the backbone's (sharded)
//! safetensors with the LMDrive heads, and `expert.safetensors`. Opening one
//! validates every file, config and tensor before any compute and reports all
//! problems in one error.

use crate::model::names::{self, BackboneNames};
use fastslow_loader::{
    BackboneConfig, DType, ExpertConfig, LoadError, Problem, TensorStore, TensorView,
    EXPERT_METADATA_KEY,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File names inside a checkpoint directory.
pub const CONFIG_FILE: &str = "config.json";
pub const BACKBONE_STEM: &str = "model";
pub const EXPERT_FILE: &str = "expert.safetensors";

/// Both configs, checked against each other.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelConfig {
    pub backbone: BackboneConfig,
    pub expert: ExpertConfig,
}

impl ModelConfig {
    /// The expert must match the backbone's attention geometry one layer to one.
    pub fn compat_problems(&self, expert_file: &Path) -> Vec<Problem> {
        let (b, e) = (&self.backbone, &self.expert);
        let mut p = Vec::new();
        for (what, ev, bv) in [
            ("layers", e.layers, b.num_hidden_layers),
            ("heads", e.heads, b.num_attention_heads),
            ("kv_heads", e.kv_heads, b.num_key_value_heads),
            ("head_dim", e.head_dim, b.head_dim),
        ] {
            if ev != bv {
                p.push(Problem::file(
                    expert_file,
                    format!("expert `{what}` is {ev} but the backbone has {bv}: the expert reads the backbone's cache layer by layer"),
                ));
            }
        }
        if e.state_dim != 2 * e.n_waypoints + 6 {
            p.push(Problem::file(
                expert_file,
                format!(
                    "expert `state_dim` is {} but the state vector [prev waypoints ({}), control (3), speed (1), target (2)] has {}",
                    e.state_dim,
                    2 * e.n_waypoints,
                    2 * e.n_waypoints + 6
                ),
            ));
        }
        if e.n_waypoints != 5 {
            p.push(Problem::file(
                expert_file,
                format!(
                    "expert `n_waypoints` is {}, but LMDrive's heads and controller use 5",
                    e.n_waypoints
                ),
            ));
        }
        p
    }
}

/// Where model weights come from: a checkpoint on disk or one built in memory.
pub trait WeightSource {
    fn tensor(&self, name: &str) -> Option<TensorView<'_>>;
    /// Names of the backbone tensors.
    fn backbone_names(&self) -> BackboneNames;
    /// Tensor counts by stored dtype.
    fn dtype_counts(&self) -> BTreeMap<DType, usize>;
}

/// An opened and validated checkpoint directory.
#[derive(Debug)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: ModelConfig,
    pub backbone: TensorStore,
    pub expert: TensorStore,
    pub names: BackboneNames,
}

/// What [`Checkpoint::open`] reads from a directory, each part opened or
/// failed; [`Checkpoint::from_parts`] validates them together (tests and
/// fuzzing build the parts in memory).
#[derive(Debug)]
pub struct CheckpointParts {
    /// `config.json`.
    pub config: Result<BackboneConfig, LoadError>,
    /// The backbone's safetensors (one file or the shards of an index).
    pub backbone: Result<TensorStore, LoadError>,
    /// `expert.safetensors`; `None` when the file is absent.
    pub expert: Option<Result<TensorStore, LoadError>>,
}

impl Checkpoint {
    pub fn open(dir: &Path) -> Result<Checkpoint, LoadError> {
        if !dir.is_dir() {
            return Err(LoadError::one(Problem::file(
                dir,
                "not a checkpoint directory",
            )));
        }
        let expert_path = dir.join(EXPERT_FILE);
        let parts = CheckpointParts {
            config: BackboneConfig::from_file(&dir.join(CONFIG_FILE)),
            backbone: TensorStore::open_dir(dir, BACKBONE_STEM),
            expert: expert_path
                .exists()
                .then(|| TensorStore::open_file(&expert_path)),
        };
        Self::from_parts(dir, parts)
    }

    /// Validates the parts of the checkpoint directory `dir` against each
    /// other: every problem of every part at once.
    pub fn from_parts(dir: &Path, parts: CheckpointParts) -> Result<Checkpoint, LoadError> {
        let mut problems = Vec::new();
        let backbone_cfg = parts.config.map_err(|e| problems.extend(e.problems)).ok();
        let backbone = parts.backbone.map_err(|e| problems.extend(e.problems)).ok();
        let expert_path = dir.join(EXPERT_FILE);
        let expert = match parts.expert {
            Some(e) => e.map_err(|e| problems.extend(e.problems)).ok(),
            None => {
                problems.push(Problem::file(
                    &expert_path,
                    "absent: the action expert's weights are needed",
                ));
                None
            }
        };
        let expert_cfg = expert.as_ref().and_then(|s| {
            ExpertConfig::from_metadata(&expert_path, s.metadata(EXPERT_METADATA_KEY))
                .map_err(|e| problems.extend(e.problems))
                .ok()
        });
        let (Some(bc), Some(ec), Some(backbone), Some(expert)) =
            (backbone_cfg, expert_cfg, backbone, expert)
        else {
            return Err(LoadError { problems });
        };
        let config = ModelConfig {
            backbone: bc,
            expert: ec,
        };
        problems.extend(config.compat_problems(&expert_path));
        let names = detect_prefix(&backbone);
        problems.extend(backbone.check(
            &names::backbone_specs(&config.backbone, &names),
            &names::backbone_ignored,
        ));
        problems.extend(expert.check(
            &names::expert_specs(&config.expert, config.backbone.hidden_size),
            &|_| false,
        ));
        LoadError::check(problems)?;
        Ok(Checkpoint {
            dir: dir.to_path_buf(),
            config,
            backbone,
            expert,
            names,
        })
    }

    /// Every NaN or infinity among the weights: one problem per tensor that
    /// holds any, naming its file, the tensor, the first such value and how
    /// many there are (`fastslow inspect --check-values`). Reads every byte
    /// of every tensor in place, tensors in parallel.
    pub fn check_values(&self) -> Vec<Problem> {
        use rayon::prelude::*;
        let tensors: Vec<TensorView<'_>> = [&self.backbone, &self.expert]
            .iter()
            .flat_map(|s| s.names().map(move |n| s.get(n).expect("listed")))
            .collect();
        tensors
            .par_iter()
            .filter_map(|t| {
                let nf = fastslow_loader::dtype::non_finite(t.dtype, t.bytes)?;
                let (i, v) = nf.first;
                let what = if v.is_nan() {
                    "NaN".to_string()
                } else {
                    format!("{}", v as f32)
                };
                Some(Problem::tensor(
                    Some(t.file),
                    t.name,
                    format!(
                        "non-finite values: {} of {}, the first at index {i} ({what})",
                        nf.count,
                        t.numel()
                    ),
                ))
            })
            .collect()
    }

    /// Parameters and bytes of the backbone (with heads) and of the expert.
    pub fn sizes(&self) -> [(usize, usize, usize); 2] {
        [&self.backbone, &self.expert].map(|s| {
            s.names().fold((0, 0, 0), |(n, p, b), name| {
                let t = s.get(name).unwrap();
                (n + 1, p + t.numel(), b + t.bytes.len())
            })
        })
    }
}

fn detect_prefix(store: &TensorStore) -> BackboneNames {
    let prefix =
        if !store.contains("model.embed_tokens.weight") && store.contains("embed_tokens.weight") {
            ""
        } else {
            "model."
        };
    BackboneNames {
        prefix: prefix.into(),
    }
}

impl WeightSource for Checkpoint {
    fn tensor(&self, name: &str) -> Option<TensorView<'_>> {
        if name.starts_with("expert.") {
            self.expert.get(name)
        } else {
            self.backbone.get(name)
        }
    }

    fn backbone_names(&self) -> BackboneNames {
        self.names.clone()
    }

    fn dtype_counts(&self) -> BTreeMap<DType, usize> {
        let mut c = self.backbone.dtype_counts();
        for (k, v) in self.expert.dtype_counts() {
            *c.entry(k).or_insert(0) += v;
        }
        c
    }
}

/// Weights held in memory (the demo's random model, tests).
#[derive(Debug, Default)]
pub struct MemoryWeights {
    pub tensors: BTreeMap<String, (DType, Vec<usize>, Vec<u8>)>,
}

static MEMORY: &str = "<memory>";

impl WeightSource for MemoryWeights {
    fn tensor(&self, name: &str) -> Option<TensorView<'_>> {
        let (key, (dtype, shape, bytes)) = self.tensors.get_key_value(name)?;
        Some(TensorView {
            name: key,
            file: Path::new(MEMORY),
            dtype: *dtype,
            shape,
            bytes,
        })
    }

    fn backbone_names(&self) -> BackboneNames {
        BackboneNames {
            prefix: "model.".into(),
        }
    }

    fn dtype_counts(&self) -> BTreeMap<DType, usize> {
        let mut c = BTreeMap::new();
        for (d, _, _) in self.tensors.values() {
            *c.entry(*d).or_insert(0) += 1;
        }
        c
    }
}
