//! Held-out views with estimated cameras: before a test view is scored, its camera (estimated together
//! with the training cameras, so in their frame) is optimised photometrically with the Gaussians frozen,
//! as VGGT-X (5000 steps, lr 1e-4 → 1e-5) and InstantSplat (500 steps per view, best-loss pose kept) do.
//!
//! Each step renders the current camera, takes the training loss `(1 − λ)·L1 + λ·(1 − SSIM)` against the
//! test image on the GPU, runs the rasterizer's backward for the 12 camera-gradient floats, and takes one
//! Adam step of the same 9-D pose residual the training cameras use ([`PoseRefiner`]). The learning rate
//! decays log-linearly from `lr.start` to `lr.end`. Under InstantSplat's protocol the camera of the
//! lowest loss seen is returned (the last update is rendered once more so that it can win too); under
//! VGGT-X's, the last one ([`TestProtocol`]).

use anyhow::{Context, Result, ensure};

use super::adam::AdamHyper;
use super::config::log_lerp;
use super::loss::{DEFAULT_SSIM_WEIGHT, LossStats, TrainingLoss};
use super::pose::{PoseRefiner, pose_error};
use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::render::rasterizer::{GpuGaussians, GpuGradients, Rasterizer, RenderSettings};
use crate::scene::{PixelMask, View};

/// Whose test-view protocol the evaluation follows: `--protocol`.
#[derive(
    clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum TestProtocol {
    /// InstantSplat's: 500 steps per view at 1e-3 → 1e-4, the camera of the lowest loss kept.
    #[default]
    Instantsplat,
    /// VGGT-X's: 5000 steps per view at 1e-4 → 1e-5, the last camera kept.
    #[value(name = "vggt-x")]
    VggtX,
}

impl TestProtocol {
    pub fn steps(self) -> usize {
        match self {
            TestProtocol::Instantsplat => 500,
            TestProtocol::VggtX => 5000,
        }
    }

    pub fn rates(self) -> RateRange {
        match self {
            TestProtocol::Instantsplat => RateRange {
                start: 1e-3,
                end: 1e-4,
            },
            TestProtocol::VggtX => RateRange {
                start: 1e-4,
                end: 1e-5,
            },
        }
    }

    /// Whether the camera of the lowest loss is returned (else the last one).
    pub fn keeps_best(self) -> bool {
        self == TestProtocol::Instantsplat
    }

    pub fn name(self) -> &'static str {
        match self {
            TestProtocol::Instantsplat => "instantsplat",
            TestProtocol::VggtX => "vggt-x",
        }
    }
}

/// A learning rate decayed log-linearly from `start` to `end`; `A:B` on the command line.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RateRange {
    #[serde(rename = "lr_init")]
    pub start: f64,
    #[serde(rename = "lr_final")]
    pub end: f64,
}

impl std::str::FromStr for RateRange {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let rate = |s: &str| -> Result<f64, String> {
            match s.trim().parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
                _ => Err(format!("{s:?} is not a positive learning rate")),
            }
        };
        let (a, b) = text
            .split_once(':')
            .ok_or_else(|| format!("{text:?} is not START:END (for example 1e-4:1e-5)"))?;
        Ok(RateRange {
            start: rate(a)?,
            end: rate(b)?,
        })
    }
}

impl std::fmt::Display for RateRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:e}:{:e}", self.start, self.end)
    }
}

