//! `mergebed host`: a machine's agent. It joins a launcher's Zenoh network, announces itself
//! (liveliness token `mergebed-host/<name>/alive`), and starts the role processes a launcher
//! (`mergebed run --hosts`) assigns to it; it reports each process's exit, with the figures the
//! process wrote, and stops its processes (SIGTERM, then SIGKILL after [`STOP_GRACE`]) when the
//! launcher asks, when the launcher goes away (its liveliness token `mergebed/<run>/launcher` is
//! gone) or when the agent itself is told to stop.
//!
//! An agent only ever starts `mergebed coordinator|plant|vehicle|vehicles`, with arguments it
//! builds itself from a typed, validated [`SpawnRequest`] (the scenario travels in it as TOML
//! text and is parsed and checked before anything starts); it never runs a command line it was
//! sent. It serves one run at a time: while it does, a request of another run is refused with
//! the reason, so a second launcher cannot take it over. Requests and replies are JSON
//! (PROTOCOL.md, "Hosts").

use super::{session_config, NetArgs};
use crate::figures::{self, ProcessFigures};
use mergebed_common::arrivals;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::keys::{HostKeys, Keys, Member};
use mergebed_protocol::wire::PROTOCOL_VERSION;
use mergebed_protocol::{Clock, Mode, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::process::{Child, Command};
use tokio::sync::mpsc;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// The version of the host requests and replies; a request of another version is refused.
/// 2: requests carry the wire protocol of the launcher's processes (`wire_protocol`), so that an
/// agent of another build refuses a run whose messages its processes could not read (1 had no
/// such field, and an agent of wire version 2 started processes that a version 3 run refused
/// message by message).
pub const HOST_PROTOCOL: u32 = 2;

/// How long a stopped process has, after SIGTERM, to write its figures before SIGKILL.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// Runs whose exits an agent keeps for a launcher's `status` request after they ended.
const HISTORY: usize = 8;

/// What a launcher asks an agent (JSON, one query on `mergebed-host/<name>/request`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HostRequest {
    /// Start these processes of a run.
    Spawn(SpawnRequest),
    /// Stop the processes of this run (SIGTERM: they write what they measured).
    Stop { run_id: String },
    /// The exits so far of this run (and what still runs).
    Status { run_id: String },
}

/// The processes of one run that an agent is to start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpawnRequest {
    /// [`HOST_PROTOCOL`].
    pub protocol: u32,
    /// [`PROTOCOL_VERSION`]: what the run's processes speak on the wire.
    pub wire_protocol: u16,
    pub run_id: String,
    /// The run's scenario, as TOML text (overrides applied).
    pub scenario: String,
    /// [`Scenario::hash`] of that scenario: the agent checks it gets the same.
    pub scenario_hash: String,
    pub mode: Mode,
    pub clock: Clock,
    pub speed: f64,
    pub plants: u32,
    pub processes: Vec<Process>,
    /// Start the processes with `--monitor` (a live view).
    #[serde(default)]
    pub monitor: bool,
    /// Record each process (`--record`, bare) and send the recordings back with the exits.
    #[serde(default)]
    pub record: bool,
}

/// One process an agent may start: a role of a run, never anything else.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "role", rename_all = "lowercase", deny_unknown_fields)]
pub enum Process {
    Coordinator,
    Plant {
        id: u32,
    },
    Vehicle {
        id: VehicleId,
    },
    /// Many vehicles in one process (`mergebed vehicles --ids`).
    Vehicles {
        ids: Vec<VehicleId>,
    },
}

impl Process {
    /// The members of the run the process is.
    pub fn members(&self) -> Vec<Member> {
        match self {
            Process::Coordinator => vec![Member::Coordinator],
            Process::Plant { id } => vec![Member::Plant(*id)],
            Process::Vehicle { id } => vec![Member::Vehicle(*id)],
            Process::Vehicles { ids } => ids.iter().map(|v| Member::Vehicle(*v)).collect(),
        }
    }

    /// How it is named in messages and logs: `coordinator`, `plant 0`, `vehicle 3`,
    /// `vehicles 1-3,5`.
    pub fn name(&self) -> String {
        match self {
            Process::Coordinator => "coordinator".into(),
            Process::Plant { id } => format!("plant {id}"),
            Process::Vehicle { id } => format!("vehicle {id}"),
            Process::Vehicles { ids } => {
                let mut ids = ids.clone();
                ids.sort_unstable();
                format!("vehicles {}", crate::args::ids_text(&ids))
            }
        }
    }

