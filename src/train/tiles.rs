//! Which tiles the trainer renders with. Neither size is faster everywhere: 8×8 tiles stop compositing
//! sooner where an object saturates its pixels and skip more of the empty screen; 16×16 tiles make
//! fewer (tile, splat) intersections where every pixel sees many splats (docs/benchmarks.md). So
//! `auto` measures on the run itself: every [`PROBE_EVERY`] steps it times [`PROBE_ORDER`]'s training
//! steps, alternating the sizes, and renders with the faster until the next probe. Both sizes render
//! the same image, so a probe changes the cost of its steps, not what they train.

use serde::{Deserialize, Serialize};

use crate::render::TileSize;

/// The `--tiles` setting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum TileChoice {
    /// Time both sizes on the run's own steps now and then and use the faster.
    #[default]
    #[serde(rename = "auto")]
    #[value(name = "auto")]
    Auto,
    /// Always 16×16 (renders and run times repeat exactly from run to run).
    #[serde(rename = "16")]
    #[value(name = "16")]
    Px16,
    /// Always 8×8.
    #[serde(rename = "8")]
    #[value(name = "8")]
    Px8,
}

/// Steps between the starts of two probes.
pub const PROBE_EVERY: u64 = 500;

/// A probe starts at a step this far past a multiple of 100, clear of the refinements and snapshots
/// that fall on multiples of 100 and of the SH degree's rises.
const PROBE_PHASE: u64 = 10;

/// Steps of a process before its first probe: the first steps also allocate and warm caches.
const WARM_UP: u64 = 5;

/// The sizes of a probe's steps, each size as often first as second, so that a drift of the machine's
/// speed during the probe falls on both alike.
pub const PROBE_ORDER: [TileSize; 8] = [
    TileSize::Px16,
    TileSize::Px8,
    TileSize::Px8,
    TileSize::Px16,
    TileSize::Px8,
    TileSize::Px16,
    TileSize::Px16,
    TileSize::Px8,
];

/// What a probe measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeResult {
    /// The step the probe started at.
    pub step: u64,
    /// The median seconds of a step at each size, in the order of [`TileSize::ALL`].
    pub seconds: [f64; 2],
    /// The faster size, rendered with until the next probe.
    pub chosen: TileSize,
}

/// The tile size of each training step under a [`TileChoice`].
#[derive(Clone, Debug)]
pub struct TileChooser {
    choice: TileChoice,
    current: TileSize,
    /// The step the running probe started at and its timed steps so far (in [`PROBE_ORDER`]).
    probe: Option<(u64, Vec<f64>)>,
    /// Steps planned by this chooser (this process's steps).
    steps_seen: u64,
    /// The last finished probe.
    pub last: Option<ProbeResult>,
}

impl TileChooser {
    pub fn new(choice: TileChoice) -> TileChooser {
        TileChooser {
            choice,
            current: match choice {
                TileChoice::Px8 => TileSize::Px8,
                TileChoice::Auto | TileChoice::Px16 => TileSize::Px16,
            },
            probe: None,
            steps_seen: 0,
            last: None,
        }
    }

    /// The size steps render with outside probes.
    pub fn current(&self) -> TileSize {
        self.current
    }

    /// The tiles step `step` renders with, and whether it is a probe step: one to time from an idle GPU
    /// to an idle GPU and pass to [`TileChooser::record`].
    pub fn plan(&mut self, step: u64) -> (TileSize, bool) {
        self.steps_seen += 1;
        if self.choice != TileChoice::Auto {
            return (self.current, false);
        }
        if self.probe.is_none()
            && self.steps_seen > WARM_UP
            && step % 100 == PROBE_PHASE
            && self.last.is_none_or(|last| step >= last.step + PROBE_EVERY)
        {
            self.probe = Some((step, Vec::with_capacity(PROBE_ORDER.len())));
        }
        match &self.probe {
            Some((_, timed)) => (PROBE_ORDER[timed.len()], true),
            None => (self.current, false),
        }
    }

