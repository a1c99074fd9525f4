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
//!
//! Before it starts or stops anything, an agent asks the run's launcher to confirm the request
//! (`mergebed/<run>/launcher/confirm`, with the request's digest): a request is acted on only
//! if the session answering as the run's launcher says it sent it. No name in a request ever
//! becomes a path outside the agent's work folder ([`RunFiles`]).
//!
//! With `--secure DIR` the agent joins over mutual TLS as `host-<name>`, serves only the run of
//! its certificate set, and each process it starts connects with its own identity's certificate,
//! which the launcher sends in the request over the authenticated, encrypted link (the router
//! lets only `launcher` ask an agent, and only `host-<name>` receive what is asked of it). Without
//! `--secure`, anyone who reaches the agent's network can start mergebed processes on its
//! machine, and it says so when it starts.

use crate::host_client::request_digest;
use crate::process_line::{child_endpoints, recording_file, ProcessLine, STOP_GRACE};
use crate::roles::RoleArgs;
use crate::secure::{certs, Identity, Secure};
use crate::session::set_key;
use crate::workdir::{self, WorkDir};
use crate::{session_config, NetArgs};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::host::{
    Credential, HostReply, HostRequest, Process, ProcessExit, Recording, Refusal, SpawnRequest,
    CONFIRMED, HOST_PROTOCOL,
};
use mergebed_protocol::keys::{HostKeys, Keys, Member};
use mergebed_protocol::names;
use mergebed_protocol::wire::PROTOCOL_VERSION;
use mergebed_protocol::Clock;
use mergebed_run::figures::{self, ProcessFigures};
use mergebed_run::spec::RunSpec;
use std::collections::{BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::process::Child;
use tokio::sync::mpsc;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// How long an agent waits for the launcher to confirm a request.
const CONFIRM_WAIT: Duration = Duration::from_secs(3);

/// Runs whose exits an agent keeps for a launcher's `status` request after they ended.
const HISTORY: usize = 8;

/// The largest request an agent reads, bytes (a spawn request carries the scenario and, in a
/// secure run, a certificate and key of about 1.3 kB per process).
pub const MAX_REQUEST_BYTES: usize = 8 << 20;

/// The largest scenario text a spawn request may carry, bytes.
pub const MAX_SCENARIO_BYTES: usize = 1 << 20;

/// The most vehicles a run's scenario may have for an agent to serve it.
pub const MAX_VEHICLES: usize = 5_000;

/// The default of `mergebed host --max-processes`: the most processes an agent runs at once.
pub const DEFAULT_MAX_PROCESSES: u32 = 64;

/// Requests an agent answers at once, and a second after that (a launcher asks each agent
/// about once a second while a run ends).
pub const REQUEST_BURST: u32 = 30;
pub const REQUEST_RATE_PER_S: u32 = 5;

/// A token bucket of [`REQUEST_BURST`] requests, refilled at [`REQUEST_RATE_PER_S`]: what keeps
/// a peer from making an agent parse, confirm and start things as fast as it can send.
#[derive(Debug)]
struct RequestBudget {
    tokens: f64,
    at: Option<tokio::time::Instant>,
}

impl RequestBudget {
    fn new() -> RequestBudget {
        RequestBudget {
            tokens: f64::from(REQUEST_BURST),
            at: None,
        }
    }

    /// Whether a request arriving at `now` may be answered.
    fn take(&mut self, now: tokio::time::Instant) -> bool {
        if let Some(at) = self.at {
            let refill =
                now.saturating_duration_since(at).as_secs_f64() * f64::from(REQUEST_RATE_PER_S);
            self.tokens = (self.tokens + refill).min(f64::from(REQUEST_BURST));
        }
        self.at = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// A member's recording, read from `path` for its exit report (none if it wrote none).
fn read_recording(member: Member, path: &Path) -> Option<Recording> {
    use base64::Engine as _;
    let bytes = std::fs::read(path).ok()?;
    Some(Recording {
        member,
        mcap_base64: base64::engine::general_purpose::STANDARD.encode(bytes),
    })
}

/// Every path an agent touches for one run: one folder in its work folder, named by the run
/// id, and what is inside it. Only [`RunFiles::new`] makes one, after the run id was checked
/// to be a name and the joined folder was checked to be directly inside the work folder, so no
/// request can make the agent write or remove anything elsewhere (a run id `..` once made it
/// remove the work folder's parent).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunFiles {
    /// `<work>/<run id>`: removed when the run is over.
    pub dir: PathBuf,
    pub scenario: PathBuf,
    pub figures: PathBuf,
    pub recordings: PathBuf,
    /// A secure run's certificates for the processes (the agent's CA and manifest, each
    /// process's certificate and key).
    pub certs: PathBuf,
}

impl RunFiles {
    pub fn new(work: &Path, run_id: &str) -> Result<RunFiles, String> {
        names::check_run_id(run_id)?;
        let dir = names::join(work, run_id)?;
        Ok(RunFiles {
            scenario: dir.join("scenario.toml"),
            figures: dir.join("figures"),
            recordings: dir.join("recordings"),
            certs: dir.join("certs"),
            dir,
        })
    }

    /// Where member `m`'s figures are.
    pub fn figures_of(&self, m: Member) -> PathBuf {
        self.figures.join(ProcessFigures::file_name_of(m))
    }

    /// Every file the agent may write or read for process `p`: its figures and recordings, and
    /// in a secure run its certificate and key (named as the manifest names them).
    pub fn of_process(&self, p: &Process, manifest: Option<&certs::Manifest>) -> Vec<PathBuf> {
        let mut files = vec![p.recording(&self.recordings)];
        for m in p.members() {
            files.push(self.figures_of(m));
            files.push(recording_file(&self.recordings, m));
            if let Some(f) = manifest.and_then(|man| man.files(&Identity::of(m))) {
                files.extend(names::join(&self.certs, &f.cert));
                files.extend(names::join(&self.certs, &f.key));
            }
        }
        files
    }
}

/// A refusal as the agent builds it: its code and its reason, which go out as
/// [`HostReply::Refused`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refused {
    pub code: Refusal,
    pub reason: String,
}

impl Refused {
    fn new(code: Refusal, reason: impl Into<String>) -> Refused {
        Refused {
            code,
            reason: reason.into(),
        }
    }

    /// A `map_err` that gives an error (a string, an I/O error) its code.
    fn as_(code: Refusal) -> impl Fn(String) -> Refused {
        move |reason| Refused::new(code, reason)
    }

    fn into_reply(self) -> HostReply {
        HostReply::Refused {
            code: self.code,
            reason: self.reason,
        }
    }
}

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({})", self.reason, self.code.code())
    }
}

