//! The training loop: one random training view per step, forward and backward on the GPU rasterizer,
//! the GPU loss, the regularisers' gradients, Adam for every group, the MCMC noise, pose refinement, and
//! every 100 steps in the window MCMC relocation and growth. Parameters never leave the GPU during a
//! step; the opacities are read back for the sampling every 100 steps and the 12 camera-gradient floats
//! every step when poses are refined.
//!
//! Random numbers are functions of (seed, step), so a resumed run draws what the straight run draws.

use std::sync::Arc;

use anyhow::{Result, bail, ensure};
use rand::SeedableRng;
use rand::seq::SliceRandom;

use super::adam::{AdamBuffers, AdamKernel, AdamSlot, GroupRates};
use super::checkpoint::Checkpoint;
use super::config::TrainConfig;
use super::init::SceneScale;
use super::loss::TrainingLoss;
use super::mcmc::{FootprintBounds, McmcKernels, RefineReport, noise_seed};
use super::params::{GROUPS, Group, TrainParams};
use super::pose::PoseRefiner;
use super::tiles::TileChooser;
use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::render::rasterizer::{GpuGaussians, GpuGradients, RadiusTracking, Rasterizer, RenderSettings};
use crate::render::{Gaussians, TileSize};
use crate::scene::{PixelMask, Scene, View};

fn step_rng(seed: u64, stream: u64, index: u64) -> rand::rngs::StdRng {
    let mix = |v: u64| {
        let mut z = v.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    rand::rngs::StdRng::seed_from_u64(mix(seed ^ mix(stream ^ mix(index))))
}

/// A training image on the host, 8-bit RGB (the PNG's own precision, a quarter of f32's memory), and
/// the pixels its loss counts.
struct TargetImage {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    mask: Option<PixelMask>,
}

impl TargetImage {
    fn load(view: &View, background: [f32; 3]) -> Result<TargetImage> {
        let img = view.load_rgb(background)?;
        let mask = view.load_mask()?;
        Ok(TargetImage {
            width: img.width(),
            height: img.height(),
            rgb: img
                .as_raw()
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect(),
            mask,
        })
    }

    /// The loss's target layout: RGB f32 `[H][W][3]`.
    fn rgb_f32(&self) -> Vec<f32> {
        self.rgb.iter().map(|&v| f32::from(v) / 255.0).collect()
    }
}

/// GPU views of the parameters for the rasterizer, sharing the buffers.
pub fn gpu_view(params: &TrainParams) -> GpuGaussians {
    let p = &params.params;
    GpuGaussians {
        count: params.count,
        sh_degree: params.sh_degree,
        means: p[Group::Means as usize].clone(),
        log_scales: p[Group::LogScales as usize].clone(),
        quats: p[Group::Quats as usize].clone(),
        raw_opacities: p[Group::RawOpacities as usize].clone(),
        sh: p[Group::Sh as usize].clone(),
    }
}

/// The loss of one image size: the loss, ∂L/∂RGBA and the loss values.
type LossSlot = ((u32, u32), TrainingLoss, wgpu::Buffer, wgpu::Buffer);

/// Tiles a visible splat covers on average past which the trainer warns that its renders are costly
/// (a splat 64 px across covers 16 or more).
pub const TILES_PER_SPLAT_WARNING: f64 = 16.0;

/// The share of a render's intersections from splats above the relocation bound past which the trainer
/// warns: the render then costs more than twice what it would without them.
pub const OVERSIZED_SHARE_WARNING: f64 = 0.5;

/// The shortest image side training accepts: below it a tile and the SSIM window (11 px) see little
/// but border.
pub const MIN_TRAIN_SIDE: u32 = 8;

/// Fails, naming the image, when a training view is smaller than [`MIN_TRAIN_SIDE`].
pub fn check_training_sizes<'v>(views: impl IntoIterator<Item = &'v View>) -> Result<()> {
    if let Some(v) = views
        .into_iter()
        .find(|v| v.camera.width.min(v.camera.height) < MIN_TRAIN_SIDE)
    {
        bail!(
            "training image {} is {}x{} at the loaded size; at least {MIN_TRAIN_SIDE} px a side is needed \
             (use a smaller --downscale or a larger --max-size)",
            v.name,
            v.camera.width,
            v.camera.height
        );
    }
    Ok(())
}

