//! The role processes: `mergebed plant|coordinator|vehicle`. Each builds its state machine and
//! hands it to [`serve`], the one loop every role process runs.

use crate::args;
use crate::secure::{Identity, Secure};
use crate::session::open_role_session;
use crate::Error;
use crate::{Incoming, Link, NetArgs};
use mergebed_common::arrivals::Arrival;
use mergebed_common::role::{Call, Now, Role};
use mergebed_common::scenario::{ControllerKind, Scenario};
use mergebed_plant::Plant;
use mergebed_protocol::keys::{Keys, Member};
use mergebed_protocol::wire::Message;
use mergebed_protocol::{Clock, Mode, Rejection, VehicleId};
use mergebed_record::file::RunHeader;
use mergebed_record::tap::Tap;
use mergebed_run::figures::{ProcessFigures, RoleFigures, RunStamp};
use mergebed_run::spec::{Cast, Joining, RunSpec};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// How long a role process waits for its run to start, by default (`--start-timeout`).
pub const DEFAULT_START_TIMEOUT_S: f64 = 120.0;

/// What every role process needs to join a run.
#[derive(Debug, Clone, clap::Args)]
pub struct RoleArgs {
    /// The run to join (its keys live under mergebed/<run-id>/).
    #[arg(long)]
    pub run_id: String,
    /// The run's scenario file (every process of a run must read the same one).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Override any scenario field (repeatable), as for the launcher.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// event or time.
    #[arg(long, default_value = "event", value_parser = args::mode)]
    pub mode: Mode,
    /// lockstep or realtime.
    #[arg(long, default_value = "lockstep", value_parser = args::process_clock)]
    pub clock: Clock,
    /// Realtime pacing: simulated seconds per wall second.
    #[arg(long, default_value = "1", value_parser = args::speed)]
    pub speed: f64,
    /// Number of plant processes in the run.
    #[arg(long, default_value = "1", value_parser = args::plants)]
    pub plants: u32,
    /// Write this process's figures into this folder at the end.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Give up if the run has not started after this many seconds.
    #[arg(long, default_value_t = DEFAULT_START_TIMEOUT_S, value_parser = args::seconds)]
    pub start_timeout: f64,
    /// Record this process's calls and messages into this MCAP file (`mergebed replay` reads it).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Record only the feed and the wire messages, not the decoded views (the launcher of
    /// `mergebed run` rebuilds those for the whole run).
    #[arg(long, hide = true, requires = "record")]
    pub record_bare: bool,
    /// Publish what the role observes (a plant's ground truth, a vehicle's QP outcomes) on the
    /// run's monitor keys, for a live view (`mergebed run --foxglove` sets it).
    #[arg(long)]
    pub monitor: bool,
    /// A secure run: mutual TLS with this process's certificate from the set in DIR (made by
    /// `mergebed certs`); a process that listens enforces the run's access rules.
    #[arg(long, value_name = "DIR")]
    pub secure: Option<PathBuf>,
    #[command(flatten)]
    pub net: NetArgs,
}

impl RoleArgs {
    /// What a launcher or an agent tells each role process of a run: `(mode, clock, speed,
    /// plants)` as the run has them, the run's scenario file and figures folder, where to
    /// connect, the certificate set of a secure run, and whether to feed a live view. The rest
    /// (`--set`, records) stays at the defaults: the scenario file already holds the overrides,
    /// and each process's recording is its own, added by its process line).
    pub fn of_run(
        run_id: &str,
        scenario: &Path,
        (mode, clock, speed, plants): (Mode, Clock, f64, u32),
        figures: &Path,
        connect: &[String],
        secure: Option<&Path>,
        monitor: bool,
    ) -> RoleArgs {
        RoleArgs {
            run_id: run_id.to_string(),
            scenario: scenario.to_path_buf(),
            set: Vec::new(),
            mode,
            clock,
            speed,
            plants,
            figures: Some(figures.to_path_buf()),
            start_timeout: DEFAULT_START_TIMEOUT_S,
            record: None,
            record_bare: false,
            monitor,
            secure: secure.map(Path::to_path_buf),
            net: NetArgs {
                connect: connect.to_vec(),
                ..NetArgs::default()
            },
        }
    }

