//! Recording retention: a cap on the recording folder's total size (oldest files deleted
//! first), and back-off after write errors, so a full or failing disk costs one attempt per
//! back-off period instead of one per request.
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Longest back-off after repeated write errors.
const MAX_BACKOFF: Duration = Duration::from_secs(60);

pub struct Retention {
    /// Total bytes of `.mcap` files kept in the folder (0: no cap).
    pub max_total_bytes: u64,
    failures: u32,
    until: Option<Instant>,
}

impl Retention {
    pub fn new(max_total_bytes: u64) -> Self {
        Retention {
            max_total_bytes,
            failures: 0,
            until: None,
        }
    }

    /// Deletes the oldest recordings until the folder's total is within the cap, never
    /// `current` (the file being written); returns the deleted paths.
    pub fn prune(&self, files: &[PathBuf], current: Option<&Path>) -> Vec<PathBuf> {
        if self.max_total_bytes == 0 {
            return Vec::new();
        }
        let sized: Vec<(PathBuf, u64)> = files
            .iter()
            .filter_map(|p| Some((p.clone(), std::fs::metadata(p).ok()?.len())))
            .collect();
        let mut total: u64 = sized.iter().map(|(_, n)| n).sum();
        let mut deleted = Vec::new();
        for (path, len) in sized {
            if total <= self.max_total_bytes {
                break;
            }
            if Some(path.as_path()) == current {
                continue;
            }
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    total -= len;
                    deleted.push(path);
                }
                Err(e) => {
                    tracing::warn!(path = %path.display(), error = %e, "recording: cannot delete")
                }
            }
        }
        deleted
    }

    /// Whether writes are suspended after recent errors.
    pub fn backing_off(&self) -> bool {
        self.until.is_some_and(|t| Instant::now() < t)
    }

    /// A write failed: suspend writes for 1 s, doubling per consecutive failure up to 60 s.
    pub fn failed(&mut self) -> Duration {
        let wait = Duration::from_secs(1 << self.failures.min(6)).min(MAX_BACKOFF);
        self.failures += 1;
        self.until = Some(Instant::now() + wait);
        wait
    }

    pub fn succeeded(&mut self) {
        self.failures = 0;
        self.until = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prune_deletes_oldest_first_and_keeps_the_current_file() {
        let dir = std::env::temp_dir().join(format!("evadrive-retention-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let files: Vec<PathBuf> = (0..4)
            .map(|i| {
                let p = dir.join(format!("evadrive-{i}.mcap"));
                std::fs::write(&p, vec![0u8; 100]).unwrap();
                p
            })
            .collect();
        let r = Retention::new(250);
        let deleted = r.prune(&files, Some(&files[0]));
        assert_eq!(deleted, vec![files[1].clone(), files[2].clone()]);
        assert!(files[0].exists() && files[3].exists());
        assert!(Retention::new(0).prune(&files, None).is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn back_off_doubles_and_resets() {
        let mut r = Retention::new(0);
        assert!(!r.backing_off());
        assert_eq!(r.failed(), Duration::from_secs(1));
        assert_eq!(r.failed(), Duration::from_secs(2));
        assert!(r.backing_off());
        for _ in 0..10 {
            r.failed();
        }
        assert_eq!(r.failed(), MAX_BACKOFF);
        r.succeeded();
        assert!(!r.backing_off());
    }
}
