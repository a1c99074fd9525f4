//! The README's two commands share one build: every crate the main command builds, the test
//! command builds with the same features (so neither rebuilds zenoh after the other). Read from
//! cargo's own resolution (`cargo tree`) of each command's packages, as README.md gives them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::Command;

/// Each package (name and version) with the feature sets it is built with, as `cargo tree`
/// resolves `args`.
fn resolved(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .arg("tree")
        .arg("--manifest-path")
        .arg(root.join("Cargo.toml"))
        .args(["--offline", "--prefix", "none", "--format", "{p}|{f}"])
        .args(args)
        .output()
        .expect("run cargo tree");
    assert!(
        out.status.success(),
        "cargo tree {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut map: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Some((package, features)) = line.split_once('|') else {
            continue;
        };
        // `name vX.Y.Z [(path)] [(*)]`: the name and version identify it.
        let id: Vec<&str> = package.split_whitespace().take(2).collect();
        let features = features.trim_end_matches(" (*)").trim();
        map.entry(id.join(" "))
            .or_default()
            .insert(features.to_string());
    }
    map
}

#[test]
fn the_readme_commands_build_every_shared_crate_with_the_same_features() {
    let readme =
        std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../README.md"))
            .unwrap();
    // The commands this test stands for.
    assert!(readme.contains("cargo run --release -p mergebed -- run"));
    assert!(readme.contains("cargo test --release --workspace"));
    // `run -p mergebed`: mergebed's normal and build dependencies; `test --workspace`: every
    // member's, dev-dependencies too.
    let run = resolved(&["-p", "mergebed", "-e", "normal,build"]);
    let test = resolved(&["--workspace", "-e", "normal,build,dev"]);
    let mut differ = Vec::new();
    for (package, features) in &run {
        match test.get(package) {
            Some(t) if t != features => {
                differ.push(format!("{package}: run {features:?}, test {t:?}"))
            }
            Some(_) => {}
            None => differ.push(format!("{package}: only the main command builds it")),
        }
    }
    assert!(
        run.len() > 300,
        "{} packages: cargo tree said little",
        run.len()
    );
    assert!(
        differ.is_empty(),
        "the two README commands would build these crates twice (add the test build's features \
         to workspace-hack/Cargo.toml):\n{}",
        differ.join("\n")
    );
}
