//! Overlapping sessions for long and large captures, [`reconstruct_in_sessions`]: order the images
//! ([`super::order_images`]), split them into overlapping sessions ([`super::split_sessions`]), estimate
//! each session's cameras with the chosen [`Initializer`] (the code the single run uses), join each
//! session to the growing map by Sim(3) on the shared cameras ([`super::join_session`]; a session that
//! cannot be joined is left out and reported), optimise the pose graph over all sessions
//! ([`super::optimise_sessions`], first camera fixed), merge the sessions' points, close loops across
//! sessions and solve the whole view graph again (feature initializer, [`super::loop_closure`]),
//! bundle-adjust the merged tracks over the whole set ([`crate::sfm::whole_set_bundle`]) and run the
//! global alignment over the whole set ([`crate::sfm::alignment`]). A session keeps only its cameras and
//! points once it is done; its images and features are dropped with the session's reconstruction
//! (except for the loop closure, which keeps every image's features). Streaming a capture through a
//! sliding window is [`super::stream_capture`].
//!
//! The global alignment's cameras are kept only when they lower the median epipolar error of the matches
//! ([`crate::sfm::alignment::align_checked`]).
//!
//! Merging points: the same image gets the same keypoints in every session (detection is
//! deterministic), so two session points that share an `(image, keypoint)` observation are the same scene
//! point; they are fused into one track. Every merged track is then re-triangulated from the final cameras
//! (and dropped when it fails the reprojection and angle checks of the single run's triangulation). Points
//! without tracks (VGGT's unprojected depth) are moved by their session's Sim(3) into the common frame.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use nalgebra::Vector3;

use super::loop_closure::{CaptureGraph, LoopClosureSummary, MAX_LOOP_CLOSURE_IMAGES};
use super::pose_graph::{PoseGraphReport, Session, SessionGraphParams, optimise_sessions};
use super::{JoinParams, Similarity3, join_session, order_images, split_sessions};
use crate::align::AlignMode;
use crate::geometry::Pose;
use crate::sfm::alignment::{GlobalAlignmentSummary, align_checked, retriangulate};
use crate::sfm::pipeline::stage_bar;
use crate::sfm::whole_set_bundle::{BundleSummary, bundle_whole_set};
use crate::sfm::{GraphStats, Initializer, Reconstruction, SparsePoint};

/// Session size and overlap from the flags: both given are checked; with only the size, the overlap is a
/// third of it (at least 3); with only the overlap, the size is as many images as `budget_bytes` holds at
/// `bytes_per_image` each, but at least three times the overlap.
pub fn session_layout(
    size: Option<usize>,
    overlap: Option<usize>,
    bytes_per_image: u64,
    budget_bytes: u64,
) -> Result<(usize, usize)> {
    let (size, overlap) = match (size, overlap) {
        (Some(size), Some(overlap)) => (size, overlap),
        (Some(size), None) => (size, (size / 3).max(3)),
        (None, Some(overlap)) => {
            let fits = (budget_bytes / bytes_per_image.max(1)) as usize;
            (fits.max(3 * overlap).max(overlap + 1), overlap)
        }
        (None, None) => bail!("sessions need --session-size N or --session-overlap K"),
    };
    ensure!(
        size >= 4,
        "--session-size {size} is too small: a session needs at least 4 images (3 shared with the \
         previous session and 1 new)"
    );
    ensure!(
        overlap >= 3,
        "--session-overlap {overlap} is too small: joining sessions needs at least 3 shared images"
    );
    ensure!(
        overlap < size,
        "--session-overlap {overlap} must be smaller than --session-size {size}"
    );
    Ok((size, overlap))
}

/// Settings of [`reconstruct_in_sessions`].
#[derive(Clone, Debug)]
pub struct SessionOptions {
    pub size: usize,
    pub overlap: usize,
    /// Bundle-adjust the merged tracks over the whole set after the pose graph (skipped above
    /// [`crate::sfm::whole_set_bundle::MAX_BUNDLE_CAMERAS`] registered images: its reduced camera system is dense).
    pub bundle_adjustment: bool,
    /// Run the global alignment ([`crate::align`]) over the whole set at the end.
    pub global_alignment: bool,
    /// Match images across sessions and solve the whole view graph ([`super::loop_closure`]; feature
    /// initializer, up to [`MAX_LOOP_CLOSURE_IMAGES`] images).
    pub loop_closure: bool,
    pub progress: bool,
}

