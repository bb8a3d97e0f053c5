//! NeRF-synthetic / nerfstudio `transforms*.json`: `camera_angle_x` (horizontal field of view) or
//! `fl_x`/`fl_y`/`cx`/`cy`/`w`/`h` at the top level or per frame, and per frame a camera-to-world
//! `transform_matrix` in OpenGL camera axes (x right, y up, z backwards), converted here to OpenCV.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use glam::Mat4;
use serde::Deserialize;

use super::Distortion;

#[derive(Deserialize, Default, Clone)]
struct Intrinsics {
    camera_angle_x: Option<f64>,
    camera_angle_y: Option<f64>,
    fl_x: Option<f64>,
    fl_y: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    w: Option<f64>,
    h: Option<f64>,
    #[serde(flatten)]
    coefficients: Coefficients,
    /// nerfstudio: `OPENCV` (the default), `PINHOLE`, `SIMPLE_PINHOLE`, `SIMPLE_RADIAL`, `RADIAL`,
    /// `OPENCV_FISHEYE` or `FISHEYE624`.
    camera_model: Option<String>,
}

/// A lens's coefficients in either of nerfstudio's two forms: named keys, or `distortion_params`, a
/// list (`[k1, k2, k3, k4, p1, p2]`, or FISHEYE624's twelve `[k0 … k5, p0, p1, s0 … s3]`).
#[derive(Deserialize, Default, Clone, PartialEq)]
struct Coefficients {
    k1: Option<f64>,
    k2: Option<f64>,
    k3: Option<f64>,
    k4: Option<f64>,
    p1: Option<f64>,
    p2: Option<f64>,
    distortion_params: Option<Vec<f64>>,
}

impl Coefficients {
    fn is_given(&self) -> bool {
        *self != Coefficients::default()
    }

    fn named(&self) -> [Option<f64>; 6] {
        [self.k1, self.k2, self.k3, self.k4, self.p1, self.p2]
    }

    /// `[k1, k2, k3, k4, p1, p2]`, absent ones zero (nerfstudio's `get_distortion_params`).
    fn brown(&self) -> Result<[f64; 6]> {
        let named = self.named();
        match &self.distortion_params {
            None => Ok(named.map(|v| v.unwrap_or(0.0))),
            Some(_) if named.iter().any(Option::is_some) => {
                bail!("both distortion_params and k1/k2/k3/k4/p1/p2 are given; nerfstudio reads one form")
            }
            Some(p) => <[f64; 6]>::try_from(p.as_slice()).map_err(|_| {
                anyhow::anyhow!(
                    "distortion_params has {} values, expected 6 ([k1, k2, k3, k4, p1, p2])",
                    p.len()
                )
            }),
        }
    }
}

impl Intrinsics {
    /// Frame values override the file's.
    fn or(self, base: &Intrinsics) -> Intrinsics {
        Intrinsics {
            camera_angle_x: self.camera_angle_x.or(base.camera_angle_x),
            camera_angle_y: self.camera_angle_y.or(base.camera_angle_y),
            fl_x: self.fl_x.or(base.fl_x),
            fl_y: self.fl_y.or(base.fl_y),
            cx: self.cx.or(base.cx),
            cy: self.cy.or(base.cy),
            w: self.w.or(base.w),
            h: self.h.or(base.h),
            // A frame that gives coefficients gives the whole lens.
            coefficients: if self.coefficients.is_given() {
                self.coefficients
            } else {
                base.coefficients.clone()
            },
            camera_model: self.camera_model.or_else(|| base.camera_model.clone()),
        }
    }
}

#[derive(Deserialize)]
struct Frame {
    file_path: String,
    transform_matrix: serde_json::Value,
    /// nerfstudio: an image of the pixels training counts (not zero) and ignores (zero).
    mask_path: Option<String>,
    #[serde(flatten)]
    intrinsics: Intrinsics,
}

#[derive(Deserialize)]
struct TransformsFile {
    #[serde(flatten)]
    intrinsics: Intrinsics,
    frames: Vec<Frame>,
    /// nerfstudio: a point cloud for initialisation, relative to the file's folder.
    ply_file_path: Option<String>,
    /// nerfstudio's own split: frames by `file_path`.
    train_filenames: Option<Vec<String>>,
    val_filenames: Option<Vec<String>>,
    test_filenames: Option<Vec<String>>,
}

/// The frames of a transforms file and the path of its point cloud (nerfstudio's `ply_file_path`).
pub(super) struct Transforms {
    pub frames: Vec<TransformsFrame>,
    pub points: Option<PathBuf>,
}

