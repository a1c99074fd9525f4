//! Helpers shared by the end-to-end tests in this folder (test targets of the `mergebed`
//! package, so that `cargo test` builds the binary they start).

#![allow(dead_code)] // each test file uses its own subset

use std::path::PathBuf;

/// The `mergebed` binary cargo built for this test run.
pub fn mergebed_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_mergebed"))
}

/// The repository's scenario folder.
pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(name)
}

/// A fresh temporary folder for one test.
pub fn temp_dir(label: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mergebed-test-{label}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create temp dir");
    dir
}
