//! VGGT port against the PyTorch reference: the tiny random-weight fixture model
//! (tests/fixtures/vggt, made with facebookresearch/vggt @ 44b3afb), both fixture cases, f32 and bf16;
//! the full VGGT-1B key list; loading errors; the `predict` API.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use nvs::vggt::{Vggt, VggtConfig, VggtDtype, VggtOptions, pose};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vggt")
}

fn tiny_config() -> VggtConfig {
    VggtConfig::from_reference_json(&std::fs::read_to_string(dir().join("vggt_tiny_config.json")).unwrap())
        .unwrap()
}

fn tiny(dtype: VggtDtype) -> Vggt {
    Vggt::load(&dir().join("vggt_tiny.safetensors"), tiny_config(), dtype).unwrap()
}

fn io() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir().join("vggt_tiny_io.safetensors"), &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// Asserts `|got − want| ≤ atol + rtol·|want|` everywhere; returns the largest absolute and relative error.
fn check(name: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) -> (f32, f32) {
    assert_eq!(
        got.len(),
        want.len(),
        "{name}: {} values, expected {}",
        got.len(),
        want.len()
    );
    let (mut abs, mut rel) = (0f32, 0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let d = (g - w).abs();
        assert!(
            d <= atol + rtol * w.abs(),
            "{name}[{i}]: got {g}, expected {w} (diff {d})"
        );
        abs = abs.max(d);
        rel = rel.max(d / w.abs().max(1e-3));
    }
    eprintln!("{name}: max abs err {abs:.2e}, max rel err {rel:.2e}");
    (abs, rel)
}

/// Compares every output of one fixture case; `(atol, rtol)` for values, looser for exp-activated ones.
fn compare_case(model: &Vggt, io: &HashMap<String, Tensor>, prefix: &str, atol: f32, rtol: f32) {
    let t = |n: &str| {
        io.get(&format!("{prefix}{n}"))
            .unwrap_or_else(|| panic!("no {prefix}{n}"))
            .clone()
    };
    let images = t("images");
    let (s, _, h, w) = images.dims4().unwrap();
    let out = model.forward(&images).unwrap();
    check(
        &format!("{prefix}pose_enc"),
        &values(&out.pose_enc),
        &values(&t("pose_enc")),
        atol,
        rtol,
    );
    let list = Tensor::stack(&out.pose_enc_list, 0).unwrap();
    check(
        &format!("{prefix}pose_enc_list"),
        &values(&list),
        &values(&t("pose_enc_list")),
        atol,
        rtol,
    );
    check(
        &format!("{prefix}depth"),
        &values(&out.depth),
        &values(&t("depth")),
        atol,
        rtol,
    );
    check(
        &format!("{prefix}depth_conf"),
        &values(&out.depth_conf),
        &values(&t("depth_conf")),
        atol,
        rtol,
    );
    check(
        &format!("{prefix}world_points"),
        &values(out.world_points.as_ref().unwrap()),
        &values(&t("world_points")),
        atol,
        rtol,
    );
    check(
        &format!("{prefix}world_points_conf"),
        &values(out.world_points_conf.as_ref().unwrap()),
        &values(&t("world_points_conf")),
        atol,
        rtol,
    );
    // Cameras decoded from our pose encoding.
    let pose: Vec<Vec<f32>> = out.pose_enc.to_vec2().unwrap();
    let (mut ext, mut int) = (Vec::new(), Vec::new());
    for p in &pose {
        let (e, k) = pose::pose_encoding_to_extrinsic_intrinsic(&p.clone().try_into().unwrap(), h, w);
        ext.extend(e.iter().flatten().map(|&x| x as f32));
        int.extend(k.iter().flatten().map(|&x| x as f32));
    }
    check(
        &format!("{prefix}extrinsic"),
        &ext,
        &values(&t("extrinsic")),
        atol,
        rtol,
    );
    // Focal lengths go through 1/tan(fov/2): relative tolerance.
    check(
        &format!("{prefix}intrinsic"),
        &int,
        &values(&t("intrinsic")),
        atol,
        rtol.max(atol * 10.0),
    );
    assert_eq!(out.depth.dims(), &[s, h, w]);
}

