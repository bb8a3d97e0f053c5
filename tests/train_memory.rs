//! Training holds its memory: after a few hundred steps (kernels compiled, buffers sized, every SH band
//! and refinement seen) the process stops growing. Alone in its test binary, since it reads the
//! process's resident memory.

use std::sync::Arc;

use nvs::camera::Camera;
use nvs::gpu::GpuContext;
use nvs::io::rss_mib;
use nvs::render::rasterizer::Rasterizer;
use nvs::train::config::TrainConfig;
use nvs::train::trainer::Trainer;
use rand::SeedableRng;

mod common;
use common::{object, orbit_cameras, synthetic_scene};

#[test]
fn training_memory_stays_flat() {
    let Some(_) = rss_mib() else {
        eprintln!("no /proc/self/status here: nothing to measure");
        return;
    };
    let ctx = GpuContext::new().unwrap();
    let raster = Arc::new(Rasterizer::new(&ctx).unwrap());
    let dir = std::env::temp_dir().join(format!("nvs-train-memory-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let scene = synthetic_scene(&ctx, &raster, &dir, &object(300, 3), &orbit_cameras(8, 48));
    let steps = 2000;
    let mut config = TrainConfig {
        scene: dir.clone(),
        steps,
        max_gaussians: 600,
        random_init_count: 400,
        eval_every: 0,
        checkpoint_every: 0,
        sh_degree_interval: 50,
        pose_opt: true,
        ..Default::default()
    };
    config.mcmc.refine_every = 50;
    let cameras: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let initial = nvs::train::init::random_in_camera_bounds(&cameras, 400, config.init_scale, &mut rng);
    let mut trainer = Trainer::new(&ctx, Some(raster), config, &scene, &initial, None).unwrap();
    let warm_up = 300;
    let mut after_warm_up = 0.0;
    for step in 1..=steps {
        trainer.step(step % 10 == 0).unwrap();
        if step == warm_up {
            ctx.wait();
            after_warm_up = rss_mib().unwrap();
        }
    }
    ctx.wait();
    let after_last = rss_mib().unwrap();
    eprintln!(
        "RSS {after_warm_up:.1} MiB after step {warm_up}, {after_last:.1} MiB after step {steps} ({} Gaussians)",
        trainer.params.count
    );
    // A leak of a few kilobytes per step would pass; the driver's megabyte per step would not.
    assert!(
        after_last - after_warm_up < 16.0,
        "training grew by {:.1} MiB over steps {warm_up}..{steps}",
        after_last - after_warm_up
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
