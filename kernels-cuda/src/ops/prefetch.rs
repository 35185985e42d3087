//! `prefetch.cu`: weight prefetch hints into L2.

use crate::{launch, CudaError, DevBuf, Gpu, Result};
use cudarc::driver::LaunchConfig;

/// Ranges one hint takes.
pub const MAX_RANGES: usize = 4;

/// launch_order.cuh's `L2Hint`, passed by value: up to [`MAX_RANGES`]
/// ranges of constant data (device pointer and bytes; 0 bytes: none) that
/// a later kernel on the stream reads.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct L2Hint {
    pub ptrs: [u64; MAX_RANGES],
    pub bytes: [u64; MAX_RANGES],
}

impl L2Hint {
    pub fn total(&self) -> u64 {
        self.bytes.iter().sum()
    }

    /// Adds `other`'s ranges into this hint's free slots, as many as fit
    /// (the rest are dropped: a hint is never needed for a result).
    pub fn merge(&mut self, other: &L2Hint) {
        for (&p, &b) in other.ptrs.iter().zip(&other.bytes).filter(|(_, &b)| b > 0) {
            if let Some(i) = self.bytes.iter().position(|&x| x == 0) {
                (self.ptrs[i], self.bytes[i]) = (p, b);
            }
        }
    }
}

/// What `Backend::prefetch` hints do on CUDA (`FASTSLOW_PREFETCH`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prefetch {
    /// Nothing (the default).
    Off,
    /// `=1`: a `prefetch_to_l2` launch of their own (slower on the H200,
    /// session 11: two launches a layer on the chain's critical path).
    Launch,
    /// `=ride`: carried by the next launch on the stream where its kernel
    /// takes hints (the skinny projections' `ahead` argument: their blocks
    /// prefetch their share before their wait), dropped otherwise; no launch
    /// of its own.
    Ride,
}

impl Prefetch {
    pub fn as_str(self) -> &'static str {
        match self {
            Prefetch::Off => "off",
            Prefetch::Launch => "launched",
            Prefetch::Ride => "riding on the next projection",
        }
    }
}

/// Starts pulling `bufs` (constant data a later kernel on the stream reads)
/// into L2 where `Gpu::prefetch` is on and they fit in half of the L2 (a
/// larger hint would evict itself before its reader ran): with one
/// `prefetch_to_l2` launch ([`Prefetch::Launch`]), or left for the next
/// launch to carry ([`Prefetch::Ride`]). Never changes a result; returns
/// whether it launched or left a hint.
pub fn prefetch<'a>(gpu: &Gpu, bufs: impl IntoIterator<Item = &'a DevBuf>) -> Result<bool> {
    if gpu.prefetch == Prefetch::Off {
        return Ok(false);
    }
    let mut hint = L2Hint::default();
    for (i, b) in bufs.into_iter().enumerate() {
        if i == MAX_RANGES {
            return Err(CudaError::Shape(format!(
                "prefetch: more than {MAX_RANGES} ranges"
            )));
        }
        (hint.ptrs[i], hint.bytes[i]) = (b.ptr, b.bytes as u64);
    }
    let Some(blocks) = prefetch_blocks(true, hint.total() as usize, gpu.l2_bytes, gpu.sm_count)
    else {
        return Ok(false);
    };
    if gpu.prefetch == Prefetch::Ride {
        gpu.ride_ahead(&hint);
        return Ok(true);
    }
    let cfg = LaunchConfig {
        grid_dim: (blocks as u32, 1, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    };
    launch!(hint gpu, "prefetch_to_l2", cfg; hint)?;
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
    use super::{prefetch_blocks, L2Hint};

    #[test]
    fn hints_merge_into_free_slots_and_drop_the_rest() {
        let one = |p: u64, b: u64| L2Hint {
            ptrs: [p, 0, 0, 0],
            bytes: [b, 0, 0, 0],
        };
        let mut h = L2Hint::default();
        h.merge(&one(0x1000, 64));
        h.merge(&one(0, 0)); // an empty hint adds nothing
        h.merge(&L2Hint {
            ptrs: [0x2000, 0x3000, 0x4000, 0x5000],
            bytes: [128, 256, 512, 1024],
        });
        assert_eq!(h.ptrs, [0x1000, 0x2000, 0x3000, 0x4000]);
        assert_eq!(h.bytes, [64, 128, 256, 512]);
        assert_eq!(h.total(), 960);
        // The struct is the kernels' by-value argument: 64 bytes, C layout.
        assert_eq!(std::mem::size_of::<L2Hint>(), 64);
    }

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
