//! Named, seeded parameters on top of candle's `VarMap`, and strict safetensors loading.
//!
//! Why not `VarBuilder` initialisation: candle draws initial weights from the thread RNG (and
//! `Device::Cpu.set_seed` fails), so we draw every value from our own seeded RNG instead.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The trainable parameters of one model, by name (PyTorch-style names).
pub struct Params {
    pub map: VarMap,
}

impl Params {
    pub fn new() -> Self {
        Self { map: VarMap::new() }
    }

    /// Adds a parameter drawn uniformly from `[-bound, bound]`, as PyTorch's default
    /// initialisation does with `bound = 1 / sqrt(fan_in)`.
    pub fn uniform(
        &self,
        rng: &mut ChaCha8Rng,
        name: &str,
        shape: &[usize],
        bound: f32,
    ) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..=bound)).collect();
        let var = Var::from_tensor(&Tensor::from_vec(data, shape, &Device::Cpu)?)?;
        let t = var.as_tensor().clone();
        self.map
            .data()
            .lock()
            .expect("param map poisoned")
            .insert(name.to_string(), var);
        Ok(t)
    }

    pub fn vars(&self) -> Vec<Var> {
        let data = self.map.data().lock().expect("param map poisoned");
        let mut named: Vec<_> = data.iter().collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        named.into_iter().map(|(_, v)| v.clone()).collect()
    }

    /// Name -> shape of every parameter.
    pub fn shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let data = self.map.data().lock().expect("param map poisoned");
        data.iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().dims().to_vec()))
            .collect()
    }

    /// Name -> values of every parameter.
    pub fn tensors(&self) -> BTreeMap<String, Tensor> {
        let data = self.map.data().lock().expect("param map poisoned");
        data.iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let tensors = self.tensors();
        candle_core::safetensors::save(&tensors.into_iter().collect(), path)
            .with_context(|| format!("writing weights to {}", path.display()))
    }

    /// Replaces every parameter by the one of the same name in a safetensors file. The file must
    /// hold exactly these names with these shapes in f32; every difference is listed in the error.
    pub fn load(&self, path: &Path) -> Result<()> {
        let loaded = candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading weights {}", path.display()))?;
        let expected = self.shapes();
        let mut problems = Vec::new();
        for (name, shape) in &expected {
            match loaded.get(name) {
                None => problems.push(format!(
                    "missing tensor `{name}` (expected shape {shape:?})"
                )),
                Some(t) if t.dims() != shape.as_slice() => problems.push(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.dims()
                )),
                Some(t) if t.dtype() != DType::F32 => {
                    problems.push(format!("tensor `{name}` is {:?}, expected f32", t.dtype()))
                }
                Some(_) => {}
            }
        }
        for name in loaded.keys() {
            if !expected.contains_key(name) {
                problems.push(format!("unexpected tensor `{name}`"));
            }
        }
        if !problems.is_empty() {
            bail!(
                "weights {} do not fit the model: {}",
                path.display(),
                problems.join("; ")
            );
        }
        let data = self.map.data().lock().expect("param map poisoned");
        for (name, var) in data.iter() {
            var.set(&loaded[name])?;
        }
        Ok(())
    }
}

impl Default for Params {
    fn default() -> Self {
        Self::new()
    }
}

/// A tensor's values as a flat row-major `Vec<f32>`.
pub fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}
