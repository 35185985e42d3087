//! Whether a large allocation fits the device, asked before it is made: a
//! KV cache sized by a config (window cap, reserved tokens, the backbone's
//! geometry) that the device cannot hold is refused with the numbers, bytes
//! needed and bytes free, instead of ending in an allocation failure (or, on
//! the CPU, the out-of-memory killer).
//!
//! Free memory is [`Backend::free_memory`]: on the CPU the host's available
//! memory (`MemAvailable` of `/proc/meminfo`, lowered to what the process's
//! cgroup still allows), on CUDA the driver's free device memory; a backend
//! that cannot tell (wgpu) is not checked.

use crate::backend::{Backend, KvShape};
use crate::error::{EngineError, Result};

/// Bytes of `buffers` KV cache buffers of `shape` (keys and values) stored
/// with `value_bytes` per value; saturates rather than overflowing.
pub fn kv_bytes(shape: KvShape, buffers: usize, value_bytes: usize) -> u64 {
    [
        buffers,
        shape.layers,
        shape.kv_heads,
        shape.capacity,
        shape.head_dim,
        2,
        value_bytes,
    ]
    .iter()
    .fold(1u64, |acc, &n| acc.saturating_mul(n as u64))
}

/// `bytes` with a binary unit, for messages.
pub fn human(bytes: u64) -> String {
    const UNITS: [&str; 5] = ["KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut v = bytes as f64;
    let mut unit = "bytes";
    for u in UNITS {
        if v < 1024.0 {
            break;
        }
        v /= 1024.0;
        unit = u;
    }
    if unit == "bytes" {
        format!("{bytes} bytes")
    } else {
        format!("{v:.1} {unit}")
    }
}

/// Refuses `buffers` KV cache buffers of `shape` on `backend` when they need
/// more bytes than the device has free. Call it before allocating them.
pub fn check_kv_fits<B: Backend>(backend: &B, shape: KvShape, buffers: usize) -> Result<()> {
    let value_bytes = backend.value_bytes();
    let needed = kv_bytes(shape, buffers, value_bytes);
    let Some(free) = backend.free_memory()? else {
        return Ok(());
    };
    if needed <= free {
        return Ok(());
    }
    Err(EngineError::OutOfMemory {
        what: format!(
            "the KV cache ({buffers} buffer{} x {} layers x {} kv heads x {} positions x {} head dim x keys and values x {value_bytes} bytes)",
            if buffers == 1 { "" } else { "s" },
            shape.layers,
            shape.kv_heads,
            shape.capacity,
            shape.head_dim,
        ),
        needed,
        free,
        device: backend.name(),
    })
}

/// `MemAvailable` of `/proc/meminfo` text, in bytes.
pub fn parse_meminfo_available(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let mut words = line.split_whitespace().skip(1);
    let n: u64 = words.next()?.parse().ok()?;
    match words.next() {
        Some("kB") => n.checked_mul(1024),
        None => Some(n),
        Some(_) => None,
    }
}

/// What the cgroup of this process still allows: its limit less its usage
/// (v2 `memory.max` / `memory.current`, or v1 `memory.limit_in_bytes` /
/// `memory.usage_in_bytes`); `None` without a limit.
fn cgroup_headroom() -> Option<u64> {
    let read = |p: &str| std::fs::read_to_string(p).ok();
    let num = |s: Option<String>| s.and_then(|s| s.trim().parse::<u64>().ok());
    for (limit, usage) in [
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ] {
        // "max" (v2) or a huge number (v1, no limit) parse as no limit.
        if let (Some(l), Some(u)) = (num(read(limit)), num(read(usage))) {
            if l < (1u64 << 60) {
                return Some(l.saturating_sub(u));
            }
        }
    }
    None
}

/// Host memory this process may still allocate, in bytes (Linux); `None`
/// where the system does not say.
pub fn host_available() -> Option<u64> {
    let avail = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| parse_meminfo_available(&t));
    match (avail, cgroup_headroom()) {
        (Some(a), Some(c)) => Some(a.min(c)),
        (a, c) => a.or(c),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meminfo_is_parsed() {
        let text = "MemTotal:       24683584 kB\nMemFree:  100 kB\nMemAvailable:   23088904 kB\n";
        assert_eq!(parse_meminfo_available(text), Some(23088904 * 1024));
        assert_eq!(parse_meminfo_available("MemTotal: 5 kB\n"), None);
        assert_eq!(parse_meminfo_available("MemAvailable: x kB\n"), None);
    }

    #[test]
    fn kv_bytes_multiply_and_saturate() {
        let shape = KvShape {
            layers: 32,
            kv_heads: 32,
            head_dim: 128,
            capacity: 256,
        };
        // llama7b, fp16: 0.5 MB per position, two buffers.
        assert_eq!(kv_bytes(shape, 2, 2), 2 * 32 * 32 * 256 * 128 * 2 * 2);
        let huge = KvShape {
            capacity: usize::MAX,
            ..shape
        };
        assert_eq!(kv_bytes(huge, 2, 2), u64::MAX);
    }

    #[test]
    fn human_units() {
        assert_eq!(human(512), "512 bytes");
        assert_eq!(human(1536), "1.5 KiB");
        assert_eq!(human(3 << 30), "3.0 GiB");
    }
}