/// The merged result of a session run.
#[derive(Clone, Debug)]
pub struct SessionRun {
    /// All images in capture order (names, poses, points' tracks index this order).
    pub reconstruction: Reconstruction,
    /// The image files in the same order.
    pub images: Vec<PathBuf>,
    /// Whether the order came from EXIF capture times (else file names).
    pub ordered_by_time: bool,
    /// Each session's images, as a range of `images`.
    pub sessions: Vec<Range<usize>>,
    /// Sessions that could not be joined to the map (or registered nothing), with the reason; their
    /// cameras and points are left out.
    pub skipped_sessions: Vec<(usize, String)>,
    /// Per joined session after the first: RMS distance (map units) of the shared centres after its join.
    pub join_rms: Vec<f64>,
    /// The pose-graph optimisation (`None` with a single session).
    pub pose_graph: Option<PoseGraphReport>,
    /// The loop closure (`None` when off, with VGGT, or above [`MAX_LOOP_CLOSURE_IMAGES`] images).
    pub loop_closure: Option<LoopClosureSummary>,
    /// The bundle adjustment over the whole set (`None` when off, skipped or without tracks).
    pub bundle: Option<BundleSummary>,
    /// The global alignment (`None` when it was off or had no usable pairs).
    pub alignment: Option<GlobalAlignmentSummary>,
    /// Merged points dropped by the re-triangulations from the refined cameras.
    pub dropped_points: usize,
}

/// One finished session: only what the merge needs (global image indices).
struct SessionPiece {
    registered: Vec<usize>,
    poses: Vec<Pose>,
    points: Vec<SparsePoint>,
    intrinsics: [f64; 3],
    k1: f64,
    unregistered: Vec<(usize, String)>,
}

