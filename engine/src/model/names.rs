//! Tensor names and expected shapes of the two checkpoints (DESIGN.md section 2).

use fastslow_loader::{BackboneConfig, ExpertConfig, TensorSpec};

/// Names of the backbone checkpoint. `prefix` is `"model."` for
/// `LlamaForCausalLM` files and `""` for a bare `LlamaModel`.
#[derive(Debug, Clone)]
pub struct BackboneNames {
    pub prefix: String,
}

impl BackboneNames {
    pub fn embed(&self) -> String {
        format!("{}embed_tokens.weight", self.prefix)
    }
    pub fn norm(&self) -> String {
        format!("{}norm.weight", self.prefix)
    }
    pub fn layer(&self, i: usize, part: &str) -> String {
        format!("{}layers.{i}.{part}.weight", self.prefix)
    }
}

/// Parts of one backbone layer, in the order a fused QKV row stacks them.
pub const BACKBONE_QKV: [&str; 3] = ["self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"];
pub const EXPERT_QKV: [&str; 3] = ["q_proj", "k_proj", "v_proj"];

/// The LMDrive heads' names (`waypoints_predictor`, `end_predictor`).
pub fn head_names(head: &str) -> [String; 4] {
    [
        format!("{head}.0.weight"),
        format!("{head}.0.bias"),
        format!("{head}.2.weight"),
        format!("{head}.2.bias"),
    ]
}

/// Names a backbone checkpoint may carry that the engine does not use.
pub fn backbone_ignored(name: &str) -> bool {
    name == "lm_head.weight" || name.ends_with("rotary_emb.inv_freq")
}

pub fn backbone_specs(c: &BackboneConfig, names: &BackboneNames) -> Vec<TensorSpec> {
    let (h, kvw, qw) = (
        c.hidden_size,
        c.num_key_value_heads * c.head_dim,
        c.num_attention_heads * c.head_dim,
    );
    let mut s = vec![TensorSpec::new(names.embed(), &[c.vocab_size, h])];
    for i in 0..c.num_hidden_layers {
        s.push(TensorSpec::new(names.layer(i, "input_layernorm"), &[h]));
        s.push(TensorSpec::new(
            names.layer(i, "self_attn.q_proj"),
            &[qw, h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "self_attn.k_proj"),
            &[kvw, h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "self_attn.v_proj"),
            &[kvw, h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "self_attn.o_proj"),
            &[h, qw],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "post_attention_layernorm"),
            &[h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "mlp.gate_proj"),
            &[c.intermediate_size, h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "mlp.up_proj"),
            &[c.intermediate_size, h],
        ));
        s.push(TensorSpec::new(
            names.layer(i, "mlp.down_proj"),
            &[h, c.intermediate_size],
        ));
    }
    s.push(TensorSpec::new(names.norm(), &[h]));
    for (head, out) in [("waypoints_predictor", 10), ("end_predictor", 2)] {
        let [w0, b0, w2, b2] = head_names(head);
        s.push(TensorSpec::new(w0, &[h, h]));
        s.push(TensorSpec::new(b0, &[h]));
        s.push(TensorSpec::new(w2, &[out, h]));
        s.push(TensorSpec::new(b2, &[out]));
    }
    s
}

pub fn expert_layer(i: usize, part: &str) -> String {
    format!("expert.layers.{i}.{part}.weight")
}

pub fn expert_specs(e: &ExpertConfig, hidden: usize) -> Vec<TensorSpec> {
    let (d, qw, kvw) = (e.d_model, e.heads * e.head_dim, e.kv_heads * e.head_dim);
    let mut s = vec![
        TensorSpec::new("expert.state_in.0.weight", &[d, e.state_dim]),
        TensorSpec::new("expert.state_in.0.bias", &[d]),
        TensorSpec::new("expert.state_in.2.weight", &[d, d]),
        TensorSpec::new("expert.state_in.2.bias", &[d]),
        TensorSpec::new("expert.visual_in.weight", &[d, hidden]),
        TensorSpec::new("expert.visual_in.bias", &[d]),
        TensorSpec::new("expert.queries", &[e.n_waypoints, d]),
        TensorSpec::new("expert.pos_emb", &[e.tokens(), d]),
    ];
    for i in 0..e.layers {
        s.push(TensorSpec::new(expert_layer(i, "attn_norm"), &[d]));
        s.push(TensorSpec::new(expert_layer(i, "q_proj"), &[qw, d]));
        s.push(TensorSpec::new(expert_layer(i, "k_proj"), &[kvw, d]));
        s.push(TensorSpec::new(expert_layer(i, "v_proj"), &[kvw, d]));
        s.push(TensorSpec::new(expert_layer(i, "o_proj"), &[d, qw]));
        s.push(TensorSpec::new(expert_layer(i, "ffn_norm"), &[d]));
        s.push(TensorSpec::new(
            expert_layer(i, "mlp.gate_proj"),
            &[e.d_ff, d],
        ));
        s.push(TensorSpec::new(
            expert_layer(i, "mlp.up_proj"),
            &[e.d_ff, d],
        ));
        s.push(TensorSpec::new(
            expert_layer(i, "mlp.down_proj"),
            &[d, e.d_ff],
        ));
    }
    s.push(TensorSpec::new("expert.norm.weight", &[d]));
    s.push(TensorSpec::new("expert.head.0.weight", &[d, d]));
    s.push(TensorSpec::new("expert.head.0.bias", &[d]));
    s.push(TensorSpec::new("expert.head.2.weight", &[2, d]));
    s.push(TensorSpec::new("expert.head.2.bias", &[2]));
    s
}