#[test]
fn vggt_f32_outputs_match_reference_both_cases() {
    let (model, io) = (tiny(VggtDtype::F32), io());
    for prefix in ["", "b."] {
        compare_case(&model, &io, prefix, 1e-4, 1e-3);
    }
}

#[test]
fn vggt_bf16_outputs_match_reference_loosely() {
    // bf16 has an 8-bit mantissa (relative step 2^-8 ≈ 4e-3); errors compound through 6+2 blocks and
    // the exp activations, so the bound is atol 0.1 / rtol 0.1 on every output.
    let (model, io) = (tiny(VggtDtype::Bf16), io());
    for prefix in ["", "b."] {
        compare_case(&model, &io, prefix, 0.1, 0.1);
    }
}

#[test]
fn vggt_chunking_does_not_change_outputs() {
    let io = io();
    let images = &io["images"];
    let one = tiny(VggtDtype::F32)
        .with_options(VggtOptions {
            frame_chunk: 1,
            head_chunk: 1,
            long_side: 518,
            point_head: true,
        })
        .forward(images)
        .unwrap();
    let all = tiny(VggtDtype::F32)
        .with_options(VggtOptions {
            frame_chunk: 3,
            head_chunk: 3,
            long_side: 518,
            point_head: true,
        })
        .forward(images)
        .unwrap();
    for (a, b) in [
        (&one.pose_enc, &all.pose_enc),
        (&one.depth, &all.depth),
        (
            one.world_points.as_ref().unwrap(),
            all.world_points.as_ref().unwrap(),
        ),
    ] {
        check("chunked", &values(a), &values(b), 1e-5, 1e-5);
    }
}

#[test]
fn vggt_depth_unprojection_matches_reference() {
    // The reference unprojects at integer pixel coordinates with cx = W/2; our cameras sample pixel
    // centres (u + 0.5), so the same rays need the principal point shifted by half a pixel.
    let io = io();
    for prefix in ["", "b."] {
        let t = |n: &str| io[&format!("{prefix}{n}")].clone();
        let (_, s, h, w, _) = t("depth").dims5().unwrap();
        let depth = values(&t("depth"));
        let pose: Vec<Vec<f32>> = t("pose_enc").squeeze(0).unwrap().to_vec2().unwrap();
        let mut got = Vec::new();
        for (f, p) in pose.iter().enumerate() {
            let mut cam = pose::pose_encoding_to_camera(&p.clone().try_into().unwrap(), h, w);
            cam.cx += 0.5;
            cam.cy += 0.5;
            for v in 0..h {
                for u in 0..w {
                    got.extend(pose::unproject_pixel(&cam, u, v, depth[(f * h + v) * w + u]).to_array());
                }
            }
        }
        assert_eq!(got.len(), s * h * w * 3);
        check(
            &format!("{prefix}world_points_from_depth"),
            &got,
            &values(&t("world_points_from_depth")),
            1e-4,
            1e-3,
        );
    }
}

#[test]
fn vggt_1b_expected_keys_equal_reference_key_list() {
    let text = std::fs::read_to_string(dir().join("vggt_1b_keys.txt")).unwrap();
    let reference: Vec<(String, Vec<usize>)> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut cols = l.split('\t');
            let name = cols.next().unwrap().to_string();
            let shape: Vec<usize> = serde_json::from_str(cols.next().unwrap()).unwrap();
            (name, shape)
        })
        .filter(|(name, _)| !name.starts_with("track_head."))
        .collect();
    assert_eq!(reference.len(), 1403);
    let mut expected = VggtConfig::vggt_1b().expected_tensors();
    let mut reference_sorted = reference.clone();
    expected.sort();
    reference_sorted.sort();
    assert_eq!(expected, reference_sorted);
}