pub(super) fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// Cameras and points of `images` reconstructed in overlapping sessions and merged (see the module
/// documentation). Images that no session registers are listed, with the reason, in the result's
/// `unregistered_reasons`.
pub fn reconstruct_in_sessions(
    images: &[PathBuf],
    init: &Initializer,
    options: &SessionOptions,
) -> Result<SessionRun> {
    let (ordered, ordered_by_time) = order_images(images);
    let ranges = split_sessions(ordered.len(), options.size, options.overlap)?;
    let bar = stage_bar(options.progress, ranges.len() as u64, "sessions");
    let mut pieces = Vec::with_capacity(ranges.len());
    let mut size: Option<(u32, u32)> = None;
    let mut capture_graph = match init.sfm_options(false) {
        // One session already matched every pair it holds: nothing lies across sessions.
        Some(sfm) if options.loop_closure && ranges.len() > 1 && ordered.len() <= MAX_LOOP_CLOSURE_IMAGES => {
            Some(CaptureGraph::new(ordered.len(), ranges.clone(), sfm))
        }
        _ => None,
    };
    // The alignment over the whole set replaces the feature pieces' own; VGGT's depth points have no
    // tracks for it, so VGGT pieces keep theirs.
    let piece_init = match init {
        Initializer::Features { .. } if options.global_alignment => init.with_align(AlignMode::Off),
        _ => init.clone(),
    };
    for (k, range) in ranges.iter().enumerate() {
        let files = &ordered[range.clone()];
        bar.set_message(format!(
            "{} … {}",
            file_name(&files[0]),
            file_name(&files[files.len() - 1])
        ));
        let r = match capture_graph.as_mut() {
            Some(graph) => graph.estimate_session(&ordered, range.clone()),
            None => piece_init.estimate(files, false),
        }
        .with_context(|| {
            format!(
                "session {k} (images {} … {})",
                file_name(&files[0]),
                file_name(&files[files.len() - 1])
            )
        })?;
        match size {
            None => size = Some((r.width, r.height)),
            Some((w, h)) => ensure!(
                (w, h) == (r.width, r.height),
                "all images must have the same size: the first session has {w}×{h}, session {k} ({}) has {}×{}",
                file_name(&files[0]),
                r.width,
                r.height
            ),
        }
        let piece = session_piece(r, range.start, MAX_UNTRACKED_POINTS / ranges.len());
        let unregistered: Vec<String> = piece
            .unregistered
            .iter()
            .map(|(i, why)| format!("{} ({why})", file_name(&ordered[*i])))
            .collect();
        if options.progress {
            // `println` of a bar is silent when stderr is not a terminal; the session lines are wanted.
            bar.suspend(|| {
                crate::errln!(
                    "session {k}: {}/{} images registered, {} points{}",
                    piece.registered.len(),
                    range.len(),
                    piece.points.len(),
                    if unregistered.is_empty() {
                        String::new()
                    } else {
                        format!("; not registered: {}", unregistered.join(", "))
                    }
                )
            });
        }
        pieces.push(piece);
        bar.inc(1);
    }
    bar.finish();
    let (width, height) = size.context("no sessions")?;

    let graph_bar = stage_bar(options.progress, 2, "pose graph");
    // Join each session to the growing map on the registered cameras it shares with it (as
    // `chain_sessions`, but a session that cannot be joined is left out and reported, not fatal).
    let n = ordered.len();
    let mut placed: Vec<Option<Pose>> = vec![None; n];
    let mut joined: Vec<(usize, Similarity3)> = Vec::new();
    let mut join_rms = Vec::new();
    let mut skipped_sessions = Vec::new();
    for (k, piece) in pieces.iter().enumerate() {
        let transform = if joined.is_empty() {
            if piece.registered.is_empty() {
                skipped_sessions.push((k, "no image registered".to_string()));
                continue;
            }
            Similarity3::identity()
        } else {
            let (map, local): (Vec<Pose>, Vec<Pose>) = piece
                .registered
                .iter()
                .zip(&piece.poses)
                .filter_map(|(&i, p)| placed[i].map(|m| (m, *p)))
                .unzip();
            match join_session(&map, &local, &JoinParams::default()) {
                Ok(join) => {
                    join_rms.push(join.rms_centre_error);
                    join.transform
                }
                Err(e) => {
                    skipped_sessions.push((k, format!("{e:#}")));
                    continue;
                }
            }
        };
        for (&i, p) in piece.registered.iter().zip(&piece.poses) {
            placed[i].get_or_insert_with(|| p.transformed(&transform));
        }
        joined.push((k, transform));
    }
    ensure!(!joined.is_empty(), "no session registered any image");
    if options.progress {
        for (k, why) in &skipped_sessions {
            graph_bar.suspend(|| crate::errln!("session {k} left out: {why}"));
        }
    }
    graph_bar.inc(1);
    let (world, pose_graph): (Vec<Option<Pose>>, Option<PoseGraphReport>) = if joined.len() == 1 {
        (placed, None)
    } else {
        let sessions: Vec<Session> = joined
            .iter()
            .map(|&(k, _)| Session {
                images: pieces[k].registered.clone(),
                poses: pieces[k].poses.clone(),
            })
            .collect();
        let transforms: Vec<Similarity3> = joined.iter().map(|j| j.1).collect();
        let result = optimise_sessions(&sessions, &transforms, &SessionGraphParams::default())
            .context("pose-graph optimisation over the sessions")?;
        let mut world = result.poses;
        world.resize(n, None);
        (world, Some(result.report))
    };
    graph_bar.inc(1);
    graph_bar.finish();

    // Each session's points into the common frame by the Sim(3) of its cameras onto their final poses.
    let mut merger = PointMerger::default();
    let mut intrinsics = [0.0; 3];
    let mut k1 = 0.0;
    let total_registered: usize = joined.iter().map(|&(k, _)| pieces[k].registered.len()).sum();
    for &(k, chained) in &joined {
        let piece = &pieces[k];
        let (map, local): (Vec<Pose>, Vec<Pose>) = piece
            .registered
            .iter()
            .zip(&piece.poses)
            .filter_map(|(&i, p)| world[i].map(|w| (w, *p)))
            .unzip();
        let transform = join_session(&map, &local, &JoinParams::default())
            .map(|j| j.transform)
            .unwrap_or(chained);
        for point in &piece.points {
            merger.add(point, &transform);
        }
        let weight = piece.registered.len() as f64 / total_registered as f64;
        for (a, b) in intrinsics.iter_mut().zip(piece.intrinsics) {
            *a += weight * b;
        }
        k1 += weight * piece.k1;
    }
    let mut unregistered_reasons: Vec<Option<String>> = vec![None; n];
    for (k, piece) in pieces.iter().enumerate() {
        for (i, why) in &piece.unregistered {
            if world[*i].is_none() {
                unregistered_reasons[*i] = Some(format!("session {k}: {why}"));
            }
        }
    }
    for (k, why) in &skipped_sessions {
        for &i in &pieces[*k].registered {
            if world[i].is_none() {
                unregistered_reasons[i] = Some(format!("session {k} was left out: {why}"));
            }
        }
    }
    let mut reconstruction = Reconstruction {
        names: ordered.iter().map(|p| file_name(p)).collect(),
        width,
        height,
        intrinsics,
        k1,
        poses: world,
        points: merger.finish(),
        mean_reprojection_error: f64::NAN,
        unregistered_reasons,
        graph: GraphStats::default(),
        report: None,
    };
    drop(pieces);
    let loop_closure = match capture_graph {
        Some(graph) => {
            let bar = stage_bar(options.progress, 1, "loop closure");
            let summary = graph.close_loops(&ordered, &mut reconstruction)?;
            bar.inc(1);
            bar.finish();
            Some(summary)
        }
        None => None,
    };

    let merged_points = reconstruction.points.len();
    retriangulate(&mut reconstruction);
    let bundle = if options.bundle_adjustment {
        let bar = stage_bar(options.progress, 1, "bundle");
        let report = bundle_whole_set(&mut reconstruction);
        if report.is_some() {
            retriangulate(&mut reconstruction);
        }
        bar.inc(1);
        bar.finish();
        report
    } else {
        None
    };
    let alignment = if options.global_alignment {
        let bar = stage_bar(options.progress, 1, "alignment");
        let summary = align_checked(&mut reconstruction);
        bar.inc(1);
        bar.finish();
        summary
    } else {
        None
    };
    let dropped_points = merged_points - reconstruction.points.len();
    Ok(SessionRun {
        reconstruction,
        images: ordered,
        ordered_by_time,
        sessions: ranges,
        skipped_sessions,
        join_rms,
        pose_graph,
        loop_closure,
        bundle,
        alignment,
        dropped_points,
    })
}

