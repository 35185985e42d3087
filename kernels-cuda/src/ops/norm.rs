//! `rmsnorm.cu`: RMSNorm over rows.

use super::need;
use crate::{launch, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

fn cfg(rows: usize) -> LaunchConfig {
    LaunchConfig {
        grid_dim: (rows as u32, 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    }
}

/// `out = rmsnorm(x) * w` over `rows` rows of `cols` (even) values.
pub fn rmsnorm(
    gpu: &Gpu,
    x: &DevBuf,
    w: &DevBuf,
    out: &DevBuf,
    rows: usize,
    cols: usize,
    eps: f32,
) -> Result<()> {
    need(x, 0, rows * cols, "rmsnorm x")?;
    need(w, 0, cols, "rmsnorm w")?;
    need(out, 0, rows * cols, "rmsnorm out")?;
    if rows == 0 {
        return Ok(());
    }
    let (xp, wp, op, c) = (x.ptr, w.ptr, out.ptr, cols as i32);
    launch!(gpu, "rmsnorm_f16", cfg(rows); xp, wp, op, c, eps)
}
