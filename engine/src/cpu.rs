//! The CPU reference backend: plain f32 loops, parallel over rows with rayon.
//! It is the oracle every device kernel is tested against, so it favours
//! obviously-right code over speed. Dot products accumulate in f32 in a fixed
//! order that does not depend on how many rows a call holds, so a prefill and
//! an incremental append give bit-identical results.

use crate::backend::{check, Act, AttnShape, Backend, DeviceTensor, KvShape, Rope};
use crate::error::{EngineError, Result};
use fastslow_loader::TensorView;
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::Instant;

/// A row-major f32 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct CpuTensor {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl CpuTensor {
    fn row(&self, r: usize) -> &[f32] {
        &self.data[r * self.cols..(r + 1) * self.cols]
    }
}

impl DeviceTensor for CpuTensor {
    fn rows(&self) -> usize {
        self.rows
    }
    fn cols(&self) -> usize {
        self.cols
    }
}

/// One KV cache buffer: per layer, keys and values laid out
/// `[kv_head][position][head_dim]`. Each layer sits behind its own lock, so
/// that an append writing new positions of a layer (through a shared
/// reference, see [`Backend::rope_kv_append`]) and the expert reading the
/// published positions of that layer on another thread never race; the lock
/// is held for the copy of the new rows only, never for a whole forward.
#[derive(Debug)]
pub struct CpuKv {
    pub shape: KvShape,
    layers: Vec<RwLock<CpuKvLayer>>,
}

#[derive(Debug, Clone)]
struct CpuKvLayer {
    k: Vec<f32>,
    v: Vec<f32>,
}

impl Clone for CpuKv {
    fn clone(&self) -> CpuKv {
        CpuKv {
            shape: self.shape,
            layers: (0..self.layers.len())
                .map(|l| RwLock::new(self.read(l).clone()))
                .collect(),
        }
    }
}

impl CpuKv {
    /// Offset of `(head, pos)` within one layer.
    fn at(&self, head: usize, pos: usize) -> usize {
        let s = &self.shape;
        (head * s.capacity + pos) * s.head_dim
    }

    fn read(&self, layer: usize) -> RwLockReadGuard<'_, CpuKvLayer> {
        // A panic while holding the lock leaves plain numbers behind: use them.
        self.layers[layer]
            .read()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn write(&self, layer: usize) -> RwLockWriteGuard<'_, CpuKvLayer> {
        self.layers[layer]
            .write()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

#[derive(Debug, Default, Clone)]
pub struct CpuBackend;

fn mismatch(op: &str, what: String) -> EngineError {
    EngineError::Backend(format!("cpu {op}: shape mismatch: {what}"))
}

/// Dot product with eight partial sums (vectorises; fixed order).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = a.len() / 8;
    for c in 0..chunks {
        for l in 0..8 {
            acc[l] += a[c * 8 + l] * b[c * 8 + l];
        }
    }
    let mut tail = 0f32;
    for i in chunks * 8..a.len() {
        tail += a[i] * b[i];
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

fn rmsnorm_row(x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
    let ms = x.iter().map(|v| (*v as f64) * (*v as f64)).sum::<f64>() / x.len() as f64;
    let inv = 1.0 / ((ms as f32) + eps).sqrt();
    for ((o, xv), wv) in out.iter_mut().zip(x).zip(w) {
        *o = xv * inv * wv;
    }
}

/// Multiply-adds under which an op stays on the calling thread: handing it
/// to the rayon pool (a wake-up and a wait) costs more than the work. On 2
/// cores, 2^14 took the 100,000-tick async stress test (a micro model) from
/// 125 to 104 s and left the tiny preset's append and expert tick as they
/// were; 2^16 and 2^17 (73 and 56 s) made those 15-25 % slower.
const PARALLEL_MIN_WORK: usize = 1 << 14;

/// `f(i, chunk)` for every `chunk`-long chunk of `data`, each about `work`
/// multiply-adds: on the rayon pool in pieces of at least
/// [`PARALLEL_MIN_WORK`], or here when the whole is smaller. Chunks are
/// independent, so the result does not depend on which (bit for bit).
fn for_each_chunk(
    data: &mut [f32],
    chunk: usize,
    work: usize,
    f: impl Fn(usize, &mut [f32]) + Sync + Send,
) {
    if chunk == 0 {
        return;
    }
    let per_piece = PARALLEL_MIN_WORK.div_ceil(work.max(1));
    if data.len() / chunk <= per_piece {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    } else {
        data.par_chunks_mut(chunk)
            .with_min_len(per_piece)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// `out[r][o] = act(x[r] · w[o] + b[o])`, parallel over output features.
fn matmul(x: &CpuTensor, w: &CpuTensor, bias: Option<&CpuTensor>, act: Act, out: &mut [f32]) {
    let (n, o) = (x.rows, w.rows);
    let mut by_feature = vec![0f32; n * o];
    for_each_chunk(&mut by_feature, n, n * x.cols, |j, col| {
        let wj = w.row(j);
        let b = bias.map_or(0.0, |b| b.data[j]);
        for (r, c) in col.iter_mut().enumerate() {
            *c = act.apply(dot(x.row(r), wj) + b);
        }
    });
    for r in 0..n {
        for j in 0..o {
            out[r * o + j] = by_feature[j * n + r];
        }
    }
}

/// Softmax-weighted sum over `keys` scored against `q`; `keys(i)` and
/// `values(i)` give the i-th key and value vector.
fn attend<'a>(
    q: &[f32],
    scale: f32,
    n: usize,
    keys: impl Fn(usize) -> &'a [f32],
    values: impl Fn(usize) -> &'a [f32],
    out: &mut [f32],
) {
    let scores: Vec<f32> = (0..n).map(|i| dot(q, keys(i)) * scale).collect();
    let max = scores.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f32> = scores.iter().map(|s| (s - max).exp()).collect();
    let total: f32 = weights.iter().sum();
    out.iter_mut().for_each(|o| *o = 0.0);
    for (i, w) in weights.iter().enumerate() {
        let p = w / total;
        for (o, v) in out.iter_mut().zip(values(i)) {
            *o += p * v;
        }
    }
}

/// The CPU's model name in `/proc/cpuinfo` text (`model name` on x86,
/// `Model` or `Hardware` on some ARM kernels).
pub fn cpu_model(cpuinfo: &str) -> Option<String> {
    ["model name", "Model", "Hardware", "cpu model"]
        .iter()
        .find_map(|key| {
            cpuinfo.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                (k.trim() == *key && !v.trim().is_empty()).then(|| v.trim().to_string())
            })
        })
}

// Every op starts at `gate::yield_point`: on a slow-system thread it waits
// while the agent's tick runs (the tick gets the cores), elsewhere a no-op.
impl Backend for CpuBackend {
    type Tensor = CpuTensor;
    type Kv = CpuKv;
    type Scalar = AtomicUsize;
    type Graph = ();
    type Timer = Instant;