/// Every check an agent makes before it starts anything; the run's validated scenario.
pub fn validate(request: &SpawnRequest) -> Result<Scenario, Refused> {
    use Refusal::*;
    let refuse = |code, reason: String| Err(Refused::new(code, reason));
    if request.protocol != HOST_PROTOCOL {
        return refuse(WrongVersion, format!(
            "host protocol {} is not spoken here (this agent speaks {HOST_PROTOCOL}): use launcher and agent of one mergebed version",
            request.protocol
        ));
    }
    if request.wire_protocol != PROTOCOL_VERSION {
        return refuse(WrongVersion, format!(
            "the run speaks wire protocol {}, this agent's processes speak {PROTOCOL_VERSION}: use launcher and agent of one mergebed version",
            request.wire_protocol
        ));
    }
    names::check_run_id(&request.run_id).map_err(Refused::as_(BadRequest))?;
    if request.clock == Clock::Sim {
        return refuse(
            BadRequest,
            "clock `sim` is the in-process clock: use lockstep or realtime".into(),
        );
    }
    if !(request.speed > 0.0 && request.speed.is_finite()) {
        return refuse(
            BadRequest,
            format!("speed {} must be a positive number", request.speed),
        );
    }
    if request.scenario.len() > MAX_SCENARIO_BYTES {
        return refuse(
            TooLarge,
            format!(
                "the scenario is {} bytes; an agent takes at most {MAX_SCENARIO_BYTES}",
                request.scenario.len()
            ),
        );
    }
    let scenario = Scenario::from_toml(&request.scenario)
        .map_err(|e| Refused::new(BadScenario, format!("the scenario: {e}")))?;
    if mergebed_common::arrivals::more_than(&scenario, MAX_VEHICLES) {
        return refuse(
            TooLarge,
            format!("the scenario has more than {MAX_VEHICLES} vehicles, the most an agent serves"),
        );
    }
    let hash = scenario.hash();
    if hash != request.scenario_hash {
        return refuse(
            BadScenario,
            format!(
            "the scenario's hash is {hash}, the request says {}: the text was changed on the way",
            request.scenario_hash
        ),
        );
    }
    if request.processes.is_empty() {
        return refuse(BadRequest, "no process to start".into());
    }
    let spec = RunSpec::builder(scenario, request.mode, request.clock)
        .plants(request.plants)
        .build()
        .map_err(|e| Refused::new(BadScenario, format!("the run: {e}")))?;
    let mut seen = BTreeSet::new();
    for p in &request.processes {
        if let Process::Vehicles { ids } = p {
            if ids.is_empty() {
                return refuse(BadRequest, "a `vehicles` process with no vehicle".into());
            }
        }
        for m in p.members() {
            spec.check_member(m)
                .map_err(|e| Refused::new(NotAMember, format!("{m}: {e}")))?;
            if !seen.insert(m) {
                return refuse(BadRequest, format!("{m} is asked for twice"));
            }
        }
    }
    Ok(spec.scenario().clone())
}

