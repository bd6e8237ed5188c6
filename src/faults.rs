//! Fault points: named places on the paths where a crash could lose data (a job's stages, the
//! moves of its artifacts, its commit, a callback's delivery, an upload's chunks and its
//! commit), where a test makes the process die or wait, to show that nothing is lost when a
//! machine does the same.
//!
//! The points are armed by the environment of the process, read once:
//! `LIDARMILL_FAULTS="POINT=ACTION[;POINT=ACTION...]"`, where `ACTION` is
//! - `kill` or `kill@N`: the process sends itself SIGKILL at the point's first (or N-th) pass,
//!   the way a power cut or the OOM killer stops it: no destructor, no flush, no unwinding;
//! - `hold:PATH`: at the point's first pass the process creates `PATH.reached` and waits until
//!   `PATH` exists (a test holds a job in a known state this way, then lets it go on).
//!
//! `POINT` is a name of [`POINTS`], or `stage:NAME` for the moment a job enters its stage
//! `NAME` (`reading`, `georeferencing`, ...: the stages of `jobs::kinds`). With the variable
//! unset, a point costs one atomic load. A name that is not a point, or an action that does
//! not parse, stops the process at start with a message (see [`arm_from_env`]): a fault test
//! that arms nothing would pass by accident.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

/// The environment variable that arms the points.
pub const ENV: &str = "LIDARMILL_FAULTS";

/// The points, in the order a job or an upload meets them. `stage:NAME` points come on top.
pub const POINTS: &[&str] = &[
    // a worker
    "job.claimed",
    "job.progress",
    "job.artifacts.moving",
    "job.artifacts.moved",
    "job.committed",
    // a worker on a line of a split job: claimed, and its end committed
    "task.claimed",
    "task.committed",
    // the callback dispatcher
    "callback.sent",
    "callback.recorded",
    // `serve`, uploads
    "upload.chunk.written",
    "upload.chunk.committed",
    "upload.stored",
    "upload.committed",
];

#[derive(Debug, Clone, PartialEq)]
enum Action {
    /// SIGKILL at the N-th pass (1-based).
    Kill(u64),
    /// Waits at the first pass until the file exists.
    Hold(std::path::PathBuf),
}

#[derive(Debug)]
struct Armed {
    point: String,
    action: Action,
    passes: AtomicU64,
}

static ARMED: OnceLock<Vec<Armed>> = OnceLock::new();

/// Parses a `LIDARMILL_FAULTS` value.
fn parse(spec: &str) -> Result<Vec<Armed>, String> {
    let mut out = Vec::new();
    for item in spec.split(';').map(str::trim).filter(|s| !s.is_empty()) {
        let (point, action) = item
            .split_once('=')
            .ok_or_else(|| format!("{ENV}: `{item}` is not POINT=ACTION"))?;
        let point = point.trim();
        let known = POINTS.contains(&point)
            || point.strip_prefix("stage:").is_some_and(|s| {
                !s.is_empty() && s.bytes().all(|b| b.is_ascii_lowercase() || b == b'_')
            });
        if !known {
            return Err(format!(
                "{ENV}: `{point}` is not a fault point (one of {} or stage:NAME)",
                POINTS.join(", ")
            ));
        }
        let action = match action.trim() {
            "kill" => Action::Kill(1),
            a if a.starts_with("kill@") => {
                let n: u64 = a[5..]
                    .parse()
                    .ok()
                    .filter(|n| *n >= 1)
                    .ok_or_else(|| format!("{ENV}: `{a}`: kill@N needs N >= 1"))?;
                Action::Kill(n)
            }
            a if a.starts_with("hold:") && a.len() > 5 => Action::Hold(a[5..].into()),
            a => {
                return Err(format!(
                    "{ENV}: `{a}` is not an action (kill, kill@N, hold:PATH)"
                ));
            }
        };
        out.push(Armed {
            point: point.to_string(),
            action,
            passes: AtomicU64::new(0),
        });
    }
    Ok(out)
}