    /// Available host memory (`MemAvailable`, within the cgroup's limit).
    fn free_memory(&self) -> Result<Option<u64>> {
        Ok(crate::memory::host_available())
    }

    fn value_bytes(&self) -> usize {
        4
    }

    fn name(&self) -> String {
        format!(
            "cpu (f32 reference, {} threads)",
            rayon::current_num_threads()
        )
    }

    /// The CPU's model from `/proc/cpuinfo` (Linux); the driver is the
    /// kernel's release, the nearest thing a CPU has to one.
    fn device_info(&self) -> crate::backend::DeviceInfo {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cores = cpuinfo
            .lines()
            .filter(|l| l.starts_with("processor"))
            .count();
        let model = cpu_model(&cpuinfo).unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let release = std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|r| format!("{} {}", std::env::consts::OS, r.trim()))
            .unwrap_or_default();
        crate::backend::DeviceInfo {
            card: if cores > 0 {
                format!("{model} ({cores} logical cores)")
            } else {
                model
            },
            driver: release,
        }
    }

    fn upload(&self, t: &TensorView<'_>) -> Result<CpuTensor> {
        let data = t.to_f32()?;
        let cols = *t.shape.last().unwrap_or(&1);
        let rows = data.len().checked_div(cols).unwrap_or(0);
        Ok(CpuTensor { rows, cols, data })
    }

