//! Scenes on disk: images with their cameras, a train/test split and optional points.
//!
//! [`Scene::load`] picks the loader by what the folder holds, in this order:
//! `transforms_train.json` (+ `transforms_test.json`) or `transforms.json` (NeRF-synthetic / nerfstudio),
//! a COLMAP model in `sparse/0` or `sparse` (text or binary, images in `images/`), or `poses.json`
//! (the common format of `scenes/README.md`). A folder with images only gives [`SceneError::NoPoses`],
//! which the caller turns into the COLMAP-free path.
//!
//! Split: the file's own where it has one, else image `i` (sorted by file name) is a test view when
//! `i % 8 == 0` (the LLFF convention).

pub mod colmap;
mod images;
pub mod poses_json;
mod transforms;

pub use images::{
    Distortion, PixelMask, box_downscale, load_mask, load_rgb_resized, undistort_image, undistort_image_to,
    undistorted_camera, undistorted_coverage,
};

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use glam::{Mat3, Quat, Vec3};
use image::metadata::Orientation;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::point_cloud::PointCloud;

/// Train or test view.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

/// Which loader made a scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneSource {
    /// `transforms_train.json` / `transforms_test.json` (NeRF-synthetic) or `transforms.json` (nerfstudio).
    Transforms,
    /// A COLMAP sparse model (text or binary).
    Colmap,
    /// The common `poses.json` format.
    PosesJson,
}

/// One image and its camera.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    /// The image's path relative to the scene folder, e.g. `train/r_0.png`.
    pub name: String,
    pub image_path: PathBuf,
    /// The camera at the loaded (possibly downscaled) image size.
    pub camera: Camera,
    pub split: Split,
    pub distortion: Option<Distortion>,
    /// The EXIF orientation applied when the image is loaded (see [`camera_for_image`]).
    pub orientation: Orientation,
    /// The pixels training counts (nerfstudio's `mask_path`, a `masks/` folder beside the images); all
    /// of them when there is none.
    pub mask_path: Option<PathBuf>,
}

/// How to load a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadOptions {
    /// Divide the image size by this integer factor.
    pub downscale: Option<u32>,
    /// Then shrink (keeping the aspect ratio) so that the longer side is at most this many pixels.
    pub max_size: Option<u32>,
    /// Colour that transparent pixels are composited on (RGB in [0, 1]).
    pub background: [f32; 3],
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            downscale: None,
            max_size: None,
            background: [1.0, 1.0, 1.0],
        }
    }
}

/// Errors a caller may want to act on; everything else is an `anyhow` error with context.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The folder holds images but no camera file: the COLMAP-free path should estimate the cameras.
    #[error(
        "{} holds {} images but no cameras (no transforms_train.json / transforms.json, sparse/0 or sparse \
         COLMAP model, or poses.json)",
        .root.display(), .images.len()
    )]
    NoPoses { root: PathBuf, images: Vec<PathBuf> },
    /// Neither cameras nor images.
    #[error("{} holds no images and no camera files", .0.display())]
    Empty(PathBuf),
}

/// A loaded scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub root: PathBuf,
    pub views: Vec<View>,
    pub points: Option<PointCloud>,
    pub source: SceneSource,
    /// The poses are exact (render cameras or a calibrated benchmark) rather than an SfM estimate.
    /// True for NeRF-synthetic `transforms_train.json` scenes (render cameras); false for nerfstudio
    /// `transforms.json`, COLMAP and poses.json, whose poses are usually estimates (`--pose-opt off`
    /// tells the trainer otherwise).
    pub ground_truth_poses: bool,
    /// The background of [`LoadOptions`], for [`View::load_rgb`].
    pub background: [f32; 3],
}

const IMAGE_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "tif", "tiff"];

/// The photos of a scene folder without cameras: the images directly in `root`, else those in
/// `root/images`.
pub fn scene_photos(root: &Path) -> Result<Vec<PathBuf>> {
    let images = list_images(root)?;
    if images.is_empty() && root.join("images").is_dir() {
        return list_images(&root.join("images"));
    }
    Ok(images)
}

