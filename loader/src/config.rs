//! The two configs: the backbone's Hugging Face `config.json` and the
//! expert's JSON in its safetensors `__metadata__` under `fastslow.expert`.

use crate::error::{LoadError, Problem};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The largest `config.json` read (real ones are a few hundred bytes); a
/// larger file is refused before it is read.
pub const MAX_CONFIG_BYTES: u64 = crate::safetensors::MAX_HEADER_BYTES;

/// The metadata key holding the expert's config.
pub const EXPERT_METADATA_KEY: &str = "fastslow.expert";

/// The backbone's geometry, from a Hugging Face LLaMA `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub rms_norm_eps: f32,
    pub rope_theta: f32,
    /// Linear rope scaling: positions are divided by this (1 = none).
    pub rope_linear_factor: f32,
    pub vocab_size: usize,
    pub max_position_embeddings: usize,
}

impl BackboneConfig {
    /// Reads and checks `config.json`; every problem is reported at once.
    pub fn from_file(path: &Path) -> Result<BackboneConfig, LoadError> {
        let text = crate::json::read_text_limited(path, MAX_CONFIG_BYTES)
            .map_err(|m| LoadError::one(Problem::file(path, m)))?;
        Self::from_json(path, &text)
    }

    /// Parses and checks the text of `config.json` (read from `path`).
    pub fn from_json(path: &Path, text: &str) -> Result<BackboneConfig, LoadError> {
        let json = crate::json::Json::parse(text.as_bytes()).map_err(|e| {
            LoadError::one(Problem::file(
                path,
                format!("bad config: not valid JSON ({e})"),
            ))
        })?;
        if !matches!(json, crate::json::Json::Object(_)) {
            return Err(LoadError::one(Problem::file(
                path,
                "bad config: not a JSON object",
            )));
        }
        if let Some(key) = json.duplicate_key() {
            return Err(LoadError::one(Problem::file(
                path,
                format!("bad config: `{key}` is given twice"),
            )));
        }
        let json = json.into_value();
        let mut problems = Vec::new();
        let mut get = |key: &str, default: Option<f64>| -> f64 {
            match json.get(key) {
                Some(v) if v.is_number() => v.as_f64().unwrap(),
                Some(serde_json::Value::Null) | None => match default {
                    Some(d) => d,
                    None => {
                        problems.push(Problem::file(
                            path,
                            format!("bad config: `{key}` is missing"),
                        ));
                        0.0
                    }
                },
                Some(v) => {
                    problems.push(Problem::file(
                        path,
                        format!("bad config: `{key}` is {v}, not a number"),
                    ));
                    0.0
                }
            }
        };
        let hidden = get("hidden_size", None);
        let inter = get("intermediate_size", None);
        let layers = get("num_hidden_layers", None);
        let heads = get("num_attention_heads", None);
        let kv_heads = get("num_key_value_heads", Some(heads));
        let head_dim = get(
            "head_dim",
            Some(if heads > 0.0 { hidden / heads } else { 0.0 }),
        );
        let eps = get("rms_norm_eps", Some(1e-6));
        let vocab = get("vocab_size", None);
        let max_pos = get("max_position_embeddings", Some(2048.0));
        let mut theta = get("rope_theta", Some(10000.0));
        let mut factor = 1.0;
        // Older files say `rope_scaling`; newer transformers write `rope_parameters`
        // (which also carries `rope_theta`).
        for key in ["rope_scaling", "rope_parameters"] {
            let Some(rs) = json.get(key).filter(|v| !v.is_null()) else {
                continue;
            };
            let kind = rs
                .get("rope_type")
                .or_else(|| rs.get("type"))
                .and_then(|v| v.as_str())
                .unwrap_or("default");
            if let Some(t) = rs.get("rope_theta").and_then(|v| v.as_f64()) {
                theta = t;
            }
            match kind {
                "default" => {}
                "linear" => match rs.get("factor").and_then(|v| v.as_f64()) {
                    Some(f) if f > 0.0 => factor = f,
                    _ => problems.push(Problem::file(
                        path,
                        format!("bad config: `{key}` is linear but has no positive `factor`"),
                    )),
                },
                other => problems.push(Problem::file(
                    path,
                    format!("bad config: `{key}` type `{other}` is not supported (only linear scaling is)"),
                )),
            }
        }
        let mut as_count = |key: &str, v: f64| -> usize {
            if v < 0.0 || v.fract() != 0.0 || v > (1u64 << 53) as f64 {
                problems.push(Problem::file(
                    path,
                    format!("bad config: `{key}` is {v}, not a whole number of at most 2^53"),
                ));
                0
            } else {
                v as usize
            }
        };
        let counts = [
            as_count("hidden_size", hidden),
            as_count("intermediate_size", inter),
            as_count("num_hidden_layers", layers),
            as_count("num_attention_heads", heads),
            as_count("num_key_value_heads", kv_heads),
            as_count("head_dim", head_dim),
            as_count("vocab_size", vocab),
            as_count("max_position_embeddings", max_pos),
        ];
        let cfg = BackboneConfig {
            hidden_size: counts[0],
            intermediate_size: counts[1],
            num_hidden_layers: counts[2],
            num_attention_heads: counts[3],
            num_key_value_heads: counts[4],
            head_dim: counts[5],
            rms_norm_eps: eps as f32,
            rope_theta: theta as f32,
            rope_linear_factor: factor as f32,
            vocab_size: counts[6],
            max_position_embeddings: counts[7],
        };
        if problems.is_empty() {
            problems.extend(cfg.geometry_problems(path));
        }
        LoadError::check(problems)?;
        Ok(cfg)
    }

