//! The DPT heads (depth and world points): four aggregator layers projected, resized to a feature
//! pyramid, fused by RefineNet blocks, upsampled to the input size and activated.

use candle_core::{DType, Result, Tensor};

use super::config::VggtConfig;
use super::cpu_kernels::upsample_bilinear_align_corners;
use super::cpu_products::{self, Epilogue};
use super::layers::{LayerNorm, Weights};

/// A 2D convolution (PyTorch layout `[out, in, k, k]`) with optional bias.
struct Conv {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv {
    fn load(w: &Weights, cin: usize, cout: usize, k: usize, stride: usize, bias: bool) -> Result<Conv> {
        let weight = w.heavy(&[cout, cin, k, k], "weight")?;
        let bias = if bias {
            Some(w.heavy(&[cout], "bias")?.reshape((1, cout, 1, 1))?)
        } else {
            None
        };
        Ok(Conv {
            weight,
            bias,
            stride,
            padding: k / 2,
        })
    }

    /// On the CPU the result is f32 (rounded to bf16 for bf16 weights, the input too).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (cout, cin, k, _) = self.weight.dims4()?;
        let cpu = x.device().is_cpu();
        let round = self.weight.dtype() == DType::BF16;
        if cpu && self.stride == 1 && self.padding == k / 2 && k % 2 == 1 {
            let bias = self.bias.as_ref().map(|b| b.flatten_all()).transpose()?;
            return cpu_products::conv2d_same(
                x,
                &self.weight,
                bias.as_ref(),
                round,
                Epilogue { gelu: false, round },
            );
        }
        let x = x.to_dtype(self.weight.dtype())?;
        let y = if k == 1 && self.stride == 1 {
            // 1×1 convolution as one matrix product over all pixels.
            let (n, _, h, w) = x.dims4()?;
            let rows = x.permute((0, 2, 3, 1))?.reshape((n * h * w, cin))?;
            rows.matmul(&self.weight.reshape((cout, cin))?.t()?)?
                .reshape((n, h, w, cout))?
                .permute((0, 3, 1, 2))?
        } else {
            // Convolve in f32 (candle's CPU conv2d has no bf16 kernel; bf16 weights are widened
            // and the activation between layers stays bf16); stride-1 same convolutions take the
            // shifted-product kernel, which needs no im2col copy.
            let w32 = self.weight.to_dtype(DType::F32)?;
            let x32 = x.to_dtype(DType::F32)?;
            x32.conv2d(&w32, self.padding, self.stride, 1, 1)?
                .to_dtype(x.dtype())?
        };
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        if cpu { y.to_dtype(DType::F32) } else { Ok(y) }
    }
}

/// ConvTranspose2d with kernel = stride and no padding: every input pixel writes its own k×k
/// output patch, so it is one matrix product and a rearrangement.
struct PatchConvTranspose {
    /// `[out·k·k, in]`: the product's rows (the stored `[in, out, k, k]` transposed).
    weight: Tensor,
    bias: Tensor,
    k: usize,
}

