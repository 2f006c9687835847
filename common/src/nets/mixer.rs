//! The QMIX mixer of curriculum 3: `Q_tot = w2 · elu(W1ᵀ Q + b1) + b2`,
//! monotonic in every agent's Q because `W1` and `w2` pass through `abs`.
//!
//! The weights come from hypernetworks that read the global state `[B, 3,
//! H, W]`. Each hypernetwork is a conv/pool trunk (like the agent
//! network's), a readout to a feature vector, and a linear head: `W1`
//! (`[k, embed]`) and `w2` (`[embed, 1]`) through `abs`, `b1` plain, and
//! `b2` from a two-layer head with a ReLU.
//!
//! Trunks: the paper gives every hypernetwork its own conv and pooling
//! layers. [`Trunks::Shared`] (the default) runs one trunk and feeds its
//! features to the four heads: a quarter of the convolution cost on the
//! global state, which is larger than an agent window (20 x 20 and up
//! against 11 x 11) and read once per sample. [`Trunks::PerHead`] is the
//! paper's layout.
//!
//! Readout: [`Readout::Mean`] (the default) averages the trunk's output
//! over the grid, so the head widths, and the checkpoint, do not depend
//! on the grid size; [`Readout::Flatten`] keeps the positions, with heads
//! sized from `(H, W)` at construction (`H' * W' * C'` inputs each).
//!
//! Sum skip ([`MixerConfig::sum_skip`], off by default): `Q_tot = sum_i Q_i
//! + mixer(Q, s)`, with the mixer's output heads (`w2`, `b2.out`) drawn at
//! [`SKIP_INIT_SCALE`] of their usual range, so a fresh mixer starts as a
//! plain sum of the agents' values (VDN) and learns the rest. Still
//! monotonic: every `dQ_tot / dQ_i` is 1 plus a non-negative term.
//!
//! Weights, under the caller's prefix (`vb.pp("mixer")`): `trunk.conv1..`
//! (shared) or `w1.trunk.conv1..`, `b1.trunk..`, `w2.trunk..`,
//! `b2.trunk..` (per head); heads `w1`, `b1`, `w2`, `b2.hidden`, `b2.out`.

use candle_core::{Module, Result, Tensor};
use candle_nn::init::Init;
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::NetsError;
use super::conv::ConvImpl;
use super::stack::{ConvStack, Layer, output_shape};

/// Whether the hypernetworks share their conv trunk.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trunks {
    /// One trunk feeds the four heads.
    #[default]
    Shared,
    /// Each hypernetwork has its own trunk, as in the paper.
    PerHead,
}

/// How a trunk's `[B, H', W', C']` output becomes the heads' input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Readout {
    /// Mean over the grid: `C'` features, independent of the grid size.
    #[default]
    Mean,
    /// All `H' * W' * C'` values, channels-last.
    Flatten,
}

/// Shape of the mixer.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MixerConfig {
    /// Width of the mixing layer (QMIX's `mixing_embed_dim`).
    pub embed: usize,
    /// Convolution and pooling layers of the hypernetwork trunk(s) over the
    /// global state; every convolution is followed by a ReLU. May be empty.
    pub layers: Vec<Layer>,
    /// One trunk for all hypernetworks, or one each.
    pub trunks: Trunks,
    /// How trunk features reach the heads.
    pub readout: Readout,
    /// Convolution kernel, as in the agent network.
    pub conv: ConvImpl,
    /// Adds the plain sum of the agents' Q-values to the mixer's output,
    /// and starts the mixer's own output near 0 (see the module doc). Off:
    /// QMIX as the paper has it.
    pub sum_skip: bool,
}

/// With [`MixerConfig::sum_skip`], the output heads' initial range as a
/// fraction of candle's default for a linear layer.
pub const SKIP_INIT_SCALE: f64 = 0.01;

/// A linear layer drawn uniformly within `scale / sqrt(inputs)` (candle's
/// bias range; its weights' Kaiming range is of the same order).
fn small_linear(inputs: usize, outputs: usize, scale: f64, vb: VarBuilder) -> Result<Linear> {
    let bound = scale / (inputs as f64).sqrt();
    let init = Init::Uniform { lo: -bound, up: bound };
    let weight = vb.get_with_hints((outputs, inputs), "weight", init)?;
    let bias = vb.get_with_hints(outputs, "bias", init)?;
    Ok(Linear::new(weight, Some(bias)))
}

