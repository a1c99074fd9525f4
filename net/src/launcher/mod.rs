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
//! (`mergebed host`, the `host` module): the launcher places them ([`placement`]), asks each host
//! to start its share before it starts its own, and takes each remote process's exit report
//! (with its figures) as it takes a local child's exit, so the run folder is the same.

mod finish;
mod plan;
mod start;
mod supervise;

pub use finish::read_figures;
use finish::{collect_outside, finish};
use plan::{plan, Plan, Site};
use supervise::{
    watch_hosts, Children, Hosted, Remote, RemoteEvent, Supervisor, Watch, ASK_TIMEOUT,
};

use super::{open_session, NetArgs};
use crate::args::{Placed, LAUNCHER, LOCAL};
use crate::host_client;
use crate::live::Live;
use crate::process_line::{self, child_endpoints, ProcessLine};
use crate::roles::RoleArgs;
use crate::secure::{certs, denials, Identity, Policy, Secure, SecureError};
use crate::Error;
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
    fn owners(&self, spec: &RunSpec) -> Result<Option<Vec<Vec<VehicleId>>>, Error> {
        let vehicles = spec.vehicles();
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
                return Err(Error::Placement(format!(
                    "plant {p} (outside the launcher) has no vehicle"
                )));
            }
            for v in list {
                spec.check_member(Member::Vehicle(*v)).map_err(|e| {
                    Error::not_in_run(format!("plant {p} (outside the launcher)"), e)
                })?;
                if !seen.insert(*v) {
                    return Err(Error::Placement(format!(
                        "vehicle {v} is given to two outside plants"
                    )));
                }
            }
        }
        let lists = arrivals::split_owners(&vehicles, self.total_plants(), &explicit)?;
        if let Some(p) = (0..self.plants).find(|p| lists[*p as usize].is_empty()) {
            return Err(Error::Placement(format!(
                "simulated plant {p} would own no vehicle: the outside plants take {} of {} vehicles; use fewer --plants",
                seen.len(),
                vehicles.len()
            )));
        }
        Ok(Some(lists))
    }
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
) -> Result<(String, Secure), Error> {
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
    Ok((id, secure))
}

