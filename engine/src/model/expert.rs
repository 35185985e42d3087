//! The fast system: the action expert. Ten tokens `[state, v1..v4, q1..q5]`
//! run through one layer per backbone layer, each attending to the
//! backbone's cached keys and values of that layer and to their own; the
//! head at the five query tokens gives five `(x, y)` waypoints.

use crate::backend::{Act, AttnShape, Backend};
use crate::checkpoint::WeightSource;
use crate::error::{EngineError, Result};
use crate::model::mlp::Mlp2;
use crate::model::names::{expert_layer, EXPERT_QKV};
use crate::model::transformer::{
    require, Attention, LayerNames, LayerWeights, Transformer, Workspace,
};
use fastslow_loader::ExpertConfig;

pub struct Expert<B: Backend> {
    pub config: ExpertConfig,
    pub state_in: Mlp2<B>,
    pub visual_in_w: B::Tensor,
    pub visual_in_b: B::Tensor,
    pub queries: B::Tensor,
    pub pos_emb: B::Tensor,
    pub stack: Transformer<B>,
    pub head: Mlp2<B>,
    /// Width of the backbone's visual tokens.
    pub hidden: usize,
}

/// Buffers of one expert tick, allocated once and reused every tick, and
/// the tick's work captured as a graph per cache buffer (where the backend
/// has graphs).
pub struct ExpertWorkspace<B: Backend> {
    bufs: ExpertBuffers<B>,
    graphs: Vec<(usize, B::Graph)>,
}

struct ExpertBuffers<B: Backend> {
    state: B::Tensor,
    state_hidden: B::Tensor,
    state_token: B::Tensor,
    frame: B::Tensor,
    visual: B::Tensor,
    tokens: Workspace<B>,
    at_queries: B::Tensor,
    head_hidden: B::Tensor,
    out: B::Tensor,
    n_visible: B::Scalar,
}

impl<B: Backend> Expert<B> {
    pub fn load(b: &B, src: &dyn WeightSource, c: &ExpertConfig, hidden: usize) -> Result<Self> {
        let layers = (0..c.layers)
            .map(|i| {
                let names = LayerNames {
                    attn_norm: expert_layer(i, "attn_norm"),
                    qkv: EXPERT_QKV.map(|p| expert_layer(i, p)),
                    o: expert_layer(i, "o_proj"),
                    ffn_norm: expert_layer(i, "ffn_norm"),
                    gate: expert_layer(i, "mlp.gate_proj"),
                    up: expert_layer(i, "mlp.up_proj"),
                    down: expert_layer(i, "mlp.down_proj"),
                };
                LayerWeights::load(b, src, &names)
            })
            .collect::<Result<_>>()?;
        let t = |n: &str| -> Result<B::Tensor> { b.upload(&require(src, n)?) };
        Ok(Expert {
            config: c.clone(),
            state_in: Mlp2::load(b, src, "expert.state_in", Act::Silu)?,
            visual_in_w: t("expert.visual_in.weight")?,
            visual_in_b: t("expert.visual_in.bias")?,
            queries: t("expert.queries")?,
            pos_emb: t("expert.pos_emb")?,
            stack: Transformer {
                layers,
                final_norm: t("expert.norm.weight")?,
                eps: c.rms_norm_eps,
                shape: AttnShape {
                    heads: c.heads,
                    kv_heads: c.kv_heads,
                    head_dim: c.head_dim,
                },
                d_ff: c.d_ff,
                width: c.d_model,
            },
            head: Mlp2::load(b, src, "expert.head", Act::Silu)?,
            hidden,
        })
    }

    pub fn workspace(&self, b: &B) -> Result<ExpertWorkspace<B>> {
        let c = &self.config;
        Ok(ExpertWorkspace {
            bufs: ExpertBuffers {
                state: b.alloc(1, c.state_dim)?,
                state_hidden: b.alloc(1, c.d_model)?,
                state_token: b.alloc(1, c.d_model)?,
                frame: b.alloc(c.n_visual, self.hidden)?,
                visual: b.alloc(c.n_visual, c.d_model)?,
                tokens: Workspace::new(b, &self.stack, c.tokens())?,
                at_queries: b.alloc(c.n_waypoints, c.d_model)?,
                head_hidden: b.alloc(c.n_waypoints, c.d_model)?,
                out: b.alloc(c.n_waypoints, 2)?,
                n_visible: b.alloc_scalar()?,
            },
            graphs: Vec::new(),
        })
    }

