//! The agent network (PRIMAL's, as the paper uses it in every
//! curriculum): a convolution trunk over the agent's window, a linear
//! layer over the flattened features and the vector input, an LSTM, and a
//! linear Q head over the five actions. One network is shared by all
//! agents; the LSTM state is the only per-agent memory.
//!
//! Weights, under the caller's prefix (`vb.pp("agent")`): `conv1..convN`
//! (`weight [out, in, k, k]`, `bias`), `fc`, `lstm` (`weight_ih [4H, fc]`,
//! `weight_hh [4H, H]`, `bias_ih`, `bias_hh`, gates in PyTorch's order
//! input, forget, cell, output) and `q` (`weight [5, H]`, `bias`).
//!
//! With [`AgentNetConfig::dueling`] (not the paper's; Wang et al. 2016) `q`
//! is the advantage head and `v` (`weight [1, H]`, `bias`) a state-value
//! head: `Q = V + A - mean(A)`. A lone agent's failures grow with its
//! distance to the goal, where the moves' values differ by a fraction of a
//! point on top of values that span tens (docs/learning.md); the advantage
//! head learns those differences on their own scale.
//!
//! The flattened conv features are taken channels-last (`h, w, c` order),
//! the layout of the trunk; a PyTorch port must permute before flattening.

use candle_core::{D, Device, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::NetsError;
use super::conv::ConvImpl;
use super::lstm::lstm_sequence;
use super::stack::{ConvStack, Layer, Padding, output_shape};
use crate::grid::Action;
use crate::ObsLayout;

/// Q-values per agent: one per [`Action`].
pub const ACTIONS: usize = Action::COUNT;

/// Shape of the agent network. [`Default`] is the [`AgentNetConfig::cpu`]
/// preset.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentNetConfig {
    /// Convolution and pooling layers over the `4 x fov x fov` window, in
    /// order; every convolution is followed by a ReLU.
    pub layers: Vec<Layer>,
    /// Width of the linear layer (ReLU'd) that reads the flattened conv
    /// features concatenated with the vector input.
    pub fc: usize,
    /// Hidden width of the LSTM.
    pub lstm: usize,
    /// Convolution kernel: `"im2col"`, or `"candle"` for candle's own
    /// `conv2d` (about ten times slower; the benchmark baseline).
    pub conv: ConvImpl,
    /// Dueling heads: a state value plus mean-centred advantages (off: the
    /// paper's single Q head).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub dueling: bool,
    /// How a sequence batch runs the LSTM: `"fused"`, one op with its own
    /// backward pass ([`super::lstm`]), or `"candle"`, a step at a time
    /// with candle's ops (the benchmark baseline and an independent check).
    /// The same function either way.
    #[serde(skip_serializing_if = "Recurrence::is_fused")]
    pub recurrence: Recurrence,
}

/// The LSTM implementation of [`AgentNetConfig::recurrence`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recurrence {
    #[default]
    Fused,
    Candle,
}

impl Recurrence {
    fn is_fused(&self) -> bool {
        *self == Recurrence::Fused
    }
}

impl Default for AgentNetConfig {
    fn default() -> Self {
        AgentNetConfig::cpu()
    }
}

impl AgentNetConfig {
    /// PRIMAL's widths: 3 x conv3x3 128, pool, 3 x conv3x3 256, pool,
    /// conv2x2 500 valid (1 x 1 x 500 on an 11 x 11 window), FC 512,
    /// LSTM 512.
    pub fn paper() -> Self {
        let mut layers = vec![Layer::conv3(128); 3];
        layers.push(Layer::Pool);
        layers.extend([Layer::conv3(256); 3]);
        layers.push(Layer::Pool);
        layers.push(Layer::Conv { out: 500, kernel: 2, padding: Padding::Valid });
        AgentNetConfig { layers, fc: 512, lstm: 512, conv: ConvImpl::Im2col, dueling: false, recurrence: Recurrence::Fused }
    }

    /// Sized for training on two CPU cores: conv3x3 32, conv3x3 32, pool,
    /// conv3x3 64 (5 x 5 x 64 on an 11 x 11 window), FC 128, LSTM 128.
    pub fn cpu() -> Self {
        AgentNetConfig {
            layers: vec![Layer::conv3(32), Layer::conv3(32), Layer::Pool, Layer::conv3(64)],
            fc: 128,
            lstm: 128,
            conv: ConvImpl::Im2col,
            dueling: false,
            recurrence: Recurrence::Fused,
        }
    }

