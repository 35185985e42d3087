//! `elementwise.cu`: row gathers and the elementwise add.

use super::{f16_bytes, grid_1d, need};
use crate::{launch, CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// `dst[dst_row + i] = src[rows[i]]`, rows of `cols` values. Runs of
/// consecutive rows become device-to-device copies (graph-capturable);
/// scattered rows upload their indices and launch the gather kernel.
pub fn gather_rows(
    gpu: &Gpu,
    src: &DevBuf,
    src_rows: usize,
    rows: &[usize],
    dst: &DevBuf,
    dst_row: usize,
    cols: usize,
) -> Result<()> {
    if let Some(bad) = rows.iter().find(|&&r| r >= src_rows) {
        return Err(CudaError::Shape(format!(
            "gather_rows: row {bad} of {src_rows}"
        )));
    }
    need(dst, dst_row * cols, rows.len() * cols, "gather_rows dst")?;
    need(src, 0, src_rows * cols, "gather_rows src")?;
    let contiguous = rows.windows(2).all(|w| w[1] == w[0] + 1);
    if rows.is_empty() {
        return Ok(());
    }
    if contiguous {
        return copy(
            gpu,
            src,
            rows[0] * cols,
            dst,
            dst_row * cols,
            rows.len() * cols,
        );
    }
    let idx: Vec<i32> = rows.iter().map(|&r| r as i32).collect();
    let mut held = gpu.gather_index.lock().unwrap();
    if held.as_ref().is_none_or(|b| b.bytes < 4 * idx.len()) {
        // Rarely: a longer list than any before (the old buffer is freed
        // in stream order, after the gathers that read it).
        *held = Some(gpu.alloc(4 * idx.len().next_power_of_two())?);
    }
    let idx_buf = held.as_ref().expect("made above");
    gpu.upload(idx_buf, 0, &idx)?;
    let (sp, ip, dp, c) = (
        src.ptr,
        idx_buf.ptr,
        dst.ptr + f16_bytes(dst_row * cols) as u64,
        cols as i32,
    );
    let cfg = LaunchConfig {
        grid_dim: (rows.len() as u32, 1, 1),
        block_dim: (128, 1, 1),
        shared_mem_bytes: 0,
    };
    // No wait: the next upload into the index buffer is ordered after this
    // kernel on the stream.
    launch!(gpu, "gather_rows_f16", cfg; sp, ip, dp, c)
}

/// `dst[dst_at..][..n] = src[src_at..][..n]` (in values), with the copy
/// kernel: inside a graph it keeps the launch order that a memcpy node would
/// break (`launch_order.cuh`).
pub fn copy(
    gpu: &Gpu,
    src: &DevBuf,
    src_at: usize,
    dst: &DevBuf,
    dst_at: usize,
    n: usize,
) -> Result<()> {
    need(src, src_at, n, "copy src")?;
    need(dst, dst_at, n, "copy dst")?;
    if n == 0 {
        return Ok(());
    }
    let (sp, dp, nn) = (
        src.ptr + f16_bytes(src_at) as u64,
        dst.ptr + f16_bytes(dst_at) as u64,
        n as i64,
    );
    // Four 16-byte copies a thread in flight; at most 16 blocks an SM.
    let blocks = n.div_ceil(8 * 4 * 256).clamp(1, 16 * gpu.sm_count);
    let cfg = LaunchConfig {
        grid_dim: (blocks as u32, 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    };
    launch!(gpu, "copy_f16", cfg; sp, dp, nn)
}

/// `x += y` over `n` values.
pub fn add(gpu: &Gpu, x: &DevBuf, y: &DevBuf, n: usize) -> Result<()> {
    need(x, 0, n, "add x")?;
    need(y, 0, n, "add y")?;
    if n == 0 {
        return Ok(());
    }
    let (xp, yp, nn) = (x.ptr, y.ptr, n as i32);
    launch!(gpu, "add_f16", grid_1d(n, 256); xp, yp, nn)
}
