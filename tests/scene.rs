//! Scene loaders on the bundled scenes (scenes/) and on small bad files written to a temporary folder.

use std::path::{Path, PathBuf};

use glam::{Quat, Vec3};
use nvs::scene::colmap::{ColmapCamera, ColmapImage, ColmapModel, ColmapPoint};
use nvs::scene::poses_json::{PoseEntry, read_poses_json, write_poses_json};
use nvs::scene::{Distortion, LoadOptions, Scene, SceneError, SceneSource, Split};

fn scenes() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-scene-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn err_text(result: anyhow::Result<Scene>) -> String {
    format!("{:#}", result.expect_err("expected an error"))
}

#[test]
fn lego_transforms_match_its_poses_json() {
    let scene = Scene::load(&scenes().join("lego"), &LoadOptions::default()).unwrap();
    assert_eq!(scene.source, SceneSource::Transforms);
    assert!(scene.ground_truth_poses);
    assert_eq!(scene.train_views().count(), 100);
    assert_eq!(scene.test_views().count(), 200);
    // poses.json was converted independently (by the scene's author) from the same transforms files.
    let entries = read_poses_json(&scenes().join("lego/poses.json")).unwrap();
    assert_eq!(entries.len(), 300);
    for e in &entries {
        let view = scene
            .views
            .iter()
            .find(|v| v.name == e.file)
            .unwrap_or_else(|| panic!("no view {}", e.file));
        assert_eq!(Some(view.split), e.split);
        let (a, b) = (view.camera, e.camera());
        assert_eq!((a.width, a.height), (200, 200));
        assert!(
            (a.fx - b.fx).abs() < 1e-3 && (a.fy - b.fy).abs() < 1e-3,
            "{} vs {}",
            a.fx,
            b.fx
        );
        assert!((a.cx - 100.0).abs() < 1e-6 && (a.cy - 100.0).abs() < 1e-6);
        assert!(
            a.camera_to_world().abs_diff_eq(b.camera_to_world(), 1e-5),
            "{}",
            e.file
        );
    }
    // OpenCV axes: every camera looks at the object near the origin (+z towards it).
    for v in &scene.views {
        let p = v.camera.rotation * Vec3::ZERO + v.camera.translation;
        assert!(p.z > 2.0, "{}: origin at camera depth {}", v.name, p.z);
        let px = v.camera.project(Vec3::ZERO).unwrap();
        assert!(
            (px - glam::Vec2::splat(100.0)).length() < 40.0,
            "{}: origin projects to {px}",
            v.name
        );
    }
}

