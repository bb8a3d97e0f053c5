//! PSNR/SSIM against the 3DGS-convention fixture, LPIPS-alex against the `lpips` package fixture (random
//! AlexNet trunk), LPIPS unavailability, evaluation reports, and the PLY round trips.
//!
//! Fixtures (tests/fixtures/metrics/, trimmed copies of the PyTorch-made files; README in the fixture
//! section of the project notes): ssim_psnr_io.safetensors, lpips_alex_io.safetensors,
//! lpips_alex_random.safetensors.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::Rgb32FImage;
use nvs::metrics::{Lpips, LpipsModels, LpipsNet, psnr, ssim};
use nvs::render::gaussians::Gaussians;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/metrics")
        .join(name)
}

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

fn scalar(t: &HashMap<String, Tensor>, key: &str) -> f64 {
    t[key]
        .to_dtype(candle_core::DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()[0]
}

/// `[3, H, W]` f32 → an RGB image.
fn chw_to_image(t: &Tensor) -> Rgb32FImage {
    let (c, h, w) = t.dims3().unwrap();
    assert_eq!(c, 3);
    let hwc = t
        .permute((1, 2, 0))
        .unwrap()
        .contiguous()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    Rgb32FImage::from_raw(w as u32, h as u32, hwc).unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nvs-metrics-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn ssim_and_psnr_reproduce_the_3dgs_fixture() {
    let t = load("ssim_psnr_io.safetensors");
    let window = t["gaussian_window_1d_f64"].to_vec1::<f64>().unwrap();
    for (ours, theirs) in nvs::metrics::image::ssim_window().iter().zip(&window) {
        assert!((ours - theirs).abs() < 1e-15, "window {ours} vs {theirs}");
    }
    for pair in 0..4 {
        let a = chw_to_image(&t[&format!("pair{pair}.img1")]);
        let b = chw_to_image(&t[&format!("pair{pair}.img2")]);
        let s = ssim(&a, &b);
        let s_ref = scalar(&t, &format!("pair{pair}.ssim_3dgs_f64"));
        let s_f32 = scalar(&t, &format!("pair{pair}.ssim_3dgs_f32"));
        assert!(
            (s - s_ref).abs() < 1e-6,
            "pair {pair}: SSIM {s} vs fixture {s_ref}"
        );
        assert!(
            (s - s_f32).abs() < 2e-6,
            "pair {pair}: SSIM {s} vs torch f32 {s_f32}"
        );
        let p = psnr(&a, &b);
        let p_ref = scalar(&t, &format!("pair{pair}.psnr_f64"));
        assert!(
            (p - p_ref).abs() < 1e-6,
            "pair {pair}: PSNR {p} vs fixture {p_ref}"
        );
        let mse = nvs::metrics::image::mse(&a, &b);
        assert!((mse - scalar(&t, &format!("pair{pair}.mse_f64"))).abs() < 1e-12);
        println!(
            "pair {pair}: SSIM {s:.9} (fixture {s_ref:.9}, |diff| {:.1e}), PSNR {p:.6} (|diff| {:.1e})",
            (s - s_ref).abs(),
            (p - p_ref).abs()
        );
    }
    // The whole map, for pair 0 (the fixture keeps only this one).
    let a = chw_to_image(&t["pair0.img1"]);
    let b = chw_to_image(&t["pair0.img2"]);
    let map = nvs::metrics::image::ssim_map(&a, &b);
    let want = t["pair0.ssim_map_3dgs_f64"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let got: Vec<f64> = map.iter().flatten().copied().collect();
    let worst = got
        .iter()
        .zip(&want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-9, "SSIM map differs by {worst}");
}

#[test]
fn psnr_and_ssim_of_identical_images() {
    let a = Rgb32FImage::from_fn(17, 9, |x, y| image::Rgb([x as f32 / 17.0, y as f32 / 9.0, 0.5]));
    assert!(psnr(&a, &a).is_infinite());
    assert!((ssim(&a, &a) - 1.0).abs() < 1e-12);
}

fn random_alex() -> Lpips {
    Lpips::load(LpipsNet::Alex, Some(&fixture("lpips_alex_random.safetensors"))).unwrap()
}

#[test]
fn lpips_alex_reproduces_the_lpips_package() {
    let lpips = random_alex();
    let t = load("lpips_alex_io.safetensors");
    for group in ["s64", "s96x128"] {
        let in0 = &t[&format!("{group}.in0")];
        let in1 = &t[&format!("{group}.in1")];
        if group == "s64" {
            let feats = lpips.features(in0).unwrap();
            for (k, f) in feats.iter().enumerate() {
                let want = &t[&format!("s64.feat0.{k}")];
                assert_eq!(f.dims(), want.dims(), "feature {k} shape");
                let diff = (f - want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap();
                let diff = diff.to_scalar::<f32>().unwrap();
                assert!(diff < 1e-4, "feature {k} differs by {diff}");
            }
        }
        let per_layer = lpips.per_layer(in0, in1).unwrap();
        let want_layers = t[&format!("{group}.per_layer")].to_vec2::<f32>().unwrap();
        for (k, (got, want)) in per_layer.iter().zip(&want_layers).enumerate() {
            for (g, w) in got.iter().zip(want) {
                assert!((g - *w as f64).abs() < 1e-5, "{group} layer {k}: {g} vs {w}");
            }
        }
        let dist = lpips.distance_tensors(in0, in1).unwrap();
        let want = t[&format!("{group}.dist")].to_vec1::<f32>().unwrap();
        for (g, w) in dist.iter().zip(&want) {
            assert!((g - *w as f64).abs() < 1e-5, "{group}: LPIPS {g} vs fixture {w}");
            println!(
                "{group}: LPIPS {g:.7} (fixture {w:.7}, |diff| {:.1e})",
                (g - *w as f64).abs()
            );
        }
        // The image path maps [0, 1] to [−1, 1] (normalize=True).
        let n = in0.dims()[0];
        let from_01 = t[&format!("{group}.dist_from_01")].to_vec1::<f32>().unwrap();
        for (i, want) in from_01.iter().enumerate().take(n) {
            let to_image = |x: &Tensor| chw_to_image(&((x.get(i).unwrap() + 1.0).unwrap() / 2.0).unwrap());
            let d = lpips.distance(&to_image(in0), &to_image(in1)).unwrap();
            assert!(
                (d - *want as f64).abs() < 1e-5,
                "{group}[{i}]: LPIPS from [0,1] {d} vs {want}"
            );
        }
    }
}

#[test]
fn lpips_is_unavailable_without_trunk_weights() {
    let missing = scratch("no-trunk").join("alexnet-owt-7be5be79.pth");
    let err = Lpips::load(LpipsNet::Alex, Some(&missing))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("does not exist") && err.contains("alexnet-owt-7be5be79.pth"),
        "{err}"
    );
    let err = Lpips::load(LpipsNet::Vgg, Some(&missing))
        .unwrap_err()
        .to_string();
    assert!(err.contains("vgg16-397923af.pth"), "{err}");
    // A file that is not a checkpoint.
    let bogus = scratch("bogus").join("trunk.pth");
    std::fs::write(&bogus, b"not a checkpoint").unwrap();
    let err = format!("{:#}", Lpips::load(LpipsNet::Alex, Some(&bogus)).unwrap_err());
    assert!(err.contains("trunk.pth"), "{err}");
    // The VGG variant on AlexNet weights is rejected (wrong layers).
    let err = Lpips::load(LpipsNet::Vgg, Some(&fixture("lpips_alex_random.safetensors")))
        .unwrap_err()
        .to_string();
    assert!(err.contains("features."), "{err}");
    for dir in [missing.parent().unwrap(), bogus.parent().unwrap()] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn evaluation_report_with_and_without_lpips() {
    let dir = scratch("eval");
    let (renders, gt) = (dir.join("renders"), dir.join("gt"));
    for (i, shift) in [0.02f32, 0.05].iter().enumerate() {
        let truth = Rgb32FImage::from_fn(48, 40, |x, y| {
            image::Rgb([
                (x as f32 / 48.0).sin().abs(),
                y as f32 / 40.0,
                ((x + y) % 7) as f32 / 7.0,
            ])
        });
        let render = Rgb32FImage::from_fn(48, 40, |x, y| {
            let p = truth.get_pixel(x, y).0;
            image::Rgb(p.map(|v| (v + shift).min(1.0)))
        });
        let save = |img: &Rgb32FImage, path: PathBuf| {
            nvs::io::atomic::save_image(
                &path,
                &image::DynamicImage::ImageRgb32F(img.clone()).to_rgb8().into(),
            )
            .unwrap()
        };
        save(&truth, gt.join(format!("r_{i}.png")));
        save(&render, renders.join(format!("r_{i}.png")));
    }
    let none = LpipsModels::none("no trunk weights in this test");
    let report = nvs::metrics::evaluate_dirs(&renders, &gt, [1.0; 3], &none).unwrap();
    assert_eq!(report.views, 2);
    assert!(report.lpips_alex.is_none() && report.lpips_vgg.is_none());
    assert_eq!(
        report.lpips_alex_unavailable.as_deref(),
        Some("no trunk weights in this test")
    );
    // The mean is the mean of the per-image PSNRs, and the smaller shift scores higher.
    let p: Vec<f64> = report.per_image.iter().map(|s| s.psnr).collect();
    assert!(p[0] > p[1]);
    assert!((report.psnr - (p[0] + p[1]) / 2.0).abs() < 1e-12);
    let json = serde_json::to_value(&report).unwrap();
    assert!(json["lpips_alex"].is_null() && json["lpips_vgg"].is_null());
    assert!(json["psnr"].is_number() && json["ssim"].is_number());
    assert!(
        report
            .table()
            .contains("LPIPS-alex unavailable: no trunk weights in this test")
    );

    let with_alex = LpipsModels {
        alex: Ok(random_alex()),
        vgg: Err("not loaded".into()),
    };
    let report = nvs::metrics::evaluate_dirs(&renders, &gt, [1.0; 3], &with_alex).unwrap();
    let a: Vec<f64> = report.per_image.iter().map(|s| s.lpips_alex.unwrap()).collect();
    assert!(a[0] > 0.0 && a[1] > 0.0);
    assert!((report.lpips_alex.unwrap() - (a[0] + a[1]) / 2.0).abs() < 1e-12);
    // A render without ground truth is an error naming it.
    std::fs::copy(renders.join("r_0.png"), renders.join("extra.png")).unwrap();
    let err = format!(
        "{:#}",
        nvs::metrics::evaluate_dirs(&renders, &gt, [1.0; 3], &none).unwrap_err()
    );
    assert!(err.contains("extra.png"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// VGG16 with random weights (torchvision names): checks the trunk's layout (pools between the five
/// stages, 64/128/256/512/512 channels) and the distance's basic properties. No VGG reference numbers
/// exist in the fixtures, so its values are not compared with PyTorch here.
#[test]
fn lpips_vgg_layout_with_random_weights() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let convs = [
        (0, 3, 64),
        (2, 64, 64),
        (5, 64, 128),
        (7, 128, 128),
        (10, 128, 256),
        (12, 256, 256),
        (14, 256, 256),
        (17, 256, 512),
        (19, 512, 512),
        (21, 512, 512),
        (24, 512, 512),
        (26, 512, 512),
        (28, 512, 512),
    ];
    let mut tensors = HashMap::new();
    for (index, cin, cout) in convs {
        let bound = (6.0 / (cin as f32 * 9.0)).sqrt();
        let w: Vec<f32> = (0..cout * cin * 9)
            .map(|_| rng.random_range(-bound..bound))
            .collect();
        let b: Vec<f32> = (0..cout).map(|_| rng.random_range(-0.01..0.01)).collect();
        tensors.insert(
            format!("features.{index}.weight"),
            Tensor::from_vec(w, (cout, cin, 3, 3), &Device::Cpu).unwrap(),
        );
        tensors.insert(
            format!("features.{index}.bias"),
            Tensor::from_vec(b, cout, &Device::Cpu).unwrap(),
        );
    }
    let path = scratch("vgg").join("vgg_random.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let vgg = Lpips::load(LpipsNet::Vgg, Some(&path)).unwrap();
    let a = Rgb32FImage::from_fn(48, 32, |x, y| {
        image::Rgb([x as f32 / 48.0, y as f32 / 32.0, ((x * y) % 5) as f32 / 5.0])
    });
    let b = Rgb32FImage::from_fn(48, 32, |x, y| image::Rgb([y as f32 / 32.0, x as f32 / 48.0, 0.3]));
    let feats = vgg
        .features(&nvs::metrics::lpips::image_to_tensor(&a, &Device::Cpu).unwrap())
        .unwrap();
    let shapes: Vec<Vec<usize>> = feats.iter().map(|f| f.dims().to_vec()).collect();
    assert_eq!(
        shapes,
        [
            vec![1, 64, 32, 48],
            vec![1, 128, 16, 24],
            vec![1, 256, 8, 12],
            vec![1, 512, 4, 6],
            vec![1, 512, 2, 3]
        ]
    );
    assert_eq!(vgg.distance(&a, &a).unwrap(), 0.0);
    let ab = vgg.distance(&a, &b).unwrap();
    let ba = vgg.distance(&b, &a).unwrap();
    assert!(ab > 0.0 && (ab - ba).abs() < 1e-6 * ab, "{ab} vs {ba}");
    std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
}

fn sample_gaussians(n: usize, sh_degree: u32) -> Gaussians {
    let k = nvs::render::gaussians::sh_coeffs(sh_degree);
    let f = |i: usize, j: usize| ((i * 31 + j * 17) % 97) as f32 / 97.0 - 0.5;
    Gaussians {
        sh_degree,
        means: (0..n).map(|i| [f(i, 0), f(i, 1) * 3.0, f(i, 2) + 1.0]).collect(),
        log_scales: (0..n)
            .map(|i| [f(i, 3) - 4.0, f(i, 4) - 3.0, f(i, 5) - 5.0])
            .collect(),
        quats: (0..n).map(|i| [1.0, f(i, 6), f(i, 7), f(i, 8)]).collect(),
        raw_opacities: (0..n).map(|i| f(i, 9) * 8.0).collect(),
        sh: (0..n * k * 3).map(|j| f(j / 3, j % 7 + 10)).collect(),
    }
}

#[test]
fn gaussian_ply_round_trip_and_layout() {
    let dir = scratch("ply");
    let g = sample_gaussians(257, 3);
    let path = dir.join("point_cloud.ply");
    nvs::io::ply::write_gaussians(&path, &g).unwrap();
    assert_eq!(nvs::io::ply::read_gaussians(&path).unwrap(), g);

    // The header is exactly the 3DGS layout, and f_rest is stored channel by channel.
    let bytes = std::fs::read(&path).unwrap();
    let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let header = std::str::from_utf8(&bytes[..end]).unwrap();
    let props: Vec<&str> = header
        .lines()
        .filter_map(|l| l.strip_prefix("property float "))
        .collect();
    let mut want = vec!["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"];
    let rest: Vec<String> = (0..45).map(|i| format!("f_rest_{i}")).collect();
    want.extend(rest.iter().map(|s| s.as_str()));
    want.extend([
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ]);
    assert_eq!(props, want);
    assert!(header.contains("format binary_little_endian 1.0") && header.contains("element vertex 257"));
    let row = |i: usize| -> Vec<f32> {
        bytes[end + i * 62 * 4..end + (i + 1) * 62 * 4]
            .chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    assert_eq!(bytes.len(), end + 257 * 62 * 4);
    let r5 = row(5);
    // f_rest index c·15 + (k−1) holds coefficient k of channel c; ours is sh[(i·16 + k)·3 + c].
    for c in 0..3 {
        for k in 1..16 {
            assert_eq!(r5[9 + c * 15 + (k - 1)], g.sh[(5 * 16 + k) * 3 + c]);
        }
        assert_eq!(r5[6 + c], g.sh[5 * 16 * 3 + c]);
    }
    assert_eq!(r5[54], g.raw_opacities[5]);
    assert_eq!(&r5[55..58], &g.log_scales[5]);
    assert_eq!(&r5[58..62], &g.quats[5]);
    assert_eq!(nvs::io::ply::read_step(&path).unwrap(), None);

    // A run's snapshot names its step in a header comment; the rest of the file is the same.
    let snapshot = dir.join("snapshot.ply");
    nvs::io::ply::write_gaussians_of_step(&snapshot, &g, 4200).unwrap();
    assert_eq!(nvs::io::ply::read_step(&snapshot).unwrap(), Some(4200));
    assert_eq!(nvs::io::ply::read_gaussians(&snapshot).unwrap(), g);
    let snapshot_bytes = std::fs::read(&snapshot).unwrap();
    let comment = b"comment nvs step 4200\n";
    assert_eq!(snapshot_bytes.len(), bytes.len() + comment.len());
    assert!(snapshot_bytes.windows(comment.len()).any(|w| w == comment));
    assert_eq!(
        &snapshot_bytes[snapshot_bytes.len() - 257 * 62 * 4..],
        &bytes[end..]
    );

    // Lower SH degrees: written with fewer f_rest, read back at that degree.
    for degree in 0..3 {
        let low = sample_gaussians(10, degree);
        let p = dir.join(format!("deg{degree}.ply"));
        nvs::io::ply::write_gaussians_with_sh_degree(&p, &low, degree).unwrap();
        assert_eq!(nvs::io::ply::read_gaussians(&p).unwrap(), low);
        // Padded to 45 f_rest: degree 3 with zero higher bands.
        nvs::io::ply::write_gaussians(&p, &low).unwrap();
        let padded = nvs::io::ply::read_gaussians(&p).unwrap();
        assert_eq!(padded.sh_degree, 3);
        let k = nvs::render::gaussians::sh_coeffs(degree);
        for i in 0..10 {
            assert_eq!(
                &padded.sh[i * 48..i * 48 + k * 3],
                &low.sh[i * k * 3..(i + 1) * k * 3]
            );
            assert!(padded.sh[i * 48 + k * 3..(i + 1) * 48].iter().all(|&v| v == 0.0));
        }
    }

    // Bad files name the file and the problem.
    let bad = dir.join("bad.ply");
    std::fs::write(&bad, b"not a ply").unwrap();
    let err = format!("{:#}", nvs::io::ply::read_gaussians(&bad).unwrap_err());
    assert!(err.contains("bad.ply"), "{err}");
    let points_only = dir.join("points.ply");
    let cloud = nvs::point_cloud::PointCloud {
        positions: vec![[1.0, 2.0, 3.0]],
        colors: vec![[4, 5, 6]],
    };
    nvs::io::ply::write_point_cloud(&points_only, &cloud).unwrap();
    let err = format!("{:#}", nvs::io::ply::read_gaussians(&points_only).unwrap_err());
    assert!(err.contains("points.ply") && err.contains("f_dc_0"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn point_cloud_ply_round_trip() {
    let dir = scratch("points");
    let cloud = nvs::point_cloud::PointCloud {
        positions: (0..100)
            .map(|i| [i as f32 * 0.5, -(i as f32), 1e-3 * i as f32])
            .collect(),
        colors: (0..100)
            .map(|i| [i as u8, (255 - i) as u8, (i * 2) as u8])
            .collect(),
    };
    let path = dir.join("points.ply");
    nvs::io::ply::write_point_cloud(&path, &cloud).unwrap();
    assert_eq!(nvs::io::ply::read_point_cloud(&path).unwrap(), cloud);
    let header = String::from_utf8_lossy(&std::fs::read(&path).unwrap()[..200]).into_owned();
    assert!(header.contains("property uchar red"), "{header}");
    // An ASCII PLY with double coordinates and no colours (a common export) reads too.
    let ascii = dir.join("ascii.ply");
    std::fs::write(
        &ascii,
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\n\
         end_header\n0.5 1 2\n-1 -2 -3.25\n",
    )
    .unwrap();
    let read = nvs::io::ply::read_point_cloud(&ascii).unwrap();
    assert_eq!(read.positions, vec![[0.5, 1.0, 2.0], [-1.0, -2.0, -3.25]]);
    assert_eq!(read.colors, vec![[128; 3]; 2]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Timing figures (run with `--ignored --nocapture`): SSIM and LPIPS-alex (random trunk; the real one has
/// the same shapes) on 200×200 and 400×400 images.
#[test]
#[ignore]
fn metric_timings() {
    let alex = random_alex();
    for size in [200u32, 400, 800] {
        let a = Rgb32FImage::from_fn(size, size, |x, y| {
            image::Rgb([(x % 17) as f32 / 17.0, (y % 13) as f32 / 13.0, 0.5])
        });
        let b = Rgb32FImage::from_fn(size, size, |x, y| {
            image::Rgb([(x % 19) as f32 / 19.0, (y % 11) as f32 / 11.0, 0.4])
        });
        let t = std::time::Instant::now();
        let s = ssim(&a, &b);
        let ssim_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let d = alex.distance(&a, &b).unwrap();
        let alex_ms = t.elapsed().as_secs_f64() * 1e3;
        println!("{size}x{size}: SSIM {ssim_ms:.1} ms ({s:.4}), LPIPS-alex {alex_ms:.1} ms ({d:.4})");
    }
    // Why LPIPS convolves by im2col + matmul: AlexNet's conv3 at 400×400 (64→192, 5×5, 49×49 output).
    let x = Tensor::randn(0f32, 1.0, (1, 64, 49, 49), &Device::Cpu).unwrap();
    let k = Tensor::randn(0f32, 0.1, (192, 64, 5, 5), &Device::Cpu).unwrap();
    let t = std::time::Instant::now();
    let direct = x.conv2d(&k, 2, 1, 1, 1).unwrap();
    let direct_ms = t.elapsed().as_secs_f64() * 1e3;
    let cols = Tensor::randn(0f32, 1.0, (64 * 25, 49 * 49), &Device::Cpu).unwrap();
    let t = std::time::Instant::now();
    let product = k.reshape((192, 64 * 25)).unwrap().matmul(&cols).unwrap();
    let matmul_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(
        (direct.elem_count(), product.elem_count()),
        (192 * 49 * 49, 192 * 49 * 49)
    );
    println!(
        "conv 64->192 5x5 at 49x49: candle conv2d {direct_ms:.1} ms, the same product as one matmul {matmul_ms:.1} ms"
    );
}

/// LPIPS with the real ImageNet trunks, as `nvs weights lpips` sets them up (the test command does), on
/// the seven image pairs of `lpips_real_io.safetensors` (lpips 0.1.4 in float64): within 1e-4 for both
/// nets, the identical pair at 0.
#[test]
fn lpips_with_the_real_trunks_reproduces_the_lpips_package() {
    let t = load("lpips_real_io.safetensors");
    let pairs = [
        "lego_blur",
        "lego_noise",
        "lego_jpeg10",
        "lego_other_view",
        "fern_shift",
        "fern_brightness",
        "fern_identical",
    ];
    let to_image = |x: &Tensor| {
        let (h, w, c) = x.dims3().unwrap();
        assert_eq!(c, 3);
        let data: Vec<f32> = x
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect();
        Rgb32FImage::from_raw(w as u32, h as u32, data).unwrap()
    };
    for net in [LpipsNet::Alex, LpipsNet::Vgg] {
        let lpips = Lpips::load(net, None).unwrap_or_else(|e| {
            panic!("{e:#}\n(the test command `bash tests/run.sh` sets the trunks up first)")
        });
        for pair in pairs {
            let a = to_image(&t[&format!("{pair}.image0")]);
            let b = to_image(&t[&format!("{pair}.image1")]);
            let got = lpips.distance(&a, &b).unwrap();
            let want = scalar(&t, &format!("{pair}.lpips_{}", net.name()));
            println!(
                "LPIPS-{} {pair}: {got:.8} (fixture {want:.8}, |diff| {:.1e})",
                net.name(),
                (got - want).abs()
            );
            assert!(
                (got - want).abs() < 1e-4,
                "LPIPS-{} {pair}: {got} vs {want}",
                net.name()
            );
        }
    }
}

/// LPIPS is undefined on images smaller than the trunk's taps need (AlexNet: 31 px a side): such a set
/// is scored without it, saying why, instead of failing.
#[test]
fn lpips_is_left_out_of_images_too_small_for_it() {
    let alex = random_alex();
    let image = |w: u32, h: u32, k: f32| {
        Rgb32FImage::from_fn(w, h, |x, y| {
            image::Rgb([(x as f32 * k).sin().abs(), y as f32 / h as f32, 0.5])
        })
    };
    // The smallest side AlexNet takes works; one pixel less is what the trunk cannot take.
    assert_eq!(LpipsNet::Alex.min_side(), 31);
    assert!(alex.distance(&image(31, 31, 0.3), &image(31, 31, 0.4)).is_ok());
    assert!(alex.distance(&image(30, 30, 0.3), &image(30, 30, 0.4)).is_err());
    let models = LpipsModels {
        alex: Ok(alex),
        vgg: Err("not in this test".into()),
    };
    let names = vec!["small.png".to_string()];
    let report =
        nvs::metrics::evaluate_pairs(&names, |_| Ok((image(24, 24, 0.3), image(24, 24, 0.35))), &models)
            .unwrap();
    assert!(report.psnr.is_finite());
    assert!(report.lpips_alex.is_none());
    let reason = report.lpips_alex_unavailable.unwrap();
    assert!(reason.contains("31 px"), "{reason}");
}