    /// Checks the widths and that the layers fit the window.
    pub fn validate(&self, layout: ObsLayout) -> std::result::Result<(), NetsError> {
        if self.fc == 0 {
            return Err(NetsError::Zero { field: "fc" });
        }
        if self.lstm == 0 {
            return Err(NetsError::Zero { field: "lstm" });
        }
        output_shape(&self.layers, layout.fov, layout.fov, layout.channels()).map(|_| ())
    }
}

/// LSTM memory of `n` agents.
#[derive(Clone, Debug)]
pub struct LstmState {
    /// Hidden state `[n, hidden]`.
    pub h: Tensor,
    /// Cell state `[n, hidden]`.
    pub c: Tensor,
}

impl LstmState {
    /// The state without its autograd history, for truncated
    /// backpropagation or for storing.
    pub fn detach(&self) -> LstmState {
        LstmState { h: self.h.detach(), c: self.c.detach() }
    }
}

/// A single-layer LSTM written with matmuls: the input projection of a
/// whole sequence batch is one product, each step adds `h @ W_hhᵀ`.
#[derive(Clone, Debug)]
struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    /// Two biases, as PyTorch has them, so its weights load unchanged.
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
}

impl Lstm {
    fn new(vb: VarBuilder, input: usize, hidden: usize) -> Result<Lstm> {
        // PyTorch's initialisation: every weight uniform in ±1/sqrt(hidden).
        let bound = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let w_ih = vb.get_with_hints((4 * hidden, input), "weight_ih", init)?;
        let w_hh = vb.get_with_hints((4 * hidden, hidden), "weight_hh", init)?;
        let b_ih = vb.get_with_hints(4 * hidden, "bias_ih", init)?;
        let b_hh = vb.get_with_hints(4 * hidden, "bias_hh", init)?;
        Ok(Lstm { w_ih, w_hh, b_ih, b_hh, hidden })
    }

    /// `x @ W_ihᵀ + b` for `[rows, input]` -> `[rows, 4H]`.
    fn project(&self, x: &Tensor) -> Result<Tensor> {
        // Summed here, not once at construction: the optimizer updates the
        // variables in place.
        x.matmul(&self.w_ih.t()?)?.broadcast_add(&(&self.b_ih + &self.b_hh)?)
    }

    /// One step from projected inputs `[n, 4H]` (any strides).
    fn cell(&self, projected: &Tensor, state: &LstmState) -> Result<LstmState> {
        let hd = self.hidden;
        let gates = (projected + state.h.matmul(&self.w_hh.t()?)?)?;
        let i = candle_nn::ops::sigmoid(&gates.narrow(1, 0, hd)?)?;
        let f = candle_nn::ops::sigmoid(&gates.narrow(1, hd, hd)?)?;
        let g = gates.narrow(1, 2 * hd, hd)?.tanh()?;
        let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
        let c = ((f * &state.c)? + (i * g)?)?;
        let h = (o * c.tanh()?)?;
        Ok(LstmState { h, c })
    }
}

/// The agent network. See the module doc for its layers and weight names.
#[derive(Clone, Debug)]
pub struct AgentNet {
    trunk: ConvStack,
    fc: Linear,
    lstm: Lstm,
    q: Linear,
    /// The state-value head of a dueling network.
    value: Option<Linear>,
    layout: ObsLayout,
    recurrence: Recurrence,
}

impl AgentNet {
    pub fn new(vb: VarBuilder, cfg: &AgentNetConfig, layout: ObsLayout) -> Result<Self> {
        layout.validate().map_err(candle_core::Error::wrap)?;
        cfg.validate(layout).map_err(candle_core::Error::wrap)?;
        let trunk = ConvStack::new(vb.clone(), &cfg.layers, layout.fov, layout.fov, layout.channels(), cfg.conv)?;
        let fc = candle_nn::linear(trunk.out_len() + layout.vector_len(), cfg.fc, vb.pp("fc"))?;
        let lstm = Lstm::new(vb.pp("lstm"), cfg.fc, cfg.lstm)?;
        let q = candle_nn::linear(cfg.lstm, ACTIONS, vb.pp("q"))?;
        let value = if cfg.dueling { Some(candle_nn::linear(cfg.lstm, 1, vb.pp("v"))?) } else { None };
        Ok(AgentNet { trunk, fc, lstm, q, value, layout, recurrence: cfg.recurrence })
    }

    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// Width of the LSTM state.
    pub fn hidden(&self) -> usize {
        self.lstm.hidden
    }

