//! Files in and out: atomic writes (temporary name, then rename), the 3DGS PLY layout, the outputs a
//! command owns, photos loaded upright (EXIF orientation), stopping long work on Ctrl-C or SIGTERM, its
//! progress, and the process's memory.

pub mod atomic;
pub mod interrupt;
pub mod outputs;
pub mod photo;
pub mod ply;
pub mod progress;

/// Half of the memory the system reports available (`MemAvailable` in /proc/meminfo; 8 GiB when it
/// cannot be read): what one nvs process lets itself hold at once.
pub fn memory_budget() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        s.lines()
            .find(|l| l.starts_with("MemAvailable:"))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<u64>().ok())
            .map(|kb| kb * 1024)
    });
    available.unwrap_or(8 << 30) / 2
}

fn status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Peak resident memory of this process in MiB (VmHWM), where /proc is available.
pub fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

/// Resident memory of this process now, in MiB (VmRSS), where /proc is available.
pub fn rss_mib() -> Option<f64> {
    status_mib("VmRSS:")
}
