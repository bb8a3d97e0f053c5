//! VGGT-1B feed-forward reconstruction (Wang et al. 2025) in candle, memory-lean as in VGGT-X:
//! cameras, depth with confidence and world points for a set of images.
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! use nvs::vggt::{Vggt, VggtConfig, VggtDtype};
//! let model = Vggt::load("model.safetensors".as_ref(), VggtConfig::vggt_1b(), VggtDtype::Bf16)?;
//! let images = vec![image::open("a.jpg")?, image::open("b.jpg")?];
//! let prediction = model.predict(&images)?;
//! let camera = prediction.frames[0].camera; // world-to-camera, intrinsics at a.jpg's size
//! let cloud = prediction.point_cloud(prediction.confidence_quantile(0.5), None);
//! # let _ = (camera, cloud); Ok(()) }
//! ```
//!
//! Pipeline: images resized with the long side 518 and the other side a multiple of 14 (PIL
//! bicubic, no crop) → ImageNet normalisation → DINOv2-L/14 + 4 registers → 24 frame/global
//! attention pairs → camera head (4 refinements) and two DPT heads (depth, points).
//! Frame 0 defines the world frame. Memory: DINO and frame attention run `frame_chunk` frames at a
//! time, global attention in query blocks, only the layers the heads read are kept, and the heads
//! run `head_chunk` frames at a time.

mod aggregator;
mod camera_head;
pub mod config;
pub(crate) mod cpu_kernels;
mod cpu_products;
mod dpt;
mod layers;
pub mod pose;
pub mod resample;
pub mod weights;

#[cfg(test)]
mod parity_tests;

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use glam::Vec3;

use crate::camera::Camera;
use crate::point_cloud::PointCloud;
pub use aggregator::Aggregated;
pub use config::VggtConfig;
use layers::Weights;

/// Compute precision. `Bf16` stores the matrices of the transformer, camera trunk and DPT heads in
/// bf16 and multiplies in bf16; LayerNorm, RoPE, softmax, the residual stream, the pose embedding,
/// the last MLP layer of the camera head and the last DPT convolutions stay f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VggtDtype {
    #[serde(alias = "F32")]
    F32,
    #[serde(alias = "Bf16")]
    Bf16,
}

impl VggtDtype {
    fn dtype(self) -> DType {
        match self {
            VggtDtype::F32 => DType::F32,
            VggtDtype::Bf16 => DType::BF16,
        }
    }

    /// `f32` or `bf16`.
    pub fn name(self) -> &'static str {
        self.dtype().as_str()
    }

    /// Bytes per element of the heavy layers' weights.
    pub fn bytes(self) -> u64 {
        self.dtype().size_in_bytes() as u64
    }
}

/// Raw model outputs for `S` frames at the model resolution `H×W`, all f32.
pub struct VggtOutput {
    /// `[S, 9]`: `[t(3), q_xyzw(4), fov_h, fov_w]` of the last camera iteration.
    pub pose_enc: Tensor,
    /// Every camera iteration's `[S, 9]`.
    pub pose_enc_list: Vec<Tensor>,
    /// `[S, H, W]`.
    pub depth: Tensor,
    pub depth_conf: Tensor,
    /// `[S, H, W, 3]` in the world (frame 0) coordinates; `None` when the point head was not run
    /// ([`VggtOptions::point_head`]).
    pub world_points: Option<Tensor>,
    pub world_points_conf: Option<Tensor>,
    /// Wall-clock seconds of each part of the pass.
    pub seconds: StageSeconds,
}

/// Wall-clock seconds of a forward pass's parts.
#[derive(Clone, Copy, Debug, Default)]
pub struct StageSeconds {
    pub aggregator: f64,
    pub camera_head: f64,
    pub depth_head: f64,
    /// `None` when the point head was not run.
    pub point_head: Option<f64>,
}

impl std::fmt::Display for StageSeconds {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "aggregator {:.1} s, camera head {:.1} s, depth head {:.1} s",
            self.aggregator, self.camera_head, self.depth_head
        )?;
        if let Some(point_head) = self.point_head {
            write!(f, ", point head {point_head:.1} s")?;
        }
        Ok(())
    }
}