/// The outcome of one launched run.
pub struct Launched {
    pub data: RunData,
    pub dir: PathBuf,
    pub interrupted: bool,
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

/// Runs one mode of a scenario as real processes; returns the collected outputs. In phases:
/// [`Prepared::new`] (the plan and the run folder, before any socket opens), [`Network::open`]
/// (the launcher's session and what listens on it), [`start::on_hosts`] (asked first, so that a
/// refusal stops the run before anything starts here), [`start::here`], then the supervision
/// ([`Supervisor`]) until every process is over, and [`finish`].
pub async fn launch(l: &Launch) -> Result<Launched, Error> {
    let started = Instant::now();
    let run = Prepared::new(l)?;
    let net = Network::open(l, &run).await?;
    let exe =
        std::env::current_exe().map_err(|e| format!("cannot find the mergebed binary: {e}"))?;
    let mut role_args = RoleArgs::of_run(
        &run.id,
        &run.scenario_file,
        (l.mode, l.clock, l.speed, l.total_plants()),
        &run.figures_dir,
        &net.children_connect,
        run.secure.as_ref().map(|s| s.dir()),
        net.live.is_some(),
    );
    role_args.net.direct = run.direct;
    let common = role_args.to_args();
    let (remote_tx, mut remote_rx) = tokio::sync::mpsc::unbounded_channel::<RemoteEvent>();
    let (remotes, _remote_watch) = start::on_hosts(l, &run, &net, remote_tx.clone()).await?;
    let (hosted, children) = start::here(l, &run, &net.session, &exe, &common)?;
    if !l.quiet {
        start::announce(l, &run, &net, &remotes);
    }

    // Wait for every process, here and on the hosts; Ctrl-C or the timeout interrupts them
    // (they write what they have).
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(l.timeout);
    let mut sup = Supervisor::new(children, hosted, remotes, l.quiet);
    let watch = Watch {
        session: &net.session,
        id: &run.id,
        sent: &net.sent,
        remote_tx: remote_tx.clone(),
        figures_dir: &run.figures_dir,
        recordings_dir: &run.recordings_dir,
    };
    sup.supervise(&watch, &mut remote_rx, deadline).await;
    drop(watch);
    let interrupted = sup.interrupted();
    let mut failed = std::mem::take(&mut sup.failed);
    net.close(&run, &mut failed).await;
    if !l.quiet && !failed.is_empty() {
        eprintln!("processes that did not exit cleanly: {}", failed.join(", "));
    }
    let refused = denials::count() - run.refused_before;
    if refused > 0 {
        eprintln!("the router refused {refused} message(s) or connection(s) during the run");
    }

    Ok(finish(
        l,
        &run.plan.spec,
        &run.id,
        started.elapsed().as_secs_f64(),
        interrupted,
    )?)
}

/// A launch's plan, run id and run folder, made before any socket opens: a plan or a
/// certificate set that cannot work is refused here, with nothing started.
struct Prepared {
    plan: Plan,
    scenario_file: PathBuf,
    figures_dir: PathBuf,
    recordings_dir: PathBuf,
    vehicles: Vec<VehicleId>,
    id: String,
    secure: Option<Secure>,
    /// What the router had refused before the run (a run reports only its own refusals).
    refused_before: u64,
    /// The processes it starts here link directly ([`direct_links`]).
    direct: bool,
}

/// Whether a launch's own processes link directly to each other (`NetArgs::direct`): a lockstep
/// run, not secure (its router must see every message to enforce the rules), that this launcher
/// routes alone, with every process on this machine and none from outside (no hosts, outside
/// plants, robots or external controllers, which join through the router as clients), and no
/// role inside the launcher (it is on the router's session, which a direct peer does not count
/// among the peers it waits to be linked to before it joins: `wait_for_direct_links`).
fn direct_links(l: &Launch, secure: bool) -> bool {
    l.clock.is_lockstep()
        && !secure
        && l.hosts.is_empty()
        && !l.place.iter().any(|(_, site)| site == LAUNCHER)
        && l.net.connect.is_empty()
        && l.net.zenoh_config.is_none()
        && l.outside.is_empty()
        && l.scenario.control.kind != mergebed_common::scenario::ControllerKind::External
}

impl Prepared {
    fn new(l: &Launch) -> Result<Prepared, Error> {
        // Refuse a set that cannot be read before anything is written.
        let set_hosts = match &l.secure {
            Some(SecureRun::Set(dir)) => Some(
                certs::Manifest::read(
                    &certs::absolute(dir)
                        .map_err(|e| SecureError::BadSet(format!("--secure: {e}")))?,
                )?
                .hosts,
            ),
            _ => None,
        };
        let plan = plan(l, set_hosts.as_deref())?;
        std::fs::create_dir_all(&l.out).map_err(|e| format!("{}: {e}", l.out.display()))?;
        let scenario_file = l.out.join("scenario.toml");
        std::fs::write(&scenario_file, l.scenario.to_toml())
            .map_err(|e| format!("{}: {e}", scenario_file.display()))?;
        let figures_dir = l.out.join("figures");
        let _ = std::fs::remove_dir_all(&figures_dir);
        let recordings_dir = l.out.join("recordings");
        let _ = std::fs::remove_dir_all(&recordings_dir);
        let vehicles = plan.spec.vehicles();
        let (id, secure) = match &l.secure {
            Some(how) => {
                let (id, s) = secure_setup(l, how, run_id(&l.scenario, l.mode), &vehicles)?;
                (id, Some(s))
            }
            None => (run_id(&l.scenario, l.mode), None),
        };
        let mut plan = plan;
        if let Some(s) = &secure {
            plan.spec = s.fit(&id, &plan.spec)?;
        }
        Ok(Prepared {
            plan,
            scenario_file,
            figures_dir,
            recordings_dir,
            vehicles,
            id,
            direct: direct_links(l, secure.is_some()),
            secure,
            refused_before: denials::count(),
        })
    }
}

/// The launcher's session (the run's router, or a client of an outside one) and what it holds
/// while the run goes.
struct Network {
    session: zenoh::Session,
    /// Where the children connect.
    children_connect: Vec<String>,
    /// The hosts serving this run stop its processes when this token goes away, and act on a
    /// request only once this launcher confirms it sent it ([`Network::sent`]).
    token: zenoh::liveliness::LivelinessToken,
    sent: host_client::SentRequests,
    _confirm: Option<zenoh::query::Queryable<()>>,
    /// The plants this launcher does not start, whose figures come over Zenoh (`inbox`).
    externals: Vec<Member>,
    inbox: Option<crate::inbox::FiguresInbox>,
    /// Progress, from the run's index channel.
    progress: Arc<Mutex<CrossingProgress>>,
    _progress_sub: Option<zenoh::pubsub::Subscriber<()>>,
    live: Option<Live>,
}

impl Network {
    async fn open(l: &Launch, run: &Prepared) -> Result<Network, Error> {
        let mut net = l.net.clone();
        net.direct = run.direct;
        let children_connect = if !net.connect.is_empty() {
            net.connect.clone()
        } else {
            if net.listen.is_empty() {
                let proto = if run.secure.is_some() { "tls" } else { "tcp" };
                net.listen = vec![format!("{proto}/127.0.0.1:{}", super::free_port()?)];
            }
            child_endpoints(&net.listen)
        };
        let session = open_session(&net, run.secure.as_ref(), l.scenario.network.lease_s).await?;
        let keys = Keys::new(&run.id);
        let token = session
            .liveliness()
            .declare_token(keys.launcher())
            .await
            .map_err(|e| format!("cannot declare liveliness: {e}"))?;
        let externals: Vec<Member> = l
            .outside_plants()
            .filter(|(_, o)| o.robots.is_none())
            .map(|(p, _)| Member::Plant(p))
            .collect();
        let inbox = if externals.is_empty() {
            None
        } else {
            Some(
                crate::inbox::FiguresInbox::open(&session, &run.id, Some(externals.clone()))
                    .await?,
            )
        };
        let sent = host_client::SentRequests::default();
        let _confirm = if l.hosts.is_empty() {
            None
        } else {
            Some(sent.confirm(&session, &keys).await?)
        };
        let progress = Arc::new(Mutex::new(CrossingProgress::new(
            !l.quiet,
            run.plan.spec.schedule().len(),
        )));
        let _progress_sub = if l.quiet {
            None
        } else {
            let progress = progress.clone();
            session
                .declare_subscriber(keys.channel(Channel::Index))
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
                    &keys,
                    run.plan.spec.model(),
                    &run.vehicles,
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
        Ok(Network {
            session,
            children_connect,
            token,
            sent,
            _confirm,
            externals,
            inbox,
            progress,
            _progress_sub,
            live,
        })
    }

    /// The run is over: the outside plants' figures (their failures into `failed`), then the
    /// token, the progress bar, the live view and the session go.
    async fn close(mut self, run: &Prepared, failed: &mut Vec<String>) {
        if let Some(inbox) = &mut self.inbox {
            collect_outside(inbox, &self.externals, &run.figures_dir, failed).await;
        }
        drop(self.token);
        self.progress.lock().expect("progress lock").finish();
        if let Some(live) = self.live {
            live.stop().await;
        }
        super::close(&self.session).await;
    }
}

#[cfg(test)]
mod tests {
    use super::plan::*;
    use super::supervise::*;
    use super::*;

