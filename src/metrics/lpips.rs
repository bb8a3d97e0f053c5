//! LPIPS v0.1 (Zhang et al. 2018, the `lpips` package 0.1.4) with the AlexNet and the VGG16 trunk, on
//! candle's CPU backend.
//!
//! Semantics of `lpips.LPIPS(net, version="0.1")`: inputs in [−1, 1]; scaling layer
//! `(x − shift) / scale`; the trunk's ReLU outputs at five depths; each unit-normalised over channels
//! (`f / (‖f‖ + 1e-10)`); squared difference; the learned 1×1 linear layer (no bias); spatial mean; sum
//! over the five layers. The linear layers are the package's shipped `weights/v0.1/{alex,vgg}.pth`
//! (BSD-2-Clause, see `lpips_weights/LICENSE`), embedded here. The trunk weights are torchvision's
//! ImageNet checkpoints, read from where PyTorch users already have them (never downloaded).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use image::Rgb32FImage;

const LIN_ALEX: &[u8] = include_bytes!("lpips_weights/lpips_lin_alex.safetensors");
const LIN_VGG: &[u8] = include_bytes!("lpips_weights/lpips_lin_vgg.safetensors");
const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
const SCALE: [f32; 3] = [0.458, 0.448, 0.450];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LpipsNet {
    Alex,
    Vgg,
}

/// One stage of the trunk: an optional max-pool, then convolutions each followed by ReLU; its last
/// ReLU output is one LPIPS layer. `(torchvision index, stride, padding)` per convolution.
struct Stage {
    pool: Option<(usize, usize)>,
    convs: &'static [(usize, usize, usize)],
}

const ALEX_STAGES: [Stage; 5] = [
    Stage {
        pool: None,
        convs: &[(0, 4, 2)],
    },
    Stage {
        pool: Some((3, 2)),
        convs: &[(3, 1, 2)],
    },
    Stage {
        pool: Some((3, 2)),
        convs: &[(6, 1, 1)],
    },
    Stage {
        pool: None,
        convs: &[(8, 1, 1)],
    },
    Stage {
        pool: None,
        convs: &[(10, 1, 1)],
    },
];

const VGG_STAGES: [Stage; 5] = [
    Stage {
        pool: None,
        convs: &[(0, 1, 1), (2, 1, 1)],
    },
    Stage {
        pool: Some((2, 2)),
        convs: &[(5, 1, 1), (7, 1, 1)],
    },
    Stage {
        pool: Some((2, 2)),
        convs: &[(10, 1, 1), (12, 1, 1), (14, 1, 1)],
    },
    Stage {
        pool: Some((2, 2)),
        convs: &[(17, 1, 1), (19, 1, 1), (21, 1, 1)],
    },
    Stage {
        pool: Some((2, 2)),
        convs: &[(24, 1, 1), (26, 1, 1), (28, 1, 1)],
    },
];

impl LpipsNet {
    fn stages(self) -> &'static [Stage; 5] {
        match self {
            LpipsNet::Alex => &ALEX_STAGES,
            LpipsNet::Vgg => &VGG_STAGES,
        }
    }

    /// torchvision's checkpoint file name for the trunk.
    pub fn checkpoint_name(self) -> &'static str {
        match self {
            LpipsNet::Alex => "alexnet-owt-7be5be79.pth",
            LpipsNet::Vgg => "vgg16-397923af.pth",
        }
    }

    /// The smallest image side on which every tap of the trunk exists (AlexNet's two 3×3 max-pools after
    /// its stride-4 convolution; VGG's four 2×2 ones before relu5_3): LPIPS is undefined below it, in the
    /// lpips package too.
    pub fn min_side(self) -> u32 {
        match self {
            LpipsNet::Alex => 31,
            LpipsNet::Vgg => 16,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            LpipsNet::Alex => "alex",
            LpipsNet::Vgg => "vgg",
        }
    }
}

