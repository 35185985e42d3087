//! Launch wrappers, one module per kernel family (each beside its `.cu`).
//! Every wrapper checks the shapes it is given against the buffers' sizes
//! before it launches, so a wrong call is an error, not a fault.

pub mod attention;
pub mod elementwise;
pub mod expert_stack;
pub mod linear;
pub mod norm;
pub mod prefetch;
pub mod rope;

use crate::{CudaError, DevBuf, Result};

/// Bytes of `n` fp16 values.
pub const fn f16_bytes(n: usize) -> usize {
    2 * n
}

/// Fails unless `buf` holds at least `offset + n` fp16 values.
pub fn need(buf: &DevBuf, offset: usize, n: usize, what: &str) -> Result<()> {
    if f16_bytes(offset + n) > buf.bytes {
        return Err(CudaError::Shape(format!(
            "{what}: needs {} fp16 values at offset {offset}, buffer holds {}",
            n,
            buf.bytes / 2
        )));
    }
    Ok(())
}

/// A 1-D launch of `n` threads in blocks of `block`.
pub fn grid_1d(n: usize, block: u32) -> cudarc::driver::LaunchConfig {
    cudarc::driver::LaunchConfig {
        grid_dim: (n.div_ceil(block as usize).max(1) as u32, 1, 1),
        block_dim: (block, 1, 1),
        shared_mem_bytes: 0,
    }
}