/// `mergebed host`'s options.
pub struct HostArgs {
    pub name: String,
    pub net: NetArgs,
    /// Where the runs' scenario and figures files go (a folder per run, removed at its end);
    /// private to this user ([`WorkDir`]).
    pub work: PathBuf,
    /// The most processes the agent runs at once (one request's).
    pub max_processes: usize,
    /// The link lease, s: how long a silent launcher keeps its token (and the agent its own).
    pub lease_s: f64,
    /// A certificate set holding this host's identity (`host-<name>`): join over mutual TLS.
    pub secure: Option<PathBuf>,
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
    files: RunFiles,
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
    /// Held (locked) for the agent's lifetime.
    work: WorkDir,
    /// The most processes it runs at once (`--max-processes`).
    max_processes: usize,
    budget: RequestBudget,
    /// When it last said on stderr that it refuses requests over the rate.
    budget_said: Option<tokio::time::Instant>,
    exe: PathBuf,
    session: Session,
    /// A secure agent's credentials (`host-<name>` of the run's set).
    secure: Option<Secure>,
    events: mpsc::UnboundedSender<Event>,
    serving: Option<Serving>,
    history: VecDeque<(String, Vec<ProcessExit>)>,
}

/// The agent's session: as any process's ([`session_config`]), with no message read whole that
/// is larger than a request can be, and, as a client, waiting for its launcher as long as it
/// takes.
fn agent_config(args: &HostArgs, secure: Option<&Secure>) -> Result<zenoh::Config, crate::Error> {
    let mut config = session_config(&args.net, secure, args.lease_s)?;
    // Nothing larger than a request is read whole: zenoh's own limit (1 GiB by default) would
    // let a peer make the agent hold one that large before the size check refuses it.
    set_key(
        &mut config,
        "transport/link/rx/max_message_size",
        &(MAX_REQUEST_BYTES + (1 << 20)).to_string(),
    )?;
    if !args.net.connect.is_empty() {
        // An agent waits for its launcher as long as it takes (it may start first), and comes
        // back by itself after a cut.
        set_key(&mut config, "connect/timeout_ms", "-1")?;
    }
    Ok(config)
}

/// Says whom the agent serves: a secure agent its run, an agent without `--secure` that anyone
/// who reaches `shown` can make it start processes.
fn say_how_it_serves(name: &str, secure: Option<&Secure>, shown: &str) {
    match secure {
        Some(s) => eprintln!(
            "host {}: secure: mutual TLS as {}, serving run {} only (certificates in {})",
            name,
            s.identity(),
            s.policy().run_id(),
            s.dir().display()
        ),
        None => eprintln!(
            "host {}: NOT SECURE: anyone who reaches {shown} can make this agent start mergebed \
             processes on this machine, as this user; use --secure DIR (README, \"Roles on two machines\")",
            name
        ),
    }
}

