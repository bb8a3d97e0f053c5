//! `nvs poses FOLDER --out DIR`: cameras without COLMAP, in one piece, in overlapping sessions, or
//! streamed through a sliding window; optionally brought to a reference's metric frame
//! ([`crate::sessions::capture`], [`crate::sessions::reference`]).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};

use crate::sessions::capture::{SessionOptions, reconstruct_in_sessions, session_layout};
use crate::sessions::reference::{align_to_reference, check_reference_files};
use crate::sessions::stream_capture::reconstruct_streaming;
use crate::sfm::Initializer;
use crate::sfm::export::write_reconstruction;
use crate::sfm::whole_set_bundle::MAX_BUNDLE_CAMERAS;
use crate::sfm::{Detector, Positioning, Reconstruction};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseInit {
    /// Local features (SIFT unless `--features orb`), matching and SfM checked against the pairs (no
    /// model weights).
    Features,
    /// The VGGT feed-forward network (needs --weights).
    Vggt,
}

/// Frames per streaming window when --window is not given.
const DEFAULT_WINDOW: usize = 8;

#[derive(clap::Args, Debug)]
pub struct PosesRequest {
    /// Folder of images (PNG or JPEG, all the same size).
    pub folder: PathBuf,
    /// Output folder: poses.json, points.ply, colmap/{cameras,images,points3D}.txt, COLMAP's layout
    /// (sparse/0/*.bin and images/ with links to the photos, for other trainers), report.json (the
    /// focal's source and the check of the cameras against the verified pairs) and metric.json.
    #[arg(long)]
    pub out: PathBuf,
    /// How the cameras are initialised.
    #[arg(long, value_enum, default_value = "features")]
    pub init: PoseInit,
    /// VGGT weights (safetensors) for `--init vggt`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[command(flatten)]
    pub vggt: crate::sfm::vggt_init::VggtSettings,
    /// The global alignment (VGGT-X's epipolar objective) of the initial cameras, after either
    /// initializer: on or off. Its cameras are kept only when they lower the median epipolar error of
    /// the matches; in sessions it runs once over the whole set.
    #[arg(long, value_enum, default_value = "on")]
    pub align: crate::align::AlignMode,
    /// Feature detector of `--init features`: sift (distinctive across wide baselines) or orb.
    #[arg(long, value_enum, default_value = "sift")]
    pub features: Detector,
    /// Longest side in pixels the features are found at: larger photos are shrunk first (0: full
    /// resolution, at the cost of memory and time).
    #[arg(long, default_value_t = crate::features::DEFAULT_MAX_IMAGE_SIZE)]
    pub max_image_size: u32,
    /// Also write DIR/undistorted/: the photos resampled to ideal pinholes and a PINHOLE COLMAP model,
    /// for trainers that take no lens distortion (graphdeco's `train.py -s DIR/undistorted`).
    #[arg(long)]
    pub undistorted: bool,
    /// Camera placement of the feature path: auto (global, checked against the verified pairs, and
    /// incremental as well when the check fails), global (all at once, GLOMAP-style) or incremental.
    #[arg(long, value_enum, default_value = "auto")]
    pub positioning: Positioning,
    /// Shared start focal length in pixels (default: EXIF, else self-calibrated from the pairs'
    /// fundamental matrices, else 1.2 × the larger side); refined either way.
    #[arg(long)]
    pub focal: Option<f64>,
    /// Reconstruct in overlapping sessions of N images (ordered by EXIF time, else name), joined by
    /// Sim(3) and refined in a pose graph. Alone, the overlap is N/3.
    #[arg(long)]
    pub session_size: Option<usize>,
    /// Images shared by consecutive sessions (at least 3). Alone, the session size follows from the
    /// memory available.
    #[arg(long)]
    pub session_overlap: Option<usize>,
    /// Sessions only: do not match images across sessions (the loop closure runs with the feature
    /// initializer on captures of up to 200 images: every image with its 10 best partners outside its
    /// sessions, then one solve of the whole view graph).
    #[arg(long, conflicts_with = "stream")]
    pub no_loop_closure: bool,
    /// Stream the frames (name order) through a sliding window; memory independent of the sequence
    /// length; writes cameras only.
    #[arg(long, conflicts_with_all = ["session_size", "session_overlap"])]
    pub stream: bool,
    /// Frames in the streaming window (default 8).
    #[arg(long, requires = "stream")]
    pub window: Option<usize>,
    /// Bring cameras and points to the metric frame of this point cloud (PLY) by Sim(3) ICP.
    #[arg(long, conflicts_with = "stream")]
    pub reference_cloud: Option<PathBuf>,
    /// Reference cameras (poses.json) for the coarse alignment, matched to ours by file name.
    #[arg(long, requires = "reference_cloud")]
    pub reference_poses: Option<PathBuf>,
}