    /// Zero LSTM state for `n` agents.
    pub fn initial_state(&self, n: usize, device: &Device) -> Result<LstmState> {
        let h = Tensor::zeros((n, self.lstm.hidden), candle_core::DType::F32, device)?;
        Ok(LstmState { c: h.clone(), h })
    }

    /// The trunk and the linear layer: windows `[n, channels, fov, fov]` and
    /// vectors `[n, vector_len]` -> `[n, fc]`.
    fn encode(&self, windows: &Tensor, vectors: &Tensor) -> Result<Tensor> {
        let (fov, channels) = (self.layout.fov, self.layout.channels());
        let (n, c, h, w) = windows.dims4()?;
        if (c, h, w) != (channels, fov, fov) {
            candle_core::bail!("agent net: windows are [{n}, {c}, {h}, {w}], expected [n, {channels}, {fov}, {fov}]");
        }
        let (vn, vl) = vectors.dims2()?;
        if (vn, vl) != (n, self.layout.vector_len()) {
            candle_core::bail!("agent net: vectors are [{vn}, {vl}], expected [{n}, {}]", self.layout.vector_len());
        }
        let features = self.trunk.forward(&windows.permute((0, 2, 3, 1))?)?.flatten_from(1)?;
        let x = Tensor::cat(&[&features, vectors], 1)?;
        self.fc.forward(&x)?.relu()
    }

    fn check_state(&self, state: &LstmState, n: usize) -> Result<()> {
        let want = (n, self.lstm.hidden);
        if state.h.dims2()? != want || state.c.dims2()? != want {
            candle_core::bail!(
                "agent net: LSTM state is h {:?}, c {:?}, expected [{n}, {}] each",
                state.h.dims(),
                state.c.dims(),
                self.lstm.hidden
            );
        }
        Ok(())
    }

    /// One step for n agents: windows `[n, 4, fov, fov]`, vectors
    /// `[n, vector_len]` -> (q `[n, 5]`, next state).
    pub fn step(&self, windows: &Tensor, vectors: &Tensor, state: &LstmState) -> Result<(Tensor, LstmState)> {
        self.check_state(state, windows.dim(0)?)?;
        let projected = self.lstm.project(&self.encode(windows, vectors)?)?;
        let next = self.lstm.cell(&projected, state)?;
        Ok((self.head(&next.h)?, next))
    }

    /// A batch of `b` sequences of `t` steps: windows `[b*t, 4, fov, fov]`
    /// and vectors `[b*t, vector_len]` laid out sequence-major (row
    /// `seq * t + step`), initial state `[b, hidden]`. The trunk, linear
    /// layer and LSTM input projection run once over all `b*t` rows, then
    /// the recurrence over `t` steps -> (q `[b, t, 5]`, final state).
    pub fn forward_seq(
        &self,
        windows: &Tensor,
        vectors: &Tensor,
        b: usize,
        t: usize,
        state: &LstmState,
    ) -> Result<(Tensor, LstmState)> {
        let (q, _, last) = self.forward_seq_hidden(windows, vectors, b, t, state)?;
        Ok((q, last))
    }

    /// [`AgentNet::forward_seq`] that also returns the hidden state of
    /// every step, `[b, t, hidden]` (the cell states are not kept).
    pub fn forward_seq_hidden(
        &self,
        windows: &Tensor,
        vectors: &Tensor,
        b: usize,
        t: usize,
        state: &LstmState,
    ) -> Result<(Tensor, Tensor, LstmState)> {
        let rows = windows.dim(0)?;
        if rows != b * t || t == 0 {
            candle_core::bail!("agent net: {rows} rows of windows for {b} sequences of {t} steps");
        }
        self.check_state(state, b)?;
        let projected = self.lstm.project(&self.encode(windows, vectors)?)?.reshape((b, t, 4 * self.lstm.hidden))?;
        let (hs, state) = match self.recurrence {
            Recurrence::Fused if projected.device().is_cpu() => {
                let (hs, h, c) = lstm_sequence(&projected, &self.lstm.w_hh, &state.h, &state.c)?;
                (hs, LstmState { h, c })
            }
            _ => {
                let mut state = state.clone();
                let mut hs = Vec::with_capacity(t);
                for s in 0..t {
                    state = self.lstm.cell(&projected.narrow(1, s, 1)?.squeeze(1)?, &state)?;
                    hs.push(state.h.clone());
                }
                (Tensor::stack(&hs, 1)?, state)
            }
        };
        let q = self.head(&hs.reshape((b * t, self.lstm.hidden))?)?.reshape((b, t, ACTIONS))?;
        Ok((q, hs, state))
    }

