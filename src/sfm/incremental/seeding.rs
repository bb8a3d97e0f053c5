//! Stage 4 of the mapper: the first cameras, all at once by global positioning ([`global_positions`])
//! when asked, else the best initial pair.

use anyhow::{Result, bail};
use indicatif::ProgressBar;
use nalgebra::{Matrix3, Vector3};

use super::mapper::Mapper;
use crate::geometry::Pose;
use crate::geometry::positioning::{Bearing, PositioningParams, global_positions};
use crate::sfm::VerifiedPair;

impl Mapper<'_> {
    /// Places the first cameras: every image by global positioning when the options ask for it and it
    /// succeeds, else the first of the ten best-scoring `consistent` pairs that initialises. Errors when
    /// neither places anything.
    pub(super) fn seed(&mut self, consistent: &[VerifiedPair], progress: &ProgressBar) -> Result<()> {
        let mut seeds: Vec<&VerifiedPair> = consistent.iter().collect();
        seeds.sort_by(|a, b| seed_score(b).total_cmp(&seed_score(a)));
        let mut seeded = self.options.global_positioning && self.place_globally();
        if seeded {
            progress.inc(self.registered() as u64);
        }
        for seed in seeds.iter().take(if seeded { 0 } else { 10 }) {
            if self.initialize(seed) {
                seeded = true;
                self.link_partners(seed.j);
                self.retriangulate();
                break;
            }
            self.reset();
        }
        if !seeded {
            bail!("could not find an initial image pair with enough parallax and triangulated points");
        }
        progress.inc(2);
        Ok(())
    }

    /// Places the two images of `seed` with their averaged rotations, the first at the origin and the
    /// second along the baseline that best satisfies the epipolar constraints, then triangulates and
    /// bundle-adjusts them. `false` when too few points triangulate.
    pub(super) fn initialize(&mut self, seed: &VerifiedPair) -> bool {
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
    pub(super) fn place_globally(&mut self) -> bool {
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
}

/// Prefers pairs with many inliers and a parallax of a few degrees (a stable initial triangulation).
fn seed_score(p: &VerifiedPair) -> f64 {
    let angle = p.median_triangulation_angle_deg;
    let parallax = if angle < 1.0 { 0.0 } else { (angle / 5.0).min(1.0) };
    p.matches.len() as f64 * parallax
}
