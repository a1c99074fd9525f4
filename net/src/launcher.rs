//! `mergebed run`: spawns the coordinator, the plant(s) and one process per vehicle on this
//! machine, lets them run the scenario over Zenoh, and collects their figures into one run
//! folder with the same outputs as `mergebed sim`.
//!
//! Process policy: every vehicle process starts before the run starts (a process per scheduled
//! vehicle, waiting for its first measurement) and exits once the queue drops it (it is no longer
//! anyone's i_p or i_c) or the run ends. The launcher is the Zenoh router everyone connects to
//! (or, with `--connect`, a client of an outside router, like its children), so an outside
//! process (a monitor, a robot bridge) can join with `--connect` to the same endpoint.
//!
//! With `--hosts`, processes also run on other machines, started there by their agents
//! (`mergebed host`, [`super::host`]): the launcher places them ([`placement`]), asks each host
//! to start its share before it starts its own, and takes each remote process's exit report
//! (with its figures) as it takes a local child's exit, so the run folder is the same.

use super::{open_session, NetArgs};
use crate::args::{Placed, LAUNCHER, LOCAL};
use crate::host_client;
use crate::live::Live;
use crate::process_line::{self, child_endpoints, ProcessLine};
use crate::roles::RoleArgs;
use crate::secure::{certs, denials, Identity, Policy, Secure};
use mergebed_common::arrivals;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::host::{HostReply, HostRequest, Process, ProcessExit, SpawnRequest};
use mergebed_protocol::keys::{Channel, HostKeys, Keys, Member};
use mergebed_protocol::{Clock, Mode, VehicleId};
use mergebed_record::file::RunHeader;
use mergebed_record::merge;
use mergebed_run::assemble::{self, RunInfo};
use mergebed_run::figures::{self, ProcessFigures};
use mergebed_run::output::{self, CrossingProgress, RunData};
use mergebed_run::spec::RunSpec;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::process::Child;

/// Everything `mergebed run` needs for one mode.
pub struct Launch {
    pub scenario: Scenario,
    pub mode: Mode,
    pub clock: Clock,
    pub speed: f64,
    pub plants: u32,
    pub out: PathBuf,
    pub net: NetArgs,
    /// Give up (and write what was measured) after this many wall seconds.
    pub timeout: f64,
    /// Vehicles per process: 1 = one `mergebed vehicle` process each; N > 1 = `mergebed
    /// vehicles` processes hosting N consecutive vehicles each.
    pub per_process: u32,
    /// Silence the children's stderr and the launcher's own progress lines.
    pub quiet: bool,
    /// Record the run into this MCAP file (each process records itself; the launcher merges).
    pub record: Option<PathBuf>,
    /// Serve a live Foxglove view on this address.
    pub foxglove: Option<std::net::SocketAddr>,
    /// A secure run (mutual TLS, access rules on the router).
    pub secure: Option<SecureRun>,
    /// Machines' agents (`mergebed host --name`) to spread the vehicles over (round robin).
    pub hosts: Vec<String>,
    /// Where else processes go: `(role, host or "local")`.
    pub place: Vec<(Placed, String)>,
    /// How long to wait for the hosts' agents, s.
    pub hosts_timeout: f64,
    /// Plants beside the `plants` simulated ones, numbered after them: robots (`mergebed
    /// robots`, started here) or a process someone else starts (`--external-plant`).
    pub outside: Vec<OutsidePlant>,
}

/// A plant the launcher does not simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct OutsidePlant {
    pub vehicles: Vec<VehicleId>,
    /// A robots file: the launcher starts `mergebed robots --config FILE` for it. `None`: the
    /// launcher waits for someone to start it (a hand-written bridge).
    pub robots: Option<PathBuf>,
}

impl Launch {
    /// Every plant of the run: the simulated ones, then the outside ones.
    pub fn total_plants(&self) -> u32 {
        self.plants + self.outside.len() as u32
    }

    /// The outside plants with their ids.
    fn outside_plants(&self) -> impl Iterator<Item = (u32, &OutsidePlant)> {
        self.outside
            .iter()
            .enumerate()
            .map(|(i, o)| (self.plants + i as u32, o))
    }

    /// Each plant's vehicles, when outside plants fix some (`None`: the plants' own round
    /// robin).
    fn owners(&self, spec: &RunSpec) -> Result<Option<Vec<Vec<VehicleId>>>, String> {
        let vehicles: Vec<VehicleId> = spec.schedule.iter().map(|a| a.vehicle).collect();
        if self.outside.is_empty() {
            return Ok(None);
        }
        let explicit: Vec<(u32, Vec<VehicleId>)> = self
            .outside_plants()
            .map(|(p, o)| (p, o.vehicles.clone()))
            .collect();
        let mut seen = std::collections::BTreeSet::new();
        for (p, list) in &explicit {
            if list.is_empty() {
                return Err(format!("plant {p} (outside the launcher) has no vehicle"));
            }
            for v in list {
                spec.check_member(Member::Vehicle(*v)).map_err(|e| {
                    format!("plant {p} (outside the launcher): vehicle {v} is not in the run: {e}")
                })?;
                if !seen.insert(*v) {
                    return Err(format!("vehicle {v} is given to two outside plants"));
                }
            }
        }
        let lists = arrivals::split_owners(&vehicles, self.total_plants(), &explicit)?;
        if let Some(p) = (0..self.plants).find(|p| lists[*p as usize].is_empty()) {
            return Err(format!(
                "simulated plant {p} would own no vehicle: the outside plants take {} of {} vehicles; use fewer --plants",
                seen.len(),
                vehicles.len()
            ));
        }
        Ok(Some(lists))
    }
}

/// How long a host has to answer a request.
const ASK_TIMEOUT: Duration = Duration::from_secs(5);

/// Once the run is over on this machine, how long the hosts still have to report their
/// processes' exits before they are told to stop them (then they get their agent's grace).
const REMOTE_GRACE: Duration = Duration::from_secs(10);

/// Where a process runs.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Site {
    Local,
    Host(String),
    /// The launcher's own process (the coordinator and plants: `--place coordinator=launcher`).
    Launcher,
}

/// A role running as a task of the launcher (`--place coordinator=launcher`, `plant=launcher`).
struct Hosted {
    name: String,
    is_coordinator: bool,
    task: tokio::task::JoinHandle<Result<(), String>>,
    /// Dropping it stops the role too, so it is kept until then.
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: bool,
}

impl Hosted {
    /// Starts `process` with the command line its process would get (`argv`).
    fn start(
        process: &Process,
        argv: &[String],
        session: &zenoh::Session,
    ) -> Result<Hosted, String> {
        let role = super::roles::InLauncher::parse(argv)?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let stop: super::roles::Stop = Box::pin(async move {
            let _ = rx.await;
        });
        Ok(Hosted {
            name: process.name(),
            is_coordinator: *process == Process::Coordinator,
            task: tokio::spawn(role.run(session.clone(), stop)),
            stop: Some(tx),
            done: false,
        })
    }

