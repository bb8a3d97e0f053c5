//! The scene a run trains on, with its cameras (the scene's own, or estimated into `RUN/sfm` when it
//! has none), and the Gaussians it starts from.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use rand::SeedableRng;

use super::RunFolder;
use crate::camera::Camera;
use crate::render::Gaussians;
use crate::scene::{LoadOptions, Scene, SceneError};
use crate::sfm::Initializer;
use crate::train::config::{InitKind, TrainConfig};

/// A posed scene without points starts from points triangulated with its cameras when at least this
/// many pass the checks (else from random Gaussians).
const MIN_TRIANGULATED_POINTS: usize = 100;

/// How the run's images are loaded.
pub fn load_options(config: &TrainConfig) -> LoadOptions {
    LoadOptions {
        downscale: config.downscale,
        max_size: config.max_size,
        background: config.background,
    }
}

/// The scene of a new or resumed run. A folder of images only (or `--init features|vggt`) goes through
/// the COLMAP-free path, which writes its cameras into `RUN/sfm`; a resumed run keeps the cameras it
/// was trained with there.
pub fn load_for_training(config: &TrainConfig, run: &RunFolder, resume: bool) -> Result<Scene> {
    let options = load_options(config);
    let estimated = run.sfm().join("poses.json");
    // The photos, when the scene's loader has listed them already.
    let estimate = |photos: Option<Vec<PathBuf>>| -> Result<Scene> {
        if resume && estimated.is_file() {
            crate::errln!("cameras: {} (the run's own estimate)", estimated.display());
            return load_estimated(config, run, &options);
        }
        let photos = match photos {
            Some(photos) => photos,
            None => crate::scene::scene_photos(&config.scene)?,
        };
        estimate_cameras(config, run, &options, photos)
    };
    if config.init != InitKind::Known {
        return estimate(None);
    }
    match Scene::load(&config.scene, &options) {
        // Only a folder without cameras is taken apart here; any other error keeps its context.
        Err(e) if matches!(e.downcast_ref::<SceneError>(), Some(SceneError::NoPoses { .. })) => {
            match e.downcast::<SceneError>() {
                Ok(SceneError::NoPoses { images, .. }) => estimate(Some(images)),
                Ok(other) => Err(other.into()),
                Err(e) => Err(e),
            }
        }
        loaded => loaded,
    }
}

/// The scene a finished run was trained on, loaded as the run loaded it (for `nvs eval` and `nvs
/// render`). A COLMAP-free run's cameras are its own (RUN/sfm).
pub fn load_trained(config: &TrainConfig, run: &RunFolder) -> Result<Scene> {
    let options = load_options(config);
    match Scene::load(&config.scene, &options) {
        Err(e) if matches!(e.downcast_ref::<SceneError>(), Some(SceneError::NoPoses { .. })) => {
            Scene::load_estimated(&run.sfm(), &config.scene, &options)
        }
        loaded => loaded,
    }
    .with_context(|| format!("loading the run's scene {}", config.scene.display()))
}

fn load_estimated(config: &TrainConfig, run: &RunFolder, options: &LoadOptions) -> Result<Scene> {
    Scene::load_estimated(&run.sfm(), &config.scene, options)
        .with_context(|| format!("loading the estimated cameras in {}", run.sfm().display()))
}

