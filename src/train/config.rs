//! Every setting of a training run (written to `RUN/config.json`) and the schedules derived from them.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::adam::AdamHyper;
use crate::sfm::{Detector, Positioning};

/// Random initial Gaussians when the scene has no points. Between brush's 10 000 and gsplat's 100 000:
/// MCMC grows the count by 5 % per 100 steps (×3.2 over a 3000-step run), so lego's 3000-step run at
/// 200×200 ends with 45k Gaussians and 30.2 dB in 12 minutes on a 2-core lavapipe (from 10 000: 32k
/// Gaussians, 29.6 dB, 9 minutes).
pub const DEFAULT_RANDOM_INIT_COUNT: u32 = 14_000;

/// Where the training cameras come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum InitKind {
    /// The scene's own cameras (transforms*.json, COLMAP, poses.json).
    Known,
    /// The built-in feature-based SfM (COLMAP-free).
    Features,
    /// VGGT (COLMAP-free, needs `--weights`).
    Vggt,
}

/// 3DGS's learning rates; the position rate decays exponentially and is multiplied by the scene extent.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearningRates {
    pub position_init: f64,
    pub position_final: f64,
    pub sh_dc: f32,
    pub sh_rest: f32,
    pub opacity: f32,
    pub scale: f32,
    pub rotation: f32,
    pub pose_init: f64,
    pub pose_final: f64,
}

impl Default for LearningRates {
    fn default() -> Self {
        LearningRates {
            position_init: 1.6e-4,
            position_final: 1.6e-6,
            sh_dc: 2.5e-3,
            sh_rest: 2.5e-3 / 20.0,
            opacity: 0.05,
            scale: 5e-3,
            rotation: 1e-3,
            pose_init: 1e-4,
            pose_final: 1e-5,
        }
    }
}

/// 3DGS-MCMC's settings. The refine window is given for 30 000 steps and scales with the run's steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct McmcSettings {
    pub noise_lr: f32,
    pub opacity_reg: f32,
    pub scale_reg: f32,
    pub refine_every: u64,
    pub refine_start_of_30k: u64,
    pub refine_stop_of_30k: u64,
    /// A refinement relocates a Gaussian whose largest scale passes this many scene length units …
    #[serde(default = "default_max_world_scale")]
    pub max_world_scale: f32,
    /// … or whose screen radius since the last refinement passed this share of the longer side of
    /// the training images ([`super::mcmc::FootprintBounds`]).
    #[serde(default = "default_max_screen_share")]
    pub max_screen_share: f32,
}

fn default_max_world_scale() -> f32 {
    1.0
}

fn default_max_screen_share() -> f32 {
    0.5
}

impl Default for McmcSettings {
    fn default() -> Self {
        McmcSettings {
            noise_lr: super::mcmc::NOISE_LR,
            opacity_reg: 0.01,
            scale_reg: 0.01,
            refine_every: 100,
            refine_start_of_30k: 500,
            refine_stop_of_30k: 25_000,
            max_world_scale: default_max_world_scale(),
            max_screen_share: default_max_screen_share(),
        }
    }
}

const fn default_snapshot_every() -> u64 {
    500
}