/// Each image's path relative to `folder`, as poses.json names it.
pub fn relative_names(images: &[PathBuf], folder: &Path) -> Vec<String> {
    images
        .iter()
        .map(|p| p.strip_prefix(folder).unwrap_or(p).to_string_lossy().into_owned())
        .collect()
}

/// Image files directly in `dir`, sorted by file name.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut images = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry
            .with_context(|| format!("cannot list {}", dir.display()))?
            .path();
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        if path.is_file() && IMAGE_EXTENSIONS.contains(&ext.as_str()) {
            check_file_name(&path)?;
            images.push(path);
        }
    }
    images.sort();
    Ok(images)
}

/// Refuses a file name the outputs could not name exactly: poses.json, COLMAP's images.txt and the
/// reports are UTF-8 text with one image per line.
pub fn check_file_name(path: &Path) -> Result<()> {
    let name = path.file_name().unwrap_or_default();
    let Some(text) = name.to_str() else {
        anyhow::bail!(
            "{}: the file name is not valid UTF-8, so poses.json and the COLMAP files could not name it; \
             rename the file",
            path.display()
        );
    };
    if let Some(c) = text.chars().find(|c| c.is_control()) {
        anyhow::bail!(
            "{}: the file name holds the control character {c:?}, which the line-based COLMAP files cannot \
             hold; rename the file",
            path.display()
        );
    }
    Ok(())
}

/// The LLFF holdout: view `i` of the sorted list is a test view when `i % 8 == 0`.
pub fn llff_split(index: usize) -> Split {
    if index.is_multiple_of(8) {
        Split::Test
    } else {
        Split::Train
    }
}

/// The image size after `downscale` then `max_size`.
pub fn target_size(width: u32, height: u32, options: &LoadOptions) -> (u32, u32) {
    let (mut w, mut h) = (width, height);
    if let Some(n) = options.downscale.filter(|&n| n > 1) {
        w = ((width as f64 / n as f64).round() as u32).max(1);
        h = ((height as f64 / n as f64).round() as u32).max(1);
    }
    if let Some(max) = options.max_size.filter(|&m| m > 0)
        && w.max(h) > max
    {
        let s = max as f64 / w.max(h) as f64;
        w = ((w as f64 * s).round() as u32).max(1);
        h = ((h as f64 * s).round() as u32).max(1);
    }
    (w, h)
}

/// Which frame a camera file's sizes are in when its image carries an EXIF orientation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Frame {
    /// The stored pixels, as COLMAP and nerfstudio read them.
    Stored,
    /// The photo upright, as nvs's own poses.json describes it.
    Upright,
}

/// A camera file's intrinsics are for `(cam_w, cam_h)`; the image on disk may be a resized copy
/// (e.g. LLFF's images_8 with a full-resolution model). Same aspect ratio → rescale; else an error.
/// When the image carries an EXIF orientation that turns it by 90°, the frame whose sides match the
/// camera's is used (`preferred` when both do); the returned orientation is what loading applies.
fn camera_for_image(camera: Camera, image_path: &Path, preferred: Frame) -> Result<(Camera, Orientation)> {
    let (stored, orientation) = crate::io::photo::stored_size_and_orientation(image_path)
        .with_context(|| format!("cannot read the size of {}", image_path.display()))?;
    let upright = crate::io::photo::oriented_size(stored, orientation);
    let aspect = |(w, h): (u32, u32)| w as f64 / h as f64;
    let fits = |size: (u32, u32)| (aspect(size) / aspect((camera.width, camera.height)) - 1.0).abs() < 0.01;
    let exact = |size: (u32, u32)| size == (camera.width, camera.height);
    let frames = match preferred {
        Frame::Upright => [(upright, orientation), (stored, Orientation::NoTransforms)],
        Frame::Stored => [(stored, Orientation::NoTransforms), (upright, orientation)],
    };
    let chosen = frames
        .iter()
        .find(|(size, _)| exact(*size))
        .or_else(|| frames.iter().find(|(size, _)| fits(*size)));
    let Some(&((w, h), applied)) = chosen else {
        let (w, h) = frames[0].0;
        anyhow::bail!(
            "{} is {w}x{h} but its camera is {}x{} (a different aspect ratio)",
            image_path.display(),
            camera.width,
            camera.height
        );
    };
    if (w, h) == (camera.width, camera.height) {
        return Ok((camera, applied));
    }
    Ok((camera.scaled(w, h), applied))
}