/// At most this many points without tracks (VGGT's depth) over all sessions, as the single VGGT run keeps.
const MAX_UNTRACKED_POINTS: usize = 500_000;

/// The session's registered cameras and points with image indices shifted by `offset`; points without
/// tracks are subsampled evenly to at most `max_untracked`.
fn session_piece(r: Reconstruction, offset: usize, max_untracked: usize) -> SessionPiece {
    let mut registered = Vec::new();
    let mut poses = Vec::new();
    let mut unregistered = Vec::new();
    for (i, pose) in r.poses.iter().enumerate() {
        match pose {
            Some(p) => {
                registered.push(offset + i);
                poses.push(*p);
            }
            None => unregistered.push((
                offset + i,
                r.unregistered_reasons[i]
                    .clone()
                    .unwrap_or_else(|| "not registered".into()),
            )),
        }
    }
    let untracked = r.points.iter().filter(|p| p.track.is_empty()).count();
    let step = (untracked as f64 / max_untracked.max(1) as f64).max(1.0);
    let mut seen = 0usize;
    let mut next = 0.0f64;
    let points = r
        .points
        .into_iter()
        .filter(|p| {
            if !p.track.is_empty() {
                return true;
            }
            seen += 1;
            if (seen - 1) as f64 >= next {
                next += step;
                true
            } else {
                false
            }
        })
        .map(|mut p| {
            for o in &mut p.track {
                o.0 += offset;
            }
            p
        })
        .collect();
    SessionPiece {
        registered,
        poses,
        points,
        intrinsics: r.intrinsics,
        k1: r.k1,
        unregistered,
    }
}

/// Fuses points of several sessions that share an `(image, keypoint)` observation.
#[derive(Default)]
struct PointMerger {
    points: Vec<SparsePoint>,
    /// Sum of the positions fused into each point and their number.
    sums: Vec<(Vector3<f64>, usize)>,
    owner: HashMap<(usize, usize), usize>,
}

