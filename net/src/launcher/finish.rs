//! The launch once its processes are over: the outside plants' figures, the report assembled
//! from every figures file, the recordings merged into one.

use super::*;

/// Once the run is over, how long the plants outside the launcher have to deliver their figures.
pub(super) const OUTSIDE_GRACE: Duration = Duration::from_secs(10);

/// Takes the figures of the plants outside the launcher into the run's figures folder (some may
/// have come during the run): each named in `failed` if none came within [`OUTSIDE_GRACE`].
pub(super) async fn collect_outside(
    inbox: &mut crate::inbox::FiguresInbox,
    members: &[Member],
    figures_dir: &Path,
    failed: &mut Vec<String>,
) {
    use crate::inbox::Arrival;
    let mut missing: std::collections::BTreeSet<Member> = members.iter().copied().collect();
    let limit = tokio::time::Instant::now() + OUTSIDE_GRACE;
    while !missing.is_empty() {
        match tokio::time::timeout_at(limit, inbox.next()).await {
            Ok(Some(Arrival::Figures(f, bytes))) => {
                let file = figures_dir.join(f.file_name());
                let written = std::fs::create_dir_all(figures_dir)
                    .and_then(|_| std::fs::write(&file, &bytes));
                match written {
                    Ok(()) => {
                        missing.remove(&f.member);
                    }
                    Err(e) => failed.push(format!("{}: {e}", file.display())),
                }
            }
            Ok(Some(Arrival::Ignored(why))) => eprintln!("ignoring {why}"),
            Ok(None) | Err(_) => break,
        }
    }
    for m in missing {
        failed.push(format!(
            "{m} (outside the launcher: no figures within {} s of the run's end)",
            OUTSIDE_GRACE.as_secs()
        ));
    }
}

/// The run folder of a launch whose processes are over: the report assembled from their
/// figures files, and the processes' recordings merged into one (`owners`: the plant owners a
/// secure run enforced).
pub(super) fn finish(
    l: &Launch,
    spec: &RunSpec,
    id: &str,
    wall_s: f64,
    interrupted: bool,
) -> Result<Launched, String> {
    let figures_dir = l.out.join("figures");
    let recordings_dir = l.out.join("recordings");
    let info = RunInfo {
        scenario: l.scenario.clone(),
        mode: l.mode,
        clock: l.clock,
        schedule: spec.schedule().to_vec(),
        wall_s,
        interrupted,
        keep_traces: true,
    };
    let data = assemble::from_processes(&info, read_figures(&figures_dir));
    output::write_run(&l.out, &data).map_err(|e| format!("{}: {e}", l.out.display()))?;
    if let Some(path) = &l.record {
        let header = RunHeader::of(id, spec, l.speed);
        // The coordinator's first, then the plants', then the vehicles'.
        let mut members = vec![Member::Coordinator];
        members.extend(
            spec.members()
                .into_iter()
                .filter(|m| *m != Member::Coordinator),
        );
        let mut inputs: Vec<PathBuf> = members
            .into_iter()
            .map(|m| process_line::recording_file(&recordings_dir, m))
            .collect();
        inputs.retain(|p| p.exists());
        let warnings = merge::merge(path, &inputs, &header, spec.model(), &data)?;
        for w in &warnings {
            eprintln!("{w}");
        }
        if warnings.is_empty() {
            let _ = std::fs::remove_dir_all(&recordings_dir);
        }
    }
    Ok(Launched {
        data,
        dir: l.out.clone(),
        interrupted,
    })
}

/// Every process's figures file in `dir` (a file that does not parse is named and skipped).
pub fn read_figures(dir: &Path) -> Vec<ProcessFigures> {
    let Ok(paths) = figures::files_in(dir) else {
        return Vec::new();
    };
    paths
        .iter()
        .filter_map(|p| {
            figures::read_file(p)
                .map_err(|e| eprintln!("ignoring figures file {}: {e}", p.display()))
                .ok()
        })
        .collect()
}
