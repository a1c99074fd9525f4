//! Where each process of a launch runs (the plan), checked before anything starts: the
//! processes, their sites (here, a host, the launcher itself), the hosts used.

use super::*;

/// Where a process runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum Site {
    Local,
    Host(String),
    /// The launcher's own process (the coordinator and plants: `--place coordinator=launcher`).
    Launcher,
}

/// The processes of a run and where each runs: the coordinator and the plants here unless
/// placed, every vehicle placed or else round robin over the hosts (here without hosts),
/// `per_process` vehicles of one site to a process.
pub(super) fn placement(l: &Launch, spec: &RunSpec) -> Result<Vec<(Process, Site)>, Error> {
    let vehicles = spec.vehicles();
    let mut seen = std::collections::BTreeSet::new();
    for (what, h) in &l.place {
        if h != LOCAL && h != LAUNCHER && !l.hosts.contains(h) {
            return Err(Error::Placement(format!(
                "--place: host `{h}` is not one of --hosts ({}), nor `{LOCAL}`",
                l.hosts.join(",")
            )));
        }
        match what {
            Placed::Plant(Some(p)) if *p >= l.plants => {
                return Err(Error::Placement(format!(
                    "--place: plant-{p}, but the run simulates {} plant(s) (plant-0..); outside plants are not placed",
                    l.plants
                )))
            }
            Placed::Vehicle(v) => spec
                .check_member(Member::Vehicle(*v))
                .map_err(|e| Error::not_in_run(format!("--place vehicle-{v}"), e))?,
            _ => {}
        }
        let overlaps = match what {
            Placed::Plant(None) => seen.iter().any(|s| matches!(s, Placed::Plant(_))),
            Placed::Plant(Some(_)) => seen.contains(&Placed::Plant(None)) || seen.contains(what),
            _ => seen.contains(what),
        };
        if overlaps {
            return Err(Error::Placement(format!(
                "--place: {what:?} is placed twice"
            )));
        }
        seen.insert(*what);
    }
    let site_of = |what: &dyn Fn(&Placed) -> bool| {
        l.place.iter().find(|(p, _)| what(p)).map(|(_, h)| {
            if h == LOCAL {
                Site::Local
            } else if h == LAUNCHER {
                Site::Launcher
            } else {
                Site::Host(h.clone())
            }
        })
    };
    let mut out = vec![(
        Process::Coordinator,
        site_of(&|p| *p == Placed::Coordinator).unwrap_or(Site::Local),
    )];
    let owners = l.owners(spec)?;
    for id in 0..l.plants {
        let site = site_of(&|p| matches!(p, Placed::Plant(None)) || *p == Placed::Plant(Some(id)));
        let vehicles = owners.as_ref().map(|o| o[id as usize].clone());
        out.push((Process::Plant { id, vehicles }, site.unwrap_or(Site::Local)));
    }
    // Each vehicle's site, then per site groups of `per_process` in arrival order.
    let mut next = 0usize;
    let sites: Vec<Site> = vehicles
        .iter()
        .map(|v| {
            site_of(&|p| *p == Placed::Vehicle(*v)).unwrap_or_else(|| {
                if l.hosts.is_empty() {
                    Site::Local
                } else {
                    next += 1;
                    Site::Host(l.hosts[(next - 1) % l.hosts.len()].clone())
                }
            })
        })
        .collect();
    let mut order: Vec<Site> = Vec::new();
    for s in &sites {
        if !order.contains(s) {
            order.push(s.clone());
        }
    }
    let per = l.per_process.max(1) as usize;
    for site in order {
        let mine: Vec<VehicleId> = vehicles
            .iter()
            .zip(&sites)
            .filter(|(_, s)| **s == site)
            .map(|(v, _)| *v)
            .collect();
        for group in mine.chunks(per) {
            let p = if per == 1 {
                Process::Vehicle { id: group[0] }
            } else {
                Process::Vehicles {
                    ids: group.to_vec(),
                }
            };
            out.push((p, site.clone()));
        }
    }
    Ok(out)
}

