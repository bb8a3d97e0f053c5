//! Sizes of a VGGT model: the published VGGT-1B and the tiny random-weight fixture model, the sizes
//! a weights file's tensor shapes imply, plus the list of every tensor name and shape such a model's
//! state dict must hold (track head excluded).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// The sizes that define a VGGT model. Everything else (eps values, activations, token layout,
/// RoPE base 100, 4 camera iterations) is fixed by the architecture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VggtConfig {
    /// Patch size of the DINO patch embedding (14).
    pub patch_size: usize,
    /// Side of the square image the stored DINO position embedding was made for (518 → 37×37 grid).
    pub img_size: usize,
    /// DINO width, depth, heads and register count (ViT-L/14 + 4 registers: 1024, 24, 16, 4).
    pub dino_dim: usize,
    pub dino_depth: usize,
    pub dino_heads: usize,
    pub dino_registers: usize,
    /// Alternating-attention width, number of frame/global block pairs and heads (1024, 24, 16).
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// Register tokens of the aggregator (4), so patch tokens start at `1 + aggregator_registers`.
    pub aggregator_registers: usize,
    pub mlp_ratio: usize,
    pub rope_freq: f64,
    /// Camera head trunk depth and heads (4, 16); its width is `2·embed_dim`.
    pub camera_trunk_depth: usize,
    pub camera_heads: usize,
    pub camera_iterations: usize,
    /// DPT heads: fusion width, per-layer projection widths and which AA iterations they read.
    pub dpt_features: usize,
    pub dpt_out_channels: [usize; 4],
    pub dpt_layers: [usize; 4],
}

/// Where the architecture of a weights file is read from, in the order of [`VggtConfig::for_weights`].
#[derive(Clone, Debug, PartialEq)]
pub enum ArchitectureSource {
    /// `--vggt-config FILE`.
    Given(PathBuf),
    /// The `config.json` beside the weights.
    Beside(PathBuf),
    /// No config: the sizes the weights' own tensor shapes imply ([`VggtConfig::from_tensor_shapes`]),
    /// VGGT-1B's for the published file.
    Shapes(PathBuf),
}

impl ArchitectureSource {
    pub fn of(weights: &Path, config: Option<&Path>) -> ArchitectureSource {
        let beside = weights.with_file_name("config.json");
        match config {
            Some(path) => ArchitectureSource::Given(path.to_path_buf()),
            None if beside.is_file() => ArchitectureSource::Beside(beside),
            None => ArchitectureSource::Shapes(weights.to_path_buf()),
        }
    }

    pub fn read(&self) -> Result<VggtConfig> {
        match self {
            ArchitectureSource::Given(path) | ArchitectureSource::Beside(path) => {
                VggtConfig::from_json_file(path)
            }
            ArchitectureSource::Shapes(path) => {
                VggtConfig::from_tensor_shapes(&super::weights::tensor_shapes(path)?)
                    .with_context(|| format!("the architecture of {}", path.display()))
            }
        }
    }
}

impl std::fmt::Display for ArchitectureSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ArchitectureSource::Given(path) => write!(f, "the architecture of {}", path.display()),
            ArchitectureSource::Beside(path) => {
                write!(f, "the architecture of {} beside them", path.display())
            }
            ArchitectureSource::Shapes(path) => {
                write!(
                    f,
                    "the architecture the tensor shapes of {} imply",
                    path.display()
                )
            }
        }
    }
}

impl VggtConfig {
    /// The published VGGT-1B (`facebook/VGGT-1B`).
    pub fn vggt_1b() -> VggtConfig {
        VggtConfig {
            patch_size: 14,
            img_size: 518,
            dino_dim: 1024,
            dino_depth: 24,
            dino_heads: 16,
            dino_registers: 4,
            embed_dim: 1024,
            depth: 24,
            num_heads: 16,
            aggregator_registers: 4,
            mlp_ratio: 4,
            rope_freq: 100.0,
            camera_trunk_depth: 4,
            camera_heads: 16,
            camera_iterations: 4,
            dpt_features: 256,
            dpt_out_channels: [256, 512, 1024, 1024],
            dpt_layers: [4, 11, 17, 23],
        }
    }