/// One image's prediction.
#[derive(Clone, Debug)]
pub struct VggtFrame {
    /// World-to-camera pose with intrinsics scaled to the ORIGINAL image size.
    pub camera: Camera,
    /// The same camera at the model resolution (that of `depth` and `world_points`).
    pub model_camera: Camera,
    pub pose_encoding: [f32; 9],
    /// Row-major `model_height × model_width`.
    pub depth: Vec<f32>,
    pub depth_confidence: Vec<f32>,
    /// The point head's map (empty when it was not run).
    pub world_points: Vec<[f32; 3]>,
    pub world_points_confidence: Vec<f32>,
    /// The resized input image's colours, row-major at the model resolution.
    pub colors: Vec<[u8; 3]>,
}

/// Predictions for a set of images (frame 0 defines the world frame; scale is VGGT's unit mean
/// distance).
#[derive(Clone, Debug)]
pub struct VggtPrediction {
    pub model_width: usize,
    pub model_height: usize,
    pub frames: Vec<VggtFrame>,
}

/// Model input made by [`Vggt::preprocess`].
pub struct Preprocessed {
    /// `[S, 3, height, width]` in [0, 1].
    pub images: Tensor,
    pub width: usize,
    pub height: usize,
    /// Per image, the resized colours (row-major, 8-bit).
    pub colors: Vec<Vec<[u8; 3]>>,
}

/// The model resolution VGGT-X uses for an image of `width × height`: long side 518, the other side
/// rounded (half to even, as Python's `round`) to a multiple of 14.
pub fn model_size(width: u32, height: u32, long_side: usize, patch: usize) -> (usize, usize) {
    let (w, h) = (width as f64, height as f64);
    let round14 = |x: f64| (((x / patch as f64).round_ties_even()) as usize).max(1) * patch;
    if width >= height {
        (long_side, round14(h * long_side as f64 / w))
    } else {
        (round14(w * long_side as f64 / h), long_side)
    }
}

/// Resizes an RGB image to `width × height` with PIL's antialiased bicubic filter, as f32 `[3, H, W]`
/// in [0, 1] (not quantised to 8 bits).
pub fn resize_image(image: &image::RgbImage, width: usize, height: usize) -> Vec<f32> {
    let (w0, h0) = (image.width() as usize, image.height() as usize);
    let data: Vec<f64> = image.as_raw().iter().map(|&b| b as f64 / 255.0).collect();
    let hwc = resample::resize_hwc(&data, h0, w0, 3, height, width);
    let mut chw = vec![0f32; 3 * height * width];
    for (i, px) in hwc.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * height * width + i] = px[c].clamp(0.0, 1.0) as f32;
        }
    }
    chw
}

/// Tuning of memory against speed; the defaults keep the peak small without slowing the CPU path.
#[derive(Clone, Copy, Debug)]
pub struct VggtOptions {
    /// Frames per DINO / frame-attention call.
    pub frame_chunk: usize,
    /// Frames per DPT-head call.
    pub head_chunk: usize,
    /// Long side of the model input in `predict` (VGGT-X: 518, the training resolution).
    pub long_side: usize,
    /// Whether to run the point head. The pipeline unprojects depth instead (as VGGT-X and the VGGT
    /// README do), so it leaves the head out: one DPT head fewer per frame.
    pub point_head: bool,
}

impl Default for VggtOptions {
    fn default() -> Self {
        VggtOptions {
            frame_chunk: 8,
            head_chunk: 1,
            long_side: 518,
            point_head: true,
        }
    }
}

/// The first CUDA GPU when the crate is built with the `cuda` feature and one is present, else the CPU.
fn compute_device() -> Device {
    Device::cuda_if_available(0).unwrap_or(Device::Cpu)
}