    /// The `mergebed` subcommand and its own arguments.
    pub(crate) fn command(&self) -> (&'static str, Vec<String>) {
        match self {
            Process::Coordinator => ("coordinator", vec![]),
            Process::Plant { id } => ("plant", vec!["--id".into(), id.to_string()]),
            Process::Vehicle { id } => ("vehicle", vec!["--id".into(), id.to_string()]),
            Process::Vehicles { ids } => {
                let mut ids = ids.clone();
                ids.sort_unstable();
                (
                    "vehicles",
                    vec!["--ids".into(), crate::args::ids_text(&ids)],
                )
            }
        }
    }
}

/// What an agent answers (JSON, one reply per request).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum HostReply {
    /// The processes were started.
    Accepted {
        run_id: String,
        processes: Vec<String>,
    },
    /// Nothing was done, and why.
    Refused { reason: String },
    /// The run's processes are being stopped.
    Stopping { run_id: String },
    /// The exits of the run so far and the processes still running.
    Status {
        run_id: String,
        exits: Vec<ProcessExit>,
        running: Vec<String>,
    },
}

/// One process's end, as its agent saw it (published on `mergebed-host/<name>/exit` and kept
/// for `status`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessExit {
    pub run_id: String,
    pub host: String,
    pub process: Process,
    /// The exit code, if it exited.
    pub code: Option<i32>,
    /// The signal that ended it, if one did.
    pub signal: Option<i32>,
    /// The agent stopped it (and why), rather than it ending on its own.
    pub stopped: Option<String>,
    /// The figures it wrote (one per member; a `vehicles` process has several).
    pub figures: Vec<serde_json::Value>,
    /// Its members that left no figures.
    pub missing: Vec<Member>,
    /// The recordings it made (a `record` request), one per member.
    #[serde(default)]
    pub recordings: Vec<Recording>,
}

/// One member's recording (MCAP, bare: the feed and the wire messages), base64 in the JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recording {
    pub member: Member,
    pub mcap_base64: String,
}

impl Recording {
    fn read(member: Member, path: &std::path::Path) -> Option<Recording> {
        use base64::Engine as _;
        let bytes = std::fs::read(path).ok()?;
        Some(Recording {
            member,
            mcap_base64: base64::engine::general_purpose::STANDARD.encode(bytes),
        })
    }

    /// The MCAP bytes.
    pub fn bytes(&self) -> Result<Vec<u8>, String> {
        use base64::Engine as _;
        base64::engine::general_purpose::STANDARD
            .decode(&self.mcap_base64)
            .map_err(|e| format!("the recording of {} is not base64: {e}", self.member))
    }
}

/// Where a member's recording is, in a recordings folder (as the launcher names them).
pub fn recording_file(dir: &Path, member: Member) -> PathBuf {
    dir.join(format!("{}-{}.mcap", member.role(), member.number()))
}

/// What every role process of a run is told on its command line, wherever it runs: the launcher
/// starts its own processes and an agent those of its host from the same arguments.
pub(crate) struct RoleArgs<'a> {
    pub run_id: &'a str,
    pub scenario_file: &'a Path,
    pub mode: Mode,
    pub clock: Clock,
    pub speed: f64,
    pub plants: u32,
    pub figures_dir: &'a Path,
    pub connect: &'a [String],
    /// The run's certificates folder (`--secure`).
    pub secure: Option<&'a Path>,
    pub monitor: bool,
}

impl RoleArgs<'_> {
    pub fn to_args(&self) -> Vec<String> {
        let mut args: Vec<String> = vec![
            "--run-id".into(),
            self.run_id.to_string(),
            "--scenario".into(),
            self.scenario_file.display().to_string(),
            "--mode".into(),
            self.mode.name().into(),
            "--clock".into(),
            self.clock.name().into(),
            "--speed".into(),
            self.speed.to_string(),
            "--plants".into(),
            self.plants.to_string(),
            "--figures".into(),
            self.figures_dir.display().to_string(),
        ];
        for e in self.connect {
            args.push("--connect".into());
            args.push(e.clone());
        }
        if let Some(dir) = self.secure {
            args.push("--secure".into());
            args.push(dir.display().to_string());
        }
        if self.monitor {
            args.push("--monitor".into());
        }
        args
    }
}

