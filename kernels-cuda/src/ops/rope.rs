//! `rope_append.cu`: rotary embedding and the KV-cache write.

use super::attention::{as_i32, AttnGeom, KvLayer};
use super::need;
use crate::{launch, CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// Rotates the query and key heads of `n` rows of `qkv` (rows at absolute
/// positions `start..start + n`) in place, with `inv_freq` (f32,
/// `head_dim / 2`), and writes the rotated keys and the values into `kv` at
/// those positions, all heads in one launch.
pub fn rope_kv_append(
    gpu: &Gpu,
    qkv: &DevBuf,
    n: usize,
    geom: AttnGeom,
    inv_freq: &DevBuf,
    kv: KvLayer<'_>,
    start: usize,
) -> Result<()> {
    geom.check("rope_kv_append")?;
    if start + n > kv.capacity {
        return Err(CudaError::Shape(format!(
            "rope_kv_append: rows {start}..{} past the cache capacity {}",
            start + n,
            kv.capacity
        )));
    }
    need(qkv, 0, n * geom.qkv_width(), "rope_kv_append qkv")?;
    if inv_freq.bytes < 4 * (geom.head_dim / 2) {
        return Err(CudaError::Shape(format!(
            "rope_kv_append: inv_freq holds {} bytes, needs {} f32",
            inv_freq.bytes,
            geom.head_dim / 2
        )));
    }
    let (kp, vp) = kv.layer_ptrs(geom, "rope_kv_append")?;
    if n == 0 {
        return Ok(());
    }
    // One thread per (row, head slot, rotation pair).
    let pairs = (geom.heads + 2 * geom.kv_heads) * geom.head_dim / 2;
    let cfg = LaunchConfig {
        grid_dim: (n as u32, pairs.div_ceil(128) as u32, 1),
        block_dim: (128, 1, 1),
        shared_mem_bytes: 0,
    };
    let (qp, fp) = (qkv.ptr, inv_freq.ptr);
    let n_ = as_i32(n, "rope_kv_append n")?;
    let heads = as_i32(geom.heads, "rope_kv_append heads")?;
    let kv_heads = as_i32(geom.kv_heads, "rope_kv_append kv_heads")?;
    let head_dim = geom.head_dim as i32;
    let capacity = as_i32(kv.capacity, "rope_kv_append capacity")?;
    let start_ = as_i32(start, "rope_kv_append start")?;
    launch!(gpu, "rope_kv_append_f16", cfg;
        qp, fp, kp, vp, n_, heads, kv_heads, head_dim, capacity, start_)
}