pub struct Vggt {
    config: VggtConfig,
    dtype: VggtDtype,
    device: Device,
    options: VggtOptions,
    aggregator: aggregator::Aggregator,
    camera_head: camera_head::CameraHead,
    depth_head: dpt::DptHead,
    point_head: dpt::DptHead,
}

impl Vggt {
    /// Loads a checkpoint (`model.safetensors` of VGGT-1B, f32, f16 or bf16), memory-mapped, after
    /// checking every tensor name and shape against `config`.
    pub fn load(path: &Path, config: VggtConfig, dtype: VggtDtype) -> Result<Vggt> {
        config.validate()?;
        let st = weights::open_checked(path, &config)?;
        let device = compute_device();
        let vb = weights::var_builder_from_file(st, &device);
        Self::build(vb, config, dtype, device)
            .with_context(|| format!("loading VGGT weights from {}", path.display()))
    }

    /// The architecture with random weights generated in memory (benchmarks; outputs meaningless).
    pub fn random(config: VggtConfig, dtype: VggtDtype) -> Result<Vggt> {
        config.validate()?;
        let device = compute_device();
        Self::build(weights::var_builder_random(&device), config, dtype, device)
    }

    fn build(
        vb: candle_nn::VarBuilder<'_>,
        config: VggtConfig,
        dtype: VggtDtype,
        device: Device,
    ) -> Result<Vggt> {
        let w = Weights {
            vb,
            heavy: dtype.dtype(),
        };
        Ok(Vggt {
            aggregator: aggregator::Aggregator::load(&w.pp("aggregator"), &config)?,
            camera_head: camera_head::CameraHead::load(&w.pp("camera_head"), &config)?,
            depth_head: dpt::DptHead::load(&w.pp("depth_head"), &config, 2, dpt::HeadActivation::Exp)?,
            point_head: dpt::DptHead::load(&w.pp("point_head"), &config, 4, dpt::HeadActivation::InverseLog)?,
            config,
            dtype,
            device,
            options: VggtOptions::default(),
        })
    }

    pub fn with_options(mut self, options: VggtOptions) -> Vggt {
        self.options = options;
        self
    }

    pub fn config(&self) -> &VggtConfig {
        &self.config
    }

    pub fn dtype(&self) -> VggtDtype {
        self.dtype
    }

    /// The AA iterations the heads read: the DPT layers and the last one (camera head).
    fn kept_layers(&self) -> Vec<usize> {
        let mut keep = self.config.dpt_layers.to_vec();
        keep.push(self.config.depth - 1);
        keep.sort_unstable();
        keep.dedup();
        keep
    }

    /// Runs the network on `[S, 3, H, W]` images in [0, 1] (H, W multiples of the patch size).
    pub fn forward(&self, images: &Tensor) -> Result<VggtOutput> {
        self.forward_with_progress(images, &indicatif::ProgressBar::hidden())
    }

    fn forward_with_progress(
        &self,
        images: &Tensor,
        progress: &indicatif::ProgressBar,
    ) -> Result<VggtOutput> {
        let (s, c, h, w) = images.dims4().context("VGGT input must be [S, 3, H, W]")?;
        let p = self.config.patch_size;
        if c != 3 || h % p != 0 || w % p != 0 || s == 0 {
            bail!("VGGT input {s}×{c}×{h}×{w}: need S ≥ 1 RGB images with sides multiples of {p}");
        }
        let images = images.to_device(&self.device)?.to_dtype(DType::F32)?;
        let _heap_reuse = self.device.is_cpu().then(cpu_products::HeapReuse::begin);
        // Seconds since the last call, once the device has finished what was queued.
        let mut lap = {
            let mut last = Instant::now();
            move |device: &Device| -> Result<f64> {
                device.synchronize()?;
                let now = Instant::now();
                Ok(std::mem::replace(&mut last, now).elapsed().as_secs_f64())
            }
        };
        let agg =
            self.aggregator
                .forward(&images, &self.kept_layers(), self.options.frame_chunk, progress)?;
        let mut seconds = StageSeconds {
            aggregator: lap(&self.device)?,
            ..StageSeconds::default()
        };
        let last = agg
            .layers
            .get(&(self.config.depth - 1))
            .context("last layer not kept")?;
        let camera_tokens = last.narrow(1, 0, 1)?.squeeze(1)?;
        let pose_enc_list = self.camera_head.forward(&camera_tokens)?;
        let pose_enc = pose_enc_list.last().context("no camera iterations")?.clone();
        seconds.camera_head = lap(&self.device)?;
        let (depth, depth_conf) = self.run_head(&self.depth_head, &agg, s, progress)?;
        seconds.depth_head = lap(&self.device)?;
        let points = if self.options.point_head {
            let (points, conf) = self.run_head(&self.point_head, &agg, s, progress)?;
            let points = points.permute((0, 2, 3, 1))?.contiguous()?;
            seconds.point_head = Some(lap(&self.device)?);
            Some((points, conf))
        } else {
            None
        };
        cpu_products::release_scratch();
        let (world_points, world_points_conf) = points.unzip();
        Ok(VggtOutput {
            pose_enc,
            pose_enc_list,
            depth: depth.squeeze(1)?,
            depth_conf,
            world_points,
            world_points_conf,
            seconds,
        })
    }