/// How a test camera is optimised. The steps and rates left unset on the command line are the
/// protocol's ([`TestPoseSettings::for_protocol`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
pub struct TestPoseSettings {
    /// The test-view protocol: instantsplat (500 steps per view at 1e-3 → 1e-4, the best-loss camera)
    /// or vggt-x (5000 steps at 1e-4 → 1e-5, the last camera); --test-pose-steps and --test-pose-lr
    /// override its steps and rates.
    #[serde(default)]
    #[arg(
        long = "protocol",
        id = "protocol",
        value_enum,
        default_value = "instantsplat"
    )]
    pub protocol: TestProtocol,
    /// Photometric optimisation steps per test camera before scoring, when poses are estimated
    /// (0 scores the estimated camera as is; default: the protocol's).
    #[arg(
        long = "test-pose-steps",
        id = "test_pose_steps",
        default_value_t = 500,
        hide_default_value = true
    )]
    pub steps: usize,
    /// Learning rate of the pose residual, START:END, log-linear in between (default: the protocol's).
    #[serde(flatten)]
    #[arg(
        long = "test-pose-lr",
        id = "test_pose_lr",
        default_value_t = TestProtocol::Instantsplat.rates(),
        hide_default_value = true
    )]
    pub lr: RateRange,
    /// λ of the D-SSIM term.
    #[arg(skip = DEFAULT_SSIM_WEIGHT)]
    pub ssim_weight: f32,
    #[arg(skip)]
    pub adam: AdamHyper,
}

impl Default for TestPoseSettings {
    fn default() -> Self {
        TestPoseSettings::for_protocol(TestProtocol::default())
    }
}

impl TestPoseSettings {
    /// The protocol's steps and rates.
    pub fn for_protocol(protocol: TestProtocol) -> Self {
        TestPoseSettings {
            protocol,
            steps: protocol.steps(),
            lr: protocol.rates(),
            ssim_weight: DEFAULT_SSIM_WEIGHT,
            adam: AdamHyper::default(),
        }
    }

    /// These settings with the protocol's steps and rates where the command line did not give them
    /// (`given` holds the ids of the flags given).
    pub fn with_protocol_defaults(self, given: &[String]) -> Self {
        let given = |id: &str| given.iter().any(|g| g == id);
        TestPoseSettings {
            steps: if given("test_pose_steps") {
                self.steps
            } else {
                self.protocol.steps()
            },
            lr: if given("test_pose_lr") {
                self.lr
            } else {
                self.protocol.rates()
            },
            ..self
        }
    }
}

/// What the optimisation of one test camera did.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TestPoseStats {
    /// Adam steps taken.
    pub steps: usize,
    /// The loss of the camera rendered at each step (before that step's update), then of the final one:
    /// `steps + 1` values, `losses[0]` being the estimated camera's.
    pub losses: Vec<f32>,
    /// Index into `losses` of the camera returned (the lowest loss, or the last under VGGT-X's protocol).
    pub best_index: usize,
    /// PSNR (dB, unclamped render) of the estimated and of the returned camera, over the image with
    /// both zeroed outside the view's mask.
    pub initial_psnr: f32,
    pub best_psnr: f32,
    /// Rotation (degrees) and centre distance between the estimated and the returned camera.
    pub rotation_change_deg: f64,
    pub centre_change: f64,
}

impl TestPoseStats {
    pub fn initial_loss(&self) -> f32 {
        self.losses[0]
    }

    pub fn best_loss(&self) -> f32 {
        self.losses[self.best_index]
    }
}

/// The loss pipelines and buffers for one image size, reused across test views of that size.
pub struct TestPoseOptimiser {
    width: u32,
    height: u32,
    loss: TrainingLoss,
    /// RGB f32 `[H][W][3]` of the view being optimised.
    target: Vec<f32>,
    /// The pixels its loss counts.
    mask: Option<PixelMask>,
    v_rgba: wgpu::Buffer,
    loss_out: wgpu::Buffer,
    grads: Option<GpuGradients>,
}

impl TestPoseOptimiser {
    pub fn new(ctx: &GpuContext, width: u32, height: u32, ssim_weight: f32) -> Result<TestPoseOptimiser> {
        let mut loss = TrainingLoss::new(ctx, width, height)?;
        loss.ssim_weight = ssim_weight;
        let pixels = u64::from(width) * u64::from(height);
        Ok(TestPoseOptimiser {
            width,
            height,
            loss,
            target: Vec::new(),
            mask: None,
            v_rgba: ctx.storage_zeroed("test_pose_v_rgba", pixels * 16),
            loss_out: ctx.storage_zeroed("test_pose_loss", 16),
            grads: None,
        })
    }

