//! `mergebed report`: one run folder from figures gathered by hand. Processes started on their
//! own (`mergebed coordinator|plant|vehicle ... --figures DIR`, e.g. on several machines) each
//! leave a figures file; copied into one folder, they make the same report as `mergebed run`
//! writes, once they are checked to be of one run and of the scenario given.

use crate::assemble::{self, RunInfo};
use crate::figures::{self, ProcessFigures, RunStamp};
use crate::output::RunData;
use mergebed_common::arrivals;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::keys::Member;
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
    let paths = figures::files_in(dir).map_err(|e| format!("cannot read {shown}: {e}"))?;
    let mut warnings = Vec::new();
    let mut by_member: BTreeMap<Member, (PathBuf, ProcessFigures)> = BTreeMap::new();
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
    if by_member.is_empty() {
        return Err(format!(
            "{shown} holds no figures files (the <role>-<id>.json files that processes started with --figures write)"
        ));
    }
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
