//! Loop closure over a capture reconstructed in sessions (feature initializer).
//!
//! Sessions only match images that share a session. When the capture order is not the spatial order
//! (NeRF-synthetic lego's 100 views in name order are scattered over the hemisphere), a session of 30
//! views is too sparse to be one consistent piece: on lego the pairs of the sessions alone leave four
//! images with no verified pair, and the single run's engine on exactly those pairs puts 17 views in a
//! wrongly rotated block (AUC@30 0.647). Like the loop-closure step of a SLAM system, this stage finds, for
//! every image, its best partners outside its sessions (quick matches scored over every such pair, as the
//! single run scores its pairs), verifies them, and solves the cameras once more over the whole view graph
//! (the sessions' verified pairs and the loop closures) with the single run's engine. Its result replaces
//! the joined sessions when it registers at least as many images.
//!
//! It holds every image's features until the end, as the single run does, so it runs only on captures of
//! at most [`MAX_LOOP_CLOSURE_IMAGES`] images; longer captures keep the session memory bound and go
//! without it.

use std::ops::Range;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::ProgressBar;

use crate::features::matching::PairMatches;
use crate::features::{Features, best_partners};
use crate::sfm::late_registration::place_left_out;
use crate::sfm::pipeline::{
    detect_all, estimate_cameras_from_features, observations_of, verify_pairs_keeping_matches,
};
use crate::sfm::reconstruct_with_candidates;
use crate::sfm::{Reconstruction, SfmOptions, VerifiedPair};

/// Captures of at most this many images get the loop closure (it scores every pair across sessions and
/// holds every image's features: about 0.3 MB per image with SIFT).
pub const MAX_LOOP_CLOSURE_IMAGES: usize = 200;
/// Partners per image, outside its sessions, that the loop closure matches and verifies.
pub const LOOP_CLOSURE_PARTNERS: usize = 10;

/// What the loop closure did.
#[derive(Clone, Debug)]
pub struct LoopClosureSummary {
    /// Image pairs that share no session, scored by quick matches.
    pub scored_pairs: usize,
    /// Of them, the best partners of each image, matched in full.
    pub matched_pairs: usize,
    /// Of those, the pairs with a verified two-view geometry.
    pub verified_pairs: usize,
    /// Verified pairs of the whole view graph (sessions and loop closures).
    pub view_graph_pairs: usize,
    /// Images the joined sessions registered.
    pub session_registered: usize,
    /// Images the solve over the whole view graph registered (0 when it failed, see `failure`).
    pub whole_set_registered: usize,
    /// Whether the whole-set solve replaced the joined sessions.
    pub accepted: bool,
    /// Why the whole-set solve gave no cameras, when it did not.
    pub failure: Option<String>,
    pub seconds: f64,
}

/// The view graph of a capture that its sessions build: every image's features and the pairs the
/// sessions verified, in capture-order image indices.
pub(crate) struct CaptureGraph {
    options: SfmOptions,
    sessions: Vec<Range<usize>>,
    features: Vec<Option<Features>>,
    verified: Vec<VerifiedPair>,
    candidates: Vec<PairMatches>,
    /// End of the images the sessions estimated so far. Sessions are consecutive ranges, so a pair whose
    /// later image lies before it was already matched by the previous session.
    covered_end: usize,
}

impl CaptureGraph {
    pub(crate) fn new(images: usize, sessions: Vec<Range<usize>>, options: SfmOptions) -> CaptureGraph {
        CaptureGraph {
            options: SfmOptions {
                progress: false,
                ..options
            },
            sessions,
            features: vec![None; images],
            verified: Vec::new(),
            candidates: Vec::new(),
            covered_end: 0,
        }
    }

