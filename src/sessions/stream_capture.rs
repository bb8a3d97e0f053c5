//! Streaming: frames in name order through a [`super::SlidingWindow`] of `W` frames, each window
//! estimated by the initializer; only the cameras leave the window (no points).

use crate::geometry::Pose;
use std::path::PathBuf;

use anyhow::{Context, Result, ensure};

use super::capture::file_name;
use super::{JoinParams, SlidingWindow, WindowEstimator};
use crate::sfm::pipeline::stage_bar;
use crate::sfm::{GraphStats, Initializer, Reconstruction};

/// The stride of a streaming window of `window` frames: half the window, so that every estimate shares
/// at least 3 placed frames with the world.
pub fn stream_stride(window: usize) -> usize {
    (window / 2).min(window.saturating_sub(3)).max(1)
}

/// The result of [`reconstruct_streaming`]: cameras only (no points).
#[derive(Clone, Debug)]
pub struct StreamRun {
    /// Frames in name order; intrinsics are the mean over the windows.
    pub reconstruction: Reconstruction,
    pub images: Vec<PathBuf>,
    pub window: usize,
    pub stride: usize,
    /// Window estimates made.
    pub estimates: usize,
    /// The most frames held at once (never more than `window`).
    pub peak_frames: usize,
}

/// Running mean of the windows' intrinsics.
#[derive(Default)]
struct WindowStats {
    intrinsics_sum: [f64; 3],
    k1_sum: f64,
    estimates: usize,
    size: Option<(u32, u32)>,
}

/// Estimates a window of frames (indices into `images`) with the initializer.
struct WindowReconstructor<'a> {
    init: &'a Initializer,
    images: &'a [PathBuf],
    stats: &'a mut WindowStats,
}

impl WindowEstimator<usize> for WindowReconstructor<'_> {
    fn estimate(&mut self, frames: &[&usize]) -> Result<Vec<Pose>> {
        let paths: Vec<PathBuf> = frames.iter().map(|&&k| self.images[k].clone()).collect();
        let r = self.init.estimate(&paths, false)?;
        let missing = r.unregistered_with_reasons();
        ensure!(
            missing.is_empty(),
            "the window could not register {} (a streaming window needs every frame; try a larger --window)",
            missing.join(", ")
        );
        match self.stats.size {
            None => self.stats.size = Some((r.width, r.height)),
            Some(size) => ensure!(
                size == (r.width, r.height),
                "all images must have the same size: {}×{} then {}×{} ({})",
                size.0,
                size.1,
                r.width,
                r.height,
                file_name(&paths[0])
            ),
        }
        for (a, b) in self.stats.intrinsics_sum.iter_mut().zip(r.intrinsics) {
            *a += b;
        }
        self.stats.k1_sum += r.k1;
        self.stats.estimates += 1;
        Ok(r.poses.iter().map(|p| p.unwrap()).collect())
    }
}

/// Cameras of `images` (taken in file-name order) from a sliding window of `window` frames: each frame's
/// camera is emitted when the window passes it, so at most `window` frames are held at once.
pub fn reconstruct_streaming(
    images: &[PathBuf],
    init: &Initializer,
    window: usize,
    progress: bool,
) -> Result<StreamRun> {
    let mut ordered = images.to_vec();
    ordered.sort_by_key(|p| (p.file_name().map(|n| n.to_os_string()), p.clone()));
    let stride = stream_stride(window);
    let mut stats = WindowStats::default();
    let bar = stage_bar(progress, ordered.len() as u64, "stream");
    let mut poses: Vec<Option<Pose>> = vec![None; ordered.len()];
    let peak_frames = {
        let estimator = WindowReconstructor {
            init,
            images: &ordered,
            stats: &mut stats,
        };
        let mut sliding = SlidingWindow::new(window, stride, estimator, JoinParams::default())
            .with_context(|| format!("--window {window}"))?;
        for (k, path) in ordered.iter().enumerate() {
            bar.set_message(file_name(path));
            if let Some(e) = sliding.push(k)? {
                poses[e.frame] = Some(e.pose);
                bar.inc(1);
            }
        }
        let peak = sliding.peak_len();
        for e in sliding.finish()? {
            poses[e.frame] = Some(e.pose);
            bar.inc(1);
        }
        peak
    };
    bar.finish();
    let (width, height) = stats.size.context("streaming: no window was estimated")?;
    let count = stats.estimates.max(1) as f64;
    let reconstruction = Reconstruction {
        names: ordered.iter().map(|p| file_name(p)).collect(),
        width,
        height,
        intrinsics: stats.intrinsics_sum.map(|v| v / count),
        k1: stats.k1_sum / count,
        poses,
        points: Vec::new(),
        mean_reprojection_error: f64::NAN,
        unregistered_reasons: vec![None; ordered.len()],
        graph: GraphStats::default(),
        report: None,
    };
    Ok(StreamRun {
        reconstruction,
        images: ordered,
        window,
        stride,
        estimates: stats.estimates,
        peak_frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_stride_leaves_three_shared_frames() {
        for window in 4..40 {
            let stride = stream_stride(window);
            assert!(
                stride >= 1 && stride + 3 <= window,
                "window {window}: stride {stride}"
            );
        }
        assert_eq!(stream_stride(8), 4);
    }
}