/// The COLMAP-free camera stage of a run: the cameras of the scene folder's images, written into
/// `RUN/sfm`, and the scene with them, starting from the points two training images see.
fn estimate_cameras(
    config: &TrainConfig,
    run: &RunFolder,
    options: &LoadOptions,
    images: Vec<PathBuf>,
) -> Result<Scene> {
    let folder = config.scene.as_path();
    let init = match config.init {
        InitKind::Vggt => Initializer::Vggt {
            weights: config
                .weights
                .clone()
                .context("--init vggt needs --weights FILE (VGGT-1B model.safetensors)")?,
            settings: config.vggt.clone(),
            align: config.align,
        },
        InitKind::Known | InitKind::Features => Initializer::Features {
            focal: None,
            detector: config.features,
            max_image_size: crate::features::DEFAULT_MAX_IMAGE_SIZE,
            positioning: config.positioning,
            align: config.align,
        },
    };
    if images.len() < 2 {
        bail!(
            "{} holds {} image(s); at least two are needed",
            folder.display(),
            images.len()
        );
    }
    crate::errln!(
        "estimating cameras for {} images of {} (COLMAP-free, {})",
        images.len(),
        folder.display(),
        if config.init == InitKind::Vggt {
            "VGGT"
        } else {
            "features"
        }
    );
    let reconstruction = init
        .estimate(&images, true)
        .with_context(|| format!("estimating cameras for {}", folder.display()))?;
    // poses.json names the images relative to the folder they came from (as `nvs poses` does); the
    // run's config.json holds that folder's absolute path.
    let files = crate::scene::relative_names(&images, folder);
    crate::sfm::export::write_reconstruction(&reconstruction, &files, folder, &run.sfm())?;
    let mut scene = load_estimated(config, run, options)?;
    // The Gaussians start from the points that two training images see, as a run with known poses
    // triangulates its training images only: the held-out images must not shape the model. Depth
    // points (VGGT) carry no observations and are all kept.
    let training: HashSet<&str> = scene.train_views().map(|v| v.name.as_str()).collect();
    let is_training: Vec<bool> = files.iter().map(|f| training.contains(f.as_str())).collect();
    let mut cloud = reconstruction
        .point_cloud(|images| images.is_empty() || images.iter().filter(|&&i| is_training[i]).count() >= 2);
    let mut line = format!(
        "initial points: {} of the {} estimated points (those two training images see)",
        cloud.positions.len(),
        reconstruction.points.len()
    );
    if config.init != InitKind::Vggt {
        // The SfM keeps only the points of the tracks it verified across the whole set; its cameras
        // also triangulate the training images' two-view matches, as a run with known poses starts
        // from, which on small images gives several times as many. The start is both.
        let start = std::time::Instant::now();
        let triangulated = triangulate_training_views(&scene, false)?;
        line += &format!(
            ", and {} triangulated with the estimated cameras ({:.1} s)",
            triangulated.len(),
            start.elapsed().as_secs_f64()
        );
        cloud.append(triangulated);
    }
    crate::errln!("{line}");
    scene.points = Some(cloud);
    Ok(scene)
}

/// Points triangulated from the training views' matches with their cameras
/// ([`crate::sfm::known_cameras::triangulate_known_cameras`]).
fn triangulate_training_views(scene: &Scene, progress: bool) -> Result<crate::point_cloud::PointCloud> {
    let cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    let files: Vec<PathBuf> = scene.train_views().map(|v| v.image_path.clone()).collect();
    let lenses: Vec<_> = scene.train_views().map(|v| v.distortion).collect();
    let options = crate::sfm::known_cameras::KnownCameraOptions::default();
    crate::sfm::known_cameras::triangulate_known_cameras(&files, &cams, &lenses, &options, progress)
}

/// The Gaussians a new run starts from: the scene's points; else points triangulated with its known
/// cameras; else random Gaussians in the cube the cameras look at.
pub fn initial_gaussians(scene: &Scene, config: &TrainConfig) -> Result<Gaussians> {
    if let Some(points) = scene.points.as_ref().filter(|p| !p.is_empty()) {
        crate::errln!("initialising from {} scene points", points.len());
        return Ok(crate::train::init::from_points(points, config.init_scale));
    }
    let cams: Vec<Camera> = scene.train_views().map(|v| v.camera).collect();
    if cams.len() >= 2 {
        let start = std::time::Instant::now();
        let points = triangulate_training_views(scene, true)?;
        if points.len() >= MIN_TRIANGULATED_POINTS {
            crate::errln!(
                "initialising from {} points triangulated with the known cameras of the {} training images \
                 ({:.1} s)",
                points.len(),
                cams.len(),
                start.elapsed().as_secs_f64()
            );
            return Ok(crate::train::init::from_points(&points, config.init_scale));
        }
        crate::errln!(
            "only {} points triangulated with the known cameras (fewer than {MIN_TRIANGULATED_POINTS}): \
             random initialisation instead",
            points.len()
        );
    }
    let n = config.random_init_count.min(config.max_gaussians) as usize;
    match crate::train::init::looked_at_cube(&cams) {
        Some((c, half)) => crate::errln!(
            "initialising {n} random Gaussians in the cube the cameras look at (centre {:.2} {:.2} {:.2}, \
             half-width {half:.2})",
            c[0],
            c[1],
            c[2]
        ),
        None => crate::errln!("initialising {n} random Gaussians inside the camera bounds"),
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(config.seed);
    Ok(crate::train::init::random_in_camera_bounds(
        &cams,
        n,
        config.init_scale,
        &mut rng,
    ))
}

/// Whether a scene folder is a Blender/NeRF-synthetic one (trained on white by default).
pub fn is_blender_scene(scene: &Path) -> bool {
    scene.join("transforms_train.json").is_file() || scene.join("transforms.json").is_file()
}
