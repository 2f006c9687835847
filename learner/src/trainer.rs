//! The learner's networks and one gradient update.
//!
//! Holds the online and target agent networks, the online and target QMIX
//! mixers, and Adam. [`Trainer::update`] turns a re-rendered replay batch
//! into tensors and applies Eq. 1/2 (stages 1 and 2) or Eq. 5 (stage 3); see
//! [`crate::losses`].

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Shape, Tensor, Var, WithDType};
use candle_nn::VarMap;
use cpl_common::ObsLayout;
use cpl_common::nets::{Adam, AdamConfig, AgentNet, AgentNetConfig, Mixer, MixerConfig, clip_grad_norm, seeded};
use cpl_common::obs::{OTHER_AGENTS_CHANNEL, OTHER_GOALS_CHANNEL, STATE_CHANNELS};

use crate::config::LearnConfig;
use crate::losses::{chosen, masked_td_loss, n_step_target, next_values, td_target};
use crate::replay::Batch;

/// Tensor name prefixes in a checkpoint.
pub const AGENT: &str = "agent";
pub const TARGET_AGENT: &str = "target_agent";
pub const MIXER: &str = "mixer";
pub const TARGET_MIXER: &str = "target_mixer";
pub const ADAM: &str = "adam";

/// A tensor of `shape` from the front of `data` (replay buffers only grow,
/// so they may hold more than the current batch).
fn tensor<T: WithDType, S: Into<Shape>>(data: &[T], shape: S, dev: &Device) -> Result<Tensor> {
    let shape: Shape = shape.into();
    let n = shape.elem_count();
    let data = data.get(..n).ok_or_else(|| {
        candle_core::Error::Msg(format!("batch buffer holds {} values, {shape:?} needs {n}", data.len()))
    })?;
    Tensor::from_slice(data, shape, dev)
}

/// A network and the variables behind it.
struct Net<N> {
    vars: VarMap,
    net: N,
}

pub struct Trainer {
    device: Device,
    layout: ObsLayout,
    learn: LearnConfig,
    agent: Net<AgentNet>,
    target_agent: Net<AgentNet>,
    mixer: Net<Mixer>,
    target_mixer: Net<Mixer>,
    /// Optimises the agent network alone (stages 1-2) or with the mixer
    /// (stage 3).
    adam: Adam,
    adam_with_mixer: bool,
    updates: u64,
}

/// What one update did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub loss: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean Q-value of the chosen actions.
    pub q_mean: f32,
    /// The loss or the gradient norm was not finite: nothing was changed.
    pub skipped: bool,
}

fn agent_net(cfg: &AgentNetConfig, layout: ObsLayout, seed: u64, device: &Device) -> Result<Net<AgentNet>> {
    let vars = VarMap::new();
    let net = AgentNet::new(seeded(&vars, seed, DType::F32, device).pp(AGENT), cfg, layout)?;
    Ok(Net { vars, net })
}

fn mixer_net(cfg: &MixerConfig, hw: (usize, usize), agents: usize, seed: u64, device: &Device) -> Result<Net<Mixer>> {
    let vars = VarMap::new();
    let vb = seeded(&vars, seed, DType::F32, device).pp(MIXER);
    let net = Mixer::new(vb, cfg, STATE_CHANNELS, hw.0, hw.1, agents)?;
    Ok(Net { vars, net })
}

