//! The reconstruction engine: view graph, rotation averaging, registration with known rotations,
//! triangulation and bundle adjustment (see the module documentation of [`crate::sfm`]).

use anyhow::{Result, bail};
use indicatif::ProgressBar;
use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;

use super::tracks::{PairMatches, Track, build_tracks};
use super::{GraphStats, ImageObservations, Pose, Reconstruction, SparsePoint, VerifiedPair};
use crate::geometry::bundle::{BundleOptions, BundleProblem, Observation, bundle_adjust};
use crate::geometry::distortion::{pixel_to_normalized, project_distorted};
use crate::geometry::essential::{essential_from_pose, fundamental_from_essential, sampson_error_sq};
use crate::geometry::pnp::{KnownRotationParams, PnpParams, centre_from_known_rotation, pose_from_points};
use crate::geometry::positioning::{Bearing, PositioningParams, global_positions};
use crate::geometry::ransac::RansacParams;
use crate::geometry::rotation::{
    GrowParams, RelativeRotation, RotationAveragingParams, grow_rotations, refine_rotations, rotation_angle,
};
use crate::geometry::triangulate::{Ray, TriangulationChecks, View, intersect_rays, max_triangulation_angle};
use crate::geometry::two_view::translation_from_known_rotation;

/// Thresholds of the reconstruction.
#[derive(Clone, Debug)]
pub struct IncrementalOptions {
    /// Pairs with fewer inlier matches are not edges of the view graph.
    pub min_pair_inliers: usize,
    /// Pairs whose two-view rotation differs from the averaged one by more than this (degrees) are
    /// treated as wrong and their matches are not used for tracks.
    pub max_rotation_residual_deg: f64,
    /// Largest rotation error (degrees) around a triangle of pairs for the pairs to count as consistent.
    pub max_loop_error_deg: f64,
    /// Reprojection error (pixels) above which an observation is an outlier.
    pub max_reprojection_error: f64,
    /// Smallest triangulation angle (degrees) of a new point.
    pub min_triangulation_angle_deg: f64,
    /// Fewest inlier 2-D–3-D correspondences to register an image.
    pub min_registration_inliers: usize,
    /// Huber threshold of bundle adjustment, pixels.
    pub huber_threshold: f64,
    /// Huber threshold (pixels) and outlier threshold (pixels) of the final bundle adjustments and of
    /// the points kept at the end, once every image that can be is registered (the smaller of these and
    /// the thresholds above). Registration and the bundle adjustments while images are added keep the
    /// looser thresholds.
    pub final_huber_threshold: f64,
    pub final_max_reprojection_error: f64,
    /// Refine the shared focal length in bundle adjustment.
    pub refine_focal: bool,
    /// Refine the shared principal point in the final bundle adjustment.
    pub refine_principal_point: bool,
    /// Refine one shared radial distortion coefficient (SIMPLE_RADIAL `k1`) in the bundle adjustments
    /// that refine the focal length once this many images are registered; `None` keeps a pinhole.
    pub refine_k1_from_images: Option<usize>,
    /// Sampson threshold (pixels) when candidate pairs are re-verified with the averaged rotations.
    pub reverify_max_error_px: f64,
    /// Fewest inliers and smallest inlier ratio of a re-verified pair.
    pub min_reverified_inliers: usize,
    pub min_reverified_ratio: f64,
    /// Place all images with averaged rotations at once ([`global_positions`]) instead of growing the
    /// reconstruction from a seed pair; images it cannot place are still registered incrementally.
    pub global_positioning: bool,
}

/// Largest |k1| accepted from bundle adjustment (beyond it a degenerate fit is assumed and k1 kept).
const MAX_K1: f64 = 0.5;

/// Registered images from which bundle adjustment refines `k1` by default.
const K1_FROM_IMAGES: usize = 6;

impl Default for IncrementalOptions {
    fn default() -> Self {
        IncrementalOptions {
            min_pair_inliers: 20,
            max_rotation_residual_deg: 5.0,
            max_loop_error_deg: 5.0,
            max_reprojection_error: 4.0,
            min_triangulation_angle_deg: 1.5,
            min_registration_inliers: 12,
            huber_threshold: 2.0,
            final_huber_threshold: 1.0,
            final_max_reprojection_error: 2.5,
            refine_focal: true,
            refine_principal_point: false,
            refine_k1_from_images: Some(K1_FROM_IMAGES),
            reverify_max_error_px: 2.0,
            min_reverified_inliers: 20,
            min_reverified_ratio: 0.2,
            global_positioning: false,
        }
    }
}

struct Mapper<'a> {
    images: &'a [ImageObservations],
    options: &'a IncrementalOptions,
    tracks: Vec<Track>,
    /// Per image, per keypoint: its track.
    track_of: Vec<Vec<Option<u32>>>,
    averaged: Vec<Option<Matrix3<f64>>>,
    poses: Vec<Option<Pose>>,
    points: Vec<Option<Vector3<f64>>>,
    intrinsics: [f64; 3],
    initial_intrinsics: [f64; 3],
    /// Shared radial distortion (SIMPLE_RADIAL `k1`), 0 until bundle adjustment refines it.
    k1: f64,
    /// The first registered image, held constant in bundle adjustment (the gauge).
    anchor: usize,
    /// Per image: its putative matches with other images, `(other image, (own keypoint, other keypoint))`,
    /// for 2-D–3-D correspondences beyond the tracks and for new tracks once both images have poses.
    partners: Vec<Vec<Partner>>,
}

/// Reconstructs cameras and points from verified pairs. `focal_prior` is the initial shared focal length
/// in pixels; the principal point starts at the image centre. Errors when fewer than two images are given,
/// their sizes differ, or no pair of images overlaps. Images that cannot be registered keep `None` poses
/// (see [`Reconstruction::unregistered_names`]).
pub fn reconstruct(
    images: &[ImageObservations],
    pairs: &[VerifiedPair],
    focal_prior: f64,
    options: &IncrementalOptions,
    progress: &ProgressBar,
) -> Result<Reconstruction> {
    reconstruct_with_candidates(images, pairs, &[], focal_prior, options, progress)
}

