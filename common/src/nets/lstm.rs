//! An LSTM's recurrence over a whole batch of sequences as one candle op,
//! with an explicit backward pass (backpropagation through time).
//!
//! Written with candle's tensor ops, each step of the recurrence is about a
//! dozen graph nodes on `[b, 4H]` tensors (a product, an add, four narrows,
//! three sigmoids, two tanhs, three multiplies, ...), each with its own
//! allocation and a gradient buffer in the backward pass. At the `cpu`
//! preset's 32 x 16 batch that was about a quarter of a training step (the
//! `nets` bench's "forward + backward" rows: 32 x 16 against 512 x 1). Here
//! a step is one `gemm` plus one fused element-wise pass per sequence, and
//! the backward pass recomputes the gates of all steps with a single product
//! instead of keeping a graph.
//!
//! Sequences are independent, so the work is split over fixed groups of
//! [`GROUP`] sequences (fixed, not the thread count, so the results are the
//! same on any machine); the recurrent weight's gradient is summed over the
//! groups in order.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::{contiguous_f32, gemm_f32};

/// Sequences per unit of parallel work.
const GROUP: usize = 8;

/// Runs the recurrence from projected inputs `[b, t, 4H]` (`x W_ihᵀ + b`,
/// gates in PyTorch's order i, f, g, o), the recurrent weight `w_hh [4H, H]`
/// and the initial state (`h0`, `c0`, `[b, H]` each). Returns the hidden
/// state of every step `[b, t, H]` and the final `(h, c)`.
pub fn lstm_sequence(projected: &Tensor, w_hh: &Tensor, h0: &Tensor, c0: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let (_, t, _) = projected.dims3()?;
    let hidden = w_hh.dim(1)?;
    let s0 = Tensor::cat(&[h0, c0], 1)?;
    let out = projected.contiguous()?.apply_op3(&w_hh.contiguous()?, &s0, LstmSeq)?;
    let hs = out.narrow(2, 0, hidden)?;
    let last = out.narrow(1, t - 1, 1)?.squeeze(1)?;
    Ok((hs, last.narrow(1, 0, hidden)?, last.narrow(1, hidden, hidden)?))
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// A row of gate pre-activations `[4H]` (i, f, g, o) to the gates, in
/// place: the forward pass and the backward's recomputation share it.
fn activate(gates: &mut [f32], h: usize) {
    let (ifg, o) = gates.split_at_mut(3 * h);
    let (i_f, g) = ifg.split_at_mut(2 * h);
    i_f.iter_mut().chain(o.iter_mut()).for_each(|v| *v = sigmoid(*v));
    g.iter_mut().for_each(|v| *v = v.tanh());
}

/// Output `[b, t, 2H]`: for every step, its hidden state then its cell
/// state.
struct LstmSeq;

/// Shapes: `b` sequences of `t` steps, hidden width `h`.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    t: usize,
    h: usize,
}

impl Dims {
    fn of(xl: &Layout, wl: &Layout, sl: &Layout) -> Result<Dims> {
        let (b, t, g) = xl.shape().dims3()?;
        let (wg, h) = wl.shape().dims2()?;
        let (sb, sh) = sl.shape().dims2()?;
        if g != 4 * h || wg != 4 * h || (sb, sh) != (b, 2 * h) || t == 0 {
            candle_core::bail!(
                "lstm: inputs [{b}, {t}, {g}], weight [{wg}, {h}], state [{sb}, {sh}]; \
                 expected [b, t >= 1, 4H], [4H, H], [b, 2H]"
            );
        }
        Ok(Dims { b, t, h })
    }
}

impl CustomOp3 for LstmSeq {
    fn name(&self) -> &'static str {
        "cpl-lstm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        ss: &CpuStorage,
        sl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = Dims::of(xl, wl, sl)?;
        let x = contiguous_f32(xs, xl, self.name())?;
        let w = contiguous_f32(ws, wl, self.name())?;
        let s0 = contiguous_f32(ss, sl, self.name())?;
        Ok((CpuStorage::F32(forward(x, w, s0, d)), Shape::from((d.b, d.t, 2 * d.h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        s0: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (dx, dw, ds0) = {
            let guards = [x, w, s0, res, &grad].map(|t| t.storage_and_layout());
            let mut slices = Vec::with_capacity(5);
            for (storage, layout) in &guards {
                match &**storage {
                    Storage::Cpu(s) => slices.push(contiguous_f32(s, layout, self.name())?),
                    _ => candle_core::bail!("lstm: only the CPU is supported"),
                }
            }
            let d = Dims::of(guards[0].1, guards[1].1, guards[2].1)?;
            backward(slices[0], slices[1], slices[2], slices[3], slices[4], d)
        };
        let (b, h) = (s0.dim(0)?, w.dim(1)?);
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dw, (4 * h, h), dev)?),
            Some(Tensor::from_vec(ds0, (b, 2 * h), dev)?),
        ))
    }
}

