//! 2-D convolution as tiled im2col + matrix multiply, on channels-last
//! tensors, with an explicit backward pass.
//!
//! candle's CPU `conv2d` runs at about 10 GFLOP/s here against 70-80 for
//! its matrix multiply, and its backward pass is slower still. Building the
//! im2col matrix with tensor ops (`pad_with_zeros`, `narrow`, `cat`) and
//! letting autograd differentiate it is simple but moves the 9x-expanded
//! matrix through memory several times: for the second 3x3 layer of the
//! `cpu` preset on 512 windows that matrix is 71 MB, and the product of the
//! output gradient with the weights (the gradient of that matrix) ran at
//! 23 GFLOP/s, memory-bound. So the layer is one [`CustomOp3`] instead:
//!
//! - forward: for a tile of a few images, write their im2col rows into a
//!   buffer that stays in cache and multiply it by the weights with `gemm`
//!   (the kernels behind candle's own matmul), bias preloaded into the
//!   output and ReLU applied in place;
//! - input gradient: a convolution too, of the (ReLU-masked) output
//!   gradient with the flipped, transposed kernel and padding `k - 1 - p`,
//!   so it is the same tiled kernel and never forms the im2col gradient;
//! - weight gradient: im2col tiles recomputed (cheaper than keeping 71 MB)
//!   and multiplied, transposed, by the output gradient, accumulated per
//!   thread; bias gradient: column sums of the output gradient.
//!
//! Work is split over images with rayon; each `gemm` call is single
//! threaded on its tile. Tensors inside a network are channels-last
//! `[N, H, W, C]`, so the im2col rows are contiguous runs and no layer needs
//! a transpose; [`Conv2d::forward`] (the [`Module`] impl) takes and returns
//! `[N, C, H, W]` like candle's `conv2d`, for callers and tests.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{contiguous_f32, gemm_f32};

/// Which convolution kernel a network uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConvImpl {
    /// The tiled im2col + gemm op of this module.
    #[default]
    Im2col,
    /// candle's own `conv2d`, about ten times slower on the CPU: kept as
    /// the benchmark baseline and as an independent check.
    Candle,
}

/// A convolution layer: stride 1, square odd-or-even kernel, zero padding.
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// `[out, in, k, k]`, the layout of candle's and PyTorch's `conv2d`.
    weight: Tensor,
    /// `[out]`.
    bias: Tensor,
    padding: usize,
    kernel: usize,
    imp: ConvImpl,
}

impl Conv2d {
    /// A layer with weights `vb.pp(..)/"weight"` `[out, in, kernel, kernel]`
    /// and `"bias"` `[out]`, initialised like PyTorch's `Conv2d` (uniform
    /// in `±1/sqrt(in * kernel²)`).
    pub fn new(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        padding: usize,
        imp: ConvImpl,
    ) -> Result<Conv2d> {
        let bound = 1.0 / ((in_channels * kernel * kernel) as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let weight = vb.get_with_hints((out_channels, in_channels, kernel, kernel), "weight", init)?;
        let bias = vb.get_with_hints(out_channels, "bias", init)?;
        Conv2d::from_tensors(weight, bias, padding, imp)
    }

    /// A layer over given weights `[out, in, k, k]` and bias `[out]`.
    pub fn from_tensors(weight: Tensor, bias: Tensor, padding: usize, imp: ConvImpl) -> Result<Conv2d> {
        let (out, _, kh, kw) = weight.dims4()?;
        if kh != kw || kh == 0 {
            candle_core::bail!("conv2d: kernel must be square and non-empty, got {kh}x{kw}");
        }
        if padding >= kh {
            candle_core::bail!("conv2d: padding {padding} must be below the kernel size {kh}");
        }
        if bias.dims1()? != out {
            candle_core::bail!("conv2d: bias has {} entries for {out} output channels", bias.dims1()?);
        }
        Ok(Conv2d { weight, bias, padding, kernel: kh, imp })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    pub fn kernel(&self) -> usize {
        self.kernel
    }

    pub fn padding(&self) -> usize {
        self.padding
    }

    pub fn out_channels(&self) -> usize {
        self.weight.dims()[0]
    }

    /// Output side for an input side.
    pub fn out_size(&self, size: usize) -> Option<usize> {
        (size + 2 * self.padding + 1).checked_sub(self.kernel).filter(|&s| s > 0)
    }

    /// `[N, H, W, C]` -> `[N, H', W', O]`, ReLU applied when `relu`.
    pub fn forward_nhwc(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        match self.imp {
            ConvImpl::Im2col => {
                let x = x.contiguous()?;
                let w = self.weight.contiguous()?;
                let b = self.bias.contiguous()?;
                x.apply_op3(&w, &b, ConvOp { padding: self.padding, relu })
            }
            ConvImpl::Candle => {
                let x = x.permute((0, 3, 1, 2))?;
                let y = x.conv2d(&self.weight, self.padding, 1, 1, 1)?;
                let y = y.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)?;
                let y = if relu { y.relu()? } else { y };
                y.permute((0, 2, 3, 1))?.contiguous()
            }
        }
    }
}

impl Module for Conv2d {
    /// `[N, C, H, W]` -> `[N, O, H', W']`, no activation.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.forward_nhwc(&x.permute((0, 2, 3, 1))?, false)?;
        y.permute((0, 3, 1, 2))?.contiguous()
    }
}