#[test]
fn vggt_tiny_expected_keys_equal_fixture_parameter_list() {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir().join("vggt_tiny_config.json")).unwrap()).unwrap();
    let listed: Vec<(String, Vec<usize>)> = json["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p[0].as_str().unwrap().to_string(),
                serde_json::from_value(p[1].clone()).unwrap(),
            )
        })
        .collect();
    let mut expected = tiny_config().expected_tensors();
    let mut listed_sorted = listed;
    expected.sort();
    listed_sorted.sort();
    assert_eq!(expected, listed_sorted);
}

#[test]
fn vggt_load_errors_name_the_file_and_tensor() {
    let missing = dir().join("no_such_model.safetensors");
    let err = format!(
        "{:#}",
        Vggt::load(&missing, tiny_config(), VggtDtype::F32).err().unwrap()
    );
    assert!(
        err.contains("not found") && err.contains("no_such_model.safetensors"),
        "{err}"
    );

    let not_safetensors = dir().join("vggt_1b_keys.txt");
    let err = format!(
        "{:#}",
        Vggt::load(&not_safetensors, tiny_config(), VggtDtype::F32)
            .err()
            .unwrap()
    );
    assert!(
        err.contains("vggt_1b_keys.txt") && err.contains("safetensors"),
        "{err}"
    );

    // A safetensors file without the model: the first expected tensor is reported missing.
    let io_file = dir().join("vggt_tiny_io.safetensors");
    let err = format!(
        "{:#}",
        Vggt::load(&io_file, tiny_config(), VggtDtype::F32).err().unwrap()
    );
    assert!(
        err.contains("missing tensor aggregator.camera_token") && err.contains("vggt_tiny_io.safetensors"),
        "{err}"
    );

    // The tiny weights read with the 1B config: the first mis-shaped tensor is named.
    let tiny_file = dir().join("vggt_tiny.safetensors");
    let err = format!(
        "{:#}",
        Vggt::load(&tiny_file, VggtConfig::vggt_1b(), VggtDtype::F32)
            .err()
            .unwrap()
    );
    assert!(
        err.contains("aggregator.camera_token has shape [1, 2, 1, 64], expected [1, 2, 1, 1024]")
            && err.contains("vggt_tiny.safetensors"),
        "{err}"
    );
}

fn test_image(width: u32, height: u32, phase: f32) -> image::DynamicImage {
    image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(width, height, |x, y| {
        let (fx, fy) = (x as f32 / width as f32, y as f32 / height as f32);
        let c = |k: f32| ((0.5 + 0.5 * (k * fx * 6.0 + phase).sin() * (k * fy * 4.0).cos()) * 255.0) as u8;
        image::Rgb([c(1.0), c(1.7), c(2.3)])
    }))
}

/// The tiny model at a small input size (long side 98) so the `predict` tests stay quick.
fn tiny_small() -> Vggt {
    tiny(VggtDtype::F32).with_options(VggtOptions {
        long_side: 98,
        ..VggtOptions::default()
    })
}