    /// Renders `camera`, evaluates the loss against the target and, when `grads` is given, runs
    /// the backward into it. Returns the loss statistics (one GPU wait).
    fn evaluate(
        &mut self,
        ctx: &GpuContext,
        rasterizer: &Rasterizer,
        gaussians: &GpuGaussians,
        render: &RenderSettings,
        camera: &Camera,
        backward: bool,
    ) -> Result<LossStats> {
        let output = rasterizer.forward(ctx, gaussians, camera, render)?;
        self.loss.evaluate(
            ctx,
            &output.rgba,
            &self.target,
            self.mask.as_ref(),
            &self.v_rgba,
            &self.loss_out,
        )?;
        if backward {
            let grads = match &self.grads {
                Some(g) if g.count == gaussians.count && g.sh_degree == gaussians.sh_degree => g,
                _ => self
                    .grads
                    .insert(GpuGradients::new(ctx, gaussians.count, gaussians.sh_degree)),
            };
            rasterizer.backward(ctx, gaussians, camera, render, &output, &self.v_rgba, None, grads)?;
        }
        let values: Vec<f32> = ctx.read_buffer(&self.loss_out, 4);
        LossStats::from_values(&values).context("the loss buffer holds 4 values")
    }

    /// Optimises `camera` against `target` (RGB in [0, 1] at the camera's size, composited on the render
    /// background) with `gaussians` frozen, over the pixels `mask` counts (all without one). Returns the
    /// camera of the lowest loss and the loss curve.
    #[allow(clippy::too_many_arguments)]
    pub fn optimise(
        &mut self,
        ctx: &GpuContext,
        rasterizer: &Rasterizer,
        gaussians: &GpuGaussians,
        render: &RenderSettings,
        camera: &Camera,
        target: &image::Rgb32FImage,
        mask: Option<&PixelMask>,
        settings: &TestPoseSettings,
        length: f64,
    ) -> Result<(Camera, TestPoseStats)> {
        ensure!(
            (camera.width, camera.height) == (self.width, self.height),
            "test pose optimiser built for {}×{} images got a {}×{} camera",
            self.width,
            self.height,
            camera.width,
            camera.height
        );
        ensure!(
            target.dimensions() == (camera.width, camera.height),
            "test image is {}×{} but its camera is {}×{}",
            target.width(),
            target.height(),
            camera.width,
            camera.height
        );
        if let Some(mask) = mask {
            ensure!(
                (mask.width(), mask.height()) == (camera.width, camera.height),
                "test mask is {}×{} but its camera is {}×{}",
                mask.width(),
                mask.height(),
                camera.width,
                camera.height
            );
        }
        ensure!(
            settings.lr.start > 0.0 && settings.lr.end > 0.0,
            "test pose learning rates must be positive (got {})",
            settings.lr
        );
        self.target.clear();
        self.target.extend_from_slice(target.as_raw());
        self.mask = mask.cloned();
        let mut refiner = PoseRefiner::new(1);
        let mut losses = Vec::with_capacity(settings.steps + 1);
        let mut best = (f32::INFINITY, 0usize, *camera, f32::NAN);
        let mut initial_psnr = f32::NAN;
        for step in 0..=settings.steps {
            let current = refiner.camera(0, camera);
            let last = step == settings.steps;
            let stats = self.evaluate(ctx, rasterizer, gaussians, render, &current, !last)?;
            ensure!(
                stats.loss.is_finite(),
                "the test-view loss is not finite at step {step}"
            );
            if step == 0 {
                initial_psnr = stats.psnr();
            }
            losses.push(stats.loss);
            if stats.loss < best.0 || (last && !settings.protocol.keeps_best()) {
                best = (stats.loss, step, current, stats.psnr());
            }
            if last {
                break;
            }
            let grads = self.grads.as_ref().context("gradients exist after a backward")?;
            let g: Vec<f32> = ctx.read_buffer(&grads.camera, 12);
            let g: [f32; 12] = g
                .try_into()
                .map_err(|_| anyhow::anyhow!("the camera gradient holds 12 floats"))?;
            let t = step as f64 / (settings.steps.max(2) - 1) as f64;
            refiner.step(
                0,
                camera,
                &g,
                log_lerp(settings.lr.start, settings.lr.end, t),
                length,
                settings.adam,
            );
        }
        let (_, best_index, best_camera, best_psnr) = best;
        let (rotation_change_deg, centre_change) = pose_error(camera, &best_camera);
        Ok((
            best_camera,
            TestPoseStats {
                steps: settings.steps,
                losses,
                best_index,
                initial_psnr,
                best_psnr,
                rotation_change_deg,
                centre_change,
            },
        ))
    }
}