    /// The architecture of the weights at `weights`: the config file `config` when given
    /// (`--vggt-config`), else the `config.json` beside the weights (the Hugging Face layout), else the
    /// sizes the file's tensor shapes imply. Loading the weights then checks every tensor's name and
    /// shape against it, naming the first tensor that differs.
    pub fn for_weights(weights: &Path, config: Option<&Path>) -> Result<VggtConfig> {
        ArchitectureSource::of(weights, config).read()
    }

    /// The architecture in a few words, for the log.
    pub fn summary(&self) -> String {
        if *self == Self::vggt_1b() {
            return "VGGT-1B".into();
        }
        format!(
            "width {}, {} frame/global layer pairs of {} heads, DINO of {} blocks, {}-px patches",
            self.embed_dim, self.depth, self.num_heads, self.dino_depth, self.patch_size
        )
    }

    /// Elements of all the weights this architecture loads.
    pub fn parameter_count(&self) -> u64 {
        self.expected_tensors()
            .iter()
            .map(|(_, shape)| shape.iter().product::<usize>() as u64)
            .sum()
    }

    /// A config file: the reference's full JSON ([`VggtConfig::from_reference_json`], recognised by its
    /// `aggregator` section) or the `config.json` Hugging Face's `PyTorchModelHubMixin` writes beside
    /// `model.safetensors` (VGGT's constructor arguments `img_size`, `patch_size`, `embed_dim` and the
    /// `enable_*` switches, the rest of the architecture being VGGT-1B's).
    pub fn from_json_file(path: &Path) -> Result<VggtConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the VGGT config {}", path.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("the VGGT config {} is not valid JSON", path.display()))?;
        let parsed = if value.get("aggregator").is_some() {
            Self::from_reference_json(&text)
        } else {
            Self::from_hub_json(&value)
        };
        parsed.with_context(|| format!("the VGGT config {}", path.display()))
    }

    /// VGGT-1B with the constructor arguments of a Hugging Face `config.json`.
    fn from_hub_json(value: &serde_json::Value) -> Result<VggtConfig> {
        let object = value.as_object().context("not a JSON object")?;
        let mut config = Self::vggt_1b();
        for (key, v) in object {
            let size = || -> Result<usize> {
                v.as_u64()
                    .map(|x| x as usize)
                    .with_context(|| format!("field {key} = {v} is not a non-negative integer"))
            };
            match key.as_str() {
                "img_size" => config.img_size = size()?,
                "patch_size" => config.patch_size = size()?,
                "embed_dim" => {
                    config.embed_dim = size()?;
                    config.dino_dim = config.embed_dim;
                }
                "enable_camera" | "enable_depth" | "enable_point" => {
                    if v.as_bool() != Some(true) {
                        bail!("{key} is {v}: the port loads the camera, depth and point heads");
                    }
                }
                // The track head's tensors are not loaded.
                "enable_track" => {}
                _ => bail!(
                    "unknown field {key}: expected VGGT's constructor arguments (img_size, patch_size,                      embed_dim, enable_camera, enable_point, enable_depth, enable_track) or the reference's                      full config (with an `aggregator` section)"
                ),
            }
        }
        config.validate()?;
        Ok(config)
    }

    /// Reads a config in the layout of the PyTorch reference's JSON (as in `vggt_tiny_config.json`:
    /// `embed_dim`, `aggregator{…}`, `patch_embed_dino{…}`, `camera_head{…}`, `depth_head{…}`).
    pub fn from_reference_json(text: &str) -> Result<VggtConfig> {
        let v: serde_json::Value = serde_json::from_str(text).context("config is not valid JSON")?;
        let num = |path: &[&str]| -> Result<f64> {
            let mut node = &v;
            for key in path {
                node = node
                    .get(key)
                    .with_context(|| format!("config has no field {}", path.join(".")))?;
            }
            node.as_f64()
                .with_context(|| format!("config field {} is not a number", path.join(".")))
        };
        let int = |path: &[&str]| -> Result<usize> {
            let x = num(path)?;
            if x < 0.0 || x.fract() != 0.0 {
                bail!(
                    "config field {} = {x} is not a non-negative integer",
                    path.join(".")
                );
            }
            Ok(x as usize)
        };
        let four = |path: &[&str]| -> Result<[usize; 4]> {
            let mut node = &v;
            for key in path {
                node = node
                    .get(key)
                    .with_context(|| format!("config has no field {}", path.join(".")))?;
            }
            let list: Vec<usize> = serde_json::from_value(node.clone())
                .with_context(|| format!("config field {} is not a list of integers", path.join(".")))?;
            list.try_into().map_err(|l: Vec<usize>| {
                anyhow::anyhow!("config field {} has {} entries, not 4", path.join("."), l.len())
            })
        };
        let config = VggtConfig {
            patch_size: int(&["patch_size"])?,
            img_size: int(&["img_size"])?,
            dino_dim: int(&["patch_embed_dino", "embed_dim"])?,
            dino_depth: int(&["patch_embed_dino", "depth"])?,
            dino_heads: int(&["patch_embed_dino", "num_heads"])?,
            dino_registers: int(&["patch_embed_dino", "num_register_tokens"])?,
            embed_dim: int(&["embed_dim"])?,
            depth: int(&["aggregator", "depth"])?,
            num_heads: int(&["aggregator", "num_heads"])?,
            aggregator_registers: int(&["aggregator", "num_register_tokens"])?,
            mlp_ratio: int(&["aggregator", "mlp_ratio"])?,
            rope_freq: num(&["aggregator", "rope_freq"])?,
            camera_trunk_depth: int(&["camera_head", "trunk_depth"])?,
            camera_heads: int(&["camera_head", "num_heads"])?,
            camera_iterations: int(&["camera_head", "num_iterations"])?,
            dpt_features: int(&["depth_head", "features"])?,
            dpt_out_channels: four(&["depth_head", "out_channels"])?,
            dpt_layers: four(&["depth_head", "intermediate_layer_idx"])?,
        };
        if four(&["point_head", "out_channels"])? != config.dpt_out_channels
            || four(&["point_head", "intermediate_layer_idx"])? != config.dpt_layers
            || int(&["point_head", "features"])? != config.dpt_features
        {
            bail!("config: point_head and depth_head sizes differ, which this port does not support");
        }
        config.validate()?;
        Ok(config)
    }

    /// The sizes a state dict's tensor shapes fix: patch size, image size, widths, depths, register
    /// counts, the MLP ratio, the aggregator's heads (its q_norm spans one head), the camera trunk's
    /// depth and the DPT widths. What no tensor stores follows VGGT's constructor and VGGT-1B: DINO
    /// heads of the aggregator's head width (ViT-L/14: 64), as many camera-head heads
    /// as aggregator heads, 4 camera iterations, RoPE base 100, and the DPT heads reading aggregator
    /// layers 4, 11, 17 and 23 — which needs 24 layers, so weights of another depth need a config.
    pub fn from_tensor_shapes(shapes: &HashMap<String, Vec<usize>>) -> Result<VggtConfig> {
        let shape = |name: &str| -> Result<&[usize]> {
            shapes
                .get(name)
                .map(Vec::as_slice)
                .with_context(|| format!("no tensor {name}: not a VGGT state dict"))
        };
        let dim = |name: &str, rank: usize, axis: usize| -> Result<usize> {
            let s = shape(name)?;
            if s.len() != rank {
                bail!("tensor {name} has shape {s:?}, expected {rank} dimensions");
            }
            Ok(s[axis])
        };
        let blocks = |prefix: &str| {
            (0..)
                .take_while(|i| shapes.contains_key(&format!("{prefix}.{i}.norm1.weight")))
                .count()
        };
        let pe = "aggregator.patch_embed";
        let proj = shape(&format!("{pe}.patch_embed.proj.weight"))?;
        let [dino_dim, 3, patch_size, p2] = *proj else {
            bail!(
                "tensor {pe}.patch_embed.proj.weight has shape {proj:?}, expected [width, 3, patch, patch]"
            );
        };
        if p2 != patch_size || patch_size == 0 {
            bail!("tensor {pe}.patch_embed.proj.weight has shape {proj:?}: the patch is not square");
        }
        let positions = dim(&format!("{pe}.pos_embed"), 3, 1)?;
        let grid = (positions.saturating_sub(1) as f64).sqrt().round() as usize;
        if grid * grid + 1 != positions {
            bail!("tensor {pe}.pos_embed holds {positions} positions, not 1 + a square grid");
        }
        let embed_dim = dim("aggregator.camera_token", 4, 3)?;
        let head_dim = dim("aggregator.frame_blocks.0.attn.q_norm.weight", 1, 0)?;
        let mlp_hidden = dim("aggregator.frame_blocks.0.mlp.fc1.weight", 2, 0)?;
        let depth = blocks("aggregator.frame_blocks");
        let global_depth = blocks("aggregator.global_blocks");
        if global_depth != depth {
            bail!("{depth} frame-attention blocks but {global_depth} global-attention blocks");
        }
        if head_dim == 0 || !embed_dim.is_multiple_of(head_dim) || !dino_dim.is_multiple_of(head_dim) {
            bail!(
                "head width {head_dim} (aggregator q_norm) does not divide the widths {embed_dim} and {dino_dim}"
            );
        }
        if !mlp_hidden.is_multiple_of(embed_dim) {
            bail!("MLP width {mlp_hidden} is not a multiple of the width {embed_dim}");
        }
        // What no tensor stores is VGGT-1B's, and its DPT layers only fit its depth.
        let vggt_1b = Self::vggt_1b();
        if depth != vggt_1b.depth {
            bail!(
                "the weights have {depth} alternating-attention layers; the layers the DPT heads read are \
                 not stored in the weights, and VGGT's ({:?}) need {}. Give the architecture with a \
                 config.json beside the weights or --vggt-config FILE",
                vggt_1b.dpt_layers,
                vggt_1b.depth
            );
        }
        let mut dpt_out_channels = [0; 4];
        for (k, channels) in dpt_out_channels.iter_mut().enumerate() {
            *channels = dim(&format!("depth_head.projects.{k}.weight"), 4, 0)?;
        }
        let num_heads = embed_dim / head_dim;
        let config = VggtConfig {
            patch_size,
            img_size: grid * patch_size,
            dino_dim,
            dino_depth: blocks(&format!("{pe}.blocks")),
            dino_heads: dino_dim / head_dim,
            dino_registers: dim(&format!("{pe}.register_tokens"), 3, 1)?,
            embed_dim,
            depth,
            num_heads,
            aggregator_registers: dim("aggregator.register_token", 4, 2)?,
            mlp_ratio: mlp_hidden / embed_dim,
            camera_trunk_depth: blocks("camera_head.trunk"),
            camera_heads: num_heads,
            dpt_features: dim("depth_head.scratch.layer1_rn.weight", 4, 0)?,
            dpt_out_channels,
            ..vggt_1b
        };
        config.validate()?;
        Ok(config)
    }

    /// Checks the sizes are consistent (head dims even for RoPE, layer indices in range, …).
    pub fn validate(&self) -> Result<()> {
        if self.embed_dim != self.dino_dim {
            bail!(
                "config: aggregator width {} differs from DINO width {}",
                self.embed_dim,
                self.dino_dim
            );
        }
        if !self.embed_dim.is_multiple_of(self.num_heads)
            || !(self.embed_dim / self.num_heads).is_multiple_of(4)
        {
            bail!(
                "config: head dim {}/{} must be a multiple of 4 for 2D RoPE",
                self.embed_dim,
                self.num_heads
            );
        }
        if !self.dino_dim.is_multiple_of(self.dino_heads)
            || !(2 * self.embed_dim).is_multiple_of(self.camera_heads)
        {
            bail!("config: widths are not divisible by the head counts");
        }
        if self.dpt_layers.iter().any(|&l| l >= self.depth) {
            bail!(
                "config: DPT layers {:?} out of range for depth {}",
                self.dpt_layers,
                self.depth
            );
        }
        if self.patch_size == 0 || !self.img_size.is_multiple_of(self.patch_size) {
            bail!(
                "config: img_size {} is not a multiple of patch_size {}",
                self.img_size,
                self.patch_size
            );
        }
        if !self.dpt_features.is_multiple_of(2) || self.dpt_out_channels.iter().any(|c| !c.is_multiple_of(4))
        {
            bail!("config: DPT widths must be multiples of 4 (sin-cos position embedding)");
        }
        Ok(())
    }

    /// Number of tokens before the patch tokens in each frame: camera + registers.
    pub fn patch_start(&self) -> usize {
        1 + self.aggregator_registers
    }

    /// Every tensor the model reads, `(name, shape)`, in state-dict order (track head excluded).
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut out: Vec<(String, Vec<usize>)> = Vec::new();
        let mut add = |name: String, shape: &[usize]| out.push((name, shape.to_vec()));
        let c = self.embed_dim;
        let d = self.dino_dim;
        let grid = self.img_size / self.patch_size;
        add("aggregator.camera_token".into(), &[1, 2, 1, c]);
        add(
            "aggregator.register_token".into(),
            &[1, 2, self.aggregator_registers, c],
        );
        let pe = "aggregator.patch_embed";
        add(format!("{pe}.cls_token"), &[1, 1, d]);
        add(format!("{pe}.pos_embed"), &[1, 1 + grid * grid, d]);
        add(format!("{pe}.register_tokens"), &[1, self.dino_registers, d]);
        add(format!("{pe}.mask_token"), &[1, d]);
        add(
            format!("{pe}.patch_embed.proj.weight"),
            &[d, 3, self.patch_size, self.patch_size],
        );
        add(format!("{pe}.patch_embed.proj.bias"), &[d]);
        let block = |add: &mut dyn FnMut(String, &[usize]), p: &str, dim: usize, qk: Option<usize>| {
            let hidden = dim * self.mlp_ratio;
            add(format!("{p}.norm1.weight"), &[dim]);
            add(format!("{p}.norm1.bias"), &[dim]);
            add(format!("{p}.attn.qkv.weight"), &[3 * dim, dim]);
            add(format!("{p}.attn.qkv.bias"), &[3 * dim]);
            if let Some(head_dim) = qk {
                for n in ["q_norm", "k_norm"] {
                    add(format!("{p}.attn.{n}.weight"), &[head_dim]);
                    add(format!("{p}.attn.{n}.bias"), &[head_dim]);
                }
            }
            add(format!("{p}.attn.proj.weight"), &[dim, dim]);
            add(format!("{p}.attn.proj.bias"), &[dim]);
            add(format!("{p}.ls1.gamma"), &[dim]);
            add(format!("{p}.norm2.weight"), &[dim]);
            add(format!("{p}.norm2.bias"), &[dim]);
            add(format!("{p}.mlp.fc1.weight"), &[hidden, dim]);
            add(format!("{p}.mlp.fc1.bias"), &[hidden]);
            add(format!("{p}.mlp.fc2.weight"), &[dim, hidden]);
            add(format!("{p}.mlp.fc2.bias"), &[dim]);
            add(format!("{p}.ls2.gamma"), &[dim]);
        };
        for i in 0..self.dino_depth {
            block(&mut add, &format!("{pe}.blocks.{i}"), d, None);
        }
        add(format!("{pe}.norm.weight"), &[d]);
        add(format!("{pe}.norm.bias"), &[d]);
        let head_dim = c / self.num_heads;
        for kind in ["frame_blocks", "global_blocks"] {
            for i in 0..self.depth {
                block(&mut add, &format!("aggregator.{kind}.{i}"), c, Some(head_dim));
            }
        }
        let c2 = 2 * c;
        add("camera_head.empty_pose_tokens".into(), &[1, 1, 9]);
        for i in 0..self.camera_trunk_depth {
            block(&mut add, &format!("camera_head.trunk.{i}"), c2, None);
        }
        for n in ["token_norm", "trunk_norm"] {
            add(format!("camera_head.{n}.weight"), &[c2]);
            add(format!("camera_head.{n}.bias"), &[c2]);
        }
        add("camera_head.embed_pose.weight".into(), &[c2, 9]);
        add("camera_head.embed_pose.bias".into(), &[c2]);
        add("camera_head.poseLN_modulation.1.weight".into(), &[3 * c2, c2]);
        add("camera_head.poseLN_modulation.1.bias".into(), &[3 * c2]);
        add("camera_head.pose_branch.fc1.weight".into(), &[c2 / 2, c2]);
        add("camera_head.pose_branch.fc1.bias".into(), &[c2 / 2]);
        add("camera_head.pose_branch.fc2.weight".into(), &[9, c2 / 2]);
        add("camera_head.pose_branch.fc2.bias".into(), &[9]);
        let f = self.dpt_features;
        let oc = self.dpt_out_channels;
        for (head, out_dim) in [("point_head", 4), ("depth_head", 2)] {
            add(format!("{head}.norm.weight"), &[c2]);
            add(format!("{head}.norm.bias"), &[c2]);
            for (k, &ch) in oc.iter().enumerate() {
                add(format!("{head}.projects.{k}.weight"), &[ch, c2, 1, 1]);
                add(format!("{head}.projects.{k}.bias"), &[ch]);
            }
            for (k, kernel) in [(0, 4), (1, 2), (3, 3)] {
                add(
                    format!("{head}.resize_layers.{k}.weight"),
                    &[oc[k], oc[k], kernel, kernel],
                );
                add(format!("{head}.resize_layers.{k}.bias"), &[oc[k]]);
            }
            for (k, &ch) in oc.iter().enumerate() {
                add(format!("{head}.scratch.layer{}_rn.weight", k + 1), &[f, ch, 3, 3]);
            }
            for r in 1..=4 {
                let p = format!("{head}.scratch.refinenet{r}");
                add(format!("{p}.out_conv.weight"), &[f, f, 1, 1]);
                add(format!("{p}.out_conv.bias"), &[f]);
                let units: &[usize] = if r == 4 { &[2] } else { &[1, 2] };
                for u in units {
                    for conv in ["conv1", "conv2"] {
                        add(format!("{p}.resConfUnit{u}.{conv}.weight"), &[f, f, 3, 3]);
                        add(format!("{p}.resConfUnit{u}.{conv}.bias"), &[f]);
                    }
                }
            }
            add(format!("{head}.scratch.output_conv1.weight"), &[f / 2, f, 3, 3]);
            add(format!("{head}.scratch.output_conv1.bias"), &[f / 2]);
            add(
                format!("{head}.scratch.output_conv2.0.weight"),
                &[32, f / 2, 3, 3],
            );
            add(format!("{head}.scratch.output_conv2.0.bias"), &[32]);
            add(
                format!("{head}.scratch.output_conv2.2.weight"),
                &[out_dim, 32, 1, 1],
            );
            add(format!("{head}.scratch.output_conv2.2.bias"), &[out_dim]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vggt_1b_parameter_count_matches_reference() {
        // 1,190,596,120 elements without the track head (vggt_1b_keys.txt, fixtures README §1.1).
        assert_eq!(VggtConfig::vggt_1b().parameter_count(), 1_190_596_120);
        assert_eq!(VggtConfig::vggt_1b().expected_tensors().len(), 1403);
    }
}
