//! `mergebed report`: a run started by hand, role by role (as on several machines), gives the
//! same report as the launcher once its figures files are gathered in one folder; figures that
//! do not belong together are refused with what is wrong.

use crate::support::{
    comparable, free_port, mergebed_bin, scenario_path, sim_report, temp_dir, text, wait,
};
use mergebed_protocol::Mode;
use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

fn role(args: &[&str]) -> Child {
    Command::new(mergebed_bin())
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn report_of(figures: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(mergebed_bin())
        .arg("report")
        .arg(figures)
        .arg("--scenario")
        .arg(scenario_path("lab-5-robots.toml"))
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn figures_gathered_by_hand_make_the_launchers_report() {
    let dir = temp_dir("report");
    let figures = dir.join("figures");
    let scenario = scenario_path("lab-5-robots.toml");
    let scenario = scenario.to_str().unwrap();
    let figures_arg = figures.to_str().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let common = [
        "--run-id",
        "by-hand",
        "--scenario",
        scenario,
        "--figures",
        figures_arg,
    ];
    let with = |what: &[&str], net: &[&str]| {
        let mut a: Vec<&str> = what.to_vec();
        a.extend(common);
        a.extend(net);
        role(&a)
    };
    let mut children = vec![with(&["coordinator"], &["--listen", &endpoint])];
    children.push(with(&["plant"], &["--connect", &endpoint]));
    let ids: Vec<String> = (1..=5).map(|i| i.to_string()).collect();
    for id in &ids {
        children.push(with(&["vehicle", "--id", id], &["--connect", &endpoint]));
    }
    for c in children {
        assert!(
            wait(c, Duration::from_secs(120)).success(),
            "a role process failed"
        );
    }

    let out = dir.join("run");
    let r = report_of(&figures, &out, &[]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    assert!(text(&r.stdout).contains("run by-hand: event mode, lockstep clock"));
    let got: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(got["clock"], "lockstep");
    assert_eq!(
        comparable(got),
        comparable(sim_report("lab-5-robots.toml", Mode::Event))
    );
    for f in ["summary.md", "samples.csv", "plots/b_merge.svg"] {
        assert!(out.join(f).exists(), "{f}");
    }

    // Another scenario than the processes ran: refused, naming both hashes.
    let other = report_of(
        &figures,
        &dir.join("other"),
        &["--set", "control.alpha=0.4"],
    );
    assert_eq!(other.status.code(), Some(2));
    assert!(
        text(&other.stderr).contains("another scenario"),
        "{}",
        text(&other.stderr)
    );
    assert!(!dir.join("other").exists());

    // A vehicle's file missing: a warning, and the report of what is there.
    let partial = dir.join("partial");
    std::fs::create_dir_all(&partial).unwrap();
    for e in std::fs::read_dir(&figures).unwrap().flatten() {
        if e.file_name() != "vehicle-3.json" {
            std::fs::copy(e.path(), partial.join(e.file_name())).unwrap();
        }
    }
    std::fs::write(partial.join("notes.json"), b"{\"not\": \"figures\"}").unwrap();
    let r = report_of(&partial, &dir.join("partial-run"), &[]);
    assert!(r.status.success(), "{}", text(&r.stderr));
    let err = text(&r.stderr);
    assert!(err.contains("no figures from vehicle(s) 3"), "{err}");
    assert!(err.contains("notes.json: not a figures file"), "{err}");

    // No coordinator, or a figures file of another run: refused.
    std::fs::remove_file(partial.join("coordinator-0.json")).unwrap();
    let r = report_of(&partial, &dir.join("none"), &[]);
    assert_eq!(r.status.code(), Some(2));
    assert!(
        text(&r.stderr).contains("no coordinator figures"),
        "{}",
        text(&r.stderr)
    );
    std::fs::copy(
        figures.join("coordinator-0.json"),
        partial.join("coordinator-0.json"),
    )
    .unwrap();
    let plant = std::fs::read_to_string(partial.join("plant-0.json")).unwrap();
    std::fs::write(
        partial.join("plant-0.json"),
        plant.replace("\"run_id\":\"by-hand\"", "\"run_id\":\"another\""),
    )
    .unwrap();
    let r = report_of(&partial, &dir.join("mixed"), &[]);
    assert_eq!(r.status.code(), Some(2));
    assert!(
        text(&r.stderr).contains("of another run"),
        "{}",
        text(&r.stderr)
    );
}