impl Process {
    /// Where it records in the recordings folder `dir`: its member's file; a `vehicles` process
    /// records each vehicle into its own through the {id} path.
    pub fn recording(&self, dir: &Path) -> PathBuf {
        match self {
            Process::Vehicles { .. } => {
                dir.join(format!("vehicle-{}.mcap", super::roles::RECORD_ID))
            }
            other => recording_file(dir, other.members()[0]),
        }
    }

    /// Its command line after the program: `<subcommand> <args> <its own> [--record FILE
    /// --record-bare]` (recording into `recordings` when given). A role the launcher runs inside
    /// itself is parsed from the same words.
    pub(crate) fn argv(&self, args: &[String], recordings: Option<&Path>) -> Vec<String> {
        let (sub, own) = self.command();
        let mut argv = vec![sub.to_string()];
        argv.extend(args.iter().cloned());
        argv.extend(own);
        if let Some(dir) = recordings {
            argv.push("--record".into());
            argv.push(self.recording(dir).display().to_string());
            argv.push("--record-bare".into());
        }
        argv
    }

    /// The command that starts it: `exe` with [`Process::argv`], stdin and stdout closed, and
    /// told to stop (SIGTERM: it writes what it measured and exits) if its parent dies, even by
    /// SIGKILL, instead of running on as an orphan.
    pub(crate) fn start_command(
        &self,
        exe: &Path,
        args: &[String],
        recordings: Option<&Path>,
        stderr: Stdio,
    ) -> Command {
        let mut cmd = Command::new(exe);
        cmd.args(self.argv(args, recordings));
        super::threads::for_child(&mut cmd);
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .kill_on_drop(true);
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
        cmd
    }
}

impl ProcessExit {
    pub fn success(&self) -> bool {
        self.code == Some(0)
    }

    /// `exit code 2`, `signal 9`, with why it was stopped.
    pub fn describe(&self) -> String {
        let how = match (self.code, self.signal) {
            (Some(c), _) => format!("exit code {c}"),
            (None, Some(s)) => format!("signal {s}"),
            (None, None) => "unknown end".into(),
        };
        match &self.stopped {
            Some(why) => format!("{how}, stopped: {why}"),
            None => how,
        }
    }
}

/// A run id as agents accept it: one key chunk of letters, digits, `-`, `_` and `.`.
pub fn check_run_id(id: &str) -> Result<(), String> {
    let ok = !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "run id `{id}`: use letters, digits, `-`, `_` and `.` (at most 128)"
        ))
    }
}

impl SpawnRequest {
    /// Every check an agent makes before it starts anything; the run's validated scenario.
    pub fn validate(&self) -> Result<Scenario, String> {
        if self.protocol != HOST_PROTOCOL {
            return Err(format!(
                "host protocol {} is not spoken here (this agent speaks {HOST_PROTOCOL}): use launcher and agent of one mergebed version",
                self.protocol
            ));
        }
        if self.wire_protocol != PROTOCOL_VERSION {
            return Err(format!(
                "the run speaks wire protocol {}, this agent's processes speak {PROTOCOL_VERSION}: use launcher and agent of one mergebed version",
                self.wire_protocol
            ));
        }
        check_run_id(&self.run_id)?;
        if self.clock == Clock::Sim {
            return Err("clock `sim` is the in-process clock: use lockstep or realtime".into());
        }
        if !(self.speed > 0.0 && self.speed.is_finite()) {
            return Err(format!("speed {} must be a positive number", self.speed));
        }
        let scenario =
            Scenario::from_toml(&self.scenario).map_err(|e| format!("the scenario: {e}"))?;
        let hash = scenario.hash();
        if hash != self.scenario_hash {
            return Err(format!(
                "the scenario's hash is {hash}, the request says {}: the text was changed on the way",
                self.scenario_hash
            ));
        }
        if self.plants == 0 {
            return Err("plants must be at least 1".into());
        }
        scenario
            .check_plants(self.plants)
            .map_err(|e| format!("the scenario: {e}"))?;
        if self.processes.is_empty() {
            return Err("no process to start".into());
        }
        let vehicles: BTreeSet<VehicleId> = arrivals::schedule(&scenario)
            .iter()
            .map(|a| a.vehicle)
            .collect();
        let mut seen = BTreeSet::new();
        for p in &self.processes {
            if let Process::Vehicles { ids } = p {
                if ids.is_empty() {
                    return Err("a `vehicles` process with no vehicle".into());
                }
            }
            for m in p.members() {
                match m {
                    Member::Plant(id) if id >= self.plants => {
                        return Err(format!(
                            "plant {id}: the run has {} plant(s), numbered from 0",
                            self.plants
                        ))
                    }
                    Member::Vehicle(v) if !vehicles.contains(&v) => {
                        return Err(format!(
                            "vehicle {v}: scenario {} has vehicles 1..={}",
                            scenario.name,
                            vehicles.len()
                        ))
                    }
                    _ => {}
                }
                if !seen.insert(m) {
                    return Err(format!("{m} is asked for twice"));
                }
            }
        }
        Ok(scenario)
    }
}