/// The training state of a run.
pub struct Trainer<'a> {
    pub config: TrainConfig,
    pub ctx: &'a GpuContext,
    pub rasterizer: Arc<Rasterizer>,
    pub params: TrainParams,
    pub poses: PoseRefiner,
    /// Steps completed.
    pub step: u64,
    pub scale: SceneScale,
    train_views: Vec<View>,
    test_views: Vec<View>,
    targets: Vec<TargetImage>,
    grads: GpuGradients,
    adam: AdamKernel,
    adam_slots: Vec<AdamSlot>,
    mcmc: McmcKernels,
    losses: Vec<LossSlot>,
    last_loss: Option<f32>,
    /// The largest footprint of the steps since [`Trainer::take_footprint`].
    footprint: Footprint,
    /// What the latest refinement did.
    pub last_refine: Option<RefineReport>,
    /// `config.max_gaussians`, or fewer where the adapter cannot bind that many rows in one buffer.
    pub gaussian_cap: u32,
    /// The tiles of each step (`config.tiles`); its last probe is `tiles.last`.
    pub tiles: TileChooser,
}

/// Bytes per Gaussian of the widest parameter buffer (the SH coefficients).
fn widest_row_bytes(sh_degree: u32) -> u64 {
    GROUPS
        .iter()
        .map(|&g| u64::from(super::params::group_stride(g, sh_degree)) * 4)
        .max()
        .unwrap_or(4)
}

/// The most Gaussians of SH degree `sh_degree` whose widest per-Gaussian buffer (the SH coefficients)
/// the adapter binds as one storage buffer.
pub fn adapter_gaussian_cap(ctx: &GpuContext, sh_degree: u32) -> u32 {
    let row_bytes = widest_row_bytes(sh_degree);
    let limit = ctx
        .limits
        .max_storage_buffer_binding_size
        .min(ctx.limits.max_buffer_size);
    u32::try_from(limit / row_bytes).unwrap_or(u32::MAX)
}

/// How much a render costs, from its counters, in the tiles it was rendered on.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Footprint {
    pub tiles: TileSize,
    /// (tile, Gaussian) intersections per image pixel; each costs a tile's pixels of blending.
    pub intersections_per_pixel: f64,
    /// Intersections per visible Gaussian: the tiles a splat covers on average.
    pub tiles_per_splat: f64,
    /// The largest screen radius of a visible Gaussian, pixels.
    pub max_screen_radius: u32,
    /// The share of the intersections that are of splats whose screen radius passes the relocation
    /// bound ([`FootprintBounds::max_screen_radius`]): the part of the render's cost they make.
    pub oversized_share: f64,
}

impl Footprint {
    fn of(output: &crate::render::RenderOutput) -> Footprint {
        let pixels = f64::from(output.width) * f64::from(output.height);
        let intersections = f64::from(output.num_intersections);
        Footprint {
            tiles: output.settings.tiles,
            intersections_per_pixel: intersections / pixels,
            tiles_per_splat: intersections / f64::from(output.num_visible.max(1)),
            max_screen_radius: output.max_screen_radius,
            oversized_share: f64::from(output.oversized_intersections) / intersections.max(1.0),
        }
    }

    /// The larger of two footprints; one of other tiles replaces this one.
    fn max(self, other: Footprint) -> Footprint {
        if self.tiles != other.tiles {
            return other;
        }
        Footprint {
            tiles: self.tiles,
            intersections_per_pixel: self.intersections_per_pixel.max(other.intersections_per_pixel),
            tiles_per_splat: self.tiles_per_splat.max(other.tiles_per_splat),
            max_screen_radius: self.max_screen_radius.max(other.max_screen_radius),
            oversized_share: self.oversized_share.max(other.oversized_share),
        }
    }