/// Arms the points from `LIDARMILL_FAULTS`; the commands call it first. An unknown point or
/// action is an error naming it.
pub fn arm_from_env() -> Result<(), String> {
    let spec = std::env::var(ENV).unwrap_or_default();
    let armed = parse(&spec)?;
    if !armed.is_empty() {
        tracing::warn!(faults = %spec, "fault points armed");
        eprintln!("{ENV}={spec}: fault points armed");
    }
    let _ = ARMED.set(armed);
    Ok(())
}

/// The process passes the point `name`.
#[inline]
pub fn point(name: &str) {
    if let Some(armed) = ARMED.get()
        && !armed.is_empty()
    {
        pass(armed, name);
    }
}

/// A job enters its stage `stage`.
pub fn stage(stage: &str) {
    if let Some(armed) = ARMED.get()
        && !armed.is_empty()
    {
        pass(armed, &format!("stage:{stage}"));
    }
}

#[cold]
fn pass(armed: &[Armed], name: &str) {
    for a in armed.iter().filter(|a| a.point == name) {
        let n = a.passes.fetch_add(1, Ordering::SeqCst) + 1;
        match &a.action {
            Action::Kill(at) if n == *at => {
                eprintln!("{ENV}: SIGKILL at {name} (pass {n})");
                // SAFETY: kill(2) on our own pid; it does not return for SIGKILL
                unsafe {
                    libc::kill(libc::getpid(), libc::SIGKILL);
                }
            }
            Action::Hold(path) if n == 1 => {
                let mut reached = path.as_os_str().to_owned();
                reached.push(".reached");
                let _ = std::fs::write(&reached, name);
                while !path.exists() {
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spec_arms_named_points_with_kill_at_a_pass_or_a_hold() {
        let a = parse("job.claimed=kill; stage:writing_las=kill@3;upload.stored=hold:/tmp/x")
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(a.len(), 3);
        assert_eq!(
            (a[0].point.as_str(), &a[0].action),
            ("job.claimed", &Action::Kill(1))
        );
        assert_eq!(a[1].point, "stage:writing_las");
        assert_eq!(a[1].action, Action::Kill(3));
        assert_eq!(a[2].action, Action::Hold("/tmp/x".into()));
        assert!(parse("").map(|v| v.is_empty()).unwrap_or(false));
    }

    #[test]
    fn an_unknown_point_or_action_is_refused_by_name() {
        let e = parse("job.clamed=kill").err().unwrap_or_default();
        assert!(e.contains("`job.clamed` is not a fault point"), "{e}");
        let e = parse("job.claimed=explode").err().unwrap_or_default();
        assert!(e.contains("`explode` is not an action"), "{e}");
        let e = parse("job.claimed=kill@0").err().unwrap_or_default();
        assert!(e.contains("kill@N needs N >= 1"), "{e}");
        assert!(parse("job.claimed").is_err());
        assert!(parse("stage:=kill").is_err());
    }

    #[test]
    fn a_hold_waits_for_its_file_and_marks_that_it_was_reached() {
        let dir = std::env::temp_dir().join(format!("lidarmill-faults-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{e}"));
        let go = dir.join("go");
        let armed =
            parse(&format!("job.claimed=hold:{}", go.display())).unwrap_or_else(|e| panic!("{e}"));
        let t = std::thread::spawn(move || pass(&armed, "job.claimed"));
        let reached = dir.join("go.reached");
        let t0 = std::time::Instant::now();
        while !reached.exists() {
            assert!(t0.elapsed().as_secs() < 10, "never reached");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
        assert!(!t.is_finished(), "the hold let go before its file existed");
        std::fs::write(&go, b"").unwrap_or_else(|e| panic!("{e}"));
        t.join().unwrap_or_else(|_| panic!("the hold panicked"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
