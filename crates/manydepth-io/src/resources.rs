//! How much memory and disk a piece of work may use, read from the real limits: the address
//! space and data limits of the process (`RLIMIT_AS`, `RLIMIT_DATA`), the cgroup's memory limit
//! (what containers and schedulers set), and the memory the system has available; the free
//! space of the file system an output goes to. Work is refused before it allocates or writes,
//! rather than killed half way.

use std::path::Path;

use crate::error::{Error, Result};

/// The memory this process may still take, and which limit that is; none where no limit can
/// be read (off Linux).
pub fn available_memory() -> Option<(u64, String)> {
    let mut limits: Vec<(u64, String)> = vec![];
    if let Some(free) = mem_available() {
        limits.push((free, "the system has available".into()));
    }
    if let Some(free) = cgroup_free() {
        limits.push((free, "its cgroup's memory limit leaves".into()));
    }
    for (limit, name) in rlimits() {
        limits.push((limit, format!("the process may map ({name})")));
    }
    limits.into_iter().min_by_key(|(bytes, _)| *bytes)
}

/// Refuses `what` where its estimated `bytes` exceed [`available_memory`].
pub fn check_memory(what: &str, bytes: u64) -> Result<()> {
    match available_memory() {
        Some((have, limit)) if bytes > have => Err(Error::Resources {
            what: what.to_string(),
            resource: "memory",
            need: bytes,
            have,
            limit,
        }),
        _ => Ok(()),
    }
}

/// Refuses writing `bytes` under `path` (a file or folder that may not exist yet) where its file
/// system has less free space.
pub fn check_disk(what: &str, path: &Path, bytes: u64) -> Result<()> {
    let mut dir = Some(path);
    while let Some(d) = dir {
        if d.exists() {
            break;
        }
        dir = d.parent().filter(|p| !p.as_os_str().is_empty());
    }
    let dir = dir.unwrap_or(Path::new("."));
    match free_disk(dir) {
        Some(have) if bytes > have => Err(Error::Resources {
            what: what.to_string(),
            resource: "disk space",
            need: bytes,
            have,
            limit: format!("free under {}", dir.display()),
        }),
        _ => Ok(()),
    }
}

/// Free bytes for an unprivileged writer on the file system holding `dir`.
pub fn free_disk(dir: &Path) -> Option<u64> {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
        // SAFETY: statvfs fills the struct it is given from a NUL-terminated path.
        let mut stat: libc::statvfs = unsafe { std::mem::zeroed() };
        if unsafe { libc::statvfs(path.as_ptr(), &mut stat) } != 0 {
            return None;
        }
        Some(stat.f_bavail as u64 * stat.f_frsize as u64)
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        None
    }
}

/// Linux's MemAvailable.
fn mem_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// What the process's cgroup still allows: its limit less its usage (v2 `memory.max`, v1
/// `memory.limit_in_bytes`).
fn cgroup_free() -> Option<u64> {
    let membership = std::fs::read_to_string("/proc/self/cgroup").ok()?;
    for line in membership.lines() {
        let mut parts = line.splitn(3, ':');
        let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
        let (limit_file, usage_file, root) = if controllers.is_empty() {
            ("memory.max", "memory.current", "/sys/fs/cgroup")
        } else if controllers.split(',').any(|c| c == "memory") {
            (
                "memory.limit_in_bytes",
                "memory.usage_in_bytes",
                "/sys/fs/cgroup/memory",
            )
        } else {
            continue;
        };
        let dir = Path::new(root).join(path.trim_start_matches('/'));
        let read = |f: &str| std::fs::read_to_string(dir.join(f)).ok();
        let limit: u64 = read(limit_file)?.trim().parse().ok()?;
        let usage: u64 = read(usage_file)
            .and_then(|u| u.trim().parse().ok())
            .unwrap_or(0);
        // v1 reports "no limit" as a number near 2^63.
        if limit < 1 << 60 {
            return Some(limit.saturating_sub(usage));
        }
    }
    None
}

/// The finite address-space and data limits of the process, less what it uses already.
fn rlimits() -> Vec<(u64, &'static str)> {
    #[cfg(unix)]
    {
        let used = std::fs::read_to_string("/proc/self/statm")
            .ok()
            .and_then(|t| t.split_whitespace().next()?.parse::<u64>().ok())
            .map_or(0, |pages| pages * 4096);
        let mut out = vec![];
        for (resource, name) in [
            (libc::RLIMIT_AS, "RLIMIT_AS"),
            (libc::RLIMIT_DATA, "RLIMIT_DATA"),
        ] {
            // SAFETY: getrlimit fills the struct it is given.
            let mut limit: libc::rlimit = unsafe { std::mem::zeroed() };
            if unsafe { libc::getrlimit(resource, &mut limit) } == 0
                && limit.rlim_cur != libc::RLIM_INFINITY
            {
                out.push(((limit.rlim_cur as u64).saturating_sub(used), name));
            }
        }
        out
    }
    #[cfg(not(unix))]
    {
        vec![]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huge_requests_are_refused_naming_the_limit() {
        if available_memory().is_some() {
            let err = check_memory("a test", u64::MAX / 2)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("a test needs") && err.contains("memory"),
                "{err}"
            );
        }
        let dir = tempfile::tempdir().unwrap();
        if free_disk(dir.path()).is_some() {
            let err = check_disk("a test", &dir.path().join("a/b"), u64::MAX / 2)
                .unwrap_err()
                .to_string();
            assert!(err.contains("disk space"), "{err}");
            check_disk("a test", dir.path(), 1).unwrap();
        }
    }
}