    fn geometry_problems(&self, path: &Path) -> Vec<Problem> {
        let mut p = Vec::new();
        let mut bad = |m: String| p.push(Problem::file(path, format!("bad config: {m}")));
        for (k, v) in [
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
            ("num_key_value_heads", self.num_key_value_heads),
            ("head_dim", self.head_dim),
            ("vocab_size", self.vocab_size),
            ("max_position_embeddings", self.max_position_embeddings),
        ] {
            if v == 0 {
                bad(format!("`{k}` must be positive"));
            }
        }
        // Every layer has its tensors checked by name: a count no checkpoint
        // could hold is refused before that list is made.
        if self.num_hidden_layers > MAX_LAYERS {
            bad(format!(
                "`num_hidden_layers` is {}, more than the {MAX_LAYERS} layers accepted",
                self.num_hidden_layers
            ));
        }
        if self.num_key_value_heads > 0
            && !self
                .num_attention_heads
                .is_multiple_of(self.num_key_value_heads)
        {
            bad(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                self.num_attention_heads, self.num_key_value_heads
            ));
        }
        // The expected shapes multiply these counts; no real model is near the limit.
        for (what, a, b) in [
            (
                "num_attention_heads * head_dim",
                self.num_attention_heads,
                self.head_dim,
            ),
            (
                "num_key_value_heads * head_dim",
                self.num_key_value_heads,
                self.head_dim,
            ),
            (
                "vocab_size * hidden_size",
                self.vocab_size,
                self.hidden_size,
            ),
            (
                "intermediate_size * hidden_size",
                self.intermediate_size,
                self.hidden_size,
            ),
            (
                "num_hidden_layers * hidden_size",
                self.num_hidden_layers,
                self.hidden_size,
            ),
        ] {
            if !plausible(a, b) {
                bad(format!("{what} = {a} * {b} is implausibly large"));
            }
        }
        if !self.head_dim.is_multiple_of(2) {
            bad(format!(
                "head_dim {} must be even for rotary",
                self.head_dim
            ));
        }
        // Checked as stored (f32): 1e-50 becomes 0 and 1e39 infinity.
        if !(positive_finite(self.rms_norm_eps) && positive_finite(self.rope_theta - 1.0)) {
            bad("rms_norm_eps must be positive and rope_theta above 1".into());
        }
        if !positive_finite(self.rope_linear_factor) {
            bad(format!(
                "the linear rope scaling factor is {} in f32: it must be positive and finite",
                self.rope_linear_factor
            ));
        }
        p
    }

    /// The Hugging Face `config.json` this engine writes for a synthetic checkpoint.
    pub fn to_hf_json(&self, torch_dtype: &str) -> serde_json::Value {
        let mut v = serde_json::json!({
            "architectures": ["LlamaForCausalLM"],
            "model_type": "llama",
            "hidden_act": "silu",
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "head_dim": self.head_dim,
            "rms_norm_eps": shortest(self.rms_norm_eps),
            "rope_theta": shortest(self.rope_theta),
            "vocab_size": self.vocab_size,
            "max_position_embeddings": self.max_position_embeddings,
            "attention_bias": false,
            "mlp_bias": false,
            "tie_word_embeddings": false,
            "bos_token_id": 1,
            "eos_token_id": 2,
            "torch_dtype": torch_dtype,
        });
        if self.rope_linear_factor != 1.0 {
            v["rope_scaling"] = serde_json::json!({"type": "linear", "rope_type": "linear", "factor": shortest(self.rope_linear_factor)});
        }
        v
    }
}