    fn lab() -> Launch {
        Launch {
            scenario: mergebed_common::testing::lab5(),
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

    #[test]
    fn only_a_plain_lockstep_run_of_this_machine_links_directly() {
        assert!(direct_links(&lab(), false));
        assert!(!direct_links(&lab(), true), "secure");
        let realtime = Launch {
            clock: Clock::Realtime,
            ..lab()
        };
        assert!(!direct_links(&realtime, false));
        assert!(!direct_links(&with_hosts(&["b"]), false));
        let mut outside_router = lab();
        outside_router.net.connect = vec!["tcp/10.0.0.1:7447".into()];
        assert!(!direct_links(&outside_router, false));
        let external = Launch {
            scenario: lab()
                .scenario
                .with_overrides(&["control.kind=external".into()])
                .unwrap(),
            ..lab()
        };
        assert!(!direct_links(&external, false));
        let mut in_launcher = lab();
        in_launcher.place = vec![(Placed::Coordinator, LAUNCHER.into())];
        assert!(!direct_links(&in_launcher, false), "a role in the launcher");
        in_launcher.place = vec![(Placed::Plant(None), LOCAL.into())];
        assert!(
            direct_links(&in_launcher, false),
            "placed here, as processes"
        );
    }

    fn with_hosts(hosts: &[&str]) -> Launch {
        let mut l = lab();
        l.hosts = hosts.iter().map(|h| h.to_string()).collect();
        l.net.listen = vec!["tcp/127.0.0.1:7447".into()];
        l
    }

    /// `plan` refuses `l` with an error of `code` (`None`: no code) that names `what`.
    #[track_caller]
    fn refused(l: &Launch, set_hosts: Option<&[String]>, code: Option<&str>, what: &str) {
        match plan(l, set_hosts) {
            Ok(_) => panic!("planned, but should refuse with {what:?}"),
            Err(e) => {
                assert_eq!(e.code().as_deref(), code, "{e}");
                assert!(e.to_string().contains(what), "{what:?} not in: {e}");
            }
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
        assert_eq!(p.spec.plants(), 2);
        assert_eq!(
            p.placed[1].0,
            Process::Plant {
                id: 0,
                vehicles: Some(vec![1, 2, 4, 5])
            }
        );
        l.outside[0].vehicles = vec![1, 2, 3, 4, 5];
        refused(
            &l,
            None,
            Some("bad-placement"),
            "simulated plant 0 would own no vehicle",
        );
        l.outside[0].vehicles = vec![9];
        refused(
            &l,
            None,
            Some("not-a-member"),
            "plant 1 (outside the launcher): vehicle 9",
        );
        l.outside[0].vehicles = vec![];
        refused(&l, None, Some("bad-placement"), "has no vehicle");
    }

    #[test]
    fn a_launch_that_cannot_work_is_refused_before_anything_starts() {
        let mut l = with_hosts(&["b"]);
        l.net.listen.clear();
        refused(&l, None, Some("bad-placement"), "--hosts: give --listen");
        refused(
            &with_hosts(&["b", "b"]),
            None,
            Some("bad-placement"),
            "listed twice",
        );
        let mut l = lab();
        l.place = vec![(Placed::Vehicle(2), "b".into())];
        refused(&l, None, Some("bad-placement"), "needs --hosts");
        let mut l = with_hosts(&["b"]);
        l.place = vec![(Placed::Vehicle(9), "b".into())];
        refused(&l, None, Some("not-a-member"), "--place vehicle-9");
        l.place = vec![(Placed::Vehicle(2), "z".into())];
        refused(&l, None, Some("bad-placement"), "is not one of --hosts");
        l.place = vec![(Placed::Plant(Some(1)), "b".into())];
        refused(&l, None, Some("bad-placement"), "plant-1");
        l.place = vec![
            (Placed::Plant(None), "b".into()),
            (Placed::Plant(Some(0)), "b".into()),
        ];
        refused(&l, None, Some("bad-placement"), "placed twice");

        let mut l = lab();
        l.secure = Some(SecureRun::Fresh);
        l.net.connect = vec!["tcp/127.0.0.1:7447".into()];
        refused(&l, None, Some("secure-link"), "drop --connect");
        let mut l = with_hosts(&["b"]);
        l.secure = Some(SecureRun::Fresh);
        refused(
            &l,
            None,
            Some("secure-missing-identity"),
            "make the set first",
        );
        let mut l = with_hosts(&["b", "c"]);
        l.secure = Some(SecureRun::Set("certs".into()));
        refused(
            &l,
            Some(&["b".to_string()]),
            Some("secure-missing-identity"),
            "no identity for host `c`",
        );
        assert!(plan(&l, Some(&["b".to_string(), "c".to_string()])).is_ok());

        let mut l = lab();
        l.outside = vec![OutsidePlant {
            vehicles: vec![5],
            robots: Some("robots.toml".into()),
        }];
        refused(&l, None, None, "--clock realtime");
        l.clock = Clock::Realtime;
        l.speed = 2.0;
        refused(&l, None, None, "--speed 2 must be 1");
        l.speed = 1.0;
        assert!(plan(&l, None).is_ok());

        let mut l = lab();
        l.scenario = l
            .scenario
            .with_overrides(&["arrivals.insertion=when-safe".into()])
            .unwrap();
        l.plants = 2;
        refused(&l, None, Some("scenario-unsupported"), "arrivals.insertion");
    }
}
