//! An agent's work folder: private to the user the agent runs as, held by one agent at a time,
//! and written without following symbolic links.
//!
//! The agent keeps each run's scenario, figures, recordings and (in a secure run) every
//! process's private key in `<work>/<run id>`. Another local user who could write there, or who
//! made the folder first, could plant a symlink the agent would write through (an
//! `authorized_keys` line, in the report that led to this module), or read the keys. So:
//! - the default folder is under the user's own runtime or state folder, never a predictable
//!   name in a world-writable one ([`default_work`]);
//! - a folder owned by another user, writable by group or others, or a symlink, is refused
//!   ([`WorkDir::open`]), and one the agent makes is mode 0700;
//! - a run's folder is made fresh (mode 0700) after any old one was removed, and a failure to
//!   remove is an error, not a folder reused; files are created new (`O_EXCL`, `O_NOFOLLOW`);
//! - an exclusive lock (`<work>/.lock`) keeps a second agent out, and the runs' folders left
//!   by an agent that was killed (its keys among them) are removed when the next one starts.

use std::fs::{DirBuilder, File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

/// The lock file that keeps a second agent out of a work folder.
const LOCK: &str = ".lock";

/// Where an agent named `name` works without `--work`: `$XDG_RUNTIME_DIR/mergebed/host-<name>`
/// when the user has a runtime folder (private, per login, on tmpfs), else
/// `$HOME/.local/state/mergebed/host-<name>`. Never under the shared temporary folder.
pub fn default_work(name: &str) -> Result<PathBuf, String> {
    let private = |var: &str| {
        std::env::var_os(var)
            .map(PathBuf::from)
            .filter(|p| p.is_absolute() && check_private(p, var).is_ok())
    };
    if let Some(run) = private("XDG_RUNTIME_DIR") {
        return Ok(run.join("mergebed").join(format!("host-{name}")));
    }
    match std::env::var_os("HOME").map(PathBuf::from) {
        Some(home) if home.is_absolute() => Ok(home
            .join(".local/state/mergebed")
            .join(format!("host-{name}"))),
        _ => Err(
            "no private folder for the agent's files (neither XDG_RUNTIME_DIR nor HOME is set): \
             give --work DIR, a folder only this user can write"
                .into(),
        ),
    }
}

/// Refuses `dir` unless it is a real folder (not a symlink) of this user that nobody else may
/// write; `what` names it in the error.
fn check_private(dir: &Path, what: &str) -> Result<(), String> {
    let meta =
        std::fs::symlink_metadata(dir).map_err(|e| format!("{what} {}: {e}", dir.display()))?;
    if meta.file_type().is_symlink() {
        return Err(format!(
            "{what} {} is a symbolic link: refused (give the folder itself)",
            dir.display()
        ));
    }
    if !meta.is_dir() {
        return Err(format!("{what} {} is not a folder", dir.display()));
    }
    // SAFETY: geteuid(2) has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    if meta.uid() != me {
        return Err(format!(
            "{what} {} belongs to uid {}, not to this user (uid {me}): refused, another user \
             could have planted links in it",
            dir.display(),
            meta.uid()
        ));
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o022 != 0 {
        return Err(format!(
            "{what} {} is writable by others (mode {mode:03o}): refused; `chmod go-w` it or give \
             a private folder",
            dir.display()
        ));
    }
    Ok(())
}

/// An agent's work folder, checked and locked for as long as this lives.
#[derive(Debug)]
pub struct WorkDir {
    path: PathBuf,
    _lock: File,
}

impl WorkDir {
    /// Makes `path` (mode 0700, its missing parents too) if it is not there, checks it is
    /// private, takes its lock, and removes the run folders a previous agent left (returned by
    /// name). Every problem is an error naming the folder.
    pub fn open(path: &Path) -> Result<(WorkDir, Vec<String>), String> {
        if std::fs::symlink_metadata(path).is_err() {
            DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(path)
                .map_err(|e| format!("work folder {}: {e}", path.display()))?;
        }
        check_private(path, "work folder")?;
        let lock_path = path.join(LOCK);
        let lock = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&lock_path)
            .map_err(|e| format!("{}: {e}", lock_path.display()))?;
        // SAFETY: flock(2) on a descriptor this function owns.
        if unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            return Err(format!(
                "work folder {} is in use by another agent (it holds {}): give each agent its own \
                 --work",
                path.display(),
                lock_path.display()
            ));
        }
        let mut removed = Vec::new();
        let entries =
            std::fs::read_dir(path).map_err(|e| format!("work folder {}: {e}", path.display()))?;
        for entry in entries {
            let entry = entry.map_err(|e| format!("work folder {}: {e}", path.display()))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
            // Only what an agent makes: a folder named by a run id.
            if is_dir && mergebed_protocol::names::check_run_id(&name).is_ok() {
                std::fs::remove_dir_all(entry.path()).map_err(|e| {
                    format!(
                        "cannot remove {}, left by an earlier agent (it may hold a run's keys): {e}",
                        entry.path().display()
                    )
                })?;
                removed.push(name);
            }
        }
        Ok((
            WorkDir {
                path: path.to_path_buf(),
                _lock: lock,
            },
            removed,
        ))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Makes a run's folder `dir` anew, mode 0700: whatever was at that name is removed first (a
/// symlink as a link, never followed), and a failure to remove is an error.
pub fn fresh_dir(dir: &Path) -> Result<(), String> {
    match std::fs::symlink_metadata(dir) {
        Ok(meta) if meta.is_dir() => std::fs::remove_dir_all(dir),
        Ok(_) => std::fs::remove_file(dir),
        Err(_) => Ok(()),
    }
    .map_err(|e| format!("cannot remove the old {}: {e}", dir.display()))?;
    private_dir(dir)
}

/// Makes one folder (it must not exist), mode 0700.
pub fn private_dir(dir: &Path) -> Result<(), String> {
    DirBuilder::new()
        .mode(0o700)
        .create(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))
}