impl Scene {
    /// Loads the scene in folder `path` (see the module documentation for the rules).
    pub fn load(path: &Path, options: &LoadOptions) -> Result<Scene> {
        anyhow::ensure!(
            path.is_dir(),
            "scene folder {} does not exist or is not a folder",
            path.display()
        );
        check_downscale(options)?;
        let root = path.to_path_buf();
        let scene = if root.join("transforms_train.json").is_file() || root.join("transforms.json").is_file()
        {
            load_transforms(&root)?
        } else if let Some(sparse) = ["sparse/0", "sparse"]
            .iter()
            .map(|s| root.join(s))
            .find(|d| colmap::ColmapModel::detect(d).is_some())
        {
            load_colmap(&root, &sparse)?
        } else if root.join("poses.json").is_file() {
            load_poses_json(&root, &root)?
        } else {
            let images = scene_photos(&root)?;
            if images.is_empty() {
                return Err(SceneError::Empty(root).into());
            }
            return Err(SceneError::NoPoses { root, images }.into());
        };
        scene.finish(options)
    }

    /// Loads estimated cameras: `cameras_dir/poses.json` (and `cameras_dir/points.ply` when present),
    /// whose `file`s are relative to `image_root`, the folder of images they were estimated from. This is
    /// how a COLMAP-free run keeps its cameras (RUN/sfm) apart from the user's images.
    pub fn load_estimated(cameras_dir: &Path, image_root: &Path, options: &LoadOptions) -> Result<Scene> {
        anyhow::ensure!(
            cameras_dir.join("poses.json").is_file(),
            "{} holds no poses.json",
            cameras_dir.display()
        );
        check_downscale(options)?;
        load_poses_json(cameras_dir, image_root)?.finish(options)
    }

    /// The checks and the resizing every loader shares.
    fn finish(mut self, options: &LoadOptions) -> Result<Scene> {
        anyhow::ensure!(
            !self.views.is_empty(),
            "{}: the camera file lists no images",
            self.root.display()
        );
        // One validation for every loader: nothing impossible reaches training or the outputs.
        let file = match self.source {
            SceneSource::Transforms => "transforms*.json",
            SceneSource::Colmap => "the COLMAP model",
            SceneSource::PosesJson => "poses.json",
        };
        for view in &self.views {
            if let Some(problem) = view.camera.problem() {
                anyhow::bail!(
                    "{}: {file}: the camera of {}: {problem}",
                    self.root.display(),
                    view.name
                );
            }
        }
        self.background = options.background;
        for view in &mut self.views {
            let (w, h) = target_size(view.camera.width, view.camera.height, options);
            view.camera = view.camera.scaled(w, h);
        }
        let distorted = self.views.iter().filter(|v| v.distortion.is_some()).count();
        if distorted > 0 {
            crate::errln!(
                "{}: {distorted} of {} cameras have lens distortion; their images are undistorted to \
                 ideal pinholes when loaded, and training leaves out the pixels the photo does not hold",
                self.root.display(),
                self.views.len()
            );
        }
        let masked = self.views.iter().filter(|v| v.mask_path.is_some()).count();
        if masked > 0 {
            crate::errln!(
                "{}: {masked} of {} views have a mask; training ignores the pixels where it is black",
                self.root.display(),
                self.views.len()
            );
        }
        Ok(self)
    }

    pub fn train_views(&self) -> impl Iterator<Item = &View> {
        self.views.iter().filter(|v| v.split == Split::Train)
    }

    pub fn test_views(&self) -> impl Iterator<Item = &View> {
        self.views.iter().filter(|v| v.split == Split::Test)
    }

    /// The views in the poses.json format (sizes and intrinsics of the loaded size, file names relative
    /// to the scene folder).
    pub fn pose_entries(&self) -> Vec<poses_json::PoseEntry> {
        self.views
            .iter()
            .map(|v| poses_json::PoseEntry {
                split: Some(v.split),
                distortion: v.distortion,
                ..poses_json::PoseEntry::from_camera(v.name.clone(), &v.camera)
            })
            .collect()
    }
}

