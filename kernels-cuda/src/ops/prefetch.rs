//! `prefetch.cu`: weight prefetch hints into L2.

use crate::{CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// Ranges one hint launch takes.
pub const MAX_RANGES: usize = 4;

/// Starts pulling `bufs` (constant data a later kernel on the stream reads)
/// into L2 with one `prefetch_to_l2` launch, where `Gpu::prefetch` is on
/// and they fit in half of the L2 (a larger hint would evict itself before
/// its reader ran); nothing otherwise. Never changes a result; returns
/// whether it launched.
pub fn prefetch(gpu: &Gpu, bufs: &[&DevBuf]) -> Result<bool> {
    if bufs.len() > MAX_RANGES {
        return Err(CudaError::Shape(format!(
            "prefetch: {} ranges, at most {MAX_RANGES}",
            bufs.len()
        )));
    }
    let total: usize = bufs.iter().map(|b| b.bytes).sum();
    if !gpu.prefetch || total == 0 || total > gpu.l2_bytes / 2 {
        return Ok(false);
    }
    let mut ptrs = [0u64; MAX_RANGES];
    let mut bytes = [0u64; MAX_RANGES];
    for (i, b) in bufs.iter().enumerate() {
        ptrs[i] = b.ptr;
        bytes[i] = b.bytes as u64;
    }
    // About 8 lines of 128 bytes a thread, at most a block an SM.
    let lines = total.div_ceil(128);
    let blocks = lines.div_ceil(256 * 8).clamp(1, gpu.sm_count);
    let cfg = LaunchConfig {
        grid_dim: (blocks as u32, 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    };
    let [p0, p1, p2, p3] = ptrs;
    let [b0, b1, b2, b3] = bytes;
    let mut params = [
        &p0 as *const _ as *mut core::ffi::c_void,
        &b0 as *const _ as *mut _,
        &p1 as *const _ as *mut _,
        &b1 as *const _ as *mut _,
        &p2 as *const _ as *mut _,
        &b2 as *const _ as *mut _,
        &p3 as *const _ as *mut _,
        &b3 as *const _ as *mut _,
    ];
    // SAFETY: eight parameters of the kernel's types (pointers and u64
    // byte counts), each range inside a live buffer; the kernel only
    // prefetches, it reads and writes nothing.
    unsafe { gpu.launch_hint("prefetch_to_l2", cfg, &mut params)? };
    Ok(true)
}
