//! AdamW whose state can be saved and restored, so training resumes where it stopped.
//!
//! The update is candle-nn 0.11's `AdamW` step for step (same formula, same operation
//! order, so the same numbers: tested); candle keeps its moments private, which is the only
//! reason this exists. Moments are keyed by the `VarMap` names, so a saved state loads
//! into a freshly built model.

use crate::cpu::team::par_rows;
use crate::nn::ops::values;
use candle_core::{
    backprop::GradStore, bail, CpuStorage, DType, InplaceOp2, InplaceOp3, Layout, Result, Tensor,
    Var,
};
use candle_nn::{Optimizer, ParamsAdamW};
use std::collections::HashMap;

struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

pub struct AdamW {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
}

impl AdamW {
    /// One slot per named float variable (sorted by name, so the order is reproducible).
    pub fn new(vars: &HashMap<String, Var>, params: ParamsAdamW) -> Result<AdamW> {
        let mut names: Vec<&String> = vars.keys().collect();
        names.sort();
        let slots = names
            .into_iter()
            .filter(|n| vars[*n].dtype().is_float())
            .map(|n| {
                let var = vars[n].clone();
                Ok(Slot {
                    name: n.clone(),
                    m: Var::zeros(var.shape(), var.dtype(), var.device())?,
                    v: Var::zeros(var.shape(), var.dtype(), var.device())?,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(AdamW {
            slots,
            step_t: 0,
            params,
        })
    }

    /// Optimizer steps taken so far.
    pub fn steps(&self) -> usize {
        self.step_t
    }

    /// The moments as `m.{name}` / `v.{name}` tensors (for safetensors) and the step count.
    pub fn state(&self) -> (HashMap<String, Tensor>, usize) {
        let mut t = HashMap::new();
        for s in &self.slots {
            t.insert(format!("m.{}", s.name), s.m.as_tensor().clone());
            t.insert(format!("v.{}", s.name), s.v.as_tensor().clone());
        }
        (t, self.step_t)
    }

    /// Restores [`AdamW::state`]; every variable must have its two moments, of its shape.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, steps: usize) -> Result<()> {
        for s in &self.slots {
            for (key, var) in [
                (format!("m.{}", s.name), &s.m),
                (format!("v.{}", s.name), &s.v),
            ] {
                let Some(t) = tensors.get(&key) else {
                    bail!("optimizer state has no {key}");
                };
                if t.dims() != var.dims() {
                    bail!(
                        "optimizer state {key} is {:?}, the parameter {:?}",
                        t.dims(),
                        var.dims()
                    );
                }
                var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
            }
        }
        self.step_t = steps;
        Ok(())
    }
}

impl Optimizer for AdamW {
    type Config = ParamsAdamW;

    /// Unnamed variables (`var{i}`): for the `Optimizer` trait; training uses [`AdamW::new`].
    fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<Self> {
        let named = vars
            .into_iter()
            .enumerate()
            .map(|(i, v)| (format!("var{i:06}"), v))
            .collect();
        AdamW::new(&named, params)
    }

    fn learning_rate(&self) -> f64 {
        self.params.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let p = &self.params;
        let (lr, beta1, beta2) = (p.lr, p.beta1, p.beta2);
        let lr_lambda = lr * p.weight_decay;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for s in &self.slots {
            let Some(g) = grads.get(&s.var) else {
                continue;
            };
            if s.var.device().is_cpu() && s.var.dtype() == DType::F32 {
                // In place, in three passes, no temporaries (candle's composed step below
                // makes ten tensors the size of the parameter).
                let g = g.contiguous()?;
                s.m.inplace_op2(
                    &g,
                    &Moment {
                        beta: beta1,
                        square: false,
                    },
                )?;
                s.v.inplace_op2(
                    &g,
                    &Moment {
                        beta: beta2,
                        square: true,
                    },
                )?;
                let update = Update {
                    decay: (1f64 - lr_lambda) as f32,
                    scale_m: scale_m as f32,
                    scale_v: scale_v as f32,
                    eps: p.eps as f32,
                    lr: lr as f32,
                };
                s.var
                    .inplace_op3(s.m.as_tensor(), s.v.as_tensor(), &update)?;
                continue;
            }
            let next_m = ((s.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (s.var.as_tensor() * (1f64 - lr_lambda))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + p.eps)?)?;
            let next_theta = (next_theta - (adjusted * lr)?)?;
            s.m.set(&next_m)?;
            s.v.set(&next_v)?;
            s.var.set(&next_theta)?;
        }
        Ok(())
    }
}

/// [`values`] of the operand an in-place op writes.
fn f32s_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => bail!("AdamW: contiguous f32 values only"),
    }
}

/// `m ← m·β + g·(1 − β)`, or with `square` `v ← v·β + g²·(1 − β)`, in place: candle's ops
/// and their order (`affine` is `x·mul + add` in f32), so the same numbers.
struct Moment {
    beta: f64,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "adamw-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (m, g) = (f32s_mut(s1, l1)?, values(s2, l2)?);
        if m.len() != g.len() {
            bail!("AdamW: a gradient of {} values for {}", g.len(), m.len());
        }
        let (b, ob, square) = (self.beta as f32, (1.0 - self.beta) as f32, self.square);
        par_rows(m, 1, |r, m| {
            for (m, g) in m.iter_mut().zip(&g[r]) {
                let g = if square { g * g } else { *g };
                *m = (*m * b + 0.0) + (g * ob + 0.0);
            }
        });
        Ok(())
    }
}