/// Optimises one test camera (builds the loss pipelines for its size; for many views use
/// [`optimise_test_views`], which reuses them). `length` is the scene's length unit, that of the
/// translation rates.
#[allow(clippy::too_many_arguments)] // the frozen model, the view, and the settings
pub fn optimise_test_camera(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    gaussians: &GpuGaussians,
    render: &RenderSettings,
    camera: &Camera,
    target: &image::Rgb32FImage,
    mask: Option<&PixelMask>,
    settings: &TestPoseSettings,
    length: f64,
) -> Result<(Camera, TestPoseStats)> {
    TestPoseOptimiser::new(ctx, camera.width, camera.height, settings.ssim_weight)?.optimise(
        ctx, rasterizer, gaussians, render, camera, target, mask, settings, length,
    )
}

/// Optimises the camera of every view in `views` (images loaded composited on `render.background`) and
/// returns the views with their refined cameras, plus each view's statistics. Shows progress and ends
/// with a summary line on stderr.
#[allow(clippy::too_many_arguments)]
pub fn optimise_test_views(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    gaussians: &GpuGaussians,
    render: &RenderSettings,
    views: &[View],
    settings: &TestPoseSettings,
    length: f64,
    interrupt: Option<&std::sync::atomic::AtomicBool>,
) -> Result<(Vec<View>, Vec<TestPoseStats>)> {
    let bar = crate::io::progress::bar(
        views.len() as u64,
        "test poses {bar:30} {pos}/{len} {msg} [{elapsed}<{eta}]",
    );
    let mut optimisers: Vec<TestPoseOptimiser> = Vec::new();
    let mut refined = Vec::with_capacity(views.len());
    let mut all_stats = Vec::with_capacity(views.len());
    for view in views {
        crate::io::interrupt::check(interrupt)?;
        let target = view.load_rgb(render.background)?;
        // The camera is fitted where training would count the photo; the score is over the whole image.
        let mask = view.load_mask()?;
        let size = (view.camera.width, view.camera.height);
        let index = match optimisers.iter().position(|o| (o.width, o.height) == size) {
            Some(i) => i,
            None => {
                optimisers.push(TestPoseOptimiser::new(ctx, size.0, size.1, settings.ssim_weight)?);
                optimisers.len() - 1
            }
        };
        let (camera, stats) = optimisers[index]
            .optimise(
                ctx,
                rasterizer,
                gaussians,
                render,
                &view.camera,
                &target,
                mask.as_ref(),
                settings,
                length,
            )
            .with_context(|| format!("optimising the camera of test view {}", view.name))?;
        bar.set_message(format!(
            "{}: {:.2} → {:.2} dB",
            view.name, stats.initial_psnr, stats.best_psnr
        ));
        bar.inc(1);
        refined.push(View {
            camera,
            ..view.clone()
        });
        all_stats.push(stats);
    }
    bar.finish_and_clear();
    if !all_stats.is_empty() {
        let n = all_stats.len() as f64;
        let mean = |f: fn(&TestPoseStats) -> f64| all_stats.iter().map(f).sum::<f64>() / n;
        crate::errln!(
            "test poses: {} views × {} steps, PSNR {:.2} → {:.2} dB, mean change {:.3}° / {:.4}",
            all_stats.len(),
            settings.steps,
            mean(|s| f64::from(s.initial_psnr)),
            mean(|s| f64::from(s.best_psnr)),
            mean(|s| s.rotation_change_deg),
            mean(|s| s.centre_change)
        );
    }
    Ok((refined, all_stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::TileSize;
    use crate::render::reference::{random_scene, test_camera};
    use crate::train::pose::refined_camera;

    /// A textured random scene of `count` Gaussians in front of a `size × size` camera, and its render
    /// from that camera as the test image.
    struct TestScene {
        ctx: GpuContext,
        rasterizer: Rasterizer,
        truth: Camera,
        gaussians: GpuGaussians,
        render: RenderSettings,
        target: image::Rgb32FImage,
    }

    fn test_scene(size: u32, count: usize, seed: u64) -> TestScene {
        let ctx = GpuContext::new().unwrap();
        let rasterizer = Rasterizer::new(&ctx).unwrap();
        let truth = test_camera(size, size, seed);
        let mut scene = random_scene(count, 0, 5, &truth);
        // Opaque enough to give texture everywhere; the scene's own opacities reach down to 0.02.
        scene.raw_opacities.iter_mut().for_each(|o| *o = o.abs() + 1.0);
        let gaussians = GpuGaussians::upload(&ctx, &scene).unwrap();
        let render = RenderSettings {
            background: [0.2, 0.3, 0.4],
            active_sh_degree: 0,
            tiles: TileSize::Px16,
        };
        let rgba = rasterizer
            .forward(&ctx, &gaussians, &truth, &render)
            .unwrap()
            .read_rgba(&ctx);
        let raw: Vec<f32> = rgba.iter().flat_map(|p| [p[0], p[1], p[2]]).collect();
        let target = image::Rgb32FImage::from_raw(size, size, raw).unwrap();
        TestScene {
            ctx,
            rasterizer,
            truth,
            gaussians,
            render,
            target,
        }
    }

    /// `truth` turned by about 1.5° and shifted by a few hundredths of the scene depth.
    fn perturbed(truth: &Camera) -> Camera {
        let turn = 1.5f64.to_radians().tan();
        let delta = [
            0.03,
            -0.02,
            0.02,
            0.0,
            turn * 0.6,
            -turn * 0.5,
            turn * 0.5,
            0.0,
            0.3 * turn,
        ];
        refined_camera(truth, &delta)
    }

    /// 25 steps at rates that bring [`perturbed`] back.
    fn short_fit() -> TestPoseSettings {
        TestPoseSettings {
            steps: 25,
            lr: RateRange {
                start: 3e-3,
                end: 1e-3,
            },
            ..Default::default()
        }
    }

    /// A known camera, a scene it sees and its render as the test image; the estimated camera is the
    /// known one turned by about 1.5° and shifted by a few hundredths of the scene depth.
    #[test]
    fn recovers_a_perturbed_test_camera() {
        let TestScene {
            ctx,
            rasterizer,
            truth,
            gaussians,
            render,
            target,
        } = test_scene(64, 120, 11);

        let estimated = perturbed(&truth);
        let (angle0, dist0) = pose_error(&estimated, &truth);
        assert!(angle0 > 1.0 && angle0 < 2.5, "perturbation of {angle0}°");
        let settings = short_fit();
        let (refined, stats) = optimise_test_camera(
            &ctx,
            &rasterizer,
            &gaussians,
            &render,
            &estimated,
            &target,
            None,
            &settings,
            1.0,
        )
        .unwrap();
        let (angle, dist) = pose_error(&refined, &truth);
        crate::errln!(
            "pose error {angle0:.3}° / {dist0:.4} → {angle:.3}° / {dist:.4}; PSNR {:.2} → {:.2} dB; loss {:.4} → {:.4} (best at {})",
            stats.initial_psnr,
            stats.best_psnr,
            stats.initial_loss(),
            stats.best_loss(),
            stats.best_index
        );
        assert_eq!(stats.losses.len(), 26);
        crate::errln!(
            "losses every 5 steps: {:?}",
            stats.losses.iter().step_by(5).collect::<Vec<_>>()
        );
        assert!(
            angle < 0.2 * angle0 && dist < 0.2 * dist0,
            "pose error {angle}° / {dist}"
        );
        assert!(
            stats.best_psnr > stats.initial_psnr + 8.0,
            "PSNR {} → {}",
            stats.initial_psnr,
            stats.best_psnr
        );
        assert!(stats.best_loss() < 0.25 * stats.initial_loss());
        // The reported change is the distance between the estimated and the returned camera.
        let (change, _) = pose_error(&estimated, &refined);
        assert!((stats.rotation_change_deg - change).abs() < 1e-9);
    }

    /// A test photo with something in front of the scene over a third of it: the camera fitted over the
    /// mask that leaves the band out comes back to the true one, and it is the same camera whatever the
    /// band holds (the scene itself seen 8 px further right, or a flat colour), while the fit over the
    /// whole photo changes with it.
    #[test]
    fn a_masked_occluder_does_not_move_the_test_camera() {
        let TestScene {
            ctx,
            rasterizer,
            truth,
            gaussians,
            render,
            target: scene,
        } = test_scene(64, 120, 11);
        let band = |x: u32, _y: u32| x < 22;
        let occluded = |occluder: &dyn Fn(u32, u32) -> image::Rgb<f32>| {
            image::Rgb32FImage::from_fn(64, 64, |x, y| {
                if band(x, y) {
                    occluder(x, y)
                } else {
                    *scene.get_pixel(x, y)
                }
            })
        };
        let poster = occluded(&|x, y| *scene.get_pixel(x + 8, y));
        let flat = occluded(&|_, _| image::Rgb([0.9, 0.85, 0.1]));
        let mask = PixelMask::from_fn(64, 64, |x, y| !band(x, y));
        let estimated = perturbed(&truth);
        let (angle0, dist0) = pose_error(&estimated, &truth);
        let settings = short_fit();
        let fit = |target: &image::Rgb32FImage, mask: Option<&PixelMask>| {
            optimise_test_camera(
                &ctx,
                &rasterizer,
                &gaussians,
                &render,
                &estimated,
                target,
                mask,
                &settings,
                1.0,
            )
        };
        let masked = fit(&poster, Some(&mask)).unwrap().0;
        let error = pose_error(&masked, &truth);
        crate::errln!("pose error {angle0:.3}° / {dist0:.4} → {error:?} over the mask");
        assert!(
            error.0 < 0.2 * angle0 && error.1 < 0.2 * dist0,
            "masked pose error {error:?}"
        );
        // Equal up to the order of the GPU's float atomics.
        let apart = |a: &Camera, b: &Camera| pose_error(a, b);
        let same = apart(&fit(&flat, Some(&mask)).unwrap().0, &masked);
        let whole = apart(&fit(&flat, None).unwrap().0, &fit(&poster, None).unwrap().0);
        crate::errln!("masked fits {same:?} apart, whole-photo fits {whole:?}");
        assert!(same.0 < 1e-3 && same.1 < 1e-5, "masked fits {same:?} apart");
        assert!(
            whole.0 > 0.01 || whole.1 > 1e-3,
            "whole-photo fits {whole:?} apart"
        );
        let wrong = PixelMask::from_fn(63, 64, |_, _| true);
        let err = fit(&poster, Some(&wrong)).unwrap_err();
        assert!(err.to_string().contains("63×64"), "{err}");
    }

    #[test]
    fn the_protocols_set_steps_rates_and_the_camera_kept() {
        let vggt_x = TestPoseSettings::for_protocol(TestProtocol::VggtX);
        assert_eq!((vggt_x.steps, vggt_x.lr.start, vggt_x.lr.end), (5000, 1e-4, 1e-5));
        assert!(!TestProtocol::VggtX.keeps_best() && TestProtocol::Instantsplat.keeps_best());
        assert_eq!(TestPoseSettings::default().steps, 500);
        // Flags given on the command line win over the protocol's values.
        let asked = TestPoseSettings {
            protocol: TestProtocol::VggtX,
            steps: 20,
            lr: "2e-4:2e-5".parse().unwrap(),
            ..Default::default()
        };
        let none = asked.with_protocol_defaults(&[]);
        assert_eq!((none.steps, none.lr), (5000, TestProtocol::VggtX.rates()));
        let both = asked.with_protocol_defaults(&["test_pose_steps".into(), "test_pose_lr".into()]);
        assert_eq!((both.steps, both.lr.start, both.lr.end), (20, 2e-4, 2e-5));
        for bad in ["1e-4", "a:1e-5", "1e-4:0", "1e-4:-1", "1e-4:inf"] {
            assert!(bad.parse::<RateRange>().is_err(), "{bad}");
        }
        assert_eq!(
            TestProtocol::VggtX
                .rates()
                .to_string()
                .parse::<RateRange>()
                .unwrap(),
            TestProtocol::VggtX.rates()
        );
    }

    /// Under VGGT-X's protocol the last camera is returned, even when an earlier one had a lower loss.
    #[test]
    fn vggt_x_keeps_the_last_camera() {
        let TestScene {
            ctx,
            rasterizer,
            truth,
            gaussians,
            render,
            target,
        } = test_scene(48, 80, 5);
        // Starting next to the true camera with a far too large rate: the loss at step 0 is the lowest.
        let start = refined_camera(&truth, &[0.01, 0.0, 0.0, 0.0, 0.005, 0.0, 0.0, 0.0, 0.0]);
        let settings = TestPoseSettings {
            steps: 6,
            lr: "0.3:0.3".parse().unwrap(),
            ..TestPoseSettings::for_protocol(TestProtocol::VggtX)
        };
        let (last, stats) = optimise_test_camera(
            &ctx,
            &rasterizer,
            &gaussians,
            &render,
            &start,
            &target,
            None,
            &settings,
            1.0,
        )
        .unwrap();
        assert_eq!(stats.best_index, 6);
        assert!(stats.losses[0] < stats.losses[6], "{:?}", stats.losses);
        assert_ne!(last, start);
        let best = TestPoseSettings {
            protocol: TestProtocol::Instantsplat,
            ..settings
        };
        let (kept, stats) = optimise_test_camera(
            &ctx,
            &rasterizer,
            &gaussians,
            &render,
            &start,
            &target,
            None,
            &best,
            1.0,
        )
        .unwrap();
        assert_eq!((stats.best_index, kept), (0, start));
    }

    #[test]
    fn zero_steps_keep_the_camera_and_sizes_are_checked() {
        let ctx = GpuContext::new().unwrap();
        let rasterizer = Rasterizer::new(&ctx).unwrap();
        let camera = test_camera(32, 24, 3);
        let gaussians = GpuGaussians::upload(&ctx, &random_scene(20, 0, 1, &camera)).unwrap();
        let render = RenderSettings {
            background: [0.0; 3],
            active_sh_degree: 0,
            tiles: TileSize::Px16,
        };
        let target = image::Rgb32FImage::new(32, 24);
        let settings = TestPoseSettings {
            steps: 0,
            ..Default::default()
        };
        let (same, stats) = optimise_test_camera(
            &ctx,
            &rasterizer,
            &gaussians,
            &render,
            &camera,
            &target,
            None,
            &settings,
            1.0,
        )
        .unwrap();
        assert_eq!(same, camera);
        assert_eq!((stats.losses.len(), stats.best_index), (1, 0));
        let wrong = image::Rgb32FImage::new(31, 24);
        let err = optimise_test_camera(
            &ctx,
            &rasterizer,
            &gaussians,
            &render,
            &camera,
            &wrong,
            None,
            &settings,
            1.0,
        )
        .unwrap_err();
        assert!(err.to_string().contains("31×24"), "{err}");
    }
}
