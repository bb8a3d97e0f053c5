//! Global SfM end to end on synthetic scenes with known cameras, the outputs it writes, bad input, and
//! the triangulation of a scene whose cameras are known.

use std::path::PathBuf;

use indicatif::ProgressBar;
use nalgebra::{Vector2, Vector3};
use nvs::geometry::Pose;
use nvs::geometry::ransac::RansacParams;
use nvs::geometry::two_view::estimate_two_view;
use nvs::metrics::poses::{PoseMetrics, PoseSample, evaluate_poses};
use nvs::sfm::{
    ImageObservations, IncrementalOptions, Reconstruction, SfmOptions, VerifiedPair, estimate_cameras,
    reconstruct,
};
use rand::{RngExt, SeedableRng};

const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
const FOCAL: f64 = 500.0;

struct Synthetic {
    poses: Vec<Pose>,
    images: Vec<ImageObservations>,
    pairs: Vec<VerifiedPair>,
    /// Per image, per keypoint: the scene point it sees.
    point_of: Vec<Vec<usize>>,
}

/// `n` cameras on a 120° arc around a cloud of points, keypoints with 0.3 px noise in shuffled order,
/// 10 % wrong matches per pair, pairs verified by the two-view solver with a focal prior.
fn synthetic(n: usize, seed: u64, focal_prior: f64) -> Synthetic {
    synthetic_distorted(n, seed, focal_prior, 0.0)
}

/// [`synthetic`] with keypoints distorted by SIMPLE_RADIAL `k1` (the two-view solver still assumes a
/// pinhole).
fn synthetic_distorted(n: usize, seed: u64, focal_prior: f64, k1: f64) -> Synthetic {
    synthetic_on_arc(n, seed, focal_prior, k1, 120.0)
}

/// [`synthetic_distorted`] with the cameras spread evenly over `arc_deg` (360: a closed loop, the last
/// camera one step before the first).
fn synthetic_on_arc(n: usize, seed: u64, focal_prior: f64, k1: f64, arc_deg: f64) -> Synthetic {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let steps = if arc_deg >= 360.0 { n } else { n - 1 } as f64;
    let poses: Vec<Pose> = (0..n)
        .map(|k| {
            let a = (k as f64 / steps - 0.5) * arc_deg.to_radians();
            Pose::looking_at_origin(Vector3::new(
                5.0 * a.sin(),
                0.5 * (k % 3) as f64 - 0.5,
                -5.0 * a.cos(),
            ))
        })
        .collect();
    let points: Vec<Vector3<f64>> = (0..800)
        .map(|_| {
            Vector3::new(
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
                rng.random_range(-1.5..1.5),
            )
        })
        .collect();
    let mut images = Vec::new();
    let mut point_of = Vec::new();
    // keypoint_of[image][point] = index of the point's keypoint in that image.
    let mut keypoint_of = vec![vec![None; points.len()]; n];
    for (k, pose) in poses.iter().enumerate() {
        let mut visible: Vec<(usize, [f64; 2])> = Vec::new();
        for (p, x) in points.iter().enumerate() {
            let c = pose.rotation * x + pose.translation;
            let (x, y) = (c.x / c.z, c.y / c.z);
            let d = 1.0 + k1 * (x * x + y * y);
            let u = FOCAL * x * d + WIDTH as f64 / 2.0 + rng.random_range(-0.3..0.3);
            let v = FOCAL * y * d + HEIGHT as f64 / 2.0 + rng.random_range(-0.3..0.3);
            if c.z > 0.0 && (0.0..WIDTH as f64).contains(&u) && (0.0..HEIGHT as f64).contains(&v) {
                visible.push((p, [u, v]));
            }
        }
        // Shuffle so keypoint indices carry no information.
        for a in (1..visible.len()).rev() {
            let b = rng.random_range(0..=a);
            visible.swap(a, b);
        }
        for (kp, &(p, _)) in visible.iter().enumerate() {
            keypoint_of[k][p] = Some(kp as u32);
        }
        point_of.push(visible.iter().map(|&(p, _)| p).collect());
        images.push(ImageObservations {
            name: format!("view{k:02}.png"),
            width: WIDTH,
            height: HEIGHT,
            keypoints: visible.iter().map(|v| v.1).collect(),
            colors: visible
                .iter()
                .map(|&(p, _)| [(p % 256) as u8, 100, 200])
                .collect(),
        });
    }
    let intrinsics = [focal_prior, focal_prior, WIDTH as f64 / 2.0, HEIGHT as f64 / 2.0];
    let mut pairs = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let mut matches: Vec<(u32, u32)> = (0..points.len())
                .filter_map(|p| Some((keypoint_of[i][p]?, keypoint_of[j][p]?)))
                .collect();
            let wrong = matches.len() / 10;
            for _ in 0..wrong {
                let a = rng.random_range(0..images[i].keypoints.len()) as u32;
                let b = rng.random_range(0..images[j].keypoints.len()) as u32;
                matches.push((a, b));
            }
            let to_points =
                |im: &ImageObservations, side: &dyn Fn(&(u32, u32)) -> u32| -> Vec<Vector2<f64>> {
                    matches
                        .iter()
                        .map(|m| Vector2::from(im.keypoints[side(m) as usize]))
                        .collect()
                };
            let pa = to_points(&images[i], &|m| m.0);
            let pb = to_points(&images[j], &|m| m.1);
            let Some(g) = estimate_two_view(&pa, &pb, intrinsics, intrinsics, &RansacParams::default())
            else {
                continue;
            };
            pairs.push(VerifiedPair {
                i,
                j,
                matches: g.inliers.iter().map(|&k| matches[k]).collect(),
                rotation: g.rotation,
                translation: g.translation,
                median_triangulation_angle_deg: g.median_triangulation_angle_deg,
            });
        }
    }
    Synthetic {
        poses,
        images,
        pairs,
        point_of,
    }
}

