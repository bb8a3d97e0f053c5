//! Files in and out: atomic writes (temporary name, then rename), the 3DGS PLY layout, the outputs a
//! command owns, photos loaded upright (EXIF orientation), stopping long work on Ctrl-C or SIGTERM, its
//! progress, and the process's memory.

pub mod atomic;
pub mod interrupt;
pub mod outputs;
pub mod photo;
pub mod ply;
pub mod progress;

/// Half of the memory this process can still take: the least of what the system reports available
/// (`MemAvailable` in /proc/meminfo; 8 GiB when it cannot be read), the room left under the address-space
/// limit (`ulimit -v`) and the room left under the cgroup's memory limit. What one nvs process lets
/// itself hold at once.
pub fn memory_budget() -> u64 {
    let available = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u64>().ok())
                .map(|kb| kb * 1024)
        })
        .unwrap_or(8 << 30);
    let address_space =
        address_space_limit().map(|limit| limit.saturating_sub(status_bytes("VmSize:").unwrap_or(0)));
    let cgroup = cgroup_room();
    [Some(available), address_space, cgroup]
        .into_iter()
        .flatten()
        .min()
        .unwrap_or(available)
        / 2
}

/// The soft limit on the address space (`Max address space` of /proc/self/limits), when one is set.
fn address_space_limit() -> Option<u64> {
    let limits = std::fs::read_to_string("/proc/self/limits").ok()?;
    let line = limits.lines().find(|l| l.starts_with("Max address space"))?;
    line["Max address space".len()..]
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// What the cgroup (v2) still allows this process's group, when it sets a limit.
fn cgroup_room() -> Option<u64> {
    let membership = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    let group = membership.lines().find_map(|l| l.strip_prefix("0::"))?.trim();
    let dir = std::path::Path::new("/sys/fs/cgroup").join(group.trim_start_matches('/'));
    let read =
        |name: &str| -> Option<u64> { std::fs::read_to_string(dir.join(name)).ok()?.trim().parse().ok() };
    Some(read("memory.max")?.saturating_sub(read("memory.current").unwrap_or(0)))
}

fn status_bytes(field: &str) -> Option<u64> {
    status_kib(field).map(|kib| kib * 1024)
}

/// A field of /proc/self/status, in kB as it is written there.
fn status_kib(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn status_mib(field: &str) -> Option<f64> {
    status_kib(field).map(|kib| kib as f64 / 1024.0)
}

/// Peak resident memory of this process in MiB (VmHWM), where /proc is available.
pub fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

/// Resident memory of this process now, in MiB (VmRSS), where /proc is available.
pub fn rss_mib() -> Option<f64> {
    status_mib("VmRSS:")
}