impl Default for MixerConfig {
    fn default() -> Self {
        MixerConfig {
            embed: 32,
            layers: vec![Layer::conv3(16), Layer::Pool, Layer::conv3(32)],
            trunks: Trunks::Shared,
            readout: Readout::Mean,
            conv: ConvImpl::Im2col,
            sum_skip: false,
        }
    }
}

impl MixerConfig {
    /// Checks the width and that the layers fit a `height x width` state.
    pub fn validate(&self, channels: usize, height: usize, width: usize) -> std::result::Result<(), NetsError> {
        if self.embed == 0 {
            return Err(NetsError::Zero { field: "embed" });
        }
        output_shape(&self.layers, height, width, channels).map(|_| ())
    }
}

/// The four hypernetwork heads, in trunk order for [`Trunks::PerHead`].
const HEADS: [&str; 4] = ["w1", "b1", "w2", "b2"];

/// QMIX's mixing network. See the module doc.
#[derive(Clone, Debug)]
pub struct Mixer {
    /// One, or one per entry of [`HEADS`].
    trunks: Vec<ConvStack>,
    readout: Readout,
    w1: Linear,
    b1: Linear,
    w2: Linear,
    b2_hidden: Linear,
    b2_out: Linear,
    embed: usize,
    agents: usize,
    state_shape: (usize, usize, usize),
    sum_skip: bool,
}

impl Mixer {
    pub fn new(
        vb: VarBuilder,
        cfg: &MixerConfig,
        state_channels: usize,
        height: usize,
        width: usize,
        agents: usize,
    ) -> Result<Self> {
        cfg.validate(state_channels, height, width).map_err(candle_core::Error::wrap)?;
        if agents == 0 {
            return Err(candle_core::Error::wrap(NetsError::Zero { field: "agents" }));
        }
        let trunk = |vb: VarBuilder| ConvStack::new(vb, &cfg.layers, height, width, state_channels, cfg.conv);
        let trunks = match cfg.trunks {
            Trunks::Shared => vec![trunk(vb.pp("trunk"))?],
            Trunks::PerHead => HEADS.iter().map(|head| trunk(vb.pp(head).pp("trunk"))).collect::<Result<_>>()?,
        };
        let (h, w, c) = trunks[0].out_shape();
        let features = match cfg.readout {
            Readout::Mean => c,
            Readout::Flatten => h * w * c,
        };
        let e = cfg.embed;
        let head = |inputs, outputs, vb: VarBuilder| match cfg.sum_skip {
            true => small_linear(inputs, outputs, SKIP_INIT_SCALE, vb),
            false => candle_nn::linear(inputs, outputs, vb),
        };
        Ok(Mixer {
            trunks,
            readout: cfg.readout,
            w1: candle_nn::linear(features, agents * e, vb.pp("w1"))?,
            b1: candle_nn::linear(features, e, vb.pp("b1"))?,
            w2: head(features, e, vb.pp("w2"))?,
            b2_hidden: candle_nn::linear(features, e, vb.pp("b2").pp("hidden"))?,
            b2_out: head(e, 1, vb.pp("b2").pp("out"))?,
            embed: e,
            agents,
            state_shape: (state_channels, height, width),
            sum_skip: cfg.sum_skip,
        })
    }

    pub fn agents(&self) -> usize {
        self.agents
    }

    fn features(&self, trunk: &ConvStack, state: &Tensor) -> Result<Tensor> {
        let y = trunk.forward(state)?;
        match self.readout {
            Readout::Mean => y.mean((1, 2)),
            Readout::Flatten => y.flatten_from(1),
        }
    }

