//! Small MLP heads: Linear, activation, Linear. LMDrive's `waypoints_predictor`
//! and `end_predictor` (ReLU), the expert's `state_in` and `head` (SiLU).

use crate::backend::{Act, Backend, DeviceTensor};
use crate::checkpoint::WeightSource;
use crate::error::Result;
use crate::model::transformer::require;

pub struct Mlp2<B: Backend> {
    pub w1: B::Tensor,
    pub b1: B::Tensor,
    pub act: Act,
    pub w2: B::Tensor,
    pub b2: B::Tensor,
}

impl<B: Backend> Mlp2<B> {
    /// Loads `{prefix}.0.{weight,bias}` and `{prefix}.2.{weight,bias}`.
    pub fn load(b: &B, src: &dyn WeightSource, prefix: &str, act: Act) -> Result<Self> {
        let t =
            |s: &str| -> Result<B::Tensor> { b.upload(&require(src, &format!("{prefix}.{s}"))?) };
        Ok(Mlp2 {
            w1: t("0.weight")?,
            b1: t("0.bias")?,
            act,
            w2: t("2.weight")?,
            b2: t("2.bias")?,
        })
    }

    pub fn hidden_width(&self) -> usize {
        self.w1.rows()
    }

    pub fn out_width(&self) -> usize {
        self.w2.rows()
    }

    /// `out = w2 · act(w1 · x + b1) + b2`; `hidden` is scratch of `[rows, hidden_width]`.
    pub fn forward(
        &self,
        b: &B,
        x: &B::Tensor,
        hidden: &mut B::Tensor,
        out: &mut B::Tensor,
    ) -> Result<()> {
        b.linear(x, &self.w1, Some(&self.b1), self.act, hidden)?;
        b.linear(hidden, &self.w2, Some(&self.b2), Act::None, out)
    }
}
