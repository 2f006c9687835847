//! Adam, written out so that a checkpoint can hold its state, and global
//! gradient-norm clipping (candle-nn has neither: its `AdamW` keeps the
//! moments private).
//!
//! The update is PyTorch's `Adam` without weight decay:
//! `m = β1 m + (1 - β1) g`, `v = β2 v + (1 - β2) g²`,
//! `θ -= lr · (m / (1 - β1^t)) / (sqrt(v / (1 - β2^t)) + ε)`,
//! with a step counter `t` per variable, as PyTorch keeps one per
//! parameter: a variable that skips a step (no gradient) or joins later
//! ([`Adam::extend`]) has its moments corrected for the steps it took.
//! Each variable's rate may be scaled ([`Adam::set_lr_scale`]).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

/// Adam's hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate; the paper trains with 5e-4.
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 5e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

impl AdamConfig {
    /// Checks every value is in range, naming the one that is not.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("adam lr must be positive and finite, got {}", self.lr));
        }
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return Err(format!("adam {name} must be in [0, 1), got {b}"));
            }
        }
        if self.eps.is_nan() || self.eps <= 0.0 {
            return Err(format!("adam eps must be positive, got {}", self.eps));
        }
        Ok(())
    }
}

#[derive(Debug)]
struct Param {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    /// Steps this variable has taken.
    step: u64,
    /// Multiplies `lr` for this variable.
    lr_scale: f64,
}

/// Adam over named variables.
#[derive(Debug)]
pub struct Adam {
    cfg: AdamConfig,
    step: u64,
    params: Vec<Param>,
}

/// Name of the step counter in [`Adam::state_tensors`].
pub const STEP_NAME: &str = "adam.step";

fn fresh_param(name: String, var: Var) -> Result<Param> {
    let m = var.zeros_like()?;
    let v = var.zeros_like()?;
    Ok(Param { name, var, m, v, step: 0, lr_scale: 1.0 })
}

/// The single count of `key` in a checkpoint's Adam state, if present.
fn count(tensors: &HashMap<String, Tensor>, key: &str) -> Result<Option<u64>> {
    let Some(t) = tensors.get(key) else { return Ok(None) };
    match t.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?.as_slice() {
        [s] if *s >= 0 => Ok(Some(*s as u64)),
        other => candle_core::bail!("adam state: {key} must hold one non-negative count, got {other:?}"),
    }
}