/// Shapes of one convolution: input images `[n, h, w, c]`, square kernel
/// `k`, zero padding `p`, stride 1.
#[derive(Clone, Copy, Debug)]
struct Geometry {
    n: usize,
    h: usize,
    w: usize,
    c: usize,
    k: usize,
    p: usize,
}

impl Geometry {
    fn out_h(&self) -> usize {
        self.h + 2 * self.p + 1 - self.k
    }

    fn out_w(&self) -> usize {
        self.w + 2 * self.p + 1 - self.k
    }

    /// Output pixels per image: rows of its im2col matrix.
    fn rows(&self) -> usize {
        self.out_h() * self.out_w()
    }

    /// Columns of the im2col matrix, ordered `(dy, dx, c)`.
    fn cols(&self) -> usize {
        self.k * self.k * self.c
    }

    fn image_len(&self) -> usize {
        self.h * self.w * self.c
    }

    /// Images per tile: enough rows for `gemm` to run at full speed, few
    /// enough that the tile's im2col buffer (about `target` floats) stays
    /// in L2.
    fn tile(&self, target: usize) -> usize {
        (target / (self.rows() * self.cols()).max(1)).clamp(1, self.n.max(1))
    }

    fn check(&self) -> Result<()> {
        if self.h + 2 * self.p < self.k || self.w + 2 * self.p < self.k {
            candle_core::bail!(
                "conv2d: a {}x{} input with padding {} is smaller than the {}x{} kernel",
                self.h,
                self.w,
                self.p,
                self.k,
                self.k
            );
        }
        Ok(())
    }
}

/// Writes the im2col rows of `images` (whole images, `[nb, h, w, c]`) into
/// `cols` (`[nb * rows, k * k * c]`, columns ordered `(dy, dx, c)`).
fn im2col(images: &[f32], g: &Geometry, cols: &mut [f32]) {
    let (oh, ow, kc) = (g.out_h(), g.out_w(), g.cols());
    let (k, c, p) = (g.k, g.c, g.p as isize);
    let nb = images.len() / g.image_len();
    debug_assert_eq!(cols.len(), nb * oh * ow * kc);
    for (n, image) in images.chunks_exact(g.image_len()).enumerate() {
        for y in 0..oh {
            for x in 0..ow {
                let row = &mut cols[((n * oh + y) * ow + x) * kc..][..kc];
                let ix0 = x as isize - p;
                // Kernel columns that land inside the image form one
                // contiguous run of input memory per kernel row.
                let lo = (-ix0).clamp(0, k as isize) as usize;
                let hi = (g.w as isize - ix0).clamp(0, k as isize) as usize;
                for dy in 0..k {
                    let seg = &mut row[dy * k * c..(dy + 1) * k * c];
                    let iy = y as isize + dy as isize - p;
                    if iy < 0 || iy >= g.h as isize || lo >= hi {
                        seg.fill(0.0);
                        continue;
                    }
                    seg[..lo * c].fill(0.0);
                    seg[hi * c..].fill(0.0);
                    let src = (iy as usize * g.w + (ix0 + lo as isize) as usize) * c;
                    seg[lo * c..hi * c].copy_from_slice(&image[src..src + (hi - lo) * c]);
                }
            }
        }
    }
}