/// Every setting of a run: the `nvs train` flags (the scene-dependent choices of background and pose
/// refinement aside, [`crate::run::TrainRequest`]) and `RUN/config.json`. A setting without a flag keeps
/// its default on the command line and its saved value on `--resume`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct TrainConfig {
    /// Scene folder: transforms*.json, a COLMAP sparse/0 (or sparse) model, poses.json, or images only.
    pub scene: PathBuf,
    /// Training steps.
    #[arg(long, default_value_t = 30_000)]
    pub steps: u64,
    /// Divide the image size by this integer factor.
    #[arg(long)]
    pub downscale: Option<u32>,
    /// Then shrink so that the longer side is at most this many pixels.
    #[arg(long)]
    pub max_size: Option<u32>,
    /// Upper bound on the Gaussian count (MCMC grows by 5 % per refinement up to it).
    #[arg(long, default_value_t = 1_000_000)]
    pub max_gaussians: u32,
    /// RGB in [0, 1]: the images' transparent pixels are composited on it and the renders use it.
    #[arg(skip = [1.0; 3])]
    pub background: [f32; 3],
    #[arg(skip)]
    pub pose_opt: bool,
    /// Where the cameras come from: the scene's own (known), or the COLMAP-free path (features, vggt).
    #[arg(long, value_enum, default_value = "known")]
    pub init: InitKind,
    /// VGGT weights for `--init vggt`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// How VGGT runs for `--init vggt`.
    #[command(flatten)]
    #[serde(default)]
    pub vggt: crate::sfm::vggt_init::VggtSettings,
    /// The global alignment (VGGT-X's epipolar objective) of the estimated cameras, after either
    /// initializer: on or off. Its cameras are kept only when they lower the median epipolar error of
    /// the matches.
    #[serde(default)]
    #[arg(long, value_enum, default_value = "on")]
    pub align: crate::align::AlignMode,
    /// Feature detector of the COLMAP-free feature path: sift (distinctive across wide baselines) or orb.
    #[serde(default)]
    #[arg(long, value_enum, default_value = "sift")]
    pub features: Detector,
    /// Camera placement of the feature path: auto (global, checked against the verified pairs, and
    /// incremental as well when the check fails), global (all at once, GLOMAP-style) or incremental.
    #[serde(default)]
    #[arg(long, value_enum, default_value = "auto")]
    pub positioning: Positioning,
    /// Random initial Gaussians when the scene has no points (capped by --max-gaussians); MCMC grows
    /// them by 5 % every 100 steps of the refine window (×3.2 over a 3000-step run; brush starts
    /// from 10 000, gsplat from 100 000).
    #[arg(long = "init-count", id = "init_count", default_value_t = DEFAULT_RANDOM_INIT_COUNT)]
    pub random_init_count: u32,
    /// Initial scales are this × the mean distance to the 3 nearest neighbours (gsplat's MCMC preset:
    /// 0.1; small splats start cheap to render and grow where the images need them).
    #[serde(default = "default_init_scale")]
    #[arg(skip = default_init_scale())]
    pub init_scale: f32,
    /// Seed of every random choice (initialisation, view order, MCMC sampling and noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Quick PSNR on (up to `eval_views` of) the test views every N steps (0: never).
    #[arg(long, default_value_t = 1000)]
    pub eval_every: u64,
    #[arg(skip = TrainConfig::default().eval_views)]
    pub eval_views: usize,
    /// Write a checkpoint every N steps (0: only at the end and on Ctrl-C).
    #[arg(long, default_value_t = 5000)]
    pub checkpoint_every: u64,
    /// Rewrite point_cloud.ply and progress.json every N steps, for `nvs view` to follow (0: only with
    /// the checkpoints).
    #[serde(default = "default_snapshot_every")]
    #[arg(long, default_value_t = default_snapshot_every())]
    pub snapshot_every: u64,
    /// Tiles of the training renders: auto (the faster of 16×16 and 8×8, timed on the run's own steps
    /// every 500 steps), 16 or 8. The image is the same; only the time differs. A resumed run takes
    /// the flag.
    #[serde(default)]
    #[arg(long, value_enum, default_value = "auto")]
    pub tiles: super::tiles::TileChoice,
    #[arg(skip = TrainConfig::default().sh_degree_interval)]
    pub sh_degree_interval: u64,
    #[arg(skip = TrainConfig::default().max_sh_degree)]
    pub max_sh_degree: u32,
    #[arg(skip = TrainConfig::default().ssim_weight)]
    pub ssim_weight: f32,
    #[arg(skip)]
    pub lr: LearningRates,
    #[arg(skip)]
    pub adam: AdamHyper,
    #[arg(skip)]
    pub mcmc: McmcSettings,
    /// Photometric optimisation of each held-out camera (Gaussians frozen) before scoring.
    #[serde(default)]
    #[command(flatten)]
    pub test_pose: crate::train::test_views::TestPoseSettings,
    /// The unit of length of the MCMC noise, the scale regulariser and the pose translation rates
    /// ([`crate::train::init::scene_length`]); set from the initial Gaussians when training starts.
    /// Absent in runs made before it, which keep the poses' own unit (1).
    #[serde(default)]
    #[arg(skip)]
    pub scene_length: Option<f32>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            scene: PathBuf::new(),
            steps: 30_000,
            downscale: None,
            max_size: None,
            max_gaussians: 1_000_000,
            background: [1.0; 3],
            pose_opt: false,
            init: InitKind::Known,
            weights: None,
            vggt: crate::sfm::vggt_init::VggtSettings::default(),
            align: crate::align::AlignMode::default(),
            features: Detector::default(),
            positioning: Positioning::default(),
            random_init_count: DEFAULT_RANDOM_INIT_COUNT,
            init_scale: default_init_scale(),
            seed: 0,
            eval_every: 1000,
            eval_views: 8,
            checkpoint_every: 5000,
            snapshot_every: default_snapshot_every(),
            tiles: Default::default(),
            sh_degree_interval: 1000,
            max_sh_degree: 3,
            ssim_weight: 0.2,
            lr: LearningRates::default(),
            adam: AdamHyper::default(),
            mcmc: McmcSettings::default(),
            test_pose: Default::default(),
            scene_length: None,
        }
    }
}

