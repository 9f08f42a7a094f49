//! Adam with its state in plain tensors, so checkpoints hold it and resume exactly.
//!
//! tch's built-in optimiser keeps its moments inside libtorch where they cannot be
//! saved; this one keeps `m`, `v` and the step count itself. The update is PyTorch's
//! `Adam` (no weight decay, no amsgrad): `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `p ← p − lr · (m / (1−β₁ᵗ)) / (√(v / (1−β₂ᵗ)) + ε)`.

use tch::{Kind, Tensor};

/// Adam over a fixed list of parameters.
#[derive(Debug)]
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    /// Adam with PyTorch's defaults (β = (0.9, 0.999), ε = 1e-8) and learning rate `lr`.
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        let zeros = |p: &Tensor| Tensor::zeros_like(p).set_requires_grad(false);
        Self {
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
            params,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
        }
    }

    /// Turns gradient tracking of every parameter off (`true`) or back on.
    pub fn set_frozen(&mut self, frozen: bool) {
        for p in &mut self.params {
            let _ = p.set_requires_grad(!frozen);
        }
    }

    /// Clears the gradients of every parameter.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// `zero_grad`, `loss.backward()`, `step`.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// One update from the current gradients (parameters without one are skipped).
    pub fn step(&mut self) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.addcmul_(&(&g * (1.0 - self.beta2)), &g);
                let denom = (&*v / bc2).sqrt() + self.eps;
                let update = (&*m / &denom) * (self.lr / bc1);
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// The state as named tensors (`m.<i>`, `v.<i>`, `step`), for checkpoints.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.m.len() + 1);
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}.m.{i}"), m.shallow_clone()));
            out.push((format!("{prefix}.v.{i}"), v.shallow_clone()));
        }
        out.push((format!("{prefix}.step"), Tensor::from(self.step)));
        out
    }

    /// Restores [`Adam::state`]; `None` when a tensor is missing or of the wrong shape.
    pub fn load_state(
        &mut self,
        prefix: &str,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> Option<()> {
        for (i, (m, v)) in self.m.iter_mut().zip(&mut self.v).enumerate() {
            let sm = tensors.get(&format!("{prefix}.m.{i}"))?;
            let sv = tensors.get(&format!("{prefix}.v.{i}"))?;
            if sm.size() != m.size() || sv.size() != v.size() {
                return None;
            }
            tch::no_grad(|| {
                m.copy_(sm);
                v.copy_(sv);
            });
        }
        self.step = tensors
            .get(&format!("{prefix}.step"))?
            .to_kind(Kind::Int64)
            .int64_value(&[]);
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_adam_steps() {
        // One scalar parameter, loss = p² (gradient 2p); two steps by hand.
        let p = Tensor::from_slice(&[1.0f64]).set_requires_grad(true);
        let mut adam = Adam::new(vec![p.shallow_clone()], 0.1);
        let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8f64, 0.1f64);
        let (mut x, mut m, mut v) = (1.0f64, 0.0f64, 0.0f64);
        for t in 1..=2 {
            let loss = (&p * &p).sum(Kind::Double);
            adam.backward_step(&loss);
            let g = 2.0 * x;
            m = b1 * m + (1.0 - b1) * g;
            v = b2 * v + (1.0 - b2) * g * g;
            let mhat = m / (1.0 - b1.powi(t));
            let vhat = v / (1.0 - b2.powi(t));
            x -= lr * mhat / (vhat.sqrt() + eps);
            assert!((p.double_value(&[0]) - x).abs() < 1e-12, "step {t}");
        }
        let state: std::collections::HashMap<String, Tensor> =
            adam.state("a").into_iter().collect();
        let mut other = Adam::new(vec![p.shallow_clone()], 0.1);
        other.load_state("a", &state).expect("loads");
        assert_eq!(other.step, 2);
        assert!((other.m[0].double_value(&[0]) - m).abs() < 1e-12);
    }
}