    /// Tells it to stop and write its figures, as SIGTERM tells a process.
    fn interrupt(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }

    /// Once it has finished: what went wrong, if anything.
    async fn finished(&mut self) -> Option<Option<String>> {
        if self.done || !self.task.is_finished() {
            return None;
        }
        self.done = true;
        Some(match (&mut self.task).await {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(format!("{} ({e})", self.name)),
            Err(e) => Some(format!("{} ({e})", self.name)),
        })
    }
}

/// A process on a host, and its exit once reported.
struct Remote {
    host: String,
    process: Process,
    exit: Option<ProcessExit>,
}

/// What the hosts tell the launcher while a run goes.
enum RemoteEvent {
    Exit(ProcessExit),
    /// A host's token came (`true`) or went.
    Host(String, bool),
}

/// The processes of a run and where each runs: the coordinator and the plants here unless
/// placed, every vehicle placed or else round robin over the hosts (here without hosts),
/// `per_process` vehicles of one site to a process.
fn placement(l: &Launch, spec: &RunSpec) -> Result<Vec<(Process, Site)>, String> {
    let vehicles: Vec<VehicleId> = spec.schedule.iter().map(|a| a.vehicle).collect();
    let mut seen = std::collections::BTreeSet::new();
    for (what, h) in &l.place {
        if h != LOCAL && h != LAUNCHER && !l.hosts.contains(h) {
            return Err(format!(
                "--place: host `{h}` is not one of --hosts ({}), nor `{LOCAL}`",
                l.hosts.join(",")
            ));
        }
        match what {
            Placed::Plant(Some(p)) if *p >= l.plants => {
                return Err(format!(
                    "--place: plant-{p}, but the run simulates {} plant(s) (plant-0..); outside plants are not placed",
                    l.plants
                ))
            }
            Placed::Vehicle(v) => spec
                .check_member(Member::Vehicle(*v))
                .map_err(|e| format!("--place: vehicle-{v}, but the {e}"))?,
            _ => {}
        }
        let overlaps = match what {
            Placed::Plant(None) => seen.iter().any(|s| matches!(s, Placed::Plant(_))),
            Placed::Plant(Some(_)) => seen.contains(&Placed::Plant(None)) || seen.contains(what),
            _ => seen.contains(what),
        };
        if overlaps {
            return Err(format!("--place: {what:?} is placed twice"));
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

/// Subscribes to the exit publications of run `id` from each of `hosts`, and to their tokens
/// coming and going (each host's own keys: in a secure run those are the launcher's rights).
async fn watch_hosts(
    session: &zenoh::Session,
    id: &str,
    hosts: &[String],
    tx: tokio::sync::mpsc::UnboundedSender<RemoteEvent>,
) -> Result<Vec<zenoh::pubsub::Subscriber<()>>, String> {
    let mut subscribers = Vec::new();
    for name in hosts {
        let keys = HostKeys::new(name);
        let exits_tx = tx.clone();
        let run = id.to_string();
        let exits = session
            .declare_subscriber(keys.exits())
            .callback(move |sample| {
                if let Ok(e) = serde_json::from_slice::<ProcessExit>(&sample.payload().to_bytes()) {
                    if e.run_id == run {
                        let _ = exits_tx.send(RemoteEvent::Exit(e));
                    }
                }
            })
            .await
            .map_err(|e| format!("cannot watch host {name}'s exits: {e}"))?;
        let tokens_tx = tx.clone();
        let tokens = session
            .liveliness()
            .declare_subscriber(keys.alive())
            .callback(move |sample| {
                if let Some(name) = HostKeys::name_of_token(sample.key_expr().as_str()) {
                    let up = sample.kind() == zenoh::sample::SampleKind::Put;
                    let _ = tokens_tx.send(RemoteEvent::Host(name.to_string(), up));
                }
            })
            .await
            .map_err(|e| format!("cannot watch host {name}: {e}"))?;
        subscribers.extend([exits, tokens]);
    }
    Ok(subscribers)
}

/// Takes a host's report of one of its processes' end (once; a repeat is ignored): its
/// figures go into the run's figures folder. What went wrong, if anything.
fn record_exit(
    remotes: &mut [Remote],
    exit: ProcessExit,
    figures_dir: &Path,
    recordings_dir: &Path,
) -> Option<String> {
    let r = remotes
        .iter_mut()
        .find(|r| r.host == exit.host && r.process == exit.process && r.exit.is_none())?;
    let name = format!("{} on host {}", r.process.name(), r.host);
    let members = r.process.members();
    let mut problems = Vec::new();
    for v in &exit.figures {
        match serde_json::from_value::<ProcessFigures>(v.clone()) {
            Ok(f) if members.contains(&f.member) => {
                let file = figures_dir.join(f.file_name());
                let written = std::fs::create_dir_all(figures_dir).and_then(|_| {
                    std::fs::write(&file, serde_json::to_vec(&f).expect("figures serialize"))
                });
                if let Err(e) = written {
                    problems.push(format!("{}: {e}", file.display()));
                }
            }
            Ok(f) => problems.push(format!("figures of {} from it, which it is not", f.member)),
            Err(e) => problems.push(format!("figures that do not parse ({e})")),
        }
    }
    for rec in &exit.recordings {
        if !members.contains(&rec.member) {
            problems.push(format!("a recording of {}, which it is not", rec.member));
            continue;
        }
        let file = process_line::recording_file(recordings_dir, rec.member);
        let written = rec.bytes().and_then(|b| {
            std::fs::create_dir_all(recordings_dir)
                .and_then(|_| std::fs::write(&file, b))
                .map_err(|e| format!("{}: {e}", file.display()))
        });
        if let Err(e) = written {
            problems.push(e);
        }
    }
    if !exit.success() {
        problems.insert(0, exit.describe());
    }
    r.exit = Some(exit);
    (!problems.is_empty()).then(|| format!("{name} ({})", problems.join("; ")))
}

/// Where a secure run's certificates come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SecureRun {
    /// A fresh set for this run, in `<out>/certs`.
    Fresh,
    /// A set made by `mergebed certs`: the run takes its run id.
    Set(PathBuf),
}

/// How long a fresh set of a run is valid.
const FRESH_DAYS: u32 = 2;

/// A secure run's credentials for the launcher, and the run id they are for.
fn secure_setup(
    l: &Launch,
    how: &SecureRun,
    fresh_id: String,
    vehicles: &[mergebed_protocol::VehicleId],
) -> Result<(String, Secure), String> {
    let dir = match how {
        SecureRun::Set(dir) => dir.clone(),
        SecureRun::Fresh => {
            let dir = l.out.join("certs");
            let _ = std::fs::remove_dir_all(&dir);
            let explicit: Vec<(u32, Vec<VehicleId>)> = l
                .outside_plants()
                .map(|(p, o)| (p, o.vehicles.clone()))
                .collect();
            let policy = Policy::split(&fresh_id, vehicles, l.total_plants(), &explicit, &[])?;
            let mut names = certs::default_router_names();
            for host in crate::secure::listened_names(&l.net.listen) {
                if !names.contains(&host) {
                    names.push(host);
                }
            }
            // The launcher routes the run (it listens); a launcher that only connects needs a set
            // made for its router (`mergebed certs --router`).
            certs::issue(&policy, &Identity::Launcher, &names, FRESH_DAYS, &dir)?;
            dir
        }
    };
    let secure = Secure::load(&dir, Identity::Launcher)?;
    let id = secure.policy().run_id().to_string();
    secure
        .policy()
        .check_run(&id, vehicles, l.total_plants())
        .map_err(|e| format!("--secure={}: {e}", dir.display()))?;
    Ok((id, secure))
}

/// The outcome of one launched run.
pub struct Launched {
    pub data: RunData,
    pub dir: PathBuf,
    pub interrupted: bool,
}

/// Once the run is over, how long the plants outside the launcher have to deliver their figures.
const OUTSIDE_GRACE: Duration = Duration::from_secs(10);

/// Takes the figures of the plants outside the launcher into the run's figures folder (some may
/// have come during the run): each named in `failed` if none came within [`OUTSIDE_GRACE`].
async fn collect_outside(
    inbox: &mut super::inbox::FiguresInbox,
    members: &[Member],
    figures_dir: &Path,
    failed: &mut Vec<String>,
) {
    use super::inbox::Arrival;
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

/// A vehicle list as `--vehicles` takes it: `1,3,4`.
fn list_arg(vehicles: &[VehicleId]) -> String {
    vehicles
        .iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

fn run_id(s: &Scenario, mode: Mode) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let name: String = s
        .name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("{name}-{}-{}-{nanos:x}", mode.name(), std::process::id())
}

fn interrupt(child: &Child) {
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) with a pid we spawned and still own; no memory is touched.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGINT);
        }
    }
}

