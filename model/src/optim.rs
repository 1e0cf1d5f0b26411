//! AdamW (PyTorch's update rule) over our named parameters, with its moments saved in the
//! checkpoint so that `--resume` continues exactly where training stopped.
//!
//! Why not `candle_nn::AdamW`: its state cannot be saved, and its ~10 tensor ops per parameter
//! each allocate and run on one thread; here each parameter is one fused pass.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use rayon::prelude::*;

use crate::params::{Params, to_vec};

pub struct AdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    step: u64,
    /// Name -> (parameter, first moment, second moment), in name order.
    state: Vec<(String, Var, Vec<f32>, Vec<f32>)>,
}

impl AdamW {
    pub fn new(params: &Params, lr: f64, weight_decay: f64) -> Self {
        let map = params.map.data().lock().expect("param map poisoned");
        let mut state: Vec<_> = map
            .iter()
            .map(|(name, var)| {
                let n = var.as_tensor().elem_count();
                (name.clone(), var.clone(), vec![0f32; n], vec![0f32; n])
            })
            .collect();
        state.sort_by(|a, b| a.0.cmp(&b.0));
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            step: 0,
            state,
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.apply(&grads)
    }

    pub fn apply(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let c1 = 1.0 - self.beta1.powi(self.step as i32) as f32;
        let c2 = 1.0 - self.beta2.powi(self.step as i32) as f32;
        let (lr, eps, decay) = (
            self.lr as f32,
            self.eps as f32,
            (1.0 - self.lr * self.weight_decay) as f32,
        );
        for (_, var, m, v) in &mut self.state {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = to_vec(g)?;
            let mut p = to_vec(var.as_tensor())?;
            const CHUNK: usize = 1 << 14;
            p.par_chunks_mut(CHUNK)
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .zip(g.par_chunks(CHUNK))
                .for_each(|(((p, m), v), g)| {
                    for i in 0..p.len() {
                        m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                        v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                        let (mh, vh) = (m[i] / c1, v[i] / c2);
                        p[i] = p[i] * decay - lr * mh / (vh.sqrt() + eps);
                    }
                });
            var.set(&Tensor::from_vec(p, var.as_tensor().dims(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// Writes the moments (`m.<name>`, `v.<name>`) and the step count (`step`).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut t = BTreeMap::new();
        for (name, var, m, v) in &self.state {
            let dims = var.as_tensor().dims();
            t.insert(
                format!("m.{name}"),
                Tensor::from_vec(m.clone(), dims, &Device::Cpu)?,
            );
            t.insert(
                format!("v.{name}"),
                Tensor::from_vec(v.clone(), dims, &Device::Cpu)?,
            );
        }
        t.insert(
            "step".to_string(),
            Tensor::from_vec(vec![self.step as f32], 1, &Device::Cpu)?,
        );
        candle_core::safetensors::save(&t.into_iter().collect(), path)
            .with_context(|| format!("writing optimiser state {}", path.display()))
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading optimiser state {}", path.display()))?;
        let get = |k: &str, n: usize| -> Result<Vec<f32>> {
            let v = t.get(k).map(to_vec).transpose()?;
            match v {
                Some(v) if v.len() == n => Ok(v),
                Some(v) => bail!(
                    "optimiser state {}: `{k}` has {} numbers, expected {n}",
                    path.display(),
                    v.len()
                ),
                None => bail!("optimiser state {}: no `{k}`", path.display()),
            }
        };
        let step = get("step", 1)?[0];
        for (name, var, m, v) in &mut self.state {
            let n = var.as_tensor().elem_count();
            *m = get(&format!("m.{name}"), n)?;
            *v = get(&format!("v.{name}"), n)?;
        }
        self.step = step as u64;
        Ok(())
    }
}
