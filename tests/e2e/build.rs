//! The README's two commands share one build: every crate the main command builds, the test
//! command builds with the same features (so neither rebuilds zenoh after the other). Read from
//! cargo's own resolution (`cargo tree`) of each command's packages, as README.md gives them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::Command;

/// The workspace's root folder.
fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `cargo <sub> --manifest-path <workspace> --offline <args>`, which must succeed: its stdout.
fn cargo(sub: &str, args: &[&str]) -> Vec<u8> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .arg(sub)
        .arg("--manifest-path")
        .arg(workspace().join("Cargo.toml"))
        .arg("--offline")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run cargo {sub}: {e}"));
    assert!(
        out.status.success(),
        "cargo {sub} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Each package (name and version) with the feature sets it is built with, as `cargo tree`
/// resolves `args`.
fn resolved(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let mut all = vec!["--prefix", "none", "--format", "{p}|{f}"];
    all.extend(args);
    let out = cargo("tree", &all);
    let mut map: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8_lossy(&out).lines() {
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

/// docs/architecture.md's table of what each crate may depend on, against the manifests (cargo's
/// own reading of them, `cargo metadata`): every crate has a row; every dependency of a crate is
/// named in its row (a mergebed crate in backticks, an outside crate by its name); nothing its row
/// says it never depends on (a mergebed crate, zenoh, tokio, foxglove) is a dependency.
#[test]
fn the_architecture_crate_table_matches_the_manifests() {
    let root = workspace();
    let out = cargo("metadata", &["--no-deps", "--format-version", "1"]);
    let meta: serde_json::Value = serde_json::from_slice(&out).unwrap();
    // The table's name of a package: `mergebed-run` is `run`, the binary's package is `cli`.
    let short = |package: &str| -> String {
        match package {
            "mergebed" => "cli".into(),
            p => p.strip_prefix("mergebed-").unwrap_or(p).to_string(),
        }
    };
    let mut deps: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for p in meta["packages"].as_array().unwrap() {
        let name = short(p["name"].as_str().unwrap());
        if name == "workspace-hack" {
            continue; // features only, no code (README, Layout)
        }
        let normal = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null())
            .map(|d| short(d["name"].as_str().unwrap()))
            .filter(|d| d != "workspace-hack")
            .collect();
        deps.insert(name, normal);
    }
    let ours: BTreeSet<String> = deps.keys().cloned().collect();

    let doc = std::fs::read_to_string(root.join("docs/architecture.md")).unwrap();
    let start = doc
        .find("| crate | may depend on | never |")
        .expect("the crate table in docs/architecture.md");
    let words = |cell: &str| -> BTreeSet<String> {
        cell.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-' || c == '_'))
            .filter(|w| !w.is_empty())
            .map(str::to_string)
            .collect()
    };
    let quoted = |cell: &str| -> BTreeSet<String> {
        cell.split('`')
            .skip(1)
            .step_by(2)
            .map(str::to_string)
            .collect()
    };
    let mut rows = BTreeSet::new();
    for line in doc[start..].lines().skip(2) {
        let Some(line) = line.strip_prefix('|') else {
            break;
        };
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let (crates, may, never) = (cells[0], cells[1], cells[2]);
        let named: BTreeSet<String> = quoted(crates).intersection(&ours).cloned().collect();
        assert!(!named.is_empty(), "a row of no crate: {line}");
        let mut forbidden: BTreeSet<String> = quoted(never).intersection(&ours).cloned().collect();
        if never.contains("the role crates") {
            forbidden.extend(["plant", "vehicle", "coordinator"].map(String::from));
        }
        if never.contains("each other") {
            forbidden.extend(named.iter().cloned());
        }
        let never_words = words(never);
        for outside in ["zenoh", "tokio", "foxglove"] {
            if never_words.contains(outside) {
                forbidden.insert(outside.into());
            }
        }
        let allowed: BTreeSet<String> = quoted(may)
            .intersection(&ours)
            .cloned()
            .chain(words(may).into_iter().filter(|w| !ours.contains(w)))
            .collect();
        for c in &named {
            assert!(rows.insert(c.clone()), "{c} has two rows");
            for d in &deps[c] {
                assert!(
                    allowed.contains(d),
                    "{c} depends on {d}, which its row in docs/architecture.md does not name: {line}"
                );
                assert!(
                    !forbidden.contains(d),
                    "{c} depends on {d}, which its row says it never does: {line}"
                );
            }
        }
    }
    assert_eq!(rows, ours, "crates without a row in docs/architecture.md");
}