/// [`reconstruct`] with the putative matches of candidate pairs (`(i, j, matches)`, keypoint indices of
/// `images[i]` and `images[j]`): once rotation averaging has given both images a rotation, a candidate that
/// is not already a consistent edge is re-verified with that relative rotation held fixed
/// ([`translation_from_known_rotation`]), which recovers wide-baseline pairs whose five-point geometry was
/// missing or wrong, and its inliers join the tracks.
pub fn reconstruct_with_candidates(
    images: &[ImageObservations],
    pairs: &[VerifiedPair],
    candidates: &[PairMatches],
    focal_prior: f64,
    options: &IncrementalOptions,
    progress: &ProgressBar,
) -> Result<Reconstruction> {
    let n = images.len();
    if n < 2 {
        bail!("structure from motion needs at least two images, got {n}");
    }
    // The final bundle adjustments and the points they keep use the tighter robust thresholds.
    let final_options = IncrementalOptions {
        huber_threshold: options.huber_threshold.min(options.final_huber_threshold),
        max_reprojection_error: options
            .max_reprojection_error
            .min(options.final_max_reprojection_error),
        ..options.clone()
    };
    let (width, height) = (images[0].width, images[0].height);
    if let Some(other) = images.iter().find(|im| (im.width, im.height) != (width, height)) {
        bail!(
            "all images must have the same size (one shared camera): {} is {}×{}, {} is {}×{}",
            images[0].name,
            width,
            height,
            other.name,
            other.width,
            other.height
        );
    }
    if !(focal_prior.is_finite() && focal_prior > 0.0) {
        bail!("focal length prior must be positive, got {focal_prior}");
    }
    let edges: Vec<&VerifiedPair> = pairs
        .iter()
        .filter(|p| p.i < n && p.j < n && p.i != p.j && p.matches.len() >= options.min_pair_inliers)
        .collect();
    let all_edges = edges.clone();
    if edges.is_empty() {
        bail!(
            "no two images overlap: no pair has {} or more verified matches (images: {})",
            options.min_pair_inliers,
            images
                .iter()
                .map(|im| im.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    // Initial rotations by growth along agreeing edges (most two-view geometries of a wide-baseline set
    // can be wrong, and often mutually consistent), then robust averaging over the edges that agree.
    let relative_all: Vec<RelativeRotation> = edges
        .iter()
        .map(|p| RelativeRotation {
            i: p.i,
            j: p.j,
            rotation: p.rotation,
            weight: p.matches.len() as f64,
        })
        .collect();
    progress.set_message("rotation averaging");
    let grow = GrowParams {
        max_disagreement_deg: options.max_loop_error_deg,
        allow_single_edges: true,
    };
    let (grown, agree) = grow_rotations(n, &relative_all, &grow);
    let in_main: Vec<bool> = grown.iter().map(|r| r.is_some()).collect();
    let edges: Vec<&VerifiedPair> = edges
        .into_iter()
        .zip(&agree)
        .filter(|(_, k)| **k)
        .map(|(e, _)| e)
        .collect();
    if edges.is_empty() {
        bail!("no image pair has a relative rotation consistent with the others");
    }
    let mut graph = GraphStats {
        verified_pairs: pairs.len(),
        edges: all_edges.len(),
        loop_consistent_edges: edges.len(),
        component_images: in_main.iter().filter(|&&m| m).count(),
        ..GraphStats::default()
    };
    let mut weight = vec![0.0; n];
    for p in &edges {
        weight[p.i] += p.matches.len() as f64;
        weight[p.j] += p.matches.len() as f64;
    }
    let root = (0..n).max_by(|&a, &b| weight[a].total_cmp(&weight[b])).unwrap();
    let relative: Vec<RelativeRotation> = edges
        .iter()
        .map(|p| RelativeRotation {
            i: p.i,
            j: p.j,
            rotation: p.rotation,
            weight: (p.matches.len() as f64).sqrt(),
        })
        .collect();
    let averaged = refine_rotations(n, &relative, grown, root, &RotationAveragingParams::default());
    // Every edge that agrees with the averaged rotations, including those the loop filter could not
    // confirm, then the candidates re-verified with the averaged rotations.
    let agrees = |p: &VerifiedPair| match (averaged[p.i], averaged[p.j]) {
        (Some(ri), Some(rj)) => {
            rotation_angle(&(rj * ri.transpose()), &p.rotation).to_degrees()
                <= options.max_rotation_residual_deg
        }
        _ => false,
    };
    let mut consistent: Vec<VerifiedPair> = all_edges
        .iter()
        .filter(|p| agrees(p))
        .map(|p| (*p).clone())
        .collect();
    let known: std::collections::HashSet<(usize, usize)> =
        consistent.iter().map(|p| (p.i.min(p.j), p.i.max(p.j))).collect();
    progress.set_message("re-verifying pairs");
    let reverified: Vec<VerifiedPair> = candidates
        .par_iter()
        .filter(|(i, j, m)| {
            *i < n
                && *j < n
                && i != j
                && m.len() >= options.min_reverified_inliers
                && !known.contains(&((*i).min(*j), (*i).max(*j)))
        })
        .filter_map(|(i, j, m)| {
            let (ri, rj) = (averaged[*i]?, averaged[*j]?);
            reverify(
                &images[*i],
                &images[*j],
                *i,
                *j,
                m,
                &(rj * ri.transpose()),
                focal_prior,
                options,
            )
        })
        .collect();
    graph.consistent_edges = consistent.len();
    graph.reverified_edges = reverified.len();
    consistent.extend(reverified);
    let keypoint_counts: Vec<usize> = images.iter().map(|im| im.keypoints.len()).collect();
    let track_pairs: Vec<PairMatches> = consistent.iter().map(|p| (p.i, p.j, p.matches.clone())).collect();
    let tracks = build_tracks(&keypoint_counts, &track_pairs);
    let mut track_of: Vec<Vec<Option<u32>>> = keypoint_counts.iter().map(|&c| vec![None; c]).collect();
    for (t, track) in tracks.iter().enumerate() {
        for &(im, kp) in &track.observations {
            track_of[im][kp] = Some(t as u32);
        }
    }
    graph.tracks = tracks.len();
    let mut mapper = Mapper {
        images,
        options,
        points: vec![None; tracks.len()],
        tracks,
        track_of,
        averaged,
        poses: vec![None; n],
        intrinsics: [focal_prior, width as f64 / 2.0, height as f64 / 2.0],
        initial_intrinsics: [focal_prior, width as f64 / 2.0, height as f64 / 2.0],
        k1: 0.0,
        anchor: 0,
        partners: partner_matches(n, &all_edges, candidates),
    };

    progress.set_message("initial pair");
    let mut seeds: Vec<&VerifiedPair> = consistent.iter().collect();
    seeds.sort_by(|a, b| seed_score(b).total_cmp(&seed_score(a)));
    let mut seeded = options.global_positioning && mapper.place_globally();
    if seeded {
        progress.inc(mapper.registered() as u64);
    }
    for seed in seeds.iter().take(if seeded { 0 } else { 10 }) {
        if mapper.initialize(seed) {
            seeded = true;
            mapper.link_partners(seed.j);
            mapper.retriangulate();
            break;
        }
        mapper.reset();
    }
    if !seeded {
        bail!("could not find an initial image pair with enough parallax and triangulated points");
    }
    progress.inc(2);

    progress.set_message("registering images");
    let mut last_bundle = 2;
    // Registered count at the last time no image could be added; a full bundle adjustment and
    // retriangulation then get one more chance to make images registrable.
    let mut stuck_at: Option<usize> = None;
    let mut failed_at: Vec<usize> = vec![usize::MAX; n];
    // Registration first asks for a well supported pose (a weakly supported one is often wrong while
    // few points exist); only when no image passes that are weaker poses accepted, one at a time.
    let strict_support = options.min_registration_inliers * STRICT_SUPPORT_FACTOR;
    let mut relaxed = false;
    loop {
        let registered = mapper.registered();
        // Images with the most correspondences through verified tracks first, then through putative
        // matches.
        let mut candidates: Vec<((usize, usize), usize)> = (0..n)
            .filter(|&i| mapper.poses[i].is_none() && failed_at[i] != registered)
            .map(|i| ((mapper.visible_points(i), mapper.correspondence_count(i)), i))
            .filter(|&((_, count), _)| count >= options.min_registration_inliers)
            .collect();
        candidates.sort_by(|a, b| b.cmp(a));
        let mut added = false;
        let min_support = if relaxed {
            options.min_registration_inliers
        } else {
            strict_support
        };
        for &(_, image) in candidates.iter().take(5) {
            if mapper.register(image, min_support) {
                added = true;
                progress.inc(1);
                break;
            }
            failed_at[image] = registered;
        }
        if added {
            relaxed = false;
            let registered = mapper.registered();
            if registered as f64 >= last_bundle as f64 * 1.3 {
                mapper.bundle(10, registered >= 4);
                last_bundle = registered;
            }
            continue;
        }
        if stuck_at == Some(registered) {
            if relaxed {
                break;
            }
            relaxed = true;
            failed_at.iter_mut().for_each(|f| *f = usize::MAX);
            continue;
        }
        stuck_at = Some(registered);
        mapper.bundle(30, true);
        mapper.retriangulate();
        failed_at.iter_mut().for_each(|f| *f = usize::MAX);
    }
    progress.set_message("final bundle adjustment");
    mapper.options = &final_options;
    mapper.bundle(40, true);
    mapper.retriangulate();
    progress.set_message("re-registering images");
    if mapper.reregister_all() > 0 {
        mapper.bundle(30, true);
        mapper.retriangulate();
    }
    mapper.bundle(20, true);
    if options.refine_principal_point {
        mapper.bundle_with_principal_point(20);
    }
    let mut reconstruction = mapper.finish(width, height);
    let mut linked = vec![false; n];
    for p in &consistent {
        linked[p.i] = true;
        linked[p.j] = true;
    }
    reconstruction.unregistered_reasons = (0..n)
        .map(|i| {
            reconstruction.poses[i].is_none().then(|| {
                if !in_main[i] {
                    "no verified overlap with the main group of images".to_string()
                } else if !linked[i] {
                    "its pairs disagree with the averaged rotations".to_string()
                } else {
                    "too few 2-D–3-D correspondences to register".to_string()
                }
            })
        })
        .collect();
    reconstruction.graph = graph;
    Ok(reconstruction)
}

/// Re-verifies the putative matches `m` of images `i` and `j` with their relative rotation fixed; the
/// pair with its inliers, or `None` when too few support a translation.
#[allow(clippy::too_many_arguments)]
fn reverify(
    a: &ImageObservations,
    b: &ImageObservations,
    i: usize,
    j: usize,
    m: &[(u32, u32)],
    rotation: &Matrix3<f64>,
    focal: f64,
    options: &IncrementalOptions,
) -> Option<VerifiedPair> {
    let pixel =
        |im: &ImageObservations, k: u32| im.keypoints.get(k as usize).map(|p| Vector2::new(p[0], p[1]));
    let mut pa = Vec::with_capacity(m.len());
    let mut pb = Vec::with_capacity(m.len());
    let mut kept = Vec::with_capacity(m.len());
    for &(ka, kb) in m {
        if let (Some(x), Some(y)) = (pixel(a, ka), pixel(b, kb)) {
            pa.push(x);
            pb.push(y);
            kept.push((ka, kb));
        }
    }
    let ka = [focal, focal, a.width as f64 / 2.0, a.height as f64 / 2.0];
    let kb = [focal, focal, b.width as f64 / 2.0, b.height as f64 / 2.0];
    let params = RansacParams {
        max_error_px: options.reverify_max_error_px,
        min_inliers: options.min_reverified_inliers,
        min_inlier_ratio: options.min_reverified_ratio,
        max_iterations: 300,
        seed: (i * 7919 + j) as u64,
        ..RansacParams::default()
    };
    let g = translation_from_known_rotation(&pa, &pb, ka, kb, rotation, &params)?;
    Some(VerifiedPair {
        i,
        j,
        matches: g.inliers.iter().map(|&k| kept[k]).collect(),
        rotation: *rotation,
        translation: g.translation,
        median_triangulation_angle_deg: g.median_triangulation_angle_deg,
    })
}

/// Another image and the putative matches with it, `(own keypoint, other keypoint)`.
type Partner = (usize, Vec<(u32, u32)>);

/// While some image can be registered with this many times `min_registration_inliers` supporting
/// keypoints, weaker poses wait.
const STRICT_SUPPORT_FACTOR: usize = 4;

/// Per image, the putative matches with each other image: the candidate pairs' matches, else the verified
/// pairs' inliers, oriented `(own keypoint, other keypoint)`.
fn partner_matches(n: usize, verified: &[&VerifiedPair], candidates: &[PairMatches]) -> Vec<Vec<Partner>> {
    let mut partners: Vec<Vec<Partner>> = vec![Vec::new(); n];
    let mut seen = std::collections::HashSet::new();
    let all = candidates
        .iter()
        .map(|(i, j, m)| (*i, *j, m))
        .chain(verified.iter().map(|p| (p.i, p.j, &p.matches)));
    for (i, j, m) in all {
        if i >= n || j >= n || i == j || !seen.insert((i.min(j), i.max(j))) {
            continue;
        }
        partners[i].push((j, m.clone()));
        partners[j].push((i, m.iter().map(|&(a, b)| (b, a)).collect()));
    }
    partners
}

/// Prefers pairs with many inliers and a parallax of a few degrees (a stable initial triangulation).
fn seed_score(p: &VerifiedPair) -> f64 {
    let angle = p.median_triangulation_angle_deg;
    let parallax = if angle < 1.0 { 0.0 } else { (angle / 5.0).min(1.0) };
    p.matches.len() as f64 * parallax
}

impl Mapper<'_> {
    fn registered(&self) -> usize {
        self.poses.iter().filter(|p| p.is_some()).count()
    }

    /// Forgets a failed initial pair (poses, points and any focal change its bundle adjustment made).
    fn reset(&mut self) {
        self.poses.iter_mut().for_each(|p| *p = None);
        self.points.iter_mut().for_each(|p| *p = None);
        self.intrinsics = self.initial_intrinsics;
        self.k1 = 0.0;
    }

    /// Normalised coordinates of a keypoint, undistorted with the current `k1`.
    fn normalized(&self, image: usize, keypoint: usize) -> [f64; 2] {
        pixel_to_normalized(self.intrinsics, self.k1, self.images[image].keypoints[keypoint])
    }

    fn view(&self, image: usize) -> Option<View> {
        self.poses[image].map(|p| View {
            rotation: p.rotation,
            translation: p.translation,
        })
    }

    fn checks(&self) -> TriangulationChecks {
        TriangulationChecks {
            min_angle: self.options.min_triangulation_angle_deg.to_radians(),
            max_reprojection_error: self.options.max_reprojection_error,
        }
    }

    /// Pixel reprojection error of a track observation against a point, or `None` behind the camera.
    fn observation_error(&self, image: usize, keypoint: usize, point: &Vector3<f64>) -> Option<f64> {
        self.pose_error(self.poses[image].as_ref()?, image, keypoint, point)
    }

    /// Pixel reprojection error (with the distortion) of keypoint `keypoint` of `image` under `pose`,
    /// `None` behind the camera.
    fn pose_error(&self, pose: &Pose, image: usize, keypoint: usize, point: &Vector3<f64>) -> Option<f64> {
        let [pu, pv] = project_distorted(&pose.rotation, &pose.translation, self.intrinsics, self.k1, point)?;
        let [u, v] = self.images[image].keypoints[keypoint];
        Some((pu - u).hypot(pv - v))
    }

    /// Number of keypoints of `image` whose track has a triangulated point.
    fn visible_points(&self, image: usize) -> usize {
        self.track_of[image]
            .iter()
            .filter(|t| t.is_some_and(|t| self.points[t as usize].is_some()))
            .count()
    }

    /// Places the two images of `seed` with their averaged rotations, the first at the origin and the
    /// second along the baseline that best satisfies the epipolar constraints, then triangulates and
    /// bundle-adjusts them. `false` when too few points triangulate.
    fn initialize(&mut self, seed: &VerifiedPair) -> bool {
        let (a, b) = (seed.i, seed.j);
        let (Some(ra), Some(rb)) = (self.averaged[a], self.averaged[b]) else {
            return false;
        };
        // (c_b − c_a) · (u × w) = 0 for world-frame bearings u, w of every inlier.
        let mut m = Matrix3::zeros();
        for &(ka, kb) in &seed.matches {
            let [xa, ya] = self.normalized(a, ka as usize);
            let [xb, yb] = self.normalized(b, kb as usize);
            let u = ra.transpose() * Vector3::new(xa, ya, 1.0);
            let w = rb.transpose() * Vector3::new(xb, yb, 1.0);
            let nrm = u.cross(&w);
            if let Some(nrm) = nrm.try_normalize(1e-12) {
                m += nrm * nrm.transpose();
            }
        }
        let eig = m.symmetric_eigen();
        let k = eig.eigenvalues.imin();
        let direction: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
        let mut best: Option<(usize, Vector3<f64>)> = None;
        for sign in [1.0, -1.0] {
            let cb = direction * sign;
            self.poses[a] = Some(Pose {
                rotation: ra,
                translation: Vector3::zeros(),
            });
            self.poses[b] = Some(Pose {
                rotation: rb,
                translation: -(rb * cb),
            });
            let count = (0..self.tracks.len())
                .filter(|&t| self.triangulate_track(t).is_some())
                .count();
            if best.is_none_or(|(c, _)| count > c) {
                best = Some((count, cb));
            }
        }
        let (_, cb) = best.unwrap();
        self.poses[b] = Some(Pose {
            rotation: rb,
            translation: -(rb * cb),
        });
        self.anchor = a;
        self.triangulate_all_tracks();
        if self.points.iter().flatten().count() < 30 {
            return false;
        }
        self.bundle(20, false);
        self.points.iter().flatten().count() >= 30
    }

    /// Places every image that has an averaged rotation at once ([`global_positions`]): bearings of
    /// every track observation, centres and points solved together, then the images that keep
    /// `min_registration_inliers` well-reprojecting observations are registered, their points
    /// triangulated with the usual checks and bundle-adjusted. `false` (and nothing placed) when fewer
    /// than three images or 30 points survive.
    fn place_globally(&mut self) -> bool {
        let n = self.poses.len();
        let mut bearings = Vec::new();
        let mut points = 0;
        for track in &self.tracks {
            let seen: Vec<(usize, usize)> = track
                .observations
                .iter()
                .copied()
                .filter(|&(im, _)| self.averaged[im].is_some())
                .collect();
            if seen.len() < 2 {
                continue;
            }
            for (im, kp) in seen {
                let [x, y] = self.normalized(im, kp);
                let r = self.averaged[im].unwrap();
                bearings.push(Bearing {
                    camera: im,
                    point: points,
                    direction: (r.transpose() * Vector3::new(x, y, 1.0)).normalize(),
                });
            }
            points += 1;
        }
        if points < 30 {
            return false;
        }
        let params = PositioningParams::default();
        let found = global_positions(n, points, &bearings, &params);
        let mut support = vec![0usize; n];
        for (b, r) in bearings.iter().zip(&found.residuals) {
            if *r <= params.robust_scale {
                support[b.camera] += 1;
            }
        }
        for (im, &support) in support.iter().enumerate() {
            self.poses[im] = match (self.averaged[im], found.cameras[im]) {
                (Some(rotation), Some(centre)) if support >= self.options.min_registration_inliers => {
                    Some(Pose {
                        rotation,
                        translation: -(rotation * centre),
                    })
                }
                _ => None,
            };
        }
        self.triangulate_all_tracks();
        // Images whose points do not reproject are left for incremental registration.
        let mut good = vec![0usize; n];
        for t in 0..self.tracks.len() {
            for (im, _) in self.good_observations(t) {
                good[im] += 1;
            }
        }
        for (pose, &good) in self.poses.iter_mut().zip(&good) {
            if good < self.options.min_registration_inliers {
                *pose = None;
            }
        }
        if self.registered() < 3 {
            self.reset();
            return false;
        }
        self.anchor = (0..n).max_by_key(|&im| good[im]).unwrap_or(0);
        self.triangulate_all_tracks();
        if self.points.iter().flatten().count() < 30 {
            self.reset();
            return false;
        }
        self.bundle(30, true);
        self.retriangulate();
        true
    }

    /// Every track's point afresh from the current poses (`None` where the checks fail).
    fn triangulate_all_tracks(&mut self) {
        for t in 0..self.tracks.len() {
            self.points[t] = self.triangulate_track(t);
        }
    }

    /// Triangulates a track from its registered observations (all of them, else the best pair that
    /// passes the checks, extended by the observations that agree with it).
    fn triangulate_track(&self, t: usize) -> Option<Vector3<f64>> {
        let obs: Vec<(usize, usize)> = self.tracks[t]
            .observations
            .iter()
            .copied()
            .filter(|&(im, _)| self.poses[im].is_some())
            .collect();
        if obs.len() < 2 {
            return None;
        }
        let checks = self.checks();
        let solve = |subset: &[(usize, usize)]| -> Option<Vector3<f64>> {
            let rays: Vec<Ray> = subset
                .iter()
                .map(|&(im, kp)| {
                    let v = self.view(im).unwrap();
                    let [x, y] = self.normalized(im, kp);
                    Ray {
                        centre: v.centre(),
                        direction: (v.rotation.transpose() * Vector3::new(x, y, 1.0)).normalize(),
                    }
                })
                .collect();
            let point = intersect_rays(&rays)?;
            for &(im, kp) in subset {
                if self.observation_error(im, kp, &point)? > checks.max_reprojection_error {
                    return None;
                }
            }
            let centres: Vec<Vector3<f64>> = subset
                .iter()
                .map(|&(im, _)| self.view(im).unwrap().centre())
                .collect();
            (max_triangulation_angle(&point, &centres) >= checks.min_angle).then_some(point)
        };
        if let Some(p) = solve(&obs) {
            return Some(p);
        }
        if obs.len() == 2 {
            return None;
        }
        // An outlier observation spoils the joint solve: take the pair (among the first few) whose point
        // agrees with the most observations, and refit on those.
        let mut best: Option<(usize, Vec<(usize, usize)>)> = None;
        let limit = obs.len().min(6);
        for x in 0..limit {
            for y in x + 1..limit {
                let Some(p) = solve(&[obs[x], obs[y]]) else {
                    continue;
                };
                let agree: Vec<(usize, usize)> = obs
                    .iter()
                    .copied()
                    .filter(|&(im, kp)| {
                        self.observation_error(im, kp, &p)
                            .is_some_and(|e| e <= checks.max_reprojection_error)
                    })
                    .collect();
                if best.as_ref().is_none_or(|(c, _)| agree.len() > *c) {
                    best = Some((agree.len(), agree));
                }
            }
        }
        let (_, agree) = best?;
        solve(&agree)
    }

    /// The 2-D–3-D correspondences of `image`: its keypoints whose track has a point (`from_track`), then
    /// keypoints without a track whose putative match in a registered partner image has a point. Each is
    /// `(point, keypoint, track, from_track)`. Only points that two other registered images see count,
    /// so that an image being registered again is not judged by points its own pose placed.
    fn correspondences(&self, image: usize) -> Vec<(Vector3<f64>, usize, u32, bool)> {
        let mut out = Vec::new();
        for (kp, track) in self.track_of[image].iter().enumerate() {
            if let Some(t) = *track
                && let Some(p) = self.points[t as usize]
                && self.registered_views(t as usize, image) >= 2
            {
                out.push((p, kp, t, true));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for (other, matches) in &self.partners[image] {
            if self.poses[*other].is_none() {
                continue;
            }
            for &(own, theirs) in matches {
                let (own, theirs) = (own as usize, theirs as usize);
                if own >= self.track_of[image].len() || self.track_of[image][own].is_some() {
                    continue;
                }
                let Some(Some(t)) = self.track_of[*other].get(theirs) else {
                    continue;
                };
                if self.tracks[*t as usize].observations.iter().any(|o| o.0 == image) {
                    continue;
                }
                if let Some(p) = self.points[*t as usize]
                    && self.registered_views(*t as usize, image) >= 2
                    && seen.insert((own, *t))
                {
                    out.push((p, own, *t, false));
                }
            }
        }
        out
    }

    /// Registered images other than `image` that observe track `t`.
    fn registered_views(&self, t: usize, image: usize) -> usize {
        self.tracks[t]
            .observations
            .iter()
            .filter(|&&(im, _)| im != image && self.poses[im].is_some())
            .count()
    }

    /// How many 2-D–3-D correspondences [`Self::correspondences`] would give (without de-duplication).
    fn correspondence_count(&self, image: usize) -> usize {
        let mut count = self.visible_points(image);
        for (other, matches) in &self.partners[image] {
            if self.poses[*other].is_none() {
                continue;
            }
            count += matches
                .iter()
                .filter(|&&(own, theirs)| {
                    self.track_of[image]
                        .get(own as usize)
                        .is_some_and(|t| t.is_none())
                        && self.track_of[*other]
                            .get(theirs as usize)
                            .is_some_and(|t| t.is_some_and(|t| self.points[t as usize].is_some()))
                })
                .count();
        }
        count
    }

    /// Full-pose refinement of `image` on the correspondences `inliers` with the points held fixed.
    fn refine_pose(
        &self,
        image: usize,
        pose: Pose,
        points: &[Vector3<f64>],
        keypoints: &[usize],
        inliers: &[usize],
    ) -> Pose {
        let mut problem = BundleProblem {
            rotations: vec![pose.rotation],
            translations: vec![pose.translation],
            intrinsics: self.intrinsics,
            k1: self.k1,
            points: inliers.iter().map(|&k| points[k]).collect(),
            observations: inliers
                .iter()
                .enumerate()
                .map(|(p, &k)| Observation {
                    camera: 0,
                    point: p,
                    pixel: self.images[image].keypoints[keypoints[k]],
                })
                .collect(),
        };
        let options = BundleOptions {
            max_iterations: 10,
            huber_threshold: self.options.huber_threshold,
            refine_focal: false,
            refine_principal_point: false,
            refine_k1: false,
            k1_prior_sigma: f64::INFINITY,
            refine_points: false,
            constant_cameras: Vec::new(),
            function_tolerance: 1e-6,
        };
        bundle_adjust(&mut problem, &options);
        Pose {
            rotation: problem.rotations[0],
            translation: problem.translations[0],
        }
    }

    /// Distinct keypoints of `image` whose correspondence reprojects within the threshold under `pose`.
    fn supported_keypoints(
        &self,
        image: usize,
        pose: &Pose,
        points: &[Vector3<f64>],
        keypoints: &[usize],
    ) -> usize {
        let mut good: Vec<usize> = (0..points.len())
            .filter(|&k| {
                self.pose_error(pose, image, keypoints[k], &points[k])
                    .is_some_and(|e| e <= self.options.max_reprojection_error)
            })
            .map(|k| keypoints[k])
            .collect();
        good.sort_unstable();
        good.dedup();
        good.len()
    }

    /// Registers `image`. Two hypotheses: the averaged rotation with the centre from 2-point RANSAC, and a
    /// full pose from three-point RANSAC ([`pose_from_points`]), which does not trust the averaged rotation
    /// (a block of images can be rotated together when wrong pairs agreed during rotation growth). Each
    /// is refined with the points held fixed; the full pose wins when it explains clearly more keypoints.
    /// The pose needs `min_support` keypoints that reproject within the threshold. Then the correspondences found through partner images join their tracks, the partners' putative
    /// matches consistent with both poses extend or start tracks, and new points are triangulated.
    fn register(&mut self, image: usize, min_support: usize) -> bool {
        let correspondences = self.correspondences(image);
        let min_inliers = self.options.min_registration_inliers;
        if correspondences.len() < min_inliers {
            return false;
        }
        let points: Vec<Vector3<f64>> = correspondences.iter().map(|c| c.0).collect();
        let keypoints: Vec<usize> = correspondences.iter().map(|c| c.1).collect();
        let observations: Vec<[f64; 2]> = keypoints.iter().map(|&kp| self.normalized(image, kp)).collect();
        let focal = self.intrinsics[0];
        let mut best: Option<(Pose, usize)> = None;
        if let Some(rotation) = self.averaged[image] {
            let params = KnownRotationParams {
                max_error_px: 2.0 * self.options.max_reprojection_error,
                focal,
                iterations: 200,
                seed: image as u64,
            };
            if let Some(found) = centre_from_known_rotation(&rotation, &points, &observations, &params)
                && found.inliers.len() >= min_inliers
            {
                let start = Pose {
                    rotation,
                    translation: -(rotation * found.centre),
                };
                let pose = self.refine_pose(image, start, &points, &keypoints, &found.inliers);
                let support = self.supported_keypoints(image, &pose, &points, &keypoints);
                if support >= min_support.max(min_inliers) {
                    best = Some((pose, support));
                }
            }
        }
        let params = PnpParams {
            max_error_px: self.options.max_reprojection_error,
            focal,
            min_iterations: 100,
            max_iterations: 2000,
            confidence: 0.999,
            seed: image as u64 ^ 0x0070_6e70,
        };
        if let Some(found) = pose_from_points(&points, &observations, &params)
            && found.inliers.len() >= 2 * min_inliers
        {
            let start = Pose {
                rotation: found.rotation,
                translation: found.translation,
            };
            let pose = self.refine_pose(image, start, &points, &keypoints, &found.inliers);
            let support = self.supported_keypoints(image, &pose, &points, &keypoints);
            let wins = match best {
                None => support >= min_support.max(2 * min_inliers),
                Some((_, known)) => support > known + (known / 10).max(5),
            };
            if wins {
                best = Some((pose, support));
                self.averaged[image] = Some(pose.rotation);
            }
        }
        let Some((pose, _)) = best else {
            return false;
        };
        self.poses[image] = Some(pose);
        // Correspondences through partners join their tracks: per keypoint the best-fitting track, per
        // track one keypoint.
        let mut attach: Vec<(f64, usize, u32)> = correspondences
            .iter()
            .filter(|c| !c.3)
            .filter_map(|&(p, kp, t, _)| {
                self.observation_error(image, kp, &p)
                    .filter(|&e| e <= self.options.max_reprojection_error)
                    .map(|e| (e, kp, t))
            })
            .collect();
        attach.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut used_tracks = std::collections::HashSet::new();
        for (_, kp, t) in attach {
            if self.track_of[image][kp].is_none() && used_tracks.insert(t) {
                self.add_observation(t, image, kp);
            }
        }
        self.link_partners(image);
        for kp in 0..self.track_of[image].len() {
            if let Some(t) = self.track_of[image][kp]
                && self.points[t as usize].is_none()
            {
                self.points[t as usize] = self.triangulate_track(t as usize);
            }
        }
        true
    }

    /// Registers every image again against the finished structure, its current pose competing as the
    /// known-rotation hypothesis with a fresh full-pose RANSAC: an image registered early with a wrong
    /// pose (while its nearest neighbours were missing) is moved to the pose its neighbours' points
    /// support. Returns how many images turned by more than `max_rotation_residual_deg`.
    fn reregister_all(&mut self) -> usize {
        let mut changed = 0;
        for image in 0..self.poses.len() {
            let Some(old) = self.poses[image] else { continue };
            if image == self.anchor {
                continue;
            }
            let averaged = self.averaged[image];
            self.averaged[image] = Some(old.rotation);
            self.poses[image] = None;
            if !self.register(image, self.options.min_registration_inliers) {
                self.poses[image] = Some(old);
                self.averaged[image] = averaged;
                continue;
            }
            let new = self.poses[image].unwrap_or(old);
            if rotation_angle(&new.rotation, &old.rotation).to_degrees()
                > self.options.max_rotation_residual_deg
            {
                changed += 1;
            }
        }
        changed
    }

    /// Adds keypoint `kp` of `image` to track `t`.
    fn add_observation(&mut self, t: u32, image: usize, kp: usize) {
        let track = &mut self.tracks[t as usize].observations;
        let at = track.partition_point(|o| *o < (image, kp));
        track.insert(at, (image, kp));
        self.track_of[image][kp] = Some(t);
    }

    /// The putative matches of the newly registered `image` with registered partners that agree with both
    /// poses (Sampson distance under `reverify_max_error_px`): a match between two keypoints without
    /// tracks starts a track, a match of a keypoint without a track to a track without that image joins
    /// it (when the track's point, if any, reprojects within the threshold).
    fn link_partners(&mut self, image: usize) {
        let Some(pv) = self.poses[image] else { return };
        let [f, cx, cy] = self.intrinsics;
        let k = [f, f, cx, cy];
        let threshold_sq = self.options.reverify_max_error_px.powi(2);
        let partners = std::mem::take(&mut self.partners[image]);
        for (other, matches) in &partners {
            let Some(pu) = self.poses[*other] else { continue };
            // x_image = R x_other + t.
            let rotation = pv.rotation * pu.rotation.transpose();
            let Some(translation) = (pv.translation - rotation * pu.translation).try_normalize(1e-12) else {
                continue;
            };
            let fundamental = fundamental_from_essential(&essential_from_pose(&rotation, &translation), k, k);
            for &(own, theirs) in matches {
                let (own, theirs) = (own as usize, theirs as usize);
                let (Some(&a), Some(&b)) = (
                    self.images[*other].keypoints.get(theirs),
                    self.images[image].keypoints.get(own),
                ) else {
                    continue;
                };
                let (a, b) = (Vector2::new(a[0], a[1]), Vector2::new(b[0], b[1]));
                if sampson_error_sq(&fundamental, &a, &b) >= threshold_sq {
                    continue;
                }
                match (self.track_of[*other][theirs], self.track_of[image][own]) {
                    (None, None) => {
                        let t = self.tracks.len() as u32;
                        let mut observations = vec![(*other, theirs), (image, own)];
                        observations.sort_unstable();
                        self.tracks.push(Track { observations });
                        self.points.push(None);
                        self.track_of[*other][theirs] = Some(t);
                        self.track_of[image][own] = Some(t);
                    }
                    (Some(t), None) => self.try_join(t, image, own),
                    (None, Some(t)) => self.try_join(t, *other, theirs),
                    _ => {}
                }
            }
        }
        self.partners[image] = partners;
    }

    /// Adds keypoint `kp` of `image` to track `t` when the track has no observation in that image and its
    /// point, if triangulated, reprojects there within the threshold.
    fn try_join(&mut self, t: u32, image: usize, kp: usize) {
        if self.tracks[t as usize].observations.iter().any(|o| o.0 == image) {
            return;
        }
        if let Some(p) = self.points[t as usize]
            && self
                .observation_error(image, kp, &p)
                .is_none_or(|e| e > self.options.max_reprojection_error)
        {
            return;
        }
        self.add_observation(t, image, kp);
    }

    /// Triangulates every track that has no point yet.
    fn retriangulate(&mut self) {
        for t in 0..self.tracks.len() {
            if self.points[t].is_none() {
                self.points[t] = self.triangulate_track(t);
            }
        }
    }

    /// The observations of point `t` that currently reproject within the threshold.
    fn good_observations(&self, t: usize) -> Vec<(usize, usize)> {
        let Some(p) = self.points[t] else {
            return Vec::new();
        };
        self.tracks[t]
            .observations
            .iter()
            .copied()
            .filter(|&(im, kp)| {
                self.observation_error(im, kp, &p)
                    .is_some_and(|e| e <= self.options.max_reprojection_error)
            })
            .collect()
    }

    fn bundle(&mut self, iterations: usize, refine_focal: bool) {
        self.bundle_inner(iterations, refine_focal && self.options.refine_focal, false);
    }

    fn bundle_with_principal_point(&mut self, iterations: usize) {
        self.bundle_inner(iterations, self.options.refine_focal, true);
    }

    /// Global bundle adjustment over the registered images and the points with two or more good
    /// observations; afterwards points that lost support (outliers, too small an angle) are removed.
    fn bundle_inner(&mut self, iterations: usize, refine_focal: bool, refine_principal_point: bool) {
        let registered: Vec<usize> = (0..self.poses.len())
            .filter(|&i| self.poses[i].is_some())
            .collect();
        let mut camera_index = vec![usize::MAX; self.poses.len()];
        for (k, &i) in registered.iter().enumerate() {
            camera_index[i] = k;
        }
        let mut point_tracks = Vec::new();
        let mut points = Vec::new();
        let mut observations = Vec::new();
        for t in 0..self.tracks.len() {
            let good = self.good_observations(t);
            if good.len() < 2 {
                self.points[t] = None;
                continue;
            }
            let p = points.len();
            points.push(self.points[t].unwrap());
            point_tracks.push(t);
            for (im, kp) in good {
                observations.push(Observation {
                    camera: camera_index[im],
                    point: p,
                    pixel: self.images[im].keypoints[kp],
                });
            }
        }
        let mut problem = BundleProblem {
            rotations: registered
                .iter()
                .map(|&i| self.poses[i].unwrap().rotation)
                .collect(),
            translations: registered
                .iter()
                .map(|&i| self.poses[i].unwrap().translation)
                .collect(),
            intrinsics: self.intrinsics,
            k1: self.k1,
            points,
            observations,
        };
        let refine_k1 = refine_focal
            && self
                .options
                .refine_k1_from_images
                .is_some_and(|from| registered.len() >= from);
        let constant: Vec<bool> = registered.iter().map(|&i| i == self.anchor).collect();
        let options = BundleOptions {
            max_iterations: iterations,
            huber_threshold: self.options.huber_threshold,
            refine_focal,
            refine_principal_point,
            refine_k1,
            k1_prior_sigma: crate::geometry::bundle::DEFAULT_K1_PRIOR_SIGMA,
            refine_points: true,
            constant_cameras: constant,
            function_tolerance: 1e-5,
        };
        bundle_adjust(&mut problem, &options);
        // Keep the focal length physical even if a degenerate configuration pulls it away.
        if problem.intrinsics[0] > 0.0 && problem.intrinsics[0].is_finite() {
            self.intrinsics = problem.intrinsics;
        }
        if problem.k1.is_finite() && problem.k1.abs() <= MAX_K1 {
            self.k1 = problem.k1;
        }
        for (k, &i) in registered.iter().enumerate() {
            self.poses[i] = Some(Pose {
                rotation: problem.rotations[k],
                translation: problem.translations[k],
            });
        }
        let min_angle = self.options.min_triangulation_angle_deg.to_radians();
        for (p, &t) in point_tracks.iter().enumerate() {
            self.points[t] = Some(problem.points[p]);
            let good = self.good_observations(t);
            let centres: Vec<Vector3<f64>> = good
                .iter()
                .map(|&(im, _)| self.poses[im].unwrap().centre())
                .collect();
            if good.len() < 2 || max_triangulation_angle(&problem.points[p], &centres) < min_angle {
                self.points[t] = None;
            }
        }
    }

    fn finish(self, width: u32, height: u32) -> Reconstruction {
        let mut points = Vec::new();
        let mut error_sum = 0.0;
        let mut error_count = 0usize;
        for t in 0..self.tracks.len() {
            let Some(position) = self.points[t] else { continue };
            let good = self.good_observations(t);
            if good.len() < 2 {
                continue;
            }
            let errors: Vec<f64> = good
                .iter()
                .filter_map(|&(im, kp)| self.observation_error(im, kp, &position))
                .collect();
            error_sum += errors.iter().sum::<f64>();
            error_count += errors.len();
            let mut color = [0u32; 3];
            for &(im, kp) in &good {
                let c = self.images[im].colors.get(kp).copied().unwrap_or([128, 128, 128]);
                for ch in 0..3 {
                    color[ch] += c[ch] as u32;
                }
            }
            let count = good.len() as u32;
            points.push(SparsePoint {
                position,
                color: color.map(|c| (c / count) as u8),
                error: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
                pixels: good
                    .iter()
                    .map(|&(im, kp)| self.images[im].keypoints[kp])
                    .collect(),
                track: good,
            });
        }
        Reconstruction {
            names: self.images.iter().map(|im| im.name.clone()).collect(),
            width,
            height,
            intrinsics: self.intrinsics,
            k1: self.k1,
            poses: self.poses,
            points,
            mean_reprojection_error: if error_count == 0 {
                0.0
            } else {
                error_sum / error_count as f64
            },
            unregistered_reasons: vec![None; self.images.len()],
            graph: GraphStats::default(),
            report: None,
        }
    }
}