    fn run_head(
        &self,
        head: &dpt::DptHead,
        agg: &Aggregated,
        s: usize,
        progress: &indicatif::ProgressBar,
    ) -> Result<(Tensor, Tensor)> {
        let mut values = Vec::new();
        let mut confs = Vec::new();
        let chunk = self.options.head_chunk.max(1);
        for start in (0..s).step_by(chunk) {
            let len = chunk.min(s - start);
            let (v, c) = head.forward(&agg.layers, (agg.patch_h, agg.patch_w), (start, len), None)?;
            values.push(v);
            confs.push(c);
        }
        progress.inc(1);
        Ok((Tensor::cat(&values, 0)?, Tensor::cat(&confs, 0)?))
    }

    /// Resizes the images as VGGT-X does (size from the first image, applied to all).
    pub fn preprocess(&self, images: &[image::DynamicImage]) -> Result<Preprocessed> {
        let first = images.first().context("VGGT needs at least one image")?;
        let (width, height) = model_size(
            first.width(),
            first.height(),
            self.options.long_side,
            self.config.patch_size,
        );
        let (images, colors) = self.preprocess_at(images, width, height)?;
        Ok(Preprocessed {
            images,
            width,
            height,
            colors,
        })
    }

    fn preprocess_at(
        &self,
        images: &[image::DynamicImage],
        w: usize,
        h: usize,
    ) -> Result<(Tensor, Vec<Vec<[u8; 3]>>)> {
        let mut data = Vec::with_capacity(images.len() * 3 * h * w);
        let mut colors = Vec::with_capacity(images.len());
        for image in images {
            let chw = resize_image(&image.to_rgb8(), w, h);
            let plane = h * w;
            colors.push(
                (0..plane)
                    .map(|i| [0, 1, 2].map(|c| (chw[c * plane + i] * 255.0).round().clamp(0.0, 255.0) as u8))
                    .collect(),
            );
            data.extend_from_slice(&chw);
        }
        Ok((
            Tensor::from_vec(data, (images.len(), 3, h, w), &self.device)?,
            colors,
        ))
    }

    /// Cameras, depth and points for `images` in one pass (all frames attend to each other).
    pub fn predict(&self, images: &[image::DynamicImage]) -> Result<VggtPrediction> {
        let first = images.first().context("VGGT needs at least one image")?;
        let (w, h) = model_size(
            first.width(),
            first.height(),
            self.options.long_side,
            self.config.patch_size,
        );
        self.predict_at(images, w, h)
    }

