//! Training end to end on tiny synthetic scenes (lavapipe-sized): the loss falls, the run folder holds its
//! files and the PLY round-trips, resuming equals training straight through, and pose refinement brings
//! perturbed cameras back.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use glam::{Mat4, Vec3};
use nvs::camera::Camera;
use nvs::gpu::GpuContext;
use nvs::metrics::eval::LpipsModels;
use nvs::render::Gaussians;
use nvs::render::rasterizer::Rasterizer;
use nvs::run::training::train;
use nvs::run::{RunFolder, RunMetrics, TrainJob};
use nvs::scene::{Scene, Split};
use nvs::train::checkpoint::Checkpoint;
use nvs::train::config::TrainConfig;
use nvs::train::pose::pose_error;
use nvs::train::trainer::{Footprint, Trainer};
use rand::{RngExt, SeedableRng};
use std::sync::Arc;

mod common;
use common::{object, orbit_cameras, synthetic_scene};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn small_config(scene: &Path, steps: u64) -> TrainConfig {
    let mut config = TrainConfig {
        scene: scene.to_path_buf(),
        steps,
        max_gaussians: 600,
        random_init_count: 400,
        eval_every: 0,
        checkpoint_every: 0,
        sh_degree_interval: 40,
        seed: 5,
        ..Default::default()
    };
    config.mcmc.refine_every = 20;
    config.test_pose.steps = 20;
    config
}

fn random_init(scene: &Scene, config: &TrainConfig) -> Gaussians {
    let cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    nvs::train::init::random_in_camera_bounds(
        &cams,
        config.random_init_count as usize,
        config.init_scale,
        &mut rng,
    )
}