/// One frame of a transforms file, resolved to a pinhole camera at the stored image size.
pub(super) struct TransformsFrame {
    pub image_path: PathBuf,
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// `[fx, fy, cx, cy]` in pixels.
    pub intrinsics: [f32; 4],
    /// Camera-to-world, OpenCV axes.
    pub camera_to_world: Mat4,
    pub distortion: Option<Distortion>,
    pub mask_path: Option<PathBuf>,
    /// The file's own split (nerfstudio's `train_filenames`, `val_filenames`, `test_filenames`), when it
    /// has one; validation frames are held out as test views.
    pub split: Option<super::Split>,
}

/// `file_path` relative to the transforms file's folder; NeRF-synthetic leaves the `.png` off.
fn resolve_image(root: &Path, file_path: &str) -> Option<PathBuf> {
    let path = root.join(file_path);
    if path.is_file() {
        return Some(path);
    }
    ["png", "jpg", "jpeg", "PNG", "JPG"]
        .iter()
        .map(|ext| root.join(format!("{file_path}.{ext}")))
        .find(|p| p.is_file())
}

fn parse_matrix(value: &serde_json::Value) -> Result<Mat4> {
    let rows = value
        .as_array()
        .context("transform_matrix is not a list of rows")?;
    anyhow::ensure!(
        rows.len() == 4 || rows.len() == 3,
        "transform_matrix has {} rows, expected 4 (or 3)",
        rows.len()
    );
    let mut m = [[0.0f32; 4]; 4];
    m[3] = [0.0, 0.0, 0.0, 1.0];
    for (i, row) in rows.iter().enumerate() {
        let row = row
            .as_array()
            .with_context(|| format!("transform_matrix row {i} is not a list"))?;
        anyhow::ensure!(
            row.len() == 4,
            "transform_matrix row {i} has {} values, expected 4",
            row.len()
        );
        for (j, v) in row.iter().enumerate() {
            m[i][j] = v
                .as_f64()
                .with_context(|| format!("transform_matrix[{i}][{j}] is not a number"))?
                as f32;
        }
    }
    anyhow::ensure!(
        m.iter().flatten().all(|v| v.is_finite()),
        "transform_matrix holds a non-finite value"
    );
    Ok(Mat4::from_cols_array_2d(&m).transpose())
}

/// `file_path` as the split lists and the frames both may write it.
fn clean_file_path(path: &str) -> &str {
    path.trim_start_matches("./")
}

/// nerfstudio's own split by `file_path`, when the file has one: training frames, and validation or test
/// frames held out (a frame in both is a training frame).
fn file_split(file: &TransformsFile) -> Option<std::collections::HashMap<&str, super::Split>> {
    if file.train_filenames.is_none() && file.val_filenames.is_none() && file.test_filenames.is_none() {
        return None;
    }
    let mut splits = std::collections::HashMap::new();
    for (list, split) in [
        (&file.val_filenames, super::Split::Test),
        (&file.test_filenames, super::Split::Test),
        (&file.train_filenames, super::Split::Train),
    ] {
        for f in list.iter().flatten() {
            splits.insert(clean_file_path(f), split);
        }
    }
    Some(splits)
}

/// The lens of a frame as nerfstudio reads it. Every perspective model (`PINHOLE` included) is nerfstudio's
/// Brown model, whose coefficients it applies whatever the name.
fn frame_distortion(k: &Intrinsics) -> Result<Option<Distortion>> {
    let c = &k.coefficients;
    let distortion = match k.camera_model.as_deref().unwrap_or("OPENCV") {
        "OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE" | "SIMPLE_RADIAL" | "RADIAL" => {
            let [k1, k2, k3, k4, p1, p2] = c.brown()?;
            // nerfstudio's radial polynomial runs to k4 r⁸; up to k3 r⁶ it is COLMAP's FULL_OPENCV.
            anyhow::ensure!(
                k4 == 0.0,
                "k4 is given; nvs reads k1, k2, k3, p1 and p2 (COLMAP's FULL_OPENCV), not nerfstudio's r⁸ term"
            );
            if k3 == 0.0 {
                Distortion::Opencv { k1, k2, p1, p2 }
            } else {
                Distortion::FullOpencv {
                    k1,
                    k2,
                    p1,
                    p2,
                    k3,
                    k4: 0.0,
                    k5: 0.0,
                    k6: 0.0,
                }
            }
        }
        "OPENCV_FISHEYE" => {
            let [k1, k2, k3, k4, p1, p2] = c.brown()?;
            anyhow::ensure!(
                p1 == 0.0 && p2 == 0.0,
                "p1/p2 are given, and OPENCV_FISHEYE has k1–k4 only"
            );
            Distortion::OpencvFisheye { k1, k2, k3, k4 }
        }
        "FISHEYE624" => {
            // Project Aria's model, COLMAP's RAD_TAN_THIN_PRISM_FISHEYE; nerfstudio reads it from the list only.
            anyhow::ensure!(
                c.named().iter().all(Option::is_none),
                "k1/k2/k3/k4/p1/p2 are given; FISHEYE624 takes its coefficients from distortion_params"
            );
            let p = c
                .distortion_params
                .as_deref()
                .context("distortion_params is missing ([k0 … k5, p0, p1, s0 … s3])")?;
            let coefficients = <[f64; 12]>::try_from(p).map_err(|_| {
                anyhow::anyhow!(
                    "distortion_params has {} values, expected 12 ([k0 … k5, p0, p1, s0 … s3])",
                    p.len()
                )
            })?;
            Distortion::rad_tan_thin_prism_fisheye(coefficients)
        }
        _ => bail!(
            "not supported: nvs trains perspective cameras (OPENCV, PINHOLE, SIMPLE_PINHOLE, \
             SIMPLE_RADIAL, RADIAL, OPENCV_FISHEYE, FISHEYE624)"
        ),
    };
    // A fisheye without coefficients is no pinhole, and `is_zero` knows it.
    Ok((!distortion.is_zero()).then_some(distortion))
}