impl Adam {
    /// Adam over `vars`, kept in name order.
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Adam> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let mut adam = Adam { cfg, step: 0, params: Vec::new() };
        adam.extend(vars)?;
        Ok(adam)
    }

    /// Adds `vars` with fresh moments (and step counts), keeping those of
    /// the variables already here.
    pub fn extend(&mut self, vars: Vec<(String, Var)>) -> Result<()> {
        let old = self.params.iter().map(|p| p.name.as_str());
        let mut names: Vec<&str> = old.chain(vars.iter().map(|v| v.0.as_str())).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            candle_core::bail!("adam: variable {} given twice", w[0]);
        }
        for (name, var) in vars {
            self.params.push(fresh_param(name, var)?);
        }
        self.params.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(())
    }

    /// Scales the learning rate of every variable whose name `scale` maps
    /// to `Some(factor)`; the others keep theirs.
    pub fn set_lr_scale(&mut self, scale: impl Fn(&str) -> Option<f64>) {
        for p in &mut self.params {
            if let Some(f) = scale(&p.name) {
                p.lr_scale = f;
            }
        }
    }

    /// Adam over every variable of `varmap`, by its name there.
    pub fn from_varmap(varmap: &VarMap, cfg: AdamConfig) -> Result<Adam> {
        let vars = varmap.data().lock().map_err(|_| candle_core::Error::Msg("adam: var map lock poisoned".into()))?;
        Adam::new(vars.iter().map(|(k, v)| (k.clone(), v.clone())).collect(), cfg)
    }

    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Steps taken (by the optimiser, whatever its variables took).
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The variables, in name order.
    pub fn vars(&self) -> Vec<Var> {
        self.params.iter().map(|p| p.var.clone()).collect()
    }

    /// One update from `grads`; variables without a gradient are left
    /// alone (their moments too).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let AdamConfig { lr, beta1, beta2, eps } = self.cfg;
        for p in &mut self.params {
            let Some(g) = grads.get(p.var.as_tensor()) else { continue };
            p.step += 1;
            let t = p.step.min(i32::MAX as u64) as i32;
            let bc1 = 1.0 - beta1.powi(t);
            let bc2 = 1.0 - beta2.powi(t);
            p.m = ((&p.m * beta1)? + (g * (1.0 - beta1))?)?;
            p.v = ((&p.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let denom = ((&p.v / bc2)?.sqrt()? + eps)?;
            let update = ((&p.m * (lr * p.lr_scale / bc1))? / denom)?;
            p.var.set(&(p.var.as_tensor() - update)?)?;
        }
        Ok(())
    }

    /// The step counter (`adam.step`, i64 `[1]`), the moments (`adam.m.<var>`,
    /// `adam.v.<var>`) and each variable's own step count (`adam.t.<var>`),
    /// for a checkpoint.
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let device = self.params.first().map(|p| p.var.device().clone()).unwrap_or(candle_core::Device::Cpu);
        let mut out = vec![(STEP_NAME.to_string(), Tensor::new(&[self.step as i64], &device)?)];
        for p in &self.params {
            out.push((format!("adam.m.{}", p.name), p.m.clone()));
            out.push((format!("adam.v.{}", p.name), p.v.clone()));
            out.push((format!("adam.t.{}", p.name), Tensor::new(&[p.step as i64], &device)?));
        }
        Ok(out)
    }

    /// Restores what [`Adam::state_tensors`] saved. Every variable's
    /// moments must be present with its shape; a variable without its own
    /// step count (a checkpoint from before they were kept) takes the
    /// optimiser's. Nothing changes on error.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let Some(step) = count(tensors, STEP_NAME)? else {
            candle_core::bail!("adam state: {STEP_NAME} is missing")
        };
        let mut moments = Vec::with_capacity(self.params.len());
        for p in &self.params {
            let get = |kind: &str| {
                let key = format!("adam.{kind}.{}", p.name);
                match tensors.get(&key) {
                    None => candle_core::bail!("adam state: {key} is missing"),
                    Some(t) if t.dims() != p.var.dims() => {
                        candle_core::bail!("adam state: {key} is {:?}, the variable is {:?}", t.dims(), p.var.dims())
                    }
                    Some(t) => t.to_dtype(p.var.dtype())?.to_device(p.var.device()),
                }
            };
            let own = count(tensors, &format!("adam.t.{}", p.name))?.unwrap_or(step);
            moments.push((get("m")?, get("v")?, own));
        }
        self.step = step;
        for (p, (m, v, own)) in self.params.iter_mut().zip(moments) {
            p.m = m;
            p.v = v;
            p.step = own;
        }
        Ok(())
    }
}