    /// Like [`Vggt::predict`], but more than `chunk_size` images are processed in chunks of
    /// `chunk_size` that share `overlap` images with the previous chunk; each chunk is brought into
    /// the first chunk's frame by the Sim(3) (Umeyama) that best maps the shared cameras' centres
    /// and depth points onto the previous chunk's. `overlap` must be at least 1 and below `chunk_size`.
    pub fn predict_chunked(
        &self,
        images: &[image::DynamicImage],
        chunk_size: usize,
        overlap: usize,
    ) -> Result<VggtPrediction> {
        let first = images.first().context("VGGT needs at least one image")?;
        let (w, h) = model_size(
            first.width(),
            first.height(),
            self.options.long_side,
            self.config.patch_size,
        );
        if images.len() <= chunk_size {
            return self.predict_at(images, w, h);
        }
        if overlap == 0 || overlap >= chunk_size {
            bail!(
                "VGGT chunks of {chunk_size} images need an overlap between 1 and {}, got {overlap}",
                chunk_size - 1
            );
        }
        let mut merged = self.predict_at(&images[..chunk_size], w, h)?;
        let mut next = chunk_size - overlap;
        while merged.frames.len() < images.len() {
            let end = (next + chunk_size).min(images.len());
            let mut chunk = self.predict_at(&images[next..end], w, h)?;
            let shared = merged.frames.len() - next;
            let sim = align_chunk(&merged.frames[next..], &chunk.frames[..shared], w).with_context(|| {
                format!("cannot align VGGT chunk of images {next}..{end} to the previous one")
            })?;
            for frame in chunk.frames.drain(..).skip(shared) {
                merged.frames.push(apply_similarity(frame, &sim));
            }
            next = end.saturating_sub(overlap).max(next + 1);
        }
        Ok(merged)
    }

    fn predict_at(&self, images: &[image::DynamicImage], w: usize, h: usize) -> Result<VggtPrediction> {
        let start = Instant::now();
        let (tensor, colors) = self.preprocess_at(images, w, h)?;
        let progress = crate::io::progress::bar(
            (self.config.depth + 2 + usize::from(self.options.point_head)) as u64,
            "vggt {bar:30} {pos}/{len} [{elapsed}<{eta}]",
        );
        let out = self.forward_with_progress(&tensor, &progress)?;
        progress.finish_and_clear();
        let prediction = output_to_prediction(&out, images, w, h, colors)?;
        if !progress.is_hidden() {
            crate::errln!(
                "vggt: {} images at {w}×{h} ({:?}) in {:.1} s ({})",
                images.len(),
                self.dtype,
                start.elapsed().as_secs_f64(),
                out.seconds
            );
        }
        Ok(prediction)
    }
}

/// Pixels sampled per shared frame for the chunk alignment (a regular grid, confident pixels only).
const ALIGN_GRID: usize = 16;

/// The Sim(3) taking `chunk`'s world onto `reference`'s, from the same images' camera centres and
/// depth points (pixels on a grid whose depth confidence is at least the frame's median in both).
fn align_chunk(
    reference: &[VggtFrame],
    chunk: &[VggtFrame],
    w: usize,
) -> Result<crate::geometry::umeyama::Similarity3> {
    use nalgebra::Vector3;
    let to_na = |v: Vec3| Vector3::new(v.x as f64, v.y as f64, v.z as f64);
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for (a, b) in reference.iter().zip(chunk) {
        src.push(to_na(b.model_camera.centre()));
        dst.push(to_na(a.model_camera.centre()));
        let median = |f: &VggtFrame| {
            let mut c = f.depth_confidence.clone();
            let k = c.len() / 2;
            *c.select_nth_unstable_by(k, f32::total_cmp).1
        };
        let (ma, mb) = (median(a), median(b));
        let h = a.depth.len() / w;
        for v in (h / (2 * ALIGN_GRID)..h).step_by((h / ALIGN_GRID).max(1)) {
            for u in (w / (2 * ALIGN_GRID)..w).step_by((w / ALIGN_GRID).max(1)) {
                let i = v * w + u;
                let ok = |f: &VggtFrame, m: f32| {
                    f.depth_confidence[i] >= m && f.depth[i].is_finite() && f.depth[i] > 0.0
                };
                if ok(a, ma) && ok(b, mb) {
                    src.push(to_na(pose::unproject_pixel(&b.model_camera, u, v, b.depth[i])));
                    dst.push(to_na(pose::unproject_pixel(&a.model_camera, u, v, a.depth[i])));
                }
            }
        }
    }
    crate::geometry::umeyama::umeyama(&src, &dst, true).with_context(|| {
        format!(
            "degenerate correspondences ({} points from {} shared images)",
            src.len(),
            chunk.len()
        )
    })
}

