//! Weight sources: a memory-mapped `model.safetensors` checked key by key against the config, or
//! random weights generated on demand (for benchmarks of the full-size architecture without a file).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;

use super::config::VggtConfig;

/// Opens `path` memory-mapped and checks that every tensor `config` needs is there with the right
/// shape and a float dtype; extra tensors (e.g. `track_head.*`) are ignored. The error names the file
/// and the first missing or mis-shaped tensor.
pub fn open_checked(path: &Path, config: &VggtConfig) -> Result<MmapedSafetensors> {
    let st = open_mapped(path)?;
    let stored: HashMap<String, (Vec<usize>, safetensors::Dtype)> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, (view.shape().to_vec(), view.dtype())))
        .collect();
    for (name, shape) in config.expected_tensors() {
        match stored.get(&name) {
            None => bail!(
                "{}: missing tensor {name} (shape {shape:?}); the file holds {} tensors and is not a VGGT model of this config",
                path.display(),
                stored.len()
            ),
            Some((got, _)) if *got != shape => {
                bail!(
                    "{}: tensor {name} has shape {got:?}, expected {shape:?}",
                    path.display()
                )
            }
            Some((_, dtype))
                if !matches!(
                    dtype,
                    safetensors::Dtype::F32 | safetensors::Dtype::F16 | safetensors::Dtype::BF16
                ) =>
            {
                bail!(
                    "{}: tensor {name} has dtype {dtype:?}; only F32, F16 and BF16 are supported",
                    path.display()
                )
            }
            Some(_) => {}
        }
    }
    Ok(st)
}

/// The weights file at `path`, memory-mapped, or an error naming it.
fn open_mapped(path: &Path) -> Result<MmapedSafetensors> {
    if !path.is_file() {
        bail!(
            "VGGT weights {} not found (expected the VGGT-1B model.safetensors)",
            path.display()
        );
    }
    // SAFETY: the file is mapped read-only; as with any mmap, it must not be truncated while in use.
    let st = unsafe { MmapedSafetensors::new(path) }
        .with_context(|| format!("{} is not a readable safetensors file", path.display()))?;
    Ok(st)
}

/// The name and shape of every tensor in the safetensors file at `path`, read from its header (the
/// file is memory-mapped; the tensors' data is not read).
pub fn tensor_shapes(path: &Path) -> Result<HashMap<String, Vec<usize>>> {
    let st = open_mapped(path)?;
    Ok(st
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, view.shape().to_vec()))
        .collect())
}

/// Random weights shaped like a real checkpoint, generated when the model asks for them: LayerNorm
/// weights 1, biases and LayerScale small, matrices uniform with variance `1/(3·fan_in)`. Values are
/// not meaningful; this only exercises the architecture's cost.
pub struct RandomWeights;

impl candle_nn::var_builder::SimpleBackend for RandomWeights {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let dims = shape.dims();
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let is_norm = name.contains("norm") && dims.len() == 1;
        let t = if is_norm && leaf == "weight" {
            Tensor::ones(shape, DType::F32, dev)?
        } else if leaf == "gamma" {
            (Tensor::ones(shape, DType::F32, dev)? * 0.1)?
        } else if dims.len() == 1
            || leaf.ends_with("token")
            || leaf.ends_with("tokens")
            || leaf == "pos_embed"
        {
            Tensor::rand(-0.02f32, 0.02, shape, dev)?
        } else {
            let fan_in: usize = dims[1..].iter().product::<usize>().max(1);
            let bound = (1.0 / fan_in as f64).sqrt() as f32;
            Tensor::rand(-bound, bound, shape, dev)?
        };
        t.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random weights need a shape for {name}")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// A VarBuilder over a checked safetensors file.
pub fn var_builder_from_file(st: MmapedSafetensors, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(st), DType::F32, device.clone())
}

/// A VarBuilder over [`RandomWeights`].
pub fn var_builder_random(device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(RandomWeights), DType::F32, device.clone())
}
