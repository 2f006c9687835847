//! A stack of convolution and pooling layers, described by config: the
//! trunk of the agent network and of the mixer's hypernetworks.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::NetsError;
use super::conv::{Conv2d, ConvImpl};
use super::pool::max_pool_2x2;

/// Zero padding of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Padding {
    /// `(kernel - 1) / 2` on each side: the output keeps the input's size.
    /// Odd kernels only.
    Same,
    /// None: the output shrinks by `kernel - 1`.
    Valid,
}

/// One layer of a [`ConvStack`]. In TOML: `{ kind = "conv", out = 32,
/// kernel = 3, padding = "same" }` or `{ kind = "pool" }`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Layer {
    /// A stride-1 convolution followed by a ReLU.
    Conv {
        /// Output channels.
        out: usize,
        /// Side of the square kernel.
        kernel: usize,
        /// Zero padding.
        padding: Padding,
    },
    /// 2x2 max-pooling, stride 2; odd sides are floored (11 -> 5).
    Pool,
}

impl Layer {
    /// A 3x3 `same` convolution.
    pub const fn conv3(out: usize) -> Layer {
        Layer::Conv { out, kernel: 3, padding: Padding::Same }
    }
}

/// Output shape `(height, width, channels)` of `layers` on a `height x
/// width x channels` input, or what is wrong with them.
pub fn output_shape(
    layers: &[Layer],
    height: usize,
    width: usize,
    channels: usize,
) -> std::result::Result<(usize, usize, usize), NetsError> {
    let (mut h, mut w, mut c) = (height, width, channels);
    if h == 0 || w == 0 || c == 0 {
        return Err(NetsError::EmptyInput { height, width, channels });
    }
    for (index, layer) in layers.iter().enumerate() {
        match *layer {
            Layer::Conv { out, kernel, padding } => {
                if out == 0 || kernel == 0 {
                    return Err(NetsError::Layer { index, reason: "out and kernel must be at least 1".into() });
                }
                match padding {
                    Padding::Same if kernel % 2 == 0 => {
                        return Err(NetsError::Layer {
                            index,
                            reason: format!("padding \"same\" needs an odd kernel, got {kernel}; use \"valid\""),
                        });
                    }
                    Padding::Same => {}
                    Padding::Valid if kernel > h || kernel > w => {
                        return Err(NetsError::Layer {
                            index,
                            reason: format!("a {kernel}x{kernel} valid convolution does not fit its {h}x{w} input"),
                        });
                    }
                    Padding::Valid => {
                        h = h + 1 - kernel;
                        w = w + 1 - kernel;
                    }
                }
                c = out;
            }
            Layer::Pool => {
                if h < 2 || w < 2 {
                    return Err(NetsError::Layer {
                        index,
                        reason: format!("2x2 pooling does not fit its {h}x{w} input"),
                    });
                }
                h /= 2;
                w /= 2;
            }
        }
    }
    Ok((h, w, c))
}

#[derive(Clone, Debug)]
enum Stage {
    Conv(Conv2d),
    Pool,
}

/// Convolutions (each followed by a ReLU) and poolings on channels-last
/// `[N, H, W, C]`. The `i`-th convolution's weights are `conv{i}`,
/// counting from 1 and skipping poolings.
#[derive(Clone, Debug)]
pub struct ConvStack {
    stages: Vec<Stage>,
    out_shape: (usize, usize, usize),
}

impl ConvStack {
    pub fn new(
        vb: VarBuilder,
        layers: &[Layer],
        height: usize,
        width: usize,
        channels: usize,
        imp: ConvImpl,
    ) -> Result<ConvStack> {
        let out_shape = output_shape(layers, height, width, channels).map_err(candle_core::Error::wrap)?;
        let mut stages = Vec::with_capacity(layers.len());
        let mut c = channels;
        let mut convs = 0;
        for layer in layers {
            match *layer {
                Layer::Conv { out, kernel, padding } => {
                    convs += 1;
                    let p = match padding {
                        Padding::Same => (kernel - 1) / 2,
                        Padding::Valid => 0,
                    };
                    stages.push(Stage::Conv(Conv2d::new(vb.pp(format!("conv{convs}")), c, out, kernel, p, imp)?));
                    c = out;
                }
                Layer::Pool => stages.push(Stage::Pool),
            }
        }
        Ok(ConvStack { stages, out_shape })
    }

    /// `(height, width, channels)` of the output.
    pub fn out_shape(&self) -> (usize, usize, usize) {
        self.out_shape
    }

    /// Floats per output image.
    pub fn out_len(&self) -> usize {
        let (h, w, c) = self.out_shape;
        h * w * c
    }

    /// `[N, H, W, C]` -> `[N, H', W', C']`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut x = x.clone();
        for stage in &self.stages {
            x = match stage {
                Stage::Conv(conv) => conv.forward_nhwc(&x, true)?,
                Stage::Pool => max_pool_2x2(&x)?,
            };
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_follow_the_layers() {
        let paper = [
            Layer::conv3(128),
            Layer::conv3(128),
            Layer::conv3(128),
            Layer::Pool,
            Layer::conv3(256),
            Layer::conv3(256),
            Layer::conv3(256),
            Layer::Pool,
            Layer::Conv { out: 500, kernel: 2, padding: Padding::Valid },
        ];
        assert_eq!(output_shape(&paper, 11, 11, 4).unwrap(), (1, 1, 500));
        assert_eq!(output_shape(&[], 3, 4, 2).unwrap(), (3, 4, 2));
        assert!(output_shape(&[Layer::Pool, Layer::Pool, Layer::Pool, Layer::Pool], 11, 11, 4).is_err());
        let even_same = [Layer::Conv { out: 2, kernel: 2, padding: Padding::Same }];
        let err = output_shape(&even_same, 11, 11, 4).unwrap_err().to_string();
        assert!(err.contains("layer 0") && err.contains("odd kernel"), "{err}");
    }

    #[test]
    fn layers_read_from_json() {
        let layers: Vec<Layer> =
            serde_json::from_str(r#"[{"kind": "conv", "out": 8, "kernel": 3, "padding": "same"}, {"kind": "pool"}]"#)
                .unwrap();
        assert_eq!(layers, vec![Layer::conv3(8), Layer::Pool]);
        let unknown = r#"[{"kind": "conv", "out": 8, "kernel": 3, "padding": "same", "stride": 2}]"#;
        assert!(serde_json::from_str::<Vec<Layer>>(unknown).is_err());
    }
}