/// `out [m, n] (+)= lhs [m, k] @ rhs [k, n]`, all row-major except that
/// `lhs_t` reads `lhs` stored as `[k, m]`; single-threaded.
#[allow(clippy::too_many_arguments)]
fn matmul(m: usize, n: usize, k: usize, out: &mut [f32], accumulate: bool, lhs: &[f32], lhs_t: bool, rhs: &[f32]) {
    let lhs = if lhs_t { (lhs, 1, m) } else { (lhs, k, 1) };
    gemm_f32(m, n, k, out, n, accumulate, lhs, (rhs, n, 1));
}

/// Floats of im2col buffer per forward tile: 64 KiB-256 KiB measured
/// alike (72 GFLOP/s on the 32->32 3x3 layer), 16 MiB was 35% slower.
const FORWARD_TILE: usize = 1 << 17;
/// The weight gradient multiplies along the rows, so it wants longer tiles.
const WEIGHT_GRAD_TILE: usize = 1 << 17;

/// `[n, oh, ow, o]` = conv(`x`, `wr`) + `bias`, ReLU'd when `relu`, where
/// `wr` is the weight as `[(dy, dx, c), o]`.
fn conv_forward(x: &[f32], g: &Geometry, wr: &[f32], o: usize, bias: Option<&[f32]>, relu: bool) -> Vec<f32> {
    let rows = g.rows();
    let kc = g.cols();
    let tile = g.tile(FORWARD_TILE);
    let mut out = vec![0f32; g.n * rows * o];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(tile * rows * o).enumerate().for_each_init(Vec::new, |cols: &mut Vec<f32>, (t, out)| {
        let nb = out.len() / (rows * o);
        let images = &x[t * tile * g.image_len()..(t * tile + nb) * g.image_len()];
        cols.resize(nb * rows * kc, 0.0);
        im2col(images, g, cols);
        if let Some(bias) = bias {
            for row in out.chunks_exact_mut(o) {
                row.copy_from_slice(bias);
            }
        }
        matmul(nb * rows, o, kc, out, bias.is_some(), cols, false, wr);
        if relu {
            for v in out.iter_mut() {
                // A select, not a branch (5x slower here, it blocked
                // vectorisation), and not `max`, which turns NaN into 0.
                *v = if *v < 0.0 { 0.0 } else { *v };
            }
        }
    });
    out
}

/// Partial sums a reduction over many items is split into. Fixed, not the
/// thread count, and added up in order: the result is then the same on
/// every run and machine (rayon's `fold`/`reduce` groups by work stealing,
/// so float sums differed from run to run).
const PARTIALS: usize = 8;

/// `sum_i f(i)` over `0..items`, each `f` adding into a zeroed `[len]`
/// buffer, in [`PARTIALS`] fixed groups run in parallel; `S` is per-group
/// scratch.
fn deterministic_sum<S: Default + Send>(
    items: usize,
    len: usize,
    f: impl Fn(usize, &mut [f32], &mut S) + Sync,
) -> Vec<f32> {
    let per = items.div_ceil(PARTIALS).max(1);
    let partials: Vec<Vec<f32>> = (0..items.div_ceil(per))
        .into_par_iter()
        .map(|p| {
            let (mut acc, mut scratch) = (vec![0f32; len], S::default());
            for i in p * per..((p + 1) * per).min(items) {
                f(i, &mut acc, &mut scratch);
            }
            acc
        })
        .collect();
    let mut total = vec![0f32; len];
    for part in &partials {
        total.iter_mut().zip(part).for_each(|(t, v)| *t += v);
    }
    total
}