/// `v > 0` and finite (NaN is neither).
fn positive_finite(v: f32) -> bool {
    v > 0.0 && v.is_finite()
}

/// The most layers a backbone or an expert may declare (LLaMA-3.1-405B has
/// 126): the expected tensors are listed per layer before any is checked.
pub const MAX_LAYERS: usize = 4096;

/// Whether `a * b` stays under 2^40 elements (expected shapes multiply counts).
fn plausible(a: usize, b: usize) -> bool {
    a.checked_mul(b).is_some_and(|p| p <= 1 << 40)
}

/// `v` as the f64 with the same shortest decimal form (1e-6, not 9.99999997e-7).
fn shortest(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}

/// The action expert's geometry (DESIGN.md section 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    pub layers: usize,
    pub d_model: usize,
    pub d_ff: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub n_waypoints: usize,
    pub n_visual: usize,
    pub state_dim: usize,
    pub rms_norm_eps: f32,
}

impl ExpertConfig {
    /// Parses the `fastslow.expert` metadata value of `file`.
    pub fn from_metadata(file: &Path, value: Option<&str>) -> Result<ExpertConfig, LoadError> {
        let fail = |m: String| LoadError::one(Problem::file(file, m));
        let value = value.ok_or_else(|| {
            fail(format!(
                "no `{EXPERT_METADATA_KEY}` entry in the safetensors __metadata__"
            ))
        })?;
        let json: serde_json::Value = serde_json::from_str(value)
            .map_err(|e| fail(format!("bad `{EXPERT_METADATA_KEY}` metadata: {e}")))?;
        if !json.is_object() {
            return Err(fail(format!(
                "bad `{EXPERT_METADATA_KEY}` metadata: not a JSON object"
            )));
        }
        let cfg: ExpertConfig = serde_json::from_value(json)
            .map_err(|e| fail(format!("bad `{EXPERT_METADATA_KEY}` metadata: {e}")))?;
        let mut problems = Vec::new();
        for (k, v) in [
            ("layers", cfg.layers),
            ("d_model", cfg.d_model),
            ("d_ff", cfg.d_ff),
            ("heads", cfg.heads),
            ("kv_heads", cfg.kv_heads),
            ("head_dim", cfg.head_dim),
            ("n_waypoints", cfg.n_waypoints),
            ("n_visual", cfg.n_visual),
            ("state_dim", cfg.state_dim),
        ] {
            if v == 0 {
                problems.push(Problem::file(
                    file,
                    format!("bad `{EXPERT_METADATA_KEY}` metadata: `{k}` must be positive"),
                ));
            }
        }
        if cfg.layers > MAX_LAYERS {
            problems.push(Problem::file(
                file,
                format!(
                    "bad `{EXPERT_METADATA_KEY}` metadata: `layers` is {}, more than the {MAX_LAYERS} layers accepted",
                    cfg.layers
                ),
            ));
        }
        for (what, a, b) in [
            ("heads * head_dim", cfg.heads, cfg.head_dim),
            ("kv_heads * head_dim", cfg.kv_heads, cfg.head_dim),
            ("d_ff * d_model", cfg.d_ff, cfg.d_model),
            ("n_waypoints + n_visual", cfg.n_waypoints, cfg.n_visual),
            ("state_dim * d_model", cfg.state_dim, cfg.d_model),
        ] {
            if !plausible(a, b) {
                problems.push(Problem::file(file, format!("bad `{EXPERT_METADATA_KEY}` metadata: {what} = {a} * {b} is implausibly large")));
            }
        }
        if !positive_finite(cfg.rms_norm_eps) {
            problems.push(Problem::file(
                file,
                format!("bad `{EXPERT_METADATA_KEY}` metadata: `rms_norm_eps` must be positive"),
            ));
        }
        LoadError::check(problems)?;
        Ok(cfg)
    }

    pub fn to_metadata(&self) -> String {
        serde_json::to_string(self).unwrap()
    }

    /// Tokens per tick: state, visual tokens, waypoint queries.
    pub fn tokens(&self) -> usize {
        1 + self.n_visual + self.n_waypoints
    }
}