/// Zeroes the first-layer weights of the inputs stage 1 holds at zero: the
/// window channels of the other agents and their goals (stage 1 has one
/// agent), the `arrived` flag (its episodes end at the arrival) and the
/// one-hot index (all zeros for one agent). Stage 1 cannot train those
/// weights (their gradient is their input times the upstream gradient), so
/// random values there would stay random and change the network's output
/// the moment stage 2 sets the inputs: the network stage 2 inherits would
/// not act as stage 1's did. From zero, stage 2 learns their use.
fn zero_stage_two_inputs(vars: &VarMap, layout: ObsLayout) -> Result<()> {
    let data = vars.data().lock().expect("var map");
    let get = |name: String| {
        data.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("agent net has no '{name}'")))
    };
    let keep_where = |w: &Var, keep: Vec<f32>, shape: &[usize]| -> Result<()> {
        let keep = Tensor::from_vec(keep, shape, w.device())?;
        w.set(&w.as_tensor().broadcast_mul(&keep)?)
    };
    // The vector input comes last: [features..., ux, uy, dist, (heuristic...), (stopped), arrived, index...].
    let fc = get(format!("{AGENT}.fc.weight"))?;
    let (_, inputs) = fc.dims2()?;
    let first = inputs - layout.vector_len() + layout.stopped_entry().unwrap_or(layout.vector_base() - 1);
    keep_where(fc, (0..inputs).map(|i| if i < first { 1.0 } else { 0.0 }).collect(), &[1, inputs])?;
    // Window channels 1 and 2 in the first convolution, [out, channel, k, k].
    let conv = get(format!("{AGENT}.conv1.weight"))?;
    let channels = conv.dim(1)?;
    if channels != layout.channels() {
        candle_core::bail!("agent net: conv1 reads {channels} channels, expected {}", layout.channels());
    }
    let others = [OTHER_AGENTS_CHANNEL, OTHER_GOALS_CHANNEL];
    let keep = (0..channels).map(|c| if others.contains(&c) { 0.0 } else { 1.0 }).collect();
    keep_where(conv, keep, &[1, channels, 1, 1])
}

/// Fits checkpoint tensors written for layout `from` to `to`, which adds the
/// `stopped` vector entry and is otherwise the same: a zero column goes
/// into the first layer's weights (and Adam's moments of them, online and
/// target alike) where the entry enters, so the network computes what it did.
/// Returns how many tensors were widened.
pub fn add_stopped_entry(tensors: &mut HashMap<String, Tensor>, from: ObsLayout, to: ObsLayout) -> Result<usize> {
    if from.stopped_vector || (ObsLayout { stopped_vector: true, ..from }) != to {
        candle_core::bail!("adding the stopped entry: layout {from:?} does not become {to:?} by it alone");
    }
    let name = format!("{AGENT}.fc.weight");
    let mut widened = 0;
    for (key, t) in tensors.iter_mut().filter(|(key, t)| key.ends_with(&name) && t.rank() == 2) {
        let (rows, cols) = t.dims2()?;
        let Some(features) = cols.checked_sub(from.vector_len()) else {
            candle_core::bail!("checkpoint tensor '{key}' has {cols} inputs, fewer than the vector's {}", from.vector_len())
        };
        // The entry goes where `arrived` was, which moves one to the right.
        let at = features + to.stopped_entry().expect("checked above");
        let zeros = Tensor::zeros((rows, 1), t.dtype(), t.device())?;
        *t = Tensor::cat(&[&t.narrow(1, 0, at)?, &zeros, &t.narrow(1, at, cols - at)?], 1)?;
        widened += 1;
    }
    Ok(widened)
}

/// Fits an agent network trained with a one-hot index of `from.index_width`
/// to `to`, the same layout with a wider index (an agent-count curriculum:
/// a larger team starting from a smaller team's network). The index comes
/// last in the first layer's inputs, so zero columns go at the end of
/// `agent.fc.weight`: the widened network computes what it did for the
/// agents it knew, and an agent past them sees no index at all, as a lone
/// agent did in stage 1. Returns how many tensors were widened.
pub fn widen_index(tensors: &mut HashMap<String, Tensor>, from: ObsLayout, to: ObsLayout) -> Result<usize> {
    if to.index_width < from.index_width || (ObsLayout { index_width: to.index_width, ..from }) != to {
        candle_core::bail!("widening the agent index: layout {from:?} does not become {to:?} by a wider index alone");
    }
    let name = format!("{AGENT}.fc.weight");
    let extra = to.index_width - from.index_width;
    let mut widened = 0;
    for (key, t) in tensors.iter_mut().filter(|(key, t)| key.ends_with(&name) && t.rank() == 2) {
        let (rows, cols) = t.dims2()?;
        if cols < from.vector_len() {
            candle_core::bail!("checkpoint tensor '{key}' has {cols} inputs, fewer than the vector's {}", from.vector_len());
        }
        if extra > 0 {
            let zeros = Tensor::zeros((rows, extra), t.dtype(), t.device())?;
            *t = Tensor::cat(&[&*t, &zeros], 1)?;
            widened += 1;
        }
    }
    Ok(widened)
}

