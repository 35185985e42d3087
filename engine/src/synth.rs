//! Random checkpoints in the real formats: the `tiny` preset (LLaMA geometry
//! scaled down, for the demo and the tests) and `llama7b` (LLaMA-7B with the
//! 337M-class expert, for benchmarks). Values are deterministic in the seed
//! and the tensor name, independent of thread count, and scaled so that
//! activations stay finite through 32 layers in fp16.

use crate::checkpoint::{MemoryWeights, ModelConfig, BACKBONE_STEM, CONFIG_FILE, EXPERT_FILE};
use crate::error::{EngineError, Result};
use crate::model::names::{self, BackboneNames};
use fastslow_loader::{
    write_text_atomic, BackboneConfig, DType, ExpertConfig, SafeTensorsWriter, TensorHeader,
    EXPERT_METADATA_KEY,
};
use half::{bf16, f16};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    Tiny,
    Llama7b,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Preset, String> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "llama7b" => Ok(Preset::Llama7b),
            _ => Err(format!("unknown preset `{s}` (tiny or llama7b)")),
        }
    }
}

impl Preset {
    pub fn config(self) -> ModelConfig {
        match self {
            Preset::Tiny => ModelConfig {
                backbone: BackboneConfig {
                    hidden_size: 128,
                    intermediate_size: 344,
                    num_hidden_layers: 4,
                    num_attention_heads: 4,
                    num_key_value_heads: 2,
                    head_dim: 32,
                    rms_norm_eps: 1e-6,
                    rope_theta: 10000.0,
                    rope_linear_factor: 1.0,
                    vocab_size: 512,
                    max_position_embeddings: 1024,
                },
                expert: ExpertConfig {
                    layers: 4,
                    d_model: 64,
                    d_ff: 172,
                    heads: 4,
                    kv_heads: 2,
                    head_dim: 32,
                    n_waypoints: 5,
                    n_visual: 4,
                    state_dim: 16,
                    rms_norm_eps: 1e-6,
                },
            },
            Preset::Llama7b => ModelConfig {
                backbone: BackboneConfig {
                    hidden_size: 4096,
                    intermediate_size: 11008,
                    num_hidden_layers: 32,
                    num_attention_heads: 32,
                    num_key_value_heads: 32,
                    head_dim: 128,
                    rms_norm_eps: 1e-6,
                    rope_theta: 10000.0,
                    rope_linear_factor: 1.0,
                    vocab_size: 32000,
                    max_position_embeddings: 2048,
                },
                expert: ExpertConfig {
                    layers: 32,
                    d_model: 512,
                    d_ff: 1376,
                    heads: 32,
                    kv_heads: 32,
                    head_dim: 128,
                    n_waypoints: 5,
                    n_visual: 4,
                    state_dim: 16,
                    rms_norm_eps: 1e-6,
                },
            },
        }
    }
}

/// How one tensor's values are drawn.
#[derive(Debug, Clone, PartialEq)]
pub enum Init {
    /// Uniform with this standard deviation, mean 0.
    Uniform(f32),
    /// `1 + Uniform(std)`: norm weights.
    NearOne(f32),
    /// Fixed values (cycled).
    Const(Vec<f32>),
}

#[derive(Debug, Clone)]
pub struct TensorPlan {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

/// Every tensor of a checkpoint of `cfg`, backbone (with heads) first, then the expert.
pub fn plan(cfg: &ModelConfig) -> (Vec<TensorPlan>, Vec<TensorPlan>) {
    let b = &cfg.backbone;
    let e = &cfg.expert;
    let names = BackboneNames {
        prefix: "model.".into(),
    };
    let init_for = |name: &str, shape: &[usize], layers: usize| -> Init {
        let fan_in = *shape.last().unwrap() as f32;
        let is = |s: &str| name.contains(s);
        if shape.len() == 1 && (is("norm")) {
            Init::NearOne(0.1)
        } else if name == "end_predictor.2.bias" {
            // Leans towards "not the end", so random models rarely reset.
            Init::Const(vec![1.0, -1.0])
        } else if name == "expert.head.2.bias" {
            Init::Const(vec![1.0, 0.0])
        } else if shape.len() == 1 {
            Init::Uniform(0.02)
        } else if is("embed_tokens") || is("queries") || is("pos_emb") {
            Init::Uniform(1.0)
        } else if is("o_proj") || is("down_proj") {
            // Residual branches shrink with depth so 32 layers stay finite.
            Init::Uniform(1.0 / fan_in.sqrt() / (2.0 * layers as f32).sqrt())
        } else {
            Init::Uniform(1.0 / fan_in.sqrt())
        }
    };
    let mk = |specs: Vec<fastslow_loader::TensorSpec>, layers: usize| -> Vec<TensorPlan> {
        specs
            .into_iter()
            .map(|s| TensorPlan {
                init: init_for(&s.name, &s.shape, layers),
                name: s.name,
                shape: s.shape,
            })
            .collect()
    };
    (
        mk(names::backbone_specs(b, &names), b.num_hidden_layers),
        mk(names::expert_specs(e, b.hidden_size), e.layers),
    )
}

/// SplitMix64: small, fast, good enough for random weights.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    pub fn symmetric(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    /// Uniform with standard deviation `std`.
    pub fn uniform_std(&mut self, std: f32) -> f32 {
        self.symmetric() * std * 3f32.sqrt()
    }

    /// `n` values with standard deviation `std`.
    pub fn vec(&mut self, n: usize, std: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform_std(std)).collect()
    }
}

