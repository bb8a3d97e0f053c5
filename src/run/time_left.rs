//! The time left of a training, for its progress lines. MCMC grows the Gaussians by 5 % per refinement
//! up to the cap and a step's time grows with them, so the pace so far can fall short of the time left
//! several times over; this follows the count the schedule will reach instead.

use std::collections::VecDeque;

use crate::train::config::TrainConfig;
use crate::train::mcmc::GROWTH;

/// The paces the fit reads: enough windows to see the count change, few enough to follow drifts.
const WINDOWS: usize = 20;

/// The spread of the windows' log counts (a standard deviation) at which the fitted power and the
/// prior one weigh the same.
const SHRINK_SPREAD: f64 = 0.05;

/// The seconds of the remaining steps: a step's time fitted as `c · count^p` (0 ≤ p ≤ 1) to the paces
/// of the last windows of steps, and the count followed through the remaining refinements. A power
/// because the cost per Gaussian falls as they grow, which a fixed plus a per-Gaussian cost fitted
/// early would overshoot.
#[derive(Debug, Default)]
pub struct TimeLeft {
    /// (Gaussians during the window, seconds per step), newest last.
    paces: VecDeque<(f64, f64)>,
    /// The step, seconds and count at the end of the last window.
    last: Option<(u64, f64, u32)>,
}

impl TimeLeft {
    /// Books the window since the last call: `seconds` is the process's clock, `count` the Gaussians
    /// after `step` (its refinement included). The first call only starts a window, so the kernels'
    /// first compilation is not taken for a pace.
    pub fn record(&mut self, step: u64, seconds: f64, count: u32) {
        if let Some((last_step, last_seconds, last_count)) = self.last
            && step > last_step
            && seconds > last_seconds
            && last_count > 0
        {
            let per_step = (seconds - last_seconds) / (step - last_step) as f64;
            self.paces.push_back((f64::from(last_count), per_step));
            if self.paces.len() > WINDOWS {
                self.paces.pop_front();
            }
        }
        self.last = Some((step, seconds, count));
    }

    /// A step's seconds as `(c, p)` of `c · count^p`; None before the first full window.
    fn fit(&self) -> Option<(f64, f64)> {
        let n = self.paces.len() as f64;
        if n == 0.0 {
            return None;
        }
        let logs: Vec<(f64, f64)> = self
            .paces
            .iter()
            .map(|&(count, t)| (count.ln(), t.ln()))
            .collect();
        let mean_x = logs.iter().map(|l| l.0).sum::<f64>() / n;
        let mean_y = logs.iter().map(|l| l.1).sum::<f64>() / n;
        let spread = logs.iter().map(|l| (l.0 - mean_x).powi(2)).sum::<f64>();
        let covariance = logs.iter().map(|l| (l.0 - mean_x) * (l.1 - mean_y)).sum::<f64>();
        // Shrunk towards time in proportion to the count (the longer estimate while it grows): over a few
        // windows of counts a few percent apart, a little noise in the times swings the fitted power.
        let prior = n * SHRINK_SPREAD.powi(2);
        let power = ((covariance + prior) / (spread + prior)).clamp(0.0, 1.0);
        Some(((mean_y - power * mean_x).exp(), power))
    }

    /// Seconds from `step` to `end` at `count` Gaussians now, growing as `config`'s refinements grow
    /// them up to `cap`; None before the first full window.
    pub fn seconds_left(
        &self,
        step: u64,
        end: u64,
        count: u32,
        config: &TrainConfig,
        cap: u32,
    ) -> Option<f64> {
        let (c, power) = self.fit()?;
        let cap = f64::from(cap.max(count));
        let mut gaussians = f64::from(count.max(1));
        let mut per_step = c * gaussians.powf(power);
        let mut seconds = 0.0;
        for s in step + 1..=end {
            seconds += per_step;
            if config.is_refine_step(s) && gaussians < cap {
                // As `plan_growth`: the next count is floor(1.05 · n), at most the cap.
                gaussians = cap.min((GROWTH * gaussians).floor());
                per_step = c * gaussians.powf(power);
            }
        }
        Some(seconds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steps timed by `time(count)` from `from` to `to`, the count growing as the schedule grows it,
    /// booked every 100 steps; returns the count at `to` and the clock.
    fn feed(
        time_left: &mut TimeLeft,
        time: impl Fn(f64) -> f64,
        (from, to): (u64, u64),
        count: u32,
        config: &TrainConfig,
        cap: u32,
    ) -> (u32, f64) {
        let mut n = count;
        let mut clock = 0.0;
        time_left.record(from, clock, n);
        for s in from + 1..=to {
            clock += time(f64::from(n));
            if config.is_refine_step(s) {
                n = cap.min((GROWTH * f64::from(n)).floor() as u32).max(n);
            }
            if s % 100 == 0 {
                time_left.record(s, clock, n);
            }
        }
        (n, clock)
    }

    #[test]
    fn follows_the_growth_to_the_cap() {
        let config = TrainConfig::default();
        let cap = 699_050;
        let time = |n: f64| 2e-4 * n.powf(0.7);
        let mut time_left = TimeLeft::default();
        let (count, clock) = feed(&mut time_left, time, (0, 3000), 12_882, &config, cap);
        let predicted = time_left.seconds_left(3000, 30_000, count, &config, cap).unwrap();
        // The rest of the run, stepped one by one.
        let (_, exact) = feed(
            &mut TimeLeft::default(),
            time,
            (3000, 30_000),
            count,
            &config,
            cap,
        );
        // Within the pull of the prior power (1) after 20 windows of growth.
        assert!(
            (predicted - exact).abs() < 0.05 * exact,
            "{predicted} against {exact}"
        );
        // The pace so far says a fraction of it.
        let at_pace = clock / 3000.0 * 27_000.0;
        assert!(at_pace < exact / 3.0, "pace {at_pace}, exact {exact}");
    }

    #[test]
    fn at_the_cap_is_the_pace() {
        let config = TrainConfig::default();
        let cap = 50_000;
        let mut time_left = TimeLeft::default();
        let (count, _) = feed(
            &mut time_left,
            |n| 0.1 + 1e-5 * n,
            (10_000, 12_000),
            cap,
            &config,
            cap,
        );
        assert_eq!(count, cap);
        let predicted = time_left
            .seconds_left(12_000, 30_000, count, &config, cap)
            .unwrap();
        let exact = 18_000.0 * (0.1 + 1e-5 * f64::from(cap));
        assert!(
            (predicted - exact).abs() < 1e-6 * exact,
            "{predicted} against {exact}"
        );
    }

    #[test]
    fn nothing_before_a_full_window_and_never_negative() {
        let config = TrainConfig::default();
        let mut time_left = TimeLeft::default();
        assert!(time_left.seconds_left(0, 100, 1000, &config, 2000).is_none());
        time_left.record(100, 5.0, 1000);
        assert!(time_left.seconds_left(100, 200, 1000, &config, 2000).is_none());
        // A faster window at more Gaussians (the machine freed) must not give a negative time.
        time_left.record(200, 15.0, 1050);
        time_left.record(300, 16.0, 1102);
        let left = time_left.seconds_left(300, 1000, 1102, &config, 2000).unwrap();
        assert!(left > 0.0, "{left}");
    }
}