fn sample(pose: &Pose, focal: f64) -> PoseSample {
    PoseSample {
        pose: *pose,
        focal,
        width: WIDTH as f64,
    }
}

/// Pose metrics of a reconstruction of `scene` against its true cameras.
fn pose_metrics(rec: &Reconstruction, scene: &Synthetic) -> PoseMetrics {
    let estimated: Vec<Option<PoseSample>> = rec
        .poses
        .iter()
        .map(|p| p.map(|p| sample(&p, rec.intrinsics[0])))
        .collect();
    let reference: Vec<PoseSample> = scene.poses.iter().map(|p| sample(p, FOCAL)).collect();
    evaluate_poses(&estimated, &reference)
}

#[test]
fn recovers_synthetic_cameras_points_and_focal() {
    let scene = synthetic(10, 1, 450.0);
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        450.0,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(
        rec.registered(),
        10,
        "unregistered: {:?}",
        rec.unregistered_names()
    );
    let m = pose_metrics(&rec, &scene);
    assert!(m.auc_30 > 0.97, "{m:?}");
    assert!(m.rra_5 == 1.0 && m.rta_5 == 1.0, "{m:?}");
    assert!(m.centre_error_relative.unwrap() < 0.01, "{m:?}");
    assert!(
        (rec.intrinsics[0] / FOCAL - 1.0).abs() < 0.01,
        "focal {}",
        rec.intrinsics[0]
    );
    assert!(
        rec.mean_reprojection_error < 0.5,
        "{}",
        rec.mean_reprojection_error
    );
    assert!(rec.points.len() > 500);
    assert!(rec.k1.abs() < 0.005, "k1 {} on pinhole data", rec.k1);
    // Points are where they should be, up to the similarity between the frames: their reprojections
    // into the estimated cameras match the keypoints (checked by the error above) and every point is in
    // front of the cameras that see it.
    for point in &rec.points {
        for &(im, _) in &point.track {
            let pose = rec.poses[im].unwrap();
            assert!((pose.rotation * point.position + pose.translation).z > 0.0);
        }
    }
}

#[test]
fn global_positioning_recovers_synthetic_cameras() {
    let scene = synthetic(10, 3, 450.0);
    let options = IncrementalOptions {
        global_positioning: true,
        ..IncrementalOptions::default()
    };
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        450.0,
        &options,
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(
        rec.registered(),
        10,
        "unregistered: {:?}",
        rec.unregistered_names()
    );
    let m = pose_metrics(&rec, &scene);
    assert!(m.auc_30 > 0.97 && m.rra_5 == 1.0 && m.rta_5 == 1.0, "{m:?}");
    assert!(m.centre_error_relative.unwrap() < 0.01, "{m:?}");
    assert!(
        rec.mean_reprojection_error < 0.5,
        "{}",
        rec.mean_reprojection_error
    );
}

