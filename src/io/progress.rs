//! Progress bars and durations for long work.

/// A progress bar of `len` steps drawn with `template` (indicatif's syntax).
pub fn bar(len: u64, template: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len).with_style(
        indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    )
}

/// `seconds` as `1h 02m`, `3m 05s` or `12s`.
pub fn format_duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, min, sec) => format!("{min}m {sec:02}s"),
        (h, min, _) => format!("{h}h {min:02}m"),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn durations_read_as_hours_minutes_or_seconds() {
        assert_eq!(super::format_duration(12.4), "12s");
        assert_eq!(super::format_duration(185.0), "3m 05s");
        assert_eq!(super::format_duration(3720.0), "1h 02m");
        assert_eq!(super::format_duration(-1.0), "0s");
    }
}