#[test]
fn vggt_predict_matches_forward_and_scales_cameras() {
    let model = tiny_small();
    assert_eq!(nvs::vggt::model_size(1036, 728, 518, 14), (518, 364));
    assert_eq!(nvs::vggt::model_size(300, 400, 518, 14), (392, 518));
    // Images already at the model size: predict's resize is the identity, so it equals forward.
    let images = vec![test_image(98, 70, 0.0), test_image(98, 70, 1.0)];
    let prediction = model.predict(&images).unwrap();
    assert_eq!((prediction.model_width, prediction.model_height), (98, 70));
    let tensor = model.preprocess(&images).unwrap().images;
    let out = model.forward(&tensor).unwrap();
    let depth = values(&out.depth);
    let pose: Vec<Vec<f32>> = out.pose_enc.to_vec2().unwrap();
    for (f, frame) in prediction.frames.iter().enumerate() {
        assert_eq!(frame.pose_encoding.to_vec(), pose[f]);
        assert_eq!(frame.depth, depth[f * 98 * 70..(f + 1) * 98 * 70].to_vec());
        assert_eq!(frame.camera, frame.model_camera);
        assert_eq!((frame.camera.cx, frame.camera.cy), (49.0, 35.0));
    }
    // Twice the size: same model input, intrinsics doubled, pose unchanged.
    let big = vec![test_image(196, 140, 0.0), test_image(196, 140, 1.0)];
    let big_prediction = model.predict(&big).unwrap();
    for frame in &big_prediction.frames {
        let (c, m) = (frame.camera, frame.model_camera);
        assert_eq!((c.width, c.height), (196, 140));
        assert!((c.fx - 2.0 * m.fx).abs() < 1e-3 * m.fx && (c.fy - 2.0 * m.fy).abs() < 1e-3 * m.fy);
        assert_eq!((c.cx, c.cy), (98.0, 70.0));
        assert_eq!((c.rotation, c.translation), (m.rotation, m.translation));
    }
    // The point cloud: confidence-filtered, each point projects back onto its pixel.
    let threshold = prediction.confidence_quantile(0.5);
    let cloud = prediction.point_cloud(threshold, None);
    let kept: usize = prediction
        .frames
        .iter()
        .map(|f| {
            f.depth_confidence
                .iter()
                .zip(&f.depth)
                .filter(|(c, d)| **c >= threshold && d.is_finite() && **d > 0.0)
                .count()
        })
        .sum();
    assert_eq!(cloud.positions.len(), kept);
    assert!(kept > 0 && kept < 2 * 98 * 70);
    assert_eq!(cloud.colors.len(), kept);
    let capped = prediction.point_cloud(threshold, Some(1000));
    assert_eq!(capped.positions.len(), 1000);
    let frame0 = &prediction.frames[0];
    let first = cloud.positions[0];
    let px = frame0.model_camera.project(first.into()).unwrap();
    let i = frame0
        .depth_confidence
        .iter()
        .zip(&frame0.depth)
        .position(|(c, d)| *c >= threshold && d.is_finite() && *d > 0.0)
        .unwrap();
    let (u, v) = ((i % 98) as f32 + 0.5, (i / 98) as f32 + 0.5);
    assert!(
        (px.x - u).abs() < 1e-2 && (px.y - v).abs() < 1e-2,
        "{px} vs ({u}, {v})"
    );
    assert_eq!(cloud.colors[0], frame0.colors[i]);
}

#[test]
fn vggt_predict_chunked_merges_overlapping_chunks() {
    let model = tiny_small();
    let images: Vec<_> = (0..4).map(|i| test_image(98, 70, i as f32)).collect();
    // A chunk as large as the set is one pass.
    let whole = model.predict(&images).unwrap();
    let one_pass = model.predict_chunked(&images, 4, 1).unwrap();
    assert_eq!(whole.frames[3].pose_encoding, one_pass.frames[3].pose_encoding);
    // Chunks [0,3) and [1,4): the first three frames come from the first pass unchanged; the fourth
    // is brought into the first pass's frame.
    let chunked = model.predict_chunked(&images, 3, 2).unwrap();
    let first = model.predict(&images[..3]).unwrap();
    assert_eq!(chunked.frames.len(), 4);
    for f in 0..3 {
        assert_eq!(chunked.frames[f].pose_encoding, first.frames[f].pose_encoding);
        assert_eq!(chunked.frames[f].depth, first.frames[f].depth);
    }
    let last = &chunked.frames[3];
    assert!(last.depth.iter().all(|d| d.is_finite()));
    assert!(model.predict_chunked(&images, 3, 3).is_err());
    assert!(model.predict_chunked(&images, 3, 0).is_err());
}

