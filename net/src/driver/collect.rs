//! `mergebed report`: one run folder from figures gathered by hand. Processes started on their
//! own (`mergebed coordinator|plant|vehicle ... --figures DIR`, e.g. on several machines) each
//! leave a figures file; copied into one folder, they make the same report as `mergebed run`
//! writes, once they are checked to be of one run and of the scenario given.

use mergebed_common::arrivals;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::keys::Member;
use mergebed_run::assemble::{self, RunInfo};
use mergebed_run::figures::{self, ProcessFigures, RunStamp};
use mergebed_run::output::RunData;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A report assembled from a figures folder, and what the user should know about it.
pub struct Gathered {
    pub run: RunStamp,
    pub data: RunData,
    /// Files skipped and processes missing (the report is still written without them).
    pub warnings: Vec<String>,
}

/// Reads every `*.json` figures file in `dir` and assembles the run's report. Refused, with
/// what is wrong: no figures at all, figures of several runs or of another scenario, no
/// coordinator or a missing plant (the ground truth is theirs), two files for one process, a
/// vehicle the scenario does not have. A missing vehicle process (killed, or its file not
/// copied) and a file that does not parse are warnings.
pub fn from_figures(dir: &Path, scenario: &Scenario) -> Result<Gathered, String> {
    let shown = dir.display();
    let (by_member, mut warnings) = read_all(dir)?;
    if by_member.is_empty() {
        return Err(format!(
            "{shown} holds no figures files (the <role>-<id>.json files that processes started with --figures write)"
        ));
    }
    let run = one_run(dir, &by_member, scenario)?;
    let missing_plants: Vec<String> = (0..run.plants)
        .filter(|p| !by_member.contains_key(&Member::Plant(*p)))
        .map(|p| ProcessFigures::file_name_of(Member::Plant(p)))
        .collect();
    if !missing_plants.is_empty() {
        return Err(format!(
            "{shown} lacks the figures of {} (the ground truth of their bodies is in them)",
            missing_plants.join(", ")
        ));
    }
    let schedule = arrivals::schedule(scenario);
    let scheduled: BTreeSet<u32> = schedule.iter().map(|a| a.vehicle).collect();
    for (path, f) in by_member.values() {
        match f.member {
            Member::Vehicle(v) if !scheduled.contains(&v) => {
                return Err(format!(
                    "{} is of vehicle {v}, which scenario {} does not have",
                    path.display(),
                    scenario.name
                ));
            }
            Member::Plant(p) if p >= run.plants => {
                return Err(format!(
                    "{} is of plant {p}, but the run had {} plant(s)",
                    path.display(),
                    run.plants
                ));
            }
            _ => {}
        }
    }
    let absent: Vec<String> = scheduled
        .iter()
        .filter(|v| !by_member.contains_key(&Member::Vehicle(**v)))
        .map(|v| v.to_string())
        .collect();
    if !absent.is_empty() {
        warnings.push(format!(
            "no figures from vehicle(s) {}: their QPs and messages are not counted (killed, or the files were not copied here)",
            absent.join(", ")
        ));
    }
    let info = RunInfo {
        scenario: scenario.clone(),
        mode: run.mode,
        clock: run.clock,
        schedule,
        // The processes' wall time is not in their figures.
        wall_s: 0.0,
        interrupted: false,
        keep_traces: true,
    };
    let processes = by_member.into_values().map(|(_, f)| f).collect();
    Ok(Gathered {
        run,
        data: assemble::from_processes(&info, processes),
        warnings,
    })
}

/// A run's figures files by member, each with its path.
type ByMember = BTreeMap<Member, (PathBuf, ProcessFigures)>;

/// Every figures file in `dir`, by member (two of one member are refused); a file that does not
/// parse is a warning.
fn read_all(dir: &Path) -> Result<(ByMember, Vec<String>), String> {
    let shown = dir.display();
    let paths = figures::files_in(dir).map_err(|e| format!("cannot read {shown}: {e}"))?;
    let mut warnings = Vec::new();
    let mut by_member = ByMember::new();
    for path in paths {
        let figures = match figures::read_file(&path) {
            Ok(f) => f,
            Err(e) => {
                warnings.push(format!(
                    "ignoring {}: not a figures file ({e})",
                    path.display()
                ));
                continue;
            }
        };
        if let Some((first, _)) = by_member.get(&figures.member) {
            return Err(format!(
                "{} and {} are both figures of {}: keep the one of this run",
                first.display(),
                path.display(),
                figures.member
            ));
        }
        by_member.insert(figures.member, (path, figures));
    }
    Ok((by_member, warnings))
}