/// Writes a new file, mode `mode`: never through a symlink, never over an existing file.
pub fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<(), String> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    f.write_all(bytes)
        .map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(label: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "mergebed-workdir-{label}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_new_work_folder_is_private_locked_and_cleared_of_old_runs() {
        let base = temp("open");
        let work = base.join("a/work");
        let (held, removed) = WorkDir::open(&work).unwrap();
        assert!(removed.is_empty());
        let mode = std::fs::metadata(&work).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        // A second agent is kept out while the first holds it.
        let e = WorkDir::open(&work).unwrap_err();
        assert!(e.contains("in use by another agent"), "{e}");
        drop(held);
        // A killed agent's run folder (its keys) goes when the next one starts; files that are
        // no run's stay.
        std::fs::create_dir_all(work.join("run-1/certs")).unwrap();
        std::fs::write(work.join("run-1/certs/vehicle-1.key"), "key").unwrap();
        std::fs::write(work.join("notes.txt"), "mine").unwrap();
        let (_held, removed) = WorkDir::open(&work).unwrap();
        assert_eq!(removed, ["run-1"]);
        assert!(!work.join("run-1").exists());
        assert!(work.join("notes.txt").exists());
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn a_folder_others_can_write_or_a_symlink_is_refused() {
        let base = temp("refuse");
        let open = base.join("open");
        std::fs::create_dir_all(&open).unwrap();
        std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = WorkDir::open(&open).unwrap_err();
        assert!(e.contains("writable by others (mode 777)"), "{e}");
        let link = base.join("link");
        std::os::unix::fs::symlink(&open, &link).unwrap();
        let e = WorkDir::open(&link).unwrap_err();
        assert!(e.contains("is a symbolic link"), "{e}");
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn files_are_never_written_through_a_symlink_nor_over_a_file() {
        let base = temp("nofollow");
        std::fs::create_dir_all(&base).unwrap();
        let victim = base.join("victim");
        std::fs::write(&victim, "victim").unwrap();
        let run = base.join("run");
        std::fs::create_dir_all(&run).unwrap();
        std::os::unix::fs::symlink(&victim, run.join("scenario.toml")).unwrap();
        // The old run folder and its planted link go; the new folder is empty and private.
        fresh_dir(&run).unwrap();
        write_new(&run.join("scenario.toml"), b"scenario", 0o644).unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "victim");
        std::os::unix::fs::symlink(&victim, run.join("link")).unwrap();
        assert!(write_new(&run.join("link"), b"x", 0o644).is_err());
        assert!(write_new(&run.join("scenario.toml"), b"x", 0o644).is_err());
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "victim");
        // A run folder that is itself a link is removed as a link.
        let elsewhere = base.join("elsewhere");
        std::fs::create_dir_all(&elsewhere).unwrap();
        std::fs::write(elsewhere.join("keep"), "keep").unwrap();
        let linked = base.join("linked-run");
        std::os::unix::fs::symlink(&elsewhere, &linked).unwrap();
        fresh_dir(&linked).unwrap();
        assert!(elsewhere.join("keep").exists());
        assert!(std::fs::symlink_metadata(&linked).unwrap().is_dir());
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn the_default_folder_is_under_the_users_own_folders() {
        // Not under the shared temporary folder, whatever TMPDIR says.
        let w = default_work("b").unwrap();
        assert!(w.ends_with("mergebed/host-b"), "{}", w.display());
        assert!(!w.starts_with(std::env::temp_dir()), "{}", w.display());
    }
}