#[test]
fn tiny_training_lowers_the_loss_and_writes_the_run_folder() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("e2e");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(300, 1),
        &orbit_cameras(16, 40),
    );
    let config = small_config(&scene.root, 240);
    let run = dir.join("run");
    // The loss of the first steps, for comparison.
    let mut first = Trainer::new(
        &ctx,
        Some(raster.clone()),
        config.clone(),
        &scene,
        &random_init(&scene, &config),
        None,
    )
    .unwrap();
    let mut early = Vec::new();
    for _ in 0..12 {
        first.step(true).unwrap();
        early.push(first.last_loss().unwrap());
    }
    drop(first);
    let never = AtomicBool::new(false);
    let lpips = LpipsModels::none("not needed in tests");
    let folder = RunFolder::new(&run);
    let job = TrainJob {
        ctx: &ctx,
        rasterizer: Some(raster.clone()),
        config: &config,
        scene: &scene,
        run: &folder,
        resume: false,
        cameras_seconds: 0.0,
        interrupt: &never,
        stop_after: None,
        lpips: &lpips,
    };
    let outcome = train(&job, || Ok(random_init(&scene, &config))).unwrap();
    let early_mean = early.iter().sum::<f32>() / early.len() as f32;
    let final_loss = outcome.final_loss.unwrap();
    assert!(final_loss < 0.6 * early_mean, "loss {early_mean} → {final_loss}");
    assert_eq!(outcome.steps, 240);
    assert!(!outcome.interrupted);
    // MCMC grew the count towards the cap.
    assert!(
        outcome.gaussians > 400 && outcome.gaussians <= 600,
        "{} Gaussians",
        outcome.gaussians
    );
    let report = outcome.report.unwrap();
    assert_eq!(report.views, 4);
    assert!(report.psnr > 12.0, "test PSNR {}", report.psnr);

    // The run folder.
    for path in [
        folder.config(),
        folder.cameras(),
        folder.point_cloud(),
        folder.metrics(),
        folder.checkpoint(),
    ] {
        assert!(path.is_file(), "{} is missing", path.display());
    }
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(folder.metrics()).unwrap()).unwrap();
    for key in [
        "psnr",
        "ssim",
        "lpips_alex",
        "lpips_vgg",
        "views",
        "steps",
        "gaussians",
        "train_seconds",
    ] {
        assert!(metrics.get(key).is_some(), "metrics.json lacks {key}");
    }
    assert!(metrics["lpips_alex"].is_null() && metrics["steps"] == 240);
    let saved: TrainConfig =
        serde_json::from_str(&std::fs::read_to_string(folder.config()).unwrap()).unwrap();
    // config.json also holds the length unit the trainer set (the median camera distance, about 4).
    let length = saved.scene_length.expect("config.json holds the length unit");
    assert!((length - 4.0).abs() < 0.5, "length unit {length}");
    assert_eq!(
        saved,
        TrainConfig {
            scene_length: Some(length),
            ..config.clone()
        }
    );
    let cams = nvs::scene::poses_json::read_poses_json(&folder.cameras()).unwrap();
    assert_eq!(cams.len(), 16);
    // PLY round trip: the file holds exactly the checkpoint's parameters.
    let ply = nvs::io::ply::read_gaussians(&folder.point_cloud()).unwrap();
    let ck = Checkpoint::load(&folder.checkpoint()).unwrap();
    let from_ck = nvs::train::params::groups_to_gaussians(3, ck.params);
    assert_eq!(ply, from_ck);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn resume_continues_like_a_straight_run() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("resume");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(200, 2),
        &orbit_cameras(8, 32),
    );
    let mut config = small_config(&scene.root, 60);
    config.pose_opt = true;
    let lpips = LpipsModels::none("not needed in tests");
    let never = AtomicBool::new(false);
    let init = || Ok(random_init(&scene, &config));
    let straight = RunFolder::new(dir.join("straight"));
    let split = RunFolder::new(dir.join("split"));
    let job = TrainJob {
        ctx: &ctx,
        rasterizer: Some(raster.clone()),
        config: &config,
        scene: &scene,
        run: &straight,
        resume: false,
        cameras_seconds: 0.0,
        interrupt: &never,
        stop_after: None,
        lpips: &lpips,
    };
    train(&job, init).unwrap();
    let first_half = TrainJob {
        rasterizer: Some(raster.clone()),
        run: &split,
        stop_after: Some(30),
        ..job
    };
    let part = train(&first_half, init).unwrap();
    assert!(part.interrupted && part.steps == 30 && part.report.is_none());
    // The checkpoint keeps the screen radii recorded since the last refinement, and restores them.
    let mid = Checkpoint::load(&split.checkpoint()).unwrap();
    let radii = mid
        .screen_radii
        .clone()
        .expect("the checkpoint keeps the screen radii");
    assert_eq!(radii.len(), mid.count as usize);
    assert!(radii.iter().any(|&r| r > 0), "no radius recorded in 10 steps");
    let restored = mid.restore(&ctx, config.max_gaussians).unwrap();
    assert_eq!(restored.download_screen_radii(&ctx), radii);
    let second_half = TrainJob {
        rasterizer: Some(raster.clone()),
        run: &split,
        resume: true,
        ..job
    };
    let rest = train(&second_half, init).unwrap();
    assert_eq!((rest.start_step, rest.steps), (30, 60));
    // The run's stage times carry across the resume: metrics.json holds the training time of both
    // processes and the cameras time of the first.
    let (first_seconds, cameras_seconds) = (
        mid.train_seconds.expect("the checkpoint keeps the training time"),
        mid.cameras_seconds
            .expect("the checkpoint keeps the cameras time"),
    );
    assert!(
        first_seconds >= part.train_seconds,
        "{first_seconds} < {}",
        part.train_seconds
    );
    let metrics: RunMetrics =
        serde_json::from_str(&std::fs::read_to_string(split.metrics()).unwrap()).unwrap();
    let total = metrics
        .train_seconds
        .expect("metrics.json holds the training time");
    assert!(
        total >= first_seconds + rest.train_seconds,
        "train_seconds {total} < {first_seconds} + {}",
        rest.train_seconds
    );
    assert!(rest.total_train_seconds.is_some_and(|t| (t - total).abs() < 1e-9));
    assert_eq!(metrics.cameras_seconds, Some(cameras_seconds));
    let a = Checkpoint::load(&straight.checkpoint()).unwrap();
    let b = Checkpoint::load(&split.checkpoint()).unwrap();
    assert_eq!((a.step, a.count), (b.step, b.count));
    // GPU float atomics add in any order, so the runs agree within float tolerance, not bit for bit;
    // MCMC relocation can then pick a different sample for a few rows, so a small share of values may
    // differ more.
    let share_off = |x: &[f32], y: &[f32], tol: f32| {
        x.iter().zip(y).filter(|(x, y)| (*x - *y).abs() > tol).count() as f64 / x.len().max(1) as f64
    };
    for gi in 0..5 {
        let off = share_off(&a.params[gi], &b.params[gi], 1e-2);
        assert!(
            off <= 0.02,
            "{:.1} % of group {gi} differs by more than 1e-2",
            off * 100.0
        );
        let scale = a.exp_avg[gi].iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let off_m = share_off(&a.exp_avg[gi], &b.exp_avg[gi], 1e-2 * scale + 1e-9);
        assert!(
            off_m <= 0.02,
            "{:.1} % of exp_avg of group {gi} differs (scale {scale})",
            off_m * 100.0
        );
    }
    for (ra, rb) in a.poses.residuals.iter().zip(&b.poses.residuals) {
        for (x, y) in ra.iter().zip(rb) {
            assert!((x - y).abs() < 1e-4, "pose residuals {x} vs {y}");
        }
    }
    assert_eq!(a.poses.steps, b.poses.steps);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pose_refinement_recovers_perturbed_cameras() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("pose");
    let truth = object(400, 3);
    let cameras = orbit_cameras(5, 48);
    let scene = synthetic_scene(&ctx, &raster, &dir.join("scene"), &truth, &cameras);
    // Perturb the training cameras: 2° about a random axis and 2 % of the extent (radius 4).
    let mut noisy = scene.clone();
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    for view in noisy.views.iter_mut().filter(|v| v.split == Split::Train) {
        let axis = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        let shift = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize()
            * 0.08;
        let c2w = view.camera.camera_to_world()
            * Mat4::from_translation(shift)
            * Mat4::from_axis_angle(axis, 2f32.to_radians());
        view.camera = Camera::from_camera_to_world(
            view.camera.width,
            view.camera.height,
            [view.camera.fx, view.camera.fy, view.camera.cx, view.camera.cy],
            c2w,
        );
    }
    // Gaussians frozen (every Gaussian learning rate 0, no noise, no regularisers, no refinement).
    let mut config = small_config(&scene.root, 450);
    config.pose_opt = true;
    config.lr.position_init = 1e-30;
    config.lr.position_final = 1e-30;
    config.lr.sh_dc = 0.0;
    config.lr.sh_rest = 0.0;
    config.lr.opacity = 0.0;
    config.lr.scale = 0.0;
    config.lr.rotation = 0.0;
    config.mcmc.noise_lr = 0.0;
    config.mcmc.opacity_reg = 0.0;
    config.mcmc.scale_reg = 0.0;
    config.mcmc.refine_every = 1_000_000;
    config.lr.pose_init = 4e-3;
    config.lr.pose_final = 4e-4;
    let mut trainer = Trainer::new(&ctx, Some(raster.clone()), config, &noisy, &truth, None).unwrap();
    let truth_cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let errors = |t: &Trainer| -> (f64, f64) {
        let errs: Vec<(f64, f64)> = (0..truth_cams.len())
            .map(|i| pose_error(&t.train_camera(i), &truth_cams[i]))
            .collect();
        let n = errs.len() as f64;
        (
            errs.iter().map(|e| e.0).sum::<f64>() / n,
            errs.iter().map(|e| e.1).sum::<f64>() / n,
        )
    };
    let (angle0, dist0) = errors(&trainer);
    assert!((angle0 - 2.0).abs() < 0.2, "initial rotation error {angle0}°");
    for _ in 0..450 {
        trainer.step(false).unwrap();
    }
    let (angle1, dist1) = errors(&trainer);
    eprintln!("pose refinement: rotation {angle0:.3}° → {angle1:.3}°, centre {dist0:.4} → {dist1:.4}");
    assert!(angle1 < 0.4 * angle0, "rotation error {angle0}° → {angle1}°");
    assert!(dist1 < 0.4 * dist0, "centre error {dist0} → {dist1}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The checkpoint a run writes (each tensor downloaded from the GPU as it is written) holds what the
/// trainer's host capture holds, and is the file that capture saves.
#[test]
fn the_streamed_checkpoint_is_the_captured_one() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("streamed");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(200, 4),
        &orbit_cameras(6, 32),
    );
    let mut config = small_config(&scene.root, 30);
    config.pose_opt = true;
    let initial = random_init(&scene, &config);
    let mut trainer = Trainer::new(&ctx, Some(raster.clone()), config, &scene, &initial, None).unwrap();
    for _ in 0..30 {
        trainer.step(false).unwrap();
    }
    let (streamed, captured) = (dir.join("streamed.safetensors"), dir.join("captured.safetensors"));
    trainer.save_checkpoint(&streamed, Some(1.5), Some(0.25)).unwrap();
    let ck = Checkpoint {
        train_seconds: Some(1.5),
        cameras_seconds: Some(0.25),
        ..trainer.checkpoint()
    };
    // Trained state: every group's second moments and the pose refiner's moved.
    assert!(ck.exp_avg_sq.iter().all(|g| g.iter().any(|&v| v > 0.0)));
    assert!(ck.poses.steps.iter().any(|&s| s > 0));
    ck.save(&captured).unwrap();
    assert_eq!(Checkpoint::load(&streamed).unwrap(), ck);
    let size = |p: &Path| std::fs::metadata(p).unwrap().len();
    assert_eq!(size(&streamed), size(&captured));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The trainer hands each view's mask to the loss: where every mask counts nothing, every step's loss is