/// A fresh temporary folder for one test.
fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-vggt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_architecture_comes_from_a_config_beside_the_weights_or_the_flag_or_the_tensor_shapes() {
    let dir = temp_dir("config");
    let weights = dir.join("model.safetensors");
    std::fs::write(&weights, b"not a safetensors file").unwrap();
    // Nothing beside the weights: their tensor shapes, so a file that has none is named.
    let message = format!("{:#}", VggtConfig::for_weights(&weights, None).unwrap_err());
    assert!(
        message.contains("model.safetensors") && message.contains("not a readable safetensors file"),
        "{message}"
    );
    // Hugging Face's config.json: VGGT's constructor arguments over VGGT-1B.
    std::fs::write(
        dir.join("config.json"),
        r#"{"img_size": 518, "patch_size": 14, "embed_dim": 1024, "enable_camera": true,
            "enable_point": true, "enable_depth": true, "enable_track": true}"#,
    )
    .unwrap();
    assert_eq!(
        VggtConfig::for_weights(&weights, None).unwrap(),
        VggtConfig::vggt_1b()
    );
    // The flag wins over the file beside the weights; the reference's full JSON is read as such.
    let tiny = dir_config_path();
    assert_eq!(
        VggtConfig::for_weights(&weights, Some(&tiny)).unwrap(),
        tiny_config()
    );
    // Bad files are named with what is wrong.
    for (text, wanted) in [
        (r#"{"img_size": 518, "depth": 3}"#, "unknown field depth"),
        (r#"{"enable_depth": false}"#, "enable_depth"),
        ("{", "not valid JSON"),
    ] {
        std::fs::write(dir.join("config.json"), text).unwrap();
        let err = VggtConfig::for_weights(&weights, None).unwrap_err();
        let message = format!("{err:#}");
        assert!(
            message.contains("config.json") && message.contains(wanted),
            "{message}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The published VGGT-1B state dict's names and shapes (`vggt_1b_keys.txt`, track head included).
fn vggt_1b_shapes() -> HashMap<String, Vec<usize>> {
    std::fs::read_to_string(dir().join("vggt_1b_keys.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut cols = l.split('\t');
            let name = cols.next().unwrap().to_string();
            (name, serde_json::from_str(cols.next().unwrap()).unwrap())
        })
        .collect()
}

#[test]
fn the_architecture_is_read_from_the_tensor_shapes() {
    // The published file's shapes give VGGT-1B.
    assert_eq!(
        VggtConfig::from_tensor_shapes(&vggt_1b_shapes()).unwrap(),
        VggtConfig::vggt_1b()
    );
    // Another width, head count, MLP ratio, register count, patch and image size at VGGT's depth
    // comes back as it was made, the unstored sizes following VGGT's conventions.
    let other = VggtConfig {
        patch_size: 16,
        img_size: 512,
        dino_dim: 768,
        dino_heads: 12,
        dino_depth: 12,
        dino_registers: 0,
        embed_dim: 768,
        num_heads: 12,
        camera_heads: 12,
        aggregator_registers: 2,
        mlp_ratio: 3,
        camera_trunk_depth: 2,
        dpt_features: 128,
        dpt_out_channels: [96, 192, 384, 768],
        ..VggtConfig::vggt_1b()
    };
    let shapes: HashMap<String, Vec<usize>> = other.expected_tensors().into_iter().collect();
    assert_eq!(VggtConfig::from_tensor_shapes(&shapes).unwrap(), other);
    // The tiny fixture's depth of 6 leaves the DPT heads' layers unknown: the message says to give a
    // config, and names the file.
    let tiny_file = dir().join("vggt_tiny.safetensors");
    let message = format!("{:#}", VggtConfig::for_weights(&tiny_file, None).unwrap_err());
    assert!(
        message.contains("vggt_tiny.safetensors")
            && message.contains("6 alternating-attention layers")
            && message.contains("--vggt-config"),
        "{message}"
    );
    // A state dict of something else names the first tensor it lacks.
    let mut shapes = vggt_1b_shapes();
    shapes.remove("aggregator.camera_token");
    let message = format!("{:#}", VggtConfig::from_tensor_shapes(&shapes).unwrap_err());
    assert!(message.contains("no tensor aggregator.camera_token"), "{message}");
}

fn dir_config_path() -> PathBuf {
    dir().join("vggt_tiny_config.json")
}

/// The camera initializer run by `--init vggt` with the tiny model: its architecture from the
/// config.json beside the weights, VGGT over three photos of a bundled scene, then the alignment and
/// the depth points. Random weights give meaningless cameras; this checks the path, not the quality.
#[test]
fn the_vggt_initializer_runs_the_tiny_model_from_a_config_beside_its_weights() {
    let folder = temp_dir("initializer");
    let weights = folder.join("model.safetensors");
    std::fs::copy(dir().join("vggt_tiny.safetensors"), &weights).unwrap();
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/fern/images_8");
    let images: Vec<PathBuf> = ["image000.png", "image001.png", "image002.png"]
        .iter()
        .map(|name| scene.join(name))
        .collect();
    // Without its architecture the tiny model's shapes leave its DPT layers unknown, and the error says
    // how to name them.
    let err =
        nvs::sfm::estimate_cameras_vggt(&images, &weights, &Default::default(), Default::default(), false)
            .unwrap_err();
    let message = format!("{err:#}");
    assert!(
        message.contains("6 alternating-attention layers")
            && message.contains("--vggt-config")
            && message.contains("model.safetensors"),
        "{message}"
    );
    std::fs::copy(dir_config_path(), folder.join("config.json")).unwrap();
    let reconstruction =
        nvs::sfm::estimate_cameras_vggt(&images, &weights, &Default::default(), Default::default(), false)
            .unwrap();
    assert_eq!(
        reconstruction.names,
        ["image000.png", "image001.png", "image002.png"]
    );
    assert_eq!(reconstruction.registered(), 3);
    assert_eq!((reconstruction.width, reconstruction.height), (504, 378));
    assert!(reconstruction.intrinsics.iter().all(|v| v.is_finite()));
    assert!(!reconstruction.points.is_empty());
    assert!(
        reconstruction
            .points
            .iter()
            .all(|p| p.position.iter().all(|v| v.is_finite()))
    );
    std::fs::remove_dir_all(&folder).unwrap();
}

/// `nvs poses --init vggt --align off` with the tiny model: VGGT in bf16 (the default) over every frame
/// in one pass, no alignment, and the cameras written as poses.json.
#[test]
fn nvs_poses_runs_vggt_in_bf16_in_one_pass() {
    let folder = temp_dir("poses-cli");
    let images = folder.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/fern/images_8");
    for name in ["image000.png", "image001.png", "image002.png"] {
        std::fs::copy(scene.join(name), images.join(name)).unwrap();
    }
    let weights = folder.join("tiny.safetensors");
    std::fs::copy(dir().join("vggt_tiny.safetensors"), &weights).unwrap();
    let out = folder.join("out");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_nvs"))
        .arg("poses")
        .arg(&images)
        .arg("--out")
        .arg(&out)
        .args(["--init", "vggt", "--weights"])
        .arg(&weights)
        .arg("--vggt-config")
        .arg(dir_config_path())
        .args(["--align", "off"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(
        stderr.contains("VGGT (bf16, one pass of 3 frames, 8 frames per frame-attention call)")
            && stderr.contains("global alignment off"),
        "{stderr}"
    );
    let entries = nvs::scene::poses_json::read_poses_json(&out.join("poses.json")).unwrap();
    assert_eq!(entries.len(), 3);
    std::fs::remove_dir_all(&folder).unwrap();
}

/// The number before `after` in `text`, e.g. `number_before(s, " points from")`.
fn number_before(text: &str, after: &str) -> Option<f64> {
    let head = &text[..text.find(after)?];
    head.rsplit(|c: char| !(c.is_ascii_digit() || c == '.'))
        .next()?
        .parse()
        .ok()
}

/// The VGGT-X pipeline end to end with the tiny model (random weights, so meaningless cameras: the
/// plumbing and the invariants are checked, not the quality): `nvs train DIR --init vggt` runs VGGT in
/// bf16 in one pass, the global alignment lowers its objective, the Gaussians start from the depth at
/// the matched pixels, training refines the poses and the evaluation optimises the test cameras under
/// VGGT-X's protocol and writes metrics.json.
#[test]
fn nvs_train_runs_the_vggt_x_pipeline_with_the_tiny_model() {
    let folder = temp_dir("train-cli");
    let images = folder.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/fern/images_8");
    // Nine photos: image000 and image008 are the test views (every 8th).
    for k in 0..9 {
        let name = format!("image{k:03}.png");
        std::fs::copy(scene.join(&name), images.join(&name)).unwrap();
    }
    let weights = folder.join("tiny.safetensors");
    std::fs::copy(dir().join("vggt_tiny.safetensors"), &weights).unwrap();
    std::fs::copy(dir_config_path(), folder.join("config.json")).unwrap();
    let run = folder.join("run");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_nvs"))
        .arg("train")
        .arg(&images)
        .arg("--out")
        .arg(&run)
        .args(["--init", "vggt", "--weights"])
        .arg(&weights)
        .args([
            "--steps",
            "20",
            "--max-size",
            "48",
            "--eval-every",
            "0",
            "--checkpoint-every",
            "0",
            "--protocol",
            "vggt-x",
            "--test-pose-steps",
            "5",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    // 1. VGGT in bf16, every frame in one pass.
    assert!(
        stderr.contains("VGGT (bf16, one pass of 9 frames, 8 frames per frame-attention call)"),
        "{stderr}"
    );
    // 2. The alignment lowered its objective, the weighted mean epipolar error.
    let line = stderr.lines().find(|l| l.starts_with("VGGT (")).unwrap();
    let errors = line
        .split("weighted mean epipolar error ")
        .nth(1)
        .and_then(|rest| rest.split(" px").next())
        .and_then(|pair| pair.split_once(" → "))
        .map(|(a, b)| (a.parse::<f64>().unwrap(), b.parse::<f64>().unwrap()))
        .unwrap_or_else(|| panic!("no alignment figures in {line}"));
    assert!(errors.1 < errors.0, "{line}");
    // 3. The initial Gaussians are the depth at the matched pixels.
    let matched = number_before(line, " points from the matched pixels").unwrap_or_else(|| panic!("{line}"));
    assert!(matched >= 1000.0, "{line}");
    assert!(
        stderr.contains(&format!("initialising from {matched} scene points")),
        "{stderr}"
    );
    // 4. Training refined the poses; the evaluation followed VGGT-X's protocol.
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["pose_opt"], true);
    assert_eq!(config["vggt"]["dtype"], "bf16");
    assert_eq!(config["align"], "on");
    assert_eq!(config["test_pose"]["protocol"], "vggt-x");
    assert_eq!(config["test_pose"]["lr_init"], 1e-4);
    assert!(stderr.contains("test poses: 2 views × 5 steps"), "{stderr}");
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["test_protocol"], "vggt-x");
    assert_eq!(metrics["test_pose_steps"], 5);
    assert_eq!(metrics["test_pose_lr"]["lr_final"], 1e-5);
    assert!(metrics["psnr"].as_f64().is_some_and(f64::is_finite), "{metrics}");
    let entries = nvs::scene::poses_json::read_poses_json(&run.join("sfm/poses.json")).unwrap();
    assert_eq!(entries.len(), 9);
    assert!(run.join("point_cloud.ply").is_file() && run.join("cameras.json").is_file());
    std::fs::remove_dir_all(&folder).unwrap();
}
