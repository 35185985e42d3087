//! `rope_append.cu`: rotary embedding and the KV-cache write.
//! (Stub signature: the kernel is being written.)

use super::attention::{AttnGeom, KvLayer};
use crate::{DevBuf, Gpu, Result};

/// Rotates the query and key heads of `n` rows of `qkv` (rows at absolute
/// positions `start..start + n`) in place, with `inv_freq` (f32,
/// `head_dim / 2`), and writes the rotated keys and the values into `kv` at
/// those positions, all heads in one launch.
pub fn rope_kv_append(
    _gpu: &Gpu,
    _qkv: &DevBuf,
    _n: usize,
    _geom: AttnGeom,
    _inv_freq: &DevBuf,
    _kv: KvLayer<'_>,
    _start: usize,
) -> Result<()> {
    Err(crate::CudaError::Shape(
        "rope_kv_append: not implemented yet".into(),
    ))
}