/// Moves a frame's camera, depth and points by the world similarity `x ↦ s·R·x + t`.
fn apply_similarity(mut frame: VggtFrame, sim: &crate::geometry::umeyama::Similarity3) -> VggtFrame {
    let r = sim.rotation;
    let rot = glam::Mat3::from_cols_array(&[
        r[(0, 0)] as f32,
        r[(1, 0)] as f32,
        r[(2, 0)] as f32,
        r[(0, 1)] as f32,
        r[(1, 1)] as f32,
        r[(2, 1)] as f32,
        r[(0, 2)] as f32,
        r[(1, 2)] as f32,
        r[(2, 2)] as f32,
    ]);
    let t = Vec3::new(
        sim.translation.x as f32,
        sim.translation.y as f32,
        sim.translation.z as f32,
    );
    let s = sim.scale as f32;
    // Camera coordinates scale by s: p_cam' = R_c·Rᵀ·(x' − t) + s·t_c.
    for cam in [&mut frame.camera, &mut frame.model_camera] {
        let rc = cam.rotation * rot.transpose();
        cam.translation = s * cam.translation - rc * t;
        cam.rotation = rc;
    }
    frame.depth.iter_mut().for_each(|d| *d *= s);
    for p in &mut frame.world_points {
        *p = (s * (rot * Vec3::from_array(*p)) + t).to_array();
    }
    frame
}

fn output_to_prediction(
    out: &VggtOutput,
    images: &[image::DynamicImage],
    w: usize,
    h: usize,
    colors: Vec<Vec<[u8; 3]>>,
) -> Result<VggtPrediction> {
    let pose: Vec<Vec<f32>> = out.pose_enc.to_vec2()?;
    let depth = out
        .depth
        .to_dtype(DType::F32)?
        .flatten_from(1)?
        .to_vec2::<f32>()?;
    let depth_conf = out.depth_conf.flatten_from(1)?.to_vec2::<f32>()?;
    let rows = |t: &Option<Tensor>| -> Result<Vec<Vec<f32>>> {
        Ok(match t {
            Some(t) => t.flatten_from(1)?.to_vec2::<f32>()?,
            None => vec![Vec::new(); images.len()],
        })
    };
    let (points, points_conf) = (rows(&out.world_points)?, rows(&out.world_points_conf)?);
    let frames = images
        .iter()
        .zip(colors)
        .enumerate()
        .map(|(i, (image, colors))| {
            let enc: [f32; 9] = pose[i].clone().try_into().expect("9 values");
            let model_camera = pose::pose_encoding_to_camera(&enc, h, w);
            VggtFrame {
                camera: model_camera.scaled(image.width(), image.height()),
                model_camera,
                pose_encoding: enc,
                depth: depth[i].clone(),
                depth_confidence: depth_conf[i].clone(),
                world_points: points[i].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
                world_points_confidence: points_conf[i].clone(),
                colors,
            }
        })
        .collect();
    Ok(VggtPrediction {
        model_width: w,
        model_height: h,
        frames,
    })
}