/// `[(dy, dx, c), o]` = sum over images of im2col(`x`)ᵀ @ `grad`.
fn conv_weight_grad(x: &[f32], g: &Geometry, grad: &[f32], o: usize) -> Vec<f32> {
    let rows = g.rows();
    let kc = g.cols();
    let tile = g.tile(WEIGHT_GRAD_TILE);
    deterministic_sum(g.n.div_ceil(tile), kc * o, |t, acc, cols: &mut Vec<f32>| {
        let n0 = t * tile;
        let nb = tile.min(g.n - n0);
        cols.resize(nb * rows * kc, 0.0);
        im2col(&x[n0 * g.image_len()..(n0 + nb) * g.image_len()], g, cols);
        let grad = &grad[n0 * rows * o..(n0 + nb) * rows * o];
        matmul(kc, o, nb * rows, acc, true, cols, true, grad);
    })
}

/// Column sums of `grad` `[rows, o]`.
fn column_sums(grad: &[f32], o: usize) -> Vec<f32> {
    const ROWS: usize = 4096;
    let rows = grad.len() / o.max(1);
    deterministic_sum(rows.div_ceil(ROWS), o, |c, acc, _: &mut ()| {
        for row in grad[c * ROWS * o..((c + 1) * ROWS * o).min(grad.len())].chunks_exact(o) {
            acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
        }
    })
}

/// Weight `[o, c, k, k]` as `[(dy, dx, c), o]`, the forward's right factor.
fn weight_rows(w: &[f32], o: usize, c: usize, k: usize) -> Vec<f32> {
    let mut wr = vec![0f32; w.len()];
    for oi in 0..o {
        for ci in 0..c {
            for dy in 0..k {
                for dx in 0..k {
                    wr[((dy * k + dx) * c + ci) * o + oi] = w[((oi * c + ci) * k + dy) * k + dx];
                }
            }
        }
    }
    wr
}

/// Weight `[o, c, k, k]` flipped and transposed, as `[(dy, dx, o), c]`:
/// the right factor of the input gradient.
fn weight_rows_flipped(w: &[f32], o: usize, c: usize, k: usize) -> Vec<f32> {
    let mut wf = vec![0f32; w.len()];
    for oi in 0..o {
        for ci in 0..c {
            for dy in 0..k {
                for dx in 0..k {
                    wf[((dy * k + dx) * o + oi) * c + ci] = w[((oi * c + ci) * k + (k - 1 - dy)) * k + (k - 1 - dx)];
                }
            }
        }
    }
    wf
}

/// conv(x `[n, h, w, c]`, weight `[o, c, k, k]`, bias `[o]`), ReLU'd when
/// `relu`.
struct ConvOp {
    padding: usize,
    relu: bool,
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "cpl-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = xl.shape().dims4()?;
        let (o, wc, k, _) = wl.shape().dims4()?;
        if wc != c {
            candle_core::bail!("conv2d: input has {c} channels, the weight expects {wc}");
        }
        let g = Geometry { n, h, w, c, k, p: self.padding };
        g.check()?;
        let x = contiguous_f32(xs, xl, self.name())?;
        let wr = weight_rows(contiguous_f32(ws, wl, self.name())?, o, c, k);
        let bias = contiguous_f32(bs, bl, self.name())?;
        let out = conv_forward(x, &g, &wr, o, Some(bias), self.relu);
        Ok((CpuStorage::F32(out), Shape::from((n, g.out_h(), g.out_w(), o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad = if self.relu { grad.apply_op2_no_bwd(res, &ReluGrad)? } else { grad };
        let db = grad.apply_op1_no_bwd(&ColumnSums)?;
        let dw = x.apply_op2_no_bwd(&grad, &ConvWeightGrad { padding: self.padding, kernel: w.dims()[2] })?;
        // The network's input window needs no gradient: skip the largest
        // product of the first layer's backward pass.
        let dx =
            if x.track_op() { Some(grad.apply_op2_no_bwd(w, &ConvInputGrad { padding: self.padding })?) } else { None };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// The gradient through a ReLU from its output: `grad` where `res > 0`.
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "cpl-relu-grad"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout, rs: &CpuStorage, rl: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(gs, gl, self.name())?;
        let r = contiguous_f32(rs, rl, self.name())?;
        let out: Vec<f32> = g.par_iter().zip(r.par_iter()).map(|(&g, &r)| if r > 0.0 { g } else { 0.0 }).collect();
        Ok((CpuStorage::F32(out), gl.shape().clone()))
    }
}

/// Sums `[n, h, w, o]` over everything but the last axis.
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "cpl-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let o = *l.shape().dims().last().unwrap_or(&1);
        let sums = column_sums(contiguous_f32(s, l, self.name())?, o);
        Ok((CpuStorage::F32(sums), Shape::from(o)))
    }
}

/// d loss / d weight from the input `[n, h, w, c]` and the output gradient
/// `[n, h', w', o]`, as `[o, c, k, k]`.
struct ConvWeightGrad {
    padding: usize,
    kernel: usize,
}

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "cpl-conv2d-weight-grad"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w, c) = xl.shape().dims4()?;
        let o = gl.shape().dims4()?.3;
        let k = self.kernel;
        let geo = Geometry { n, h, w, c, k, p: self.padding };
        let acc = conv_weight_grad(contiguous_f32(xs, xl, self.name())?, &geo, contiguous_f32(gs, gl, self.name())?, o);
        // [(dy, dx, c), o] -> [o, c, dy, dx]
        let mut dw = vec![0f32; acc.len()];
        for oi in 0..o {
            for ci in 0..c {
                for dy in 0..k {
                    for dx in 0..k {
                        dw[((oi * c + ci) * k + dy) * k + dx] = acc[((dy * k + dx) * c + ci) * o + oi];
                    }
                }
            }
        }
        Ok((CpuStorage::F32(dw), Shape::from((o, c, k, k))))
    }
}