/// PyTorch's hub checkpoint folder: `$TORCH_HOME/hub/checkpoints`, else
/// `$XDG_CACHE_HOME/torch/hub/checkpoints`, else `~/.cache/torch/hub/checkpoints`.
pub fn torch_checkpoint_dir() -> Option<PathBuf> {
    use super::lpips_trunks::{cache_home, env_dir};
    let torch_home = env_dir("TORCH_HOME").or_else(|| cache_home().map(|c| c.join("torch")))?;
    Some(torch_home.join("hub/checkpoints"))
}

struct Conv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

/// A stage's optional max-pool `(kernel, stride)` and its convolutions, in order.
struct LoadedStage {
    pool: Option<(usize, usize)>,
    convs: Vec<Conv>,
}

pub struct Lpips {
    net: LpipsNet,
    stages: Vec<LoadedStage>,
    /// `[1, C, 1, 1]` per layer.
    lins: Vec<Tensor>,
    shift: Tensor,
    scale: Tensor,
    device: Device,
}

impl std::fmt::Debug for Lpips {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Lpips({})", self.net.name())
    }
}

fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    if is_safetensors {
        candle_core::safetensors::load(path, device)
            .with_context(|| format!("cannot read {} as safetensors", path.display()))
    } else {
        let tensors = candle_core::pickle::read_all(path)
            .with_context(|| format!("cannot read {} as a PyTorch checkpoint", path.display()))?;
        tensors
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_device(device)?)))
            .collect()
    }
}

fn linear_layers(net: LpipsNet, device: &Device) -> Result<Vec<Tensor>> {
    let bytes = match net {
        LpipsNet::Alex => LIN_ALEX,
        LpipsNet::Vgg => LIN_VGG,
    };
    let tensors = candle_core::safetensors::load_buffer(bytes, device)?;
    (0..5)
        .map(|k| {
            let key = format!("lin{k}.model.1.weight");
            Ok(tensors
                .get(&key)
                .with_context(|| format!("embedded LPIPS weights lack {key}"))?
                .to_dtype(DType::F32)?)
        })
        .collect()
}

impl Lpips {
    /// Loads the trunk from `trunk_path` (a torchvision `.pth` state dict or a `.safetensors` with
    /// torchvision's `features.N.{weight,bias}` names), else from nvs's cache (what `nvs weights lpips`
    /// writes, [`super::lpips_trunks`]), else from torchvision's file in [`torch_checkpoint_dir`]. Errors
    /// say which file is missing or wrong and how to set it up: LPIPS is then unavailable.
    pub fn load(net: LpipsNet, trunk_path: Option<&Path>) -> Result<Lpips> {
        let path = match trunk_path {
            Some(p) => p.to_path_buf(),
            None => {
                let cached =
                    super::lpips_trunks::cache_dir().map(|c| super::lpips_trunks::trunk_file(&c, net));
                let torch = torch_checkpoint_dir().map(|d| d.join(net.checkpoint_name()));
                match (cached, torch) {
                    (Some(c), _) if c.is_file() => c,
                    (_, Some(t)) if t.is_file() => t,
                    (cached, _) => bail!(
                        "LPIPS-{} needs the ImageNet {} trunk, and neither {} nor torchvision's {} is there; set \
                         it up once with: {}",
                        net.name(),
                        net.name(),
                        cached
                            .map(|c| c.display().to_string())
                            .unwrap_or_else(|| "nvs's cache".into()),
                        net.checkpoint_name(),
                        super::lpips_trunks::SETUP_COMMAND
                    ),
                }
            }
        };
        if !path.is_file() {
            bail!(
                "LPIPS-{} needs the ImageNet {} trunk (torchvision's {}, or what `nvs weights lpips` writes), and \
                 {} does not exist",
                net.name(),
                net.name(),
                net.checkpoint_name(),
                path.display()
            );
        }
        let device = Device::Cpu;
        let tensors = read_tensors(&path, &device)?;
        let lins = linear_layers(net, &device)?;
        let mut stages = Vec::new();
        for (layer, stage) in net.stages().iter().enumerate() {
            let mut convs = Vec::new();
            for &(index, stride, padding) in stage.convs {
                let get = |what: &str| -> Result<Tensor> {
                    let key = format!("features.{index}.{what}");
                    let t = tensors.get(&key).with_context(|| {
                        format!(
                            "{} is not a torchvision {} checkpoint: it has no `{key}`",
                            path.display(),
                            net.name()
                        )
                    })?;
                    Ok(t.to_dtype(DType::F32)?)
                };
                let weight = get("weight")?;
                let bias = get("bias")?;
                let out_channels = weight.dims()[0];
                anyhow::ensure!(
                    weight.rank() == 4 && bias.dims() == [out_channels],
                    "{}: features.{index} has weight {:?} and bias {:?}, not a convolution",
                    path.display(),
                    weight.dims(),
                    bias.dims()
                );
                convs.push(Conv {
                    weight,
                    bias: bias.reshape((1, out_channels, 1, 1))?,
                    stride,
                    padding,
                });
            }
            let channels = convs.last().map(|c| c.weight.dims()[0]).unwrap_or(0);
            anyhow::ensure!(
                lins[layer].dims() == [1, channels, 1, 1],
                "{}: layer {layer} has {channels} channels but the LPIPS linear layer expects {:?}",
                path.display(),
                lins[layer].dims()
            );
            stages.push(LoadedStage {
                pool: stage.pool,
                convs,
            });
        }
        let shift = Tensor::from_slice(&SHIFT, (1, 3, 1, 1), &device)?;
        let scale = Tensor::from_slice(&SCALE, (1, 3, 1, 1), &device)?;
        Ok(Lpips {
            net,
            stages,
            lins,
            shift,
            scale,
            device,
        })
    }

