//! `mergebed run`: spawns the coordinator, the plant(s) and one process per vehicle on this
//! machine, lets them run the scenario over Zenoh, and collects their figures into one run
//! folder with the same outputs as `mergebed sim`.
//!
//! Process policy: every vehicle process starts before the run starts (a process per scheduled
//! vehicle, waiting for its first measurement) and exits once the queue drops it (it is no longer
//! anyone's i_p or i_c) or the run ends. The launcher is the Zenoh router everyone connects to
//! (or, with `--connect`, a client of an outside router, like its children), so an outside
//! process (a monitor, a robot bridge) can join with `--connect` to the same endpoint.

use super::{open_session, NetArgs};
use crate::assemble::{self, RunInfo};
use crate::figures::{self, ProcessFigures};
use crate::output::{self, CrossingProgress, RunData};
use crate::record::file::RunHeader;
use crate::record::live::Live;
use crate::record::merge;
use crate::secure::{certs, denials, Identity, Policy, Secure};
use mergebed_common::arrivals;
use mergebed_common::model::Model;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::keys::{Channel, Keys, Member};
use mergebed_protocol::{Clock, Mode};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::process::{Child, Command};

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
            let policy = Policy::split(&fresh_id, vehicles, l.plants, &[], &[])?;
            let mut names = certs::default_router_names();
            for e in &l.net.listen {
                if let Some(host) = e
                    .strip_prefix("tls/")
                    .and_then(|r| r.rsplit_once(':'))
                    .map(|(h, _)| h.to_string())
                {
                    if host != "0.0.0.0" && !names.contains(&host) {
                        names.push(host);
                    }
                }
            }
            certs::issue(&policy, &names, FRESH_DAYS, &dir)?;
            dir
        }
    };
    let secure = Secure::load(&dir, Identity::Launcher)?;
    let id = secure.policy().run_id().to_string();
    secure
        .policy()
        .check_run(&id, vehicles, l.plants)
        .map_err(|e| format!("--secure={}: {e}", dir.display()))?;
    Ok((id, secure))
}

/// The outcome of one launched run.
pub struct Launched {
    pub data: RunData,
    pub dir: PathBuf,
    pub interrupted: bool,
}

fn free_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| format!("no free port: {e}"))?;
    l.local_addr()
        .map(|a| a.port())
        .map_err(|e| format!("no free port: {e}"))
}