fn default_init_scale() -> f32 {
    0.1
}

/// `exp(lerp(ln a, ln b, t))`, 3DGS's `get_expon_lr_func` without delay.
pub fn log_lerp(a: f64, b: f64, t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    (a.ln() * (1.0 - t) + b.ln() * t).exp()
}

impl TrainConfig {
    /// The length unit the run trains in: [`TrainConfig::scene_length`], or 1 (the poses' own unit) for
    /// runs made before it.
    pub fn length_unit(&self) -> f32 {
        self.scene_length.unwrap_or(1.0)
    }

    /// Position learning rate at `step` (1-based), before the scene-extent factor.
    pub fn position_lr(&self, step: u64) -> f64 {
        log_lerp(
            self.lr.position_init,
            self.lr.position_final,
            step as f64 / self.steps.max(1) as f64,
        )
    }

    pub fn pose_lr(&self, step: u64) -> f64 {
        log_lerp(
            self.lr.pose_init,
            self.lr.pose_final,
            step as f64 / self.steps.max(1) as f64,
        )
    }

    /// How the model is rendered at `step` (on 16×16 tiles; the trainer picks its own tiles); after the
    /// last step, how the finished run renders.
    pub fn render_settings(&self, step: u64) -> crate::render::RenderSettings {
        crate::render::RenderSettings {
            background: self.background,
            active_sh_degree: self.active_sh_degree(step),
            tiles: crate::render::TileSize::Px16,
        }
    }

    /// Active SH degree at `step` (1-based): one more every `sh_degree_interval` steps (3DGS raises it at
    /// steps 1000, 2000, 3000).
    pub fn active_sh_degree(&self, step: u64) -> u32 {
        (step / self.sh_degree_interval.max(1)).min(u64::from(self.max_sh_degree)) as u32
    }

    /// The refine window `(start, stop)`, scaled from 500..25 000 of 30 000 steps.
    pub fn refine_window(&self) -> (u64, u64) {
        let scale = |s: u64| (s as f64 * self.steps as f64 / 30_000.0).round() as u64;
        (
            scale(self.mcmc.refine_start_of_30k),
            scale(self.mcmc.refine_stop_of_30k),
        )
    }

    /// Whether step (1-based, after its optimiser step) relocates and grows.
    pub fn is_refine_step(&self, step: u64) -> bool {
        let (start, stop) = self.refine_window();
        let every = self.mcmc.refine_every.max(1);
        step > start && step < stop && step.is_multiple_of(every)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Flags {
        #[command(flatten)]
        config: TrainConfig,
    }

    #[test]
    fn the_flags_default_to_the_config_defaults() {
        let parsed = <Flags as clap::Parser>::parse_from(["nvs", "scene"]).config;
        assert_eq!(
            parsed,
            TrainConfig {
                scene: PathBuf::from("scene"),
                ..TrainConfig::default()
            }
        );
    }

    #[test]
    fn schedules_follow_3dgs() {
        let c = TrainConfig {
            steps: 30_000,
            ..Default::default()
        };
        assert!((c.position_lr(0) - 1.6e-4).abs() < 1e-12);
        assert!((c.position_lr(30_000) - 1.6e-6).abs() < 1e-14);
        assert!((c.position_lr(15_000) - 1.6e-5).abs() < 1e-12);
        assert!((c.pose_lr(30_000) - 1e-5).abs() < 1e-15);
        assert_eq!(
            [999, 1000, 2500, 3000, 9000].map(|s| c.active_sh_degree(s)),
            [0, 1, 2, 3, 3]
        );
        assert_eq!(c.refine_window(), (500, 25_000));
        assert!(
            c.is_refine_step(600)
                && !c.is_refine_step(500)
                && !c.is_refine_step(25_000)
                && !c.is_refine_step(650)
        );
        let short = TrainConfig {
            steps: 3000,
            ..Default::default()
        };
        assert_eq!(short.refine_window(), (50, 2500));
        assert!(short.is_refine_step(100) && short.is_refine_step(2400) && !short.is_refine_step(2500));
    }
}