/// A process started on this machine, and whether it has ended.
struct Local {
    name: String,
    child: Child,
    ended: bool,
}

/// Where the run stands for the processes it still waits for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Stage {
    /// Every process runs until it ends by itself.
    Running,
    /// Every process was told to stop and write what it measured (Ctrl-C, the timeout, or a
    /// plant that died); whatever still runs here at `kill_at` is killed.
    Interrupted {
        kill_at: Option<tokio::time::Instant>,
    },
}

/// What the launcher still waits for from the hosts.
#[derive(Debug, Clone, Copy, PartialEq)]
enum HostsWait {
    /// The run goes on here.
    Running,
    /// The run is over here: the hosts have until `until` to report their processes' exits.
    Reporting { until: tokio::time::Instant },
    /// They were told to stop those processes, and have until `until` (their agents' grace).
    Stopping { until: tokio::time::Instant },
}

/// What the hosts' side of the supervision asks for next.
enum HostsStep {
    Wait,
    /// Tell these hosts to stop the run's processes.
    Stop(Vec<String>),
    /// Stop waiting: what is still out is counted as failed.
    GiveUp,
}

/// Every process of a run, wherever it runs (children of this process, roles inside it, and
/// processes on hosts), and where their supervision stands: explicit states instead of flags.
struct Supervisor {
    local: Vec<Local>,
    hosted: Vec<Hosted>,
    remotes: Vec<Remote>,
    stage: Stage,
    hosts: HostsWait,
    /// What did not end cleanly, by name and why.
    failed: Vec<String>,
    quiet: bool,
}

impl Supervisor {
    fn new(
        local: Vec<(String, Child)>,
        hosted: Vec<Hosted>,
        remotes: Vec<Remote>,
        quiet: bool,
    ) -> Supervisor {
        Supervisor {
            local: local
                .into_iter()
                .map(|(name, child)| Local {
                    name,
                    child,
                    ended: false,
                })
                .collect(),
            hosted,
            remotes,
            stage: Stage::Running,
            hosts: HostsWait::Running,
            failed: Vec::new(),
            quiet,
        }
    }

    fn interrupted(&self) -> bool {
        matches!(self.stage, Stage::Interrupted { .. })
    }

    /// The coordinator has ended, wherever it ran: the run is over.
    fn coordinator_done(&self) -> bool {
        self.local
            .iter()
            .any(|l| l.ended && l.name == "coordinator")
            || self.hosted.iter().any(|h| h.done && h.is_coordinator)
            || self
                .remotes
                .iter()
                .any(|r| r.exit.is_some() && r.process == Process::Coordinator)
    }

    fn local_pending(&self) -> bool {
        self.local.iter().any(|l| !l.ended) || self.hosted.iter().any(|h| !h.done)
    }

    fn pending(&self) -> bool {
        self.local_pending() || self.remotes.iter().any(|r| r.exit.is_none())
    }

    /// The hosts with a process of the run that has not reported its exit.
    fn pending_hosts(&self) -> Vec<String> {
        let mut h: Vec<String> = self
            .remotes
            .iter()
            .filter(|r| r.exit.is_none())
            .map(|r| r.host.clone())
            .collect();
        h.sort();
        h.dedup();
        h
    }

    /// Takes the ends of the processes here. True when a plant died before the run ended: it
    /// took its bodies with it, so the run cannot finish and should end now with what was
    /// measured (rather than at the timeout).
    async fn reap(&mut self) -> bool {
        let mut plant_died = false;
        for i in 0..self.local.len() {
            let l = &mut self.local[i];
            if l.ended {
                continue;
            }
            let ok = match l.child.try_wait() {
                Ok(None) => continue,
                Ok(Some(s)) if s.success() => true,
                Ok(Some(s)) => {
                    self.failed.push(format!("{} ({s})", l.name));
                    false
                }
                Err(e) => {
                    self.failed.push(format!("{} ({e})", l.name));
                    false
                }
            };
            l.ended = true;
            let name = l.name.clone();
            let plant = name.starts_with("plant") || name.starts_with("robots");
            if plant && !ok && !self.coordinator_done() && !self.interrupted() {
                if !self.quiet {
                    eprintln!(
                        "{name} died before the run ended: the run cannot finish without its bodies"
                    );
                }
                plant_died = true;
            }
        }
        for h in &mut self.hosted {
            if let Some(problem) = h.finished().await {
                self.failed.extend(problem);
            }
        }
        plant_died
    }

    /// Tells every process to stop and write what it measured; the hosts to tell are returned.
    fn interrupt(&mut self, now: tokio::time::Instant) -> Vec<String> {
        for l in self.local.iter().filter(|l| !l.ended) {
            interrupt(&l.child);
        }
        for h in &mut self.hosted {
            h.interrupt();
        }
        self.stage = Stage::Interrupted {
            kill_at: Some(now + Duration::from_secs(10)),
        };
        self.pending_hosts()
    }

