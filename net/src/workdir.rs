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
//!   ([`WorkDir::open`]), and so is one below a folder that another user could change (each
//!   ancestor of its real path must be this user's or root's, and writable by others only with
//!   the sticky bit, as `/tmp` is); one the agent makes is mode 0700;
//! - a run's folder is made fresh (mode 0700) after any old one was removed, and a failure to
//!   remove is an error, not a folder reused; files are created new (`O_EXCL`, `O_NOFOLLOW`);
//! - an agent removes only folders it made: each run folder holds a marker ([`MARKER`]) from
//!   its first moment, and a folder of the run's name without one is refused, never removed
//!   (`--work ~` must not cost the user a folder named like a run id);
//! - an exclusive lock (`<work>/.lock`) keeps a second agent out, and the runs' folders left
//!   by an agent that was killed (its keys among them) are removed when the next one starts.

use std::fs::{DirBuilder, File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

/// The lock file that keeps a second agent out of a work folder.
const LOCK: &str = ".lock";

/// The file that marks a folder as a run folder an agent made (and may remove).
pub const MARKER: &str = ".mergebed-run";

/// Whether `dir` is a run folder an agent made: a real folder holding the marker.
fn is_run_folder(dir: &Path) -> bool {
    std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir())
        && std::fs::symlink_metadata(dir.join(MARKER)).is_ok_and(|m| m.is_file())
}

/// Refuses `dir` if another user could replace it or anything above it: every ancestor of its
/// real path must belong to this user or root, and be writable by others only if sticky.
fn check_ancestors(dir: &Path) -> Result<(), String> {
    // SAFETY: geteuid(2) has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let mut at = dir.parent();
    while let Some(a) = at {
        let meta = std::fs::symlink_metadata(a).map_err(|e| format!("{}: {e}", a.display()))?;
        let mode = meta.permissions().mode();
        let open = mode & 0o022 != 0 && mode & 0o1000 == 0;
        if (meta.uid() != me && meta.uid() != 0) || open {
            return Err(format!(
                "work folder {}: {} (uid {}, mode {:04o}) could be changed by another user: \
                 give a --work below folders only this user or root can change",
                dir.display(),
                a.display(),
                meta.uid(),
                mode & 0o7777
            ));
        }
        at = a.parent();
    }
    Ok(())
}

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
        // From here on the real path: no component of it can be swapped by another user.
        let path = &std::fs::canonicalize(path)
            .map_err(|e| format!("work folder {}: {e}", path.display()))?;
        check_ancestors(path)?;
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
            // Only what an agent made: a folder named by a run id, holding the marker.
            if mergebed_protocol::names::check_run_id(&name).is_ok() && is_run_folder(&entry.path())
            {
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

/// Makes a run's folder `dir` anew, mode 0700, marked as a run folder: an old run folder at
/// that name is removed first, and a failure to remove is an error. Anything else at that name
/// (a folder the agent did not make, a file, a symlink) is refused and left as it is.
pub fn fresh_dir(dir: &Path) -> Result<(), String> {
    if is_run_folder(dir) {
        std::fs::remove_dir_all(dir)
            .map_err(|e| format!("cannot remove the old {}: {e}", dir.display()))?;
    } else if std::fs::symlink_metadata(dir).is_ok() {
        return Err(format!(
            "{} exists and is no run folder of an agent's (no {MARKER} in it): refused, it is \
             left as it is",
            dir.display()
        ));
    }
    private_dir(dir)?;
    write_new(&dir.join(MARKER), b"", 0o600)
}

/// Removes a run folder an agent made (marked), keys and all; anything else at `dir` is left
/// alone. Nothing there is fine; a failure to remove is an error naming the folder.
pub fn remove_run_folder(dir: &Path) -> Result<(), String> {
    if !is_run_folder(dir) {
        return Ok(());
    }
    std::fs::remove_dir_all(dir).map_err(|e| {
        format!(
            "cannot remove {} (it may hold the run's keys): {e}",
            dir.display()
        )
    })
}

/// Makes one folder (it must not exist), mode 0700.
pub fn private_dir(dir: &Path) -> Result<(), String> {
    DirBuilder::new()
        .mode(0o700)
        .create(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))
}

/// Writes a new file, mode `mode`, to disk: never through a symlink, never over an existing
/// file (the agent's run files, a certificate set's keys).
pub fn write_new(path: &Path, bytes: &[u8], mode: u32) -> Result<(), String> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .custom_flags(libc::O_NOFOLLOW)
        .open(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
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
        // A killed agent's run folder (its keys) goes when the next one starts; files and
        // folders it did not make stay, whatever their names.
        fresh_dir(&work.join("run-1")).unwrap();
        std::fs::create_dir_all(work.join("run-1/certs")).unwrap();
        std::fs::write(work.join("run-1/certs/vehicle-1.key"), "key").unwrap();
        std::fs::write(work.join("notes.txt"), "mine").unwrap();
        std::fs::create_dir_all(work.join("Documents")).unwrap();
        std::fs::write(work.join("Documents/thesis.tex"), "mine").unwrap();
        let (_held, removed) = WorkDir::open(&work).unwrap();
        assert_eq!(removed, ["run-1"]);
        assert!(!work.join("run-1").exists());
        assert!(work.join("notes.txt").exists());
        assert!(work.join("Documents/thesis.tex").exists());
        // Nor does a run named like the user's folder remove it.
        let e = fresh_dir(&work.join("Documents")).unwrap_err();
        assert!(e.contains("is no run folder"), "{e}");
        assert!(work.join("Documents/thesis.tex").exists());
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
        // A private folder below one that others may write (and that is not sticky).
        let below = open.join("w");
        let e = WorkDir::open(&below).unwrap_err();
        assert!(e.contains("could be changed by another user"), "{e}");
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn files_are_never_written_through_a_symlink_nor_over_a_file() {
        let base = temp("nofollow");
        std::fs::create_dir_all(&base).unwrap();
        let victim = base.join("victim");
        std::fs::write(&victim, "victim").unwrap();
        let run = base.join("run");
        fresh_dir(&run).unwrap();
        std::os::unix::fs::symlink(&victim, run.join("scenario.toml")).unwrap();
        // The old run folder and its planted link go; the new folder is private, with only
        // its marker.
        fresh_dir(&run).unwrap();
        assert_eq!(std::fs::read_dir(&run).unwrap().count(), 1);
        write_new(&run.join("scenario.toml"), b"scenario", 0o644).unwrap();
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "victim");
        std::os::unix::fs::symlink(&victim, run.join("link")).unwrap();
        assert!(write_new(&run.join("link"), b"x", 0o644).is_err());
        assert!(write_new(&run.join("scenario.toml"), b"x", 0o644).is_err());
        assert_eq!(std::fs::read_to_string(&victim).unwrap(), "victim");
        // A run folder that is a link (even to a marked folder) is refused, never followed.
        let elsewhere = base.join("elsewhere");
        fresh_dir(&elsewhere).unwrap();
        std::fs::write(elsewhere.join("keep"), "keep").unwrap();
        let linked = base.join("linked-run");
        std::os::unix::fs::symlink(&elsewhere, &linked).unwrap();
        assert!(fresh_dir(&linked).is_err());
        assert!(elsewhere.join("keep").exists());
        assert!(std::fs::symlink_metadata(&linked)
            .unwrap()
            .file_type()
            .is_symlink());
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
