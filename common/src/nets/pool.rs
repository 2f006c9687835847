//! 2x2 max-pooling, stride 2, floor, on channels-last `[N, H, W, C]`.
//!
//! candle's `max_pool2d` has a backward pass, but it routes the gradient
//! through `upsample_nearest2d` back to the input size, which maps rows
//! wrongly when the side is odd: on an 11 x 11 input (the agent window)
//! the gradient of `sum(max_pool2d(x))` sums to 2.25 instead of 25
//! (candle 0.11.1, checked). It also works on `[N, C, H, W]`. This op keeps the layout of the convolutions around it and routes
//! each output's gradient to the first maximum of its window, as PyTorch
//! does; rows and columns dropped by the floor get zero gradient.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::contiguous_f32;

/// `[N, H, W, C]` -> `[N, H / 2, W / 2, C]`.
pub fn max_pool_2x2(x: &Tensor) -> Result<Tensor> {
    let (_, h, w, _) = x.dims4()?;
    if h < 2 || w < 2 {
        candle_core::bail!("max-pool 2x2: a {h}x{w} input is smaller than the window");
    }
    x.contiguous()?.apply_op1(MaxPool)
}

/// Offsets, within an image, of the four inputs of output `(y, x)` at
/// channel 0, in the order ties are broken.
fn window(y: usize, x: usize, w: usize, c: usize) -> [usize; 4] {
    let top = ((2 * y) * w + 2 * x) * c;
    let bottom = top + w * c;
    [top, top + c, bottom, bottom + c]
}

struct MaxPool;

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "cpl-max-pool-2x2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = l.shape().dims4()?;
        let x = contiguous_f32(s, l, self.name())?;
        let (oh, ow) = (h / 2, w / 2);
        let mut out = vec![0f32; n * oh * ow * c];
        if !out.is_empty() {
            out.par_chunks_mut(oh * ow * c).zip(x.par_chunks(h * w * c)).for_each(|(out, image)| {
                for y in 0..oh {
                    for xo in 0..ow {
                        let [a, b, d, e] = window(y, xo, w, c);
                        let o = &mut out[(y * ow + xo) * c..][..c];
                        for ch in 0..c {
                            o[ch] = image[a + ch].max(image[b + ch]).max(image[d + ch].max(image[e + ch]));
                        }
                    }
                }
            });
        }
        Ok((CpuStorage::F32(out), Shape::from((n, oh, ow, c))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad.contiguous()?, &MaxPoolGrad)?))
    }
}

/// The input gradient of [`MaxPool`] from its input and output gradient.
struct MaxPoolGrad;

impl CustomOp2 for MaxPoolGrad {
    fn name(&self) -> &'static str {
        "cpl-max-pool-2x2-grad"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = xl.shape().dims4()?;
        let x = contiguous_f32(xs, xl, self.name())?;
        let g = contiguous_f32(gs, gl, self.name())?;
        let (oh, ow) = (h / 2, w / 2);
        let mut dx = vec![0f32; n * h * w * c];
        if !dx.is_empty() {
            dx.par_chunks_mut(h * w * c).zip(x.par_chunks(h * w * c)).zip(g.par_chunks(oh * ow * c)).for_each(
                |((dx, image), g)| {
                    for y in 0..oh {
                        for xo in 0..ow {
                            let cells = window(y, xo, w, c);
                            let g = &g[(y * ow + xo) * c..][..c];
                            for ch in 0..c {
                                let mut best = cells[0];
                                for &cell in &cells[1..] {
                                    if image[cell + ch] > image[best + ch] {
                                        best = cell;
                                    }
                                }
                                dx[best + ch] += g[ch];
                            }
                        }
                    }
                },
            );
        }
        Ok((CpuStorage::F32(dx), xl.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn forward_matches_candle_max_pool() {
        let dev = Device::Cpu;
        for (n, c, h, w) in [(2, 3, 11, 11), (1, 4, 5, 4), (3, 2, 2, 7)] {
            let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
            let theirs = x.max_pool2d(2).unwrap();
            let ours = max_pool_2x2(&x.permute((0, 2, 3, 1)).unwrap()).unwrap().permute((0, 3, 1, 2)).unwrap();
            let diff = (ours - theirs).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
        }
    }

    #[test]
    fn gradient_goes_to_the_window_maximum() {
        let dev = Device::Cpu;
        // One 3x3 image, one channel: the floor keeps the top-left 2x2
        // window, whose maximum is 5 at (1, 0); row 2 and column 2 are
        // dropped.
        let x = Var::from_vec(vec![1f32, 2., 9., 5., 3., 9., 9., 9., 9.], (1, 3, 3, 1), &dev).unwrap();
        let y = max_pool_2x2(x.as_tensor()).unwrap();
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![5.0]);
        let g = (y * 3.0).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = g.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(dx, vec![0., 0., 0., 3., 0., 0., 0., 0., 0.]);
    }

    /// After a ReLU most windows are all zeros: a tie goes to the first
    /// maximum in the order top-left, top-right, bottom-left, bottom-right.
    #[test]
    fn ties_go_to_the_first_maximum() {
        let dev = Device::Cpu;
        // One 2x2 image, three channels: all equal; 1 4 / 4 2; 0 0 / 0 7.
        let x = vec![0f32, 1., 0., 0., 4., 0., 0., 4., 0., 0., 2., 7.];
        let x = Var::from_vec(x, (1, 2, 2, 3), &dev).unwrap();
        let g = max_pool_2x2(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = g.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(dx, vec![1., 0., 0., 0., 1., 0., 0., 0., 0., 0., 0., 1.]);
    }

    #[test]
    fn every_output_sends_its_gradient_to_one_input() {
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (2, 11, 11, 3), &dev).unwrap();
        let g = max_pool_2x2(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let dx = g.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // 2 images x 5 x 5 outputs x 3 channels, each routing a 1 to one cell.
        assert_eq!(dx.iter().sum::<f32>(), 150.0);
        assert!(dx.iter().all(|&d| d == 0.0 || d == 1.0));
    }

    #[test]
    fn rejects_inputs_smaller_than_the_window() {
        let x = Tensor::zeros((1, 1, 3, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(max_pool_2x2(&x).is_err());
    }
}
