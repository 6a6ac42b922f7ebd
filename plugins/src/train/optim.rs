//! The optimizer of the released OS-AGDO (IROS 2025) / OOAL (CVPR 2024) recipe: SGD with
//! Nesterov momentum 0.9, weight decay 5e-4 and a learning rate of 0.01 annealed with a cosine
//! over all iterations (PyTorch `CosineAnnealingLR`, `eta_min` 0, stepped once per iteration).
//!
//! The update is PyTorch's `torch.optim.SGD` (dampening 0) written on the named variables
//! under `no_grad`: d = grad + wd * p; buf = d on the first step, else buf = mu * buf + d;
//! d = d + mu * buf; p = p - lr * d. A variable without a gradient (unused in the forward) is
//! skipped, weight decay included, as in PyTorch. The momentum buffers are kept by variable
//! name so that a checkpoint can carry them and a resumed run continues exactly.

use std::collections::BTreeMap;
use tch::{TchError, Tensor};

/// Initial learning rate.
pub const LEARNING_RATE: f64 = 0.01;
/// Nesterov momentum factor.
pub const MOMENTUM: f64 = 0.9;
/// L2 weight decay.
pub const WEIGHT_DECAY: f64 = 5e-4;

/// Learning rate of 1-based iteration `iter` of `total`: lr0 (1 + cos(pi (iter - 1) / total)) / 2.
pub fn cosine_lr(lr0: f64, iter: u64, total: u64) -> f64 {
    let t = iter.saturating_sub(1) as f64;
    let total = total.max(1) as f64;
    lr0 * (1.0 + (std::f64::consts::PI * t / total).cos()) / 2.0
}

/// SGD with Nesterov momentum and weight decay over named variables.
#[derive(Debug)]
pub struct NesterovSgd {
    pub momentum: f64,
    pub weight_decay: f64,
    /// Momentum buffer per variable name.
    pub buffers: BTreeMap<String, Tensor>,
}

impl Default for NesterovSgd {
    fn default() -> Self {
        Self { momentum: MOMENTUM, weight_decay: WEIGHT_DECAY, buffers: BTreeMap::new() }
    }
}

impl NesterovSgd {
    /// Clear the gradients of `params` (before a backward pass).
    pub fn zero_grad(params: &[(String, Tensor)]) -> Result<(), TchError> {
        for (_, p) in params {
            let mut g = p.f_grad()?;
            if g.defined() {
                let _ = g.f_detach_()?.f_zero_()?;
            }
        }
        Ok(())
    }

    /// One update of `params` at learning rate `lr`; returns how many variables had a gradient.
    pub fn step(&mut self, params: &[(String, Tensor)], lr: f64) -> Result<usize, TchError> {
        let _guard = tch::no_grad_guard();
        let mut updated = 0;
        for (name, p) in params {
            let grad = p.f_grad()?;
            if !grad.defined() {
                continue;
            }
            let d = grad.f_add(&p.f_mul_scalar(self.weight_decay)?)?;
            let buf = match self.buffers.get_mut(name) {
                Some(buf) => {
                    let _ = buf.f_mul_scalar_(self.momentum)?.f_add_(&d)?;
                    buf.shallow_clone()
                }
                None => {
                    let buf = d.f_detach_copy()?;
                    self.buffers.insert(name.clone(), buf.shallow_clone());
                    buf
                }
            };
            let d = d.f_add(&buf.f_mul_scalar(self.momentum)?)?;
            let _ = p.shallow_clone().f_sub_(&d.f_mul_scalar(lr)?)?;
            updated += 1;
        }
        Ok(updated)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn cosine_starts_at_lr0_and_ends_near_zero() {
        assert!((cosine_lr(0.01, 1, 100) - 0.01).abs() < 1e-15);
        assert!((cosine_lr(0.01, 51, 100) - 0.005).abs() < 1e-12);
        assert!(cosine_lr(0.01, 100, 100) < 1e-5);
    }

    #[test]
    fn matches_the_pytorch_update_by_hand() {
        // Loss = sum(p^2) / 2, so grad = p. Two steps of PyTorch SGD (momentum 0.9, nesterov,
        // wd 5e-4, lr 0.1) from p = 1: d1 = 1.0005, buf1 = d1, p1 = 1 - 0.1 (d1 + 0.9 buf1).
        let p = Tensor::from_slice(&[1.0f64]).set_requires_grad(true);
        let params = vec![("p".to_owned(), p.shallow_clone())];
        let mut opt = NesterovSgd::default();
        let mut want = 1.0f64;
        let mut buf = None::<f64>;
        for _ in 0..2 {
            NesterovSgd::zero_grad(&params).unwrap();
            (&p * &p).sum(Kind::Double).f_div_scalar(2.0).unwrap().backward();
            assert_eq!(opt.step(&params, 0.1).unwrap(), 1);
            let d = want + WEIGHT_DECAY * want;
            let b = buf.map_or(d, |b| MOMENTUM * b + d);
            buf = Some(b);
            want -= 0.1 * (d + MOMENTUM * b);
            assert!((p.double_value(&[0]) - want).abs() < 1e-12, "{} vs {want}", p.double_value(&[0]));
        }
        let unused = Tensor::from_slice(&[2.0f64]).set_requires_grad(true);
        assert_eq!(opt.step(&[("u".to_owned(), unused.shallow_clone())], 0.1).unwrap(), 0);
        assert_eq!(unused.double_value(&[0]), 2.0, "no gradient: no update, no decay");
    }
}
