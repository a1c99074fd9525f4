//! Names that become key chunks and file names: run ids, host names, scenario names.
//!
//! A name is never a path. It is one key chunk of letters, digits, `-`, `_` and `.` that does
//! not start with a `.` (so never `.` or `..`, nor a hidden file), and [`join`] checks once more
//! after joining that the result is exactly one component inside its folder. Every place that
//! turns a name from a request, a scenario or a command line into a path goes through [`join`].

use std::path::{Component, Path, PathBuf};

/// The longest run id.
pub const RUN_ID_MAX: usize = 128;
/// The longest host name (a DNS label's limit).
pub const HOST_MAX: usize = 63;
/// The longest scenario name: a launcher's run id is `<name>-<mode>-<pid>-<16 hex>`, which must
/// stay within [`RUN_ID_MAX`].
pub const SCENARIO_MAX: usize = 64;

/// Checks that `name` is a name (see the module doc) of at most `max` bytes; the error says
/// what `what` is and what is allowed.
pub fn check(what: &str, name: &str, max: usize) -> Result<(), String> {
    let chars_ok = name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    let problem = if name.is_empty() {
        Some("is empty".to_string())
    } else if name.len() > max {
        Some(format!("is longer than {max} characters"))
    } else if !chars_ok {
        Some("has a character other than letters, digits, `-`, `_` and `.`".into())
    } else if name.starts_with('.') {
        Some("starts with `.` (`.` and `..` are paths, not names)".into())
    } else {
        None
    };
    match problem {
        None => Ok(()),
        Some(p) => Err(format!(
            "{what} `{}` {p}: a name is letters, digits, `-`, `_` and `.`, not starting with `.` \
             (at most {max})",
            name.escape_debug()
        )),
    }
}

/// A run id ([`check`], at most [`RUN_ID_MAX`], not starting with `-`).
pub fn check_run_id(id: &str) -> Result<(), String> {
    check("run id", id, RUN_ID_MAX)?;
    not_an_option("run id", id)
}

/// A host name ([`check`], at most [`HOST_MAX`], not starting with `-`).
pub fn check_host(name: &str) -> Result<(), String> {
    check("host name", name, HOST_MAX)?;
    not_an_option("host name", name)
}

/// Run ids and host names become arguments of a child's command line (`--run-id ID`, a host's
/// identity): never one that reads as an option.
fn not_an_option(what: &str, name: &str) -> Result<(), String> {
    if name.starts_with('-') {
        return Err(format!(
            "{what} `{}` starts with `-`: it would read as an option on a command line",
            name.escape_debug()
        ));
    }
    Ok(())
}

/// `base/<file>`, where `file` must be exactly one normal component (a name, or a name built
/// from names such as `vehicle-3.mcap`) and the joined path must stay directly inside `base`.
/// The check runs on the joined path, so whatever `file` holds, the result never leaves `base`.
pub fn join(base: &Path, file: &str) -> Result<PathBuf, String> {
    let joined = base.join(file);
    let inside = joined.parent() == Some(base)
        && matches!(
            Path::new(file).components().collect::<Vec<_>>().as_slice(),
            [Component::Normal(n)] if *n == std::ffi::OsStr::new(file)
        )
        && !file.starts_with('.')
        && !file.contains('\0');
    if inside {
        Ok(joined)
    } else {
        Err(format!(
            "`{}` is not a file name inside {}: refused",
            file.escape_debug(),
            base.display()
        ))
    }
}

/// Whether `path` is `base` itself or lies inside it, lexically (no `..` anywhere, no symlink
/// resolution): what the property tests assert of every path a component touches.
pub fn is_within(base: &Path, path: &Path) -> bool {
    path.starts_with(base)
        && !path
            .components()
            .any(|c| matches!(c, Component::ParentDir | Component::CurDir))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn names_that_are_paths_are_refused() {
        for bad in [
            "", ".", "..", "...", ".hidden", "a/b", "../x", "/abs", "a\0b", "a b", "é", "a\\b",
        ] {
            assert!(check_run_id(bad).is_err(), "{bad:?}");
            assert!(check_host(bad).is_err(), "{bad:?}");
        }
        for good in ["r1", "lab-5-robots-event-12-ab", "a.b", "A_b-9", "b..c"] {
            check_run_id(good).unwrap();
        }
        assert!(check_run_id(&"x".repeat(129)).is_err());
        assert!(check_host(&"x".repeat(64)).is_err());
        let e = check_run_id("..").unwrap_err();
        assert!(
            e.contains("run id `..`") && e.contains("not starting with `.`"),
            "{e}"
        );
        // A name becomes an argument of a child's command line: never one that reads as an
        // option.
        for option in ["-x", "--secure", "-"] {
            let e = check_host(option).unwrap_err();
            assert!(e.contains("starts with `-`"), "{e}");
            assert!(check_run_id(option).is_err(), "{option}");
        }
        check_host("b-1").unwrap();
    }

    #[test]
    fn join_stays_directly_inside_its_folder() {
        let base = Path::new("/work/agent");
        assert_eq!(join(base, "r1").unwrap(), base.join("r1"));
        assert_eq!(
            join(base, "vehicle-3.mcap").unwrap(),
            base.join("vehicle-3.mcap")
        );
        for bad in ["..", ".", "", "a/b", "/etc", "../x", "a/..", ".x", "x\0"] {
            let e = join(base, bad).unwrap_err();
            assert!(e.contains("refused"), "{bad:?}: {e}");
        }
    }

    proptest! {
        /// Whatever the text, a joined path is refused or is one component inside the folder.
        #[test]
        fn no_text_joins_outside(file in "\\PC{0,12}|[./a-z\\\\]{0,8}") {
            let base = Path::new("/work/agent");
            if let Ok(p) = join(base, &file) {
                prop_assert!(is_within(base, &p));
                prop_assert_eq!(p.parent(), Some(base));
            }
            if check_run_id(&file).is_ok() {
                prop_assert!(join(base, &file).is_ok());
            }
        }
    }
}