#[test]
fn an_image_whose_pairs_agree_on_a_wrong_rotation_gets_its_true_pose() {
    // Every relative rotation of image 9 is off by the same 60° (as when wrong near-identity pairs agree
    // with each other): rotation averaging gives it a wrong rotation that all its pairs confirm, and
    // registration must find the true pose from the 3-D points instead.
    let mut scene = synthetic(10, 6, FOCAL);
    let q =
        *nalgebra::Rotation3::from_scaled_axis(Vector3::new(0.3, 1.0, 0.2).normalize() * 60f64.to_radians())
            .matrix();
    for p in scene.pairs.iter_mut() {
        if p.j == 9 {
            p.rotation = q * p.rotation;
        } else if p.i == 9 {
            p.rotation *= q.transpose();
        } else {
            continue;
        }
        p.median_triangulation_angle_deg = 0.0;
    }
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        FOCAL,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(
        rec.registered(),
        10,
        "unregistered: {:?}",
        rec.unregistered_with_reasons()
    );
    let m = pose_metrics(&rec, &scene);
    assert!(m.rra_5 == 1.0 && m.auc_30 > 0.9, "{m:?}");
}

#[test]
fn recovers_radial_distortion_of_synthetic_cameras() {
    let k1 = 0.03;
    let scene = synthetic_distorted(10, 4, 450.0, k1);
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        450.0,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(
        rec.registered(),
        10,
        "unregistered: {:?}",
        rec.unregistered_names()
    );
    assert!((rec.k1 - k1).abs() < 0.005, "k1 {}", rec.k1);
    assert!(
        (rec.intrinsics[0] / FOCAL - 1.0).abs() < 0.01,
        "focal {}",
        rec.intrinsics[0]
    );
    assert!(
        rec.mean_reprojection_error < 0.5,
        "{}",
        rec.mean_reprojection_error
    );
    let m = pose_metrics(&rec, &scene);
    assert!(m.auc_30 > 0.97 && m.rra_5 == 1.0, "{m:?}");
    // Without k1 the same keypoints fit worse.
    let pinhole = IncrementalOptions {
        refine_k1_from_images: None,
        ..IncrementalOptions::default()
    };
    let plain = reconstruct(
        &scene.images,
        &scene.pairs,
        450.0,
        &pinhole,
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(plain.k1, 0.0);
    assert!(
        plain.mean_reprojection_error > rec.mean_reprojection_error,
        "{} vs {}",
        plain.mean_reprojection_error,
        rec.mean_reprojection_error
    );
}

#[test]
fn disconnected_images_are_reported_by_name() {
    let mut scene = synthetic(8, 2, FOCAL);
    // Cut image 7 off: drop every pair that involves it.
    scene.pairs.retain(|p| p.i != 7 && p.j != 7);
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        FOCAL,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(rec.registered(), 7);
    assert_eq!(rec.unregistered_names(), vec!["view07.png"]);
    assert!(rec.unregistered_with_reasons()[0].contains("no verified overlap"));
    assert!(nvs::sfm::pipeline::summary(&rec, 1.0).contains("not registered: view07.png"));
}

#[test]
fn bad_input_gives_clear_errors() {
    let scene = synthetic(3, 3, FOCAL);
    let options = IncrementalOptions::default();
    let hidden = ProgressBar::hidden();
    let err = reconstruct(&scene.images[..1], &[], FOCAL, &options, &hidden).unwrap_err();
    assert!(err.to_string().contains("at least two images"), "{err}");
    let err = reconstruct(&scene.images, &[], FOCAL, &options, &hidden).unwrap_err();
    assert!(err.to_string().contains("no two images overlap"), "{err}");
    let mut resized = scene.images.clone();
    resized[2].width = 320;
    let err = reconstruct(&resized, &scene.pairs, FOCAL, &options, &hidden).unwrap_err();
    assert!(
        err.to_string().contains("same size") && err.to_string().contains("view02.png"),
        "{err}"
    );

    let dir = std::env::temp_dir().join(format!("nvs-sfm-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let quiet = SfmOptions {
        progress: false,
        ..SfmOptions::default()
    };
    let one = vec![dir.join("a.png")];
    let err = estimate_cameras(&one, &quiet).unwrap_err();
    assert!(err.to_string().contains("at least two images"), "{err}");
    // A corrupt file is named in the error.
    let corrupt = dir.join("corrupt.png");
    std::fs::write(&corrupt, b"not a png at all").unwrap();
    let good = dir.join("noise.png");
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let noise = image::RgbImage::from_fn(96, 64, |_, _| {
        image::Rgb([rng.random(), rng.random(), rng.random()])
    });
    noise.save(&good).unwrap();
    let err = estimate_cameras(&[good.clone(), corrupt.clone()], &quiet).unwrap_err();
    assert!(format!("{err:#}").contains("corrupt.png"), "{err:#}");
    // Two unrelated noise images do not overlap.
    let other = dir.join("noise2.png");
    let noise2 = image::RgbImage::from_fn(96, 64, |_, _| {
        image::Rgb([rng.random(), rng.random(), rng.random()])
    });
    noise2.save(&other).unwrap();
    let err = estimate_cameras(&[good, other], &quiet).unwrap_err();
    assert!(format!("{err:#}").contains("no two images overlap"), "{err:#}");
    // The VGGT initializer names a missing weights file.
    let err = nvs::sfm::estimate_cameras_vggt(
        &[dir.join("x.png"), dir.join("y.png")],
        &dir.join("none.safetensors"),
        &Default::default(),
        Default::default(),
        false,
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("none.safetensors"), "{err:#}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn writes_poses_json_ply_and_colmap_model() {
    let scene = synthetic(6, 5, FOCAL);
    let rec = reconstruct(
        &scene.images,
        &scene.pairs,
        FOCAL,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    let dir: PathBuf = std::env::temp_dir().join(format!("nvs-sfm-out-{}", std::process::id()));
    let files: Vec<String> = rec.names.clone();
    std::fs::create_dir_all(&dir).unwrap();
    nvs::sfm::export::write_reconstruction(&rec, &files, &dir, &dir).unwrap();
    let entries = nvs::scene::poses_json::read_poses_json(&dir.join("poses.json")).unwrap();
    assert_eq!(entries.len(), rec.registered());
    for (entry, pose) in entries.iter().zip(rec.poses.iter().flatten()) {
        let c = pose.centre();
        assert!(
            (entry.camera_to_world[0][3] - c.x).abs() < 1e-9
                && (entry.camera_to_world[2][3] - c.z).abs() < 1e-9
        );
        assert_eq!(entry.fx, rec.intrinsics[0]);
    }
    let cloud = nvs::io::ply::read_point_cloud(&dir.join("points.ply")).unwrap();
    assert_eq!(cloud.len(), rec.points.len());
    let model = nvs::scene::colmap::ColmapModel::read_text(&dir.join("colmap")).unwrap();
    assert_eq!(model.images.len(), rec.registered());
    assert_eq!(model.points.len(), rec.points.len());
    // Every track entry points at a 2-D point of its image that refers back to the 3-D point.
    for point in &model.points {
        for &(image, index) in &point.track {
            assert_eq!(model.images[&image].points2d[index as usize].1, point.id as i64);
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The image files of the bundled fountain_p11 and their surveyed cameras.
fn fountain_images_and_cameras() -> (Vec<PathBuf>, Vec<nvs::camera::Camera>) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/fountain_p11");
    let scene = nvs::scene::Scene::load(&root, &nvs::scene::LoadOptions::default()).unwrap();
    let files = scene.views.iter().map(|v| v.image_path.clone()).collect();
    let cameras = scene.views.iter().map(|v| v.camera).collect();
    (files, cameras)
}

/// Points triangulated with fountain_p11's surveyed cameras lie in front of them at the facade's
/// distance; with every camera turned by 5° the same images give under a fifth as many (the matches are kept only
/// where they fit the cameras' epipolar geometry).
#[test]
fn known_cameras_triangulate_the_fountain_and_reject_wrong_cameras() {
    use nvs::sfm::known_cameras::{KnownCameraOptions, triangulate_known_cameras};
    let (files, cameras) = fountain_images_and_cameras();
    let pinholes = vec![None; files.len()];
    let options = KnownCameraOptions::default();
    let points = triangulate_known_cameras(&files, &cameras, &pinholes, &options, false).unwrap();
    assert!(points.len() > 1000, "only {} points", points.len());
    // The facade is 5–25 m from the cameras (the survey is in metres).
    let depth_ok = points
        .positions
        .iter()
        .filter(|p| {
            let c = &cameras[0];
            let z = (c.rotation * glam::Vec3::from_array(**p) + c.translation).z;
            (2.0..40.0).contains(&z)
        })
        .count();
    assert!(
        depth_ok * 100 >= points.len() * 95,
        "{depth_ok} of {} at facade depth",
        points.len()
    );

    // Each camera turned by 5° about a random axis through its centre: up to 60 px of epipolar
    // error at f ≈ 690 px, except for the part of the turn that moves points along the epipolar lines.
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let turned: Vec<nvs::camera::Camera> = cameras
        .iter()
        .map(|c| {
            let axis = glam::Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            )
            .normalize();
            let turn = glam::Mat3::from_axis_angle(axis, 5f32.to_radians());
            nvs::camera::Camera {
                rotation: turn * c.rotation,
                translation: turn * c.translation,
                ..*c
            }
        })
        .collect();
    let wrong = triangulate_known_cameras(&files, &turned, &pinholes, &options, false).unwrap();
    assert!(
        wrong.len() * 5 < points.len(),
        "{} points with wrong cameras, {} with the right ones",
        wrong.len(),
        points.len()
    );
}

/// fountain_p11's photos re-imaged through a lens (OpenCV model, k1 = 0.15: 7 % of stretch in the
/// corners, about 32 px at this size) and triangulated with the surveyed cameras: told of the lens, the
/// points land where the photos' own do; taken as pinhole images, they are displaced.
#[test]
fn known_cameras_triangulate_through_the_lens_distortion() {
    use nvs::scene::Distortion;
    use nvs::sfm::known_cameras::{KnownCameraOptions, triangulate_known_cameras};
    let (files, cameras) = fountain_images_and_cameras();
    let lens = Distortion::Opencv {
        k1: 0.15,
        k2: 0.0,
        p1: 0.001,
        p2: -0.001,
    };
    let dir = std::env::temp_dir().join(format!("nvs-sfm-lens-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut through_lens = Vec::new();
    for (file, camera) in files.iter().zip(&cameras) {
        let photo = image::open(file).unwrap().to_rgb8();
        let camera = camera.scaled(photo.width(), photo.height());
        // Pixel p of the lens's image shows what the pinhole sees at the undistorted p.
        let lensed = image::RgbImage::from_fn(photo.width(), photo.height(), |i, j| {
            let [u, v] = lens
                .undistort_pixel(&camera, [f64::from(i) + 0.5, f64::from(j) + 0.5])
                .unwrap();
            let (x, y) = (u - 0.5, v - 0.5);
            if x < 0.0 || y < 0.0 || x > f64::from(photo.width() - 1) || y > f64::from(photo.height() - 1) {
                return image::Rgb([0, 0, 0]);
            }
            let (x0, y0) = (x.floor() as u32, y.floor() as u32);
            let (x1, y1) = ((x0 + 1).min(photo.width() - 1), (y0 + 1).min(photo.height() - 1));
            let (ax, ay) = (x - f64::from(x0), y - f64::from(y0));
            let p = |a: u32, b: u32, k: usize| f64::from(photo.get_pixel(a, b).0[k]);
            image::Rgb(std::array::from_fn(|k| {
                let top = p(x0, y0, k) + ax * (p(x1, y0, k) - p(x0, y0, k));
                let bottom = p(x0, y1, k) + ax * (p(x1, y1, k) - p(x0, y1, k));
                (top + ay * (bottom - top)).round() as u8
            }))
        });
        let path = dir.join(file.file_name().unwrap()).with_extension("png");
        lensed.save(&path).unwrap();
        through_lens.push(path);
    }
    let options = KnownCameraOptions::default();
    let pinholes = vec![None; files.len()];
    let photos = triangulate_known_cameras(&files, &cameras, &pinholes, &options, false).unwrap();
    let lenses = vec![Some(lens); files.len()];
    let told = triangulate_known_cameras(&through_lens, &cameras, &lenses, &options, false).unwrap();
    let untold = triangulate_known_cameras(&through_lens, &cameras, &pinholes, &options, false).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();

    // Median distance (metres) from each point to the nearest of the photos' points.
    let median_offset = |cloud: &nvs::point_cloud::PointCloud| {
        let mut d: Vec<f32> = cloud
            .positions
            .iter()
            .map(|p| {
                let p = glam::Vec3::from_array(*p);
                photos
                    .positions
                    .iter()
                    .map(|q| p.distance(glam::Vec3::from_array(*q)))
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        d.sort_by(f32::total_cmp);
        d[d.len() / 2]
    };
    let (told_offset, untold_offset) = (median_offset(&told), median_offset(&untold));
    eprintln!(
        "photos {} points; through the lens, told {} (median offset {told_offset:.3} m), untold {} ({untold_offset:.3} m)",
        photos.len(),
        told.len(),
        untold.len()
    );
    assert!(
        told.len() * 10 >= photos.len() * 8,
        "{} points through the lens, {} from the photos",
        told.len(),
        photos.len()
    );
    assert!(
        told_offset * 1.5 < untold_offset,
        "median offset {told_offset} m told of the lens, {untold_offset} m not"
    );
}

/// The true cameras of `scene` as a reconstruction without points.
fn true_reconstruction(scene: &Synthetic) -> Reconstruction {
    Reconstruction {
        names: scene.images.iter().map(|im| im.name.clone()).collect(),
        width: WIDTH,
        height: HEIGHT,
        intrinsics: [FOCAL, WIDTH as f64 / 2.0, HEIGHT as f64 / 2.0],
        k1: 0.0,
        poses: scene.poses.iter().copied().map(Some).collect(),
        points: Vec::new(),
        mean_reprojection_error: 0.0,
        unregistered_reasons: vec![None; scene.poses.len()],
        graph: Default::default(),
        report: None,
    }
}

/// The true cameras with images `block` turned by `degrees` about the vertical through their centroid:
/// each block is consistent in itself, the whole is bent (as a loop that does not close).
fn with_rotated_block(scene: &Synthetic, block: std::ops::Range<usize>, degrees: f64) -> Reconstruction {
    let mut bent = true_reconstruction(scene);
    let turn = *nalgebra::Rotation3::from_scaled_axis(Vector3::y() * degrees.to_radians()).matrix();
    let centroid = block
        .clone()
        .map(|k| scene.poses[k].centre())
        .sum::<Vector3<f64>>()
        / block.len() as f64;
    for k in block {
        let pose = scene.poses[k];
        let centre = centroid + turn * (pose.centre() - centroid);
        let rotation = pose.rotation * turn.transpose();
        bent.poses[k] = Some(Pose {
            rotation,
            translation: -(rotation * centre),
        });
    }
    bent
}

#[test]
fn the_check_passes_true_cameras_and_flags_a_rotated_block() {
    use nvs::sfm::check::{CheckOptions, check_solution};
    let scene = synthetic(14, 11, FOCAL);
    let truth = true_reconstruction(&scene);
    let options = CheckOptions::default();
    let check = check_solution(&truth, &scene.images, &scene.pairs, &options);
    assert!(check.passed, "{:?}", check.doubtful());
    assert!(check.agreement > 0.95, "{}", check.agreement);

    // The same cameras with 7–13 turned by 12° about their centroid: the pairs across the fold disagree.
    let bent = with_rotated_block(&scene, 7..14, 12.0);
    let check = check_solution(&bent, &scene.images, &scene.pairs, &options);
    assert!(!check.passed);
    let doubtful = check.doubtful();
    assert!(
        !doubtful.is_empty() && check.agreement < 0.9,
        "{doubtful:?} {}",
        check.agreement
    );
    assert!(!check.worst_pairs.is_empty());
    for p in &check.worst_pairs {
        assert!(
            (p.i < 7) != (p.j < 7),
            "pair {}-{} within a block disagrees",
            p.i,
            p.j
        );
    }
    // An unregistered image fails the check and is named.
    let mut partial = truth.clone();
    partial.poses[3] = None;
    let check = check_solution(&partial, &scene.images, &scene.pairs, &options);
    assert!(!check.passed && check.doubtful() == vec!["view03.png"]);
}

#[test]
fn auto_positioning_repairs_a_bent_global_solution() {
    // The global solve is stood in for by a bent solution (images 7–13 turned by 15°), the failure the
    // check exists for; the repair solves the view graph incrementally and must keep that solution.
    use nvs::sfm::Positioning;
    use nvs::sfm::check::{CheckOptions, check_solution};
    use nvs::sfm::pipeline::solve_checked;
    let scene = synthetic(14, 12, FOCAL);
    let bent = with_rotated_block(&scene, 7..14, 15.0);
    let mut told = false;
    let (rec, check, kept, attempts) = solve_checked(
        Positioning::Auto,
        FOCAL,
        |positioning| match positioning {
            Positioning::Global => Ok(bent.clone()),
            _ => reconstruct(
                &scene.images,
                &scene.pairs,
                FOCAL,
                &IncrementalOptions::default(),
                &ProgressBar::hidden(),
            ),
        },
        |r| check_solution(r, &scene.images, &scene.pairs, &CheckOptions::default()),
        |_| told = true,
    )
    .unwrap();
    assert!(told);
    assert_eq!(kept, Positioning::Incremental);
    assert_eq!(attempts.len(), 2);
    assert!(
        !attempts[0].passed && !attempts[0].doubtful.is_empty(),
        "{attempts:?}"
    );
    assert!(check.passed && attempts[1].passed, "{:?}", check.doubtful());
    let m = pose_metrics(&rec, &scene);
    assert!(m.auc_30 > 0.97 && m.rra_5 == 1.0, "{m:?}");

    // A global solution that passes is kept without a second solve; `global` never repairs.
    for positioning in [Positioning::Auto, Positioning::Global] {
        let mut solves = 0;
        let (_, _, kept, attempts) = solve_checked(
            positioning,
            FOCAL,
            |_| {
                solves += 1;
                Ok(if positioning == Positioning::Auto {
                    true_reconstruction(&scene)
                } else {
                    bent.clone()
                })
            },
            |r| check_solution(r, &scene.images, &scene.pairs, &CheckOptions::default()),
            |_| {},
        )
        .unwrap();
        assert_eq!((solves, attempts.len(), kept), (1, 1, Positioning::Global));
    }
}

/// SIFT-like features of a synthetic scene: one random descriptor per scene point, seen with a little
/// noise in every image (image `scrambled` gets descriptors of its own, which match nothing).
fn synthetic_features(
    scene: &Synthetic,
    seed: u64,
    scrambled: Option<usize>,
) -> Vec<nvs::features::Features> {
    use nvs::features::{Descriptors, Features, Keypoint};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let points = scene.point_of.iter().flatten().max().map_or(0, |&p| p + 1);
    let random =
        |rng: &mut rand::rngs::StdRng| -> [u8; 128] { std::array::from_fn(|_| rng.random_range(0..=255u8)) };
    let descriptors: Vec<[u8; 128]> = (0..points).map(|_| random(&mut rng)).collect();
    scene
        .images
        .iter()
        .zip(&scene.point_of)
        .enumerate()
        .map(|(k, (image, seen))| Features {
            width: image.width,
            height: image.height,
            keypoints: image
                .keypoints
                .iter()
                .map(|p| Keypoint {
                    x: p[0] as f32,
                    y: p[1] as f32,
                    octave: 0,
                    angle: 0.0,
                    response: 1.0,
                })
                .collect(),
            descriptors: Descriptors::Sift(
                seen.iter()
                    .map(|&p| {
                        if Some(k) == scrambled {
                            random(&mut rng)
                        } else {
                            descriptors[p].map(|v| v.saturating_add(rng.random_range(0..8u8)))
                        }
                    })
                    .collect(),
            ),
            colors: image.colors.clone(),
        })
        .collect()
}

#[test]
fn an_image_without_a_verified_pair_is_registered_against_the_model() {
    use nvs::sfm::late_registration::register_against_model;
    let scene = synthetic(10, 21, FOCAL);
    // Images 4 and 7 lost every pair (as when each falls under the two-view thresholds); 7's
    // descriptors match nothing.
    let pairs: Vec<VerifiedPair> = scene
        .pairs
        .iter()
        .filter(|p| ![4, 7].contains(&p.i) && ![4, 7].contains(&p.j))
        .cloned()
        .collect();
    let mut rec = reconstruct(
        &scene.images,
        &pairs,
        FOCAL,
        &IncrementalOptions::default(),
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert_eq!(rec.unregistered_names(), vec!["view04.png", "view07.png"]);
    let features = synthetic_features(&scene, 22, Some(7));
    let late = register_against_model(&mut rec, &features, &SfmOptions::default(), &|_| None).registered;
    assert_eq!(late.len(), 1, "{late:?}");
    assert_eq!(late[0].name, "view04.png");
    assert!(
        late[0].inliers as f64 > 0.8 * late[0].correspondences as f64,
        "{late:?}"
    );
    assert_eq!(rec.unregistered_names(), vec!["view07.png"]);
    let m = pose_metrics(&rec, &scene);
    assert_eq!(m.registered_images, 9);
    // Every registered pose is right: the pairs among the nine are all within 5°.
    let pairs_of_nine = 9 * 8 / 2;
    assert!(m.rra_5 * m.pairs as f64 >= pairs_of_nine as f64 - 0.5, "{m:?}");
    // The new image's inliers joined the tracks.
    assert!(
        rec.points
            .iter()
            .filter(|p| p.track.iter().any(|&(i, _)| i == 4))
            .count()
            >= late[0].inliers
    );
    // Its pairs with the images that see it were verified on their own, for the check.
    assert!(!late[0].verified_pairs.is_empty(), "{late:?}");

    // Image 7's own descriptors match nothing; more keypoints of it (as the affine-simulated views
    // give) that do match place it, and index its track entries past its own keypoints.
    let clean = synthetic_features(&scene, 22, None);
    let own = features[7].len();
    let wide = |u: usize| (u == 7).then(|| clean[7].clone());
    let late = register_against_model(&mut rec, &features, &SfmOptions::default(), &wide);
    assert_eq!(late.registered.len(), 1);
    assert_eq!(late.registered[0].name, "view07.png");
    assert_eq!(late.features[0].0, 7);
    assert_eq!(late.features[0].1.len(), 2 * own);
    assert!(
        late.pairs
            .iter()
            .all(|p| p.i == 7 && p.matches.iter().all(|&(k, _)| k as usize >= own))
    );
    assert!(!late.pairs.is_empty());
    assert_eq!(pose_metrics(&rec, &scene).registered_images, 10);
    let m = pose_metrics(&rec, &scene);
    assert!(m.rra_5 > 0.99, "{m:?}");
}

/// A photo's mask (`masks/` beside its `images/` folder) keeps the detector's keypoints off black, as
/// COLMAP's `--ImageReader.mask_path` does; the same photo without the mask has keypoints there.
#[test]
fn keypoints_on_a_masks_black_are_left_out() {
    let dir = std::env::temp_dir().join(format!("nvs-sfm-masks-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let photo = dir.join("images/fern.png");
    std::fs::copy(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/fern/images_8/image000.png"),
        &photo,
    )
    .unwrap();
    let params = nvs::features::FeatureParams::Orb(nvs::features::OrbParams::default());
    let detect = || nvs::sfm::pipeline::detect_all(std::slice::from_ref(&photo), &params, false).unwrap();
    let whole = detect().remove(0);
    let left = |f: &nvs::features::Features| f.keypoints.iter().filter(|k| k.x < 252.0).count();
    assert!(left(&whole) > 100, "{} keypoints on the left half", left(&whole));
    std::fs::create_dir_all(dir.join("masks")).unwrap();
    image::GrayImage::from_fn(504, 378, |x, _| image::Luma([if x < 252 { 0 } else { 255 }]))
        .save(dir.join("masks/fern.png.png"))
        .unwrap();
    let masked = detect().remove(0);
    assert_eq!(left(&masked), 0);
    assert_eq!(masked.len(), whole.len() - left(&whole));
    let descriptors = match &masked.descriptors {
        nvs::features::Descriptors::Orb(d) => d.len(),
        nvs::features::Descriptors::Sift(d) => d.len(),
    };
    assert_eq!((descriptors, masked.colors.len()), (masked.len(), masked.len()));
    std::fs::remove_dir_all(&dir).unwrap();
}