/// Copies every variable of `from` into the same-named one of `to`.
fn copy_vars(from: &VarMap, to: &VarMap) -> Result<()> {
    let src = from.data().lock().expect("var map");
    let dst = to.data().lock().expect("var map");
    for (name, var) in src.iter() {
        dst[name].set(var.as_tensor())?;
    }
    Ok(())
}

fn sorted_vars(map: &VarMap) -> Vec<(String, Var)> {
    let mut v: Vec<(String, Var)> =
        map.data().lock().expect("var map").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

impl Trainer {
    /// Fresh networks; the target networks start as copies.
    pub fn new(
        model: &AgentNetConfig,
        mixer: &MixerConfig,
        layout: ObsLayout,
        grid_hw: (usize, usize),
        learn: LearnConfig,
    ) -> Result<Trainer> {
        let device = Device::Cpu;
        let agents = layout.index_width;
        // The seed fixes the initial weights (targets start as copies).
        let seed = |net: u64| cpl_common::Rng::derive(learn.seed, net).next_u64();
        let agent = agent_net(model, layout, seed(1), &device)?;
        if learn.zero_unseen_inputs {
            zero_stage_two_inputs(&agent.vars, layout)?;
        }
        let target_agent = agent_net(model, layout, seed(1), &device)?;
        copy_vars(&agent.vars, &target_agent.vars)?;
        let mixer_n = mixer_net(mixer, grid_hw, agents, seed(2), &device)?;
        let target_mixer = mixer_net(mixer, grid_hw, agents, seed(2), &device)?;
        copy_vars(&mixer_n.vars, &target_mixer.vars)?;
        let adam = Adam::new(sorted_vars(&agent.vars), AdamConfig { lr: learn.lr, ..AdamConfig::default() })?;
        Ok(Trainer {
            device,
            layout,
            learn,
            agent,
            target_agent,
            mixer: mixer_n,
            target_mixer,
            adam,
            adam_with_mixer: false,
            updates: 0,
        })
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Prepares for `stage`: stage 3 trains the mixer with the agent
    /// network, so its optimiser takes both: fresh moments for the pair, or
    /// (`keep_agent_moments`) the agent's kept and the mixer's fresh; the
    /// agent's rate scaled by `stage3_agent_lr_scale`.
    pub fn begin_stage(&mut self, stage: u8) -> Result<()> {
        let want_mixer = stage == 3;
        if want_mixer != self.adam_with_mixer {
            if want_mixer && self.learn.keep_agent_moments {
                self.adam.extend(sorted_vars(&self.mixer.vars))?;
            } else {
                let mut vars = sorted_vars(&self.agent.vars);
                if want_mixer {
                    vars.extend(sorted_vars(&self.mixer.vars));
                }
                self.adam = Adam::new(vars, AdamConfig { lr: self.learn.lr, ..AdamConfig::default() })?;
            }
            if want_mixer {
                let scale = self.learn.stage3_agent_lr_scale;
                self.adam.set_lr_scale(|name| name.starts_with(&format!("{AGENT}.")).then_some(scale));
            }
            self.adam_with_mixer = want_mixer;
        }
        Ok(())
    }

    /// One gradient step on `batch` with the loss of `stage`; with
    /// `freeze_agent` (stage 3's mixer warm-up) only the mixer moves.
    pub fn update(&mut self, batch: &Batch, stage: u8, freeze_agent: bool) -> Result<UpdateStats> {
        let (b, t, k) = (batch.b, batch.t, batch.k);
        let t1 = t + 1;
        let dev = &self.device;
        let lay = self.layout;
        let f = lay.fov;
        // Replay layout is [b, step, agent, ...]; the network wants one
        // sequence per (b, agent): [b, agent, step, ...].
        let windows = tensor(&batch.windows, (b, t1, k, lay.window_len()), dev)?
            .permute((0, 2, 1, 3))?
            .reshape((b * k * t1, lay.channels(), f, f))?;
        let vectors = tensor(&batch.vectors, (b, t1, k, lay.vector_len()), dev)?
            .permute((0, 2, 1, 3))?
            .reshape((b * k * t1, lay.vector_len()))?;
        let masks = tensor(&batch.masks, (b, t1, k, 5), dev)?.permute((0, 2, 1, 3))?.reshape((b * k, t1, 5))?;
        let actions = tensor(&batch.actions, (b, t, k), dev)?.permute((0, 2, 1))?.reshape((b * k, t))?;
        let terminal = tensor(&batch.terminal, (b, t), dev)?;
        let loss_mask = tensor(&batch.loss_mask, (b, t), dev)?;
        let steps_counted = batch.loss_mask[..b * t].iter().sum::<f32>() as f64;

        let zero = self.agent.net.initial_state(b * k, dev)?;
        let (q, _) = self.agent.net.forward_seq(&windows, &vectors, b * k, t1, &zero)?;
        let (q_target, _) = self.target_agent.net.forward_seq(&windows, &vectors, b * k, t1, &zero)?;
        let q_target = q_target.detach();
        let q_taken = chosen(&q, &actions)?; // [b*k, t]
        let next = next_values(&q, &q_target, &masks, self.learn.double_q)?.detach(); // [b*k, t]

        // Eq. 2, the agents' own TD errors on their own rewards: the loss of
        // stages 1-2, and stage 3's auxiliary term.
        let individual = || -> Result<Tensor> {
            let rewards = tensor(&batch.rewards, (b, t, k), dev)?.permute((0, 2, 1))?.reshape((b * k, t))?;
            let per_agent = |x: &Tensor| x.unsqueeze(1)?.broadcast_as((b, k, t))?.reshape((b * k, t));
            let mut done = per_agent(&terminal)?;
            if !self.learn.bootstrap_on_goal {
                // An agent on its goal after the step is worth exactly 0
                // from there on (see `LearnConfig::bootstrap_on_goal`):
                // done = 1 - (1 - terminal) (1 - on_goal).
                let on_goal = tensor(&batch.on_goal, (b, t, k), dev)?.permute((0, 2, 1))?.reshape((b * k, t))?;
                done = (((done.neg()? + 1.0)? * (on_goal.neg()? + 1.0)?)?.neg()? + 1.0)?;
            }
            let y = self.target(&rewards, &done, &next, &per_agent(&loss_mask)?)?;
            // Eq. 2 sums the agents' squared TD errors; average over steps.
            masked_td_loss(&q_taken, &y, &per_agent(&loss_mask)?, steps_counted, self.learn.huber)
        };
        let loss = if stage < 3 {
            individual()?
        } else {
            let (hh, ww) = batch.grid_hw;
            let states = tensor(&batch.states, (b, t1, STATE_CHANNELS, hh, ww), dev)?;
            let s_now = states.narrow(1, 0, t)?.reshape((b * t, STATE_CHANNELS, hh, ww))?;
            let s_next = states.narrow(1, 1, t)?.reshape((b * t, STATE_CHANNELS, hh, ww))?;
            let by_step = |x: &Tensor| x.reshape((b, k, t))?.permute((0, 2, 1))?.reshape((b * t, k));
            let q_tot = self.mixer.net.forward(&by_step(&q_taken)?, &s_now)?; // [b*t]
            let next_tot = self.target_mixer.net.forward(&by_step(&next)?, &s_next)?.detach();
            let mut team = tensor(&batch.team_rewards, (b * t,), dev)?;
            if self.learn.team_reward_arrivals {
                // Each agent's arrival bonus: its positive Table I rewards
                // (the progress reward taken out).
                let rewards = tensor(&batch.rewards, (b * t, k), dev)?;
                let progress = tensor(&batch.progress, (b * t, k), dev)?;
                team = (team + (rewards - progress)?.relu()?.sum(1)?)?;
            }
            let rows = |x: &Tensor| x.reshape((b, t));
            let y = self.target(&rows(&team)?, &terminal, &rows(&next_tot)?, &loss_mask)?.reshape((b * t,))?;
            let qmix = masked_td_loss(&q_tot, &y, &loss_mask.reshape((b * t,))?, steps_counted, self.learn.huber)?;
            let w = self.learn.individual_td_weight;
            if w > 0.0 { (qmix + (individual()? * w)?)? } else { qmix }
        };

        let loss_value = loss.to_scalar::<f32>()?;
        // A non-finite loss (or gradient, below) must never reach the
        // weights or Adam's moments, and so never a checkpoint.
        let skip = |updates: &mut u64| {
            *updates += 1;
            Ok(UpdateStats { loss: loss_value, grad_norm: f32::NAN, q_mean: f32::NAN, skipped: true })
        };
        if !loss_value.is_finite() {
            return skip(&mut self.updates);
        }
        let mut grads = loss.backward()?;
        if freeze_agent {
            // Adam leaves variables without a gradient (and their moments) alone.
            for (_, var) in sorted_vars(&self.agent.vars) {
                grads.remove(var.as_tensor());
            }
        }
        let vars = self.adam.vars();
        let grad_norm = clip_grad_norm(&mut grads, &vars, self.learn.grad_clip)?;
        if !grad_norm.is_finite() {
            return skip(&mut self.updates);
        }
        self.adam.step(&grads)?;
        self.updates += 1;
        if self.updates.is_multiple_of(self.learn.target_update_every) {
            self.sync_targets()?;
        }
        let mask_bk = loss_mask.unsqueeze(1)?.broadcast_as((b, k, t))?.reshape((b * k, t))?;
        let q_mean = ((q_taken.detach() * &mask_bk)?.sum_all()?.to_scalar::<f32>()? as f64
            / (steps_counted * k as f64).max(1.0)) as f32;
        Ok(UpdateStats { loss: loss_value, grad_norm, q_mean, skipped: false })
    }

    /// The TD targets of `[rows, t]` steps: one-step (the paper's) or, with
    /// `n_step` above 1, n-step sums inside the counted steps of each row.
    fn target(&self, rewards: &Tensor, done: &Tensor, next: &Tensor, counted: &Tensor) -> Result<Tensor> {
        match self.learn.n_step {
            0 | 1 => td_target(rewards, done, next, self.learn.gamma),
            n => n_step_target(rewards, done, next, counted, self.learn.gamma, n),
        }
    }

    /// Hard copy of the online weights into the targets.
    pub fn sync_targets(&mut self) -> Result<()> {
        copy_vars(&self.agent.vars, &self.target_agent.vars)?;
        copy_vars(&self.mixer.vars, &self.target_mixer.vars)
    }

    /// The online agent network as safetensors bytes, named `agent.*`: what
    /// actors are sent.
    pub fn agent_safetensors(&self) -> Result<Vec<u8>> {
        let tensors: Vec<(String, Tensor)> =
            sorted_vars(&self.agent.vars).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
        safetensors::serialize(tensors, None).map_err(|e| candle_core::Error::Msg(e.to_string()))
    }

    /// Every network variable under its checkpoint key. Var names already
    /// start with `agent.` or `mixer.`; the targets' get their own prefix
    /// in front of that (`target_agent/agent.fc.weight`).
    fn keyed_vars(&self) -> Vec<(String, Var)> {
        let mut out = Vec::new();
        for (prefix, map) in [
            (AGENT, &self.agent.vars),
            (TARGET_AGENT, &self.target_agent.vars),
            (MIXER, &self.mixer.vars),
            (TARGET_MIXER, &self.target_mixer.vars),
        ] {
            for (name, var) in sorted_vars(map) {
                let key = if prefix.starts_with("target") { format!("{prefix}/{name}") } else { name };
                out.push((key, var));
            }
        }
        out
    }

    /// Starts from another run's agent network (`agent.*` in `tensors`,
    /// already fitted to this layout): online and target agent networks
    /// both take it; the mixers and Adam stay fresh, as at a new stage.
    pub fn start_from(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        for (prefix, map) in [(AGENT, &self.agent.vars), (TARGET_AGENT, &self.target_agent.vars)] {
            for (name, var) in sorted_vars(map) {
                let t = tensors.get(&name).ok_or_else(|| {
                    candle_core::Error::Msg(format!("the network to start from has no tensor '{name}' (for {prefix})"))
                })?;
                if t.dims() != var.dims() {
                    candle_core::bail!(
                        "the network to start from has '{name}' of {:?}, this run's is {:?}: another model or window",
                        t.dims(),
                        var.dims()
                    );
                }
                var.set(t)?;
            }
        }
        Ok(())
    }

    /// Every tensor a resume needs, named by prefix.
    pub fn checkpoint_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out: Vec<(String, Tensor)> =
            self.keyed_vars().into_iter().map(|(k, v)| (k, v.as_tensor().clone())).collect();
        for (name, t) in self.adam.state_tensors()? {
            out.push((format!("{ADAM}/{name}"), t));
        }
        Ok(out)
    }

    /// Restores what [`Trainer::checkpoint_tensors`] saved, from a
    /// checkpoint taken in `stage` (which sets the optimiser's variables,
    /// see `begin_stage`). Before stage 3 the mixers have never trained,
    /// so they keep this trainer's initial weights (what the checkpoint
    /// holds, unless the mixer's config changed since).
    pub fn restore(&mut self, tensors: &HashMap<String, Tensor>, stage: u8, updates: u64) -> Result<()> {
        let mixer = |key: &str| key.starts_with(&format!("{MIXER}.")) || key.starts_with(TARGET_MIXER);
        let untrained = |key: &str| stage < 3 && mixer(key);
        for (key, var) in self.keyed_vars().into_iter().filter(|(key, _)| !untrained(key)) {
            let t = tensors
                .get(&key)
                .ok_or_else(|| candle_core::Error::Msg(format!("checkpoint has no tensor '{key}'")))?;
            if t.dims() != var.dims() {
                return Err(candle_core::Error::Msg(format!(
                    "checkpoint tensor '{key}' is {:?}, this run's is {:?}: the checkpoint was most likely made for \
                     another agent count (the one-hot index widens the first layers), window size, world size or \
                     model than this config's",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(t)?;
        }
        self.begin_stage(stage)?;
        let adam: HashMap<String, Tensor> = tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(&format!("{ADAM}/")).map(|n| (n.to_string(), v.clone())))
            .collect();
        self.adam.load_state(&adam)?;
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::obs::OBS_CHANNELS;

    #[test]
    fn restoring_a_checkpoint_of_another_shape_names_the_tensor_and_the_likely_cause() {
        let model = AgentNetConfig { fc: 16, lstm: 8, ..AgentNetConfig::cpu() };
        let trainer = |agents| {
            let layout = ObsLayout::new(5, agents);
            Trainer::new(&model, &MixerConfig::default(), layout, (6, 6), LearnConfig::default()).unwrap()
        };
        let saved: HashMap<String, Tensor> = trainer(8).checkpoint_tensors().unwrap().into_iter().collect();
        let err = trainer(3).restore(&saved, 2, 0).unwrap_err().to_string();
        assert!(err.contains("checkpoint tensor '") && err.contains("another agent count"), "{err}");
    }

    /// A network started from a narrower team's (`widen_index` then
    /// `start_from`) gives every agent the narrow network knew its Q-values
    /// exactly, and an agent past them the Q-values of no index at all;
    /// its target network starts equal to it.
    #[test]
    fn a_widened_network_acts_as_the_narrow_one_did() {
        let model = AgentNetConfig { fc: 16, lstm: 8, ..AgentNetConfig::cpu() };
        let layout = |agents| ObsLayout { stopped_vector: true, heuristic_vector: true, ..ObsLayout::new(5, agents) };
        let learn = LearnConfig { zero_unseen_inputs: false, ..LearnConfig::default() };
        let trainer = |agents, seed| {
            let learn = LearnConfig { seed, ..learn.clone() };
            Trainer::new(&model, &MixerConfig::default(), layout(agents), (6, 6), learn).unwrap()
        };
        let narrow = trainer(3, 1);
        let mut tensors: HashMap<String, Tensor> = narrow.checkpoint_tensors().unwrap().into_iter().collect();
        tensors.retain(|k, _| k.starts_with(&format!("{AGENT}.")));
        assert_eq!(widen_index(&mut tensors, layout(3), layout(5)).unwrap(), 1, "agent.fc.weight alone widens");
        let mut wide = trainer(5, 7);
        wide.start_from(&tensors).unwrap();

        let dev = Device::Cpu;
        let n = 4;
        let windows: Vec<f32> = (0..n * layout(3).window_len()).map(|i| ((i * 7919) % 13) as f32 / 13.0).collect();
        let windows = Tensor::from_vec(windows, (n, OBS_CHANNELS, 5, 5), &dev).unwrap();
        // Row a's vector: the same entries for both, index a in the narrow
        // one (none for a = 3, past its width) and in the wide one.
        let q = |net: &AgentNet, lay: ObsLayout, index: &dyn Fn(usize) -> Option<usize>| {
            let len = lay.vector_len();
            let mut v = vec![0.0f32; n * len];
            for (a, v) in v.chunks_mut(len).enumerate() {
                for (i, x) in v[..lay.vector_base()].iter_mut().enumerate() {
                    *x = ((a * 31 + i * 17) % 11) as f32 / 11.0;
                }
                if let Some(i) = index(a) {
                    v[lay.vector_base() + i] = 1.0;
                }
            }
            let v = Tensor::from_vec(v, (n, len), &dev).unwrap();
            let state = net.initial_state(n, &dev).unwrap();
            net.step(&windows, &v, &state).unwrap().0.to_vec2::<f32>().unwrap()
        };
        let narrow_q = q(&narrow.agent.net, layout(3), &|a| (a < 3).then_some(a));
        let wide_q = q(&wide.agent.net, layout(5), &|a| Some(a));
        // Equal up to the matrix kernel's summation order over the longer input.
        let close = |a: &[Vec<f32>], b: &[Vec<f32>]| a.iter().flatten().zip(b.iter().flatten()).all(|(x, y)| (x - y).abs() <= 1e-5);
        assert!(close(&wide_q, &narrow_q), "agents 0-2 as before, agent 3 as with no index: {wide_q:?} against {narrow_q:?}");
        assert_eq!(q(&wide.target_agent.net, layout(5), &|a| Some(a)), wide_q, "the target starts as a copy");

        // Only the index may change, and only by widening.
        let mut t = tensors.clone();
        let other = ObsLayout { heuristic_channels: true, ..layout(5) };
        assert!(widen_index(&mut t, layout(3), other).unwrap_err().to_string().contains("wider index alone"));
        assert!(widen_index(&mut t, layout(5), layout(3)).is_err(), "narrowing drops inputs the network reads");
    }

    #[test]
    fn a_fresh_network_ignores_the_inputs_stage_one_never_sets_unless_told_not_to() {
        // The paper's vector, and one with the heuristic entries before `arrived`.
        let heuristic = ObsLayout { heuristic_vector: true, ..ObsLayout::new(5, 3) };
        for layout in [ObsLayout::new(5, 3), heuristic, ObsLayout { stopped_vector: true, ..heuristic }] {
            fresh_network_ignores_unseen_inputs(layout);
        }
    }

    fn fresh_network_ignores_unseen_inputs(layout: ObsLayout) {
        let model = AgentNetConfig { fc: 16, lstm: 8, ..AgentNetConfig::cpu() };
        let fresh = |zero_unseen_inputs| {
            let learn = LearnConfig { zero_unseen_inputs, ..LearnConfig::default() };
            Trainer::new(&model, &MixerConfig::default(), layout, (6, 6), learn).unwrap()
        };
        let (trainer, random) = (fresh(true), fresh(false));
        let dev = Device::Cpu;
        let n = 4;
        let area = layout.fov * layout.fov;
        let (base_len, len) = (layout.vector_base(), layout.vector_len());
        // Obstacles and own goal only, as in stage 1; `others` adds agents
        // and their goals to channels 1 and 2.
        let window = |others: bool| {
            let w: Vec<f32> = (0..n * layout.window_len())
                .map(|i| {
                    let c = (i / area) % OBS_CHANNELS;
                    let stage_one = c == 0 || c == OBS_CHANNELS - 1;
                    if stage_one || others { ((i * 7919) % 13) as f32 / 13.0 } else { 0.0 }
                })
                .collect();
            Tensor::from_vec(w, (n, OBS_CHANNELS, 5, 5), &dev).unwrap()
        };
        let windows = window(false);
        // `moved` adds 9 to that vector entry.
        let q_moved = |trainer: &Trainer, windows: &Tensor, arrived: f32, index: bool, moved: Option<usize>| {
            let mut v = vec![0.0f32; n * len];
            for (a, v) in v.chunks_mut(len).enumerate() {
                v[..3].copy_from_slice(&[0.6, -0.8, 3.0 + a as f32]);
                v[base_len - 1] = arrived;
                if index {
                    v[base_len + a % 3] = 1.0;
                }
                if let Some(entry) = moved {
                    v[entry] += 9.0;
                }
            }
            let v = Tensor::from_vec(v, (n, len), &dev).unwrap();
            let state = trainer.agent.net.initial_state(n, &dev).unwrap();
            trainer.agent.net.step(windows, &v, &state).unwrap().0.to_vec2::<f32>().unwrap()
        };
        let q_of = |trainer: &Trainer, windows: &Tensor, arrived: f32, index: bool| {
            q_moved(trainer, windows, arrived, index, None)
        };
        let q_with = |windows: &Tensor, arrived, index| q_of(&trainer, windows, arrived, index);
        let q = |arrived, index| q_with(&windows, arrived, index);
        let base = q(0.0, false);
        assert_eq!(q(1.0, false), base, "the arrived flag starts without effect");
        assert_eq!(q(1.0, true), base, "so does the one-hot index");
        assert_eq!(q_with(&window(true), 1.0, true), base, "and so do other agents and their goals in view");
        if let Some(at) = layout.stopped_entry() {
            assert_eq!(q_moved(&trainer, &windows, 0.0, false, Some(at)), base, "and the stopped entry");
        }
        // The inputs stage 1 sets do matter (the test would pass on a dead
        // network otherwise): the distance, and the heuristic entries.
        for entry in 2..layout.stopped_entry().unwrap_or(base_len - 1) {
            let moved = q_moved(&trainer, &windows, 0.0, false, Some(entry));
            assert_ne!(moved, base, "vector entry {entry} is one stage 1 sets");
        }
        // With `zero_unseen_inputs` off, each of those inputs moves the output.
        let base = q_of(&random, &windows, 0.0, false);
        assert_ne!(q_of(&random, &windows, 1.0, false), base, "random weights for the arrived flag");
        assert_ne!(q_of(&random, &windows, 0.0, true), base, "and for the index");
        assert_ne!(q_of(&random, &window(true), 0.0, false), base, "and for other agents in view");
    }

    #[test]
    fn a_branch_that_adds_the_stopped_entry_computes_what_its_checkpoint_did() {
        let model = AgentNetConfig { fc: 16, lstm: 8, ..AgentNetConfig::cpu() };
        let plain = ObsLayout { heuristic_vector: true, ..ObsLayout::new(5, 3) };
        let with = ObsLayout { stopped_vector: true, ..plain };
        let trainer = |layout, seed| {
            let learn = LearnConfig { seed, zero_unseen_inputs: false, ..LearnConfig::default() };
            Trainer::new(&model, &MixerConfig::default(), layout, (6, 6), learn).unwrap()
        };
        let old = trainer(plain, 1);
        let mut saved: HashMap<String, Tensor> = old.checkpoint_tensors().unwrap().into_iter().collect();
        assert!(add_stopped_entry(&mut saved.clone(), with, plain).is_err(), "an entry is not taken away");
        assert!(add_stopped_entry(&mut saved.clone(), plain, ObsLayout { fov: 7, ..with }).is_err(), "nor a window");
        // The online and target weights, and Adam's two moments of them.
        assert_eq!(add_stopped_entry(&mut saved, plain, with).unwrap(), 4);
        let mut new = trainer(with, 2);
        new.restore(&saved, 2, 0).unwrap();
        let dev = Device::Cpu;
        let n = 4;
        let windows = Tensor::randn(0f32, 1.0, (n, plain.channels(), 5, 5), &dev).unwrap();
        let vectors = Tensor::randn(0f32, 1.0, (n, plain.vector_len()), &dev).unwrap();
        let q = |t: &Trainer, v: &Tensor| {
            let state = t.agent.net.initial_state(n, &dev).unwrap();
            t.agent.net.step(&windows, v, &state).unwrap().0.to_vec2::<f32>().unwrap()
        };
        let before = q(&old, &vectors);
        let at = with.stopped_entry().unwrap();
        for stopped in [0.0f32, 1.0] {
            let entry = Tensor::full(stopped, (n, 1), &dev).unwrap();
            let tail = vectors.narrow(1, at, plain.vector_len() - at).unwrap();
            let widened = Tensor::cat(&[&vectors.narrow(1, 0, at).unwrap(), &entry, &tail], 1).unwrap();
            let after = q(&new, &widened);
            for (a, b) in after.iter().flatten().zip(before.iter().flatten()) {
                assert!((a - b).abs() < 1e-5, "stopped {stopped}: {a} against {b}");
            }
        }
    }
}