/// The run the figures are of: the coordinator's stamp, which every stamped file must carry,
/// of `scenario` (its hash) and of a plant count it allows.
fn one_run(dir: &Path, by_member: &ByMember, scenario: &Scenario) -> Result<RunStamp, String> {
    let shown = dir.display();
    let Some((path, coordinator)) = by_member.get(&Member::Coordinator) else {
        return Err(format!(
            "{shown} has no coordinator figures ({}): the report needs them (the queue, the crossings, the lost vehicles)",
            ProcessFigures::file_name_of(Member::Coordinator)
        ));
    };
    let run = coordinator.run.clone().ok_or_else(|| {
        format!(
            "{} does not say which run it is of (written by a build before run stamps)",
            path.display()
        )
    })?;
    // One run: every stamped file must carry the coordinator's stamp.
    for (path, f) in by_member.values() {
        if let Some(stamp) = &f.run {
            if *stamp != run {
                return Err(format!(
                    "{} is of another run than the coordinator's ({}: run {}, {} mode, {} clock, {} plant(s); coordinator: run {}, {} mode, {} clock, {} plant(s))",
                    path.display(),
                    f.member,
                    stamp.run_id,
                    stamp.mode.name(),
                    stamp.clock.name(),
                    stamp.plants,
                    run.run_id,
                    run.mode.name(),
                    run.clock.name(),
                    run.plants
                ));
            }
        }
    }
    let hash = scenario.hash();
    if hash != run.scenario_hash {
        return Err(format!(
            "the figures are of another scenario than {} (hash {} against {}): give the scenario file and the --set overrides the processes ran with",
            scenario.name, run.scenario_hash, hash
        ));
    }
    scenario
        .check_plants(run.plants)
        .map_err(|e| format!("{}: {e}", scenario.name))?;
    Ok(run)
}

/// How long [`over_zenoh`] waits.
pub struct Wait {
    /// For the coordinator's figures (it publishes them at the run's end).
    pub timeout: std::time::Duration,
    /// Once the coordinator's are in, for the others'.
    pub grace: std::time::Duration,
}

/// `mergebed collect`: joins the network, takes every figures publication of run `run_id`
/// (`mergebed/<run>/figures/<role>/<id>`, which every role process makes at its end) into
/// `dir`, until the coordinator's, every plant's and every scheduled vehicle's are in, or the
/// grace after the coordinator's is over; then assembles them as [`from_figures`] does (with
/// its checks). No coordinator within the timeout is an error naming what did come.
pub async fn over_zenoh(
    net: &crate::NetArgs,
    secure: Option<&crate::secure::Secure>,
    run_id: &str,
    scenario: &Scenario,
    dir: &Path,
    wait: &Wait,
) -> Result<Gathered, crate::Error> {
    use crate::inbox::{Arrival, FiguresInbox};
    let session = crate::open_session(net, secure, scenario.network.lease_s).await?;
    let mut inbox = FiguresInbox::open(&session, run_id, None).await?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    eprintln!(
        "collecting run {run_id}: listening for its figures (at most {} s for the coordinator's)",
        wait.timeout.as_secs_f64()
    );
    let scheduled: BTreeSet<u32> = arrivals::schedule(scenario)
        .iter()
        .map(|a| a.vehicle)
        .collect();
    let mut got: BTreeSet<Member> = BTreeSet::new();
    let mut warnings = Vec::new();
    let mut plants: Option<u32> = None;
    let mut over_at: Option<tokio::time::Instant> = None;
    let deadline = tokio::time::Instant::now() + wait.timeout;
    let result = loop {
        let complete = plants.is_some_and(|n| {
            (0..n).all(|p| got.contains(&Member::Plant(p)))
                && scheduled.iter().all(|v| got.contains(&Member::Vehicle(*v)))
        });
        if complete {
            break Ok(());
        }
        let limit = over_at.map_or(deadline, |t| (t + wait.grace).min(deadline));
        match tokio::time::timeout_at(limit, inbox.next()).await {
            Ok(Some(Arrival::Ignored(why))) => warnings.push(format!("ignoring {why}")),
            Ok(Some(Arrival::Figures(f, bytes))) => {
                let file = dir.join(f.file_name());
                std::fs::write(&file, &bytes).map_err(|e| format!("{}: {e}", file.display()))?;
                if f.member == Member::Coordinator {
                    plants = f.run.as_ref().map(|s| s.plants).or(Some(1));
                    over_at = Some(tokio::time::Instant::now());
                }
                got.insert(f.member);
            }
            Ok(None) => break Err("the Zenoh session closed".to_string()),
            Err(_) if over_at.is_some() => break Ok(()),
            Err(_) => {
                let seen: Vec<String> = got.iter().map(|m| m.to_string()).collect();
                break Err(format!(
                    "no figures of run {run_id}'s coordinator within {} s (it publishes them at the run's end){}",
                    wait.timeout.as_secs_f64(),
                    if seen.is_empty() {
                        String::new()
                    } else {
                        format!("; got those of {}", seen.join(", "))
                    }
                ));
            }
        }
    };
    drop(inbox);
    crate::close(&session).await;
    result?;
    let mut missing: Vec<String> = (0..plants.unwrap_or(0))
        .map(Member::Plant)
        .chain(scheduled.iter().map(|v| Member::Vehicle(*v)))
        .filter(|m| !got.contains(m))
        .map(|m| m.to_string())
        .collect();
    let hint = (!missing.is_empty()).then(|| {
        missing.truncate(10);
        format!(
            "{} s after the coordinator's figures, none yet from {}: if the run's router exited with the run, what they published last was lost with it (make `mergebed collect --listen` the router, or connect it to one that stays)",
            wait.grace.as_secs_f64(),
            missing.join(", ")
        )
    });
    let mut g = from_figures(dir, scenario).map_err(|e| match &hint {
        Some(h) => format!("{e}\n{h}"),
        None => e,
    })?;
    warnings.extend(hint);
    warnings.append(&mut g.warnings);
    g.warnings = warnings;
    Ok(g)
}
