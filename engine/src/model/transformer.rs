//! The pre-norm transformer layer stack shared by the backbone and the
//! expert. Both use the same layer (RMSNorm, fused QKV, attention, output
//! projection, RMSNorm, SwiGLU); they differ only in the attention: the
//! backbone's is causal over its own cache with rotary, the expert's reads
//! the backbone's cache plus its own keys with no rotary.

use crate::backend::{AttnShape, Backend, Rope};
use crate::checkpoint::WeightSource;
use crate::error::{EngineError, Result};

/// The weights of one layer, fused for the ops.
pub struct LayerWeights<B: Backend> {
    pub attn_norm: B::Tensor,
    /// `[q; k; v]` stacked by rows.
    pub wqkv: B::Tensor,
    pub wo: B::Tensor,
    pub ffn_norm: B::Tensor,
    /// `[gate; up]` stacked by rows.
    pub w_gate_up: B::Tensor,
    pub w_down: B::Tensor,
}

/// Names of one layer's tensors.
pub struct LayerNames {
    pub attn_norm: String,
    pub qkv: [String; 3],
    pub o: String,
    pub ffn_norm: String,
    pub gate: String,
    pub up: String,
    pub down: String,
}

pub(crate) fn require<'a>(
    src: &'a dyn WeightSource,
    name: &str,
) -> Result<fastslow_loader::TensorView<'a>> {
    src.tensor(name).ok_or_else(|| {
        EngineError::Load(fastslow_loader::LoadError::one(
            fastslow_loader::Problem::tensor(None, name, "missing"),
        ))
    })
}

impl<B: Backend> LayerWeights<B> {
    pub fn load(b: &B, src: &dyn WeightSource, n: &LayerNames) -> Result<Self> {
        let qkv: Vec<_> = n
            .qkv
            .iter()
            .map(|q| require(src, q))
            .collect::<Result<_>>()?;
        Ok(LayerWeights {
            attn_norm: b.upload(&require(src, &n.attn_norm)?)?,
            wqkv: b.upload_stacked(&qkv)?,
            wo: b.upload(&require(src, &n.o)?)?,
            ffn_norm: b.upload(&require(src, &n.ffn_norm)?)?,
            w_gate_up: b.upload_stacked(&[require(src, &n.gate)?, require(src, &n.up)?])?,
            w_down: b.upload(&require(src, &n.down)?)?,
        })
    }
}

/// A layer stack and its final norm.
pub struct Transformer<B: Backend> {
    pub layers: Vec<LayerWeights<B>>,
    pub final_norm: B::Tensor,
    pub eps: f32,
    pub shape: AttnShape,
    pub d_ff: usize,
    pub width: usize,
}

/// Activations of one forward over `rows` tokens.
pub struct Workspace<B: Backend> {
    /// The residual stream; the caller fills it with the input tokens.
    pub x: B::Tensor,
    /// Normed activations (where the backend norms apart from the
    /// projections); after `forward`, the final normed hidden states.
    pub h: B::Tensor,
    pub qkv: B::Tensor,
    pub attn: B::Tensor,
    pub ffn: B::Tensor,
}

impl<B: Backend> Workspace<B> {
    pub fn new(b: &B, stack: &Transformer<B>, rows: usize) -> Result<Self> {
        Ok(Workspace {
            x: b.alloc(rows, stack.width)?,
            h: b.alloc(rows, stack.width)?,
            qkv: b.alloc(rows, stack.shape.qkv_width())?,
            attn: b.alloc(rows, stack.shape.q_width())?,
            ffn: b.alloc(rows, stack.d_ff)?,
        })
    }
}

/// Which attention the layers run.
pub enum Attention<'a, B: Backend> {
    /// The backbone: rows sit at absolute positions `start..`; their rotated
    /// keys and values are written into `kv` first, then they attend causally.
    Causal {
        kv: &'a B::Kv,
        start: usize,
        rope: &'a Rope,
    },
    /// The expert: rows attend to `kv[0..n_visible]` and to each other
    /// (`n_visible` is read on the device when the work runs).
    Expert {
        kv: &'a B::Kv,
        n_visible: &'a B::Scalar,
    },
}

impl<B: Backend> Transformer<B> {
    /// Runs every layer on `ws.x`; leaves the final normed states in `ws.h`.
    /// The expert's layers run as one fused op where the backend has it
    /// ([`Backend::expert_stack`]), which computes what [`Transformer::layers`]
    /// does.
    pub fn forward(&self, b: &B, ws: &mut Workspace<B>, attention: Attention<'_, B>) -> Result<()> {
        let fused = match &attention {
            Attention::Expert { kv, n_visible } => b.expert_stack(self, ws, kv, n_visible)?,
            Attention::Causal { .. } => false,
        };
        if !fused {
            self.layers(b, ws, attention)?;
        }
        b.rmsnorm(&ws.x, &self.final_norm, self.eps, &mut ws.h)
    }

    /// Every layer on `ws.x`, op by op: the definition of the layer.
    pub fn layers(
        &self,
        b: &B,
        ws: &mut Workspace<B>,
        mut attention: Attention<'_, B>,
    ) -> Result<()> {
        for (i, layer) in self.layers.iter().enumerate() {
            let pre_norm = (&ws.x, &layer.attn_norm, self.eps, &layer.wqkv);
            match &mut attention {
                Attention::Causal { kv, start, rope } => {
                    let (x, norm, eps, wqkv) = pre_norm;
                    b.rmsnorm_linear(x, norm, eps, wqkv, &mut ws.h, &mut ws.qkv)?;
                    // The rest of the layer's weights start on their way
                    // while the attention waits on its own reads, the next
                    // layer's QKV while the FFN runs (a hint: `Backend::prefetch`).
                    b.prefetch(&[&layer.wo, &layer.w_gate_up, &layer.w_down])?;
                    b.rope_kv_append(&mut ws.qkv, self.shape, rope, kv, i, *start)?;
                    b.causal_attention(&ws.qkv, self.shape, kv, i, *start, &mut ws.attn)?;
                }
                Attention::Expert { kv, n_visible } => {
                    // The pre-norm QKV projection and the attention, fused
                    // where the backend has that.
                    b.rmsnorm_qkv_expert_attention(
                        pre_norm,
                        self.shape,
                        kv,
                        i,
                        n_visible,
                        (&mut ws.h, &mut ws.qkv),
                        &mut ws.attn,
                    )?;
                    b.prefetch(&[&layer.wo, &layer.w_gate_up, &layer.w_down])?;
                }
            }
            b.linear_residual(&ws.attn, &layer.wo, &mut ws.x)?;
            if let Some(next) = self.layers.get(i + 1) {
                b.prefetch(&[&next.wqkv])?;
            }
            b.rmsnorm_swiglu(
                &ws.x,
                &layer.ffn_norm,
                self.eps,
                &layer.w_gate_up,
                &mut ws.h,
                &mut ws.ffn,
            )?;
            b.linear_residual(&ws.ffn, &layer.w_down, &mut ws.x)?;
        }
        Ok(())
    }
}