    /// Team value of agent Q-values `[B, k]` (the chosen actions') in
    /// global states `[B, C, H, W]` -> `[B]`.
    pub fn forward(&self, agent_qs: &Tensor, state: &Tensor) -> Result<Tensor> {
        let (b, k) = agent_qs.dims2()?;
        let (c, h, w) = self.state_shape;
        if k != self.agents {
            candle_core::bail!("mixer: Q-values of {k} agents, built for {}", self.agents);
        }
        if state.dims4()? != (b, c, h, w) {
            candle_core::bail!("mixer: state is {:?}, expected [{b}, {c}, {h}, {w}]", state.dims());
        }
        let state = state.permute((0, 2, 3, 1))?;
        let features: Vec<Tensor> = self.trunks.iter().map(|t| self.features(t, &state)).collect::<Result<_>>()?;
        // Shared: every head reads features[0].
        let input = |head: usize| &features[head.min(features.len() - 1)];
        let e = self.embed;
        let w1 = self.w1.forward(input(0))?.abs()?.reshape((b, k, e))?;
        let b1 = self.b1.forward(input(1))?.reshape((b, 1, e))?;
        let hidden = agent_qs.reshape((b, 1, k))?.matmul(&w1)?.add(&b1)?.elu(1.0)?;
        let w2 = self.w2.forward(input(2))?.abs()?.reshape((b, e, 1))?;
        let b2 = self.b2_out.forward(&self.b2_hidden.forward(input(3))?.relu()?)?;
        let mixed = hidden.matmul(&w2)?.reshape(b)?.add(&b2.reshape(b)?)?;
        if self.sum_skip { mixed + agent_qs.sum(1)? } else { Ok(mixed) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obs::STATE_CHANNELS;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;
    use std::collections::HashMap;

    #[test]
    fn team_value_is_monotonic_in_every_agent_q() {
        let dev = Device::Cpu;
        for trunks in [Trunks::Shared, Trunks::PerHead] {
            for readout in [Readout::Mean, Readout::Flatten] {
                let cfg = MixerConfig { trunks, readout, ..MixerConfig::default() };
                let vm = VarMap::new();
                let mixer =
                    Mixer::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg, STATE_CHANNELS, 6, 8, 5).unwrap();
                let qs = Var::randn(0f32, 3.0, (16, 5), &dev).unwrap();
                let state = Tensor::rand(0f32, 1.0, (16, STATE_CHANNELS, 6, 8), &dev).unwrap();
                let q_tot = mixer.forward(qs.as_tensor(), &state).unwrap();
                assert_eq!(q_tot.dims(), &[16]);
                // Rows are independent, so d sum(Q_tot) / d Q[b, i] = d Q_tot[b] / d Q[b, i].
                let grads = q_tot.sum_all().unwrap().backward().unwrap();
                let dq = grads.get(&qs).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(dq.iter().all(|&d| d >= 0.0), "{trunks:?} {readout:?}: {dq:?}");
                assert!(dq.iter().any(|&d| d > 0.0));
            }
        }
    }

    #[test]
    fn with_the_sum_skip_a_fresh_mixer_is_close_to_the_plain_sum_and_stays_monotonic() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cfg = MixerConfig { sum_skip: true, ..MixerConfig::default() };
        let vb = crate::nets::seeded(&vm, 7, DType::F32, &dev);
        let mixer = Mixer::new(vb, &cfg, STATE_CHANNELS, 8, 8, 4).unwrap();
        // Q-values of stage-2 size (tens), as the hand-over gives the mixer.
        let qs = Var::randn(0f32, 20.0, (16, 4), &dev).unwrap();
        let state = Tensor::rand(0f32, 1.0, (16, STATE_CHANNELS, 8, 8), &dev).unwrap();
        let q_tot = mixer.forward(qs.as_tensor(), &state).unwrap();
        let sum = qs.as_tensor().sum(1).unwrap();
        let gap = (&q_tot - &sum).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let scale = sum.abs().unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(gap < 0.05 * scale, "Q_tot differs from the sum by up to {gap} (sums around {scale})");
        let grads = q_tot.sum_all().unwrap().backward().unwrap();
        let dq = grads.get(&qs).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(dq.iter().all(|&d| d >= 1.0), "{dq:?}");
        // The plain mixer, from the same seed, is nowhere near the sum.
        let vm = VarMap::new();
        let vb = crate::nets::seeded(&vm, 7, DType::F32, &dev);
        let plain = Mixer::new(vb, &MixerConfig::default(), STATE_CHANNELS, 8, 8, 4).unwrap();
        let q_plain = plain.forward(qs.as_tensor(), &state).unwrap();
        let gap = (&q_plain - &sum).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(gap > 0.2 * scale, "{gap} vs {scale}");
    }