impl PatchConvTranspose {
    fn load(w: &Weights, c: usize, k: usize) -> Result<PatchConvTranspose> {
        let weight = w
            .heavy(&[c, c, k, k], "weight")?
            .reshape((c, c * k * k))?
            .t()?
            .contiguous()?;
        Ok(PatchConvTranspose {
            weight,
            bias: w.heavy(&[c], "bias")?.reshape((1, c, 1, 1))?,
            k,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, cin, h, w) = x.dims4()?;
        let k = self.k;
        let cout = self.weight.dim(0)? / (k * k);
        let cpu = x.device().is_cpu();
        let product = if cpu {
            let rows = x.permute((0, 2, 3, 1))?.reshape((n * h * w, cin))?;
            let round = self.weight.dtype() == DType::BF16;
            cpu_products::linear(&rows, &self.weight, None, round, Epilogue { gelu: false, round })?
        } else {
            let x = x.to_dtype(self.weight.dtype())?;
            x.permute((0, 2, 3, 1))?
                .reshape((n * h * w, cin))?
                .matmul(&self.weight.t()?)?
        };
        let y = product
            .reshape(vec![n, h, w, cout, k, k])?
            .permute(vec![0, 3, 1, 4, 2, 5])?
            .reshape((n, cout, h * k, w * k))?;
        if cpu {
            y.broadcast_add(&self.bias.to_dtype(DType::F32)?)
        } else {
            y.broadcast_add(&self.bias)
        }
    }
}

/// ResidualConvUnit with the reference's in-place ReLU: `relu(x) + conv2(relu(conv1(relu(x))))`.
struct ResidualUnit {
    conv1: Conv,
    conv2: Conv,
}

impl ResidualUnit {
    fn load(w: &Weights, f: usize) -> Result<ResidualUnit> {
        Ok(ResidualUnit {
            conv1: Conv::load(&w.pp("conv1"), f, f, 3, 1, true)?,
            conv2: Conv::load(&w.pp("conv2"), f, f, 3, 1, true)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.relu()?;
        let y = self.conv2.forward(&self.conv1.forward(&x)?.relu()?)?;
        y + x
    }
}

struct FusionBlock {
    unit1: Option<ResidualUnit>,
    unit2: ResidualUnit,
    out_conv: Conv,
}

impl FusionBlock {
    fn load(w: &Weights, f: usize, has_residual: bool) -> Result<FusionBlock> {
        Ok(FusionBlock {
            unit1: if has_residual {
                Some(ResidualUnit::load(&w.pp("resConfUnit1"), f)?)
            } else {
                None
            },
            unit2: ResidualUnit::load(&w.pp("resConfUnit2"), f)?,
            out_conv: Conv::load(&w.pp("out_conv"), f, f, 1, 1, true)?,
        })
    }

    /// `x0 (+ RCU1(skip))` → RCU2 → bilinear (align_corners) to `size` → 1×1 conv.
    fn forward(&self, x0: &Tensor, skip: Option<&Tensor>, size: (usize, usize)) -> Result<Tensor> {
        let mut out = x0.clone();
        if let (Some(unit), Some(skip)) = (&self.unit1, skip) {
            out = (out + unit.forward(skip)?)?;
        }
        let out = self.unit2.forward(&out)?;
        self.out_conv.forward(&bilinear_align_corners(&out, size)?)
    }
}

/// Bilinear resize with `align_corners=True`, computed in f32.
fn bilinear_align_corners(x: &Tensor, (h, w): (usize, usize)) -> Result<Tensor> {
    let dtype = x.dtype();
    upsample_bilinear_align_corners(&x.to_dtype(DType::F32)?, h, w)?.to_dtype(dtype)
}

/// `0.1 ·` the UV sin-cos position embedding `[C, h, w]` of a feature map, for an image of aspect
/// `aspect = W/H` (the reference's `create_uv_grid` + `position_grid_to_embed`, float64 → f32).
pub(crate) fn uv_position_embedding(channels: usize, h: usize, w: usize, aspect: f64) -> Vec<f32> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (span_x, span_y) = (aspect / diag, 1.0 / diag);
    // torch.linspace in f32, as the reference builds the grid in the feature dtype.
    let linspace = |span: f64, n: usize| -> Vec<f64> {
        let end = (span * (n as f64 - 1.0) / n as f64) as f32;
        let start = -end;
        if n == 1 {
            return vec![start as f64];
        }
        let step = (end - start) / (n as f32 - 1.0);
        (0..n)
            .map(|i| if i < n / 2 { start + step * i as f32 } else { end - step * (n - 1 - i) as f32 } as f64)
            .collect()
    };
    let (u, v) = (linspace(span_x, w), linspace(span_y, h));
    let quarter = channels / 4;
    let omega: Vec<f64> = (0..quarter)
        .map(|k| 1.0 / 100f64.powf(k as f64 / quarter as f64))
        .collect();
    // Channels [0, 2q) depend on x only and [2q, 4q) on y only: each x row is made once.
    let mut out = vec![0f32; channels * h * w];
    let plane = h * w;
    for (k, om) in omega.iter().enumerate() {
        let sin_x: Vec<f32> = u.iter().map(|ux| 0.1 * (ux * om).sin() as f32).collect();
        let cos_x: Vec<f32> = u.iter().map(|ux| 0.1 * (ux * om).cos() as f32).collect();
        for (y, vy) in v.iter().enumerate() {
            let row = |channel: usize| channel * plane + y * w..channel * plane + (y + 1) * w;
            out[row(k)].copy_from_slice(&sin_x);
            out[row(quarter + k)].copy_from_slice(&cos_x);
            out[row(2 * quarter + k)].fill(0.1 * (vy * om).sin() as f32);
            out[row(3 * quarter + k)].fill(0.1 * (vy * om).cos() as f32);
        }
    }
    out
}

/// Which activation turns the head's non-confidence channels into outputs.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum HeadActivation {
    /// `exp(x)` (depth).
    Exp,
    /// `sign(x)·(exp|x| − 1)` (world points).
    InverseLog,
}

/// Intermediate feature maps of one head call, for parity tests.
#[derive(Default)]
pub(crate) struct DptTrace {
    pub resized: Vec<Tensor>,
    pub refined: Vec<Tensor>,
    pub output_conv1: Option<Tensor>,
    pub output_conv2: Option<Tensor>,
}

pub(crate) struct DptHead {
    norm: LayerNorm,
    projects: Vec<Conv>,
    up4: PatchConvTranspose,
    up2: PatchConvTranspose,
    down2: Conv,
    layer_rn: Vec<Conv>,
    refine: Vec<FusionBlock>,
    output_conv1: Conv,
    output_conv2a: Conv,
    output_conv2b: Conv,
    layers: [usize; 4],
    patch: usize,
    patch_start: usize,
    activation: HeadActivation,
}

impl DptHead {
    pub fn load(w: &Weights, c: &VggtConfig, out_dim: usize, activation: HeadActivation) -> Result<DptHead> {
        let dim = 2 * c.embed_dim;
        let oc = c.dpt_out_channels;
        let f = c.dpt_features;
        let s = w.pp("scratch");
        // VGGT-X keeps the last convolutions in f32.
        let s32 = s.f32();
        Ok(DptHead {
            norm: LayerNorm::load(&w.pp("norm"), dim, 1e-5)?,
            projects: (0..4)
                .map(|k| Conv::load(&w.pp(format!("projects.{k}")), dim, oc[k], 1, 1, true))
                .collect::<Result<_>>()?,
            up4: PatchConvTranspose::load(&w.pp("resize_layers.0"), oc[0], 4)?,
            up2: PatchConvTranspose::load(&w.pp("resize_layers.1"), oc[1], 2)?,
            down2: Conv::load(&w.pp("resize_layers.3"), oc[3], oc[3], 3, 2, true)?,
            layer_rn: (0..4)
                .map(|k| Conv::load(&s.pp(format!("layer{}_rn", k + 1)), oc[k], f, 3, 1, false))
                .collect::<Result<_>>()?,
            refine: (1..=4)
                .map(|r| FusionBlock::load(&s.pp(format!("refinenet{r}")), f, r != 4))
                .collect::<Result<_>>()?,
            output_conv1: Conv::load(&s.pp("output_conv1"), f, f / 2, 3, 1, true)?,
            output_conv2a: Conv::load(&s32.pp("output_conv2.0"), f / 2, 32, 3, 1, true)?,
            output_conv2b: Conv::load(&s32.pp("output_conv2.2"), 32, out_dim, 1, 1, true)?,
            layers: c.dpt_layers,
            patch: c.patch_size,
            patch_start: c.patch_start(),
            activation,
        })
    }