    /// Q-values `[n, 5]` from LSTM outputs `[n, hidden]`.
    fn head(&self, h: &Tensor) -> Result<Tensor> {
        let q = self.q.forward(h)?;
        match &self.value {
            None => Ok(q),
            Some(v) => v.forward(h)?.broadcast_add(&q.broadcast_sub(&q.mean_keepdim(1)?)?),
        }
    }

    /// Greedy actions from Q-values `[.., 5]`.
    pub fn greedy(q: &Tensor) -> Result<Tensor> {
        q.argmax(D::Minus1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    fn small_cfg() -> AgentNetConfig {
        AgentNetConfig {
            layers: vec![Layer::conv3(6), Layer::Pool, Layer::Conv { out: 5, kernel: 2, padding: Padding::Valid }],
            fc: 12,
            lstm: 10,
            conv: ConvImpl::Im2col,
            dueling: false,
            recurrence: Recurrence::Fused,
        }
    }

    fn inputs(rows: usize, layout: ObsLayout, dev: &Device) -> (Tensor, Tensor) {
        let windows = Tensor::rand(0f32, 1.0, (rows, layout.channels(), layout.fov, layout.fov), dev).unwrap();
        let vectors = Tensor::randn(0f32, 1.0, (rows, layout.vector_len()), dev).unwrap();
        (windows, vectors)
    }

    fn random_state(n: usize, hidden: usize, dev: &Device) -> LstmState {
        LstmState {
            h: Tensor::randn(0f32, 0.5, (n, hidden), dev).unwrap(),
            c: Tensor::randn(0f32, 0.5, (n, hidden), dev).unwrap(),
        }
    }

    #[test]
    fn presets_fit_the_default_window() {
        let layout = ObsLayout::default();
        AgentNetConfig::paper().validate(layout).unwrap();
        AgentNetConfig::cpu().validate(layout).unwrap();
        assert_eq!(output_shape(&AgentNetConfig::paper().layers, 11, 11, 4).unwrap(), (1, 1, 500));
        assert_eq!(output_shape(&AgentNetConfig::cpu().layers, 11, 11, 4).unwrap(), (5, 5, 64));
        let bad = AgentNetConfig { lstm: 0, ..AgentNetConfig::cpu() };
        assert_eq!(bad.validate(layout), Err(NetsError::Zero { field: "lstm" }));
    }

    #[test]
    fn config_reads_partial_json_and_refuses_unknown_fields() {
        let cfg: AgentNetConfig = serde_json::from_str(r#"{"fc": 64}"#).unwrap();
        assert_eq!(cfg, AgentNetConfig { fc: 64, ..AgentNetConfig::cpu() });
        let back: AgentNetConfig =
            serde_json::from_str(&serde_json::to_string(&AgentNetConfig::paper()).unwrap()).unwrap();
        assert_eq!(back, AgentNetConfig::paper());
        assert!(serde_json::from_str::<AgentNetConfig>(r#"{"hidden": 64}"#).is_err());
    }

    #[test]
    fn output_shapes_and_weight_names() {
        let dev = Device::Cpu;
        let layout = ObsLayout::new(7, 4);
        let vm = VarMap::new();
        let net =
            AgentNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("agent"), &small_cfg(), layout).unwrap();
        let (w, v) = inputs(6, layout, &dev);
        let (q, next) = net.step(&w, &v, &net.initial_state(6, &dev).unwrap()).unwrap();
        assert_eq!(q.dims(), &[6, ACTIONS]);
        assert_eq!(next.h.dims(), &[6, 10]);
        assert_eq!(next.c.dims(), &[6, 10]);
        let (q, last) = net.forward_seq(&w, &v, 2, 3, &net.initial_state(2, &dev).unwrap()).unwrap();
        assert_eq!(q.dims(), &[2, 3, ACTIONS]);
        assert_eq!(last.h.dims(), &[2, 10]);
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        let expected = [
            "agent.conv1.bias",
            "agent.conv1.weight",
            "agent.conv2.bias",
            "agent.conv2.weight",
            "agent.fc.bias",
            "agent.fc.weight",
            "agent.lstm.bias_hh",
            "agent.lstm.bias_ih",
            "agent.lstm.weight_hh",
            "agent.lstm.weight_ih",
            "agent.q.bias",
            "agent.q.weight",
        ];
        assert_eq!(names, expected);
        // 7 -> conv 7 -> pool 3 -> conv2x2 valid 2: 2 * 2 * 5 features + 8 vector entries.
        assert_eq!(vm.data().lock().unwrap()["agent.fc.weight"].dims(), &[12, 28]);
        assert!(net.step(&w, &v, &net.initial_state(5, &dev).unwrap()).is_err(), "state for 5 agents, 6 windows");
        assert!(net.forward_seq(&w, &v, 2, 2, &net.initial_state(2, &dev).unwrap()).is_err(), "6 rows, 2 x 2");
        let (w8, _) = inputs(6, ObsLayout::new(9, 4), &dev);
        assert!(net.step(&w8, &v, &net.initial_state(6, &dev).unwrap()).is_err(), "9x9 windows, 7x7 net");
    }

    #[test]
    fn steps_match_the_sequence_forward() {
        let dev = Device::Cpu;
        let layout = ObsLayout::new(7, 4);
        let vm = VarMap::new();
        let net = AgentNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &small_cfg(), layout).unwrap();
        let (b, t) = (3, 4);
        let (w, v) = inputs(b * t, layout, &dev);
        let start = random_state(b, 10, &dev);
        let (q_seq, last) = net.forward_seq(&w, &v, b, t, &start).unwrap();
        // Step s of every sequence is rows {seq * t + s}.
        let mut state = start;
        for s in 0..t {
            let rows: Vec<u32> = (0..b).map(|seq| (seq * t + s) as u32).collect();
            let rows = Tensor::new(rows.as_slice(), &dev).unwrap();
            let (q, next) =
                net.step(&w.index_select(&rows, 0).unwrap(), &v.index_select(&rows, 0).unwrap(), &state).unwrap();
            let diff = (q - q_seq.narrow(1, s, 1).unwrap().squeeze(1).unwrap()).unwrap().abs().unwrap();
            let diff = diff.flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "step {s}: {diff}");
            state = next;
        }
        let diff = (state.h - last.h).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let dev = Device::Cpu;
        let layout = ObsLayout::new(7, 4);
        let vm = VarMap::new();
        let net =
            AgentNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("agent"), &small_cfg(), layout).unwrap();
        let (b, t) = (2, 3);
        let (w, v) = inputs(b * t, layout, &dev);
        let (q, _) = net.forward_seq(&w, &v, b, t, &random_state(b, 10, &dev)).unwrap();
        let loss = q.sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        assert_eq!(data.len(), 12);
        for (name, var) in data.iter() {
            let g = grads.get(var).unwrap_or_else(|| panic!("{name}: no gradient"));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm² {norm}");
        }
    }

    /// Q = V + A - mean(A): the actions' mean is the value head's output,
    /// the differences the advantage head's, and both heads learn.
    #[test]
    fn dueling_heads_centre_the_advantages_and_both_learn() {
        let dev = Device::Cpu;
        let layout = ObsLayout { heuristic_channels: true, ..ObsLayout::new(7, 4) };
        let vm = VarMap::new();
        let cfg = AgentNetConfig { dueling: true, ..small_cfg() };
        let net = AgentNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("agent"), &cfg, layout).unwrap();
        let (w, v) = inputs(6, layout, &dev);
        let (q, next) = net.step(&w, &v, &random_state(6, 10, &dev)).unwrap();
        let value = net.value.as_ref().unwrap().forward(&next.h).unwrap().squeeze(1).unwrap();
        let advantage = net.q.forward(&next.h).unwrap();
        let close = |a: Tensor, b: Tensor| {
            let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            d.to_scalar::<f32>().unwrap() < 1e-5
        };
        assert!(close(q.mean(1).unwrap(), value));
        let spread = |x: &Tensor| x.broadcast_sub(&x.mean_keepdim(1).unwrap()).unwrap();
        assert!(close(spread(&q), spread(&advantage)));
        let (b, t) = (2, 3);
        let (w, v) = inputs(b * t, layout, &dev);
        let (q, _) = net.forward_seq(&w, &v, b, t, &random_state(b, 10, &dev)).unwrap();
        let grads = q.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let data = vm.data().lock().unwrap();
        for name in ["agent.v.weight", "agent.v.bias", "agent.q.weight", "agent.conv1.weight"] {
            let norm = grads.get(&data[name]).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm² {norm}");
        }
        assert_eq!(data["agent.conv1.weight"].dims(), &[6, 8, 3, 3], "the heuristic channels widen conv1");
        // The paper's config writes no `dueling` key, so its JSON is as before.
        assert!(!serde_json::to_string(&small_cfg()).unwrap().contains("dueling"));
    }