    /// After an interrupt's grace: kills what still runs here.
    async fn kill_overdue(&mut self, now: tokio::time::Instant) {
        let Stage::Interrupted { kill_at: Some(at) } = self.stage else {
            return;
        };
        if now < at {
            return;
        }
        for l in self.local.iter_mut().filter(|l| !l.ended) {
            let _ = l.child.kill().await;
            self.failed
                .push(format!("{} (killed after the grace period)", l.name));
            l.ended = true;
        }
        for h in self.hosted.iter_mut().filter(|h| !h.done) {
            h.task.abort();
            h.done = true;
            self.failed
                .push(format!("{} (stopped after the grace period)", h.name));
        }
        self.stage = Stage::Interrupted { kill_at: None };
    }

    /// The hosts' side: once the run is over here they get [`REMOTE_GRACE`] to report, then
    /// are told to stop what still runs, then given up on.
    fn hosts_step(&mut self, now: tokio::time::Instant) -> HostsStep {
        match self.hosts {
            HostsWait::Running => {
                if !self.local_pending() && (self.coordinator_done() || self.interrupted()) {
                    self.hosts = HostsWait::Reporting {
                        until: now + REMOTE_GRACE,
                    };
                }
                HostsStep::Wait
            }
            HostsWait::Reporting { until } if now >= until => {
                self.hosts = HostsWait::Stopping {
                    until: now + process_line::STOP_GRACE + ASK_TIMEOUT,
                };
                HostsStep::Stop(self.pending_hosts())
            }
            HostsWait::Stopping { until } if now >= until => {
                for r in self.remotes.iter().filter(|r| r.exit.is_none()) {
                    self.failed.push(format!(
                        "{} on host {} (no exit reported)",
                        r.process.name(),
                        r.host
                    ));
                }
                HostsStep::GiveUp
            }
            _ => HostsStep::Wait,
        }
    }

    /// Everything here has ended (or the run goes on here): whether the hosts are polled.
    fn hosts_over_here(&self) -> bool {
        self.hosts != HostsWait::Running
    }
}

/// What the supervisor needs to reach the hosts and to file their processes' exits.
struct Watch<'a> {
    session: &'a zenoh::Session,
    id: &'a str,
    sent: &'a host_client::SentRequests,
    remote_tx: tokio::sync::mpsc::UnboundedSender<RemoteEvent>,
    figures_dir: &'a Path,
    recordings_dir: &'a Path,
}

impl Watch<'_> {
    /// Asks each of `hosts`, in the background; the exits a `status` reply lists come back as
    /// events.
    fn ask_all(&self, hosts: Vec<String>, request: HostRequest) {
        for h in hosts {
            let session = self.session.clone();
            let request = request.clone();
            let tx = self.remote_tx.clone();
            let sent = self.sent.clone();
            tokio::spawn(async move {
                if let Ok(HostReply::Status { exits, .. }) =
                    host_client::ask(&session, &h, &request, &sent, ASK_TIMEOUT).await
                {
                    for e in exits {
                        let _ = tx.send(RemoteEvent::Exit(e));
                    }
                }
            });
        }
    }

    fn stop(&self) -> HostRequest {
        HostRequest::Stop {
            run_id: self.id.to_string(),
        }
    }

    fn status(&self) -> HostRequest {
        HostRequest::Status {
            run_id: self.id.to_string(),
        }
    }
}

impl Supervisor {
    /// Waits for every process, here and on the hosts, until all have ended or the hosts are
    /// given up on; Ctrl-C, `deadline` or a plant that dies interrupts them all (they write
    /// what they have).
    async fn supervise(
        &mut self,
        w: &Watch<'_>,
        remote_rx: &mut tokio::sync::mpsc::UnboundedReceiver<RemoteEvent>,
        deadline: tokio::time::Instant,
    ) {
        let mut poll = tokio::time::interval(Duration::from_secs(1));
        let mut poll_hosts: std::collections::BTreeSet<String> = Default::default();
        let ctrl_c = super::shutdown_signal();
        tokio::pin!(ctrl_c);
        let interrupt_run = |sup: &mut Supervisor| {
            if !sup.quiet {
                eprintln!("interrupting the run: every process writes what it measured");
            }
            let hosts = sup.interrupt(tokio::time::Instant::now());
            w.ask_all(hosts, w.stop());
        };
        loop {
            // A plant that died ends the run at once, even if nothing else is left to wait for
            // (the report says it was interrupted).
            if self.reap().await && !self.interrupted() {
                interrupt_run(self);
            }
            if !self.pending() {
                break;
            }
            let mut interrupt_now = false;
            let now = tokio::time::Instant::now();
            self.kill_overdue(now).await;
            match self.hosts_step(now) {
                HostsStep::Wait => {}
                // Over here, still running there: stop them, and give them the agent's grace.
                HostsStep::Stop(hosts) => w.ask_all(hosts, w.stop()),
                HostsStep::GiveUp => break,
            }
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(20)) => {}
                Some(event) = remote_rx.recv() => match event {
                    RemoteEvent::Exit(exit) => {
                        if let Some(problem) = record_exit(&mut self.remotes, exit, w.figures_dir, w.recordings_dir) {
                            self.failed.push(problem);
                        }
                    }
                    RemoteEvent::Host(h, up) => {
                        if self.remotes.iter().any(|r| r.host == h && r.exit.is_none()) {
                            if up {
                                // Back after a cut: ask what happened meanwhile.
                                poll_hosts.insert(h.clone());
                                w.ask_all(vec![h], w.status());
                            } else if !self.quiet {
                                eprintln!("host {h} went away; its processes are waited for until it comes back or the run ends");
                            }
                        }
                    }
                },
                _ = poll.tick(), if self.hosts_over_here() || !poll_hosts.is_empty() => {
                    // Exits are published as they happen; when the run is over here (or a host
                    // came back), ask too, in case a publication was missed.
                    let mut hosts = self.pending_hosts();
                    if !self.hosts_over_here() {
                        hosts.retain(|h| poll_hosts.contains(h));
                    }
                    w.ask_all(hosts, w.status());
                }
                _ = &mut ctrl_c, if !self.interrupted() => interrupt_now = true,
                _ = tokio::time::sleep_until(deadline), if !self.interrupted() => interrupt_now = true,
            }
            if interrupt_now && !self.interrupted() {
                interrupt_run(self);
            }
        }
    }
}

/// What `mergebed run` will do, decided before anything starts.
struct Plan {
    spec: RunSpec,
    /// Every process of the run and where it runs.
    placed: Vec<(Process, Site)>,
    /// The hosts that run some of them, each once.
    hosts_used: Vec<String>,
}