    pub fn net(&self) -> LpipsNet {
        self.net
    }

    /// The five trunk ReLU outputs (before unit normalisation) of `x`, NCHW in [−1, 1].
    pub fn features(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut h = x.broadcast_sub(&self.shift)?.broadcast_div(&self.scale)?;
        let mut taps = Vec::with_capacity(5);
        for stage in &self.stages {
            if let Some((k, s)) = stage.pool {
                h = h.max_pool2d_with_stride((k, k), (s, s))?;
            }
            for conv in &stage.convs {
                h = conv2d_im2col(&h, conv)?.broadcast_add(&conv.bias)?.relu()?;
            }
            taps.push(h.clone());
        }
        Ok(taps)
    }

    /// Per-layer spatially averaged terms `[layer][n]` for NCHW batches in [−1, 1]; the distance is
    /// their sum over layers.
    pub fn per_layer(&self, in0: &Tensor, in1: &Tensor) -> Result<Vec<Vec<f64>>> {
        anyhow::ensure!(
            in0.dims() == in1.dims() && in0.rank() == 4 && in0.dims()[1] == 3,
            "LPIPS needs two [N, 3, H, W] batches of the same shape, got {:?} and {:?}",
            in0.dims(),
            in1.dims()
        );
        let f0 = self.features(in0)?;
        let f1 = self.features(in1)?;
        let mut out = Vec::with_capacity(5);
        for ((a, b), lin) in f0.iter().zip(&f1).zip(&self.lins) {
            let d = (unit_normalise(a)? - unit_normalise(b)?)?.sqr()?;
            let weighted = d.broadcast_mul(lin)?.sum_keepdim(1)?;
            let term = weighted.mean(3)?.mean(2)?.flatten_all()?;
            out.push(term.to_dtype(DType::F64)?.to_vec1::<f64>()?);
        }
        Ok(out)
    }

    /// Distances for NCHW batches in [−1, 1], one per batch item.
    pub fn distance_tensors(&self, in0: &Tensor, in1: &Tensor) -> Result<Vec<f64>> {
        let layers = self.per_layer(in0, in1)?;
        Ok((0..layers[0].len())
            .map(|n| layers.iter().map(|l| l[n]).sum())
            .collect())
    }

