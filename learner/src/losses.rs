//! The paper's losses on a re-rendered batch, as tensor code.
//!
//! With `Q` the online network's Q-values and `Q'` the target network's over
//! a sequence (the LSTM run over the whole window, burn-in included):
//!
//! - Eq. 1 and Eq. 2 (stages 1 and 2): per agent and step,
//!   `td = Q(o_t, a_t) - (r_t + gamma (1 - terminal_t) V'(o_{t+1}))`, where
//!   `V'` is the max of `Q'` over the legal next actions (double Q: `Q'` at the
//!   online network's legal argmax). The loss sums `td^2` over agents (Eq. 2;
//!   one agent in stage 1) and averages over the real, non-burn-in steps.
//!   Optionally an agent standing on its goal after the step counts as
//!   terminal for its own target: that state's value is exactly 0 under
//!   Table I (`LearnConfig::bootstrap_on_goal = false`).
//! - Eq. 5 (stage 3): the same with `Q_tot = mixer(Q(o_t, a_t), s_t)` on the
//!   team reward, the next value `mixer'(V'(o_{t+1}), s_{t+1})`, each agent's
//!   max taken separately under its own mask (monotonic mixing makes the
//!   per-agent maxima the joint maximum, Eq. 3).

use candle_core::{D, DType, Result, Tensor};

/// Masked entries are pushed this far below any real Q-value.
const ILLEGAL: f64 = 1e9;

/// Q-values of the chosen actions: `q [n, t+1, 5]`, `actions [n, t]` ->
/// `[n, t]` (the first `t` steps).
pub fn chosen(q: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let t = actions.dim(1)?;
    q.narrow(1, 0, t)?.contiguous()?.gather(&actions.contiguous()?.unsqueeze(2)?, 2)?.squeeze(2)
}

/// The next-state value of every agent: `q_online`, `q_target` `[n, t+1, 5]`,
/// `masks [n, t+1, 5]` (1 legal, 0 not) -> `[n, t]` for steps 1..=t.
pub fn next_values(q_online: &Tensor, q_target: &Tensor, masks: &Tensor, double_q: bool) -> Result<Tensor> {
    let t = q_online.dim(1)? - 1;
    let penalty = ((masks.narrow(1, 1, t)? - 1.0)? * ILLEGAL)?;
    let target_next = q_target.narrow(1, 1, t)?.contiguous()?;
    if double_q {
        let pick = (q_online.narrow(1, 1, t)?.detach() + &penalty)?.argmax_keepdim(D::Minus1)?;
        target_next.gather(&pick.contiguous()?, 2)?.squeeze(2)
    } else {
        (target_next + penalty)?.max(D::Minus1)
    }
}

/// `sum(mask * rho(prediction - target)) / divisor`, the target held fixed,
/// with `rho(x) = x^2` (the paper's squared TD error) when `huber` is 0,
/// else the Huber function `x^2 / 2` for `|x| <= huber`, linear beyond
/// (DQN's error clipping: gradients bounded by `huber` per term).
pub fn masked_td_loss(prediction: &Tensor, target: &Tensor, mask: &Tensor, divisor: f64, huber: f64) -> Result<Tensor> {
    let td = (prediction - target.detach())?;
    let rho = if huber > 0.0 {
        let a = td.abs()?;
        let quad = a.clamp(0.0, huber)?;
        ((quad.sqr()? * 0.5)? + ((a - &quad)? * huber)?)?
    } else {
        td.sqr()?
    };
    ((rho * mask)?.sum_all()? / divisor.max(1.0))?.to_dtype(DType::F32)
}

/// `r + gamma (1 - terminal) next`.
pub fn td_target(rewards: &Tensor, terminal: &Tensor, next: &Tensor, gamma: f64) -> Result<Tensor> {
    let keep = ((terminal.neg()? + 1.0)? * gamma)?;
    rewards + (next * keep)?
}