/// `mergebed host`'s options.
pub struct HostArgs {
    pub name: String,
    pub net: NetArgs,
    /// Where the runs' scenario and figures files go (a folder per run, removed at its end).
    pub work: PathBuf,
    /// The link lease, s: how long a silent launcher keeps its token (and the agent its own).
    pub lease_s: f64,
}

/// Something the agent's loop reacts to, besides requests.
enum Event {
    /// The launcher of this run went away.
    LauncherGone(String),
}

/// A process the agent started.
struct Running {
    process: Process,
    child: Child,
}

/// The run an agent serves.
struct Serving {
    run_id: String,
    dir: PathBuf,
    running: Vec<Running>,
    exits: Vec<ProcessExit>,
    /// Why the run is being stopped, and when what still runs is killed.
    stopping: Option<(String, tokio::time::Instant)>,
    /// Watches the launcher's token (dropping it undeclares the subscriber).
    _launcher: zenoh::pubsub::Subscriber<()>,
}

/// The agent.
struct Agent {
    name: String,
    keys: HostKeys,
    /// Where the processes it starts connect (the agent's own endpoints).
    connect: Vec<String>,
    work: PathBuf,
    exe: PathBuf,
    session: Session,
    events: mpsc::UnboundedSender<Event>,
    serving: Option<Serving>,
    history: VecDeque<(String, Vec<ProcessExit>)>,
}

/// `mergebed host`: serves runs until told to stop (Ctrl-C or SIGTERM), then stops what it
/// started.
pub async fn agent(args: HostArgs) -> Result<(), String> {
    crate::args::host_name(&args.name).map_err(|e| format!("--name: {e}"))?;
    if args.net.connect.is_empty() && args.net.listen.is_empty() {
        return Err("give --connect ENDPOINT (the launcher's --listen address)".into());
    }
    let exe =
        std::env::current_exe().map_err(|e| format!("cannot find the mergebed binary: {e}"))?;
    std::fs::create_dir_all(&args.work).map_err(|e| format!("{}: {e}", args.work.display()))?;
    let mut config = session_config(&args.net, None, args.lease_s)?;
    if !args.net.connect.is_empty() {
        // An agent waits for its launcher as long as it takes (it may start first), and comes
        // back by itself after a cut.
        config
            .insert_json5("connect/timeout_ms", "-1")
            .map_err(|e| format!("zenoh configuration: {e}"))?;
    }
    let shown = if args.net.connect.is_empty() {
        args.net.listen.join(", ")
    } else {
        args.net.connect.join(", ")
    };
    eprintln!("host {}: joining {shown}", args.name);
    let shutdown = super::shutdown_signal();
    tokio::pin!(shutdown);
    let session = tokio::select! {
        s = zenoh::open(config) => s.map_err(|e| format!("cannot open a Zenoh session: {e}"))?,
        _ = &mut shutdown => return Ok(()),
    };
    let keys = HostKeys::new(&args.name);
    let queryable = session
        .declare_queryable(keys.request())
        .await
        .map_err(|e| format!("cannot declare {}: {e}", keys.request()))?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive())
        .await
        .map_err(|e| format!("cannot declare liveliness: {e}"))?;
    eprintln!("host {}: ready", args.name);
    let (tx, mut rx) = mpsc::unbounded_channel();
    let connect = if args.net.connect.is_empty() {
        super::launcher::child_endpoints(&args.net.listen)
    } else {
        args.net.connect.clone()
    };
    let mut agent = Agent {
        name: args.name.clone(),
        keys,
        connect,
        work: args.work.clone(),
        exe,
        session: session.clone(),
        events: tx,
        serving: None,
        history: VecDeque::new(),
    };
    let client = args.net.listen.is_empty();
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            query = queryable.recv_async() => {
                let Ok(query) = query else { break };
                agent.answer(query).await;
            }
            Some(event) = rx.recv() => match event {
                Event::LauncherGone(run) => agent.stop(&run, "its launcher went away"),
            },
            _ = tick.tick() => {
                // A client cut off from its router does not hear the launcher's token go (the
                // router would tell it): no router is the same news.
                if client && agent.serving.is_some() && !agent.connected().await {
                    if let Some(run) = agent.serving.as_ref().map(|s| s.run_id.clone()) {
                        agent.stop(&run, "its launcher went away (the link to it is down)");
                    }
                }
                agent.reap().await
            }
            _ = &mut shutdown => break,
        }
    }
    // Stop what still runs, bounded: SIGTERM, then SIGKILL after the grace.
    if let Some(run) = agent.serving.as_ref().map(|s| s.run_id.clone()) {
        agent.stop(&run, "the agent was told to stop");
        let limit = tokio::time::Instant::now() + STOP_GRACE + Duration::from_secs(2);
        while agent.serving.is_some() && tokio::time::Instant::now() < limit {
            tick.tick().await;
            agent.reap().await;
        }
    }
    drop(queryable);
    super::close(&session).await;
    eprintln!("host {}: stopped", args.name);
    Ok(())
}