impl PointMerger {
    fn add(&mut self, point: &SparsePoint, transform: &Similarity3) {
        let position = transform.transform_point(&point.position);
        let existing = point.track.iter().find_map(|o| self.owner.get(o).copied());
        let id = match existing {
            Some(id) => {
                self.sums[id].0 += position;
                self.sums[id].1 += 1;
                id
            }
            None => {
                self.points.push(SparsePoint {
                    position,
                    color: point.color,
                    error: point.error,
                    track: Vec::with_capacity(point.track.len()),
                    pixels: Vec::with_capacity(point.pixels.len()),
                });
                self.sums.push((position, 1));
                self.points.len() - 1
            }
        };
        let merged = &mut self.points[id];
        for (&(image, keypoint), &pixel) in point.track.iter().zip(&point.pixels) {
            // One observation per image and track; a keypoint belongs to one point.
            if merged.track.iter().any(|o| o.0 == image) || self.owner.contains_key(&(image, keypoint)) {
                continue;
            }
            merged.track.push((image, keypoint));
            merged.pixels.push(pixel);
            self.owner.insert((image, keypoint), id);
        }
    }

    fn finish(mut self) -> Vec<SparsePoint> {
        for (p, (sum, count)) in self.points.iter_mut().zip(&self.sums) {
            p.position = sum / *count as f64;
        }
        self.points
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(x: f64, track: &[(usize, usize)]) -> SparsePoint {
        SparsePoint {
            position: Vector3::new(x, 0.0, 0.0),
            color: [1, 2, 3],
            error: 0.0,
            track: track.to_vec(),
            pixels: track.iter().map(|&(i, k)| [i as f64, k as f64]).collect(),
        }
    }

    #[test]
    fn points_sharing_an_observation_are_fused() {
        let mut merger = PointMerger::default();
        let shift = Similarity3 {
            translation: Vector3::new(1.0, 0.0, 0.0),
            ..Similarity3::identity()
        };
        merger.add(&point(1.0, &[(0, 5), (1, 7)]), &Similarity3::identity());
        // Same scene point seen again by a later session (shares (1, 7)), plus a new observation and a
        // conflicting keypoint in image 0, which must not enter the track.
        merger.add(&point(2.0, &[(1, 7), (2, 9), (0, 6)]), &shift);
        merger.add(&point(10.0, &[(3, 1), (4, 1)]), &Similarity3::identity());
        let points = merger.finish();
        assert_eq!(points.len(), 2);
        assert_eq!(points[0].track, vec![(0, 5), (1, 7), (2, 9)]);
        assert_eq!(points[0].pixels, vec![[0.0, 5.0], [1.0, 7.0], [2.0, 9.0]]);
        assert!(
            (points[0].position.x - 2.0).abs() < 1e-12,
            "{}",
            points[0].position
        );
        assert_eq!(points[1].track.len(), 2);
    }

    #[test]
    fn session_pieces_shift_indices_and_thin_untracked_points() {
        let mut points: Vec<SparsePoint> = (0..100).map(|k| point(k as f64, &[])).collect();
        points.push(point(-1.0, &[(0, 1), (1, 2)]));
        let pose = Pose {
            rotation: nalgebra::Matrix3::identity(),
            translation: Vector3::zeros(),
        };
        let r = Reconstruction {
            names: vec!["a".into(), "b".into(), "c".into()],
            width: 4,
            height: 4,
            intrinsics: [4.0, 2.0, 2.0],
            k1: 0.0,
            poses: vec![Some(pose), None, Some(pose)],
            points,
            mean_reprojection_error: 0.5,
            unregistered_reasons: vec![None, Some("why".into()), None],
            graph: GraphStats::default(),
            report: None,
        };
        let piece = session_piece(r, 10, 25);
        assert_eq!(piece.registered, vec![10, 12]);
        assert_eq!(piece.unregistered, vec![(11, "why".to_string())]);
        let untracked = piece.points.iter().filter(|p| p.track.is_empty()).count();
        assert_eq!(untracked, 25);
        let tracked: Vec<_> = piece.points.iter().filter(|p| !p.track.is_empty()).collect();
        assert_eq!(tracked.len(), 1);
        assert_eq!(tracked[0].track, vec![(10, 1), (11, 2)]);
    }
}