    #[test]
    fn im2col_and_candle_convolutions_give_the_same_q() {
        let dev = Device::Cpu;
        let layout = ObsLayout::default();
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let fast = AgentNet::new(vb.clone(), &AgentNetConfig::cpu(), layout).unwrap();
        let slow =
            AgentNet::new(vb, &AgentNetConfig { conv: ConvImpl::Candle, ..AgentNetConfig::cpu() }, layout).unwrap();
        let (w, v) = inputs(4, layout, &dev);
        let state = random_state(4, 128, &dev);
        let (a, _) = fast.step(&w, &v, &state).unwrap();
        let (b, _) = slow.step(&w, &v, &state).unwrap();
        let diff = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-4);
    }

    /// The fused recurrence and candle's step-at-a-time ops: the same Q,
    /// final state and gradients, for every weight and for the initial
    /// state, with a loss that also reads the final `h` and `c` (so the
    /// gradients enter the recurrence at its end as well as at every step).
    /// More sequences than one group of the fused op, to cross a group edge.
    #[test]
    fn fused_and_candle_lstm_agree_in_values_and_gradients() {
        let dev = Device::Cpu;
        let layout = ObsLayout::new(7, 4);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("agent");
        let fused = AgentNet::new(vb.clone(), &small_cfg(), layout).unwrap();
        let candle = AgentNet::new(vb, &AgentNetConfig { recurrence: Recurrence::Candle, ..small_cfg() }, layout).unwrap();
        let (b, t) = (11, 5);
        let (w, v) = inputs(b * t, layout, &dev);
        let h0 = candle_core::Var::randn(0f32, 0.5, (b, 10), &dev).unwrap();
        let c0 = candle_core::Var::randn(0f32, 0.5, (b, 10), &dev).unwrap();
        let start = LstmState { h: h0.as_tensor().clone(), c: c0.as_tensor().clone() };
        let weights = Tensor::randn(0f32, 1.0, (b, t, ACTIONS), &dev).unwrap();
        let run = |net: &AgentNet| {
            let (q, last) = net.forward_seq(&w, &v, b, t, &start).unwrap();
            let loss = ((&q * &weights).unwrap().sum_all().unwrap()
                + (last.h.sqr().unwrap().sum_all().unwrap() + last.c.sum_all().unwrap()).unwrap())
            .unwrap();
            (q, last, loss.backward().unwrap())
        };
        let (qa, la, ga) = run(&fused);
        let (qb, lb, gb) = run(&candle);
        let max_diff = |x: &Tensor, y: &Tensor| {
            let d = (x - y).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            let scale = y.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            d / scale.max(1e-3)
        };
        assert!(max_diff(&qa, &qb) < 1e-5, "q: {}", max_diff(&qa, &qb));
        assert!(max_diff(&la.h, &lb.h) < 1e-5 && max_diff(&la.c, &lb.c) < 1e-5, "final state");
        let data = vm.data().lock().unwrap();
        let mut checked: Vec<(String, &candle_core::Var)> = data.iter().map(|(n, v)| (n.clone(), v)).collect();
        checked.push(("h0".into(), &h0));
        checked.push(("c0".into(), &c0));
        for (name, var) in checked {
            let (a, b) = (ga.get(var).unwrap_or_else(|| panic!("{name}: no fused gradient")), gb.get(var).unwrap());
            assert!(max_diff(a, b) < 1e-4, "{name}: relative difference {}", max_diff(a, b));
        }
        // The default writes no `recurrence` key, so its JSON is as before.
        assert!(!serde_json::to_string(&small_cfg()).unwrap().contains("recurrence"));
    }
}