/// exactly zero; where half of each image counts, it is not.
#[test]
fn masks_decide_which_pixels_train() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("masks");
    let mut scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(300, 1),
        &orbit_cameras(8, 40),
    );
    let config = small_config(&scene.root, 5);
    let initial = random_init(&scene, &config);
    let losses = |scene: &Scene| -> Vec<f32> {
        let mut trainer =
            Trainer::new(&ctx, Some(raster.clone()), config.clone(), scene, &initial, None).unwrap();
        (0..5)
            .map(|_| {
                trainer.step(true).unwrap();
                trainer.last_loss().unwrap()
            })
            .collect()
    };
    let unmasked = losses(&scene);
    for (name, counts) in [("none.png", 0u8), ("left.png", 1)] {
        // nerfstudio's masks are often 0 and 1, not 0 and 255: both count where they are not black.
        image::GrayImage::from_fn(40, 40, |x, _| image::Luma([if x < 20 { counts } else { 0 }]))
            .save(dir.join(name))
            .unwrap();
    }
    for view in &mut scene.views {
        view.mask_path = Some(dir.join("none.png"));
    }
    assert_eq!(losses(&scene), vec![0.0; 5]);
    for view in &mut scene.views {
        view.mask_path = Some(dir.join("left.png"));
    }
    let half = losses(&scene);
    assert!(
        half.iter().zip(&unmasked).all(|(h, u)| *h > 0.0 && h < u),
        "half-masked losses {half:?} against {unmasked:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Trains `scene` from `initial` for `steps` steps (pose refinement on) and returns the checkpoint.
fn train_steps(
    ctx: &GpuContext,
    raster: &Arc<Rasterizer>,
    config: TrainConfig,
    scene: &Scene,
    initial: &Gaussians,
    steps: usize,
) -> Checkpoint {
    let mut trainer = Trainer::new(ctx, Some(raster.clone()), config, scene, initial, None).unwrap();
    for _ in 0..steps {
        trainer.step(false).unwrap();
    }
    trainer.checkpoint()
}

/// The tile size changes what a step costs, not what it trains: 8×8 and 16×16 training agree within
/// the tolerance of the GPU's float atomics, and `auto` probes both at step 10 and trains on the one
/// it timed faster.
#[test]
fn both_tile_sizes_train_alike() {
    use nvs::render::TileSize;
    use nvs::train::tiles::{PROBE_ORDER, TileChoice};
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("tiles");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(200, 9),
        &orbit_cameras(8, 48),
    );
    let config = small_config(&scene.root, 40);
    let initial = random_init(&scene, &config);
    let trained = |tiles: TileChoice| {
        let config = TrainConfig {
            tiles,
            ..config.clone()
        };
        let mut trainer = Trainer::new(&ctx, Some(raster.clone()), config, &scene, &initial, None).unwrap();
        let mut probes = Vec::new();
        for _ in 0..30 {
            trainer.step(false).unwrap();
            if let Some(probe) = trainer.tiles.last
                && probes.last() != Some(&probe)
            {
                probes.push(probe);
            }
        }
        (trainer.checkpoint(), probes)
    };
    let (sixteen, none) = trained(TileChoice::Px16);
    assert!(none.is_empty(), "a fixed size probed: {none:?}");
    let (eight, _) = trained(TileChoice::Px8);
    let (auto, probes) = trained(TileChoice::Auto);
    assert_eq!(probes.len(), 1, "{probes:?}");
    let probe = probes[0];
    assert_eq!(probe.step, 10);
    assert!(
        probe.seconds.iter().all(|&s| s > 0.0 && s.is_finite()),
        "{probe:?}"
    );
    let faster = if probe.seconds[1] < probe.seconds[0] {
        TileSize::Px8
    } else {
        TileSize::Px16
    };
    assert_eq!(probe.chosen, faster);
    assert_eq!(PROBE_ORDER.iter().filter(|&&t| t == TileSize::Px8).count(), 4);
    let share_off = |x: &[f32], y: &[f32], tol: f32| {
        x.iter().zip(y).filter(|(x, y)| (*x - *y).abs() > tol).count() as f64 / x.len().max(1) as f64
    };
    for other in [&eight, &auto] {
        assert_eq!((other.step, other.count), (sixteen.step, sixteen.count));
        for gi in 0..5 {
            let off = share_off(&sixteen.params[gi], &other.params[gi], 1e-2);
            assert!(
                off <= 0.02,
                "{:.1} % of group {gi} differs by more than 1e-2",
                off * 100.0
            );
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The same capture in another unit of length (every position × 10, as metres against decimetres)
/// trains to the same Gaussians and camera corrections, scaled: the MCMC noise, the scale regulariser and
/// the pose translation rate are in the scene's length unit. With the constants in the poses' own unit
/// (as 3DGS-MCMC states them, `scene_length` 1) the two runs part.
#[test]
fn training_does_not_depend_on_the_unit_of_length() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("units");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(200, 4),
        &orbit_cameras(8, 32),
    );
    let k = 10.0f32;
    let mut scaled = scene.clone();
    for view in &mut scaled.views {
        view.camera.translation *= k;
    }
    let mut config = small_config(&scene.root, 60);
    config.pose_opt = true;
    // Every other Gaussian nearly dead, so the noise (gated by opacity) moves many of them.
    let mut initial = random_init(&scene, &config);
    for o in initial.raw_opacities.iter_mut().step_by(2) {
        *o = (0.01f32 / 0.99).ln();
    }
    let mut initial_scaled = initial.clone();
    for m in &mut initial_scaled.means {
        *m = m.map(|v| v * k);
    }
    for s in &mut initial_scaled.log_scales {
        *s = s.map(|v| v + k.ln());
    }
    let length = nvs::train::init::scene_length(
        &scene.train_views().map(|v| v.camera).collect::<Vec<_>>(),
        &initial.means,
    );
    assert!(
        (length - 4.0).abs() < 0.5,
        "length unit {length} (cameras at radius 4)"
    );

    // The share of values of the scaled run, brought back to the first run's unit, off by more than
    // `tol` (relative to each group's range of values).
    let compare = |a: &Checkpoint, b: &Checkpoint, tol: f32| -> Vec<f64> {
        assert_eq!(a.count, b.count);
        let mut shares = Vec::new();
        for gi in 0..5 {
            let back = |gi: usize, v: f32| match gi {
                0 => v / k,
                1 => v - k.ln(),
                _ => v,
            };
            let range = a.params[gi].iter().fold(0.0f32, |m, x| m.max(x.abs())).max(1e-6);
            let off = a.params[gi]
                .iter()
                .zip(&b.params[gi])
                .filter(|(x, y)| (**x - back(gi, **y)).abs() > tol * range)
                .count();
            shares.push(off as f64 / a.params[gi].len().max(1) as f64);
        }
        let (mut worst_t, mut worst_r) = (0.0f64, 0.0f64);
        for (ra, rb) in a.poses.residuals.iter().zip(&b.poses.residuals) {
            for i in 0..3 {
                worst_t = worst_t.max((ra[i] - rb[i] / f64::from(k)).abs());
            }
            for i in 3..9 {
                worst_r = worst_r.max((ra[i] - rb[i]).abs());
            }
        }
        shares.push(worst_t);
        shares.push(worst_r);
        shares
    };

    let a = train_steps(&ctx, &raster, config.clone(), &scene, &initial, 60);
    let b = train_steps(&ctx, &raster, config.clone(), &scaled, &initial_scaled, 60);
    assert_eq!(a.scene_length, Some(length));
    assert!((b.scene_length.unwrap() / (k * length) - 1.0).abs() < 1e-5);
    let same = compare(&a, &b, 1e-2);
    eprintln!("unit-free: shares off per group and worst pose differences {same:?}");
    for (gi, share) in same[..5].iter().enumerate() {
        assert!(*share <= 0.02, "{:.1} % of group {gi} differs", share * 100.0);
    }
    assert!(
        same[5] < 1e-4 && same[6] < 1e-4,
        "pose residuals differ: {same:?}"
    );

    // The constants in the poses' own unit: the decimetre run moves its nearly dead Gaussians
    // 100 times as far (relative to the scene) and pulls its scales 10 times as hard.
    let mut own_unit = config.clone();
    own_unit.scene_length = Some(1.0);
    let a1 = train_steps(&ctx, &raster, own_unit.clone(), &scene, &initial, 60);
    let b1 = train_steps(&ctx, &raster, own_unit, &scaled, &initial_scaled, 60);
    let apart = compare(&a1, &b1, 1e-2);
    eprintln!("own unit: shares off per group and worst pose differences {apart:?}");
    assert!(
        apart[0] > 0.2,
        "positions agree without the length unit: {apart:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// What [`footprint_and_psnr`] measures of one training.
struct FootprintRun {
    /// The footprint of the steps before the first refinement.
    first: Footprint,
    /// The footprint of the last 50 steps.
    last: Footprint,
    /// The mean test PSNR at the end.
    psnr: f64,
    /// Seconds per step of the last 50 (printed, not asserted).
    seconds: f64,
}

/// Trains `scene` from `initial` for `config.steps` steps.
fn footprint_and_psnr(
    ctx: &GpuContext,
    raster: &Arc<Rasterizer>,
    config: TrainConfig,
    scene: &Scene,
    initial: &Gaussians,
) -> FootprintRun {
    let steps = config.steps;
    let first_refinement = config.mcmc.refine_every;
    let mut trainer = Trainer::new(ctx, Some(raster.clone()), config, scene, initial, None).unwrap();
    let mut started = std::time::Instant::now();
    let mut first = Footprint::default();
    for step in 1..=steps {
        if step == first_refinement {
            first = trainer.take_footprint();
        }
        if step == steps - 49 {
            ctx.wait();
            trainer.take_footprint();
            started = std::time::Instant::now();
        }
        trainer.step(false).unwrap();
    }
    ctx.wait();
    let seconds = started.elapsed().as_secs_f64() / 50.0;
    FootprintRun {
        first,
        last: trainer.take_footprint(),
        psnr: trainer.quick_psnr().unwrap().unwrap(),
        seconds,
    }
}

/// A few initial splats far larger than the scene, and a few just before a camera, cost every render
/// that sees them. The refinements relocate them (MCMC's relocation, as for dead Gaussians), so after a
/// few hundred steps the renders cost what they cost without them, and the PSNR is no worse. The cost is
/// measured by the rasterizer's own counters (intersections: the work of a render), not by the clock.
#[test]
fn giant_splats_are_relocated() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("giant");
    // Large enough images (25 tiles) that a splat over all of one costs many times a normal one.
    let cameras = orbit_cameras(12, 80);
    let scene = synthetic_scene(&ctx, &raster, &dir.join("scene"), &object(300, 7), &cameras);
    let mut config = small_config(&scene.root, 300);
    // The runs' counters are compared, so all render on the same tiles.
    config.tiles = nvs::train::tiles::TileChoice::Px16;
    let initial = random_init(&scene, &config);
    let mut giant = initial.clone();
    // 40 of the 400 with σ 40 (ten times the cameras' distance to the object), opaque.
    for i in 0..40 {
        giant.log_scales[i] = [40f32.ln(); 3];
        giant.raw_opacities[i] = 3.0;
    }
    // 10 of normal size 0.2 units in front of a training camera.
    let train_cameras: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let (centre, ahead) = {
        let c2w = train_cameras[0].camera_to_world();
        (c2w.w_axis.truncate(), c2w.z_axis.truncate())
    };
    for i in 40..50 {
        giant.means[i] = (centre + 0.2 * ahead + 0.01 * (i as f32) * Vec3::X).to_array();
        giant.log_scales[i] = [0.1f32.ln(); 3];
        giant.raw_opacities[i] = 3.0;
    }

    let base_run = footprint_and_psnr(&ctx, &raster, config.clone(), &scene, &initial);
    let bounded_run = footprint_and_psnr(&ctx, &raster, config.clone(), &scene, &giant);
    let mut unbounded_config = config.clone();
    unbounded_config.mcmc.max_world_scale = f32::INFINITY;
    unbounded_config.mcmc.max_screen_share = f32::INFINITY;
    let unbounded_run = footprint_and_psnr(&ctx, &raster, unbounded_config, &scene, &giant);
    for (what, run) in [
        ("without giants", &base_run),
        ("giants, bounded", &bounded_run),
        ("giants, unbounded", &unbounded_run),
    ] {
        for (when, f) in [("first 99 steps", run.first), ("last 50 steps", run.last)] {
            eprintln!(
                "{what}, {when}: {:.2} intersections per pixel, {:.2} tiles per splat, largest radius {} px, \
                 {:.1} % of the intersections above the bound",
                f.intersections_per_pixel,
                f.tiles_per_splat,
                f.max_screen_radius,
                100.0 * f.oversized_share,
            );
        }
        eprintln!(
            "{what}: PSNR {:.2} dB, {:.1} ms/step",
            run.psnr,
            1e3 * run.seconds
        );
    }
    let (base, base_psnr) = (base_run.last, base_run.psnr);
    let (bounded, bounded_psnr) = (bounded_run.last, bounded_run.psnr);
    let (unbounded, unbounded_psnr) = (unbounded_run.last, unbounded_run.psnr);
    // Without the bound some giants are still there and in the way: the case is a real one.
    assert!(
        unbounded.max_screen_radius > 10 * base.max_screen_radius && unbounded_psnr < base_psnr - 2.0,
        "without the bound the giant splats did no harm: {unbounded:?}, {unbounded_psnr:.2} dB against \
         {base:?}, {base_psnr:.2} dB"
    );
    assert!(
        bounded.intersections_per_pixel < 1.2 * base.intersections_per_pixel
            && bounded.tiles_per_splat < 1.2 * base.tiles_per_splat
            && bounded.max_screen_radius < 2 * base.max_screen_radius,
        "giant splats still cost after {} steps: {bounded:?} vs {base:?} without them",
        config.steps
    );
    // The trainer's warning sees the giants before the first refinement and not after.
    assert!(
        bounded_run.first.oversized_share > 10.0 * base_run.first.oversized_share.max(0.01),
        "the giants' share of the intersections went unseen: {:?} against {:?} without them",
        bounded_run.first,
        base_run.first
    );
    assert!(
        !bounded.is_costly(),
        "the bounded run's renders count as costly: {bounded:?}"
    );
    assert!(
        bounded_psnr > base_psnr - 0.5,
        "PSNR {bounded_psnr:.2} dB with giant splats against {base_psnr:.2} dB without"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A Gaussian budget beyond what the adapter binds in one buffer is lowered when training starts, so
/// MCMC's growth never asks for a buffer the adapter refuses mid-run.
#[test]
fn gaussian_budget_fits_the_adapter() {
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = temp_dir("budget");
    let scene = synthetic_scene(
        &ctx,
        &raster,
        &dir.join("scene"),
        &object(100, 2),
        &orbit_cameras(4, 24),
    );
    let mut config = small_config(&scene.root, 5);
    config.max_gaussians = u32::MAX;
    let cap = nvs::train::trainer::adapter_gaussian_cap(&ctx, config.max_sh_degree);
    let row_bytes = 3 * nvs::render::sh_coeffs(config.max_sh_degree) as u64 * 4;
    assert!(u64::from(cap) * row_bytes <= ctx.limits.max_storage_buffer_binding_size);
    assert!(
        u64::from(cap + 1) * row_bytes
            > ctx
                .limits
                .max_storage_buffer_binding_size
                .min(ctx.limits.max_buffer_size)
    );
    let initial = random_init(&scene, &config);
    let mut trainer = Trainer::new(&ctx, Some(raster), config, &scene, &initial, None).unwrap();
    assert_eq!(trainer.gaussian_cap, cap);
    for _ in 0..5 {
        trainer.step(false).unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