/// The recurrence: `[b, t, 2H]` from `x [b, t, 4H]`, `w [4H, H]`, `s0 [b, 2H]`.
fn forward(x: &[f32], w: &[f32], s0: &[f32], d: Dims) -> Vec<f32> {
    let Dims { t, h, .. } = d;
    let mut out = vec![0f32; d.b * t * 2 * h];
    out.par_chunks_mut(GROUP * t * 2 * h).enumerate().for_each(|(group, out)| {
        let q0 = group * GROUP;
        let nb = out.len() / (t * 2 * h);
        // The running state [nb, H] each, and the step's gates [nb, 4H].
        let (mut hs, mut cs) = (vec![0f32; nb * h], vec![0f32; nb * h]);
        for q in 0..nb {
            let s = &s0[(q0 + q) * 2 * h..][..2 * h];
            hs[q * h..][..h].copy_from_slice(&s[..h]);
            cs[q * h..][..h].copy_from_slice(&s[h..]);
        }
        let mut gates = vec![0f32; nb * 4 * h];
        for step in 0..t {
            for q in 0..nb {
                gates[q * 4 * h..][..4 * h].copy_from_slice(&x[((q0 + q) * t + step) * 4 * h..][..4 * h]);
            }
            // gates += h @ w_hhᵀ
            gemm_f32(nb, 4 * h, h, &mut gates, 4 * h, true, (&hs, h, 1), (w, 1, h));
            for q in 0..nb {
                let g = &mut gates[q * 4 * h..][..4 * h];
                activate(g, h);
                let (hq, cq) = (&mut hs[q * h..][..h], &mut cs[q * h..][..h]);
                for j in 0..h {
                    let (i, f, gg, o) = (g[j], g[h + j], g[2 * h + j], g[3 * h + j]);
                    cq[j] = f * cq[j] + i * gg;
                    hq[j] = o * cq[j].tanh();
                }
                let row = &mut out[(q * t + step) * 2 * h..][..2 * h];
                row[..h].copy_from_slice(hq);
                row[h..].copy_from_slice(cq);
            }
        }
    });
    out
}