#[test]
fn rgba_is_composited_and_downscaled_with_a_box_filter() {
    let full = Scene::load(&scenes().join("lego"), &LoadOptions::default()).unwrap();
    let half = Scene::load(
        &scenes().join("lego"),
        &LoadOptions {
            downscale: Some(2),
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let (vf, vh) = (&full.views[0], &half.views[0]);
    assert_eq!((vh.camera.width, vh.camera.height), (100, 100));
    assert!((vh.camera.fx * 2.0 - vf.camera.fx).abs() < 1e-4 && (vh.camera.cx - 50.0).abs() < 1e-6);
    let black = vf.load_rgb([0.0; 3]).unwrap();
    let white = vf.load_rgb([1.0; 3]).unwrap();
    let raw = image::open(&vf.image_path).unwrap().to_rgba32f();
    for (x, y) in [(0, 0), (100, 100), (90, 130), (57, 101)] {
        let [r, g, b, a] = raw.get_pixel(x, y).0;
        let want_white = [r * a + 1.0 - a, g * a + 1.0 - a, b * a + 1.0 - a];
        let want_black = [r * a, g * a, b * a];
        for c in 0..3 {
            assert!((white.get_pixel(x, y).0[c] - want_white[c]).abs() < 1e-6);
            assert!((black.get_pixel(x, y).0[c] - want_black[c]).abs() < 1e-6);
        }
    }
    assert_eq!(
        white.get_pixel(0, 0).0,
        [1.0; 3],
        "the background corner is transparent"
    );
    let small = vh.load_rgb([1.0; 3]).unwrap();
    assert_eq!(small.dimensions(), (100, 100));
    for (x, y) in [(50, 50), (45, 65), (10, 80)] {
        for c in 0..3 {
            let mean: f32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|(dx, dy)| white.get_pixel(2 * x + dx, 2 * y + dy).0[c])
                .sum::<f32>()
                / 4.0;
            assert!((small.get_pixel(x, y).0[c] - mean).abs() < 1e-6);
        }
    }
    // max_size keeps the aspect ratio (fern 504x378 → 200x150) and resizes the image to match.
    let fern = Scene::load(
        &scenes().join("fern"),
        &LoadOptions {
            max_size: Some(200),
            ..LoadOptions::default()
        },
    )
    .unwrap();
    let v = &fern.views[1];
    assert_eq!((v.camera.width, v.camera.height), (200, 150));
    assert_eq!(v.load_rgb([1.0; 3]).unwrap().dimensions(), (200, 150));
    assert_eq!(
        nvs::scene::target_size(
            504,
            378,
            &LoadOptions {
                downscale: Some(4),
                ..Default::default()
            }
        ),
        (126, 95)
    );
}

#[test]
fn poses_json_scenes() {
    let fern = Scene::load(&scenes().join("fern"), &LoadOptions::default()).unwrap();
    assert_eq!(fern.source, SceneSource::PosesJson);
    assert!(!fern.ground_truth_poses, "LLFF poses are a COLMAP estimate");
    assert_eq!(fern.views.len(), 20);
    let test: Vec<&str> = fern.test_views().map(|v| v.name.as_str()).collect();
    assert_eq!(
        test,
        [
            "images_8/image000.png",
            "images_8/image008.png",
            "images_8/image016.png"
        ]
    );
    assert!(
        matches!(fern.views[0].distortion, Some(Distortion::SimpleRadial { k1 }) if (k1 - 0.01975).abs() < 1e-5)
    );
    assert!((fern.views[0].camera.fx - 407.5658).abs() < 1e-3);

    let fountain = Scene::load(&scenes().join("fountain_p11"), &LoadOptions::default()).unwrap();
    assert!(
        !fountain.ground_truth_poses,
        "poses.json carries no claim of exactness"
    );
    assert_eq!(fountain.views.len(), 11);
    assert_eq!(fountain.test_views().count(), 2);
    assert!(fountain.views.iter().all(|v| v.distortion.is_none()));

    let kermit = Scene::load(&scenes().join("kermit"), &LoadOptions::default()).unwrap();
    assert_eq!(kermit.views.len(), 9, "2 of the 11 images have no pose");
    assert!(
        kermit
            .views
            .iter()
            .all(|v| matches!(v.distortion, Some(Distortion::Opencv { .. })))
    );
    let test: Vec<&str> = kermit.test_views().map(|v| v.name.as_str()).collect();
    assert_eq!(test, ["images/kermit000.jpg", "images/kermit008.jpg"]);
}

#[test]
fn poses_json_round_trip_and_llff_split() {
    let dir = scratch("poses");
    let scene = Scene::load(&scenes().join("fountain_p11"), &LoadOptions::default()).unwrap();
    let mut entries = scene.pose_entries();
    for e in &mut entries {
        e.split = None;
    }
    let path = dir.join("poses.json");
    write_poses_json(&path, &entries).unwrap();
    // serde_json's float parsing may differ from the written value in the last bit.
    let read = read_poses_json(&path).unwrap();
    assert_eq!(read.len(), entries.len());
    for (r, e) in read.iter().zip(&entries) {
        assert_eq!(
            (&r.file, r.width, r.height, r.split, r.distortion),
            (&e.file, e.width, e.height, e.split, e.distortion)
        );
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1.0);
        assert!(close(r.fx, e.fx) && close(r.fy, e.fy) && close(r.cx, e.cx) && close(r.cy, e.cy));
        for (ra, ea) in r
            .camera_to_world
            .iter()
            .flatten()
            .zip(e.camera_to_world.iter().flatten())
        {
            assert!(close(*ra, *ea), "{ra} vs {ea}");
        }
    }
    // Without a split key, image i of the sorted folder is a test view when i % 8 == 0.
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for v in &scene.views {
        std::fs::copy(&v.image_path, dir.join(&v.name)).unwrap();
    }
    let reloaded = Scene::load(&dir, &LoadOptions::default()).unwrap();
    let test: Vec<&str> = reloaded.test_views().map(|v| v.name.as_str()).collect();
    assert_eq!(test, ["images/0000.jpg", "images/0008.jpg"]);
    for (a, b) in reloaded.views.iter().zip(&scene.views) {
        // Centres around 20 m: f32 rounding of the inverse.
        assert!(
            a.camera
                .camera_to_world()
                .abs_diff_eq(b.camera.camera_to_world(), 1e-4)
        );
        assert_eq!(a.camera.fx, b.camera.fx);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn images_only_folder_reports_no_poses() {
    let dir = scratch("images-only");
    for i in 0..3 {
        image::RgbImage::new(8, 6)
            .save(dir.join(format!("img{i}.png")))
            .unwrap();
    }
    let err = Scene::load(&dir, &LoadOptions::default()).unwrap_err();
    match err.downcast_ref::<SceneError>() {
        Some(SceneError::NoPoses { images, .. }) => assert_eq!(images.len(), 3),
        other => panic!("expected NoPoses, got {other:?}"),
    }
    let empty = scratch("empty");
    assert!(matches!(
        Scene::load(&empty, &LoadOptions::default())
            .unwrap_err()
            .downcast_ref(),
        Some(SceneError::Empty(_))
    ));
    let err = err_text(Scene::load(&empty.join("missing"), &LoadOptions::default()));
    assert!(err.contains("does not exist"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&empty).unwrap();
}

fn write_transforms(dir: &Path, file: &str, body: &str) {
    std::fs::write(dir.join(file), body).unwrap();
}

#[test]
fn bad_transforms_files_name_the_problem() {
    let dir = scratch("bad-transforms");
    image::RgbaImage::new(16, 12).save(dir.join("a.png")).unwrap();
    let frame =
        |path: &str, matrix: &str| format!(r#"{{"file_path": "{path}", "transform_matrix": {matrix}}}"#);
    let good = "[[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]";

    write_transforms(
        &dir,
        "transforms_train.json",
        &format!(
            r#"{{"camera_angle_x": 0.7, "frames": [{}]}}"#,
            frame("./missing", good)
        ),
    );
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("transforms_train.json") && err.contains("missing") && err.contains("does not exist"),
        "{err}"
    );

    write_transforms(
        &dir,
        "transforms_train.json",
        "{\n  \"camera_angle_x\": 0.7,\n  \"frames\": [\n    {,}\n]}",
    );
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("transforms_train.json") && err.contains("line 4"),
        "{err}"
    );

    let three_by_three = "[[1,0,0],[0,1,0],[0,0,1]]";
    write_transforms(
        &dir,
        "transforms_train.json",
        &format!(
            r#"{{"camera_angle_x": 0.7, "frames": [{}]}}"#,
            frame("./a", three_by_three)
        ),
    );
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("transform_matrix row 0 has 3 values, expected 4") && err.contains("frame 0"),
        "{err}"
    );

    write_transforms(
        &dir,
        "transforms_train.json",
        &format!(r#"{{"frames": [{}]}}"#, frame("./a", good)),
    );
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("camera_angle_x"), "{err}");

    // A good file: the OpenGL camera (looking down −z) becomes OpenCV (looking down +z).
    write_transforms(
        &dir,
        "transforms_train.json",
        &format!(r#"{{"camera_angle_x": 0.7, "frames": [{}]}}"#, frame("./a", good)),
    );
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    let cam = scene.views[0].camera;
    assert_eq!((cam.width, cam.height), (16, 12));
    assert!((cam.fx - 8.0 / (0.35f32).tan()).abs() < 1e-4);
    assert!(
        cam.project(Vec3::new(0.0, 0.0, 0.0)).is_some(),
        "the origin is in front of a camera at z = 3 looking down −z"
    );
    assert!(cam.project(Vec3::new(0.0, 0.0, 5.0)).is_none());
    // World +y (up in OpenGL) projects above the centre (smaller pixel y, OpenCV y down).
    assert!(cam.project(Vec3::new(0.0, 0.5, 0.0)).unwrap().y < cam.cy);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn nerfstudio_transforms_with_intrinsics_and_no_split() {
    let dir = scratch("nerfstudio");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let mut frames = Vec::new();
    for i in 0..10 {
        image::RgbImage::new(40, 30)
            .save(dir.join(format!("images/frame_{i:05}.png")))
            .unwrap();
        frames.push(format!(
            r#"{{"file_path": "images/frame_{i:05}.png", "transform_matrix": [[1,0,0,{i}],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}}"#
        ));
    }
    let body = format!(
        r#"{{"fl_x": 50.0, "fl_y": 52.0, "cx": 19.5, "cy": 15.25, "w": 40, "h": 30, "k1": 0.01, "camera_model": "OPENCV", "frames": [{}]}}"#,
        frames.join(",")
    );
    let body = body.replacen('{', r#"{"ply_file_path": "sparse_pc.ply", "#, 1);
    let cloud = nvs::point_cloud::PointCloud {
        positions: vec![[0.5, 0.25, 2.0]; 4],
        colors: vec![[9, 8, 7]; 4],
    };
    nvs::io::ply::write_point_cloud(&dir.join("sparse_pc.ply"), &cloud).unwrap();
    write_transforms(&dir, "transforms.json", &body);
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(scene.views.len(), 10);
    assert_eq!(scene.points.as_ref(), Some(&cloud));
    assert!(
        !scene.ground_truth_poses,
        "nerfstudio poses usually come from COLMAP"
    );
    let test: Vec<&str> = scene.test_views().map(|v| v.name.as_str()).collect();
    assert_eq!(test, ["images/frame_00000.png", "images/frame_00008.png"]);
    let v = &scene.views[3];
    assert_eq!(
        (v.camera.fx, v.camera.fy, v.camera.cx, v.camera.cy),
        (50.0, 52.0, 19.5, 15.25)
    );
    assert!(v.camera.centre().abs_diff_eq(Vec3::new(3.0, 0.0, 4.0), 1e-6));
    assert!(matches!(v.distortion, Some(Distortion::Opencv { k1, .. }) if k1 == 0.01));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// nerfstudio's fisheye cameras and its own split: OPENCV_FISHEYE is read with k1–k4 (and images are
/// undistorted through it), `train_filenames` / `val_filenames` / `test_filenames` decide the split,
/// an unlisted frame is left out, and a model nvs does not have is refused by name.
#[test]
fn nerfstudio_fisheye_and_its_filename_split() {
    let dir = scratch("nerfstudio-fisheye");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let mut frames = Vec::new();
    for i in 0..4 {
        image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([(x * 6) as u8, (y * 8) as u8, 50]))
            .save(dir.join(format!("images/f{i}.png")))
            .unwrap();
        frames.push(format!(
            r#"{{"file_path": "images/f{i}.png", "transform_matrix": [[1,0,0,{i}],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}}"#
        ));
    }
    let body = |model: &str| {
        format!(
            r#"{{"fl_x": 20.0, "fl_y": 20.0, "cx": 20, "cy": 15, "w": 40, "h": 30, "camera_model": "{model}",
               "k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": 0.0005,
               "train_filenames": ["images/f0.png", "./images/f2.png"], "val_filenames": ["images/f1.png"],
               "frames": [{}]}}"#,
            frames.join(",")
        )
    };
    write_transforms(&dir, "transforms.json", &body("OPENCV_FISHEYE"));
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    let names: Vec<(&str, Split)> = scene.views.iter().map(|v| (v.name.as_str(), v.split)).collect();
    assert_eq!(
        names,
        [
            ("images/f0.png", Split::Train),
            ("images/f1.png", Split::Test),
            ("images/f2.png", Split::Train)
        ]
    );
    let d = scene.views[0].distortion.unwrap();
    assert_eq!(
        d,
        Distortion::OpencvFisheye {
            k1: 0.05,
            k2: -0.01,
            k3: 0.002,
            k4: 0.0005
        }
    );
    // The equidistant model: a ray 0.5 off the axis (θ = atan 0.5) lands at θ_d along the same direction.
    let theta = 0.5f64.atan();
    let theta_d = theta
        * (1.0 + 0.05 * theta.powi(2) - 0.01 * theta.powi(4)
            + 0.002 * theta.powi(6)
            + 0.0005 * theta.powi(8));
    let [x, y] = d.distort([0.3, 0.4]);
    assert!((x - 0.3 * theta_d / 0.5).abs() < 1e-12 && (y - 0.4 * theta_d / 0.5).abs() < 1e-12);
    assert_eq!(d.distort([0.0, 0.0]), [0.0, 0.0]);
    assert_eq!(scene.views[0].load_rgb([0.0; 3]).unwrap().dimensions(), (40, 30));
    // OPENCV with nerfstudio's k4 (an r⁸ term no COLMAP model has) and a model nvs lacks: refused by name.
    write_transforms(&dir, "transforms.json", &body("OPENCV"));
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("k4 is given") && err.contains("frame 0"), "{err}");
    // OPENCV with k3 alone is FULL_OPENCV.
    write_transforms(
        &dir,
        "transforms.json",
        &body("OPENCV").replace(r#""k4": 0.0005"#, r#""k4": 0"#),
    );
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(
        scene.views[0].distortion,
        Some(Distortion::FullOpencv {
            k1: 0.05,
            k2: -0.01,
            p1: 0.0,
            p2: 0.0,
            k3: 0.002,
            k4: 0.0,
            k5: 0.0,
            k6: 0.0
        })
    );
    write_transforms(&dir, "transforms.json", &body("EQUIRECTANGULAR"));
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("camera_model EQUIRECTANGULAR: not supported"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// nerfstudio's `distortion_params` list, its FISHEYE624 (Project Aria's lens, read as COLMAP's
/// RAD_TAN_THIN_PRISM_FISHEYE, whose projection `every_colmap_model_projects_as_colmap_does` checks),
/// and its Brown coefficients on any perspective model name.
#[test]
fn nerfstudio_distortion_params_and_fisheye624() {
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cameras/colmap_models.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let aria = fixture["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["model"] == "RAD_TAN_THIN_PRISM_FISHEYE")
        .unwrap();
    let params: Vec<f64> = serde_json::from_value(aria["params"].clone()).unwrap();
    let (width, height) = (aria["width"].as_u64().unwrap(), aria["height"].as_u64().unwrap());
    let dir = scratch("nerfstudio-distortion-params");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let frame = |i: usize, extra: &str| {
        format!(
            r#"{{"file_path": "images/f{i}.png", {extra} "transform_matrix": [[1,0,0,{i}],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}}"#
        )
    };
    for i in 0..4 {
        image::RgbImage::new(width as u32, height as u32)
            .save(dir.join(format!("images/f{i}.png")))
            .unwrap();
    }
    let body = |top: &str, frames: &[String]| {
        format!(
            r#"{{"fl_x": {}, "fl_y": {}, "cx": {}, "cy": {}, "w": {width}, "h": {height}, {top} "frames": [{}]}}"#,
            params[0],
            params[1],
            params[2],
            params[3],
            frames.join(",")
        )
    };
    let plain: Vec<String> = (0..4).map(|i| frame(i, "")).collect();
    let load = |text: &str| {
        write_transforms(&dir, "transforms.json", text);
        Scene::load(&dir, &LoadOptions::default())
    };

    // FISHEYE624 is COLMAP's RAD_TAN_THIN_PRISM_FISHEYE with the same sixteen numbers.
    let list = format!("{:?}", &params[4..]);
    let scene = load(&body(
        &format!(
            r#""camera_model": "FISHEYE624", "distortion_params": {list}, "fisheye_crop_radius": 300.0,"#
        ),
        &plain,
    ))
    .unwrap();
    let colmap = ColmapCamera {
        id: 1,
        model: "RAD_TAN_THIN_PRISM_FISHEYE".into(),
        width,
        height,
        params: params.clone(),
    };
    let (k, expected) = nvs::scene::colmap_intrinsics(&colmap).unwrap();
    let c = &scene.views[0].camera;
    assert_eq!([c.fx, c.fy, c.cx, c.cy], k);
    assert_eq!(scene.views[0].distortion, expected);
    let refused = |top: &str| err_text(load(&body(top, &plain)));
    let err = refused(r#""camera_model": "FISHEYE624", "distortion_params": [0.1, 0, 0, 0, 0, 0],"#);
    assert!(
        err.contains("has 6 values, expected 12") && err.contains("frame 0"),
        "{err}"
    );
    let err = refused(r#""camera_model": "FISHEYE624", "k1": 0.1,"#);
    assert!(
        err.contains("FISHEYE624 takes its coefficients from distortion_params"),
        "{err}"
    );

    // The list form of OPENCV is [k1, k2, k3, k4, p1, p2], the same lens as the named keys.
    let named = load(&body(
        r#""camera_model": "OPENCV", "k1": 0.05, "k2": -0.01, "k3": 0.002, "p1": 0.001, "p2": -0.002,"#,
        &plain,
    ))
    .unwrap();
    let listed = load(&body(
        r#""camera_model": "OPENCV", "distortion_params": [0.05, -0.01, 0.002, 0, 0.001, -0.002],"#,
        &plain,
    ))
    .unwrap();
    assert!(
        matches!(named.views[0].distortion, Some(Distortion::FullOpencv { k3, p2, .. }) if k3 == 0.002 && p2 == -0.002)
    );
    assert_eq!(named.views[0].distortion, listed.views[0].distortion);
    let err = refused(r#""distortion_params": [0.05, 0, 0, 0, 0, 0], "k1": 0.05,"#);
    assert!(err.contains("both distortion_params and k1"), "{err}");
    let err = refused(r#""distortion_params": [0.05, 0, 0],"#);
    assert!(err.contains("has 3 values, expected 6"), "{err}");

    // A frame's coefficients replace the file's whole lens; nerfstudio applies them on PINHOLE too.
    let mut frames = plain.clone();
    frames[1] = frame(1, r#""distortion_params": [0, 0.02, 0, 0, 0, 0],"#);
    let scene = load(&body(r#""camera_model": "PINHOLE", "k1": 0.01,"#, &frames)).unwrap();
    let opencv = |k1, k2| {
        Some(Distortion::Opencv {
            k1,
            k2,
            p1: 0.0,
            p2: 0.0,
        })
    };
    let by_name = |name: &str| scene.views.iter().find(|v| v.name == name).unwrap().distortion;
    assert_eq!(by_name("images/f0.png"), opencv(0.01, 0.0));
    assert_eq!(by_name("images/f1.png"), opencv(0.0, 0.02));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// nerfstudio's `mask_path`: read per frame relative to the file, a mask of 0 and 1 as one of 0 and
/// 255, resized with the image to the loaded size; a missing mask or one of another shape is refused by
/// name.
#[test]
fn nerfstudio_masks_are_read_at_the_loaded_size() {
    let dir = scratch("nerfstudio-masks");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("masks")).unwrap();
    let mut frames = Vec::new();
    for i in 0..4 {
        image::RgbImage::new(40, 30)
            .save(dir.join(format!("images/f{i}.png")))
            .unwrap();
        // Values 0 and 1: the right quarter and a 4×4 block at (8, 8) do not count.
        image::GrayImage::from_fn(40, 30, |x, y| {
            let ignored = x >= 30 || ((8..12).contains(&x) && (8..12).contains(&y));
            image::Luma([u8::from(!ignored)])
        })
        .save(dir.join(format!("masks/f{i}.png")))
        .unwrap();
        let mask = if i == 3 {
            String::new()
        } else {
            format!(r#""mask_path": "masks/f{i}.png","#)
        };
        frames.push(format!(
            r#"{{"file_path": "images/f{i}.png", {mask} "transform_matrix": [[1,0,0,{i}],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}}"#
        ));
    }
    let body = format!(
        r#"{{"fl_x": 20.0, "fl_y": 20.0, "cx": 20, "cy": 15, "w": 40, "h": 30, "camera_model": "PINHOLE", "frames": [{}]}}"#,
        frames.join(",")
    );
    write_transforms(&dir, "transforms.json", &body);
    let view = |scene: &Scene, name: &str| scene.views.iter().find(|v| v.name == name).unwrap().clone();
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    let mask = view(&scene, "images/f0.png").load_mask().unwrap().unwrap();
    assert_eq!((mask.width(), mask.height()), (40, 30));
    assert_eq!(mask.count(), 40 * 30 - 10 * 30 - 16);
    assert!(mask.counts(29, 0) && !mask.counts(30, 0) && !mask.counts(9, 9) && mask.counts(12, 12));
    assert_eq!(view(&scene, "images/f3.png").load_mask().unwrap(), None);
    // Halved: the 2×2 blocks, averaged, count when at least half of them does.
    let half = LoadOptions {
        downscale: Some(2),
        ..LoadOptions::default()
    };
    let scene = Scene::load(&dir, &half).unwrap();
    let mask = view(&scene, "images/f0.png").load_mask().unwrap().unwrap();
    assert_eq!((mask.width(), mask.height()), (20, 15));
    assert_eq!(mask.count(), 20 * 15 - 5 * 15 - 4);
    // A mask of another shape, and one that is not there.
    image::GrayImage::new(30, 30)
        .save(dir.join("masks/f1.png"))
        .unwrap();
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    let err = format!("{:#}", view(&scene, "images/f1.png").load_mask().unwrap_err());
    assert!(
        err.contains("masks/f1.png is 30x30") && err.contains("images/f1.png"),
        "{err}"
    );
    std::fs::remove_file(dir.join("masks/f2.png")).unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("mask file") && err.contains("masks/f2.png does not exist"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every perspective camera model of COLMAP 4.2.1, through a binary and a text model: the rays of
/// `tests/fixtures/cameras/colmap_models.json` land on the pixels pycolmap's `img_from_cam` gave them,
/// those pixels undistort back to the rays, and each model's distortion survives poses.json.
#[test]
fn every_colmap_model_projects_as_colmap_does() {
    let cases = colmap_fixture_cases();
    let mut model = ColmapModel::default();
    for (i, case) in cases.iter().enumerate() {
        let id = i as u32 + 1;
        model.cameras.insert(
            id,
            ColmapCamera {
                id,
                model: case["model"].as_str().unwrap().to_string(),
                width: case["width"].as_u64().unwrap(),
                height: case["height"].as_u64().unwrap(),
                params: numbers(&case["params"]),
            },
        );
    }
    let dir = scratch("colmap-models");
    for format in ["bin", "txt"] {
        let sub = dir.join(format);
        std::fs::create_dir_all(&sub).unwrap();
        let read = if format == "bin" {
            model.write_binary(&sub).unwrap();
            ColmapModel::read_binary(&sub).unwrap()
        } else {
            model.write_text(&sub).unwrap();
            ColmapModel::read_text(&sub).unwrap()
        };
        assert_eq!(read.cameras, model.cameras, "{format}");
    }
    std::fs::remove_dir_all(&dir).unwrap();

    let mut distorted_models = 0;
    for (case, camera) in cases.iter().zip(model.cameras.values()) {
        let name = &camera.model;
        let (k, distortion) = nvs::scene::colmap_intrinsics(camera).unwrap();
        let [fx, fy, cx, cy] = k.map(f64::from);
        let rays = case["rays"].as_array().unwrap();
        let pixels = case["pixels"].as_array().unwrap();
        assert_eq!(rays.len(), 49, "{name}");
        for (ray, pixel) in rays.iter().zip(pixels) {
            let (ray, pixel) = (numbers(ray), numbers(pixel));
            let [xd, yd] = distortion.map_or([ray[0], ray[1]], |d| d.distort([ray[0], ray[1]]));
            let (u, v) = (fx * xd + cx, fy * yd + cy);
            let err = (u - pixel[0]).hypot(v - pixel[1]);
            assert!(
                err < 1e-9,
                "{name} {ray:?}: ({u}, {v}) against COLMAP's {pixel:?} ({err:e} px)"
            );
            if let Some(d) = distortion {
                let back = d
                    .undistort([(pixel[0] - cx) / fx, (pixel[1] - cy) / fy])
                    .unwrap_or_else(|| panic!("{name}: {pixel:?} does not undistort"));
                let err = (back[0] - ray[0]).hypot(back[1] - ray[1]);
                assert!(err < 1e-9, "{name} {ray:?}: undistorted to {back:?} ({err:e})");
            }
        }
        if let Some(d) = distortion {
            distorted_models += 1;
            let entry = serde_json::to_string(&d).unwrap();
            let back: Distortion = serde_json::from_str(&entry).unwrap();
            assert_eq!(back, d, "{entry}");
            assert!(
                entry.contains(&format!(r#""model":"{}""#, poses_json_model(name))),
                "{entry}"
            );
        }
    }
    // All but SIMPLE_PINHOLE and PINHOLE have a distortion.
    assert_eq!(distorted_models, cases.len() - 2);
}

/// The cases of `tests/fixtures/cameras/colmap_models.json` (its README says what they hold).
fn colmap_fixture_cases() -> Vec<serde_json::Value> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/cameras/colmap_models.json");
    let fixture: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    fixture["cases"].as_array().unwrap().clone()
}

/// A JSON array of numbers.
fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The PINHOLE camera each model of the fixture undistorts to is COLMAP's (`undistort_camera` at the
/// image undistorter's defaults): the same size to the pixel, the principal point within 1e-3 px; and
/// the photo holds every pixel of it.
#[test]
fn every_colmap_model_undistorts_to_colmaps_pinhole() {
    let mut shrunk = 0;
    for case in &colmap_fixture_cases() {
        let colmap = ColmapCamera {
            id: 1,
            model: case["model"].as_str().unwrap().to_string(),
            width: case["width"].as_u64().unwrap(),
            height: case["height"].as_u64().unwrap(),
            params: numbers(&case["params"]),
        };
        let name = &colmap.model;
        let ([fx, fy, cx, cy], distortion) = nvs::scene::colmap_intrinsics(&colmap).unwrap();
        let camera = nvs::camera::Camera {
            width: colmap.width as u32,
            height: colmap.height as u32,
            fx,
            fy,
            cx,
            cy,
            rotation: glam::Mat3::IDENTITY,
            translation: Vec3::ZERO,
        };
        let want = numbers(&case["undistorted"]);
        let got = match &distortion {
            Some(d) => nvs::scene::undistorted_camera(&camera, d),
            None => camera,
        };
        assert_eq!(
            (f64::from(got.width), f64::from(got.height)),
            (want[0], want[1]),
            "{name}"
        );
        assert_eq!((got.fx, got.fy), (fx, fy), "{name}");
        let off = (f64::from(got.cx) - want[4]).hypot(f64::from(got.cy) - want[5]);
        assert!(
            off < 1e-3,
            "{name}: principal point ({}, {}) against {want:?}",
            got.cx,
            got.cy
        );
        let Some(d) = distortion else { continue };
        shrunk += usize::from(got.width < camera.width);
        // Every pixel centre of the pinhole, distorted into the photo, lands within it (to half a pixel:
        // COLMAP fits the pixel centres of the photo's border).
        for j in 0..got.height {
            for i in 0..got.width {
                let x = (f64::from(i) + 0.5 - f64::from(got.cx)) / f64::from(fx);
                let y = (f64::from(j) + 0.5 - f64::from(got.cy)) / f64::from(fy);
                let [xd, yd] = d.distort([x, y]);
                let (u, v) = (
                    f64::from(fx) * xd + f64::from(cx),
                    f64::from(fy) * yd + f64::from(cy),
                );
                assert!(
                    (-0.5..=f64::from(camera.width) + 0.5).contains(&u)
                        && (-0.5..=f64::from(camera.height) + 0.5).contains(&v),
                    "{name}: pixel ({i}, {j}) comes from ({u}, {v})"
                );
            }
        }
    }
    assert_eq!(
        shrunk, 1,
        "the pincushion lens shrinks the image, the barrel lenses grow it"
    );
}

/// The poses.json model name a COLMAP model is read as.
fn poses_json_model(colmap: &str) -> &str {
    match colmap {
        "SIMPLE_RADIAL_FISHEYE" | "RADIAL_FISHEYE" | "SIMPLE_FISHEYE" | "FISHEYE" => "OPENCV_FISHEYE",
        "SIMPLE_DIVISION" => "DIVISION",
        other => other,
    }
}

/// A COLMAP model of the first `n` lego training views (PINHOLE), with a few points.
fn lego_colmap(n: usize) -> (ColmapModel, Vec<nvs::scene::View>) {
    let lego = Scene::load(&scenes().join("lego"), &LoadOptions::default()).unwrap();
    let views: Vec<_> = lego.train_views().take(n).cloned().collect();
    let mut model = ColmapModel::default();
    let c = views[0].camera;
    model.cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: "PINHOLE".into(),
            width: 200,
            height: 200,
            params: vec![c.fx as f64, c.fy as f64, c.cx as f64, c.cy as f64],
        },
    );
    for (i, v) in views.iter().enumerate() {
        let q = Quat::from_mat3(&v.camera.rotation);
        model.images.insert(
            i as u32 + 1,
            ColmapImage {
                id: i as u32 + 1,
                qvec: [q.w, q.x, q.y, q.z].map(|x| x as f64),
                tvec: v.camera.translation.to_array().map(|x| x as f64),
                camera_id: 1,
                name: Path::new(&v.name)
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .into_owned(),
                points2d: vec![([10.5, 20.25], 7), ([30.0, 40.0], -1)],
            },
        );
    }
    model.points = (0..5)
        .map(|i| ColmapPoint {
            id: 7 + i,
            xyz: [0.1 * i as f64, -0.2, 0.3],
            rgb: [i as u8 * 40, 100, 200],
            error: 0.5,
            track: vec![(1, 0), (2, 0)],
        })
        .collect();
    (model, views)
}

#[test]
fn colmap_text_and_binary_round_trip() {
    let dir = scratch("colmap");
    let (model, views) = lego_colmap(9);
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for v in &views {
        std::fs::copy(
            &v.image_path,
            dir.join("images").join(Path::new(&v.name).file_name().unwrap()),
        )
        .unwrap();
    }
    let sparse = dir.join("sparse/0");
    model.write_text(&sparse).unwrap();
    assert_eq!(ColmapModel::read_text(&sparse).unwrap(), model);
    let text_scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(text_scene.source, SceneSource::Colmap);
    assert_eq!(text_scene.points.as_ref().unwrap().len(), 5);
    assert_eq!(text_scene.points.as_ref().unwrap().colors[2], [80, 100, 200]);
    // Sorted by name: r_0, r_1, r_10, ...; i % 8 == 0 held out.
    assert_eq!(
        text_scene.views.iter().filter(|v| v.split == Split::Test).count(),
        2
    );
    for v in &text_scene.views {
        let original = views
            .iter()
            .find(|o| o.image_path.file_name() == v.image_path.file_name())
            .unwrap();
        assert!(
            v.camera
                .camera_to_world()
                .abs_diff_eq(original.camera.camera_to_world(), 1e-5),
            "{}",
            v.name
        );
        assert_eq!(v.camera.fx, original.camera.fx);
        assert!(v.distortion.is_none());
    }

    let bin = dir.join("bin");
    model.write_binary(&bin).unwrap();
    assert_eq!(ColmapModel::read_binary(&bin).unwrap(), model);
    std::fs::remove_dir_all(&sparse).unwrap();
    model.write_binary(&sparse).unwrap();
    let bin_scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(bin_scene.views, text_scene.views);
    assert!(bin_scene.views.iter().all(|v| v.mask_path.is_none()));

    // Masks beside images/: COLMAP's NAME.png, or NAME with another image extension.
    std::fs::create_dir_all(dir.join("masks")).unwrap();
    let mask = image::GrayImage::from_fn(200, 200, |x, _| image::Luma([if x < 50 { 0 } else { 255 }]));
    for file in ["r_1.png.png", "r_2.png", "r_3.jpg"] {
        mask.save(dir.join("masks").join(file)).unwrap();
    }
    let masked = Scene::load(&dir, &LoadOptions::default()).unwrap();
    for v in &masked.views {
        let expected = match v.name.as_str() {
            "images/r_1.png" => Some("r_1.png.png"),
            "images/r_2.png" => Some("r_2.png"),
            "images/r_3.png" => Some("r_3.jpg"),
            _ => None,
        };
        assert_eq!(
            v.mask_path,
            expected.map(|f| dir.join("masks").join(f)),
            "{}",
            v.name
        );
        if expected.is_some() {
            assert_eq!(v.load_mask().unwrap().unwrap().count(), 150 * 200, "{}", v.name);
        }
    }
    std::fs::remove_dir_all(dir.join("masks")).unwrap();

    // Truncated binary file.
    let bytes = std::fs::read(bin.join("images.bin")).unwrap();
    std::fs::write(bin.join("images.bin"), &bytes[..bytes.len() - 5]).unwrap();
    let err = format!("{:#}", ColmapModel::read_binary(&bin).unwrap_err());
    assert!(
        err.contains("images.bin") && err.contains("does not fit"),
        "{err}"
    );
    let cameras = std::fs::read(bin.join("cameras.bin")).unwrap();
    std::fs::write(bin.join("cameras.bin"), &cameras[..38]).unwrap();
    let err = format!("{:#}", ColmapModel::read_binary(&bin).unwrap_err());
    assert!(err.contains("cameras.bin") && err.contains("ends early"), "{err}");
    std::fs::write(bin.join("cameras.bin"), &cameras).unwrap();
    std::fs::write(bin.join("images.bin"), [&bytes[..], &[0u8; 3]].concat()).unwrap();
    let err = format!("{:#}", ColmapModel::read_binary(&bin).unwrap_err());
    assert!(err.contains("3 bytes left over"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn colmap_intrinsics_and_bad_models() {
    let dir = scratch("colmap-bad");
    let sparse = dir.join("sparse");
    std::fs::create_dir_all(&sparse).unwrap();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    image::RgbImage::new(64, 48)
        .save(dir.join("images/a.png"))
        .unwrap();
    let images = "# comment\n1 1 0 0 0 0 0 2 1 a.png\n\n";
    std::fs::write(sparse.join("images.txt"), images).unwrap();

    std::fs::write(sparse.join("cameras.txt"), "# c\n1 FANCY_LENS 64 48 1 2 3\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("cameras.txt line 2") && err.contains("unknown camera model `FANCY_LENS`"),
        "{err}"
    );

    std::fs::write(sparse.join("cameras.txt"), "1 EQUIRECTANGULAR 64 48 64 48\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("EQUIRECTANGULAR is not supported"), "{err}");
    // OPENCV_FISHEYE is read, with its four coefficients.
    std::fs::write(
        sparse.join("cameras.txt"),
        "1 OPENCV_FISHEYE 64 48 50 50 32 24 0.1 0.01 0.001 0.0001\n",
    )
    .unwrap();
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(
        scene.views[0].distortion,
        Some(Distortion::OpencvFisheye {
            k1: 0.1,
            k2: 0.01,
            k3: 0.001,
            k4: 0.0001
        })
    );

    std::fs::write(sparse.join("cameras.txt"), "1 PINHOLE 64 48 50 50 32\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("takes 4 parameters, the line has 3"), "{err}");

    std::fs::write(sparse.join("cameras.txt"), "1 PINHOLE 64 48 50 five 32 24\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("cameras.txt line 1") && err.contains("`five`"),
        "{err}"
    );

    std::fs::write(sparse.join("cameras.txt"), "2 PINHOLE 64 48 50 50 32 24\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(
        err.contains("uses camera 1, which is not in the cameras file"),
        "{err}"
    );

    // The models' intrinsics and distortion; a 2x model on a half-size image is rescaled.
    for (line, fx, fy, cx, dist) in [
        ("1 SIMPLE_PINHOLE 64 48 50 32 24", 50.0, 50.0, 32.0, None),
        ("1 PINHOLE 64 48 50 51 31 23", 50.0, 51.0, 31.0, None),
        (
            "1 SIMPLE_RADIAL 64 48 50 32 24 0.1",
            50.0,
            50.0,
            32.0,
            Some(Distortion::SimpleRadial { k1: 0.1 }),
        ),
        (
            "1 OPENCV 64 48 50 51 32 24 0.1 -0.2 0.001 0.002",
            50.0,
            51.0,
            32.0,
            Some(Distortion::Opencv {
                k1: 0.1,
                k2: -0.2,
                p1: 0.001,
                p2: 0.002,
            }),
        ),
        ("1 PINHOLE 128 96 100 102 64 48", 50.0, 51.0, 32.0, None),
    ] {
        std::fs::write(sparse.join("cameras.txt"), format!("{line}\n")).unwrap();
        let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
        let v = &scene.views[0];
        assert_eq!((v.camera.width, v.camera.height), (64, 48), "{line}");
        assert_eq!((v.camera.fx, v.camera.fy, v.camera.cx), (fx, fy, cx), "{line}");
        assert_eq!(v.distortion, dist, "{line}");
        assert!(v.camera.centre().abs_diff_eq(Vec3::new(0.0, 0.0, -2.0), 1e-6));
    }
    // A different aspect ratio is an error.
    std::fs::write(sparse.join("cameras.txt"), "1 PINHOLE 64 64 50 50 32 32\n").unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("a.png is 64x48 but its camera is 64x64"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_poses_json_files() {
    let dir = scratch("bad-poses");
    image::RgbImage::new(20, 10).save(dir.join("a.png")).unwrap();
    let entry = |matrix: &str, w: u32| {
        format!(
            r#"[{{"file": "a.png", "width": {w}, "height": 10, "fx": 20, "fy": 20, "cx": 10, "cy": 5, "camera_to_world": {matrix}}}]"#
        )
    };
    let eye = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]";
    std::fs::write(dir.join("poses.json"), entry("[[1,0,0],[0,1,0],[0,0,1]]", 20)).unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("poses.json") && err.contains("line 1"), "{err}");
    std::fs::write(
        dir.join("poses.json"),
        entry("[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", 20),
    )
    .unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("not orthonormal") && err.contains("a.png"), "{err}");
    std::fs::write(dir.join("poses.json"), entry(eye, 30)).unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("a.png is 20x10 but its camera is 30x10"), "{err}");
    std::fs::write(dir.join("poses.json"), entry(eye, 20).replace("a.png", "b.png")).unwrap();
    let err = err_text(Scene::load(&dir, &LoadOptions::default()));
    assert!(err.contains("b.png") && err.contains("does not exist"), "{err}");
    std::fs::write(dir.join("poses.json"), entry(eye, 20)).unwrap();
    let scene = Scene::load(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(scene.views[0].split, Split::Test);
    let cam = scene.views[0].camera;
    let e = PoseEntry::from_camera("a.png", &cam);
    assert_eq!(e.camera(), cam);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A poses.json scene (as a COLMAP-free run keeps its cameras) finds each photo's mask in `masks/`
/// beside the photo's `images/` folder, or in the photo's own folder; a photo without one has none.
#[test]
fn masks_beside_the_photos_are_found() {
    let dir = scratch("photo-masks");
    let camera =
        nvs::camera::Camera::from_camera_to_world(20, 10, [20.0, 20.0, 10.0, 5.0], glam::Mat4::IDENTITY);
    let mask = image::GrayImage::from_fn(20, 10, |x, _| image::Luma([if x < 5 { 0 } else { 200 }]));
    for (photos, masks) in [("images", "masks"), ("", "masks")] {
        let root = dir.join(if photos.is_empty() { "flat" } else { "nested" });
        std::fs::create_dir_all(root.join(photos)).unwrap();
        std::fs::create_dir_all(root.join(masks)).unwrap();
        let mut entries = Vec::new();
        for name in ["a.jpg", "b.jpg", "c.jpg"] {
            image::RgbImage::new(20, 10)
                .save(root.join(photos).join(name))
                .unwrap();
            entries.push(PoseEntry::from_camera(
                Path::new(photos).join(name).to_string_lossy().into_owned(),
                &camera,
            ));
        }
        mask.save(root.join(masks).join("a.jpg.png")).unwrap();
        mask.save(root.join(masks).join("b.png")).unwrap();
        write_poses_json(&root.join("poses.json"), &entries).unwrap();
        let scene = Scene::load(&root, &LoadOptions::default()).unwrap();
        let found: Vec<Option<PathBuf>> = scene.views.iter().map(|v| v.mask_path.clone()).collect();
        assert_eq!(
            found,
            [
                Some(root.join(masks).join("a.jpg.png")),
                Some(root.join(masks).join("b.png")),
                None
            ],
            "{}",
            root.display()
        );
        assert_eq!(scene.views[0].load_mask().unwrap().unwrap().count(), 15 * 10);
        assert_eq!(nvs::scene::photo_mask(&root.join(photos).join("a.jpg")), found[0]);
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A smooth pattern, in pixel coordinates of the ideal pinhole image.
fn pattern(u: f64, v: f64) -> [f32; 3] {
    [
        (0.5 + 0.4 * (u / 9.0).sin() * (v / 13.0).cos()) as f32,
        (0.5 + 0.4 * ((u + v) / 11.0).cos()) as f32,
        (u / 96.0) as f32,
    ]
}

/// The 96×64 camera of the lens tests: fx 80, fy 82, principal point (47, 33).
fn lens_test_camera() -> nvs::camera::Camera {
    nvs::camera::Camera {
        width: 96,
        height: 64,
        fx: 80.0,
        fy: 82.0,
        cx: 47.0,
        cy: 33.0,
        rotation: glam::Mat3::IDENTITY,
        translation: Vec3::ZERO,
    }
}

/// A pincushion lens images the corners of its pinhole outside the photo, and a strong barrel lens
/// folds them over: those pixels are left out of training, the rest kept, and a view's own mask is
/// intersected with them.
#[test]
fn undistorted_pixels_the_photo_does_not_hold_do_not_train() {
    let camera = lens_test_camera();
    let normalised = |i: u32, j: u32| {
        [
            (f64::from(i) + 0.5 - 47.0) / 80.0,
            (f64::from(j) + 0.5 - 33.0) / 82.0,
        ]
    };
    // Pincushion: held exactly where the pixel centre's source lies in the 96×64 photo.
    let pincushion = Distortion::SimpleRadial { k1: 0.4 };
    let coverage = nvs::scene::undistorted_coverage(&camera, &pincushion).expect("corners outside");
    let mut left_out = 0;
    for j in 0..64 {
        for i in 0..96 {
            let [xd, yd] = pincushion.distort(normalised(i, j));
            let (u, v) = (80.0 * xd + 47.0, 82.0 * yd + 33.0);
            let inside = (0.0..=96.0).contains(&u) && (0.0..=64.0).contains(&v);
            assert_eq!(coverage.counts(i, j), inside, "pixel ({i}, {j})");
            left_out += usize::from(!inside);
        }
    }
    assert!(
        left_out > 100 && !coverage.counts(0, 0) && coverage.counts(47, 33),
        "{left_out}"
    );
    // A barrel lens at its focal length holds every pixel.
    assert_eq!(
        nvs::scene::undistorted_coverage(&camera, &Distortion::SimpleRadial { k1: -0.2 }),
        None
    );
    // A strong barrel lens folds past the radius where r·(1 + k1·r²) stops growing (r² = 1/(3·|k1|)):
    // its corners fall inside the photo, mirrored, and are left out.
    let fold = Distortion::SimpleRadial { k1: -1.2 };
    let coverage = nvs::scene::undistorted_coverage(&camera, &fold).expect("corners folded");
    for (i, j) in [(0, 0), (95, 63), (47, 33), (70, 33)] {
        let [x, y] = normalised(i, j);
        assert_eq!(
            coverage.counts(i, j),
            x * x + y * y < 1.0 / 3.6,
            "pixel ({i}, {j})"
        );
    }
    // Through a view: its mask (the left half) and the lens's coverage together.
    let dir = scratch("coverage");
    image::RgbImage::new(96, 64).save(dir.join("photo.png")).unwrap();
    image::GrayImage::from_fn(96, 64, |x, _| image::Luma([if x < 48 { 255 } else { 0 }]))
        .save(dir.join("mask.png"))
        .unwrap();
    let mut view = nvs::scene::View {
        name: "photo.png".into(),
        image_path: dir.join("photo.png"),
        camera,
        split: Split::Train,
        distortion: Some(pincushion),
        orientation: image::metadata::Orientation::NoTransforms,
        mask_path: None,
    };
    let lens = view.load_mask().unwrap().expect("the lens's coverage");
    view.mask_path = Some(dir.join("mask.png"));
    let both = view.load_mask().unwrap().unwrap();
    for j in 0..64 {
        for i in 0..96 {
            // The mask is undistorted too; away from its edge it is the left half.
            if !(40..56).contains(&i) {
                assert_eq!(both.counts(i, j), lens.counts(i, j) && i < 48, "pixel ({i}, {j})");
            }
        }
    }
    view.distortion = None;
    assert_eq!(view.load_mask().unwrap().unwrap().count(), 48 * 64);
    view.mask_path = None;
    assert_eq!(view.load_mask().unwrap(), None);
}

#[test]
fn distorted_images_are_undistorted_to_the_pinhole_camera() {
    let camera = lens_test_camera();
    let (fx, fy, cx, cy) = (80.0, 82.0, 47.0, 33.0);
    let pinhole_pixel = |x: f64, y: f64| (fx * x + cx, fy * y + cy);
    for k1 in [-0.2, 0.15] {
        let distortion = Distortion::SimpleRadial { k1 };
        // The photo through the lens: distorted pixel centre → ideal normalised point → the pattern.
        let photo = image::Rgb32FImage::from_fn(96, 64, |i, j| {
            let xd = (f64::from(i) + 0.5 - cx) / fx;
            let yd = (f64::from(j) + 0.5 - cy) / fy;
            let [x, y] = nvs::geometry::distortion::undistort(k1, [xd, yd]);
            let (u, v) = pinhole_pixel(x, y);
            image::Rgb(pattern(u, v))
        });
        let undistorted = nvs::scene::undistort_image(&photo, &camera, &distortion);
        // Away from the borders (where the source is clamped) it is the pattern at the pixel centres,
        // up to bilinear interpolation; the distorted photo itself is far from it.
        let (mut worst, mut photo_worst) = (0f32, 0f32);
        for j in 8..56 {
            for i in 8..88 {
                let want = pattern(f64::from(i) + 0.5, f64::from(j) + 0.5);
                let got = undistorted.get_pixel(i, j).0;
                let raw = photo.get_pixel(i, j).0;
                for c in 0..3 {
                    worst = worst.max((got[c] - want[c]).abs());
                    photo_worst = photo_worst.max((raw[c] - want[c]).abs());
                }
            }
        }
        assert!(worst < 0.01, "k1 {k1}: undistorted image off by {worst}");
        assert!(
            photo_worst > 0.05,
            "k1 {k1}: the test distortion is too weak ({photo_worst})"
        );
        // Into COLMAP's pinhole, which the photo fills: the pattern shifted by the principal point's
        // change, everywhere but the outermost pixel.
        let pinhole = nvs::scene::undistorted_camera(&camera, &distortion);
        let resampled = nvs::scene::undistort_image_to(&photo, &camera, &distortion, &pinhole);
        assert_eq!(resampled.dimensions(), (pinhole.width, pinhole.height));
        let (dx, dy) = (cx - f64::from(pinhole.cx), cy - f64::from(pinhole.cy));
        let mut worst = 0f32;
        for j in 1..pinhole.height - 1 {
            for i in 1..pinhole.width - 1 {
                let want = pattern(f64::from(i) + 0.5 + dx, f64::from(j) + 0.5 + dy);
                let got = resampled.get_pixel(i, j).0;
                for c in 0..3 {
                    worst = worst.max((got[c] - want[c]).abs());
                }
            }
        }
        assert!(
            worst < 0.01,
            "k1 {k1}: resampled into {pinhole:?}, off by {worst}"
        );
    }
    // Radial with k2 = 0 and OpenCV without tangential terms are SIMPLE_RADIAL.
    let p = [0.3, -0.2];
    let simple = Distortion::SimpleRadial { k1: 0.1 }.distort(p);
    assert_eq!(Distortion::Radial { k1: 0.1, k2: 0.0 }.distort(p), simple);
    assert_eq!(
        Distortion::Opencv {
            k1: 0.1,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0
        }
        .distort(p),
        simple
    );
    // COLMAP's OPENCV tangential terms.
    let [x, y] = p;
    let r2 = x * x + y * y;
    let got = Distortion::Opencv {
        k1: 0.0,
        k2: 0.0,
        p1: 0.01,
        p2: 0.02,
    }
    .distort(p);
    let want = [
        x + 2.0 * 0.01 * x * y + 0.02 * (r2 + 2.0 * x * x),
        y + 0.01 * (r2 + 2.0 * y * y) + 2.0 * 0.02 * x * y,
    ];
    assert!((got[0] - want[0]).abs() < 1e-15 && (got[1] - want[1]).abs() < 1e-15);
}