/// Every check of a launch that needs no process, socket or file, and where each process runs.
/// `set_hosts`: the hosts a secure run's certificate set has identities for.
fn plan(l: &Launch, set_hosts: Option<&[String]>) -> Result<Plan, String> {
    match &l.secure {
        Some(SecureRun::Fresh) if !l.net.connect.is_empty() => {
            return Err(
                "--secure without a folder makes a fresh set that only this launcher \
                 knows, so it must be the router: drop --connect, or make a set with \
                 `mergebed certs` and give it to the router and to --secure=DIR"
                    .into(),
            );
        }
        Some(SecureRun::Fresh) if !l.hosts.is_empty() => {
            return Err(
                "--hosts with a fresh --secure: each agent needs its certificate before the \
                 run, so make the set first with `mergebed certs --hosts NAMES --san ADDRESS`, \
                 give each machine its files, and pass --secure=DIR (README, \"Roles on two machines\")"
                    .into(),
            );
        }
        // A set that lacks a host.
        Some(SecureRun::Set(dir)) => {
            let set_hosts = set_hosts.unwrap_or(&[]);
            if let Some(h) = l.hosts.iter().find(|h| !set_hosts.contains(h)) {
                return Err(format!(
                    "--secure={}: the set has no identity for host `{h}` (it has {}): make it \
                     with `mergebed certs --hosts {}`",
                    dir.display(),
                    if set_hosts.is_empty() {
                        "none".to_string()
                    } else {
                        set_hosts.join(", ")
                    },
                    l.hosts.join(",")
                ));
            }
        }
        _ => {}
    }
    if !l.hosts.is_empty() && l.net.listen.is_empty() && l.net.connect.is_empty() {
        return Err(
            "--hosts: give --listen ENDPOINT on an address the hosts reach (e.g. \
                    --listen tcp/0.0.0.0:7447), or --connect a router they connect to too"
                .into(),
        );
    }
    if let Some(h) = l
        .hosts
        .iter()
        .enumerate()
        .find(|(i, h)| l.hosts[..*i].contains(h))
        .map(|(_, h)| h)
    {
        return Err(format!("--hosts: host `{h}` is listed twice"));
    }
    if l.hosts.is_empty() {
        if let Some((what, h)) = l.place.iter().find(|(_, h)| h != LAUNCHER && h != LOCAL) {
            return Err(format!(
                "--place {} needs --hosts: the machines to place processes on",
                crate::args::place_text(what, h)
            ));
        }
    }
    // Which members the run has, and how many plants its scenario allows.
    let spec = RunSpec::new(l.scenario.clone(), l.mode, l.clock, l.total_plants())
        .map_err(|e| format!("{}: {e}", l.scenario.name))?;
    let placed = placement(l, &spec)?;
    if l.outside.iter().any(|o| o.robots.is_some()) {
        if l.clock.is_lockstep() {
            return Err(
                "--robots: robots move on the wall clock; the run must be --clock realtime".into(),
            );
        }
        if l.speed != 1.0 {
            return Err(format!(
                "--robots: robots move in real time; --speed {} must be 1",
                l.speed
            ));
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

/// Runs one mode of a scenario as real processes; returns the collected outputs.
pub async fn launch(l: &Launch) -> Result<Launched, String> {
    let started = Instant::now();
    // Refuse a set that cannot be read before anything is written.
    let set_hosts = match &l.secure {
        Some(SecureRun::Set(dir)) => Some(
            certs::Manifest::read(&certs::absolute(dir).map_err(|e| format!("--secure: {e}"))?)?
                .hosts,
        ),
        _ => None,
    };
    let plan = plan(l, set_hosts.as_deref())?;
    let spec = &plan.spec;
    std::fs::create_dir_all(&l.out).map_err(|e| format!("{}: {e}", l.out.display()))?;
    let scenario_file = l.out.join("scenario.toml");
    std::fs::write(&scenario_file, l.scenario.to_toml())
        .map_err(|e| format!("{}: {e}", scenario_file.display()))?;
    let figures_dir = l.out.join("figures");
    let _ = std::fs::remove_dir_all(&figures_dir);
    let recordings_dir = l.out.join("recordings");
    let _ = std::fs::remove_dir_all(&recordings_dir);
    let schedule = spec.schedule.clone();
    let vehicles: Vec<_> = schedule.iter().map(|a| a.vehicle).collect();
    let (id, secure) = match &l.secure {
        Some(how) => {
            let (id, s) = secure_setup(l, how, run_id(&l.scenario, l.mode), &vehicles)?;
            (id, Some(s))
        }
        None => (run_id(&l.scenario, l.mode), None),
    };
    let refused_before = denials::count();

    // The launcher's own session: the router (or a client of an outside one).
    let mut net = l.net.clone();
    let children_connect = if !net.connect.is_empty() {
        net.connect.clone()
    } else {
        if net.listen.is_empty() {
            let proto = if secure.is_some() { "tls" } else { "tcp" };
            net.listen = vec![format!("{proto}/127.0.0.1:{}", super::free_port()?)];
        }
        child_endpoints(&net.listen)
    };
    let session = open_session(&net, secure.as_ref(), l.scenario.network.lease_s).await?;
    // The hosts serving this run stop its processes when this token goes away, and act on a
    // request only once this launcher confirms it sent it.
    let launcher_token = session
        .liveliness()
        .declare_token(Keys::new(&id).launcher())
        .await
        .map_err(|e| format!("cannot declare liveliness: {e}"))?;
    // The figures of the plants this launcher does not start come over Zenoh.
    let externals: Vec<Member> = l
        .outside_plants()
        .filter(|(_, o)| o.robots.is_none())
        .map(|(p, _)| Member::Plant(p))
        .collect();
    let mut inbox = if externals.is_empty() {
        None
    } else {
        Some(super::inbox::FiguresInbox::open(&session, &id, Some(externals.clone())).await?)
    };
    let sent = host_client::SentRequests::default();
    let _confirm = if l.hosts.is_empty() {
        None
    } else {
        Some(sent.confirm(&session, &Keys::new(&id)).await?)
    };
    // Progress: the launcher listens to the run's index channel.
    let progress = Arc::new(Mutex::new(CrossingProgress::new(!l.quiet, schedule.len())));
    let _progress_sub = if l.quiet {
        None
    } else {
        let progress = progress.clone();
        session
            .declare_subscriber(Keys::new(&id).channel(Channel::Index))
            .callback(move |sample| {
                if let Ok(m) = mergebed_protocol::wire::decode(&sample.payload().to_bytes()) {
                    progress.lock().expect("progress lock").observe(&m);
                }
            })
            .await
            .ok()
    };

    let live = match l.foxglove {
        Some(addr) => {
            let live = Live::start(
                addr,
                &session,
                &Keys::new(&id),
                &spec.model,
                &vehicles,
                l.total_plants(),
            )
            .await?;
            if !l.quiet {
                eprintln!(
                    "Foxglove live view on ws://{}:{}: in Foxglove, Open connection > Foxglove WebSocket (layout: foxglove/mergebed-layout.json)",
                    addr.ip(),
                    live.port()
                );
            }
            Some(live)
        }
        None => None,
    };

    let exe =
        std::env::current_exe().map_err(|e| format!("cannot find the mergebed binary: {e}"))?;
    let common = RoleArgs::of_run(
        &id,
        &scenario_file,
        (l.mode, l.clock, l.speed, l.total_plants()),
        &figures_dir,
        &children_connect,
        secure.as_ref().map(|s| s.dir()),
        live.is_some(),
    )
    .to_args();
    // The hosts are asked first, so that a refusal stops the run before anything starts here.
    let Plan {
        placed, hosts_used, ..
    } = &plan;
    let (remote_tx, mut remote_rx) = tokio::sync::mpsc::unbounded_channel::<RemoteEvent>();
    let mut remotes: Vec<Remote> = Vec::new();
    let mut _remote_watch = Vec::new();
    if !l.hosts.is_empty() {
        _remote_watch = watch_hosts(&session, &id, &l.hosts, remote_tx.clone()).await?;
        host_client::wait_for_hosts(&session, &l.hosts, Duration::from_secs_f64(l.hosts_timeout))
            .await?;
        // A secure run hands each process its own identity's certificate.
        let credentials =
            |processes: &[Process]| -> Result<Vec<mergebed_protocol::host::Credential>, String> {
                let Some(secure) = &secure else {
                    return Ok(vec![]);
                };
                processes
                    .iter()
                    .flat_map(Process::members)
                    .map(|m| {
                        let identity = Identity::of(m);
                        let (cert_pem, key_pem) = secure.credential_of(&identity)?;
                        Ok(mergebed_protocol::host::Credential {
                            identity: identity.name(),
                            cert_pem,
                            key_pem,
                        })
                    })
                    .collect()
            };
        let request = |processes: Vec<Process>| -> Result<HostRequest, String> {
            Ok(HostRequest::Spawn(SpawnRequest {
                credentials: credentials(&processes)?,
                protocol: mergebed_protocol::host::HOST_PROTOCOL,
                wire_protocol: mergebed_protocol::wire::PROTOCOL_VERSION,
                run_id: id.clone(),
                scenario: l.scenario.to_toml(),
                scenario_hash: l.scenario.hash(),
                mode: l.mode,
                clock: l.clock,
                speed: l.speed,
                plants: l.total_plants(),
                processes,
                monitor: live.is_some(),
                record: l.record.is_some(),
            }))
        };
        let mut accepted: Vec<String> = Vec::new();
        for h in hosts_used {
            let mine: Vec<Process> = placed
                .iter()
                .filter(|(_, s)| *s == Site::Host(h.clone()))
                .map(|(p, _)| p.clone())
                .collect();
            let refusal =
                match host_client::ask(&session, h, &request(mine.clone())?, &sent, ASK_TIMEOUT)
                    .await
                {
                    Ok(HostReply::Accepted { .. }) => None,
                    Ok(HostReply::Refused { reason }) => {
                        Some(format!("host {h} refused the run: {reason}"))
                    }
                    Ok(other) => Some(format!(
                        "host {h} answered the spawn request with {other:?}"
                    )),
                    Err(e) => Some(e),
                };
            if let Some(why) = refusal {
                for done in &accepted {
                    let stop = HostRequest::Stop { run_id: id.clone() };
                    let _ = host_client::ask(&session, done, &stop, &sent, ASK_TIMEOUT).await;
                }
                return Err(why);
            }
            accepted.push(h.clone());
            remotes.extend(mine.into_iter().map(|process| Remote {
                host: h.clone(),
                process,
                exit: None,
            }));
        }
    }
    // The roles placed inside this process: they subscribe before any process starts, as the
    // coordinator process is started first.
    let mut hosted: Vec<Hosted> = Vec::new();
    for (p, site) in placed {
        if *site != Site::Launcher {
            continue;
        }
        let record = l.record.as_ref().map(|_| recordings_dir.as_path());
        hosted.push(Hosted::start(p, &p.argv(&common, record), &session)?);
    }
    let mut children: Vec<(String, Child)> = Vec::new();
    for (p, site) in placed {
        if *site != Site::Local {
            continue;
        }
        let stderr = if l.quiet {
            Stdio::null()
        } else {
            Stdio::inherit()
        };
        let record = l.record.as_ref().map(|_| recordings_dir.as_path());
        let child = p
            .start_command(&exe, &common, record, stderr)
            .spawn()
            .map_err(|e| format!("cannot start the {} process: {e}", p.name()))?;
        children.push((p.name(), child));
    }
    // The outside plants: robots are started here; anyone else's is waited for.
    for (p, o) in l.outside_plants() {
        let mut vehicles = o.vehicles.clone();
        vehicles.sort_unstable();
        let list = crate::args::ids_text(&vehicles);
        let own = [
            "--id".to_string(),
            p.to_string(),
            "--vehicles".into(),
            list_arg(&vehicles),
        ];
        match &o.robots {
            Some(file) => {
                let file = file
                    .canonicalize()
                    .map_err(|e| format!("--robots {}: {e}", file.display()))?;
                let mut argv = vec!["robots".to_string()];
                argv.extend(common.iter().cloned());
                argv.extend(own);
                argv.extend(["--config".into(), file.display().to_string()]);
                let stderr = if l.quiet {
                    Stdio::null()
                } else {
                    Stdio::inherit()
                };
                let child = process_line::child_command(&exe, &argv, stderr)
                    .spawn()
                    .map_err(|e| format!("cannot start the robots process: {e}"))?;
                children.push((format!("robots (plant {p}, vehicles {list})"), child));
            }
            None => {
                // Its figures come over Zenoh (the inbox), not through this machine's folder.
                let mut argv = vec!["mergebed".to_string(), "plant".to_string()];
                let mut rest = common.iter();
                while let Some(a) = rest.next() {
                    if a == "--figures" {
                        rest.next();
                    } else {
                        argv.push(a.clone());
                    }
                }
                argv.extend(own);
                eprintln!(
                    "plant {p} (vehicles {list}) is outside this launcher: the run starts once it joins, e.g.\n  {}\n(from another machine: its own copy of the scenario file, and --connect to an address of this one)",
                    argv.join(" ")
                );
            }
        }
    }
    if !l.quiet {
        eprintln!(
            "run {id}: {} processes ({} vehicles, {} per process), {} clock, {} mode",
            placed.len(),
            schedule.len(),
            l.per_process.max(1),
            l.clock,
            l.mode
        );
        for h in hosts_used {
            let on: Vec<String> = remotes
                .iter()
                .filter(|r| r.host == *h)
                .map(|r| r.process.name())
                .collect();
            eprintln!("  on host {h}: {}", on.join(", "));
        }
        if let Some(s) = &secure {
            eprintln!(
                "secure run: mutual TLS on {}, certificates in {}",
                children_connect.join(", "),
                s.dir().display()
            );
        }
    }

    // Wait for every process, here and on the hosts; Ctrl-C or the timeout interrupts them
    // (they write what they have).
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(l.timeout);
    let mut sup = Supervisor::new(children, hosted, remotes, l.quiet);
    let watch = Watch {
        session: &session,
        id: &id,
        sent: &sent,
        remote_tx: remote_tx.clone(),
        figures_dir: &figures_dir,
        recordings_dir: &recordings_dir,
    };
    sup.supervise(&watch, &mut remote_rx, deadline).await;
    let interrupted = sup.interrupted();
    let mut failed = std::mem::take(&mut sup.failed);
    if let Some(inbox) = &mut inbox {
        collect_outside(inbox, &externals, &figures_dir, &mut failed).await;
    }
    drop(launcher_token);
    progress.lock().expect("progress lock").finish();
    if let Some(live) = live {
        live.stop().await;
    }
    super::close(&session).await;
    if !l.quiet && !failed.is_empty() {
        eprintln!("processes that did not exit cleanly: {}", failed.join(", "));
    }
    let refused = denials::count() - refused_before;
    if refused > 0 {
        eprintln!("the router refused {refused} message(s) or connection(s) during the run");
    }

    let owners = secure.as_ref().map(|s| s.policy().plant_owners());
    finish(
        l,
        &plan.spec,
        &id,
        owners,
        started.elapsed().as_secs_f64(),
        interrupted,
    )
}

/// The run folder of a launch whose processes are over: the report assembled from their
/// figures files, and the processes' recordings merged into one (`owners`: the plant owners a
/// secure run enforced).
fn finish(
    l: &Launch,
    spec: &RunSpec,
    id: &str,
    owners: Option<std::collections::BTreeMap<VehicleId, mergebed_protocol::PlantId>>,
    wall_s: f64,
    interrupted: bool,
) -> Result<Launched, String> {
    let figures_dir = l.out.join("figures");
    let recordings_dir = l.out.join("recordings");
    let info = RunInfo {
        scenario: l.scenario.clone(),
        mode: l.mode,
        clock: l.clock,
        schedule: spec.schedule.clone(),
        wall_s,
        interrupted,
        keep_traces: true,
    };
    let data = assemble::from_processes(&info, read_figures(&figures_dir));
    output::write_run(&l.out, &data).map_err(|e| format!("{}: {e}", l.out.display()))?;
    if let Some(path) = &l.record {
        let header = RunHeader::new(id, &l.scenario, l.mode, l.clock, l.total_plants(), l.speed)
            .with_owners(owners);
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
        let warnings = merge::merge(path, &inputs, &header, &spec.model, &data)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn lab() -> Launch {
        Launch {
            scenario: Scenario::from_toml(include_str!("../../scenarios/lab-5-robots.toml"))
                .unwrap(),
            mode: Mode::Event,
            clock: Clock::Lockstep,
            speed: 1.0,
            plants: 1,
            out: PathBuf::from("/nonexistent/never-written"),
            net: NetArgs::default(),
            timeout: 60.0,
            per_process: 1,
            quiet: true,
            record: None,
            foxglove: None,
            secure: None,
            hosts: Vec::new(),
            place: Vec::new(),
            hosts_timeout: 1.0,
            outside: Vec::new(),
        }
    }

    fn with_hosts(hosts: &[&str]) -> Launch {
        let mut l = lab();
        l.hosts = hosts.iter().map(|h| h.to_string()).collect();
        l.net.listen = vec!["tcp/127.0.0.1:7447".into()];
        l
    }

    fn refused(l: &Launch, set_hosts: Option<&[String]>, what: &str) {
        match plan(l, set_hosts) {
            Ok(_) => panic!("planned, but should refuse with {what:?}"),
            Err(e) => assert!(e.contains(what), "{what:?} not in: {e}"),
        }
    }

    fn vehicle(id: VehicleId) -> Process {
        Process::Vehicle { id }
    }

    fn remote(host: &str, process: Process) -> Remote {
        Remote {
            host: host.into(),
            process,
            exit: None,
        }
    }

    fn ended(r: &mut Remote) {
        r.exit = Some(ProcessExit {
            run_id: "r".into(),
            host: r.host.clone(),
            process: r.process.clone(),
            code: Some(0),
            signal: None,
            stopped: None,
            figures: Vec::new(),
            missing: Vec::new(),
            recordings: Vec::new(),
        });
    }

    #[test]
    fn the_hosts_get_their_grace_then_a_stop_then_are_given_up_on() {
        let remotes = vec![remote("b", Process::Coordinator), remote("c", vehicle(1))];
        let mut sup = Supervisor::new(Vec::new(), Vec::new(), remotes, true);
        let t0 = tokio::time::Instant::now();
        let ms = Duration::from_millis(1);
        // The run goes on while the coordinator runs (on host b).
        assert!(matches!(sup.hosts_step(t0), HostsStep::Wait));
        assert_eq!(sup.hosts, HostsWait::Running);
        assert!(!sup.hosts_over_here());
        ended(&mut sup.remotes[0]);
        assert!(matches!(sup.hosts_step(t0), HostsStep::Wait));
        let t1 = t0 + REMOTE_GRACE;
        assert_eq!(sup.hosts, HostsWait::Reporting { until: t1 });
        assert!(sup.hosts_over_here());
        assert!(matches!(sup.hosts_step(t1 - ms), HostsStep::Wait));
        match sup.hosts_step(t1) {
            HostsStep::Stop(hosts) => assert_eq!(hosts, ["c"]),
            _ => panic!("the hosts are told to stop what still runs"),
        }
        let t2 = t1 + process_line::STOP_GRACE + ASK_TIMEOUT;
        assert!(matches!(sup.hosts_step(t2 - ms), HostsStep::Wait));
        assert!(sup.failed.is_empty());
        assert!(matches!(sup.hosts_step(t2), HostsStep::GiveUp));
        assert_eq!(sup.failed, ["vehicle 1 on host c (no exit reported)"]);
        assert!(!sup.interrupted(), "the run ended by itself");
    }

    #[test]
    fn a_plant_that_dies_interrupts_the_run_and_an_interrupt_starts_the_hosts_grace() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let spawn = |program: &str| tokio::process::Command::new(program).spawn().unwrap();
            let local = vec![
                ("plant 0".to_string(), spawn("false")),
                ("vehicle 2".to_string(), spawn("true")),
            ];
            let mut sup = Supervisor::new(local, Vec::new(), vec![remote("b", vehicle(1))], true);
            let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
            let mut died = false;
            while sup.local_pending() && tokio::time::Instant::now() < deadline {
                died |= sup.reap().await;
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            assert!(died, "a plant that exits with an error ends the run");
            assert!(!sup.local_pending());
            assert_eq!(sup.failed.len(), 1, "{:?}", sup.failed);
            assert!(sup.failed[0].starts_with("plant 0"), "{:?}", sup.failed);
            assert!(sup.pending(), "vehicle 1 on host b has not reported");

            let now = tokio::time::Instant::now();
            assert!(matches!(sup.hosts_step(now), HostsStep::Wait));
            assert_eq!(
                sup.hosts,
                HostsWait::Running,
                "no coordinator end, no interrupt yet"
            );
            assert_eq!(sup.interrupt(now), ["b"]);
            assert!(sup.interrupted());
            assert!(matches!(sup.hosts_step(now), HostsStep::Wait));
            assert_eq!(
                sup.hosts,
                HostsWait::Reporting {
                    until: now + REMOTE_GRACE
                }
            );
            // Nothing is left here to kill: the grace only clears.
            sup.kill_overdue(now + Duration::from_secs(10)).await;
            assert_eq!(sup.stage, Stage::Interrupted { kill_at: None });
            assert_eq!(sup.failed.len(), 1);
        });
    }

    #[test]
    fn a_plain_launch_runs_everything_here_one_vehicle_per_process() {
        let p = plan(&lab(), None).unwrap();
        let mut want = vec![
            (Process::Coordinator, Site::Local),
            (
                Process::Plant {
                    id: 0,
                    vehicles: None,
                },
                Site::Local,
            ),
        ];
        want.extend((1..=5).map(|v| (vehicle(v), Site::Local)));
        assert_eq!(p.placed, want);
        assert!(p.hosts_used.is_empty());
        assert_eq!(p.spec.members().len(), 7);

        let mut grouped = lab();
        grouped.per_process = 2;
        let vehicles: Vec<Process> = plan(&grouped, None)
            .unwrap()
            .placed
            .into_iter()
            .skip(2)
            .map(|(p, _)| p)
            .collect();
        assert_eq!(
            vehicles,
            [vec![1, 2], vec![3, 4], vec![5]].map(|ids| Process::Vehicles { ids })
        );
    }

    #[test]
    fn vehicles_go_round_robin_over_the_hosts_unless_placed() {
        let p = plan(&with_hosts(&["b", "c"]), None).unwrap();
        let b = Site::Host("b".into());
        let c = Site::Host("c".into());
        // Vehicle i goes to host (i - 1) mod 2; a site's processes are listed together.
        let sites: Vec<(Process, Site)> = p.placed.iter().skip(2).cloned().collect();
        assert_eq!(
            sites,
            [
                (vehicle(1), b.clone()),
                (vehicle(3), b.clone()),
                (vehicle(5), b.clone()),
                (vehicle(2), c.clone()),
                (vehicle(4), c.clone()),
            ]
        );
        assert_eq!(p.placed[0], (Process::Coordinator, Site::Local));
        assert_eq!(p.placed[1].1, Site::Local);
        assert_eq!(p.hosts_used, ["b", "c"]);

        let mut l = with_hosts(&["b", "c"]);
        l.place = vec![
            (Placed::Coordinator, LAUNCHER.into()),
            (Placed::Plant(None), "b".into()),
            (Placed::Vehicle(3), "c".into()),
            (Placed::Vehicle(1), LOCAL.into()),
        ];
        let p = plan(&l, None).unwrap();
        let site = |want: &Process| p.placed.iter().find(|(q, _)| q == want).unwrap().1.clone();
        assert_eq!(site(&Process::Coordinator), Site::Launcher);
        assert_eq!(
            site(&Process::Plant {
                id: 0,
                vehicles: None
            }),
            b
        );
        assert_eq!(site(&vehicle(1)), Site::Local);
        assert_eq!(site(&vehicle(3)), c);
        // The rest round robin, in arrival order.
        assert_eq!(site(&vehicle(2)), b);
        assert_eq!(site(&vehicle(4)), c);
        assert_eq!(site(&vehicle(5)), b);
    }

    #[test]
    fn outside_plants_take_their_vehicles_and_the_rest_are_shared() {
        let mut l = lab();
        l.plants = 1;
        l.outside = vec![OutsidePlant {
            vehicles: vec![3],
            robots: None,
        }];
        let p = plan(&l, None).unwrap();
        assert_eq!(p.spec.plants, 2);
        assert_eq!(
            p.placed[1].0,
            Process::Plant {
                id: 0,
                vehicles: Some(vec![1, 2, 4, 5])
            }
        );
        l.outside[0].vehicles = vec![1, 2, 3, 4, 5];
        refused(&l, None, "simulated plant 0 would own no vehicle");
        l.outside[0].vehicles = vec![9];
        refused(&l, None, "vehicle 9 is not in the run");
        l.outside[0].vehicles = vec![];
        refused(&l, None, "has no vehicle");
    }

    #[test]
    fn a_launch_that_cannot_work_is_refused_before_anything_starts() {
        let mut l = with_hosts(&["b"]);
        l.net.listen.clear();
        refused(&l, None, "--hosts: give --listen");
        refused(&with_hosts(&["b", "b"]), None, "listed twice");
        let mut l = lab();
        l.place = vec![(Placed::Vehicle(2), "b".into())];
        refused(&l, None, "needs --hosts");
        let mut l = with_hosts(&["b"]);
        l.place = vec![(Placed::Vehicle(9), "b".into())];
        refused(&l, None, "--place: vehicle-9");
        l.place = vec![(Placed::Vehicle(2), "z".into())];
        refused(&l, None, "is not one of --hosts");
        l.place = vec![(Placed::Plant(Some(1)), "b".into())];
        refused(&l, None, "plant-1");
        l.place = vec![
            (Placed::Plant(None), "b".into()),
            (Placed::Plant(Some(0)), "b".into()),
        ];
        refused(&l, None, "placed twice");

        let mut l = lab();
        l.secure = Some(SecureRun::Fresh);
        l.net.connect = vec!["tcp/127.0.0.1:7447".into()];
        refused(&l, None, "drop --connect");
        let mut l = with_hosts(&["b"]);
        l.secure = Some(SecureRun::Fresh);
        refused(&l, None, "make the set first");
        let mut l = with_hosts(&["b", "c"]);
        l.secure = Some(SecureRun::Set("certs".into()));
        refused(&l, Some(&["b".to_string()]), "no identity for host `c`");
        assert!(plan(&l, Some(&["b".to_string(), "c".to_string()])).is_ok());

        let mut l = lab();
        l.outside = vec![OutsidePlant {
            vehicles: vec![5],
            robots: Some("robots.toml".into()),
        }];
        refused(&l, None, "--clock realtime");
        l.clock = Clock::Realtime;
        l.speed = 2.0;
        refused(&l, None, "--speed 2 must be 1");
        l.speed = 1.0;
        assert!(plan(&l, None).is_ok());

        let mut l = lab();
        l.scenario = l
            .scenario
            .with_overrides(&["arrivals.insertion=when-safe".into()])
            .unwrap();
        l.plants = 2;
        refused(&l, None, "arrivals.insertion");
    }
}