impl VggtPrediction {
    /// The `q`-quantile (0..1) of the depth confidence over all pixels of all frames.
    pub fn confidence_quantile(&self, q: f64) -> f32 {
        let mut all: Vec<f32> = self
            .frames
            .iter()
            .flat_map(|f| f.depth_confidence.iter().copied())
            .collect();
        if all.is_empty() {
            return 0.0;
        }
        let k = ((all.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
        *all.select_nth_unstable_by(k, f32::total_cmp).1
    }

    /// Points from each frame's depth unprojected through its predicted camera (as the VGGT README
    /// recommends over the point head), keeping pixels with depth confidence ≥ `min_confidence`
    /// and finite positive depth; at most `max_points`, taken evenly over the kept pixels.
    pub fn point_cloud(&self, min_confidence: f32, max_points: Option<usize>) -> PointCloud {
        let w = self.model_width;
        let mut kept: Vec<(usize, usize)> = Vec::new();
        for (f, frame) in self.frames.iter().enumerate() {
            for (i, (&d, &c)) in frame.depth.iter().zip(&frame.depth_confidence).enumerate() {
                if c >= min_confidence && d.is_finite() && d > 0.0 {
                    kept.push((f, i));
                }
            }
        }
        let step = match max_points {
            Some(m) if m > 0 && kept.len() > m => kept.len() as f64 / m as f64,
            _ => 1.0,
        };
        let count = (kept.len() as f64 / step).floor() as usize;
        let mut cloud = PointCloud::default();
        for n in 0..count {
            let (f, i) = kept[(n as f64 * step) as usize];
            let frame = &self.frames[f];
            cloud
                .positions
                .push(pose::unproject_pixel(&frame.model_camera, i % w, i / w, frame.depth[i]).to_array());
            cloud.colors.push(frame.colors[i]);
        }
        cloud
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::umeyama::Similarity3;

    fn frame(enc: [f32; 9], w: usize, h: usize, seed: f32) -> VggtFrame {
        let model_camera = pose::pose_encoding_to_camera(&enc, h, w);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| 2.0 + (i as f32 * 0.37 + seed).sin() * 0.5)
            .collect();
        let world_points = (0..w * h)
            .map(|i| pose::unproject_pixel(&model_camera, i % w, i / w, depth[i]).to_array())
            .collect();
        VggtFrame {
            camera: model_camera.scaled(2 * w as u32, 2 * h as u32),
            model_camera,
            pose_encoding: enc,
            depth,
            depth_confidence: vec![2.0; w * h],
            world_points,
            world_points_confidence: vec![2.0; w * h],
            colors: vec![[0, 0, 0]; w * h],
        }
    }

    #[test]
    fn vggt_chunk_alignment_recovers_a_known_similarity() {
        let (w, h) = (40, 30);
        let reference = vec![
            frame([0.1, -0.2, 0.3, 0.1, 0.2, -0.1, 0.9, 1.1, 1.3], w, h, 0.0),
            frame([0.5, 0.1, -0.2, -0.2, 0.1, 0.05, 0.95, 1.0, 1.2], w, h, 1.0),
        ];
        let rotation = nalgebra::Rotation3::from_euler_angles(0.3, -0.5, 0.8).into_inner();
        let sim = Similarity3 {
            scale: 1.7,
            rotation,
            translation: nalgebra::Vector3::new(0.4, -1.0, 2.0),
        };
        let moved: Vec<VggtFrame> = reference
            .iter()
            .cloned()
            .map(|f| apply_similarity(f, &sim))
            .collect();
        // The moved frame is self-consistent: its depth unprojects onto its moved world points.
        let i = 17 * w + 11;
        let p = pose::unproject_pixel(&moved[1].model_camera, 11, 17, moved[1].depth[i]);
        assert!((p - Vec3::from_array(moved[1].world_points[i])).length() < 1e-4);
        let back = align_chunk(&reference, &moved, w).unwrap();
        assert!((back.scale * sim.scale - 1.0).abs() < 1e-4, "{}", back.scale);
        for (a, b) in reference
            .iter()
            .zip(moved.into_iter().map(|f| apply_similarity(f, &back)))
        {
            assert!(a.model_camera.rotation.abs_diff_eq(b.model_camera.rotation, 1e-4));
            assert!(
                a.model_camera
                    .translation
                    .abs_diff_eq(b.model_camera.translation, 1e-3)
            );
            assert!(a.camera.translation.abs_diff_eq(b.camera.translation, 1e-3));
            assert!(a.depth.iter().zip(&b.depth).all(|(x, y)| (x - y).abs() < 1e-4));
        }
    }
}
