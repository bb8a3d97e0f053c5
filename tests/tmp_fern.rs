#[test]
fn fern_lens() {
    use std::path::PathBuf;
    let sfm = PathBuf::from("/tmp/ab/fern-lens/sfm");
    let scene = nvs::scene::Scene::load_estimated(
        &sfm,
        &PathBuf::from("/work/main/scenes/fern/images_8"),
        &Default::default(),
    )
    .unwrap();
    let views: Vec<_> = scene.train_views().collect();
    let files: Vec<PathBuf> = views.iter().map(|v| v.image_path.clone()).collect();
    let cams: Vec<_> = views.iter().map(|v| v.camera).collect();
    let lenses: Vec<_> = views.iter().map(|v| v.distortion).collect();
    let o = nvs::sfm::known_cameras::KnownCameraOptions::default();
    let a = nvs::sfm::known_cameras::triangulate_known_cameras(&files, &cams, &lenses, &o, false).unwrap();
    let b = nvs::sfm::known_cameras::triangulate_known_cameras(
        &files,
        &cams,
        &vec![None; files.len()],
        &o,
        false,
    )
    .unwrap();
    eprintln!("lens {} pinhole {}", a.len(), b.len());
    for (name, c) in [("lens", &a), ("pinhole", &b)] {
        let mut z: Vec<f32> = c
            .positions
            .iter()
            .map(|p| {
                let q = cams[0].rotation * glam::Vec3::from_array(*p) + cams[0].translation;
                q.z
            })
            .collect();
        z.sort_by(f32::total_cmp);
        let n = z.len();
        eprintln!(
            "{name}: depth in cam0 min {} p1 {} p50 {} p99 {} max {}",
            z[0],
            z[n / 100],
            z[n / 2],
            z[n * 99 / 100],
            z[n - 1]
        );
    }
    let mut d: Vec<f32> = a
        .positions
        .iter()
        .map(|p| {
            let p = glam::Vec3::from_array(*p);
            b.positions
                .iter()
                .map(|q| p.distance(glam::Vec3::from_array(*q)))
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    d.sort_by(f32::total_cmp);
    eprintln!(
        "lens→pinhole nearest: p50 {} p90 {} max {}",
        d[d.len() / 2],
        d[d.len() * 9 / 10],
        d[d.len() - 1]
    );
}