/// d loss / d input from the output gradient `[n, h', w', o]` and the
/// weight: the convolution of the gradient with the flipped, transposed
/// kernel under padding `k - 1 - p`, which restores the input size.
struct ConvInputGrad {
    padding: usize,
}

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "cpl-conv2d-input-grad"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout, ws: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, oh, ow, o) = gl.shape().dims4()?;
        let (_, c, k, _) = wl.shape().dims4()?;
        let geo = Geometry { n, h: oh, w: ow, c: o, k, p: k - 1 - self.padding };
        let wf = weight_rows_flipped(contiguous_f32(ws, wl, self.name())?, o, c, k);
        let dx = conv_forward(contiguous_f32(gs, gl, self.name())?, &geo, &wf, c, None, false);
        Ok((CpuStorage::F32(dx), Shape::from((n, geo.out_h(), geo.out_w(), c))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f32, what: &str) {
        assert_eq!(a.dims(), b.dims(), "{what}: shapes differ");
        let diff = (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap().max(1.0);
        let diff = diff.to_scalar::<f32>().unwrap();
        assert!(diff <= tol * scale, "{what}: max abs difference {diff} (scale {scale})");
    }

    /// (N, C, H, W, O, kernel, padding)
    const SHAPES: [(usize, usize, usize, usize, usize, usize, usize); 7] = [
        (2, 4, 11, 11, 8, 3, 1),
        (3, 5, 7, 9, 6, 3, 0),
        (1, 3, 5, 5, 4, 2, 0),
        (2, 6, 4, 6, 3, 2, 1),
        (4, 2, 3, 3, 5, 3, 2),
        (2, 7, 6, 5, 9, 1, 0),
        (1, 16, 2, 2, 10, 2, 0),
    ];

    #[test]
    fn forward_matches_candle_conv2d() {
        let dev = Device::Cpu;
        for (n, c, h, w, o, k, p) in SHAPES {
            let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1.0, (o, c, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, o, &dev).unwrap();
            let conv = Conv2d::from_tensors(wt.clone(), b.clone(), p, ConvImpl::Im2col).unwrap();
            let ours = conv.forward(&x).unwrap();
            let theirs = x.conv2d(&wt, p, 1, 1, 1).unwrap().broadcast_add(&b.reshape((1, o, 1, 1)).unwrap()).unwrap();
            close(&ours, &theirs, 1e-4, &format!("forward {:?}", (n, c, h, w, o, k, p)));
            let relu = conv.forward_nhwc(&x.permute((0, 2, 3, 1)).unwrap(), true).unwrap();
            let theirs = theirs.relu().unwrap().permute((0, 2, 3, 1)).unwrap();
            close(&relu, &theirs, 1e-4, "forward relu");
        }
    }

    /// Gradients of sum(conv(x)²) w.r.t. input, weight and bias, for both
    /// implementations, with and without a ReLU.
    fn grads(imp: ConvImpl, x: &Tensor, w: &Tensor, b: &Tensor, p: usize, relu: bool) -> (Tensor, Tensor, Tensor) {
        let (x, w, b) = (Var::from_tensor(x).unwrap(), Var::from_tensor(w).unwrap(), Var::from_tensor(b).unwrap());
        let conv = Conv2d::from_tensors(w.as_tensor().clone(), b.as_tensor().clone(), p, imp).unwrap();
        let xh = x.as_tensor().permute((0, 2, 3, 1)).unwrap();
        let y = conv.forward_nhwc(&xh, relu).unwrap();
        let loss = y.sqr().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        (g.get(&x).unwrap().clone(), g.get(&w).unwrap().clone(), g.get(&b).unwrap().clone())
    }

    #[test]
    fn gradients_match_candle_conv2d() {
        let dev = Device::Cpu;
        for (n, c, h, w, o, k, p) in SHAPES {
            for relu in [false, true] {
                let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
                let wt = Tensor::randn(0f32, 1.0, (o, c, k, k), &dev).unwrap();
                let b = Tensor::randn(0f32, 1.0, o, &dev).unwrap();
                let ours = grads(ConvImpl::Im2col, &x, &wt, &b, p, relu);
                let theirs = grads(ConvImpl::Candle, &x, &wt, &b, p, relu);
                let what = format!("{:?} relu {relu}", (n, c, h, w, o, k, p));
                close(&ours.0, &theirs.0, 1e-3, &format!("input grad {what}"));
                close(&ours.1, &theirs.1, 1e-3, &format!("weight grad {what}"));
                close(&ours.2, &theirs.2, 1e-3, &format!("bias grad {what}"));
            }
        }
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        // Enough images for many weight-gradient tiles and column-sum chunks,
        // so the reductions are split; the sums must still be bit-identical.
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (600, 8, 11, 11), &dev).unwrap();
        let wt = Tensor::randn(0f32, 1.0, (16, 8, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 16, &dev).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let (_, w, b) = pool.install(|| grads(ConvImpl::Im2col, &x, &wt, &b, 1, true));
            (w.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap())
        };
        let one = run(1);
        assert!(one == run(2) && one == run(3), "weight and bias gradients differ with the thread count");
    }

    #[test]
    fn input_that_needs_no_gradient_gets_none() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 5, 3), &dev).unwrap();
        let w = Var::randn(0f32, 1.0, (4, 3, 3, 3), &dev).unwrap();
        let b = Var::zeros(4, DType::F32, &dev).unwrap();
        let conv = Conv2d::from_tensors(w.as_tensor().clone(), b.as_tensor().clone(), 1, ConvImpl::Im2col).unwrap();
        let g = conv.forward_nhwc(&x, true).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        assert!(g.get(&w).is_some());
    }

    #[test]
    fn rejects_bad_shapes() {
        let dev = Device::Cpu;
        let w = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev).unwrap();
        let b = Tensor::zeros(4, DType::F32, &dev).unwrap();
        assert!(Conv2d::from_tensors(w.clone(), b.clone(), 3, ConvImpl::Im2col).is_err());
        assert!(
            Conv2d::from_tensors(w.clone(), Tensor::zeros(5, DType::F32, &dev).unwrap(), 1, ConvImpl::Im2col).is_err()
        );
        let conv = Conv2d::from_tensors(w, b, 0, ConvImpl::Im2col).unwrap();
        let x = Tensor::zeros((1, 2, 2, 3), DType::F32, &dev).unwrap();
        assert!(conv.forward_nhwc(&x, false).is_err(), "2x2 input, 3x3 valid kernel");
        let x = Tensor::zeros((1, 5, 5, 2), DType::F32, &dev).unwrap();
        assert!(conv.forward_nhwc(&x, false).is_err(), "channel mismatch");
    }
}