    /// Whether renders like this one cost markedly more than their splat count asks for: splats more
    /// than [`TILES_PER_SPLAT_WARNING`] tiles across on average, or oversized splats making more than
    /// [`OVERSIZED_SHARE_WARNING`] of the work. A single splat wider than the image is neither: it adds
    /// one intersection per tile.
    pub fn is_costly(&self) -> bool {
        self.tiles_per_splat > self.tiles_per_splat_warning()
            || self.oversized_share > OVERSIZED_SHARE_WARNING
    }

    /// [`TILES_PER_SPLAT_WARNING`] in this footprint's tiles: the same area of the screen.
    pub fn tiles_per_splat_warning(&self) -> f64 {
        TILES_PER_SPLAT_WARNING * (16.0 / f64::from(self.tiles.side())).powi(2)
    }
}

fn grads_for(ctx: &GpuContext, params: &TrainParams) -> GpuGradients {
    let mut grads = GpuGradients::new(ctx, params.capacity, params.sh_degree);
    grads.count = params.count;
    grads
}

impl<'a> Trainer<'a> {
    /// Sets up training of `scene` from `initial` Gaussians, or from `checkpoint` when resuming, with
    /// `rasterizer` (shared, since compiling its kernels takes seconds on a software adapter) or a new one.
    pub fn new(
        ctx: &'a GpuContext,
        rasterizer: Option<Arc<Rasterizer>>,
        mut config: TrainConfig,
        scene: &Scene,
        initial: &Gaussians,
        checkpoint: Option<Checkpoint>,
    ) -> Result<Trainer<'a>> {
        let train_views: Vec<View> = scene.train_views().cloned().collect();
        let test_views: Vec<View> = scene.test_views().cloned().collect();
        ensure!(
            !train_views.is_empty(),
            "{}: the scene has no training views",
            scene.root.display()
        );
        check_training_sizes(&train_views)?;
        let cameras: Vec<Camera> = train_views.iter().map(|v| v.camera).collect();
        // The length unit is fixed when training starts (from the initial Gaussians unless the config
        // gives one); a resumed run continues in its checkpoint's (none in checkpoints from before the
        // unit: the poses' own).
        let scale = match &checkpoint {
            Some(ck) => SceneScale::measure(&cameras, &[], Some(ck.scene_length.unwrap_or(1.0))),
            None => SceneScale::measure(&cameras, &initial.means, config.scene_length),
        };
        config.scene_length = Some(scale.length);
        // MCMC grows to the cap; past what the adapter binds it would fail mid-run, so the cap is
        // lowered at the start, and said.
        let adapter_cap = adapter_gaussian_cap(ctx, config.max_sh_degree);
        let gaussian_cap = config.max_gaussians.min(adapter_cap);
        if gaussian_cap < config.max_gaussians {
            crate::errln!(
                "training at most {gaussian_cap} Gaussians, not {}: this adapter binds at most {} MiB per \
                 storage buffer (max_storage_buffer_binding_size), and SH degree {} needs {} bytes per Gaussian",
                config.max_gaussians,
                ctx.limits.max_storage_buffer_binding_size >> 20,
                config.max_sh_degree,
                widest_row_bytes(config.max_sh_degree)
            );
        }
        let bar = crate::io::progress::bar(
            train_views.len() as u64,
            "load {bar:30} {pos}/{len} images [{elapsed}<{eta}]",
        );
        let targets = train_views
            .iter()
            .map(|v| {
                bar.inc(1);
                TargetImage::load(v, config.background)
            })
            .collect::<Result<Vec<_>>>()?;
        bar.finish_and_clear();
        let empty: Vec<&str> = targets
            .iter()
            .zip(&train_views)
            .filter(|(t, _)| t.mask.as_ref().is_some_and(|m| m.count() == 0))
            .map(|(_, v)| v.name.as_str())
            .collect();
        if let Some(first) = empty.first() {
            crate::errln!(
                "{} of {} training masks count no pixel ({first} the first): those views do not train",
                empty.len(),
                train_views.len()
            );
        }
        let (params, poses, step) = match checkpoint {
            Some(ck) => {
                ensure!(
                    ck.poses.residuals.len() == train_views.len(),
                    "the checkpoint has {} training cameras, the scene {}",
                    ck.poses.residuals.len(),
                    train_views.len()
                );
                (ck.restore(ctx, ck.count)?, ck.poses.clone(), ck.step)
            }
            None => {
                ensure!(
                    initial.sh_degree == config.max_sh_degree,
                    "initial Gaussians must store SH degree {}",
                    config.max_sh_degree
                );
                let n = (initial.len() as u32).min(gaussian_cap);
                let g = initial.select(0..n as usize);
                (
                    TrainParams::new(ctx, &g, n)?,
                    PoseRefiner::new(train_views.len()),
                    0,
                )
            }
        };
        let grads = grads_for(ctx, &params);
        let rasterizer = match rasterizer {
            Some(r) => r,
            None => Arc::new(Rasterizer::new(ctx)?),
        };
        let config_tiles = config.tiles;
        if config_tiles != super::tiles::TileChoice::Px16 {
            // Built now, so that no timed step pays for compiling them.
            rasterizer.prepare(ctx, TileSize::Px8);
        }
        Ok(Trainer {
            rasterizer,
            adam: AdamKernel::new(ctx),
            adam_slots: (0..GROUPS.len()).map(|_| AdamSlot::new(ctx)).collect(),
            mcmc: McmcKernels::new(ctx),
            config,
            ctx,
            params,
            poses,
            step,
            scale,
            train_views,
            test_views,
            targets,
            grads,
            losses: Vec::new(),
            last_loss: None,
            footprint: Footprint::default(),
            last_refine: None,
            gaussian_cap,
            tiles: TileChooser::new(config_tiles),
        })
    }

    /// The training view of step `step` (1-based): a fresh random permutation of the views per epoch.
    pub fn view_of_step(&self, step: u64) -> usize {
        let n = self.train_views.len() as u64;
        let epoch = (step - 1) / n;
        let mut order: Vec<usize> = (0..n as usize).collect();
        order.shuffle(&mut step_rng(self.config.seed, 1, epoch));
        order[((step - 1) % n) as usize]
    }

    /// The camera training view `index` is rendered with (refined when pose optimisation is on).
    pub fn train_camera(&self, index: usize) -> Camera {
        if self.config.pose_opt {
            self.poses.camera(index, &self.train_views[index].camera)
        } else {
            self.train_views[index].camera
        }
    }

    pub fn train_views(&self) -> &[View] {
        &self.train_views
    }

    pub fn test_views(&self) -> &[View] {
        &self.test_views
    }

    pub fn settings(&self, step: u64) -> RenderSettings {
        self.config.render_settings(step)
    }

    fn loss_for(&mut self, width: u32, height: u32) -> Result<usize> {
        if let Some(i) = self.losses.iter().position(|l| l.0 == (width, height)) {
            return Ok(i);
        }
        let ctx = self.ctx;
        let pixels = u64::from(width) * u64::from(height);
        let mut loss = TrainingLoss::new(ctx, width, height)?;
        loss.ssim_weight = self.config.ssim_weight;
        let v_rgba = ctx.storage_zeroed("v_rgba", pixels * 16);
        let loss_out = ctx.storage_zeroed("loss", 16);
        self.losses.push(((width, height), loss, v_rgba, loss_out));
        Ok(self.losses.len() - 1)
    }

    /// One training step (`self.step + 1`). `read_loss` reads the loss value back (a GPU wait).
    pub fn step(&mut self, read_loss: bool) -> Result<()> {
        let ctx = self.ctx;
        let step = self.step + 1;
        let index = self.view_of_step(step);
        let camera = self.train_camera(index);
        let (tiles, probe) = self.tiles.plan(step);
        let settings = RenderSettings {
            tiles,
            ..self.settings(step)
        };
        // A probe step is timed from an idle GPU to an idle GPU, its refinement left out.
        let probe_start = probe.then(|| {
            ctx.wait();
            std::time::Instant::now()
        });
        let gaussians = gpu_view(&self.params);
        self.grads.count = self.params.count;
        ctx.profile_start();

        let tracking = RadiusTracking {
            radii: &self.params.screen_radii,
            oversized_above: self.footprint_bounds().max_screen_radius,
        };
        let output =
            self.rasterizer
                .forward_tracking_radii(ctx, &gaussians, &camera, &settings, Some(tracking))?;
        // A probe's steps are left out: the footprint is of the renders the run makes.
        if !probe {
            self.footprint = self.footprint.max(Footprint::of(&output));
        }
        ctx.profile_lap("forward");
        let li = self.loss_for(camera.width, camera.height)?;
        let target = &self.targets[index];
        ensure!(
            (target.width, target.height) == (camera.width, camera.height),
            "training image {} is {}x{} but its camera is {}x{}",
            self.train_views[index].name,
            target.width,
            target.height,
            camera.width,
            camera.height
        );
        {
            let (_, loss, v_rgba, loss_out) = &self.losses[li];
            let mask = target.mask.as_ref();
            loss.evaluate(ctx, &output.rgba, &target.rgb_f32(), mask, v_rgba, loss_out)?;
            ctx.profile_lap("loss");
            self.rasterizer.backward(
                ctx,
                &gaussians,
                &camera,
                &settings,
                &output,
                v_rgba,
                None,
                &self.grads,
            )?;
        }
        ctx.profile_lap("backward");

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        let mcmc = self.config.mcmc;
        let length = self.scale.length;
        self.mcmc.record_regularisers(
            ctx,
            &mut encoder,
            &self.params,
            &self.grads.raw_opacities,
            &self.grads.log_scales,
            mcmc.opacity_reg,
            // The regulariser is on the scales in the scene's length unit.
            mcmc.scale_reg / length,
        );
        ctx.profile_flush(&mut encoder, "regularisers");
        let lr = self.config.lr;
        let position_lr = (self.config.position_lr(step) * f64::from(self.scale.extent)) as f32;
        let grad_buffers = [
            &self.grads.means,
            &self.grads.log_scales,
            &self.grads.quats,
            &self.grads.raw_opacities,
            &self.grads.sh,
        ];
        for (gi, &group) in GROUPS.iter().enumerate() {
            let stride = self.params.stride(group);
            let rates = match group {
                Group::Means => GroupRates::uniform(stride, position_lr),
                Group::LogScales => GroupRates::uniform(stride, lr.scale),
                Group::Quats => GroupRates::uniform(stride, lr.rotation),
                Group::RawOpacities => GroupRates::uniform(stride, lr.opacity),
                Group::Sh => GroupRates {
                    stride,
                    head: 3,
                    lr_head: lr.sh_dc,
                    lr_tail: lr.sh_rest,
                    active: 3 * crate::render::sh_coeffs(settings.active_sh_degree) as u32,
                },
            };
            self.adam.record(
                ctx,
                &mut encoder,
                &self.adam_slots[gi],
                AdamBuffers {
                    param: &self.params.params[gi],
                    grad: grad_buffers[gi],
                    exp_avg: &self.params.exp_avg[gi],
                    exp_avg_sq: &self.params.exp_avg_sq[gi],
                },
                self.params.count * stride,
                rates,
                self.config.adam,
                step,
            )?;
            ctx.profile_flush(&mut encoder, group.adam_phase());
        }
        self.mcmc.record_noise(
            ctx,
            &mut encoder,
            &self.params,
            noise_seed(self.config.seed, step),
            // Σ·ε·lr computed in the length unit and scaled back: Σ is in length², the rate in length.
            mcmc.noise_lr * position_lr / (length * length),
        );
        ctx.queue.submit([encoder.finish()]);
        ctx.profile_lap("noise");

        if self.config.pose_opt {
            let g: Vec<f32> = ctx.read_buffer(&self.grads.camera, 12);
            let g: [f32; 12] = g.try_into().expect("12 camera gradients");
            let base = self.train_views[index].camera;
            self.poses.step(
                index,
                &base,
                &g,
                self.config.pose_lr(step),
                f64::from(length),
                self.config.adam,
            );
        }
        if read_loss {
            let l: Vec<f32> = ctx.read_buffer(&self.losses[li].3, 1);
            self.last_loss = Some(l[0]);
        }
        ctx.profile_lap("pose and loss readback");
        if let Some(start) = probe_start {
            ctx.wait();
            self.tiles.record(start.elapsed().as_secs_f64());
        }
        if self.config.is_refine_step(step) {
            let mut rng = step_rng(self.config.seed, 2, step);
            let before = self.params.capacity;
            let bounds = self.footprint_bounds();
            self.last_refine = Some(super::mcmc::refine(
                ctx,
                &self.mcmc,
                &mut self.params,
                self.gaussian_cap,
                &bounds,
                &mut rng,
            )?);
            if self.params.capacity != before {
                self.grads = grads_for(ctx, &self.params);
            }
            ctx.profile_lap("refine");
        }
        self.step = step;
        Ok(())
    }

    /// The footprint past which refinements relocate a Gaussian: the config's bounds in the scene's
    /// length unit and the training images' longer side.
    pub fn footprint_bounds(&self) -> FootprintBounds {
        let mcmc = self.config.mcmc;
        let longest = self
            .train_views
            .iter()
            .map(|v| v.camera.width.max(v.camera.height))
            .max()
            .unwrap_or(1);
        FootprintBounds {
            max_world_scale: mcmc.max_world_scale * self.scale.length,
            max_screen_radius: (mcmc.max_screen_share * longest as f32).ceil() as u32,
        }
    }

    /// The largest footprint of the steps since the last call, and a fresh start.
    pub fn take_footprint(&mut self) -> Footprint {
        std::mem::take(&mut self.footprint)
    }

    pub fn last_loss(&self) -> Option<f32> {
        self.last_loss
    }

    /// Mean PSNR over up to `eval_views` test views spread over the test set (a quick check while training).
    pub fn quick_psnr(&self) -> Result<Option<f64>> {
        let n = self.test_views.len();
        let take = self.config.eval_views.min(n);
        if take == 0 {
            return Ok(None);
        }
        let gaussians = gpu_view(&self.params);
        let settings = self.settings(self.step.max(1));
        let mut sum = 0.0;
        for k in 0..take {
            let view = &self.test_views[k * n / take];
            let img = crate::render::rasterizer::render_rgb8(
                self.ctx,
                &self.rasterizer,
                &gaussians,
                &view.camera,
                &settings,
            )?;
            sum += crate::metrics::image::psnr(
                &image::DynamicImage::ImageRgb8(img).to_rgb32f(),
                &view.load_rgb(self.config.background)?,
            );
        }
        Ok(Some(sum / take as f64))
    }

    pub fn checkpoint(&self) -> Checkpoint {
        Checkpoint::capture(self.ctx, self.step, &self.params, &self.poses, self.scale.length)
    }

    /// Writes the file of [`Trainer::checkpoint`] with the run's stage times so far, downloading one
    /// tensor at a time as it is written instead of the whole host copy first.
    pub fn save_checkpoint(
        &self,
        path: &std::path::Path,
        train_seconds: Option<f64>,
        cameras_seconds: Option<f64>,
    ) -> Result<()> {
        let radii = self.params.download_screen_radii(self.ctx);
        let head = super::checkpoint::CheckpointHead {
            step: self.step,
            count: self.params.count,
            sh_degree: self.params.sh_degree,
            poses: &self.poses,
            scene_length: Some(self.scale.length),
            screen_radii: Some(&radii),
            train_seconds,
            cameras_seconds,
        };
        super::checkpoint::write(
            path,
            &head,
            super::checkpoint::Groups::Gpu(self.ctx, &self.params),
        )
    }

    /// The scene's views with the refined training cameras, in the poses.json format.
    pub fn camera_entries(&self, scene: &Scene) -> Vec<crate::scene::poses_json::PoseEntry> {
        let mut entries = scene.pose_entries();
        let mut train = 0;
        for (entry, view) in entries.iter_mut().zip(&scene.views) {
            if view.split == crate::scene::Split::Train {
                let refined = self.train_camera(train);
                let fresh = crate::scene::poses_json::PoseEntry::from_camera(entry.file.clone(), &refined);
                entry.camera_to_world = fresh.camera_to_world;
                train += 1;
            }
        }
        entries
    }
}