    fn upload_stacked(&self, parts: &[TensorView<'_>]) -> Result<CpuTensor> {
        let mut out: Option<CpuTensor> = None;
        for p in parts {
            let t = self.upload(p)?;
            match &mut out {
                None => out = Some(t),
                Some(o) if o.cols == t.cols => {
                    o.rows += t.rows;
                    o.data.extend_from_slice(&t.data);
                }
                Some(o) => {
                    return Err(mismatch(
                        "upload_stacked",
                        format!("{} vs {} columns", o.cols, t.cols),
                    ))
                }
            }
        }
        out.ok_or_else(|| EngineError::Backend("upload_stacked of nothing".into()))
    }

    fn alloc(&self, rows: usize, cols: usize) -> Result<CpuTensor> {
        Ok(CpuTensor {
            rows,
            cols,
            data: vec![f32::NAN; rows * cols],
        })
    }

    fn write_rows(&self, dst: &mut CpuTensor, row: usize, data: &[f32]) -> Result<()> {
        let start = row * dst.cols;
        check::write_rows(dst, row, data.len())?;
        dst.data[start..start + data.len()].copy_from_slice(data);
        Ok(())
    }

    fn read(&self, t: &CpuTensor) -> Result<Vec<f32>> {
        Ok(t.data.clone())
    }

    fn alloc_kv(&self, shape: KvShape) -> Result<CpuKv> {
        let n = shape.kv_heads * shape.capacity * shape.head_dim;
        Ok(CpuKv {
            shape,
            layers: (0..shape.layers)
                .map(|_| {
                    RwLock::new(CpuKvLayer {
                        k: vec![f32::NAN; n],
                        v: vec![f32::NAN; n],
                    })
                })
                .collect(),
        })
    }

    fn read_kv(&self, kv: &CpuKv, layer: usize, len: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let s = kv.shape;
        check::read_kv(kv.shape, layer, len)?;
        let l = kv.read(layer);
        Ok((s.layer_to_rows(&l.k, len), s.layer_to_rows(&l.v, len)))
    }

    /// The same reference backend (it holds no state): the worker thread's
    /// ops run on the same rayon pool unless it installs its own.
    fn fork(&self) -> Result<CpuBackend> {
        Ok(CpuBackend)
    }

    fn kv_id(&self, kv: &CpuKv) -> usize {
        kv.layers.as_ptr() as usize
    }

    fn alloc_scalar(&self) -> Result<AtomicUsize> {
        Ok(AtomicUsize::new(0))
    }

    fn set_scalar(&self, s: &AtomicUsize, value: usize) -> Result<()> {
        s.store(value, Ordering::Relaxed);
        Ok(())
    }

    fn capture(&self, _issue: &mut dyn FnMut() -> Result<()>) -> Result<Option<()>> {
        Ok(None)
    }

    fn replay(&self, _graph: &()) -> Result<()> {
        Ok(())
    }

    fn start_timer(&self) -> Result<Instant> {
        Ok(Instant::now())
    }

    fn elapsed_ms(&self, timer: &Instant) -> Result<f64> {
        Ok(timer.elapsed().as_secs_f64() * 1e3)
    }

    fn gather_rows(
        &self,
        src: &CpuTensor,
        rows: &[usize],
        dst: &mut CpuTensor,
        dst_row: usize,
    ) -> Result<()> {
        crate::gate::yield_point();
        check::gather_rows(src, rows, dst, dst_row)?;
        for (i, &r) in rows.iter().enumerate() {
            if r >= src.rows {
                return Err(mismatch("gather_rows", format!("row {r} of {}", src.rows)));
            }
            let d = (dst_row + i) * dst.cols;
            dst.data[d..d + dst.cols].copy_from_slice(src.row(r));
        }
        Ok(())
    }

    fn add(&self, x: &mut CpuTensor, y: &CpuTensor) -> Result<()> {
        crate::gate::yield_point();
        check::same("add", x, y)?;
        x.data.iter_mut().zip(&y.data).for_each(|(a, b)| *a += b);
        Ok(())
    }

    fn rmsnorm(&self, x: &CpuTensor, w: &CpuTensor, eps: f32, out: &mut CpuTensor) -> Result<()> {
        crate::gate::yield_point();
        check::rmsnorm(x, w, out)?;
        for_each_chunk(&mut out.data, x.cols, x.cols, |r, o| {
            rmsnorm_row(x.row(r), &w.data, eps, o)
        });
        Ok(())
    }

    fn linear(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        bias: Option<&CpuTensor>,
        act: Act,
        out: &mut CpuTensor,
    ) -> Result<()> {
        crate::gate::yield_point();
        check::linear(x, w, bias, out)?;
        matmul(x, w, bias, act, &mut out.data);
        Ok(())
    }

    fn linear_residual(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        residual: &mut CpuTensor,
    ) -> Result<()> {
        crate::gate::yield_point();
        check::linear(x, w, None, residual)?;
        let mut delta = vec![0f32; x.rows * w.rows];
        matmul(x, w, None, Act::None, &mut delta);
        residual
            .data
            .iter_mut()
            .zip(&delta)
            .for_each(|(r, d)| *r += d);
        Ok(())
    }

    fn swiglu(&self, x: &CpuTensor, gate_up: &CpuTensor, out: &mut CpuTensor) -> Result<()> {
        crate::gate::yield_point();
        let f = gate_up.rows / 2;
        check::swiglu(x, gate_up, out)?;
        let mut both = vec![0f32; x.rows * 2 * f];
        matmul(x, gate_up, None, Act::None, &mut both);
        for r in 0..x.rows {
            for j in 0..f {
                let (g, u) = (both[r * 2 * f + j], both[r * 2 * f + f + j]);
                out.data[r * f + j] = Act::Silu.apply(g) * u;
            }
        }
        Ok(())
    }

    fn rope_kv_append(
        &self,
        qkv: &mut CpuTensor,
        shape: AttnShape,
        rope: &Rope,
        kv: &CpuKv,
        layer: usize,
        start: usize,
    ) -> Result<()> {
        crate::gate::yield_point();
        check::rope_kv_append(qkv, shape, kv.shape, layer, start)?;
        let (d, half) = (shape.head_dim, shape.head_dim / 2);
        let cols = qkv.cols;
        let mut l = kv.write(layer);
        for r in 0..qkv.rows {
            let pos = start + r;
            let row = &mut qkv.data[r * cols..(r + 1) * cols];
            // Query heads then key heads: both rotate (rotate_half pairs i, i + d/2).
            for head in row[..shape.q_width() + shape.kv_width()].chunks_mut(d) {
                for i in 0..half {
                    let (c, sn) = rope.cos_sin(pos, i);
                    let (a, b) = (head[i], head[i + half]);
                    head[i] = a * c - b * sn;
                    head[i + half] = b * c + a * sn;
                }
            }
            for h in 0..shape.kv_heads {
                let at = kv.at(h, pos);
                let k0 = shape.q_width() + h * d;
                let v0 = shape.q_width() + shape.kv_width() + h * d;
                l.k[at..at + d].copy_from_slice(&row[k0..k0 + d]);
                l.v[at..at + d].copy_from_slice(&row[v0..v0 + d]);
            }
        }
        Ok(())
    }

    fn causal_attention(
        &self,
        qkv: &CpuTensor,
        shape: AttnShape,
        kv: &CpuKv,
        layer: usize,
        start: usize,
        out: &mut CpuTensor,
    ) -> Result<()> {
        crate::gate::yield_point();
        check::causal_attention(qkv, shape, kv.shape, layer, start, out)?;
        let d = shape.head_dim;
        let guard = kv.read(layer);
        let l: &CpuKvLayer = &guard;
        // Keys and values: 2 d multiply-adds a position, up to start + rows positions.
        let work = 2 * d * (start + qkv.rows);
        for_each_chunk(&mut out.data, d, work, |i, o| {
            let (r, h) = (i / shape.heads, i % shape.heads);
            let g = h / shape.group();
            let q = &qkv.row(r)[h * d..(h + 1) * d];
            let base = kv.at(g, 0);
            attend(
                q,
                shape.scale(),
                start + r + 1,
                |p| &l.k[base + p * d..base + (p + 1) * d],
                |p| &l.v[base + p * d..base + (p + 1) * d],
                o,
            );
        });
        Ok(())
    }

    fn expert_attention(
        &self,
        qkv: &CpuTensor,
        shape: AttnShape,
        kv: &CpuKv,
        layer: usize,
        n_visible: &AtomicUsize,
        out: &mut CpuTensor,
    ) -> Result<()> {
        crate::gate::yield_point();
        let n_visible = n_visible.load(Ordering::Relaxed);
        check::expert_attention(qkv, shape, kv.shape, layer, out)?;
        if n_visible > kv.shape.capacity {
            return Err(mismatch(
                "expert_attention",
                format!("n_visible {n_visible} of {:?}", kv.shape),
            ));
        }
        let d = shape.head_dim;
        let n_own = qkv.rows;
        let guard = kv.read(layer);
        let l: &CpuKvLayer = &guard;
        for_each_chunk(&mut out.data, d, 2 * d * (n_visible + n_own), |i, o| {
            let (r, h) = (i / shape.heads, i % shape.heads);
            let g = h / shape.group();
            let q = &qkv.row(r)[h * d..(h + 1) * d];
            let base = kv.at(g, 0);
            let k0 = shape.q_width() + g * d;
            let v0 = shape.q_width() + shape.kv_width() + g * d;
            attend(
                q,
                shape.scale(),
                n_visible + n_own,
                |p| {
                    if p < n_visible {
                        &l.k[base + p * d..base + (p + 1) * d]
                    } else {
                        &qkv.row(p - n_visible)[k0..k0 + d]
                    }
                },
                |p| {
                    if p < n_visible {
                        &l.v[base + p * d..base + (p + 1) * d]
                    } else {
                        &qkv.row(p - n_visible)[v0..v0 + d]
                    }
                },
                o,
            );
        });
        Ok(())
    }
}

#[cfg(test)]
mod cpu_model_tests {
    use super::cpu_model;

    #[test]
    fn the_cpu_model_is_read_from_cpuinfo_text() {
        let x86 = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Platinum 8480C\n";
        assert_eq!(
            cpu_model(x86).as_deref(),
            Some("Intel(R) Xeon(R) Platinum 8480C")
        );
        let arm =
            "processor\t: 0\nBogoMIPS\t: 108.00\n\nModel\t\t: Raspberry Pi 4 Model B Rev 1.4\n";
        assert_eq!(
            cpu_model(arm).as_deref(),
            Some("Raspberry Pi 4 Model B Rev 1.4")
        );
        assert_eq!(cpu_model(""), None);
    }
}
