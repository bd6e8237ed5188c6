//! Leftovers on the disk that no row names, and their removal.
//!
//! A crash (or a database that went away) between a file's bytes and the row that names it
//! leaves the bytes behind, invisible through the API (RELIABILITY.md): the temporary file of a
//! `PUT` cut off (`uploads/put-*.tmp`), the gathered bytes of a resumable upload whose row is no
//! longer open (`uploads/<id>.part`), a file renamed into `files/<flight>/` whose row never
//! committed, and a file that a committed upload replaced but had not yet removed. The sweep
//! removes those, but only when they were last written longer ago than its age bound: a file
//! being written, or renamed into place a moment ago and about to be committed, is recent,
//! because a rename keeps the time the bytes were written and those bytes were written just
//! before it. When the files are in a bucket, its objects under `files/` that no row names are
//! swept by the same rule, by the listing's `LastModified`.

use super::{Result, Store, on_db};
use std::collections::HashSet;
use std::path::Path;
use std::time::{Duration, SystemTime};

/// What one sweep removed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Swept {
    pub files: u64,
    pub bytes: u64,
}

/// A regular file last written before `cutoff`: its size; `None` for a recent file, a folder,
/// or one that cannot be read (left alone).
fn old_file(p: &Path, cutoff: SystemTime) -> Option<u64> {
    let m = std::fs::symlink_metadata(p).ok()?;
    (m.is_file() && m.modified().ok()? < cutoff).then_some(m.len())
}

impl Store {
    /// Removes the leftovers (see the module) last written more than `older_than` ago.
    pub async fn sweep_leftovers(&self, older_than: Duration) -> Result<Swept> {
        let cutoff = SystemTime::now()
            .checked_sub(older_than)
            .unwrap_or(SystemTime::UNIX_EPOCH);
        // read before the folders are: a file renamed in after this read is recent
        let (named, open): (HashSet<String>, HashSet<String>) = on_db!(self, pool => {
            let named = sqlx::query_scalar::<_, String>("SELECT path FROM files")
                .fetch_all(pool)
                .await?;
            let open = sqlx::query_scalar::<_, String>("SELECT id FROM uploads WHERE state = 'open'")
                .fetch_all(pool)
                .await?;
            (named.into_iter().collect(), open.into_iter().collect())
        });
        let mut swept = Swept::default();
        let mut remove = |p: &Path, bytes: u64| {
            if std::fs::remove_file(p).is_ok() {
                swept.files += 1;
                swept.bytes += bytes;
            }
        };
        for flight in std::fs::read_dir(self.path("files"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let flight_name = flight.file_name().to_string_lossy().into_owned();
            for f in std::fs::read_dir(flight.path())
                .into_iter()
                .flatten()
                .flatten()
            {
                let rel = format!("files/{flight_name}/{}", f.file_name().to_string_lossy());
                if !named.contains(&rel)
                    && let Some(bytes) = old_file(&f.path(), cutoff)
                {
                    remove(&f.path(), bytes);
                }
            }
        }
        for f in std::fs::read_dir(self.path("uploads"))
            .into_iter()
            .flatten()
            .flatten()
        {
            let name = f.file_name().to_string_lossy().into_owned();
            let leftover = if let Some(id) = name.strip_suffix(".part") {
                !open.contains(id)
            } else {
                name.starts_with("put-") && name.ends_with(".tmp")
            };
            if leftover && let Some(bytes) = old_file(&f.path(), cutoff) {
                remove(&f.path(), bytes);
            }
        }
        if !self.storage_in_data_dir() {
            self.sweep_stored_files(&named, cutoff, &mut swept).await?;
        }
        Ok(swept)
    }

    /// The files' objects in a bucket that no row names and that were last written before
    /// `cutoff` (an object whose time the listing does not give is kept).
    async fn sweep_stored_files(
        &self,
        named: &HashSet<String>,
        cutoff: SystemTime,
        swept: &mut Swept,
    ) -> Result<()> {
        let cutoff_ms = cutoff
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        let storage = self.storage();
        for o in storage.list(super::FILES_FOLDER).await? {
            if !named.contains(&o.key) && o.modified_ms.is_some_and(|t| t < cutoff_ms) {
                storage.delete(&o.key).await?;
                swept.files += 1;
                swept.bytes += o.bytes;
            }
        }
        Ok(())
    }
}