    /// The command line these arguments are parsed from (after the subcommand): the one way a
    /// launcher or a host agent tells a role process what to join, so what it writes is what the
    /// process reads (a test parses it back).
    pub fn to_args(&self) -> Vec<String> {
        let mut args: Vec<String> = vec![
            "--run-id".into(),
            self.run_id.clone(),
            "--scenario".into(),
            self.scenario.display().to_string(),
        ];
        for s in &self.set {
            args.extend(["--set".into(), s.clone()]);
        }
        args.extend([
            "--mode".into(),
            self.mode.name().into(),
            "--clock".into(),
            self.clock.name().into(),
            "--speed".into(),
            self.speed.to_string(),
            "--plants".into(),
            self.plants.to_string(),
            "--start-timeout".into(),
            self.start_timeout.to_string(),
        ]);
        if let Some(dir) = &self.figures {
            args.extend(["--figures".into(), dir.display().to_string()]);
        }
        if let Some(file) = &self.record {
            args.extend(["--record".into(), file.display().to_string()]);
        }
        if self.record_bare {
            args.push("--record-bare".into());
        }
        if self.monitor {
            args.push("--monitor".into());
        }
        if let Some(dir) = &self.secure {
            args.extend(["--secure".into(), dir.display().to_string()]);
        }
        args.extend(self.net.to_args());
        args
    }
}

/// A role process's view of its run.
struct Ctx {
    spec: RunSpec,
    link: Link,
    rx: mpsc::UnboundedReceiver<Incoming>,
    tx: mpsc::UnboundedSender<Incoming>,
    /// What ends the role's loop early: `None`, the process's SIGINT or SIGTERM, and the
    /// session is the role's own to close at the end; for a role inside the launcher, the
    /// launcher, whose session it only borrows.
    stop: Option<Stop>,
}

/// A future that tells a role to stop, write its figures and leave.
pub type Stop = std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>>;

fn load(args: &RoleArgs) -> Result<Scenario, Error> {
    let text = std::fs::read_to_string(&args.scenario)
        .map_err(|e| format!("cannot read scenario file {}: {e}", args.scenario.display()))?;
    Scenario::from_toml(&text)
        .and_then(|s| s.with_overrides(&args.set))
        .map_err(|e| Error::scenario(args.scenario.display(), e))
}

/// What a process checks before it joins: its scenario, that it is a member of the run, and in
/// a secure run its credentials, which must be for this run, these vehicles and this many
/// plants (the certificate set also says which plant owns which vehicle).
pub(crate) struct Prepared {
    pub(crate) spec: RunSpec,
    secure: Option<Secure>,
}

fn prepare(args: &RoleArgs, member: Member) -> Result<Prepared, Error> {
    let scenario = load(args)?;
    let spec = RunSpec::builder(scenario, args.mode, args.clock)
        .plants(args.plants)
        .build()
        .map_err(|e| Error::scenario(args.scenario.display(), e))?;
    let (spec, secure) = match &args.secure {
        Some(dir) => {
            let s = Secure::load(dir, Identity::of(member))?;
            (s.fit(&args.run_id, &spec)?, Some(s))
        }
        None => (spec, None),
    };
    // After the credentials, whose error names the identity (`vehicle-6`) first.
    spec.check_member(member)
        .map_err(|e| Error::not_in_run(format!("--id {}", member.number()), e))?;
    Ok(Prepared { spec, secure })
}

async fn connect(args: &RoleArgs, prepared: Prepared, member: Member) -> Result<Ctx, Error> {
    let lease_s = prepared.spec.scenario().network.lease_s;
    let initiates = initiates_direct_links(member);
    let session =
        open_role_session(&args.net, prepared.secure.as_ref(), lease_s, initiates).await?;
    Ok(attach(args, prepared, session, None))
}

