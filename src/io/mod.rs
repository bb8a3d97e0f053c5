//! Files in and out: atomic writes (temporary name, then rename), the 3DGS PLY layout, the outputs a
//! command owns, photos loaded upright (EXIF orientation), and stopping long work on Ctrl-C or SIGTERM.

pub mod atomic;
pub mod interrupt;
pub mod outputs;
pub mod photo;
pub mod ply;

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