/// `mergebed host`: serves runs until told to stop (Ctrl-C or SIGTERM), then stops what it
/// started.
pub async fn agent(args: HostArgs) -> Result<(), crate::Error> {
    crate::args::host_name(&args.name).map_err(|e| format!("--name: {e}"))?;
    if args.net.connect.is_empty() && args.net.listen.is_empty() {
        return Err("give --connect ENDPOINT (the launcher's --listen address)".into());
    }
    let secure = match &args.secure {
        Some(dir) => {
            let s = Secure::load(dir, Identity::Host(args.name.clone()))
                .map_err(|e| e.context(format!("--secure {}", dir.display())))?;
            Some(s)
        }
        None => None,
    };
    let exe =
        std::env::current_exe().map_err(|e| format!("cannot find the mergebed binary: {e}"))?;
    let (work, removed) = WorkDir::open(&args.work).map_err(crate::Error::UnsafeFolder)?;
    for run in removed {
        eprintln!(
            "host {}: removed the files of run {run} (an earlier agent's, its keys included)",
            args.name
        );
    }
    let config = agent_config(&args, secure.as_ref())?;
    let shown = if args.net.connect.is_empty() {
        args.net.listen.join(", ")
    } else {
        args.net.connect.join(", ")
    };
    say_how_it_serves(&args.name, secure.as_ref(), &shown);
    eprintln!("host {}: joining {shown}", args.name);
    let shutdown = crate::shutdown_signal();
    tokio::pin!(shutdown);
    // zenoh opens a session synchronously, inside `.await`, and an agent waits for its launcher
    // as long as it takes: opened on a thread of its own, so that SIGTERM or Ctrl-C still stops
    // an agent that never got through (a router that fails its TLS check, say).
    let opening = tokio::task::spawn_blocking(move || zenoh::Wait::wait(zenoh::open(config)));
    let session = tokio::select! {
        s = opening => s
            .map_err(|e| format!("cannot open a Zenoh session: {e}"))?
            .map_err(|e| format!("cannot open a Zenoh session: {e}"))?,
        _ = &mut shutdown => {
            eprintln!("host {}: stopped before it joined {shown}", args.name);
            return Ok(());
        }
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
        child_endpoints(&args.net.listen)
    } else {
        args.net.connect.clone()
    };
    let mut agent = Agent {
        name: args.name.clone(),
        keys,
        connect,
        work,
        max_processes: args.max_processes,
        budget: RequestBudget::new(),
        budget_said: None,
        exe,
        session: session.clone(),
        secure,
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
    crate::close(&session).await;
    eprintln!("host {}: stopped", args.name);
    Ok(())
}

impl Agent {
    /// Answers one request.
    async fn answer(&mut self, query: zenoh::query::Query) {
        let now = tokio::time::Instant::now();
        if !self.budget.take(now) {
            // Refused before the payload is even looked at; said on stderr once a second at
            // most, so a flood cannot flood the log too.
            if self
                .budget_said
                .is_none_or(|t| now >= t + Duration::from_secs(1))
            {
                self.budget_said = Some(now);
                eprintln!(
                    "host {}: refusing requests over its rate ({REQUEST_BURST} at once, \
                     {REQUEST_RATE_PER_S} a second)",
                    self.name
                );
            }
            let reply = HostReply::Refused {
                code: Refusal::TooManyRequests,
                reason: format!(
                    "too many requests: host {} answers at most {REQUEST_BURST} at once and \
                     {REQUEST_RATE_PER_S} a second after that",
                    self.name
                ),
            };
            let json = serde_json::to_vec(&reply).expect("replies serialize");
            let _ = query.reply(query.key_expr().clone(), json).await;
            return;
        }
        let reply = match query.payload().map(|p| p.to_bytes()) {
            None => HostReply::Refused {
                code: Refusal::Malformed,
                reason: "malformed request: no payload (a JSON host request is expected)".into(),
            },
            Some(bytes) if bytes.len() > MAX_REQUEST_BYTES => HostReply::Refused {
                code: Refusal::TooLarge,
                reason: format!(
                    "the request is {} bytes; host {} reads at most {MAX_REQUEST_BYTES}",
                    bytes.len(),
                    self.name
                ),
            },
            Some(bytes) => match serde_json::from_slice::<HostRequest>(&bytes) {
                Err(e) => HostReply::Refused {
                    code: Refusal::Malformed,
                    reason: format!("malformed request: {e}"),
                },
                Ok(request) => self.handle(request, &request_digest(&bytes)).await,
            },
        };
        if let HostReply::Refused { code, reason } = &reply {
            eprintln!(
                "host {}: refused a request ({}): {reason}",
                self.name,
                code.code()
            );
        }
        let json = serde_json::to_vec(&reply).expect("replies serialize");
        let _ = query.reply(query.key_expr().clone(), json).await;
    }

    async fn handle(&mut self, request: HostRequest, digest: &str) -> HostReply {
        match request {
            HostRequest::Spawn(req) => match self.spawn(req, digest).await {
                Ok(reply) => reply,
                Err(refused) => refused.into_reply(),
            },
            HostRequest::Stop { run_id } => match &self.serving {
                Some(s) if s.run_id == run_id => {
                    if let Err(refused) = self.confirmed(&run_id, digest).await {
                        return refused.into_reply();
                    }
                    self.stop(&run_id, "its launcher asked");
                    HostReply::Stopping { run_id }
                }
                Some(s) => HostReply::Refused {
                    code: Refusal::Busy,
                    reason: format!(
                        "host {} serves run {}, not {run_id}: a stop of another run is refused",
                        self.name, s.run_id
                    ),
                },
                None if self.history.iter().any(|(r, _)| *r == run_id) => {
                    HostReply::Stopping { run_id }
                }
                None => self.no_run(&run_id),
            },
            // Read-only: what a status reply says, the run's figures keys carry to anyone who
            // may subscribe to them (in a secure run, only `launcher` may ask at all).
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
                    None => self.no_run(&run_id),
                }
            }
        }
    }

    /// The refusal of a request about a run this agent does not have.
    fn no_run(&self, run_id: &str) -> HostReply {
        Refused::new(
            Refusal::NoSuchRun,
            format!("host {} has no run {run_id}", self.name),
        )
        .into_reply()
    }

    /// Whether the run's launcher sent the request of this digest: every session answering on
    /// its confirmation key must say so, and at least one must answer.
    async fn confirmed(&self, run_id: &str, digest: &str) -> Result<(), Refused> {
        let key = Keys::new(run_id).launcher_confirm();
        let replies = self
            .session
            .get(&key)
            .payload(digest.to_string())
            .consolidation(zenoh::query::ConsolidationMode::None)
            .target(zenoh::query::QueryTarget::All)
            .timeout(CONFIRM_WAIT)
            .await
            .map_err(|e| {
                Refused::new(
                    Refusal::Failed,
                    format!("cannot ask the launcher to confirm the request: {e}"),
                )
            })?;
        let (mut yes, mut no) = (0, 0);
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) if sample.payload().to_bytes().as_ref() == CONFIRMED.as_bytes() => {
                    yes += 1
                }
                _ => no += 1,
            }
        }
        match (yes, no) {
            (0, 0) => Err(Refused::new(
                Refusal::NoLauncher,
                format!("no launcher of run {run_id} answered on {key} to confirm the request"),
            )),
            (_, 0) => Ok(()),
            _ => Err(Refused::new(
                Refusal::NotConfirmed,
                format!(
                    "the launcher of run {run_id} did not confirm this request ({no} answer(s) on \
                 {key} said it was not sent): only the session that holds the run's launcher \
                 token and sent the request may start or stop its processes"
                ),
            )),
        }
    }

    async fn spawn(&mut self, req: SpawnRequest, digest: &str) -> Result<HostReply, Refused> {
        if let Some(s) = &self.serving {
            return Err(if s.run_id == req.run_id {
                Refused::new(
                    Refusal::AlreadyStarted,
                    format!(
                        "host {} already serves run {}: a run's processes are started once",
                        self.name, s.run_id
                    ),
                )
            } else {
                Refused::new(Refusal::Busy, format!(
                    "host {} is busy: it serves run {} until that run ends; another launcher cannot take it over",
                    self.name, s.run_id
                ))
            });
        }
        let scenario = validate(&req)?;
        if req.processes.len() > self.max_processes {
            return Err(Refused::new(
                Refusal::TooManyProcesses,
                format!(
                    "the request asks for {} processes; host {} starts at most {} at once \
                 (--max-processes)",
                    req.processes.len(),
                    self.name,
                    self.max_processes
                ),
            ));
        }
        let files = RunFiles::new(self.work.path(), &req.run_id)
            .map_err(Refused::as_(Refusal::BadRequest))?;
        self.check_credentials(&req)?;
        let watch = self.launcher_of(&req.run_id, digest).await?;

        // Everything is checked: only now is anything written, into a fresh private folder.
        if let Err(e) = self.lay_out(&files, &req) {
            self.clean_up(&files);
            return Err(Refused::new(Refusal::Failed, e));
        }
        let common = RoleArgs::of_run(
            &req.run_id,
            &files.scenario,
            (req.mode, req.clock, req.speed, req.plants),
            &files.figures,
            &self.connect,
            self.secure.as_ref().map(|_| files.certs.as_path()),
            req.monitor,
        )
        .to_args();
        let mut running = Vec::new();
        for p in &req.processes {
            let record = req.record.then_some(files.recordings.as_path());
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
                    self.clean_up(&files);
                    return Err(Refused::new(
                        Refusal::Failed,
                        format!("cannot start the {} process: {e}", p.name()),
                    ));
                }
            }
        }
        let names: Vec<String> = req.processes.iter().map(Process::name).collect();
        eprintln!(
            "host {}: run {} ({}, {} mode, {} clock{}): started {}",
            self.name,
            req.run_id,
            scenario.name,
            req.mode.name(),
            req.clock.name(),
            if self.secure.is_some() {
                ", secure"
            } else {
                ""
            },
            names.join(", ")
        );
        self.serving = Some(Serving {
            run_id: req.run_id.clone(),
            files,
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

    /// The run's launcher, alive and confirming the request of `digest`: the watch on its token,
    /// kept while the run goes (only a launcher that is there: its token going away is what
    /// stops the run).
    async fn launcher_of(
        &self,
        run_id: &str,
        digest: &str,
    ) -> Result<zenoh::pubsub::Subscriber<()>, Refused> {
        let run_keys = Keys::new(run_id);
        let launcher = run_keys.launcher();
        let alive = self
            .session
            .liveliness()
            .get(&launcher)
            .timeout(Duration::from_secs(3))
            .await
            .map_err(|e| format!("cannot look for the launcher: {e}"))
            .map_err(Refused::as_(Refusal::Failed))?;
        let mut found = false;
        while let Ok(reply) = alive.recv_async().await {
            found |= reply.result().is_ok();
        }
        if !found {
            return Err(Refused::new(
                Refusal::NoLauncher,
                format!(
                    "no launcher of run {} is alive (no token on {launcher})",
                    run_id
                ),
            ));
        }
        self.confirmed(run_id, digest).await?;
        let events = self.events.clone();
        let run = run_id.to_string();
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
            .map_err(|e| format!("cannot watch the launcher: {e}"))
            .map_err(Refused::as_(Refusal::Failed))?;
        Ok(watch)
    }

    /// A secure agent serves its set's run only, and needs exactly one certificate for each
    /// identity its processes are; an agent without `--secure` takes no certificate.
    fn check_credentials(&self, req: &SpawnRequest) -> Result<(), Refused> {
        self.credentials_fit(req)
            .map_err(Refused::as_(Refusal::Credentials))
    }

    fn credentials_fit(&self, req: &SpawnRequest) -> Result<(), String> {
        let Some(secure) = &self.secure else {
            if !req.credentials.is_empty() {
                return Err(format!(
                    "host {} is not secure (no --secure DIR), but the run is: start the agent \
                     with --secure and the run's certificate set",
                    self.name
                ));
            }
            return Ok(());
        };
        let set_run = secure.policy().run_id();
        if req.run_id != set_run {
            return Err(format!(
                "host {}'s certificates are for run {set_run}, not {}",
                self.name, req.run_id
            ));
        }
        let wanted: BTreeSet<String> = req
            .processes
            .iter()
            .flat_map(Process::members)
            .map(|m| Identity::of(m).name())
            .collect();
        let mut given = BTreeSet::new();
        for c in &req.credentials {
            if !wanted.contains(&c.identity) {
                return Err(format!(
                    "a certificate for {}, which is none of the processes asked for",
                    c.identity
                ));
            }
            if !given.insert(c.identity.clone()) {
                return Err(format!("two certificates for {}", c.identity));
            }
            if !c.cert_pem.contains("BEGIN CERTIFICATE") || !c.key_pem.contains("PRIVATE KEY") {
                return Err(format!(
                    "the certificate or key of {} is not PEM",
                    c.identity
                ));
            }
        }
        if let Some(missing) = wanted.difference(&given).next() {
            return Err(format!(
                "host {} is secure: the request has no certificate for {missing}",
                self.name
            ));
        }
        Ok(())
    }

    /// A checked request's files: the run's folder made anew (0700), its figures and
    /// recordings folders, the scenario as received (it is what the hash was checked on), and a
    /// secure run's credentials. Nothing is written through a symlink or over a file.
    fn lay_out(&self, files: &RunFiles, req: &SpawnRequest) -> Result<(), String> {
        workdir::fresh_dir(&files.dir)?;
        workdir::private_dir(&files.figures)?;
        workdir::private_dir(&files.recordings)?;
        workdir::write_new(&files.scenario, req.scenario.as_bytes(), 0o600)?;
        self.write_credentials(files, &req.credentials)
    }

    /// Removes a run's folder (only a marked run folder: never one the agent did not make), and
    /// says so if it cannot: its keys stay on disk until the agent starts again.
    fn clean_up(&self, files: &RunFiles) {
        if let Err(e) = workdir::remove_run_folder(&files.dir) {
            eprintln!(
                "host {}: error: {e}; it is removed when the agent starts again",
                self.name
            );
        }
    }

    /// Lays out a secure run's certificates folder for the processes: the CA and manifest of
    /// the agent's own set (never ones from the request), and each process's certificate and
    /// key (0600) under the manifest's names.
    fn write_credentials(&self, files: &RunFiles, given: &[Credential]) -> Result<(), String> {
        let Some(secure) = &self.secure else {
            return Ok(());
        };
        workdir::private_dir(&files.certs)?;
        let manifest = secure.manifest();
        for name in [certs::MANIFEST, manifest.ca.as_str()] {
            let from = names::join(secure.dir(), name)?;
            let bytes = std::fs::read(&from).map_err(|e| format!("{}: {e}", from.display()))?;
            workdir::write_new(&names::join(&files.certs, name)?, &bytes, 0o644)?;
        }
        let write = |name: &str, text: &str, mode: u32| -> Result<(), String> {
            workdir::write_new(&names::join(&files.certs, name)?, text.as_bytes(), mode)
        };
        for c in given {
            let identity = Identity::parse(&c.identity)?;
            let f = manifest
                .files(&identity)
                .ok_or_else(|| format!("host {}'s certificate set has no {identity}", self.name))?;
            write(&f.cert, &c.cert_pem, 0o644)?;
            write(&f.key, &c.key_pem, 0o600)?;
        }
        Ok(())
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
                .filter_map(|m| read_recording(m, &recording_file(&s.files.recordings, m)))
                .collect();
            for m in process.members() {
                match figures::read_file(&s.files.figures_of(m))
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
            self.clean_up(&s.files);
            eprintln!("host {}: run {} is over", self.name, s.run_id);
            self.history.push_back((s.run_id, s.exits));
            while self.history.len() > HISTORY {
                self.history.pop_front();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_protocol::Mode;

    #[test]
    fn the_request_budget_allows_a_burst_then_the_rate() {
        let t0 = tokio::time::Instant::now();
        let mut b = RequestBudget::new();
        for _ in 0..REQUEST_BURST {
            assert!(b.take(t0));
        }
        assert!(!b.take(t0), "past the burst");
        // A second refills the rate, never more than the burst.
        let t1 = t0 + Duration::from_secs(1);
        for _ in 0..REQUEST_RATE_PER_S {
            assert!(b.take(t1));
        }
        assert!(!b.take(t1));
        let later = t1 + Duration::from_secs(3600);
        let granted = (0..REQUEST_BURST + 5).filter(|_| b.take(later)).count();
        assert_eq!(granted, REQUEST_BURST as usize);
    }

    fn request() -> SpawnRequest {
        let s = mergebed_common::testing::lab5();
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
            credentials: vec![],
        }
    }

    #[test]
    fn a_valid_request_passes_and_every_bad_one_is_named() {
        assert!(validate(&request()).is_ok());
        type Change = Box<dyn Fn(&mut SpawnRequest)>;
        use Refusal::*;
        let bad: Vec<(Change, Refusal, &str)> = vec![
            (Box::new(|r| r.protocol = 9), WrongVersion, "protocol 9"),
            (
                Box::new(|r| r.wire_protocol = 2),
                WrongVersion,
                "wire protocol 2",
            ),
            (Box::new(|r| r.run_id = "a/b".into()), BadRequest, "run id"),
            (
                Box::new(|r| r.run_id = "..".into()),
                BadRequest,
                "run id `..`",
            ),
            (
                Box::new(|r| r.run_id = ".".into()),
                BadRequest,
                "run id `.`",
            ),
            (Box::new(|r| r.clock = Clock::Sim), BadRequest, "clock"),
            (Box::new(|r| r.speed = -1.0), BadRequest, "speed"),
            (
                Box::new(|r| r.scenario = "nope = [".into()),
                BadScenario,
                "the scenario",
            ),
            (
                Box::new(|r| r.scenario_hash = "x".into()),
                BadScenario,
                "hash",
            ),
            (Box::new(|r| r.plants = 0), BadScenario, "plants"),
            (Box::new(|r| r.processes.clear()), BadRequest, "no process"),
            (
                Box::new(|r| r.processes.push(Process::Vehicle { id: 99 })),
                NotAMember,
                "vehicle 99",
            ),
            (
                Box::new(|r| {
                    r.processes.push(Process::Plant {
                        id: 1,
                        vehicles: None,
                    })
                }),
                NotAMember,
                "plant 1",
            ),
            (
                Box::new(|r| r.processes.push(Process::Vehicle { id: 2 })),
                BadRequest,
                "twice",
            ),
            (
                Box::new(|r| r.processes.push(Process::Vehicles { ids: vec![] })),
                BadRequest,
                "no vehicle",
            ),
        ];
        for (change, code, what) in bad {
            let mut r = request();
            change(&mut r);
            let e = validate(&r).unwrap_err();
            assert_eq!(e.code, code, "{what}: {e}");
            assert!(e.reason.contains(what), "{what}: {e}");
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

    /// The request that once wiped an agent's temporary directory: run id `..` (with the right
    /// hash) would have had the agent remove `<work>/..`.
    #[test]
    fn the_traversal_request_is_refused_by_name() {
        let work = Path::new("/tmp/mergebed-host-b");
        let mut r = request();
        r.run_id = "..".into();
        let e = validate(&r).unwrap_err();
        assert_eq!(e.code, Refusal::BadRequest, "{e}");
        assert!(e.reason.contains("run id `..`"), "{e}");
        let e = RunFiles::new(work, "..").unwrap_err();
        assert!(e.contains("run id `..`"), "{e}");
        assert_eq!(
            RunFiles::new(work, "r1").unwrap().dir,
            work.join("r1"),
            "a run's folder is one name inside the work folder"
        );
    }

    fn any_process() -> impl proptest::strategy::Strategy<Value = Process> {
        use proptest::prelude::*;
        prop_oneof![
            Just(Process::Coordinator),
            any::<u32>().prop_map(|id| Process::Plant { id, vehicles: None }),
            any::<u32>().prop_map(|id| Process::Vehicle { id }),
            proptest::collection::vec(any::<u32>(), 0..4).prop_map(|ids| Process::Vehicles { ids }),
        ]
    }

    proptest::proptest! {
        /// Whatever a request holds, every file the agent would touch for it lies strictly
        /// inside its work folder (and the run's folder, which it removes, is never the work
        /// folder itself); and a request the agent accepts always has such a folder.
        #[test]
        fn no_request_makes_the_agent_touch_a_file_outside_its_work_folder(
            run_id in "\\PC{0,10}|[./a-z]{0,6}|\\.\\.(/\\.\\.){0,3}",
            processes in proptest::collection::vec(any_process(), 0..4),
        ) {
            let work = Path::new("/srv/agent/work");
            // A set that has a certificate for every member asked for, named as `certs` names
            // them.
            let manifest = certs::Manifest {
                format: certs::FORMAT,
                run_id: "r1".into(),
                ca: certs::CA.into(),
                vehicles: vec![],
                plants: vec![],
                hosts: vec![],
                router: "launcher".into(),
                router_names: vec![],
                not_before: String::new(),
                not_after: String::new(),
                identities: processes
                    .iter()
                    .flat_map(Process::members)
                    .map(|m| {
                        let name = Identity::of(m).name();
                        certs::IdentityFiles {
                            cert: format!("{name}.pem"),
                            key: format!("{name}.key"),
                            router: false,
                            name,
                        }
                    })
                    .collect(),
            };
            let mut r = request();
            r.run_id = run_id.clone();
            r.processes = processes.clone();
            let files = RunFiles::new(work, &run_id);
            if validate(&r).is_ok() {
                proptest::prop_assert!(files.is_ok());
            }
            if let Ok(f) = files {
                proptest::prop_assert!(f.dir != work && names::is_within(work, &f.dir));
                let mut all = vec![f.dir.clone(), f.scenario.clone(), f.figures.clone(),
                    f.recordings.clone(), f.certs.clone()];
                for p in &processes {
                    all.extend(f.of_process(p, Some(&manifest)));
                }
                for path in all {
                    proptest::prop_assert!(
                        path != work && names::is_within(&f.dir, &path),
                        "{} is outside {}", path.display(), f.dir.display()
                    );
                }
            }
        }
    }

    #[test]
    fn processes_build_their_own_command_lines() {
        assert_eq!(
            Process::Vehicles { ids: vec![3, 1, 2] }.command(),
            ("vehicles", vec!["--ids".to_string(), "1-3".to_string()])
        );
        assert_eq!(
            Process::Plant {
                id: 1,
                vehicles: None
            }
            .name(),
            "plant 1"
        );
        assert_eq!(Process::Coordinator.command().1, Vec::<String>::new());
    }
}