/// n-step targets inside each row: `rewards`, `terminal`, `next`, `counted`
/// are `[rows, t]` (`next` at step i is the value of the observation after
/// it, `counted` 1 on the steps the loss counts). A counted step's target is
/// `r_i + g (1 - d_i) (r_{i+1} + g (1 - d_{i+1}) (... + g (1 - d_j) next_j))`
/// with `j` the last of the next `n` steps that is still counted in the
/// row: the sum stops at an episode's end (padding is never counted) and at
/// the row's end, and bootstraps there. `n = 1` is [`td_target`]. Targets
/// of steps not counted are 0.
pub fn n_step_target(
    rewards: &Tensor,
    terminal: &Tensor,
    next: &Tensor,
    counted: &Tensor,
    gamma: f64,
    n: usize,
) -> Result<Tensor> {
    let (rows, t) = rewards.dims2()?;
    let [r, d, v, c] = [rewards, terminal, next, counted].map(|x| x.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>());
    let (r, d, v, c) = (r?, d?, v?, c?);
    let mut y = vec![0f64; rows * t];
    for row in 0..rows {
        let at = row * t;
        for i in (0..t).filter(|&i| c[at + i] > 0.0) {
            let mut last = i;
            while last + 1 < t && last + 1 - i < n && c[at + last + 1] > 0.0 {
                last += 1;
            }
            let mut acc = v[at + last];
            for s in (i..=last).rev() {
                acc = r[at + s] + gamma * (1.0 - d[at + s]) * acc;
            }
            y[at + i] = acc;
        }
    }
    Tensor::from_vec(y, (rows, t), rewards.device())?.to_dtype(rewards.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn double_q_uses_the_online_argmax_under_the_mask() {
        let dev = Device::Cpu;
        // One agent, t = 1: step 0 is the current state, step 1 the next one.
        let online = Tensor::new(&[[[0f32, 0., 0., 0., 0.], [1., 9., 2., 3., 0.]]], &dev).unwrap();
        let target = Tensor::new(&[[[0f32, 0., 0., 0., 0.], [10., 20., 30., 40., 50.]]], &dev).unwrap();
        let masks = Tensor::new(&[[[1f32, 1., 1., 1., 1.], [1., 0., 1., 1., 0.]]], &dev).unwrap();
        // Online argmax among legal {0, 2, 3} is action 3 -> target 40.
        let v = next_values(&online, &target, &masks, true).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(v, [[40.0]]);
        // Plain max of the target among legal {0, 2, 3} is 40 too; make it differ.
        let masks2 = Tensor::new(&[[[1f32, 1., 1., 1., 1.], [1., 1., 1., 0., 0.]]], &dev).unwrap();
        let v2 = next_values(&online, &target, &masks2, true).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(v2, [[20.0]], "online picks action 1 (Q 9)");
        let v3 = next_values(&online, &target, &masks2, false).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(v3, [[30.0]], "plain max over legal target values");
    }

    #[test]
    fn n_step_targets_by_hand() {
        let dev = Device::Cpu;
        let g = 0.5;
        // Row 0: five counted steps, the episode solved on step 3 (terminal),
        // step 4 padding. Row 1: burn-in on step 0, then four counted steps
        // of a cut episode, so every sum runs to the row's end.
        let r = Tensor::new(&[[1f32, 2., 3., 4., 0.], [9., 1., 1., 1., 1.]], &dev).unwrap();
        let d = Tensor::new(&[[0f32, 0., 0., 1., 0.], [0., 0., 0., 0., 0.]], &dev).unwrap();
        let v = Tensor::new(&[[10f32, 20., 30., 40., 50.], [90., 8., 8., 8., 16.]], &dev).unwrap();
        let c = Tensor::new(&[[1f32, 1., 1., 1., 0.], [0., 1., 1., 1., 1.]], &dev).unwrap();
        let y = |n| n_step_target(&r, &d, &v, &c, g, n).unwrap().to_vec2::<f32>().unwrap();
        // n = 1 is the one-step target on counted steps, 0 elsewhere.
        let one = td_target(&r, &d, &v, g).unwrap().to_vec2::<f32>().unwrap();
        for (row, (a, b)) in y(1).iter().zip(&one).enumerate() {
            for (i, (a, b)) in a.iter().zip(b).enumerate() {
                let want = if c.to_vec2::<f32>().unwrap()[row][i] > 0.0 { *b } else { 0.0 };
                assert!((a - want).abs() < 1e-6, "n=1 row {row} step {i}: {a} vs {want}");
            }
        }
        let three = y(3);
        // Step 0: 1 + .5 (2 + .5 (3 + .5 * 30)) = 1 + .5 (2 + 9) = 6.5.
        // Step 1: 2 + .5 (3 + .5 (4 + .5 * 0 * 40)) = 2 + .5 * 5 = 4.5.
        // Step 2: 3 + .5 (4 + 0) = 5 (stops at the terminal step 3).
        // Step 3: 4 (terminal). Step 4: padding, 0.
        let want0 = [6.5f32, 4.5, 5.0, 4.0, 0.0];
        // Row 1, step 1: 1 + .5 (1 + .5 (1 + .5 * 8)) = 1 + .5 * 3.5 = 2.75;
        // step 2: 1 + .5 (1 + .5 (1 + .5 * 16)) = 3.75; step 3: 1 + .5 (1 +
        // .5 * 16) = 5.5; step 4: 1 + .5 * 16 = 9 (the row's end bootstraps).
        let want1 = [0f32, 2.75, 3.75, 5.5, 9.0];
        for (got, want) in three.iter().zip([want0, want1]) {
            for (a, b) in got.iter().zip(want) {
                assert!((a - b).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn td_target_and_loss_by_hand() {
        let dev = Device::Cpu;
        let r = Tensor::new(&[[1f32, -0.3]], &dev).unwrap();
        let term = Tensor::new(&[[0f32, 1.]], &dev).unwrap();
        let next = Tensor::new(&[[10f32, 10.]], &dev).unwrap();
        let y = td_target(&r, &term, &next, 0.95).unwrap().to_vec2::<f32>().unwrap();
        assert!((y[0][0] - 10.5).abs() < 1e-5 && (y[0][1] + 0.3).abs() < 1e-6, "{y:?}");
        let pred = Tensor::new(&[[11.5f32, 0.7]], &dev).unwrap();
        let y = Tensor::new(&[[10.5f32, -0.3]], &dev).unwrap();
        let mask = Tensor::new(&[[1f32, 0.]], &dev).unwrap();
        let l = masked_td_loss(&pred, &y, &mask, 1.0, 0.0).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - 1.0).abs() < 1e-6, "only the unmasked step counts: (11.5 - 10.5)^2");
        // Huber with delta 0.5 on |td| = 1: 0.5^2 / 2 + 0.5 * (1 - 0.5).
        let h = masked_td_loss(&pred, &y, &mask, 1.0, 0.5).unwrap().to_scalar::<f32>().unwrap();
        assert!((h - 0.375).abs() < 1e-6, "huber {h}");
        let small = Tensor::new(&[[10.8f32, 0.7]], &dev).unwrap();
        let h = masked_td_loss(&small, &y, &mask, 1.0, 0.5).unwrap().to_scalar::<f32>().unwrap();
        assert!((h - 0.045).abs() < 1e-5, "inside delta it is td^2 / 2: {h}");
        let c = chosen(&Tensor::new(&[[[0f32, 1., 2., 3., 4.], [5., 6., 7., 8., 9.]]], &dev).unwrap(),
            &Tensor::new(&[[3u32]], &dev).unwrap()).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(c, [[3.0]]);
    }
}