/// Scales the gradients of `vars` so their global L2 norm is at most
/// `max_norm` (PyTorch's `clip_grad_norm_`: factor `max_norm / (norm +
/// 1e-6)` when the norm exceeds `max_norm`). Returns the norm before
/// clipping. Variables without a gradient are skipped.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f32> {
    let mut total = 0f64;
    for var in vars {
        if let Some(g) = grads.get(var.as_tensor()) {
            total += g.sqr()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        }
    }
    let norm = total.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.remove(var.as_tensor()) {
                grads.insert(var.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn values(var: &Var) -> Vec<f32> {
        var.as_tensor().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn two_steps_match_hand_computed_updates() {
        let dev = Device::Cpu;
        let x = Var::from_slice(&[1f32, -2.], 2, &dev).unwrap();
        let cfg = AdamConfig { lr: 0.1, ..AdamConfig::default() };
        let mut adam = Adam::new(vec![("x".into(), x.clone())], cfg).unwrap();
        // Step 1, loss = 0.5 x0 - x1, g = [0.5, -1]: m = 0.1 g, v = 0.001 g²,
        // m^ = g, v^ = g², so x -= 0.1 g / (|g| + 1e-8)
        //   = [1 - 0.099999998, -2 + 0.099999999] = [0.900000002, -1.900000001].
        let c = Tensor::new(&[0.5f32, -1.], &dev).unwrap();
        let grads = (x.as_tensor() * &c).unwrap().sum_all().unwrap().backward().unwrap();
        adam.step(&grads).unwrap();
        let got = values(&x);
        assert!((got[0] - 0.9).abs() < 1e-6 && (got[1] + 1.9).abs() < 1e-6, "{got:?}");
        // Step 2, loss = x0² + x1², g = 2x = [1.8, -3.8]:
        // m = 0.9 [0.05, -0.1] + 0.1 g = [0.225, -0.47], m^ = m / 0.19 = [1.1842105, -2.4736842]
        // v = 0.999 [0.00025, 0.001] + 0.001 g² = [0.00348975, 0.015439],
        // sqrt(v / 0.001999) = [1.3212675, 2.7790937]
        // x -= 0.1 m^ / sqrt(v^) = [0.0896269, -0.0890105] -> [0.8103731, -1.8109895]
        let grads = x.as_tensor().sqr().unwrap().sum_all().unwrap().backward().unwrap();
        adam.step(&grads).unwrap();
        let got = values(&x);
        assert!((got[0] - 0.810_373_1).abs() < 1e-6 && (got[1] + 1.810_989_5).abs() < 1e-6, "{got:?}");
        assert_eq!(adam.step_count(), 2);
    }

    #[test]
    fn state_round_trips_and_resumes_exactly() {
        let dev = Device::Cpu;
        let run = |adam: &mut Adam, x: &Var, steps: usize| {
            for _ in 0..steps {
                let grads = x.as_tensor().sqr().unwrap().sum_all().unwrap().backward().unwrap();
                adam.step(&grads).unwrap();
            }
        };
        let x = Var::from_slice(&[1f32, -2., 0.5], 3, &dev).unwrap();
        let mut adam = Adam::new(vec![("x".into(), x.clone())], AdamConfig::default()).unwrap();
        run(&mut adam, &x, 3);
        let saved: HashMap<String, Tensor> = adam.state_tensors().unwrap().into_iter().collect();
        let mut names: Vec<&String> = saved.keys().collect();
        names.sort();
        assert_eq!(names, ["adam.m.x", "adam.step", "adam.t.x", "adam.v.x"]);
        let x_saved = values(&x);
        run(&mut adam, &x, 2);
        let reference = values(&x);

        let y = Var::from_slice(&x_saved, 3, &dev).unwrap();
        let mut resumed = Adam::new(vec![("x".into(), y.clone())], AdamConfig::default()).unwrap();
        resumed.load_state(&saved).unwrap();
        assert_eq!(resumed.step_count(), 3);
        run(&mut resumed, &y, 2);
        assert_eq!(values(&y), reference);

        let mut missing = saved.clone();
        missing.remove("adam.v.x");
        let err = resumed.load_state(&missing).unwrap_err().to_string();
        assert!(err.contains("adam.v.x is missing"), "{err}");
        assert_eq!(resumed.step_count(), 5, "a failed load changes nothing");

        // A checkpoint from before per-variable counts: each takes the
        // optimiser's count, which is what it was then.
        let mut old = saved.clone();
        old.remove("adam.t.x");
        let z = Var::from_slice(&x_saved, 3, &dev).unwrap();
        let mut from_old = Adam::new(vec![("x".into(), z.clone())], AdamConfig::default()).unwrap();
        from_old.load_state(&old).unwrap();
        run(&mut from_old, &z, 2);
        assert_eq!(values(&z), reference);
    }

    #[test]
    fn a_variable_that_joins_later_or_skips_steps_counts_its_own() {
        let dev = Device::Cpu;
        let grads_of = |vars: &[&Var]| {
            let squares = vars.iter().map(|v| v.as_tensor().sqr().unwrap().sum_all().unwrap());
            squares.reduce(|a, b| (a + b).unwrap()).unwrap().backward().unwrap()
        };
        let cfg = AdamConfig { lr: 0.1, ..AdamConfig::default() };
        let x = Var::from_slice(&[1f32, -2.], 2, &dev).unwrap();
        let mut adam = Adam::new(vec![("x".into(), x.clone())], cfg.clone()).unwrap();
        // The same x under its own Adam, the reference for x's moments.
        let x_alone = Var::from_slice(&[1f32, -2.], 2, &dev).unwrap();
        let mut alone = Adam::new(vec![("x".into(), x_alone.clone())], cfg.clone()).unwrap();
        for _ in 0..3 {
            adam.step(&grads_of(&[&x])).unwrap();
            alone.step(&grads_of(&[&x_alone])).unwrap();
        }
        // y joins at step 4 at half the rate; its first step is Adam's
        // first (bias-corrected, so |dy| = lr * 0.5), not a fourth.
        let y = Var::from_slice(&[3f32], 1, &dev).unwrap();
        adam.extend(vec![("y".into(), y.clone())]).unwrap();
        adam.set_lr_scale(|name| (name == "y").then_some(0.5));
        assert!(adam.extend(vec![("x".into(), x.clone())]).is_err(), "x is already there");
        adam.step(&grads_of(&[&x, &y])).unwrap();
        alone.step(&grads_of(&[&x_alone])).unwrap();
        assert_eq!(values(&x), values(&x_alone), "x keeps its moments and its count");
        assert!((values(&y)[0] - 2.95).abs() < 1e-6, "{:?}", values(&y));
        // A step without y's gradient leaves y, its moments and its count.
        adam.step(&grads_of(&[&x])).unwrap();
        assert!((values(&y)[0] - 2.95).abs() < 1e-6);
        let state: HashMap<String, Tensor> = adam.state_tensors().unwrap().into_iter().collect();
        let t = |k: &str| state[k].to_vec1::<i64>().unwrap();
        assert_eq!((t("adam.step"), t("adam.t.x"), t("adam.t.y")), (vec![5], vec![5], vec![1]));
    }

    #[test]
    fn clipping_scales_the_global_norm_to_max_norm() {
        let dev = Device::Cpu;
        let a = Var::from_slice(&[1f32, 2.], 2, &dev).unwrap();
        let b = Var::from_slice(&[2f32], 1, &dev).unwrap();
        // loss = 3 a0 + 4 a1 + 12 b: gradients [3, 4] and [12], norm 13.
        let loss = ((a.as_tensor() * Tensor::new(&[3f32, 4.], &dev).unwrap()).unwrap().sum_all().unwrap()
            + (b.as_tensor() * 12.0).unwrap().sum_all().unwrap())
        .unwrap();
        let mut grads = loss.backward().unwrap();
        let vars = [a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
        assert!((norm - 13.0).abs() < 1e-5);
        let ga = grads.get(&a).unwrap().to_vec1::<f32>().unwrap();
        let gb = grads.get(&b).unwrap().to_vec1::<f32>().unwrap();
        let after = (ga[0].powi(2) + ga[1].powi(2) + gb[0].powi(2)).sqrt();
        assert!((after - 1.0).abs() < 1e-5, "{after}");
        assert!((ga[0] - 3.0 / 13.0).abs() < 1e-5 && (gb[0] - 12.0 / 13.0).abs() < 1e-5);
        // Under the limit nothing changes.
        let norm = clip_grad_norm(&mut grads, &vars, 10.0).unwrap();
        assert!((norm - 1.0).abs() < 1e-5);
        assert_eq!(grads.get(&a).unwrap().to_vec1::<f32>().unwrap(), ga);
    }
}