impl Agent {
    /// Answers one request.
    async fn answer(&mut self, query: zenoh::query::Query) {
        let reply = match query.payload().map(|p| p.to_bytes()) {
            None => HostReply::Refused {
                reason: "malformed request: no payload (a JSON host request is expected)".into(),
            },
            Some(bytes) => match serde_json::from_slice::<HostRequest>(&bytes) {
                Err(e) => HostReply::Refused {
                    reason: format!("malformed request: {e}"),
                },
                Ok(request) => self.handle(request).await,
            },
        };
        if let HostReply::Refused { reason } = &reply {
            eprintln!("host {}: refused a request: {reason}", self.name);
        }
        let json = serde_json::to_vec(&reply).expect("replies serialize");
        let _ = query.reply(query.key_expr().clone(), json).await;
    }

    async fn handle(&mut self, request: HostRequest) -> HostReply {
        match request {
            HostRequest::Spawn(req) => match self.spawn(req).await {
                Ok(reply) => reply,
                Err(reason) => HostReply::Refused { reason },
            },
            HostRequest::Stop { run_id } => match &self.serving {
                Some(s) if s.run_id == run_id => {
                    self.stop(&run_id, "its launcher asked");
                    HostReply::Stopping { run_id }
                }
                Some(s) => HostReply::Refused {
                    reason: format!(
                        "host {} serves run {}, not {run_id}: a stop of another run is refused",
                        self.name, s.run_id
                    ),
                },
                None if self.history.iter().any(|(r, _)| *r == run_id) => {
                    HostReply::Stopping { run_id }
                }
                None => HostReply::Refused {
                    reason: format!("host {} has no run {run_id}", self.name),
                },
            },
            HostRequest::Status { run_id } => {
                if let Some(s) = self.serving.as_ref().filter(|s| s.run_id == run_id) {
                    return HostReply::Status {
                        run_id,
                        exits: s.exits.clone(),
                        running: s.running.iter().map(|r| r.process.name()).collect(),
                    };
                }
                match self.history.iter().find(|(r, _)| *r == run_id) {
                    Some((_, exits)) => HostReply::Status {
                        run_id,
                        exits: exits.clone(),
                        running: vec![],
                    },
                    None => HostReply::Refused {
                        reason: format!("host {} has no run {run_id}", self.name),
                    },
                }
            }
        }
    }

