//! `linear_skinny.cu` and `linear_tc.cu`: projections and the fused SwiGLU.
//! (Stub signatures: the kernels are being written.)

use crate::{DevBuf, Gpu, Result};

/// Tokens up to which the skinny (weight-streaming) kernels are used.
pub const SKINNY_MAX_TOKENS: usize = 16;

/// `out[n, out_f] = act(x[n, in_f] · w[out_f, in_f]ᵀ + bias)`.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    _gpu: &Gpu,
    _x: &DevBuf,
    _w: &DevBuf,
    _bias: Option<&DevBuf>,
    _act: i32,
    _out: &DevBuf,
    _n: usize,
    _in_f: usize,
    _out_f: usize,
) -> Result<()> {
    Err(crate::CudaError::Shape(
        "linear: not implemented yet".into(),
    ))
}

/// `out[n, d_ff] = silu(x · gateᵀ) * (x · upᵀ)` with `w_gate_up = [gate; up]` `[2 d_ff, in_f]`.
#[allow(clippy::too_many_arguments)]
pub fn swiglu(
    _gpu: &Gpu,
    _x: &DevBuf,
    _w_gate_up: &DevBuf,
    _out: &DevBuf,
    _n: usize,
    _in_f: usize,
    _d_ff: usize,
) -> Result<()> {
    Err(crate::CudaError::Shape(
        "swiglu: not implemented yet".into(),
    ))
}