/// Reads one transforms file. `path`'s folder is the root the frames' `file_path`s are relative to.
pub(super) fn read_transforms(path: &Path) -> Result<Transforms> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let file: TransformsFile = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid transforms file", path.display()))?;
    let root = path.parent().unwrap_or(Path::new("."));
    let gl_to_cv = Mat4::from_diagonal(glam::Vec4::new(1.0, -1.0, -1.0, 1.0));
    let mut frames = Vec::with_capacity(file.frames.len());
    let split_of = file_split(&file);
    let mut unlisted = 0usize;
    for (i, frame) in file.frames.iter().enumerate() {
        // A frame outside the file's own split is left out before its image is looked at.
        let split = match &split_of {
            Some(splits) => match splits.get(clean_file_path(&frame.file_path)) {
                Some(&split) => Some(split),
                None => {
                    unlisted += 1;
                    continue;
                }
            },
            None => None,
        };
        let context = || format!("{}: frame {i} (`{}`)", path.display(), frame.file_path);
        let image_path = resolve_image(root, &frame.file_path)
            .with_context(|| {
                format!(
                    "image file {} does not exist",
                    root.join(&frame.file_path).display()
                )
            })
            .with_context(context)?;
        let k = frame.intrinsics.clone().or(&file.intrinsics);
        let (width, height) = match (k.w, k.h) {
            (Some(w), Some(h)) => (w as u32, h as u32),
            _ => image::image_dimensions(&image_path)
                .with_context(|| format!("cannot read the size of {}", image_path.display()))
                .with_context(context)?,
        };
        let (w, h) = (width as f64, height as f64);
        let fx = match (k.fl_x, k.camera_angle_x) {
            (Some(f), _) => f,
            (None, Some(angle)) => 0.5 * w / (0.5 * angle).tan(),
            (None, None) => bail!("{}: neither `fl_x` nor `camera_angle_x` is given", context()),
        };
        let fy = match (k.fl_y, k.camera_angle_y) {
            (Some(f), _) => f,
            (None, Some(angle)) if k.fl_x.is_none() => 0.5 * h / (0.5 * angle).tan(),
            _ => fx,
        };
        anyhow::ensure!(
            fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite(),
            "{}: focal length {fx}, {fy}",
            context()
        );
        let cx = k.cx.unwrap_or(w / 2.0);
        let cy = k.cy.unwrap_or(h / 2.0);
        let c2w_gl = parse_matrix(&frame.transform_matrix).with_context(context)?;
        let distortion = frame_distortion(&k)
            .with_context(|| format!("camera_model {}", k.camera_model.as_deref().unwrap_or("OPENCV")))
            .with_context(context)?;
        let mask_path = match &frame.mask_path {
            Some(p) => {
                let mask = root.join(p);
                anyhow::ensure!(
                    mask.is_file(),
                    "{}: mask file {} does not exist",
                    context(),
                    mask.display()
                );
                Some(mask)
            }
            None => None,
        };
        let name = image_path
            .strip_prefix(root)
            .unwrap_or(&image_path)
            .to_string_lossy()
            .into_owned();
        frames.push(TransformsFrame {
            image_path,
            name,
            width,
            height,
            intrinsics: [fx as f32, fy as f32, cx as f32, cy as f32],
            camera_to_world: c2w_gl * gl_to_cv,
            distortion,
            mask_path,
            split,
        });
    }
    if unlisted > 0 {
        crate::errln!(
            "{}: {unlisted} frames are in none of train_filenames, val_filenames, test_filenames and are left out",
            path.display()
        );
    }
    let points = file.ply_file_path.map(|p| root.join(p));
    Ok(Transforms { frames, points })
}