fn load_transforms(root: &Path) -> Result<Scene> {
    let mut views = Vec::new();
    let mut points_path = None;
    let train = root.join("transforms_train.json");
    if train.is_file() {
        for (file, split) in [
            ("transforms_train.json", Split::Train),
            ("transforms_test.json", Split::Test),
        ] {
            let path = root.join(file);
            if !path.is_file() {
                continue;
            }
            let t = transforms::read_transforms(&path)?;
            points_path = points_path.or(t.points);
            for f in t.frames {
                let camera = Camera::from_camera_to_world(f.width, f.height, f.intrinsics, f.camera_to_world);
                let (camera, orientation) = camera_for_image(camera, &f.image_path, Frame::Stored)?;
                views.push(View {
                    name: f.name,
                    image_path: f.image_path,
                    camera,
                    split,
                    distortion: f.distortion,
                    orientation,
                    mask_path: f.mask_path,
                });
            }
        }
    } else {
        let t = transforms::read_transforms(&root.join("transforms.json"))?;
        points_path = t.points;
        let mut frames = t.frames;
        frames.sort_by(|a, b| a.name.cmp(&b.name));
        for (i, f) in frames.into_iter().enumerate() {
            let camera = Camera::from_camera_to_world(f.width, f.height, f.intrinsics, f.camera_to_world);
            let (camera, orientation) = camera_for_image(camera, &f.image_path, Frame::Stored)?;
            views.push(View {
                name: f.name,
                image_path: f.image_path,
                camera,
                split: f.split.unwrap_or(llff_split(i)),
                distortion: f.distortion,
                orientation,
                mask_path: f.mask_path,
            });
        }
    }
    let points = match points_path {
        Some(p) => Some(
            crate::io::ply::read_point_cloud(&p)
                .with_context(|| format!("{}: ply_file_path", root.display()))?,
        ),
        None => None,
    };
    Ok(Scene {
        root: root.to_path_buf(),
        views,
        points,
        source: SceneSource::Transforms,
        ground_truth_poses: train.is_file(),
        background: [1.0; 3],
    })
}

/// COLMAP intrinsics → `[fx, fy, cx, cy]` and distortion, for every perspective model of COLMAP 4.
pub fn colmap_intrinsics(camera: &colmap::ColmapCamera) -> Result<([f32; 4], Option<Distortion>)> {
    let p = &camera.params;
    let fisheye = |k1, k2, k3, k4| Some(Distortion::OpencvFisheye { k1, k2, k3, k4 });
    let (k, d) = match camera.model.as_str() {
        "SIMPLE_PINHOLE" => ([p[0], p[0], p[1], p[2]], None),
        "PINHOLE" => ([p[0], p[1], p[2], p[3]], None),
        "SIMPLE_RADIAL" => (
            [p[0], p[0], p[1], p[2]],
            Some(Distortion::SimpleRadial { k1: p[3] }),
        ),
        "RADIAL" => (
            [p[0], p[0], p[1], p[2]],
            Some(Distortion::Radial { k1: p[3], k2: p[4] }),
        ),
        "OPENCV" => (
            [p[0], p[1], p[2], p[3]],
            Some(Distortion::Opencv {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
            }),
        ),
        "FULL_OPENCV" => (
            [p[0], p[1], p[2], p[3]],
            Some(Distortion::FullOpencv {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
                k3: p[8],
                k4: p[9],
                k5: p[10],
                k6: p[11],
            }),
        ),
        "FOV" => ([p[0], p[1], p[2], p[3]], Some(Distortion::Fov { omega: p[4] })),
        "OPENCV_FISHEYE" => ([p[0], p[1], p[2], p[3]], fisheye(p[4], p[5], p[6], p[7])),
        "SIMPLE_RADIAL_FISHEYE" => ([p[0], p[0], p[1], p[2]], fisheye(p[3], 0.0, 0.0, 0.0)),
        "RADIAL_FISHEYE" => ([p[0], p[0], p[1], p[2]], fisheye(p[3], p[4], 0.0, 0.0)),
        "SIMPLE_FISHEYE" => ([p[0], p[0], p[1], p[2]], fisheye(0.0, 0.0, 0.0, 0.0)),
        "FISHEYE" => ([p[0], p[1], p[2], p[3]], fisheye(0.0, 0.0, 0.0, 0.0)),
        "THIN_PRISM_FISHEYE" => (
            [p[0], p[1], p[2], p[3]],
            Some(Distortion::ThinPrismFisheye {
                k1: p[4],
                k2: p[5],
                p1: p[6],
                p2: p[7],
                k3: p[8],
                k4: p[9],
                sx1: p[10],
                sy1: p[11],
            }),
        ),
        "RAD_TAN_THIN_PRISM_FISHEYE" => (
            [p[0], p[1], p[2], p[3]],
            Some(Distortion::rad_tan_thin_prism_fisheye(
                p[4..16].try_into().expect("the table gives 16 parameters"),
            )),
        ),
        "SIMPLE_DIVISION" => ([p[0], p[0], p[1], p[2]], Some(Distortion::Division { k: p[3] })),
        "DIVISION" => ([p[0], p[1], p[2], p[3]], Some(Distortion::Division { k: p[4] })),
        "EUCM" => (
            [p[0], p[1], p[2], p[3]],
            Some(Distortion::Eucm {
                alpha: p[4],
                beta: p[5],
            }),
        ),
        other => anyhow::bail!(
            "camera {}: camera model {other} is not supported: it is no perspective camera, and nvs trains \
             through pinholes (every other COLMAP model is read and undistorted)",
            camera.id
        ),
    };
    Ok((k.map(|v| v as f32), d.filter(|d| !d.is_zero())))
}