    async fn spawn(&mut self, req: SpawnRequest) -> Result<HostReply, String> {
        if let Some(s) = &self.serving {
            return Err(if s.run_id == req.run_id {
                format!(
                    "host {} already serves run {}: a run's processes are started once",
                    self.name, s.run_id
                )
            } else {
                format!(
                    "host {} is busy: it serves run {} until that run ends; another launcher cannot take it over",
                    self.name, s.run_id
                )
            });
        }
        let scenario = req.validate()?;
        // Only for a launcher that is there: its token is what stops the run if it goes.
        let run_keys = Keys::new(&req.run_id);
        let launcher = run_keys.launcher();
        let alive = self
            .session
            .liveliness()
            .get(&launcher)
            .timeout(Duration::from_secs(3))
            .await
            .map_err(|e| format!("cannot look for the launcher: {e}"))?;
        let mut found = false;
        while let Ok(reply) = alive.recv_async().await {
            found |= reply.result().is_ok();
        }
        if !found {
            return Err(format!(
                "no launcher of run {} is alive (no token on {launcher})",
                req.run_id
            ));
        }
        let events = self.events.clone();
        let run = req.run_id.clone();
        let watch = self
            .session
            .liveliness()
            .declare_subscriber(&launcher)
            .callback(move |sample| {
                if sample.kind() == SampleKind::Delete {
                    let _ = events.send(Event::LauncherGone(run.clone()));
                }
            })
            .await
            .map_err(|e| format!("cannot watch the launcher: {e}"))?;

        let dir = self.work.join(&req.run_id);
        let _ = std::fs::remove_dir_all(&dir);
        let figures_dir = dir.join("figures");
        std::fs::create_dir_all(&figures_dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let scenario_file = dir.join("scenario.toml");
        // The text as received: it is what the hash was checked on.
        std::fs::write(&scenario_file, &req.scenario)
            .map_err(|e| format!("{}: {e}", scenario_file.display()))?;
        let common = RoleArgs {
            run_id: &req.run_id,
            scenario_file: &scenario_file,
            mode: req.mode,
            clock: req.clock,
            speed: req.speed,
            plants: req.plants,
            figures_dir: &figures_dir,
            connect: &self.connect,
            secure: None,
            monitor: req.monitor,
        }
        .to_args();
        let recordings = dir.join("recordings");
        let mut running = Vec::new();
        for p in &req.processes {
            let record = req.record.then_some(recordings.as_path());
            let mut cmd = p.start_command(&self.exe, &common, record, Stdio::inherit());
            match cmd.spawn() {
                Ok(child) => running.push(Running {
                    process: p.clone(),
                    child,
                }),
                Err(e) => {
                    for mut r in running {
                        let _ = r.child.kill().await;
                    }
                    let _ = std::fs::remove_dir_all(&dir);
                    return Err(format!("cannot start the {} process: {e}", p.name()));
                }
            }
        }
        let names: Vec<String> = req.processes.iter().map(Process::name).collect();
        eprintln!(
            "host {}: run {} ({}, {} mode, {} clock): started {}",
            self.name,
            req.run_id,
            scenario.name,
            req.mode.name(),
            req.clock.name(),
            names.join(", ")
        );
        self.serving = Some(Serving {
            run_id: req.run_id.clone(),
            dir,
            running,
            exits: Vec::new(),
            stopping: None,
            _launcher: watch,
        });
        Ok(HostReply::Accepted {
            run_id: req.run_id,
            processes: names,
        })
    }

    /// Whether the session has a router to talk to.
    async fn connected(&self) -> bool {
        self.session.info().routers_zid().await.next().is_some()
    }

    /// Tells every process of `run` to stop (SIGTERM); what still runs after [`STOP_GRACE`]
    /// is killed by [`Agent::reap`].
    fn stop(&mut self, run: &str, why: &str) {
        let Some(s) = self.serving.as_mut().filter(|s| s.run_id == run) else {
            return;
        };
        if s.stopping.is_some() {
            return;
        }
        eprintln!(
            "host {}: stopping run {run} ({why}): {} process(es)",
            self.name,
            s.running.len()
        );
        for r in &s.running {
            if let Some(pid) = r.child.id() {
                // SAFETY: kill(2) on a child we spawned and have not reaped yet.
                unsafe {
                    libc::kill(pid as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        s.stopping = Some((why.to_string(), tokio::time::Instant::now() + STOP_GRACE));
    }

    /// Collects the processes that ended (reporting each), kills those past their grace, and
    /// frees the agent once its run has no process left.
    async fn reap(&mut self) {
        let Some(s) = self.serving.as_mut() else {
            return;
        };
        let mut ended = Vec::new();
        let mut i = 0;
        while i < s.running.len() {
            match s.running[i].child.try_wait() {
                Ok(Some(status)) => {
                    let r = s.running.swap_remove(i);
                    ended.push((r.process, Some(status)));
                }
                Ok(None) => i += 1,
                Err(_) => {
                    let r = s.running.swap_remove(i);
                    ended.push((r.process, None));
                }
            }
        }
        if let Some((_, kill_at)) = &s.stopping {
            if tokio::time::Instant::now() >= *kill_at {
                for r in s.running.iter_mut() {
                    let _ = r.child.start_kill();
                }
            }
        }
        for (process, status) in ended {
            use std::os::unix::process::ExitStatusExt;
            let mut figures = Vec::new();
            let mut missing = Vec::new();
            let recordings: Vec<Recording> = process
                .members()
                .into_iter()
                .filter_map(|m| Recording::read(m, &recording_file(&s.dir.join("recordings"), m)))
                .collect();
            for m in process.members() {
                let file = s.dir.join("figures").join(ProcessFigures::file_name_of(m));
                match figures::read_file(&file)
                    .and_then(|f| serde_json::to_value(f).map_err(|e| e.to_string()))
                {
                    Ok(v) => figures.push(v),
                    Err(_) => missing.push(m),
                }
            }
            let exit = ProcessExit {
                run_id: s.run_id.clone(),
                host: self.name.clone(),
                code: status.and_then(|st| st.code()),
                signal: status.and_then(|st| st.signal()),
                stopped: s.stopping.as_ref().map(|(why, _)| why.clone()),
                process,
                figures,
                missing,
                recordings,
            };
            eprintln!(
                "host {}: run {}: {} ended ({})",
                self.name,
                s.run_id,
                exit.process.name(),
                exit.describe()
            );
            let json = serde_json::to_vec(&exit).expect("exits serialize");
            let _ = self
                .session
                .put(self.keys.exits(), json)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await;
            s.exits.push(exit);
        }
        if s.running.is_empty() {
            let s = self.serving.take().expect("serving");
            let _ = std::fs::remove_dir_all(&s.dir);
            eprintln!("host {}: run {} is over", self.name, s.run_id);
            self.history.push_back((s.run_id, s.exits));
            while self.history.len() > HISTORY {
                self.history.pop_front();
            }
        }
    }
}

/// Sends one request to host `name` and waits (at most `timeout`) for its reply.
pub async fn ask(
    session: &Session,
    name: &str,
    request: &HostRequest,
    timeout: Duration,
) -> Result<HostReply, String> {
    let key = HostKeys::new(name).request();
    let json = serde_json::to_vec(request).expect("requests serialize");
    let replies = session
        .get(&key)
        .payload(json)
        .timeout(timeout)
        .await
        .map_err(|e| format!("host {name}: cannot send the request: {e}"))?;
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => serde_json::from_slice(&sample.payload().to_bytes())
                .map_err(|e| format!("host {name}: a reply that does not parse: {e}")),
            Err(e) => Err(format!(
                "host {name}: an error reply: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            )),
        },
        Err(_) => Err(format!(
            "host {name}: no reply within {} s",
            timeout.as_secs_f64()
        )),
    }
}

/// Waits (at most `timeout`) until every host of `names` has its token up.
pub async fn wait_for_hosts(
    session: &Session,
    names: &[String],
    timeout: Duration,
) -> Result<(), String> {
    let (tx, mut rx) = mpsc::unbounded_channel();
    let _sub = session
        .liveliness()
        .declare_subscriber(HostKeys::alive_all())
        .history(true)
        .callback(move |sample| {
            if let Some(name) = HostKeys::name_of_token(sample.key_expr().as_str()) {
                let _ = tx.send((name.to_string(), sample.kind() == SampleKind::Put));
            }
        })
        .await
        .map_err(|e| format!("cannot watch the hosts: {e}"))?;
    let wanted: BTreeSet<String> = names.iter().cloned().collect();
    let mut up = BTreeSet::new();
    let deadline = tokio::time::Instant::now() + timeout;
    while !wanted.is_subset(&up) {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Ok(Some((name, true))) => {
                up.insert(name);
            }
            Ok(Some((name, false))) => {
                up.remove(&name);
            }
            Ok(None) | Err(_) => {
                let missing: Vec<&str> = wanted.difference(&up).map(String::as_str).collect();
                return Err(format!(
                    "--hosts: no agent of {} joined within {} s (start `mergebed host --connect ENDPOINT --name NAME` on each, with ENDPOINT an address of this launcher's --listen)",
                    missing.join(", "),
                    timeout.as_secs_f64()
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> SpawnRequest {
        let s = Scenario::from_toml(include_str!("../../../scenarios/lab-5-robots.toml")).unwrap();
        SpawnRequest {
            protocol: HOST_PROTOCOL,
            wire_protocol: PROTOCOL_VERSION,
            run_id: "r1".into(),
            scenario: s.to_toml(),
            scenario_hash: s.hash(),
            mode: Mode::Event,
            clock: Clock::Lockstep,
            speed: 1.0,
            plants: 1,
            processes: vec![
                Process::Vehicle { id: 1 },
                Process::Vehicles { ids: vec![2, 3] },
            ],
            monitor: false,
            record: false,
        }
    }

    #[test]
    fn a_valid_request_passes_and_every_bad_one_is_named() {
        assert!(request().validate().is_ok());
        type Change = Box<dyn Fn(&mut SpawnRequest)>;
        let bad: Vec<(Change, &str)> = vec![
            (Box::new(|r| r.protocol = 9), "protocol 9"),
            (Box::new(|r| r.wire_protocol = 2), "wire protocol 2"),
            (Box::new(|r| r.run_id = "a/b".into()), "run id"),
            (Box::new(|r| r.clock = Clock::Sim), "clock"),
            (Box::new(|r| r.speed = -1.0), "speed"),
            (Box::new(|r| r.scenario = "nope = [".into()), "the scenario"),
            (Box::new(|r| r.scenario_hash = "x".into()), "hash"),
            (Box::new(|r| r.plants = 0), "plants"),
            (Box::new(|r| r.processes.clear()), "no process"),
            (
                Box::new(|r| r.processes.push(Process::Vehicle { id: 99 })),
                "vehicle 99",
            ),
            (
                Box::new(|r| r.processes.push(Process::Plant { id: 1 })),
                "plant 1",
            ),
            (
                Box::new(|r| r.processes.push(Process::Vehicle { id: 2 })),
                "twice",
            ),
            (
                Box::new(|r| r.processes.push(Process::Vehicles { ids: vec![] })),
                "no vehicle",
            ),
        ];
        for (change, what) in bad {
            let mut r = request();
            change(&mut r);
            let e = r.validate().unwrap_err();
            assert!(e.contains(what), "{what}: {e}");
        }
    }

    #[test]
    fn requests_are_typed_json_and_unknown_roles_or_fields_do_not_parse() {
        let r = HostRequest::Spawn(request());
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(serde_json::from_str::<HostRequest>(&json).unwrap(), r);
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["spawn"]["processes"][0]["role"], "vehicle");
        let mut robot = v.clone();
        robot["spawn"]["processes"][0] = serde_json::json!({"role": "robot", "id": 1});
        let e = serde_json::from_value::<HostRequest>(robot).unwrap_err();
        assert!(e.to_string().contains("unknown variant `robot`"), "{e}");
        let mut cmd = v.clone();
        cmd["spawn"]["command"] = serde_json::json!("rm -rf /");
        let e = serde_json::from_value::<HostRequest>(cmd).unwrap_err();
        assert!(e.to_string().contains("unknown field `command`"), "{e}");
        let mut extra = v;
        extra["spawn"]["processes"][0]["args"] = serde_json::json!(["--evil"]);
        assert!(serde_json::from_value::<HostRequest>(extra).is_err());
        let stop: HostRequest = serde_json::from_str(r#"{"stop": {"run_id": "r1"}}"#).unwrap();
        assert_eq!(
            stop,
            HostRequest::Stop {
                run_id: "r1".into()
            }
        );
    }

    #[test]
    fn processes_build_their_own_command_lines() {
        assert_eq!(
            Process::Vehicles { ids: vec![3, 1, 2] }.command(),
            ("vehicles", vec!["--ids".to_string(), "1-3".to_string()])
        );
        assert_eq!(Process::Plant { id: 1 }.name(), "plant 1");
        assert_eq!(Process::Coordinator.command().1, Vec::<String>::new());
    }
}