    /// The cameras of the session `range` of `images` (the whole capture, in order), from features
    /// detected once per image; its verified pairs and putative matches join the capture's view graph.
    pub(crate) fn estimate_session(
        &mut self,
        images: &[PathBuf],
        range: Range<usize>,
    ) -> Result<Reconstruction> {
        let missing: Vec<usize> = range.clone().filter(|&i| self.features[i].is_none()).collect();
        let paths: Vec<PathBuf> = missing.iter().map(|&i| images[i].clone()).collect();
        for (i, f) in missing
            .into_iter()
            .zip(detect_all(&paths, &self.options.features, false)?)
        {
            self.features[i] = Some(f);
        }
        let features: Vec<Features> = range.clone().filter_map(|i| self.features[i].clone()).collect();
        let estimate = estimate_cameras_from_features(&images[range.clone()], &features, &self.options)?;
        let (offset, covered) = (range.start, self.covered_end);
        let new = |i: usize, j: usize| i.max(j) + offset >= covered;
        self.verified.extend(
            estimate
                .verified
                .into_iter()
                .filter(|p| new(p.i, p.j))
                .map(|mut p| {
                    p.i += offset;
                    p.j += offset;
                    p
                }),
        );
        self.candidates.extend(
            estimate
                .candidates
                .into_iter()
                .filter(|(i, j, _)| new(*i, *j))
                .map(|(i, j, m)| (i + offset, j + offset, m)),
        );
        self.covered_end = self.covered_end.max(range.end);
        Ok(estimate.reconstruction)
    }

    /// Matches every image with its [`LOOP_CLOSURE_PARTNERS`] best partners outside its sessions and
    /// solves the whole view graph; the result replaces `map` (the joined sessions, in the order of
    /// `images`) when it registers at least as many images.
    pub(crate) fn close_loops(
        self,
        images: &[PathBuf],
        map: &mut Reconstruction,
    ) -> Result<LoopClosureSummary> {
        let start = Instant::now();
        let n = images.len();
        let features: Vec<Features> = self
            .features
            .into_iter()
            .zip(images)
            .map(|(f, path)| f.with_context(|| format!("{} is in no session", path.display())))
            .collect::<Result<_>>()?;
        let sessions = &self.sessions;
        let cross: Vec<(usize, usize)> = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .filter(|&(i, j)| !sessions.iter().any(|r| r.contains(&i) && r.contains(&j)))
            .collect();
        let mut pairs = best_partners(
            n,
            &cross,
            &features,
            &self.options.matching,
            LOOP_CLOSURE_PARTNERS,
            1,
        );
        pairs.sort_unstable();
        pairs.dedup();
        // The sessions' refined focal (each session self-calibrates when EXIF has none), unless given.
        let focal = self.options.focal.unwrap_or(map.intrinsics[0]);
        let (loop_verified, loop_candidates) = verify_pairs_keeping_matches(
            &features,
            &pairs,
            focal,
            &self.options.matching,
            &self.options.ransac,
            self.options.mapper.min_reverified_inliers,
            false,
        );
        let verified_pairs = loop_verified.len();
        let mut verified = self.verified;
        verified.extend(loop_verified);
        let mut candidates = self.candidates;
        candidates.extend(loop_candidates);
        let observations = observations_of(images, &features);
        let session_registered = map.registered();
        let solved = reconstruct_with_candidates(
            &observations,
            &verified,
            &candidates,
            focal,
            &self.options.mapper,
            &ProgressBar::hidden(),
        )
        .map(|mut whole| {
            place_left_out(&mut whole, images, &features, &self.options);
            whole
        });
        drop(features);
        let (whole_set_registered, accepted, failure) = match solved {
            Ok(whole) => {
                let registered = whole.registered();
                let accepted = registered >= session_registered;
                if accepted {
                    *map = whole;
                }
                (registered, accepted, None)
            }
            Err(e) => (0, false, Some(format!("{e:#}"))),
        };
        Ok(LoopClosureSummary {
            scored_pairs: cross.len(),
            matched_pairs: pairs.len(),
            verified_pairs,
            view_graph_pairs: verified.len(),
            session_registered,
            whole_set_registered,
            accepted,
            failure,
            seconds: start.elapsed().as_secs_f64(),
        })
    }
}