/// The mask of image `name` (its path under the images folder) in folder `masks`: `NAME.png`, as
/// COLMAP's `--ImageReader.mask_path` names them, or `NAME` with its extension swapped for png, jpg or
/// jpeg (brush).
fn find_mask(masks: &Path, name: &Path) -> Option<PathBuf> {
    let mut named = masks.join(name).into_os_string();
    named.push(".png");
    let named = PathBuf::from(named);
    if named.is_file() {
        return Some(named);
    }
    let stem = masks.join(name);
    ["png", "jpg", "jpeg", "PNG", "JPG"]
        .iter()
        .map(|ext| stem.with_extension(ext))
        .find(|p| p.is_file())
}

/// The mask of the photo at `image_path`, named as [`find_mask`] says, in the `masks` folder beside
/// the photo's `images` folder or else in the photo's own folder.
pub fn photo_mask(image_path: &Path) -> Option<PathBuf> {
    let dir = image_path.parent()?;
    let masks = if dir.file_name().is_some_and(|n| n == "images") {
        dir.parent()?.join("masks")
    } else {
        dir.join("masks")
    };
    find_mask(&masks, Path::new(image_path.file_name()?))
}

fn load_colmap(root: &Path, sparse: &Path) -> Result<Scene> {
    let model = colmap::ColmapModel::read(sparse)?;
    let images_dir = root.join("images");
    let mut images: Vec<&colmap::ColmapImage> = model.images.values().collect();
    images.sort_by(|a, b| a.name.cmp(&b.name));
    let mut views = Vec::with_capacity(images.len());
    for (i, im) in images.into_iter().enumerate() {
        let cam = &model.cameras[&im.camera_id];
        let (k, distortion) = colmap_intrinsics(cam).with_context(|| format!("{}", sparse.display()))?;
        let [qw, qx, qy, qz] = im.qvec.map(|v| v as f32);
        let q = Quat::from_xyzw(qx, qy, qz, qw);
        anyhow::ensure!(
            q.length() > 0.5,
            "{}: image {} (`{}`) has a degenerate quaternion {:?}",
            sparse.display(),
            im.id,
            im.name,
            im.qvec
        );
        let camera = Camera {
            width: cam.width as u32,
            height: cam.height as u32,
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
            rotation: Mat3::from_quat(q.normalize()),
            translation: Vec3::from_array(im.tvec.map(|v| v as f32)),
        };
        let image_path = images_dir.join(&im.name);
        anyhow::ensure!(
            image_path.is_file(),
            "{}: image {} is listed in the COLMAP model but {} does not exist",
            sparse.display(),
            im.name,
            image_path.display()
        );
        let (camera, orientation) = camera_for_image(camera, &image_path, Frame::Stored)?;
        views.push(View {
            name: format!("images/{}", im.name),
            image_path,
            camera,
            split: llff_split(i),
            distortion,
            orientation,
            mask_path: find_mask(&root.join("masks"), Path::new(&im.name)),
        });
    }
    let points = (!model.points.is_empty()).then(|| PointCloud {
        positions: model.points.iter().map(|p| p.xyz.map(|v| v as f32)).collect(),
        colors: model.points.iter().map(|p| p.rgb).collect(),
    });
    Ok(Scene {
        root: root.to_path_buf(),
        views,
        points,
        source: SceneSource::Colmap,
        ground_truth_poses: false,
        background: [1.0; 3],
    })
}

