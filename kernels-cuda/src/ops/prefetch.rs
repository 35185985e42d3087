//! `prefetch.cu`: weight prefetch hints into L2.

use crate::{launch, CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// Ranges one hint launch takes.
pub const MAX_RANGES: usize = 4;

/// Starts pulling `bufs` (constant data a later kernel on the stream reads)
/// into L2 with one `prefetch_to_l2` launch, where `Gpu::prefetch` is on
/// and they fit in half of the L2 (a larger hint would evict itself before
/// its reader ran); nothing otherwise. Never changes a result; returns
/// whether it launched.
pub fn prefetch<'a>(gpu: &Gpu, bufs: impl IntoIterator<Item = &'a DevBuf>) -> Result<bool> {
    if !gpu.prefetch {
        return Ok(false);
    }
    let (mut ptrs, mut bytes) = ([0u64; MAX_RANGES], [0u64; MAX_RANGES]);
    for (i, b) in bufs.into_iter().enumerate() {
        if i == MAX_RANGES {
            return Err(CudaError::Shape(format!(
                "prefetch: more than {MAX_RANGES} ranges"
            )));
        }
        (ptrs[i], bytes[i]) = (b.ptr, b.bytes as u64);
    }
    let total = bytes.iter().sum::<u64>() as usize;
    let Some(blocks) = prefetch_blocks(true, total, gpu.l2_bytes, gpu.sm_count) else {
        return Ok(false);
    };
    let cfg = LaunchConfig {
        grid_dim: (blocks as u32, 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    };
    let [p0, p1, p2, p3] = ptrs;
    let [b0, b1, b2, b3] = bytes;
    launch!(hint gpu, "prefetch_to_l2", cfg; p0, b0, p1, b1, p2, b2, p3, b3)?;
    Ok(true)
}

/// The blocks of 256 threads a hint of `total` bytes launches: about 8
/// lines of 128 bytes a thread, at most a block an SM; `None` (no launch)
/// when hints are off, empty, or over half the L2 (`l2_bytes`).
fn prefetch_blocks(on: bool, total: usize, l2_bytes: usize, sm_count: usize) -> Option<usize> {
    if !on || total == 0 || total > l2_bytes / 2 {
        return None;
    }
    Some(
        total
            .div_ceil(128)
            .div_ceil(256 * 8)
            .clamp(1, sm_count.max(1)),
    )
}

#[cfg(test)]
mod tests {
    use super::prefetch_blocks;

    #[test]
    fn hints_launch_where_they_fit_in_half_the_l2() {
        let (l2, sms) = (50 << 20, 132);
        // The expert's FFN-side weights (8.2 MB) and next QKV (12.6 MB).
        assert_eq!(prefetch_blocks(true, 8_200_000, l2, sms), Some(32));
        assert_eq!(prefetch_blocks(true, 12_582_912, l2, sms), Some(48));
        // A 7B backbone matrix (100 MB) is dropped, as is anything when off.
        assert_eq!(prefetch_blocks(true, 100 << 20, l2, sms), None);
        assert_eq!(prefetch_blocks(false, 8_200_000, l2, sms), None);
        assert_eq!(prefetch_blocks(true, 0, l2, sms), None);
        // Small hints take one block; large ones at most a block an SM.
        assert_eq!(prefetch_blocks(true, 4096, l2, sms), Some(1));
        assert_eq!(prefetch_blocks(true, 25 << 20, l2, 8), Some(8));
    }
}