/// A role's view of its run on `session`; with `stop`, the session is someone else's (the
/// launcher's) and `stop` ends the role.
fn attach(args: &RoleArgs, prepared: Prepared, session: zenoh::Session, stop: Option<Stop>) -> Ctx {
    let (tx, rx) = mpsc::unbounded_channel();
    Ctx {
        spec: prepared.spec,
        link: Link::new(session, Keys::new(&args.run_id)),
        rx,
        tx,
        stop,
    }
}

/// How a role process joins its run: the member, its inputs and how it joins, as its [`Cast`]
/// says.
struct Setup {
    member: Member,
    /// The keys it subscribes to.
    inputs: Vec<String>,
    joining: Joining,
    /// A plant's vehicles (its recording names them, for replay).
    vehicles: Option<Vec<VehicleId>>,
    /// What a plant does once everyone else is up and before it announces itself (robots run
    /// up to their origins): the run starts when it has (every other plant waits for its token).
    lead: Option<Lead>,
}

/// A plant's lead-in before the run starts ([`Setup::lead`]); an error ends the process before
/// the run starts.
pub type Lead = Box<
    dyn FnOnce() -> std::pin::Pin<Box<dyn std::future::Future<Output = Result<(), String>> + Send>>
        + Send,
>;

impl Setup {
    /// How `cast`'s member joins, with a plant's `lead`-in.
    fn of<R>(keys: &Keys, cast: &Cast<R>, lead: Option<Lead>) -> Setup {
        Setup {
            member: cast.member,
            inputs: cast.inputs(keys),
            joining: cast.joining,
            vehicles: cast.vehicles.clone(),
            lead,
        }
    }
}

/// Every process of the run, by liveliness token.
fn everyone(ctx: &Ctx) -> BTreeSet<String> {
    let k = &ctx.link.keys;
    ctx.spec
        .members()
        .into_iter()
        .map(|m| k.liveliness(m))
        .collect()
}

fn keys_token(ctx: &Ctx, member: Member) -> String {
    ctx.link.keys.liveliness(member)
}

/// How long a lockstep role hears nothing before it says what it waits for (it looks this
/// often, so it says so after 15 to 30 s of silence, and again every 15 s): far beyond any
/// instant's wall time (milliseconds) and an external controller's default timeout (10 s).
const STALL_NOTICE: Duration = Duration::from_secs(15);

/// With direct links, the plants and the coordinator reach out to every other member (the
/// vehicles only accept).
fn initiates_direct_links(member: Member) -> bool {
    !matches!(member, Member::Vehicle(_))
}