fn check_downscale(options: &LoadOptions) -> Result<()> {
    if let Some(n) = options.downscale {
        anyhow::ensure!(n >= 1, "downscale must be at least 1 (got {n})");
    }
    Ok(())
}

/// `dir/poses.json`, its `file`s relative to `root` (the same folder for a scene's own poses.json), and
/// `dir/points.ply` when present.
fn load_poses_json(dir: &Path, root: &Path) -> Result<Scene> {
    let path = dir.join("poses.json");
    let mut entries = poses_json::read_poses_json(&path)?;
    entries.sort_by(|a, b| a.file.cmp(&b.file));
    // The LLFF rule counts every image of the folder the posed files live in, so unposed images keep
    // their slot (kermit: 11 images, 9 posed).
    let mut views = Vec::with_capacity(entries.len());
    let mut folder_listings: std::collections::HashMap<PathBuf, Vec<PathBuf>> = Default::default();
    for (i, e) in entries.iter().enumerate() {
        let image_path = root.join(&e.file);
        anyhow::ensure!(
            image_path.is_file(),
            "{}: entry {i} names {}, which does not exist",
            path.display(),
            image_path.display()
        );
        let split = match e.split {
            Some(s) => s,
            None => {
                let dir = image_path.parent().unwrap_or(root).to_path_buf();
                if !folder_listings.contains_key(&dir) {
                    let listing = list_images(&dir)?;
                    folder_listings.insert(dir.clone(), listing);
                }
                let index = folder_listings[&dir]
                    .iter()
                    .position(|p| p == &image_path)
                    .unwrap_or(i);
                llff_split(index)
            }
        };
        let (camera, orientation) = camera_for_image(e.camera(), &image_path, Frame::Upright)
            .with_context(|| format!("{}", path.display()))?;
        let mask_path = photo_mask(&image_path);
        views.push(View {
            name: e.file.clone(),
            image_path,
            camera,
            split,
            distortion: e.distortion.filter(|d| !d.is_zero()),
            orientation,
            mask_path,
        });
    }
    let points_path = dir.join("points.ply");
    let points = if points_path.is_file() {
        Some(crate::io::ply::read_point_cloud(&points_path)?)
    } else {
        None
    };
    Ok(Scene {
        root: root.to_path_buf(),
        views,
        points,
        source: SceneSource::PosesJson,
        ground_truth_poses: false,
        background: [1.0; 3],
    })
}

impl View {
    /// Loads the image as linear-blend-composited RGB in [0, 1] at the camera's size: RGBA is
    /// composited as `rgb·a + background·(1 − a)` (as 3DGS does), then resized (box filter for an
    /// integer factor, Lanczos3 otherwise), then undistorted to the ideal pinhole the rasterizer
    /// renders when the camera has lens distortion.
    pub fn load_rgb(&self, background: [f32; 3]) -> Result<image::Rgb32FImage> {
        let image = load_rgb_resized(
            &self.image_path,
            self.orientation,
            background,
            self.camera.width,
            self.camera.height,
        )?;
        Ok(match &self.distortion {
            Some(d) if !d.is_zero() => undistort_image(&image, &self.camera, d),
            _ => image,
        })
    }