    /// The seconds of the probe step [`TileChooser::plan`] gave last. Returns the probe's result when
    /// it was the probe's last step.
    pub fn record(&mut self, seconds: f64) -> Option<ProbeResult> {
        let (start, timed) = self.probe.as_mut()?;
        timed.push(seconds);
        if timed.len() < PROBE_ORDER.len() {
            return None;
        }
        let seconds = TileSize::ALL.map(|size| {
            median(
                PROBE_ORDER
                    .iter()
                    .zip(timed.iter())
                    .filter(|&(&t, _)| t == size)
                    .map(|(_, &s)| s)
                    .collect(),
            )
        });
        let chosen = if seconds[1] < seconds[0] {
            TileSize::ALL[1]
        } else {
            TileSize::ALL[0]
        };
        let result = ProbeResult {
            step: *start,
            seconds,
            chosen,
        };
        self.current = chosen;
        self.probe = None;
        self.last = Some(result);
        Some(result)
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `chooser` over `steps`, each step taking `cost(step, tiles)` seconds; returns the tiles of
    /// each step and the results of the probes.
    fn drive(
        chooser: &mut TileChooser,
        steps: std::ops::RangeInclusive<u64>,
        cost: impl Fn(u64, TileSize) -> f64,
    ) -> (Vec<TileSize>, Vec<ProbeResult>) {
        let (mut tiles, mut results) = (Vec::new(), Vec::new());
        for step in steps {
            let (t, probe) = chooser.plan(step);
            tiles.push(t);
            if probe {
                results.extend(chooser.record(cost(step, t)));
            }
        }
        (tiles, results)
    }

    #[test]
    fn auto_renders_with_the_faster_size_it_measured() {
        let mut chooser = TileChooser::new(TileChoice::Auto);
        // 8×8 faster until step 1000, then 16×16; the machine slows by a third over each probe.
        let cost = |step: u64, t: TileSize| {
            let drift = 1.0 + (step % 100) as f64 / 30.0;
            drift
                * match (t, step < 1000) {
                    (TileSize::Px8, true) | (TileSize::Px16, false) => 1.0,
                    _ => 1.2,
                }
        };
        let (tiles, results) = drive(&mut chooser, 1..=1600, cost);
        let starts: Vec<u64> = results.iter().map(|r| r.step).collect();
        assert_eq!(starts, [10, 510, 1010, 1510]);
        let chosen: Vec<TileSize> = results.iter().map(|r| r.chosen).collect();
        use TileSize::{Px8, Px16};
        assert_eq!(chosen, [Px8, Px8, Px16, Px16]);
        // Before the first probe 16×16; during a probe its order; between probes the choice.
        assert!(tiles[..9].iter().all(|&t| t == Px16));
        assert_eq!(&tiles[9..17], &PROBE_ORDER);
        assert!(tiles[17..509].iter().all(|&t| t == Px8));
        assert!(tiles[1017..1509].iter().all(|&t| t == Px16));
        let first = results[0];
        assert!(first.seconds[1] < first.seconds[0], "{first:?}");
    }

    #[test]
    fn a_resumed_process_probes_after_its_warm_up() {
        let mut chooser = TileChooser::new(TileChoice::Auto);
        // A process resumed at step 13 783: steps up to 13 788 are its warm-up, so it probes at 13 810.
        let (_, results) = drive(&mut chooser, 13_784..=14_400, |_, t| {
            if t == TileSize::Px8 { 0.9 } else { 1.0 }
        });
        let starts: Vec<u64> = results.iter().map(|r| r.step).collect();
        assert_eq!(starts, [13_810, 14_310]);
        let mut resumed_at_probe = TileChooser::new(TileChoice::Auto);
        let (_, results) = drive(&mut resumed_at_probe, 8..=520, |_, _| 1.0);
        // Step 10 is within the warm-up; ties keep 16×16.
        assert_eq!(results.iter().map(|r| r.step).collect::<Vec<_>>(), [110]);
        assert_eq!(results[0].chosen, TileSize::Px16);
    }

    #[test]
    fn a_fixed_choice_never_probes() {
        for (choice, size) in [
            (TileChoice::Px16, TileSize::Px16),
            (TileChoice::Px8, TileSize::Px8),
        ] {
            let mut chooser = TileChooser::new(choice);
            let (tiles, results) = drive(&mut chooser, 1..=1200, |_, _| 1.0);
            assert!(results.is_empty());
            assert!(tiles.iter().all(|&t| t == size));
        }
    }

    #[test]
    fn median_of_even_and_odd_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
    }
}