    fn add_position_embedding(x: &Tensor, aspect: f64) -> Result<Tensor> {
        let (_, ch, h, w) = x.dims4()?;
        let pe = Tensor::from_vec(uv_position_embedding(ch, h, w, aspect), (1, ch, h, w), x.device())?;
        x.broadcast_add(&pe.to_dtype(x.dtype())?)
    }

    /// Runs the head on frames `[start, start+len)` of the kept layers. Returns the activated
    /// outputs `[n, out_dim−1, H, W]` and the confidence `[n, H, W]`, both f32.
    pub fn forward(
        &self,
        layers: &std::collections::BTreeMap<usize, Tensor>,
        (patch_h, patch_w): (usize, usize),
        frames: (usize, usize),
        mut trace: Option<&mut DptTrace>,
    ) -> Result<(Tensor, Tensor)> {
        let (start, len) = frames;
        let (hh, ww) = (patch_h * self.patch, patch_w * self.patch);
        let aspect = ww as f64 / hh as f64;
        let mut pyramid = Vec::with_capacity(4);
        for (k, layer) in self.layers.iter().enumerate() {
            let tokens = layers
                .get(layer)
                .ok_or_else(|| candle_core::Error::Msg(format!("layer {layer} was not kept")))?;
            let x = tokens
                .narrow(0, start, len)?
                .narrow(1, self.patch_start, patch_h * patch_w)?;
            let x = self.norm.forward(&x)?;
            let dim = x.dim(2)?;
            let x = x.permute((0, 2, 1))?.reshape((len, dim, patch_h, patch_w))?;
            let x = Self::add_position_embedding(&self.projects[k].forward(&x)?, aspect)?;
            let x = match k {
                0 => self.up4.forward(&x)?,
                1 => self.up2.forward(&x)?,
                2 => x,
                _ => self.down2.forward(&x)?,
            };
            if let Some(t) = trace.as_deref_mut() {
                t.resized.push(x.to_dtype(DType::F32)?);
            }
            pyramid.push(x);
        }
        let rn: Vec<Tensor> = pyramid
            .iter()
            .zip(&self.layer_rn)
            .map(|(x, conv)| conv.forward(x))
            .collect::<Result<_>>()?;
        drop(pyramid);
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        let r4 = self.refine[3].forward(&rn[3], None, size(&rn[2])?)?;
        let r3 = self.refine[2].forward(&r4, Some(&rn[2]), size(&rn[1])?)?;
        let r2 = self.refine[1].forward(&r3, Some(&rn[1]), size(&rn[0])?)?;
        let (h1, w1) = size(&rn[0])?;
        let r1 = self.refine[0].forward(&r2, Some(&rn[0]), (2 * h1, 2 * w1))?;
        if let Some(t) = trace.as_deref_mut() {
            t.refined = [&r4, &r3, &r2, &r1]
                .iter()
                .map(|x| x.to_dtype(DType::F32))
                .collect::<Result<_>>()?;
        }
        drop((r4, r3, r2, rn));
        let out = self.output_conv1.forward(&r1)?;
        if let Some(t) = trace.as_deref_mut() {
            t.output_conv1 = Some(out.to_dtype(DType::F32)?);
        }
        let out = Self::add_position_embedding(&bilinear_align_corners(&out, (hh, ww))?, aspect)?;
        let out = self
            .output_conv2b
            .forward(&self.output_conv2a.forward(&out.to_dtype(DType::F32)?)?.relu()?)?;
        if let Some(t) = trace {
            t.output_conv2 = Some(out.clone());
        }
        let channels = out.dim(1)?;
        let values = out.narrow(1, 0, channels - 1)?;
        let values = match self.activation {
            HeadActivation::Exp => values.exp()?,
            HeadActivation::InverseLog => (values.sign()? * (values.abs()?.exp()? - 1.0)?)?,
        };
        let conf = (out.narrow(1, channels - 1, 1)?.squeeze(1)?.exp()? + 1.0)?;
        Ok((values, conf))
    }
}