    /// The pixels of [`Self::load_rgb`]'s image that training counts: those its mask counts, and for a
    /// distorted camera those the photo holds ([`undistorted_coverage`]); `None` when all count.
    pub fn load_mask(&self) -> Result<Option<PixelMask>> {
        let coverage = self
            .distortion
            .as_ref()
            .and_then(|d| undistorted_coverage(&self.camera, d));
        let Some(path) = &self.mask_path else {
            return Ok(coverage);
        };
        let size = (self.camera.width, self.camera.height);
        let undistort = self.distortion.as_ref().map(|d| (&self.camera, d));
        let mask = load_mask(path, self.orientation, size, undistort)
            .with_context(|| format!("the mask of {}", self.name))?;
        Ok(Some(match coverage {
            Some(coverage) => mask.intersect(&coverage),
            None => mask,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::photo::tests::jpeg_with_orientation;

    /// A 24×16 photo stored sideways (EXIF orientation 6: upright it is 16×24), with a camera of
    /// `(w, h)` pixels in a poses.json beside it.
    fn scene_with_turned_photo(dir: &Path, (w, h): (u32, u32)) -> Result<Scene> {
        std::fs::create_dir_all(dir).unwrap();
        let image = image::RgbImage::from_fn(24, 16, |x, y| image::Rgb([(x * 10) as u8, (y * 15) as u8, 90]));
        std::fs::write(dir.join("photo.jpg"), jpeg_with_orientation(&image, 6)).unwrap();
        let camera = Camera::from_camera_to_world(
            w,
            h,
            [20.0, 20.0, w as f32 / 2.0, h as f32 / 2.0],
            glam::Mat4::IDENTITY,
        );
        let entry = poses_json::PoseEntry::from_camera("photo.jpg", &camera);
        poses_json::write_poses_json(&dir.join("poses.json"), &[entry]).unwrap();
        Scene::load(dir, &LoadOptions::default())
    }

    /// A photo above 16 MP is shrunk in 8 bits before the float conversion; the result matches the
    /// smooth image it shows.
    #[test]
    fn a_large_photo_loads_at_the_training_size() {
        let dir = std::env::temp_dir().join(format!("nvs-scene-large-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (w, h) = (4200u32, 4000u32);
        let value = |x: f32, y: f32| [x, y, 0.5 * (x + y)];
        let photo = image::RgbImage::from_fn(w, h, |x, y| {
            let v = value(x as f32 / w as f32, y as f32 / h as f32);
            image::Rgb(v.map(|c| (c * 255.0).round() as u8))
        });
        let path = dir.join("large.png");
        photo.save(&path).unwrap();
        let loaded = load_rgb_resized(&path, Orientation::NoTransforms, [0.0; 3], 420, 400).unwrap();
        assert_eq!(loaded.dimensions(), (420, 400));
        for (x, y) in [(10, 10), (200, 150), (400, 390)] {
            let want = value((x as f32 + 0.5) / 420.0, (y as f32 + 0.5) / 400.0);
            let got = loaded.get_pixel(x, y).0;
            for c in 0..3 {
                assert!(
                    (got[c] - want[c]).abs() < 0.01,
                    "({x}, {y}): {got:?} against {want:?}"
                );
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_turned_photo_loads_in_the_frame_its_camera_describes() {
        let dir = std::env::temp_dir().join(format!("nvs-scene-turned-{}", std::process::id()));
        // Upright camera (what nvs poses writes): the photo is turned on load.
        let scene = scene_with_turned_photo(&dir.join("upright"), (16, 24)).unwrap();
        assert_eq!(scene.views[0].orientation, Orientation::Rotate90);
        assert_eq!(scene.views[0].load_rgb([0.0; 3]).unwrap().dimensions(), (16, 24));
        // A camera of the stored pixels (what COLMAP makes of the same file) keeps them as stored.
        let scene = scene_with_turned_photo(&dir.join("stored"), (24, 16)).unwrap();
        assert_eq!(scene.views[0].orientation, Orientation::NoTransforms);
        assert_eq!(scene.views[0].load_rgb([0.0; 3]).unwrap().dimensions(), (24, 16));
        // Half the size upright is a resized copy of the upright photo.
        let scene = scene_with_turned_photo(&dir.join("half"), (32, 48)).unwrap();
        assert_eq!(scene.views[0].orientation, Orientation::Rotate90);
        assert_eq!(scene.views[0].camera.width, 16);
        // Neither frame's aspect ratio: refused, naming the image.
        let err = scene_with_turned_photo(&dir.join("wrong"), (30, 30)).unwrap_err();
        assert!(format!("{err:#}").contains("photo.jpg"), "{err:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