/// What `mergebed run` will do, decided before anything starts.
pub(super) struct Plan {
    pub(super) spec: RunSpec,
    /// Every process of the run and where it runs.
    pub(super) placed: Vec<(Process, Site)>,
    /// The hosts that run some of them, each once.
    pub(super) hosts_used: Vec<String>,
}

/// Every check of a launch that needs no process, socket or file, and where each process runs.
/// `set_hosts`: the hosts a secure run's certificate set has identities for.
pub(super) fn plan(l: &Launch, set_hosts: Option<&[String]>) -> Result<Plan, Error> {
    match &l.secure {
        Some(SecureRun::Fresh) if !l.net.connect.is_empty() => {
            return Err(SecureError::Link(
                "--secure without a folder makes a fresh set that only this launcher \
                 knows, so it must be the router: drop --connect, or make a set with \
                 `mergebed certs` and give it to the router and to --secure=DIR"
                    .into(),
            )
            .into());
        }
        Some(SecureRun::Fresh) if !l.hosts.is_empty() => {
            return Err(SecureError::MissingIdentity(
                "--hosts with a fresh --secure: each agent needs its certificate before the \
                 run, so make the set first with `mergebed certs --hosts NAMES --san ADDRESS`, \
                 give each machine its files, and pass --secure=DIR (README, \"Roles on two machines\")"
                    .into(),
            )
            .into());
        }
        // A set that lacks a host.
        Some(SecureRun::Set(dir)) => {
            let set_hosts = set_hosts.unwrap_or(&[]);
            if let Some(h) = l.hosts.iter().find(|h| !set_hosts.contains(h)) {
                return Err(SecureError::MissingIdentity(format!(
                    "--secure={}: the set has no identity for host `{h}` (it has {}): make it \
                     with `mergebed certs --hosts {}`",
                    dir.display(),
                    if set_hosts.is_empty() {
                        "none".to_string()
                    } else {
                        set_hosts.join(", ")
                    },
                    l.hosts.join(",")
                ))
                .into());
            }
        }
        _ => {}
    }
    if !l.hosts.is_empty() && l.net.listen.is_empty() && l.net.connect.is_empty() {
        return Err(Error::Placement(
            "--hosts: give --listen ENDPOINT on an address the hosts reach (e.g. \
                    --listen tcp/0.0.0.0:7447), or --connect a router they connect to too"
                .into(),
        ));
    }
    if let Some(h) = l
        .hosts
        .iter()
        .enumerate()
        .find(|(i, h)| l.hosts[..*i].contains(h))
        .map(|(_, h)| h)
    {
        return Err(Error::Placement(format!(
            "--hosts: host `{h}` is listed twice"
        )));
    }
    if l.hosts.is_empty() {
        if let Some((what, h)) = l.place.iter().find(|(_, h)| h != LAUNCHER && h != LOCAL) {
            return Err(Error::Placement(format!(
                "--place {} needs --hosts: the machines to place processes on",
                crate::args::place_text(what, h)
            )));
        }
    }
    // Which members the run has, and how many plants its scenario allows.
    let spec = RunSpec::builder(l.scenario.clone(), l.mode, l.clock)
        .plants(l.total_plants())
        .build()
        .map_err(|e| Error::scenario(format!("scenario {}", l.scenario.name), e))?;
    let placed = placement(l, &spec)?;
    if l.outside.iter().any(|o| o.robots.is_some()) {
        if l.clock.is_lockstep() {
            return Err(Error::Other(
                "--robots: robots move on the wall clock; the run must be --clock realtime".into(),
            ));
        }
        if l.speed != 1.0 {
            return Err(Error::Other(format!(
                "--robots: robots move in real time; --speed {} must be 1",
                l.speed
            )));
        }
    }
    let mut hosts_used: Vec<String> = placed
        .iter()
        .filter_map(|(_, s)| match s {
            Site::Host(h) => Some(h.clone()),
            Site::Local | Site::Launcher => None,
        })
        .collect();
    hosts_used.sort();
    hosts_used.dedup();
    Ok(Plan {
        spec,
        placed,
        hosts_used,
    })
}