/// `θ ← θ·(1 − lr·λ) − lr · (m·ŝ_m) / (√(v·ŝ_v) + ε)`, in place, in candle's order.
struct Update {
    decay: f32,
    scale_m: f32,
    scale_v: f32,
    eps: f32,
    lr: f32,
}

impl InplaceOp3 for Update {
    fn name(&self) -> &'static str {
        "adamw-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let (theta, m, v) = (f32s_mut(s1, l1)?, values(s2, l2)?, values(s3, l3)?);
        if m.len() != theta.len() || v.len() != theta.len() {
            bail!(
                "AdamW: moments of {} and {} values for {}",
                m.len(),
                v.len(),
                theta.len()
            );
        }
        let u = self;
        par_rows(theta, 1, |r, theta| {
            for ((t, m), v) in theta.iter_mut().zip(&m[r.clone()]).zip(&v[r]) {
                let m_hat = *m * u.scale_m + 0.0;
                let v_hat = *v * u.scale_v + 0.0;
                let adjusted = m_hat / (v_hat.sqrt() * 1.0 + u.eps);
                *t = (*t * u.decay + 0.0) - (adjusted * u.lr + 0.0);
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn problem() -> (HashMap<String, Var>, Tensor, Tensor) {
        let dev = Device::Cpu;
        let w =
            Var::from_tensor(&Tensor::new(&[[0.3f32, -0.2], [0.1, 0.4]], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[0.05f32, -0.1], &dev).unwrap()).unwrap();
        let x = Tensor::new(&[[1.0f32, 2.0], [-1.0, 0.5], [0.3, -0.7]], &dev).unwrap();
        let y = Tensor::new(&[[0.5f32, -1.0], [2.0, 0.1], [-0.4, 0.9]], &dev).unwrap();
        let vars = HashMap::from([("w".to_owned(), w), ("b".to_owned(), b)]);
        (vars, x, y)
    }

    fn loss(vars: &HashMap<String, Var>, x: &Tensor, y: &Tensor) -> Tensor {
        let pred = x
            .matmul(&vars["w"].as_tensor().t().unwrap())
            .unwrap()
            .broadcast_add(vars["b"].as_tensor())
            .unwrap();
        (pred - y).unwrap().sqr().unwrap().mean_all().unwrap()
    }

    fn params() -> ParamsAdamW {
        ParamsAdamW {
            lr: 0.05,
            weight_decay: 0.01,
            ..Default::default()
        }
    }

    fn values(vars: &HashMap<String, Var>) -> Vec<Vec<f32>> {
        ["b", "w"]
            .iter()
            .map(|k| vars[*k].flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn same_numbers_as_candle_adamw() {
        let (ours, x, y) = problem();
        let (theirs, _, _) = problem();
        let mut a = AdamW::new(&ours, params()).unwrap();
        let mut c = candle_nn::AdamW::new(vec![theirs["b"].clone(), theirs["w"].clone()], params())
            .unwrap();
        for _ in 0..20 {
            a.backward_step(&loss(&ours, &x, &y)).unwrap();
            c.backward_step(&loss(&theirs, &x, &y)).unwrap();
        }
        assert_eq!(values(&ours), values(&theirs));
    }

    #[test]
    fn same_numbers_as_candle_adamw_on_a_layer_split_over_threads() {
        // 9600 weights: enough for the in-place passes to split over MKL's threads.
        let dev = Device::Cpu;
        let init = Tensor::randn(0f32, 0.1, (96, 100), &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (32, 100), &dev).unwrap();
        let y = Tensor::randn(0f32, 1.0, (32, 96), &dev).unwrap();
        let [ours, theirs] = [0, 1].map(|_| Var::from_tensor(&init.copy().unwrap()).unwrap());
        let loss = |w: &Var| {
            let pred = x.matmul(&w.as_tensor().t().unwrap()).unwrap();
            (pred - &y).unwrap().sqr().unwrap().mean_all().unwrap()
        };
        let vars = HashMap::from([("w".to_owned(), ours.clone())]);
        let mut a = AdamW::new(&vars, params()).unwrap();
        let mut c = candle_nn::AdamW::new(vec![theirs.clone()], params()).unwrap();
        for _ in 0..5 {
            a.backward_step(&loss(&ours)).unwrap();
            c.backward_step(&loss(&theirs)).unwrap();
        }
        let v = |w: &Var| w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_ne!(
            v(&ours),
            init.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert_eq!(v(&ours), v(&theirs));
    }

    #[test]
    fn saved_state_resumes_bit_identically() {
        let (straight, x, y) = problem();
        let mut a = AdamW::new(&straight, params()).unwrap();
        for _ in 0..10 {
            a.backward_step(&loss(&straight, &x, &y)).unwrap();
        }
        // The same 10 steps, stopped after 4: weights and state into a fresh optimizer.
        let (first, _, _) = problem();
        let mut b = AdamW::new(&first, params()).unwrap();
        for _ in 0..4 {
            b.backward_step(&loss(&first, &x, &y)).unwrap();
        }
        let (state, steps) = b.state();
        let (resumed, _, _) = problem();
        for (k, v) in &resumed {
            v.set(first[k].as_tensor()).unwrap();
        }
        let mut r = AdamW::new(&resumed, params()).unwrap();
        r.load_state(&state, steps).unwrap();
        for _ in 4..10 {
            r.backward_step(&loss(&resumed, &x, &y)).unwrap();
        }
        assert_eq!(values(&resumed), values(&straight));
        assert_eq!(r.steps(), 10);
        // A state for another model is refused.
        let mut bad = state.clone();
        bad.insert(
            "m.w".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        );
        assert!(r.load_state(&bad, 4).is_err());
    }
}