    #[test]
    fn matches_a_hand_computed_value() {
        let dev = Device::Cpu;
        let t = |v: &[f32], shape: &[usize]| Tensor::from_slice(v, shape, &dev).unwrap();
        // k = 2 agents, embed 2, no trunk, a 1 x 1 x 2 state s = [1, 2] read
        // flat, Q = [3, -1].
        let weights = HashMap::from([
            // W1 = |[1, 2, -1, -1]| as [2, 2] = [[1, 2], [1, 1]]
            ("w1.weight".to_string(), t(&[1., 0., 0., 1., -1., 0., 0., -1.], &[4, 2])),
            ("w1.bias".to_string(), t(&[0., 0., 0., 1.], &[4])),
            // b1 = [0.5 * 1, 0] + [0, -10] = [0.5, -10]
            ("b1.weight".to_string(), t(&[0.5, 0., 0., 0.], &[2, 2])),
            ("b1.bias".to_string(), t(&[0., -10.], &[2])),
            // w2 = |[1 + 2, -1]| = [3, 1]
            ("w2.weight".to_string(), t(&[1., 1., -1., 0.], &[2, 2])),
            ("w2.bias".to_string(), t(&[0., 0.], &[2])),
            // b2 = [2, 5] . relu([1, -2]) + 0.25 = 2.25
            ("b2.hidden.weight".to_string(), t(&[1., 0., 0., -1.], &[2, 2])),
            ("b2.hidden.bias".to_string(), t(&[0., 0.], &[2])),
            ("b2.out.weight".to_string(), t(&[2., 5.], &[1, 2])),
            ("b2.out.bias".to_string(), t(&[0.25], &[1])),
        ]);
        let cfg = MixerConfig { embed: 2, layers: vec![], readout: Readout::Flatten, ..MixerConfig::default() };
        let vb = VarBuilder::from_tensors(weights, DType::F32, &dev);
        let mixer = Mixer::new(vb, &cfg, 1, 1, 2, 2).unwrap();
        let q_tot = mixer.forward(&t(&[3., -1.], &[1, 2]), &t(&[1., 2.], &[1, 1, 1, 2])).unwrap();
        // Q W1 + b1 = [3 - 1, 6 - 1] + [0.5, -10] = [2.5, -5]
        // elu = [2.5, e^-5 - 1] = [2.5, -0.993262053]
        // Q_tot = 2.5 * 3 - 0.993262053 * 1 + 2.25 = 8.756737947
        let got = q_tot.to_vec1::<f32>().unwrap()[0];
        assert!((got - 8.756_738).abs() < 1e-5, "{got}");
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let dev = Device::Cpu;
        for trunks in [Trunks::Shared, Trunks::PerHead] {
            let vm = VarMap::new();
            let cfg = MixerConfig { trunks, ..MixerConfig::default() };
            let mixer =
                Mixer::new(VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("mixer"), &cfg, STATE_CHANNELS, 7, 7, 3)
                    .unwrap();
            let qs = Tensor::randn(0f32, 1.0, (8, 3), &dev).unwrap();
            let state = Tensor::rand(0f32, 1.0, (8, STATE_CHANNELS, 7, 7), &dev).unwrap();
            let loss = mixer.forward(&qs, &state).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let data = vm.data().lock().unwrap();
            let convs = 2 * 2 * if trunks == Trunks::Shared { 1 } else { 4 };
            assert_eq!(data.len(), 10 + convs, "{trunks:?}");
            for (name, var) in data.iter() {
                let g = grads.get(var).unwrap_or_else(|| panic!("{name}: no gradient"));
                let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm² {norm}");
            }
        }
    }

    #[test]
    fn refuses_mismatched_inputs() {
        let dev = Device::Cpu;
        let mixer = Mixer::new(VarBuilder::zeros(DType::F32, &dev), &MixerConfig::default(), 3, 6, 6, 4).unwrap();
        let state = Tensor::zeros((2, 3, 6, 6), DType::F32, &dev).unwrap();
        assert!(mixer.forward(&Tensor::zeros((2, 3), DType::F32, &dev).unwrap(), &state).is_err());
        let small = Tensor::zeros((2, 3, 5, 6), DType::F32, &dev).unwrap();
        assert!(mixer.forward(&Tensor::zeros((2, 4), DType::F32, &dev).unwrap(), &small).is_err());
        assert!(Mixer::new(VarBuilder::zeros(DType::F32, &dev), &MixerConfig::default(), 3, 1, 6, 4).is_err());
    }
}