/// Where the children connect: the launcher's listen endpoints, with wildcard hosts made local.
fn child_endpoints(listen: &[String]) -> Vec<String> {
    listen
        .iter()
        .map(|e| e.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]"))
        .collect()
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

/// Runs one mode of a scenario as real processes; returns the collected outputs.
pub async fn launch(l: &Launch) -> Result<Launched, String> {
    let started = Instant::now();
    match &l.secure {
        Some(SecureRun::Fresh) if !l.net.connect.is_empty() => {
            return Err(
                "--secure without a folder makes a fresh set that only this launcher \
                 knows, so it must be the router: drop --connect, or make a set with \
                 `mergebed certs` and give it to the router and to --secure=DIR"
                    .into(),
            );
        }
        // Refuse a set that cannot be read before anything is written.
        Some(SecureRun::Set(dir)) => {
            certs::Manifest::read(&certs::absolute(dir).map_err(|e| format!("--secure: {e}"))?)?;
        }
        _ => {}
    }
    std::fs::create_dir_all(&l.out).map_err(|e| format!("{}: {e}", l.out.display()))?;
    let scenario_file = l.out.join("scenario.toml");
    std::fs::write(&scenario_file, l.scenario.to_toml())
        .map_err(|e| format!("{}: {e}", scenario_file.display()))?;
    let figures_dir = l.out.join("figures");
    let _ = std::fs::remove_dir_all(&figures_dir);
    let recordings_dir = l.out.join("recordings");
    let _ = std::fs::remove_dir_all(&recordings_dir);
    let schedule = arrivals::schedule(&l.scenario);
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
            net.listen = vec![format!("{proto}/127.0.0.1:{}", free_port()?)];
        }
        child_endpoints(&net.listen)
    };
    let session = open_session(&net, secure.as_ref(), l.scenario.network.lease_s).await?;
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

    let model = Model::from_scenario(&l.scenario);
    let live = match l.foxglove {
        Some(addr) => {
            let vehicles: Vec<_> = schedule.iter().map(|a| a.vehicle).collect();
            let live =
                Live::start(addr, &session, &Keys::new(&id), &model, &vehicles, l.plants).await?;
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
    let mut common: Vec<String> = vec![
        "--run-id".into(),
        id.clone(),
        "--scenario".into(),
        scenario_file.display().to_string(),
        "--mode".into(),
        l.mode.name().into(),
        "--clock".into(),
        l.clock.name().into(),
        "--speed".into(),
        l.speed.to_string(),
        "--plants".into(),
        l.plants.to_string(),
        "--figures".into(),
        figures_dir.display().to_string(),
    ];
    for e in &children_connect {
        common.push("--connect".into());
        common.push(e.clone());
    }
    if let Some(s) = &secure {
        common.push("--secure".into());
        common.push(s.dir().display().to_string());
    }
    if live.is_some() {
        common.push("--monitor".into());
    }
    let recording_of = |m: Member| recordings_dir.join(format!("{}-{}.mcap", m.role(), m.number()));
    // A process: its subcommand, its own arguments, and where it records (a `vehicles` process
    // records each vehicle into the file `recording_of` names, through its {id} path).
    let spawn =
        |command: &str, extra: Vec<String>, record: Option<PathBuf>| -> Result<Child, String> {
            let record: Vec<String> = match (&l.record, record) {
                (Some(_), Some(file)) => vec![
                    "--record".into(),
                    file.display().to_string(),
                    "--record-bare".into(),
                ],
                _ => Vec::new(),
            };
            let mut cmd = Command::new(&exe);
            cmd.arg(command)
                .args(&common)
                .args(extra)
                .args(record)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(if l.quiet {
                    Stdio::null()
                } else {
                    Stdio::inherit()
                })
                .kill_on_drop(true);
            // If the launcher itself dies (even by SIGKILL), its children are told to stop (SIGTERM:
            // they write what they measured and exit) instead of running on as orphans.
            // SAFETY: prctl(2) only sets an attribute of the child being started; no allocation or
            // lock is touched between fork and exec.
            unsafe {
                cmd.pre_exec(|| {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
            cmd.spawn()
                .map_err(|e| format!("cannot start the {command} process: {e}"))
        };
    let mut children: Vec<(String, Child)> = Vec::new();
    let mut members = vec![Member::Coordinator];
    members.extend((0..l.plants).map(Member::Plant));
    for m in &members {
        let extra = match m {
            Member::Coordinator => vec![],
            _ => vec!["--id".into(), m.number().to_string()],
        };
        children.push((
            m.to_string(),
            spawn(m.role(), extra, Some(recording_of(*m)))?,
        ));
    }
    let per = l.per_process.max(1) as usize;
    for group in vehicles.chunks(per) {
        if per == 1 {
            let m = Member::Vehicle(group[0]);
            let extra = vec!["--id".into(), group[0].to_string()];
            children.push((
                m.to_string(),
                spawn("vehicle", extra, Some(recording_of(m)))?,
            ));
        } else {
            let mut ids = group.to_vec();
            ids.sort_unstable();
            let list = crate::args::ids_text(&ids);
            let record = recordings_dir.join(format!("vehicle-{}.mcap", super::roles::RECORD_ID));
            let extra = vec!["--ids".into(), list.clone()];
            children.push((
                format!("vehicles {list}"),
                spawn("vehicles", extra, Some(record))?,
            ));
        }
    }
    members.extend(vehicles.iter().map(|v| Member::Vehicle(*v)));
    if !l.quiet {
        eprintln!(
            "run {id}: {} processes ({} vehicles, {} per process), {} clock, {} mode",
            children.len(),
            schedule.len(),
            per,
            l.clock,
            l.mode
        );
        if let Some(s) = &secure {
            eprintln!(
                "secure run: mutual TLS on {}, certificates in {}",
                children_connect.join(", "),
                s.dir().display()
            );
        }
    }

    // Wait for every child; Ctrl-C or the timeout interrupts them (they write what they have).
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(l.timeout);
    let mut interrupted = false;
    let mut failed: Vec<String> = Vec::new();
    let ctrl_c = super::shutdown_signal();
    tokio::pin!(ctrl_c);
    for (name, child) in children.iter_mut() {
        loop {
            tokio::select! {
                status = child.wait() => {
                    match status {
                        Ok(s) if s.success() => {}
                        Ok(s) => failed.push(format!("{name} ({s})")),
                        Err(e) => failed.push(format!("{name} ({e})")),
                    }
                    break;
                }
                _ = &mut ctrl_c, if !interrupted => {
                    interrupted = true;
                }
                _ = tokio::time::sleep_until(deadline), if !interrupted => {
                    interrupted = true;
                }
            }
            if interrupted {
                break;
            }
        }
        if interrupted {
            break;
        }
    }
    if interrupted {
        if !l.quiet {
            eprintln!("interrupting the run: every process writes what it measured");
        }
        for (_, c) in children.iter() {
            interrupt(c);
        }
        let grace = tokio::time::Instant::now() + Duration::from_secs(10);
        for (name, c) in children.iter_mut() {
            match tokio::time::timeout_at(grace, c.wait()).await {
                Ok(_) => {}
                Err(_) => {
                    let _ = c.kill().await;
                    failed.push(format!("{name} (killed after the grace period)"));
                }
            }
        }
    }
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

    let info = RunInfo {
        scenario: l.scenario.clone(),
        mode: l.mode,
        clock: l.clock,
        schedule,
        wall_s: started.elapsed().as_secs_f64(),
        interrupted,
        keep_traces: true,
    };
    let data = assemble::from_processes(&info, read_figures(&figures_dir));
    output::write_run(&l.out, &data).map_err(|e| format!("{}: {e}", l.out.display()))?;
    if let Some(path) = &l.record {
        let header = RunHeader::new(&id, &l.scenario, l.mode, l.clock, l.plants, l.speed);
        let mut inputs: Vec<PathBuf> = members.iter().copied().map(recording_of).collect();
        inputs.retain(|p| p.exists());
        let warnings = merge::merge(path, &inputs, &header, &model, &data)?;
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