    /// LPIPS between two RGB images in [0, 1] (mapped to [−1, 1], as `normalize=True` does).
    pub fn distance(&self, a: &Rgb32FImage, b: &Rgb32FImage) -> Result<f64> {
        anyhow::ensure!(
            a.dimensions() == b.dimensions(),
            "LPIPS needs images of the same size ({:?} vs {:?})",
            a.dimensions(),
            b.dimensions()
        );
        let ta = image_to_tensor(a, &self.device)?;
        let tb = image_to_tensor(b, &self.device)?;
        Ok(self.distance_tensors(&ta, &tb)?[0])
    }
}

/// Convolution as im2col + one matrix product per block of output rows: candle's CPU `conv2d` is a
/// direct loop several times slower than its matmul. Blocks keep the column matrix under ~128 MiB.
fn conv2d_im2col(x: &Tensor, conv: &Conv) -> Result<Tensor> {
    use rayon::prelude::*;
    let (n, c, h, w) = x.dims4()?;
    let (cout, cin, kh, kw) = conv.weight.dims4()?;
    anyhow::ensure!(cin == c, "convolution expects {cin} input channels, got {c}");
    let (s, p) = (conv.stride, conv.padding);
    anyhow::ensure!(
        h + 2 * p >= kh && w + 2 * p >= kw,
        "image {w}x{h} is too small for a {kw}x{kh} kernel"
    );
    let (ho, wo) = ((h + 2 * p - kh) / s + 1, (w + 2 * p - kw) / s + 1);
    let k = c * kh * kw;
    let weight = conv.weight.reshape((cout, k))?;
    let data = x.flatten_all()?.to_vec1::<f32>()?;
    let rows_per_block = ((32 << 20) / (k * wo)).max(1);
    let mut images = Vec::with_capacity(n);
    for image in data.chunks(c * h * w) {
        let mut blocks = Vec::new();
        for y0 in (0..ho).step_by(rows_per_block) {
            let y1 = (y0 + rows_per_block).min(ho);
            let cols_n = (y1 - y0) * wo;
            let mut cols = vec![0f32; k * cols_n];
            cols.par_chunks_mut(cols_n).enumerate().for_each(|(row, dst)| {
                let (ci, i, j) = (row / (kh * kw), (row / kw) % kh, row % kw);
                let plane = &image[ci * h * w..(ci + 1) * h * w];
                for oy in y0..y1 {
                    let iy = (oy * s + i) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let src = &plane[iy as usize * w..(iy as usize + 1) * w];
                    let out = &mut dst[(oy - y0) * wo..(oy - y0 + 1) * wo];
                    for (ox, o) in out.iter_mut().enumerate() {
                        let ix = (ox * s + j) as isize - p as isize;
                        if ix >= 0 && ix < w as isize {
                            *o = src[ix as usize];
                        }
                    }
                }
            });
            let cols = Tensor::from_vec(cols, (k, cols_n), x.device())?;
            blocks.push(weight.matmul(&cols)?);
        }
        images.push(Tensor::cat(&blocks, 1)?.reshape((1, cout, ho, wo))?);
    }
    Ok(Tensor::cat(&images, 0)?)
}

fn unit_normalise(f: &Tensor) -> candle_core::Result<Tensor> {
    let norm = f.sqr()?.sum_keepdim(1)?.sqrt()?;
    f.broadcast_div(&(norm + 1e-10)?)
}

/// `[1, 3, H, W]` in [−1, 1] from an RGB image in [0, 1].
pub fn image_to_tensor(img: &Rgb32FImage, device: &Device) -> Result<Tensor> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let hwc = Tensor::from_slice(img.as_raw(), (h, w, 3), device)?;
    Ok(hwc
        .permute((2, 0, 1))?
        .contiguous()?
        .affine(2.0, -1.0)?
        .unsqueeze(0)?)
}
