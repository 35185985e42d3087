//! `causal_attention.cu` and `expert_attention.cu`.
//! (Stub signatures: the kernels are being written.)

use crate::{DevBuf, Gpu, Result};

/// Attention geometry: a fused QKV row holds `heads` query heads, then
/// `kv_heads` key heads, then `kv_heads` value heads, each `head_dim` wide;
/// query head `h` reads kv head `h / (heads / kv_heads)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttnGeom {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

impl AttnGeom {
    pub fn qkv_width(&self) -> usize {
        (self.heads + 2 * self.kv_heads) * self.head_dim
    }
}

/// One layer of a KV cache: keys and values laid out
/// `[layer][kv_head][position][head_dim]` in two buffers of fp16.
#[derive(Debug, Clone, Copy)]
pub struct KvLayer<'a> {
    pub k: &'a DevBuf,
    pub v: &'a DevBuf,
    pub layer: usize,
    pub capacity: usize,
}

/// Scratch of the split expert attention, sized once for a cache capacity.
pub struct ExpertScratch {
    pub partial_o: DevBuf,
    pub partial_ml: DevBuf,
    pub max_splits: usize,
}

/// Causal attention of `n` query rows of `qkv` at positions `start..` over
/// cache positions `0..=own position`; `out` is `[n, heads * head_dim]`.
pub fn causal_attention(
    _gpu: &Gpu,
    _qkv: &DevBuf,
    _n: usize,
    _geom: AttnGeom,
    _kv: KvLayer<'_>,
    _start: usize,
    _out: &DevBuf,
) -> Result<()> {
    Err(crate::CudaError::Shape(
        "causal_attention: not implemented yet".into(),
    ))
}

/// Scratch for queries of up to `n_q` rows over caches of up to `capacity` positions.
pub fn expert_scratch(
    _gpu: &Gpu,
    _n_q: usize,
    _geom: AttnGeom,
    _capacity: usize,
) -> Result<ExpertScratch> {
    Err(crate::CudaError::Shape(
        "expert_scratch: not implemented yet".into(),
    ))
}

/// The expert's attention: every query row of `qkv` (`n_q` rows) over keys
/// `[cache 0..n_visible; the rows' own keys]`, no mask, split across the
/// cache length with a log-sum-exp merge. `n_visible` is read on the device
/// from `visible` (one i32), so a captured graph serves every length.
#[allow(clippy::too_many_arguments)]
pub fn expert_attention(
    _gpu: &Gpu,
    _qkv: &DevBuf,
    _n_q: usize,
    _geom: AttnGeom,
    _kv: KvLayer<'_>,
    _visible: &DevBuf,
    _scratch: &ExpertScratch,
    _out: &DevBuf,
) -> Result<()> {
    Err(crate::CudaError::Shape(
        "expert_attention: not implemented yet".into(),
    ))
}
