//! Streaming reconstruction in a sliding window of constant memory (DVGT-2's setting): frames arrive in
//! order into a FIFO of `W` frames; every `stride` frames, once the window is full, the estimator
//! reconstructs the window's frames in a frame of its own, and the window is joined to the world by
//! [`super::join_session`] on the frames already placed (the `W − stride` older ones). Frames placed for
//! the first time take their pose from that join; a frame keeps its first placement (later windows do not
//! move it, so an emitted pose never changes). A frame is emitted when it leaves the window, so at most
//! `W` frames are ever held, whatever the length of the sequence. The first window defines the world.

use crate::geometry::Pose;
use std::collections::VecDeque;

use anyhow::{Context, Result, ensure};

use super::join::{JoinParams, join_session};

/// What the window drives: poses of the given frames (oldest first), all in one frame of the estimator's
/// choice (any Sim(3) of the world).
pub trait WindowEstimator<F> {
    fn estimate(&mut self, frames: &[&F]) -> Result<Vec<Pose>>;
}

/// A frame leaving the window with its final pose; `index` counts pushes from 0.
#[derive(Debug)]
pub struct EmittedFrame<F> {
    pub index: usize,
    pub frame: F,
    pub pose: Pose,
}

struct Slot<F> {
    index: usize,
    frame: F,
    pose: Option<Pose>,
}

/// The FIFO window; see the module documentation.
pub struct SlidingWindow<F, E> {
    window: VecDeque<Slot<F>>,
    capacity: usize,
    stride: usize,
    pushes_since_estimate: usize,
    pushed: usize,
    estimates: usize,
    peak: usize,
    estimator: E,
    join: JoinParams,
}

impl<F, E: WindowEstimator<F>> SlidingWindow<F, E> {
    /// A window of `capacity` frames re-estimated every `stride` frames. Needs `capacity ≥ 4` and
    /// `1 ≤ stride ≤ capacity − 3`, so that every estimate shares at least 3 placed frames with the world.
    pub fn new(capacity: usize, stride: usize, estimator: E, join: JoinParams) -> Result<Self> {
        ensure!(
            capacity >= 4,
            "streaming window of {capacity} frames: at least 4 are needed"
        );
        ensure!(
            stride >= 1 && stride + 3 <= capacity,
            "streaming stride {stride} must be between 1 and the window size minus 3 ({})",
            capacity - 3
        );
        Ok(SlidingWindow {
            window: VecDeque::with_capacity(capacity),
            capacity,
            stride,
            pushes_since_estimate: 0,
            pushed: 0,
            estimates: 0,
            peak: 0,
            estimator,
            join,
        })
    }

    /// Adds the next frame; returns the frame that left the window (with its pose), if one did.
    pub fn push(&mut self, frame: F) -> Result<Option<EmittedFrame<F>>> {
        let emitted = if self.window.len() == self.capacity {
            self.pop()?
        } else {
            None
        };
        self.window.push_back(Slot {
            index: self.pushed,
            frame,
            pose: None,
        });
        self.pushed += 1;
        self.pushes_since_estimate += 1;
        self.peak = self.peak.max(self.window.len());
        if self.window.len() == self.capacity
            && (self.estimates == 0 || self.pushes_since_estimate >= self.stride)
        {
            self.estimate()?;
        }
        Ok(emitted)
    }

    /// Ends the stream: places the frames still unplaced and emits every frame left, oldest first.
    pub fn finish(mut self) -> Result<Vec<EmittedFrame<F>>> {
        if self.window.iter().any(|s| s.pose.is_none()) {
            self.estimate()?;
        }
        let mut out = Vec::with_capacity(self.window.len());
        while let Some(e) = self.pop()? {
            out.push(e);
        }
        Ok(out)
    }

    /// The most frames the window has held at once.
    pub fn peak_len(&self) -> usize {
        self.peak
    }

    /// Frames held now.
    pub fn len(&self) -> usize {
        self.window.len()
    }

    pub fn is_empty(&self) -> bool {
        self.window.is_empty()
    }

    /// Estimator calls so far.
    pub fn estimates(&self) -> usize {
        self.estimates
    }

    fn pop(&mut self) -> Result<Option<EmittedFrame<F>>> {
        let Some(slot) = self.window.pop_front() else {
            return Ok(None);
        };
        let pose = slot
            .pose
            .with_context(|| format!("streaming: frame {} left the window without a pose", slot.index))?;
        Ok(Some(EmittedFrame {
            index: slot.index,
            frame: slot.frame,
            pose,
        }))
    }

    fn estimate(&mut self) -> Result<()> {
        let (first, last) = (
            self.window.front().map_or(0, |s| s.index),
            self.pushed.saturating_sub(1),
        );
        let frames: Vec<&F> = self.window.iter().map(|s| &s.frame).collect();
        let poses = self
            .estimator
            .estimate(&frames)
            .with_context(|| format!("streaming: estimating frames {first}..={last}"))?;
        ensure!(
            poses.len() == self.window.len(),
            "streaming: the estimator returned {} poses for {} frames",
            poses.len(),
            self.window.len()
        );
        self.estimates += 1;
        self.pushes_since_estimate = 0;
        let placed: Vec<usize> = (0..self.window.len())
            .filter(|&k| self.window[k].pose.is_some())
            .collect();
        if placed.is_empty() {
            for (slot, pose) in self.window.iter_mut().zip(poses) {
                slot.pose = Some(pose);
            }
            return Ok(());
        }
        let world: Vec<Pose> = placed.iter().map(|&k| self.window[k].pose.unwrap()).collect();
        let local: Vec<Pose> = placed.iter().map(|&k| poses[k]).collect();
        let join = join_session(&world, &local, &self.join)
            .with_context(|| format!("streaming: joining the window of frames {first}..={last}"))?;
        for (slot, pose) in self.window.iter_mut().zip(&poses) {
            if slot.pose.is_none() {
                slot.pose = Some(pose.transformed(&join.transform));
            }
        }
        Ok(())
    }
}
