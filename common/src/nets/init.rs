//! Seeded initialisation. candle's CPU random numbers come from a thread
//! RNG that cannot be seeded, so networks built through a plain `VarMap`
//! start differently every run. [`seeded`] gives a `VarBuilder` that draws
//! every new variable from this crate's [`Rng`] instead, following the
//! layer's own init hint (Kaiming, uniform, normal, constant) exactly as
//! candle would, into the same `VarMap`.
//!
//! Each variable's stream is derived from the seed and the variable's path,
//! so its initial values do not depend on the order layers are built in.

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::init::{Init, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use crate::Rng;

struct Seeded {
    vars: VarMap,
    seed: u64,
}

/// FNV-1a: a stable hash of a variable's path.
fn path_hash(path: &str) -> u64 {
    path.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01B3))
}

/// Standard normal by Box-Muller.
fn normal(rng: &mut Rng) -> f64 {
    let u1 = 1.0 - rng.unit_f64(); // (0, 1]
    let u2 = rng.unit_f64();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The values `init` asks for, drawn from `rng`.
fn draw(init: Init, shape: &Shape, rng: &mut Rng) -> Vec<f64> {
    let n = shape.elem_count();
    let uniform = |rng: &mut Rng, lo: f64, up: f64| (0..n).map(|_| lo + (up - lo) * rng.unit_f64()).collect();
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * normal(rng)).collect(),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => uniform(rng, -3f64.sqrt() * std, 3f64.sqrt() * std),
                NormalOrUniform::Normal => (0..n).map(|_| std * normal(rng)).collect(),
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(&self, shape: Shape, path: &str, init: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.vars.data().lock().expect("var map");
        if let Some(var) = data.get(path) {
            if var.shape() != &shape {
                candle_core::bail!("shape mismatch on {path}: {shape:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let mut rng = Rng::derive(self.seed, path_hash(path));
        let values = draw(init, &shape, &mut rng);
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(path.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, path: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("'{path}': a seeded var map creates variables, it has none to look up unchecked")
    }

    fn contains_tensor(&self, path: &str) -> bool {
        self.vars.data().lock().expect("var map").contains_key(path)
    }
}

/// A `VarBuilder` that creates its variables in `vars`, initialised from
/// `seed`.
pub fn seeded(vars: &VarMap, seed: u64, dtype: DType, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(Seeded { vars: vars.clone(), seed }), dtype, dev.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Module;

    fn values(vars: &VarMap) -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<_> = vars
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn build(seed: u64) -> VarMap {
        let vars = VarMap::new();
        let vb = seeded(&vars, seed, DType::F32, &Device::Cpu);
        candle_nn::linear(200, 100, vb.pp("fc")).unwrap();
        vars
    }

    #[test]
    fn the_seed_fixes_the_initial_values() {
        assert_eq!(values(&build(7)), values(&build(7)));
        assert_ne!(values(&build(7)), values(&build(8)));
    }

    #[test]
    fn it_follows_candles_init_hints() {
        // candle's linear: Kaiming-normal weights (std sqrt(2 / fan_in)),
        // a uniform bias within 1 / sqrt(fan_in).
        let vars = build(1);
        let all = values(&vars);
        let (bias, weight) = (&all[0].1, &all[1].1);
        let bound = 1.0 / 200f32.sqrt();
        let max = bias.iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(max <= bound && max > 0.9 * bound, "bias: max |b| {max}, bound {bound}");
        let mean = weight.iter().sum::<f32>() / weight.len() as f32;
        let std = (weight.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / weight.len() as f32).sqrt();
        let want = (2.0f32 / 200.0).sqrt();
        assert!(
            mean.abs() < 0.05 * want && (std - want).abs() < 0.03 * want,
            "weight: mean {mean}, std {std}, want {want}"
        );
        // Building again over the same map reuses the variables.
        let vb = seeded(&vars, 99, DType::F32, &Device::Cpu);
        let again = candle_nn::linear(200, 100, vb.pp("fc")).unwrap();
        let x = Tensor::ones((1, 200), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(again.forward(&x).unwrap().dims(), [1, 100]);
        assert_eq!(values(&vars), all, "existing variables are reused, not redrawn");
    }
}