/// Gradients of the inputs, the recurrent weight and the initial state from
/// the output gradient `grad [b, t, 2H]`, given the forward's inputs and
/// output `out`.
fn backward(x: &[f32], w: &[f32], s0: &[f32], out: &[f32], grad: &[f32], d: Dims) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { b, t, h } = d;
    let mut dx = vec![0f32; b * t * 4 * h];
    let mut ds0 = vec![0f32; b * 2 * h];
    let dws: Vec<Vec<f32>> = dx
        .par_chunks_mut(GROUP * t * 4 * h)
        .zip(ds0.par_chunks_mut(GROUP * 2 * h))
        .enumerate()
        .map(|(group, (dx, ds0))| {
            let q0 = group * GROUP;
            let nb = dx.len() / (t * 4 * h);
            let rows = nb * t;
            // The state each step started from, [rows, H] each.
            let (mut h_prev, mut c_prev) = (vec![0f32; rows * h], vec![0f32; rows * h]);
            for q in 0..nb {
                for step in 0..t {
                    let (hp, cp) = if step == 0 {
                        let s = &s0[(q0 + q) * 2 * h..][..2 * h];
                        (&s[..h], &s[h..])
                    } else {
                        let o = &out[((q0 + q) * t + step - 1) * 2 * h..][..2 * h];
                        (&o[..h], &o[h..])
                    };
                    h_prev[(q * t + step) * h..][..h].copy_from_slice(hp);
                    c_prev[(q * t + step) * h..][..h].copy_from_slice(cp);
                }
            }
            // The gates of every step at once, activated in place: dx
            // holds them until each row is overwritten by its gradient.
            dx.copy_from_slice(&x[q0 * t * 4 * h..][..rows * 4 * h]);
            gemm_f32(rows, 4 * h, h, dx, 4 * h, true, (&h_prev, h, 1), (w, 1, h));
            dx.chunks_exact_mut(4 * h).for_each(|g| activate(g, h));
            let (mut dh, mut dc) = (vec![0f32; nb * h], vec![0f32; nb * h]);
            for step in (0..t).rev() {
                for q in 0..nb {
                    let r = q * t + step;
                    let o_row = &out[((q0 + q) * t + step) * 2 * h..][..2 * h];
                    let g_row = &grad[((q0 + q) * t + step) * 2 * h..][..2 * h];
                    let cp = &c_prev[r * h..][..h];
                    let gates = &mut dx[r * 4 * h..][..4 * h];
                    let (dhq, dcq) = (&mut dh[q * h..][..h], &mut dc[q * h..][..h]);
                    for j in 0..h {
                        let (i, f, g, o) = (gates[j], gates[h + j], gates[2 * h + j], gates[3 * h + j]);
                        let tc = o_row[h + j].tanh();
                        let dhj = g_row[j] + dhq[j];
                        let dcj = g_row[h + j] + dcq[j] + dhj * o * (1.0 - tc * tc);
                        dcq[j] = dcj * f;
                        gates[j] = dcj * g * i * (1.0 - i);
                        gates[h + j] = dcj * cp[j] * f * (1.0 - f);
                        gates[2 * h + j] = dcj * i * (1.0 - g * g);
                        gates[3 * h + j] = dhj * tc * o * (1.0 - o);
                    }
                }
                // dh = d gates @ w_hh, the gates' rows of this step being
                // `t` rows apart.
                gemm_f32(nb, h, 4 * h, &mut dh, h, false, (&dx[step * 4 * h..], t * 4 * h, 1), (w, h, 1));
            }
            for q in 0..nb {
                ds0[q * 2 * h..][..h].copy_from_slice(&dh[q * h..][..h]);
                ds0[q * 2 * h + h..][..h].copy_from_slice(&dc[q * h..][..h]);
            }
            // d w_hh = (d gates)ᵀ @ h_prev over this group's rows.
            let mut dw = vec![0f32; 4 * h * h];
            gemm_f32(4 * h, h, rows, &mut dw, h, false, (dx, 1, 4 * h), (&h_prev, h, 1));
            dw
        })
        .collect();
    let mut dw = vec![0f32; 4 * h * h];
    for part in &dws {
        dw.iter_mut().zip(part).for_each(|(a, v)| *a += v);
    }
    (dx, dw, ds0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Against PyTorch 2.5.1, computed in f64 by this snippet: `nn.LSTM`
    /// with an identity input weight and no biases has the gate
    /// pre-activations `x + h W_hhᵀ`, the op's with `x` as the projected
    /// input.
    ///
    /// ```python
    /// import math, torch
    /// torch.set_default_dtype(torch.float64)
    /// B, T, H = 2, 3, 2
    /// x = torch.tensor([[[math.sin(1.0 + 0.7 * (q * T * 4 * H + s * 4 * H + g)) for g in range(4 * H)]
    ///                    for s in range(T)] for q in range(B)], requires_grad=True)
    /// w = torch.tensor([[0.5 * math.cos(0.3 * (r * H + j) + 0.2) for j in range(H)] for r in range(4 * H)])
    /// h0 = torch.tensor([[0.3 * math.sin(2.0 + q * H + j) for j in range(H)] for q in range(B)], requires_grad=True)
    /// c0 = torch.tensor([[0.4 * math.cos(1.5 + q * H + j) for j in range(H)] for q in range(B)], requires_grad=True)
    /// lstm = torch.nn.LSTM(4 * H, H, batch_first=True, bias=False)
    /// with torch.no_grad():
    ///     lstm.weight_ih_l0.copy_(torch.eye(4 * H)); lstm.weight_hh_l0.copy_(w)
    /// out, (hT, cT) = lstm(x, (h0.unsqueeze(0), c0.unsqueeze(0)))
    /// coef = torch.tensor([[[0.1 * (1 + q + 2 * s + 3 * j) for j in range(H)] for s in range(T)] for q in range(B)])
    /// ((out * coef).sum() + (cT ** 2).sum()).backward()
    /// # printed: out, cT, x.grad, lstm.weight_hh_l0.grad, h0.grad, c0.grad
    /// ```
    #[test]
    fn matches_pytorch_values_and_gradients() {
        let dev = Device::Cpu;
        let (b, t, h) = (2, 3, 2);
        let x: Vec<f32> = (0..b * t * 4 * h).map(|i| (1.0 + 0.7 * i as f64).sin() as f32).collect();
        let w: Vec<f32> = (0..4 * h * h).map(|i| (0.5 * (0.3 * i as f64 + 0.2).cos()) as f32).collect();
        let h0: Vec<f32> = (0..b * h).map(|i| (0.3 * (2.0 + i as f64).sin()) as f32).collect();
        let c0: Vec<f32> = (0..b * h).map(|i| (0.4 * (1.5 + i as f64).cos()) as f32).collect();
        let x = Var::from_vec(x, (b, t, 4 * h), &dev).unwrap();
        let w = Var::from_vec(w, (4 * h, h), &dev).unwrap();
        let h0 = Var::from_vec(h0, (b, h), &dev).unwrap();
        let c0 = Var::from_vec(c0, (b, h), &dev).unwrap();
        let (hs, _, c_last) = lstm_sequence(&x, &w, &h0, &c0).unwrap();
        let coef: Vec<f32> = (0..b)
            .flat_map(|q| (0..t).flat_map(move |s| (0..h).map(move |j| 0.1 * (1 + q + 2 * s + 3 * j) as f32)))
            .collect();
        let coef = Tensor::from_vec(coef, (b, t, h), &dev).unwrap();
        let loss = ((&hs * &coef).unwrap().sum_all().unwrap() + c_last.sqr().unwrap().sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let check = |what: &str, got: &Tensor, want: &[f32]| {
            let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(got.len(), want.len(), "{what}");
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                assert!((g - w).abs() < 2e-6, "{what}[{i}]: {g}, PyTorch {w}");
            }
        };
        #[rustfmt::skip]
        check("hs", &hs, &[
            -0.1119277, -0.2563632, -0.06429762, -0.1996789, 0.03407959, -0.1327551,
            -0.005429568, 0.07202668, 0.1192485, 0.1633229, 0.1014449, 0.1996002,
        ]);
        check("c_T", &c_last, &[0.09373488, -0.5281811, 0.1443814, 0.320593]);
        #[rustfmt::skip]
        check("d x", grads.get(&x).unwrap(), &[
            -0.0420834, 0.04031594, 0.002112292, 0.02117955, 0.146536, -0.06744835, -0.01566808, -0.06783724,
            0.01948099, 0.04910848, -0.035212, 0.08879245, 0.2074909, -0.2996018, -0.02289034, -0.1068248,
            0.05652259, -0.02899261, -0.01689328, 0.1371805, 0.0814678, -0.4926966, 0.01082643, -0.077073,
            0.03819157, 0.0932416, -0.02212429, -0.009200042, 0.01783193, 0.1055364, -0.0004354983, 0.02159211,
            0.04906641, 0.107284, -0.0008697266, 0.03489561, 0.05207154, 0.09392633, 0.009781013, 0.04129206,
            0.03933038, 0.1510417, 0.02755092, 0.09639911, 0.2455114, 0.1998626, 0.01780399, 0.063991,
        ]);
        #[rustfmt::skip]
        check("d w_hh", grads.get(&w).unwrap(), &[
            -0.02154199, -0.01909142, 0.003624657, 0.0004788207, 0.01391685, 0.02329143, 0.0004135967, -0.02835427,
            0.03645685, -0.02453833, 0.04617603, 0.1813794, -0.0002392678, 0.006780682, 0.0009113397, 0.04711761,
        ]);
        check("d h0", grads.get(&h0).unwrap(), &[-0.02330056, -0.0511496, -0.01223373, -0.01568544]);
        check("d c0", grads.get(&c0).unwrap(), &[0.2243727, -0.1302759, 0.1422576, 0.4089019]);
    }

    #[test]
    fn refuses_mismatched_shapes() {
        let dev = Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &dev).unwrap();
        let err = lstm_sequence(&zeros(&[2, 3, 12]), &zeros(&[8, 2]), &zeros(&[2, 2]), &zeros(&[2, 2]));
        let err = err.unwrap_err().to_string();
        assert!(err.contains("[2, 3, 12]") && err.contains("expected [b, t >= 1, 4H]"), "{err}");
    }
}
