//! The camera head: the camera token of the last AA iteration, refined over 4 adaLN-modulated
//! trunk passes into the 9-value pose encoding `[t(3), q_xyzw(4), fov_h, fov_w]`.

use candle_core::{D, DType, Result, Tensor};

use super::config::VggtConfig;
use super::layers::{Block, LayerNorm, Linear, Mlp, Weights};

pub(crate) struct CameraHead {
    token_norm: LayerNorm,
    trunk: Vec<Block>,
    trunk_norm: LayerNorm,
    adaln_norm: LayerNorm,
    empty_pose_tokens: Tensor,
    embed_pose: Linear,
    modulation: Linear,
    pose_branch: Mlp,
    iterations: usize,
}

impl CameraHead {
    pub fn load(w: &Weights, c: &VggtConfig) -> Result<CameraHead> {
        let dim = 2 * c.embed_dim;
        // VGGT-X keeps the pose embedding, the empty tokens and the last MLP layer in f32.
        let w32 = w.f32();
        let fc1 = Linear::load(&w.pp("pose_branch.fc1"), dim, dim / 2, true)?;
        let fc2 = Linear::load(&w32.pp("pose_branch.fc2"), dim / 2, 9, true)?;
        Ok(CameraHead {
            token_norm: LayerNorm::load(&w.pp("token_norm"), dim, 1e-5)?,
            trunk: (0..c.camera_trunk_depth)
                .map(|i| {
                    Block::load(
                        &w.pp(format!("trunk.{i}")),
                        dim,
                        c.camera_heads,
                        c.mlp_ratio,
                        false,
                        1e-5,
                    )
                })
                .collect::<Result<Vec<_>>>()?,
            trunk_norm: LayerNorm::load(&w.pp("trunk_norm"), dim, 1e-5)?,
            adaln_norm: LayerNorm::no_affine(dim, 1e-6, w.device())?,
            empty_pose_tokens: w.small(&[1, 1, 9], "empty_pose_tokens")?,
            embed_pose: Linear::load(&w32.pp("embed_pose"), 9, dim, true)?,
            modulation: Linear::load(&w.pp("poseLN_modulation.1"), dim, 3 * dim, true)?,
            pose_branch: Mlp { fc1, fc2 },
            iterations: c.camera_iterations,
        })
    }

    /// `camera_tokens`: `[S, 2C]`. Returns the activated pose encoding `[S, 9]` after each iteration.
    pub fn forward(&self, camera_tokens: &Tensor) -> Result<Vec<Tensor>> {
        let (s, dim) = camera_tokens.dims2()?;
        let tokens = self.token_norm.forward(&camera_tokens.reshape((1, s, dim))?)?;
        let normed = self.adaln_norm.forward(&tokens)?;
        let mut raw: Option<Tensor> = None;
        let mut outputs = Vec::with_capacity(self.iterations);
        for _ in 0..self.iterations {
            let input = match &raw {
                None => self.empty_pose_tokens.broadcast_as((1, s, 9))?.contiguous()?,
                Some(r) => r.clone(),
            };
            let e = self.embed_pose.forward(&input)?.to_dtype(DType::F32)?;
            let m = self
                .modulation
                .forward(&candle_nn::ops::silu(&e)?)?
                .to_dtype(DType::F32)?;
            let shift = m.narrow(D::Minus1, 0, dim)?;
            let scale = m.narrow(D::Minus1, dim, dim)?;
            let gate = m.narrow(D::Minus1, 2 * dim, dim)?;
            let modulated = ((gate * ((&normed * (scale + 1.0)?)? + shift)?)? + &tokens)?;
            let mut x = modulated;
            for block in &self.trunk {
                x = block.forward(&x, None)?;
            }
            let delta = self
                .pose_branch
                .forward(&self.trunk_norm.forward(&x)?)?
                .to_dtype(DType::F32)?;
            let next = match raw {
                None => delta,
                Some(r) => (r + delta)?,
            };
            let activated = Tensor::cat(
                &[
                    next.narrow(D::Minus1, 0, 7)?,
                    next.narrow(D::Minus1, 7, 2)?.relu()?,
                ],
                D::Minus1,
            )?;
            outputs.push(activated.reshape((s, 9))?);
            raw = Some(next);
        }
        Ok(outputs)
    }
}