/// With direct links, a plant or the coordinator announces itself only once it is linked
/// directly to every other member of the run. A vehicle's liveliness token reaches it through the
/// router, but until the direct link is up what it publishes to that vehicle goes nowhere: on a
/// loaded machine the links came up after the first `Go`, which was lost, and the run waited for
/// it for ever. (As we read zenoh 1.10's peer routing, the router does not pass one peer's
/// subscriptions on to another.) The run's first instant starts when the plants have seen every
/// token, so with this wait it cannot start before every link it uses is up. Once a link is up,
/// zenoh sends on it even before the peer's declarations have come over it (while the link's
/// initial interest is not final), so nothing should be lost after that; stress runs agree
/// (docs/architecture.md, Processes).
async fn wait_for_direct_links(
    session: &zenoh::Session,
    others: usize,
    timeout: f64,
) -> Result<(), String> {
    let deadline = Instant::now() + Duration::from_secs_f64(timeout);
    loop {
        let linked = session.info().peers_zid().await.count();
        if linked >= others {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(format!(
                "direct links: linked to {linked} of the run's {others} other processes \
                 within {timeout} s"
            ));
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

/// Waits until every listed liveliness token is up.
async fn wait_for(ctx: &mut Ctx, expected: &BTreeSet<String>, timeout: f64) -> Result<(), String> {
    let mut alive = BTreeSet::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(timeout);
    while !expected.is_subset(&alive) {
        match tokio::time::timeout_at(deadline, ctx.rx.recv()).await {
            Ok(Some(Incoming::Alive(key, true))) => {
                alive.insert(key);
            }
            Ok(Some(Incoming::Alive(key, false))) => {
                alive.remove(&key);
            }
            // Nothing is the run's before it starts, but every message is counted: received,
            // then refused by reason.
            Ok(Some(Incoming::Payload(channel, bytes))) => {
                if ctx.link.receive(channel, &bytes).is_ok() {
                    ctx.link.reject(channel, &Rejection::BeforeStart);
                }
            }
            Ok(None) => return Err("the session closed while waiting for the run".into()),
            Err(_) => {
                let missing: Vec<&String> = expected.difference(&alive).take(5).collect();
                return Err(format!(
                    "the run did not assemble within {timeout} s; still missing: {missing:?}"
                ));
            }
        }
    }
    Ok(())
}

/// An external controller's vehicle joins only once its controller answers: it asks with an
/// empty query (a probe, PROTOCOL.md "External controllers") until a reply comes, so that a run
/// never starts with a controller missing (a lockstep run would then differ from one where it
/// was there).
async fn wait_for_controller(link: &Link, vehicle: VehicleId, timeout: f64) -> Result<(), String> {
    let key = link.keys.control(vehicle);
    let started = Instant::now();
    let mut hinted = false;
    loop {
        let replies = link
            .session
            .get(&key)
            .target(zenoh::query::QueryTarget::BestMatching)
            .timeout(Duration::from_secs(1))
            .await
            .map_err(|e| format!("cannot query {key}: {e}"))?;
        if let Ok(reply) = replies.recv_async().await {
            if reply.result().is_ok() {
                return Ok(());
            }
        }
        let waited = started.elapsed().as_secs_f64();
        if waited >= timeout {
            return Err(format!(
                "vehicle {vehicle}: no external controller answered on {key} within {timeout} s \
                 (start one, e.g. `python -m mergebed_controller --connect ENDPOINT \
                 python/examples/ocbf_time.py`; README, \"Your own controller\")"
            ));
        }
        if !hinted && waited >= 2.0 {
            hinted = true;
            eprintln!("vehicle {vehicle}: waiting for an external controller on {key}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The one loop of every role process: subscribe, announce itself, (wait for the run,) then feed
/// the role every input in arrival order and publish what it answers, until it is done or the
/// process is told to stop; then write and publish its figures. With `--record` every call and
/// its result also go to the process's recording, with `--monitor` what the role observed to
/// the run's monitor key.
async fn serve<R>(
    args: &RoleArgs,
    mut ctx: Ctx,
    cast: Cast<R>,
    lead: Option<Lead>,
) -> Result<(), String>
where
    R: Role,
    R::Figures: Into<RoleFigures>,
{
    let mut setup = Setup::of(&ctx.link.keys, &cast, lead);
    let mut role = cast.role;
    let header = RunHeader::of(&args.run_id, &ctx.spec, args.speed);
    let mut tap = Tap::new(
        setup.member,
        setup.vehicles.as_deref(),
        ctx.spec.model(),
        args.record.as_deref().map(|p| (p, &header)),
        args.record_bare,
        args.monitor,
    )?;
    let _token = join(args, &mut ctx, &mut setup).await?;
    let realtime = args.clock == Clock::Realtime;
    let epoch = Instant::now();
    let now = || realtime.then(|| epoch.elapsed().as_micros() as u64);
    let keys = ctx.link.keys.clone();
    let link = &ctx.link;
    let member = setup.member;

    let first = make(&mut role, Call::Start, now(), link, &mut tap);
    link.publish_all(&first).await?;
    if let Some(p) = tap.monitor_payload(role.is_done()) {
        link.publish_monitor(member, p).await;
    }
    let ticking = setup.joining.ticks;
    let tick_wall = Duration::from_secs_f64(ctx.spec.model().timebase.dt / args.speed);
    let mut next_tick = tokio::time::Instant::now() + tick_wall;
    let mut lateness_ms = Vec::new();
    let own_session = ctx.stop.is_none();
    let mut interrupt = ctx
        .stop
        .take()
        .unwrap_or_else(|| Box::pin(crate::shutdown_signal()));
    let lockstep = args.clock.is_lockstep();
    // Looked at every STALL_NOTICE, so that an input costs a clock read and no timer.
    let mut stall_watch =
        tokio::time::interval_at(tokio::time::Instant::now() + STALL_NOTICE, STALL_NOTICE);
    let mut last_input = Instant::now();
    while !role.is_done() {
        tokio::select! {
            incoming = ctx.rx.recv() => {
                last_input = Instant::now();
                let Some(first) = incoming else { break };
                // Take everything already queued, then let the role act once on it.
                let mut batch = vec![first];
                while let Ok(more) = ctx.rx.try_recv() {
                    batch.push(more);
                }
                for item in batch {
                    // Only inputs carry the wall clock (see `Role`).
                    let (call, at) = match item {
                        Incoming::Payload(channel, payload) => {
                            (Call::Input { channel, payload }, now())
                        }
                        Incoming::Alive(key, up) => {
                            let Some(vehicle) = keys.vehicle_of_token(&key) else {
                                continue;
                            };
                            let call = if up {
                                Call::PeerBack { vehicle }
                            } else {
                                Call::PeerLost { vehicle }
                            };
                            (call, None)
                        }
                    };
                    let out = make(&mut role, call, at, link, &mut tap);
                    link.publish_all(&out).await?;
                }
                let out = make(&mut role, Call::Idle, None, link, &mut tap);
                link.publish_all(&out).await?;
            }
            _ = tokio::time::sleep_until(next_tick), if ticking => {
                let late = tokio::time::Instant::now().saturating_duration_since(next_tick);
                lateness_ms.push(late.as_secs_f64() * 1000.0);
                let out = make(&mut role, Call::Tick, now(), link, &mut tap);
                link.publish_all(&out).await?;
                next_tick += tick_wall;
            }
            // A lockstep barrier that lost a message would wait for ever, with nothing to show
            // why: say what it waits for (the run goes on: a slow machine is not an error).
            _ = stall_watch.tick(), if lockstep => {
                let silent = last_input.elapsed();
                if silent >= STALL_NOTICE {
                    if let Some(what) = role.waiting_for() {
                        eprintln!(
                            "{member}: nothing has come for {} s; waiting for {what}",
                            silent.as_secs()
                        );
                    }
                }
            }
            _ = &mut interrupt => break,
        }
        if let Some(p) = tap.monitor_payload(role.is_done()) {
            link.publish_monitor(member, p).await;
        }
    }
    let recorded = tap.finish(role.is_done());
    let figures = ProcessFigures {
        member,
        counts: link.counts(),
        lateness_ms,
        control_rtt_ms: link.control_rtt_ms(),
        role: role.figures().into(),
        run: Some(RunStamp {
            run_id: args.run_id.clone(),
            scenario_hash: ctx.spec.scenario().hash(),
            mode: args.mode,
            clock: args.clock,
            plants: args.plants,
        }),
    };
    link.finish(&figures, args.figures.as_deref()).await?;
    if own_session {
        crate::close(&link.session).await;
    }
    // A secure process that listened was the run's router: say what it refused.
    let refused = crate::secure::denials::count();
    if refused > 0 {
        eprintln!("the router refused {refused} message(s) or connection(s) during the run");
    }
    recorded
}

/// Joins the run: subscribes to the role's inputs (and, for an external controller's vehicle,
/// answers its controller's replies), watches its peers' liveliness when it needs to, waits as
/// its `Joining` says (everyone else up, a plant's lead-in, the external controller), and
/// declares its own token, which it returns (the role is a member while it is held).
async fn join(
    args: &RoleArgs,
    ctx: &mut Ctx,
    setup: &mut Setup,
) -> Result<zenoh::liveliness::LivelinessToken, String> {
    let tx = ctx.tx.clone();
    ctx.link.subscribe(&setup.inputs, &tx).await?;
    if matches!(setup.member, Member::Vehicle(_))
        && ctx.spec.model().controller == ControllerKind::External
    {
        let m = ctx.spec.model();
        let wait = if args.clock.is_lockstep() {
            m.external_timeout_s
        } else {
            m.external_deadline_s / args.speed
        };
        ctx.link
            .answer_queries_to(&tx, Duration::from_secs_f64(wait));
    }
    if setup.joining.watch_peers || setup.joining.wait_for_everyone {
        ctx.link.watch_liveliness(&tx).await?;
    }
    // (A role inside the launcher borrows the router's session: it needs no direct links.)
    let own_session = ctx.stop.is_none();
    if own_session && args.net.direct && initiates_direct_links(setup.member) {
        let others = ctx.spec.members().len() - 1;
        wait_for_direct_links(&ctx.link.session, others, args.start_timeout).await?;
    }
    let own_token = keys_token(ctx, setup.member);
    let token = match setup.lead.take() {
        Some(lead) => {
            let mut others = everyone(ctx);
            others.remove(&own_token);
            wait_for(ctx, &others, args.start_timeout).await?;
            lead().await?;
            ctx.link.declare_alive(setup.member).await?
        }
        None => {
            if let (Member::Vehicle(v), ControllerKind::External) =
                (setup.member, ctx.spec.model().controller)
            {
                wait_for_controller(&ctx.link, v, args.start_timeout).await?;
            }
            let token = ctx.link.declare_alive(setup.member).await?;
            if setup.joining.wait_for_everyone {
                let expected = everyone(ctx);
                wait_for(ctx, &expected, args.start_timeout).await?;
            }
            token
        }
    };
    Ok(token)
}

/// Makes one call on the role: an input is counted as received (and, refused by the wire or by
/// the role, by its reason); the call goes to the recording and the monitor; what the role
/// answered is what to publish.
fn make<R: Role>(role: &mut R, call: Call, now: Now, link: &Link, tap: &mut Tap) -> Vec<Message> {
    let applied = call.apply(role, now);
    if let Call::Input { channel, .. } = &call {
        link.count_input(*channel, applied.result.as_ref().err());
    }
    let input = applied.input.as_ref();
    tap.call(role, &call, now, input, applied.result.as_deref());
    applied.result.unwrap_or_default()
}

/// `mergebed plant`.
pub async fn plant(args: RoleArgs, id: u32, vehicles: Option<Vec<VehicleId>>) -> Result<(), Error> {
    let (prepared, cast, _) = prepare_plant(&args, id, &vehicles)?;
    let ctx = connect(&args, prepared, Member::Plant(id)).await?;
    Ok(serve(&args, ctx, cast, None).await?)
}

/// A plant's checks before it joins: the plant as the run casts it, and the vehicles it owns.
pub(crate) fn prepare_plant(
    args: &RoleArgs,
    id: u32,
    vehicles: &Option<Vec<VehicleId>>,
) -> Result<(Prepared, Cast<Plant>, Vec<Arrival>), Error> {
    let prepared = prepare(args, Member::Plant(id))?;
    let not_its = |e| match &prepared.secure {
        Some(secure) => Error::not_in_run(
            format!(
                "--vehicles (the certificate set in {})",
                secure.dir().display()
            ),
            e,
        ),
        None => Error::not_in_run("--vehicles", e),
    };
    let owned = prepared
        .spec
        .plant_vehicles(id, vehicles.as_deref())
        .map_err(not_its)?;
    let cast = prepared
        .spec
        .cast(Member::Plant(id), vehicles.as_deref())
        .map_err(not_its)?
        .into_plant()
        .expect("a plant's cast is a plant");
    Ok((prepared, cast, owned))
}

/// `mergebed robots`: `cast` is the plant with robots for bodies; `lead` runs once everyone
/// else is up, before this plant announces itself.
pub(crate) async fn serve_robot_plant<R>(
    args: RoleArgs,
    prepared: Prepared,
    cast: Cast<R>,
    lead: Lead,
) -> Result<(), Error>
where
    R: Role,
    R::Figures: Into<RoleFigures>,
{
    let ctx = connect(&args, prepared, cast.member).await?;
    Ok(serve(&args, ctx, cast, Some(lead)).await?)
}

/// `mergebed coordinator`.
pub async fn coordinator(args: RoleArgs) -> Result<(), Error> {
    let prepared = prepare(&args, Member::Coordinator)?;
    let ctx = connect(&args, prepared, Member::Coordinator).await?;
    serve_member(args, ctx, Member::Coordinator).await
}

/// `mergebed plant`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    /// This plant's number, 0..plants.
    #[arg(long, default_value_t = 0)]
    pub id: u32,
    /// The vehicles this plant owns, e.g. --vehicles 1,3 (a robot bridge owns one).
    #[arg(long, value_delimiter = ',')]
    pub vehicles: Option<Vec<u32>>,
    #[command(flatten)]
    pub role: RoleArgs,
}

/// A role that can run inside the launcher's process (`run --place coordinator=launcher`,
/// `plant=launcher`), from the command line its process would get.
#[derive(Debug, clap::Parser)]
#[command(no_binary_name = true)]
pub enum InLauncher {
    Coordinator {
        #[command(flatten)]
        role: RoleArgs,
    },
    Plant(PlantArgs),
}

impl InLauncher {
    /// `argv` is `coordinator ARGS` or `plant ARGS`, parsed as that process would parse it.
    pub fn parse(argv: &[String]) -> Result<InLauncher, String> {
        use clap::Parser;
        InLauncher::try_parse_from(argv).map_err(|e| format!("{}: {e}", argv.join(" ")))
    }

    /// Runs the role on the launcher's session: the same role and loop as its process, with
    /// the same checks. That session is the run's router, so every message to or from the role
    /// crosses one socket instead of two (and none between two roles inside the launcher).
    /// `stop` ends it as SIGTERM ends the process.
    pub async fn run(self, session: zenoh::Session, stop: Stop) -> Result<(), Error> {
        match self {
            InLauncher::Coordinator { role: args } => {
                let prepared = prepare(&args, Member::Coordinator)?;
                let ctx = attach(&args, prepared, session, Some(stop));
                serve_member(args, ctx, Member::Coordinator).await
            }
            InLauncher::Plant(p) => {
                let (prepared, cast, _) = prepare_plant(&p.role, p.id, &p.vehicles)?;
                let ctx = attach(&p.role, prepared, session, Some(stop));
                Ok(serve(&p.role, ctx, cast, None).await?)
            }
        }
    }
}

/// Serves a coordinator or a vehicle: the role the run's spec builds for it.
async fn serve_member(args: RoleArgs, ctx: Ctx, member: Member) -> Result<(), Error> {
    let cast = ctx
        .spec
        .cast(member, None)
        .map_err(|e| Error::not_in_run(member, e))?;
    Ok(serve(&args, ctx, cast, None).await?)
}

/// `mergebed vehicle`.
pub async fn vehicle(args: RoleArgs, id: VehicleId) -> Result<(), Error> {
    let prepared = prepare_vehicle(&args, id)?;
    serve_vehicle(args, id, prepared).await
}

/// A vehicle's checks before it joins: its scenario has it, and in a secure run its own
/// certificate (`vehicle-<id>`) is for this run.
fn prepare_vehicle(args: &RoleArgs, id: VehicleId) -> Result<Prepared, Error> {
    prepare(args, Member::Vehicle(id))
}

async fn serve_vehicle(args: RoleArgs, id: VehicleId, prepared: Prepared) -> Result<(), Error> {
    let ctx = connect(&args, prepared, Member::Vehicle(id)).await?;
    serve_member(args, ctx, Member::Vehicle(id)).await
}

/// What `{id}` in a `mergebed vehicles --record` path becomes.
pub const RECORD_ID: &str = "{id}";

/// `mergebed vehicles`: many vehicle roles in one process. Each is exactly what `mergebed
/// vehicle --id <i>` would be (its own Zenoh session, keys, liveliness token, figures file,
/// recording and, in a secure run, its own certificate), run as one task of this process's
/// runtime through the same [`serve`] loop; only the process (and so a crash or a kill -9) is
/// shared. Every vehicle is checked before any joins; the process ends when all have.
pub async fn vehicles(args: RoleArgs, ids: Vec<VehicleId>) -> Result<(), Error> {
    if ids.is_empty() {
        return Err(Error::Other("--ids: no vehicle".into()));
    }
    if let Some(path) = &args.record {
        if ids.len() > 1 && !path.to_string_lossy().contains(RECORD_ID) {
            return Err(Error::Other(format!(
                "--record {}: with several vehicles the path must contain {RECORD_ID} (each \
                 vehicle records into its own file, e.g. vehicle-{RECORD_ID}.mcap)",
                path.display()
            )));
        }
    }
    let mut ready = Vec::with_capacity(ids.len());
    for &id in &ids {
        let mut own = args.clone();
        own.record = args
            .record
            .as_ref()
            .map(|p| PathBuf::from(p.to_string_lossy().replace(RECORD_ID, &id.to_string())));
        let prepared = prepare_vehicle(&own, id)?;
        ready.push((own, id, prepared));
    }
    let mut tasks = tokio::task::JoinSet::new();
    for (own, id, prepared) in ready {
        tasks.spawn(async move { (id, serve_vehicle(own, id, prepared).await) });
    }
    let mut failed = Vec::new();
    while let Some(done) = tasks.join_next().await {
        match done {
            Ok((_, Ok(()))) => {}
            Ok((id, Err(e))) => failed.push(format!("vehicle {id}: {e}")),
            Err(e) => failed.push(format!("a vehicle task failed: {e}")),
        }
    }
    if failed.is_empty() {
        Ok(())
    } else {
        failed.sort();
        Err(Error::Other(failed.join("; ")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    #[command(no_binary_name = true)]
    struct Line {
        #[command(flatten)]
        role: RoleArgs,
    }

    #[test]
    fn a_role_reads_back_the_command_line_it_is_given() {
        let given = RoleArgs {
            run_id: "lab-event-1-ab".into(),
            scenario: "/tmp/run dir/scenario.toml".into(),
            set: vec!["control.alpha=0.25".into(), "road.length=60".into()],
            mode: Mode::Time,
            clock: Clock::Realtime,
            speed: 2.5,
            plants: 3,
            figures: Some("/tmp/run dir/figures".into()),
            start_timeout: 30.5,
            record: Some("/tmp/r/vehicle-{id}.mcap".into()),
            record_bare: true,
            monitor: true,
            secure: Some("/tmp/certs".into()),
            net: NetArgs {
                listen: vec![],
                connect: vec!["tcp/127.0.0.1:7447".into(), "tls/localhost:7448".into()],
                zenoh_config: Some("/tmp/z.json5".into()),
                scouting: true,
                direct: true,
            },
        };
        let read = Line::try_parse_from(given.to_args()).unwrap().role;
        assert_eq!(format!("{read:?}"), format!("{given:?}"));
        // The defaults, and a bare line, too.
        let bare = Line::try_parse_from(["--run-id", "r", "--scenario", "s.toml"])
            .unwrap()
            .role;
        let again = Line::try_parse_from(bare.to_args()).unwrap().role;
        assert_eq!(format!("{again:?}"), format!("{bare:?}"));
    }
}