/// What `nvs poses` wrote.
pub struct PosesSummary {
    pub registered: usize,
    pub images: usize,
    /// "1 session", "N sessions" or "N windows".
    pub pieces: String,
    pub points: usize,
    pub seconds: f64,
}

/// `nvs poses`: the arguments checked first, the cameras estimated in one piece, in sessions or
/// streamed, optionally brought to a metric reference, then written.
pub fn estimate_poses(args: &PosesRequest) -> Result<PosesSummary> {
    let start = Instant::now();
    if let Some(cloud) = &args.reference_cloud {
        check_reference_files(cloud, args.reference_poses.as_deref())?;
    }
    if let Some(focal) = args.focal
        && !(focal.is_finite() && focal > 0.0)
    {
        bail!("--focal must be a positive number of pixels, got {focal}");
    }
    let images = crate::scene::list_images(&args.folder)?;
    // Checked before the camera stage: never a user's file (a scene's own poses.json), never the input.
    let names = crate::scene::relative_names(&images, &args.folder);
    let mut outputs = crate::sfm::export::reconstruction_outputs(&args.out, &names, &args.folder);
    outputs.push("metric.json".into());
    if args.undistorted {
        outputs.extend(crate::sfm::export::undistorted_outputs(&names));
    }
    crate::io::outputs::claim_outputs(&args.out, &outputs, &[args.folder.as_path()])?;
    if images.len() < 2 {
        bail!(
            "{} holds {} image(s); at least two are needed",
            args.folder.display(),
            images.len()
        );
    }
    let init = match args.init {
        PoseInit::Features => Initializer::Features {
            focal: args.focal,
            detector: args.features,
            max_image_size: args.max_image_size,
            positioning: args.positioning,
            align: args.align,
        },
        PoseInit::Vggt => Initializer::Vggt {
            weights: args
                .weights
                .clone()
                .context("--init vggt needs --weights FILE (VGGT-1B model.safetensors)")?,
            settings: args.vggt.clone(),
            align: args.align,
        },
    };
    let (mut reconstruction, ordered, pieces) = if args.stream {
        streamed(args, &images, &init)?
    } else if args.session_size.is_some() || args.session_overlap.is_some() {
        in_sessions(args, &images, &init)?
    } else {
        let reconstruction = init
            .estimate(&images, true)
            .with_context(|| format!("estimating cameras for {}", args.folder.display()))?;
        (reconstruction, images, "1 session".to_string())
    };
    let unregistered = reconstruction.unregistered_with_reasons();
    if !unregistered.is_empty() {
        crate::errln!("not registered: {}", unregistered.join(", "));
    }
    if let Some(cloud) = &args.reference_cloud {
        let bar = crate::sfm::pipeline::stage_bar(true, 1, "metric ICP");
        let report = align_to_reference(&mut reconstruction, cloud, args.reference_poses.as_deref())?;
        bar.inc(1);
        bar.finish();
        crate::io::atomic::write_json(&args.out.join("metric.json"), &report)?;
        crate::errln!(
            "metric: scale {:.6} (box prior {:.6}{}), ICP residual RMS {:.4} (inliers {:.4}, {} of {} points){}",
            report.transform.scale,
            report.box_scale_prior,
            if report.prior_used { "" } else { ", not used" },
            report.rms_residual,
            report.rms_inlier_residual,
            report.inliers,
            report.source_points,
            report
                .final_rms_centre_error
                .map(|e| format!(
                    ", centre RMS {e:.4} over {} matched cameras",
                    report.matched_images
                ))
                .unwrap_or_default()
        );
    }
    let files = crate::scene::relative_names(&ordered, &args.folder);
    write_reconstruction(&reconstruction, &files, &args.folder, &args.out)?;
    if args.undistorted {
        crate::sfm::export::write_undistorted(&reconstruction, &files, &args.folder, &args.out)?;
    }
    Ok(PosesSummary {
        registered: reconstruction.registered(),
        images: reconstruction.names.len(),
        pieces,
        points: reconstruction.points.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Cameras, the images in their order, and what the capture was cut into.
type Estimate = (Reconstruction, Vec<PathBuf>, String);

fn streamed(args: &PosesRequest, images: &[PathBuf], init: &Initializer) -> Result<Estimate> {
    let window = args.window.unwrap_or(DEFAULT_WINDOW);
    let run = reconstruct_streaming(images, init, window, true)
        .with_context(|| format!("streaming {}", args.folder.display()))?;
    crate::errln!(
        "stream: window {} frames, stride {}, {} window estimates, at most {} frames held; drift \
         against a batch run is not measured here",
        run.window,
        run.stride,
        run.estimates,
        run.peak_frames
    );
    let pieces = format!("{} windows", run.estimates);
    Ok((run.reconstruction, run.images, pieces))
}

/// Overlapping sessions joined by Sim(3), refined in a pose graph, closed across sessions, bundle
/// adjusted and aligned over the whole set; each stage's outcome is logged.
fn in_sessions(args: &PosesRequest, images: &[PathBuf], init: &Initializer) -> Result<Estimate> {
    let (width, height) = image::image_dimensions(&images[0])
        .with_context(|| format!("cannot read the size of {}", images[0].display()))?;
    let bytes = init.bytes_per_image(width, height);
    let budget = crate::io::memory_budget();
    let (size, overlap) = session_layout(args.session_size, args.session_overlap, bytes, budget)?;
    if size as u64 * bytes > budget {
        crate::errln!(
            "warning: a session of {size} images needs about {} MiB, more than the {} MiB budget \
             (half the available memory)",
            (size as u64 * bytes) >> 20,
            budget >> 20
        );
    }
    let options = SessionOptions {
        size,
        overlap,
        bundle_adjustment: true,
        global_alignment: init.align().is_on(),
        loop_closure: !args.no_loop_closure,
        progress: true,
    };
    let run = reconstruct_in_sessions(images, init, &options)
        .with_context(|| format!("reconstructing {} in sessions", args.folder.display()))?;
    let joins: Vec<String> = run.join_rms.iter().map(|e| format!("{e:.3}")).collect();
    crate::errln!(
        "sessions: {} of {size} images with overlap {overlap} ({} left out), ordered by {}; join RMS \
         centre error [{}]",
        run.sessions.len(),
        run.skipped_sessions.len(),
        if run.ordered_by_time {
            "EXIF time"
        } else {
            "file name"
        },
        joins.join(", ")
    );
    if let Some(g) = &run.pose_graph {
        crate::errln!(
            "pose graph: cost {:.4} → {:.4} in {} iterations",
            g.initial_cost,
            g.final_cost,
            g.iterations
        );
    }
    if let Some(l) = &run.loop_closure {
        crate::errln!(
            "loop closure: {} pairs across sessions scored, {} matched, {} verified; the whole view graph \
             ({} pairs) registered {} images against {} from the joined sessions: {} ({:.1} s)",
            l.scored_pairs,
            l.matched_pairs,
            l.verified_pairs,
            l.view_graph_pairs,
            l.whole_set_registered,
            l.session_registered,
            match (&l.failure, l.accepted) {
                (Some(why), _) => format!("kept the sessions ({why})"),
                (None, true) => "kept the whole-set solve".to_string(),
                (None, false) => "kept the sessions".to_string(),
            },
            l.seconds
        );
    }
    match &run.bundle {
        Some(b) => crate::errln!(
            "bundle adjustment over the whole set: {} cameras, {} points, {} observations, RMS {:.3} → \
             {:.3} px in {} iterations",
            b.cameras,
            b.points,
            b.observations,
            b.initial_rms,
            b.final_rms,
            b.iterations
        ),
        None => crate::errln!(
            "bundle adjustment over the whole set skipped (no tracks, or more than {MAX_BUNDLE_CAMERAS} \
             cameras)"
        ),
    }
    if options.global_alignment {
        crate::errln!("{}", crate::sfm::alignment::describe(run.alignment.as_ref()));
    }
    if run.dropped_points > 0 {
        crate::errln!(
            "{} merged points failed re-triangulation from the final cameras and were dropped",
            run.dropped_points
        );
    }
    let pieces = format!("{} sessions", run.sessions.len() - run.skipped_sessions.len());
    Ok((run.reconstruction, run.images, pieces))
}