    /// One tick: `state` (`state_dim` values), the current frame's visual
    /// tokens (`n_visual * hidden` values) and the cache snapshot
    /// `(kv, n_visible)` give `n_waypoints` `(x, y)` waypoints.
    pub fn forward(
        &self,
        b: &B,
        state: &[f32],
        frame: &[f32],
        kv: &B::Kv,
        n_visible: usize,
        ws: &mut ExpertWorkspace<B>,
    ) -> Result<Vec<[f32; 2]>> {
        let c = &self.config;
        if state.len() != c.state_dim || frame.len() != c.n_visual * self.hidden {
            return Err(EngineError::input(format!(
                "expert input: state has {} values (expected {}), frame {} (expected {} = {} tokens x {})",
                state.len(),
                c.state_dim,
                frame.len(),
                c.n_visual * self.hidden,
                c.n_visual,
                self.hidden
            )));
        }
        let bufs = &mut ws.bufs;
        b.write_rows(&mut bufs.state, 0, state)?;
        b.write_rows(&mut bufs.frame, 0, frame)?;
        b.set_scalar(&bufs.n_visible, n_visible)?;
        let id = b.kv_id(kv);
        match ws.graphs.iter().find(|(k, _)| *k == id) {
            Some((_, graph)) if b.graph_ready(graph) => b.replay(graph)?,
            // Spent (wgpu's recorded work, not rearmed since): directly.
            Some(_) => self.compute(b, kv, bufs)?,
            None => {
                // The first tick on a buffer runs directly (lazy device
                // allocations happen outside any capture), then its work is
                // captured for the ticks after.
                self.compute(b, kv, bufs)?;
                if let Some(graph) = b.capture(&mut || self.compute(b, kv, bufs))? {
                    ws.graphs.push((id, graph));
                }
            }
        }
        let out = b.read(&bufs.out)?;
        Ok(out.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
    }

    /// Between ticks: where the last tick on `kv` used up its captured work
    /// (wgpu's recorded command buffer, `FASTSLOW_WGPU_RECORD_AHEAD`),
    /// records it again, so that the next tick is its input writes and one
    /// submit; nothing elsewhere (a CUDA graph replays as it is). A tick
    /// without it runs its work directly.
    pub fn prepare(&self, b: &B, kv: &B::Kv, ws: &mut ExpertWorkspace<B>) -> Result<()> {
        let id = b.kv_id(kv);
        let bufs = &mut ws.bufs;
        if let Some((_, graph)) = ws.graphs.iter().find(|(k, _)| *k == id) {
            if !b.graph_ready(graph) {
                b.rearm(graph, &mut || self.compute(b, kv, bufs))?;
            }
        }
        Ok(())
    }

    /// The device work of a tick, from the staged inputs to `out`: no host
    /// transfer, so it can be captured.
    fn compute(&self, b: &B, kv: &B::Kv, ws: &mut ExpertBuffers<B>) -> Result<()> {
        let c = &self.config;
        self.state_in
            .forward(b, &ws.state, &mut ws.state_hidden, &mut ws.state_token)?;
        b.linear(
            &ws.frame,
            &self.visual_in_w,
            Some(&self.visual_in_b),
            Act::None,
            &mut ws.visual,
        )?;

        let x = &mut ws.tokens.x;
        let (nv, nw) = (c.n_visual, c.n_waypoints);
        b.gather_rows(&ws.state_token, &[0], x, 0)?;
        b.gather_rows(&ws.visual, &(0..nv).collect::<Vec<_>>(), x, 1)?;
        b.gather_rows(&self.queries, &(0..nw).collect::<Vec<_>>(), x, 1 + nv)?;
        b.add(x, &self.pos_emb)?;

        self.stack.forward(
            b,
            &mut ws.tokens,
            Attention::Expert {
                kv,
                n_visible: &ws.n_visible,
            },
        )?;

        let query_rows: Vec<usize> = (1 + nv..1 + nv + nw).collect();
        b.gather_rows(&ws.tokens.h, &query_rows, &mut ws.at_queries, 0)?;
        self.head
            .forward(b, &ws.at_queries, &mut ws.head_hidden, &mut ws.out)
    }
}