fn name_seed(seed: u64, name: &str) -> u64 {
    // FNV-1a of the name, mixed with the seed.
    name.bytes().fold(
        0xcbf2_9ce4_8422_2325u64 ^ seed.wrapping_mul(0x100_0000_01b3),
        |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3),
    )
}

const CHUNK: usize = 1 << 16;

/// The values of one planned tensor.
pub fn values(p: &TensorPlan, seed: u64) -> Vec<f32> {
    let n: usize = p.shape.iter().product();
    let mut out = vec![0f32; n];
    let base = name_seed(seed, &p.name);
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, chunk)| {
            let mut rng = Rng::new(base.wrapping_add(c as u64));
            for (i, v) in chunk.iter_mut().enumerate() {
                *v = match &p.init {
                    Init::Uniform(std) => rng.uniform_std(*std),
                    Init::NearOne(std) => 1.0 + rng.uniform_std(*std),
                    Init::Const(vals) => vals[(c * CHUNK + i) % vals.len()],
                };
            }
        });
    out
}

/// Little-endian bytes of `vals` stored as `dtype` (F16, BF16 or F32).
pub fn to_bytes(vals: &[f32], dtype: DType) -> Vec<u8> {
    match dtype {
        DType::F32 => vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F16 => vals
            .par_iter()
            .flat_map_iter(|v| f16::from_f32(*v).to_le_bytes())
            .collect(),
        DType::BF16 => vals
            .par_iter()
            .flat_map_iter(|v| bf16::from_f32(*v).to_le_bytes())
            .collect(),
        other => panic!("synth stores floats only, not {other}"),
    }
}

/// A random model held in memory.
pub fn in_memory(cfg: &ModelConfig, seed: u64, dtype: DType) -> MemoryWeights {
    let (bb, ex) = plan(cfg);
    let tensors = bb
        .iter()
        .chain(&ex)
        .map(|p| {
            (
                p.name.clone(),
                (dtype, p.shape.clone(), to_bytes(&values(p, seed), dtype)),
            )
        })
        .collect();
    MemoryWeights { tensors }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> EngineError + '_ {
    move |source| EngineError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Bytes per backbone shard (the last may be smaller); at least two shards
/// are written so that the sharded path is always exercised.
fn shard_target(total: usize) -> usize {
    (2usize << 30).min(total / 2 + 1)
}

/// Writes `config.json`, the sharded backbone with its index, and
/// `expert.safetensors` into `dir`. Each file is written atomically.
pub fn write_checkpoint(dir: &Path, cfg: &ModelConfig, seed: u64, dtype: DType) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let (bb, ex) = plan(cfg);
    let torch_dtype = match dtype {
        DType::F16 => "float16",
        DType::BF16 => "bfloat16",
        _ => "float32",
    };

    // Backbone shards, split by bytes in plan order.
    let total: usize = bb
        .iter()
        .map(|p| p.shape.iter().product::<usize>() * dtype.size())
        .sum();
    let target = shard_target(total);
    let mut shards: Vec<Vec<&TensorPlan>> = vec![vec![]];
    let mut acc = 0;
    for p in &bb {
        let bytes = p.shape.iter().product::<usize>() * dtype.size();
        if acc > 0 && acc + bytes > target {
            shards.push(vec![]);
            acc = 0;
        }
        shards.last_mut().unwrap().push(p);
        acc += bytes;
    }
    let n = shards.len();
    let mut weight_map = serde_json::Map::new();
    let meta: BTreeMap<String, String> = [("format".to_string(), "pt".to_string())].into();
    for (i, shard) in shards.iter().enumerate() {
        let file = format!("{BACKBONE_STEM}-{:05}-of-{n:05}.safetensors", i + 1);
        write_tensors(&dir.join(&file), &meta, shard, seed, dtype)?;
        for p in shard {
            weight_map.insert(p.name.clone(), file.clone().into());
        }
    }
    let index = serde_json::json!({"metadata": {"total_size": total}, "weight_map": weight_map});
    let index_path = dir.join(format!("{BACKBONE_STEM}.safetensors.index.json"));
    write_text_atomic(&index_path, &serde_json::to_string_pretty(&index).unwrap())
        .map_err(io_err(&index_path))?;

    let mut emeta = meta.clone();
    emeta.insert(EXPERT_METADATA_KEY.into(), cfg.expert.to_metadata());
    let ex_refs: Vec<&TensorPlan> = ex.iter().collect();
    write_tensors(&dir.join(EXPERT_FILE), &emeta, &ex_refs, seed, dtype)?;

    // config.json last: a directory with a config is a complete checkpoint.
    let config_path = dir.join(CONFIG_FILE);
    let config = serde_json::to_string_pretty(&cfg.backbone.to_hf_json(torch_dtype)).unwrap();
    write_text_atomic(&config_path, &config).map_err(io_err(&config_path))?;
    Ok(())
}

fn write_tensors(
    path: &Path,
    meta: &BTreeMap<String, String>,
    plans: &[&TensorPlan],
    seed: u64,
    dtype: DType,
) -> Result<()> {
    let headers = plans
        .iter()
        .map(|p| TensorHeader::new(p.name.clone(), dtype, &p.shape))
        .collect();
    let mut w = SafeTensorsWriter::create(path, meta, headers).map_err(io_err(path))?;
    for p in plans {
        w.write_next(&to_bytes(&values(p, seed), dtype))
            .map_err(io_err(path))?;
    }
    w.finish().map_err(io_err(path))
}
