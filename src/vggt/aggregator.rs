//! The VGGT aggregator: a DINOv2 ViT with registers as patch embedding, then alternating frame and
//! global attention blocks with qk-norm and 2D RoPE. Only the intermediates the heads read are kept.

use std::collections::BTreeMap;

use candle_core::{DType, Result, Tensor};

use super::config::VggtConfig;
use super::layers::{Block, LayerNorm, Linear, Rope2d, Weights};
use super::resample;

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// DINOv2 ViT/14 with register tokens, returning the normalised patch tokens.
pub(crate) struct Dino {
    patch: usize,
    grid: usize,
    dim: usize,
    /// Conv 14×14 stride 14 as a matrix `[dim, 3·14·14]`.
    proj: Linear,
    cls_token: Tensor,
    /// `[1 + grid², dim]` (cls first), f64 on the host for the antialiased bicubic resize.
    pos_embed: Vec<f64>,
    register_tokens: Tensor,
    pub(crate) blocks: Vec<Block>,
    norm: LayerNorm,
}

impl Dino {
    pub fn load(w: &Weights, c: &VggtConfig) -> Result<Dino> {
        let d = c.dino_dim;
        let p = c.patch_size;
        let grid = c.img_size / p;
        let proj_weight = w
            .heavy(&[d, 3, p, p], "patch_embed.proj.weight")?
            .reshape((d, 3 * p * p))?;
        let proj_bias = w.heavy(&[d], "patch_embed.proj.bias")?;
        let proj = Linear::new(proj_weight, Some(proj_bias));
        let pos = w.small(&[1, 1 + grid * grid, d], "pos_embed")?;
        let pos_embed = pos.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let blocks = (0..c.dino_depth)
            .map(|i| {
                Block::load(
                    &w.pp(format!("blocks.{i}")),
                    d,
                    c.dino_heads,
                    c.mlp_ratio,
                    false,
                    1e-6,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Dino {
            patch: p,
            grid,
            dim: d,
            proj,
            cls_token: w.small(&[1, 1, d], "cls_token")?,
            pos_embed,
            register_tokens: w.small(&[1, c.dino_registers, d], "register_tokens")?,
            blocks,
            norm: LayerNorm::load(&w.pp("norm"), d, 1e-6)?,
        })
    }

    /// The position embedding for a `h×w` patch grid, `[1, 1 + h·w, dim]` f32: the stored 37×37 grid
    /// resampled with antialiased bicubic (a = −0.5); returned unchanged for the square 37×37 grid.
    pub fn position_embedding(&self, h: usize, w: usize) -> Result<Tensor> {
        let d = self.dim;
        let dev = self.cls_token.device();
        let mut out: Vec<f32> = self.pos_embed[..d].iter().map(|&x| x as f32).collect();
        if h == self.grid && w == self.grid {
            out.extend(self.pos_embed[d..].iter().map(|&x| x as f32));
        } else {
            let patches = resample::resize_hwc(&self.pos_embed[d..], self.grid, self.grid, d, h, w);
            out.extend(patches.iter().map(|&x| x as f32));
        }
        Tensor::from_vec(out, (1, 1 + h * w, d), dev)
    }

    /// Conv patch embedding: `[S, 3, H, W]` → `[S, h·w, dim]` (f32).
    pub fn patchify(&self, images: &Tensor) -> Result<Tensor> {
        let (s, c, hh, ww) = images.dims4()?;
        let p = self.patch;
        let (h, w) = (hh / p, ww / p);
        let patches = images
            .reshape(vec![s, c, h, p, w, p])?
            .permute(vec![0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((s, h * w, c * p * p))?;
        self.proj.forward(&patches)?.to_dtype(DType::F32)
    }

    /// `[cls, registers, patches + pos]` tokens for a chunk of frames.
    pub fn prepare_tokens(&self, images: &Tensor) -> Result<Tensor> {
        let (s, _, hh, ww) = images.dims4()?;
        let (h, w) = (hh / self.patch, ww / self.patch);
        let x = self.patchify(images)?;
        let cls = self.cls_token.broadcast_as((s, 1, self.dim))?;
        let x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.position_embedding(h, w)?)?;
        let regs = self
            .register_tokens
            .broadcast_as((s, self.register_tokens.dim(1)?, self.dim))?;
        Tensor::cat(&[&x.narrow(1, 0, 1)?, &regs, &x.narrow(1, 1, h * w)?], 1)
    }

    /// Normalised patch tokens `[S, h·w, dim]` f32 for ImageNet-normalised images.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut x = self.prepare_tokens(images)?;
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        let start = 1 + self.register_tokens.dim(1)?;
        let n = x.dim(1)? - start;
        self.norm.forward(&x)?.narrow(1, start, n)
    }
}

/// Aggregator outputs kept for the heads: `concat(frame_i, global_i)` as `[S, P, 2C]` for each kept
/// AA iteration `i`, in the compute dtype.
pub struct Aggregated {
    pub layers: BTreeMap<usize, Tensor>,
    pub patch_h: usize,
    pub patch_w: usize,
}

pub(crate) struct Aggregator {
    config: VggtConfig,
    dino: Dino,
    camera_token: Tensor,
    register_token: Tensor,
    pub(crate) frame_blocks: Vec<Block>,
    global_blocks: Vec<Block>,
    heavy: DType,
}

impl Aggregator {
    pub fn load(w: &Weights, c: &VggtConfig) -> Result<Aggregator> {
        let e = c.embed_dim;
        let blocks = |kind: &str| {
            (0..c.depth)
                .map(|i| {
                    Block::load(
                        &w.pp(format!("{kind}.{i}")),
                        e,
                        c.num_heads,
                        c.mlp_ratio,
                        true,
                        1e-5,
                    )
                })
                .collect::<Result<Vec<_>>>()
        };
        Ok(Aggregator {
            config: c.clone(),
            dino: Dino::load(&w.pp("patch_embed"), c)?,
            camera_token: w.small(&[1, 2, 1, e], "camera_token")?,
            register_token: w.small(&[1, 2, c.aggregator_registers, e], "register_token")?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            heavy: w.heavy,
        })
    }

    #[cfg(test)]
    pub fn dino(&self) -> &Dino {
        &self.dino
    }

    /// `(x - mean) / std` per channel on `[S, 3, H, W]` images in [0, 1].
    pub fn normalize(&self, images: &Tensor) -> Result<Tensor> {
        let dev = images.device();
        let mean = Tensor::from_slice(&IMAGENET_MEAN, (1, 3, 1, 1), dev)?;
        let std = Tensor::from_slice(&IMAGENET_STD, (1, 3, 1, 1), dev)?;
        images
            .to_dtype(DType::F32)?
            .broadcast_sub(&mean)?
            .broadcast_div(&std)
    }

    /// RoPE positions of one frame: special tokens at (0, 0), patches at (row + 1, col + 1).
    pub fn positions(&self, h: usize, w: usize) -> Vec<(u32, u32)> {
        let mut pos = vec![(0, 0); self.config.patch_start()];
        for y in 0..h {
            for x in 0..w {
                pos.push((y as u32 + 1, x as u32 + 1));
            }
        }
        pos
    }

    /// Input tokens of frame block 0, `[S, P, C]`: camera, registers (index 0 for frame 0, index 1
    /// for the others), then DINO patch tokens (computed `chunk` frames at a time).
    pub fn tokens(&self, images: &Tensor, chunk: usize) -> Result<Tensor> {
        let s = images.dim(0)?;
        let normalized = self.normalize(images)?;
        let mut patch_tokens = Vec::new();
        for start in (0..s).step_by(chunk.max(1)) {
            let n = chunk.max(1).min(s - start);
            patch_tokens.push(self.dino.forward(&normalized.narrow(0, start, n)?)?);
        }
        let patches = Tensor::cat(&patch_tokens, 0)?;
        let e = self.config.embed_dim;
        let special = |t: &Tensor| -> Result<Tensor> {
            let n = t.dim(2)?;
            let first = t.narrow(1, 0, 1)?.reshape((1, n, e))?;
            if s == 1 {
                return Ok(first);
            }
            let others = t
                .narrow(1, 1, 1)?
                .reshape((1, n, e))?
                .broadcast_as((s - 1, n, e))?;
            Tensor::cat(&[&first, &others], 0)
        };
        Tensor::cat(
            &[
                &special(&self.camera_token)?,
                &special(&self.register_token)?,
                &patches,
            ],
            1,
        )
    }

    /// Runs the alternating attention and keeps the AA iterations in `keep`.
    pub fn forward(
        &self,
        images: &Tensor,
        keep: &[usize],
        chunk: usize,
        progress: &indicatif::ProgressBar,
    ) -> Result<Aggregated> {
        let (s, _, hh, ww) = images.dims4()?;
        let p = self.config.patch_size;
        let (h, w) = (hh / p, ww / p);
        let mut tokens = self.tokens(images, chunk)?;
        progress.inc(1);
        let n = tokens.dim(1)?;
        let e = self.config.embed_dim;
        let head_dim = e / self.config.num_heads;
        let frame_pos = self.positions(h, w);
        let dev = images.device();
        let frame_rope = Rope2d::new(&frame_pos, head_dim, self.config.rope_freq, dev)?;
        let all_pos: Vec<(u32, u32)> = (0..s).flat_map(|_| frame_pos.iter().copied()).collect();
        let global_rope = Rope2d::new(&all_pos, head_dim, self.config.rope_freq, dev)?;
        let mut layers = BTreeMap::new();
        for i in 0..self.config.depth {
            let mut out = Vec::new();
            for start in (0..s).step_by(chunk.max(1)) {
                let len = chunk.max(1).min(s - start);
                out.push(self.frame_blocks[i].forward(&tokens.narrow(0, start, len)?, Some(&frame_rope))?);
            }
            tokens = Tensor::cat(&out, 0)?;
            drop(out);
            let frame_out = keep.contains(&i).then(|| tokens.clone());
            tokens = self.global_blocks[i]
                .forward(&tokens.reshape((1, s * n, e))?, Some(&global_rope))?
                .reshape((s, n, e))?;
            if let Some(frame_out) = frame_out {
                layers.insert(i, Tensor::cat(&[&frame_out, &tokens], 2)?.to_dtype(self.heavy)?);
            }
            progress.inc(1);
        }
        Ok(Aggregated {
            layers,
            patch_h: h,
            patch_w: w,
        })
    }
}
