//! The role processes: `mergebed plant|coordinator|vehicle`. Each builds its state machine and
//! hands it to [`serve`], the one loop every role process runs.

use super::{open_session, Incoming, Link, NetArgs};
use crate::args;
use crate::secure::{Identity, Secure};
use mergebed_common::arrivals::{self, owned_by, Arrival};
use mergebed_common::model::Model;
use mergebed_common::role::Role;
use mergebed_common::scenario::Scenario;
use mergebed_coordinator::Coordinator;
use mergebed_plant::Plant;
use mergebed_protocol::keys::{Keys, Member};
use mergebed_protocol::{Clock, Mode, PlantId, Rejection, VehicleId};
use mergebed_record::feed::Call;
use mergebed_record::file::RunHeader;
use mergebed_record::tap::Tap;
use mergebed_run::figures::{ProcessFigures, RoleFigures, RunStamp};
use mergebed_vehicle::Vehicle;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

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
    #[arg(long, default_value = "120", value_parser = args::seconds)]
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

/// A role process's view of its run.
struct Ctx {
    scenario: Scenario,
    model: Model,
    schedule: Vec<Arrival>,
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

fn load(args: &RoleArgs) -> Result<Scenario, String> {
    let text = std::fs::read_to_string(&args.scenario)
        .map_err(|e| format!("cannot read scenario file {}: {e}", args.scenario.display()))?;
    Scenario::from_toml(&text)
        .and_then(|s| s.with_overrides(&args.set))
        .map_err(|e| format!("{}: {e}", args.scenario.display()))
}

/// What a process checks before it joins: its scenario, and in a secure run its credentials,
/// which must be for this run, these vehicles and this many plants.
pub(super) struct Prepared {
    pub(super) scenario: Scenario,
    pub(super) schedule: Vec<Arrival>,
    secure: Option<Secure>,
}

fn prepare(args: &RoleArgs, member: Member) -> Result<Prepared, String> {
    let scenario = load(args)?;
    let schedule = arrivals::schedule(&scenario);
    let secure = match &args.secure {
        Some(dir) => {
            let s = Secure::load(dir, Identity::of(member))?;
            let vehicles: Vec<VehicleId> = schedule.iter().map(|a| a.vehicle).collect();
            s.policy()
                .check_run(&args.run_id, &vehicles, args.plants)
                .map_err(|e| format!("--secure {}: {e}", dir.display()))?;
            Some(s)
        }
        None => None,
    };
    Ok(Prepared {
        scenario,
        schedule,
        secure,
    })
}

async fn connect(args: &RoleArgs, prepared: Prepared) -> Result<Ctx, String> {
    let lease_s = prepared.scenario.network.lease_s;
    let session = open_session(&args.net, prepared.secure.as_ref(), lease_s).await?;
    Ok(attach(args, prepared, session, None))
}

/// A role's view of its run on `session`; with `stop`, the session is someone else's (the
/// launcher's) and `stop` ends the role.
fn attach(args: &RoleArgs, prepared: Prepared, session: zenoh::Session, stop: Option<Stop>) -> Ctx {
    let Prepared {
        scenario, schedule, ..
    } = prepared;
    let (tx, rx) = mpsc::unbounded_channel();
    Ctx {
        model: Model::from_scenario(&scenario),
        schedule,
        scenario,
        link: Link::new(session, Keys::new(&args.run_id)),
        rx,
        tx,
        stop,
    }
}

/// How a role process joins its run.
struct Setup {
    member: Member,
    /// The keys it subscribes to.
    inputs: Vec<String>,
    /// Watch the run's liveliness tokens, to hear of vehicles that go away.
    watch_peers: bool,
    /// Start only once every process of the run is up (its token is seen), so that nobody
    /// misses the first instant. The plants wait; everyone else only answers.
    wait_for_everyone: bool,
    /// Run [`Role::on_tick`] on the wall clock (realtime plants).
    ticks: bool,
    /// A plant's vehicles (its recording names them, for replay).
    vehicles: Option<Vec<VehicleId>>,
    /// The plant owners the coordinator enforces (its recording's header keeps them, for
    /// replay).
    owners: Option<BTreeMap<VehicleId, PlantId>>,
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

/// Every process of the run, by liveliness token.
fn everyone(ctx: &Ctx, plants: u32) -> BTreeSet<String> {
    let k = &ctx.link.keys;
    let mut set: BTreeSet<String> = ctx
        .schedule
        .iter()
        .map(|a| k.liveliness(Member::Vehicle(a.vehicle)))
        .collect();
    set.insert(k.liveliness(Member::Coordinator));
    for p in 0..plants {
        set.insert(k.liveliness(Member::Plant(p)));
    }
    set
}

fn keys_token(ctx: &Ctx, member: Member) -> String {
    ctx.link.keys.liveliness(member)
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

/// The one loop of every role process: subscribe, announce itself, (wait for the run,) then feed
/// the role every input in arrival order and publish what it answers, until it is done or the
/// process is told to stop; then write and publish its figures. With `--record` every call and
/// its result also go to the process's recording, with `--monitor` what the role observed to
/// the run's monitor key.
async fn serve<R>(args: &RoleArgs, mut ctx: Ctx, mut role: R, setup: Setup) -> Result<(), String>
where
    R: Role,
    R::Figures: Into<RoleFigures>,
{
    let header = RunHeader::new(
        &args.run_id,
        &ctx.scenario,
        args.mode,
        args.clock,
        args.plants,
        args.speed,
    )
    .with_owners(setup.owners.clone());
    let mut tap = Tap::new(
        setup.member,
        setup.vehicles.as_deref(),
        &ctx.model,
        args.record.as_deref().map(|p| (p, &header)),
        args.record_bare,
        args.monitor,
    )?;
    let tx = ctx.tx.clone();
    ctx.link.subscribe(&setup.inputs, &tx).await?;
    if setup.watch_peers || setup.wait_for_everyone {
        ctx.link.watch_liveliness(&tx).await?;
    }
    let own_token = keys_token(&ctx, setup.member);
    let _token = match setup.lead {
        Some(lead) => {
            let mut others = everyone(&ctx, args.plants);
            others.remove(&own_token);
            wait_for(&mut ctx, &others, args.start_timeout).await?;
            lead().await?;
            ctx.link.declare_alive(setup.member).await?
        }
        None => {
            let token = ctx.link.declare_alive(setup.member).await?;
            if setup.wait_for_everyone {
                let expected = everyone(&ctx, args.plants);
                wait_for(&mut ctx, &expected, args.start_timeout).await?;
            }
            token
        }
    };
    let realtime = args.clock == Clock::Realtime;
    let epoch = Instant::now();
    let now = || realtime.then(|| epoch.elapsed().as_micros() as u64);
    let keys = ctx.link.keys.clone();
    let link = &ctx.link;
    let member = setup.member;

    let n = now();
    let first = role.start(n);
    tap.call(&mut role, || Call::Start, n, None, Ok(&first));
    link.publish_all(&first).await?;
    if let Some(p) = tap.monitor_payload(role.is_done()) {
        link.publish_monitor(member, p).await;
    }
    let ticking = setup.ticks && realtime;
    let tick_wall = Duration::from_secs_f64(ctx.model.timebase.dt / args.speed);
    let mut next_tick = tokio::time::Instant::now() + tick_wall;
    let mut lateness_ms = Vec::new();
    let own_session = ctx.stop.is_none();
    let mut interrupt = ctx
        .stop
        .take()
        .unwrap_or_else(|| Box::pin(super::shutdown_signal()));
    while !role.is_done() {
        tokio::select! {
            incoming = ctx.rx.recv() => {
                let Some(first) = incoming else { break };
                // Take everything already queued, then let the role act once on it.
                let mut batch = vec![first];
                while let Ok(more) = ctx.rx.try_recv() {
                    batch.push(more);
                }
                for item in batch {
                    let out = match item {
                        Incoming::Payload(channel, bytes) => {
                            let n = now();
                            let (input, result) = match link.receive(channel, &bytes) {
                                Ok(message) => {
                                    let result = role.handle(&message, n);
                                    (Some(message), result)
                                }
                                // Counted by `receive`.
                                Err(why) => (None, Err(why)),
                            };
                            tap.call(
                                &mut role,
                                || Call::Input { channel, payload: bytes.clone() },
                                n,
                                input.as_ref(),
                                result.as_deref(),
                            );
                            match result {
                                Ok(out) => out,
                                Err(why) => {
                                    if input.is_some() {
                                        link.reject(channel, &why);
                                    }
                                    continue;
                                }
                            }
                        }
                        Incoming::Alive(key, up) => {
                            let Some(vehicle) = keys.vehicle_of_token(&key) else {
                                continue;
                            };
                            let (out, call) = if up {
                                (role.peer_back(vehicle), Call::PeerBack { vehicle })
                            } else {
                                (role.peer_lost(vehicle), Call::PeerLost { vehicle })
                            };
                            tap.call(&mut role, || call, None, None, Ok(&out));
                            out
                        }
                    };
                    link.publish_all(&out).await?;
                }
                let out = role.on_idle();
                tap.call(&mut role, || Call::Idle, None, None, Ok(&out));
                link.publish_all(&out).await?;
            }
            _ = tokio::time::sleep_until(next_tick), if ticking => {
                let late = tokio::time::Instant::now().saturating_duration_since(next_tick);
                lateness_ms.push(late.as_secs_f64() * 1000.0);
                let n = now();
                let out = role.on_tick(n);
                tap.call(&mut role, || Call::Tick, n, None, Ok(&out));
                link.publish_all(&out).await?;
                next_tick += tick_wall;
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
        role: role.figures().into(),
        run: Some(RunStamp {
            run_id: args.run_id.clone(),
            scenario_hash: ctx.scenario.hash(),
            mode: args.mode,
            clock: args.clock,
            plants: args.plants,
        }),
    };
    link.finish(&figures, args.figures.as_deref()).await?;
    if own_session {
        super::close(&link.session).await;
    }
    // A secure process that listened was the run's router: say what it refused.
    let refused = crate::secure::denials::count();
    if refused > 0 {
        eprintln!("the router refused {refused} message(s) or connection(s) during the run");
    }
    recorded
}

/// `mergebed plant`.
pub async fn plant(
    args: RoleArgs,
    id: u32,
    vehicles: Option<Vec<VehicleId>>,
) -> Result<(), String> {
    let (prepared, owned) = prepare_plant(&args, id, &vehicles)?;
    let ctx = connect(&args, prepared).await?;
    serve_plant(args, id, owned, ctx).await
}

/// A plant's checks before it joins, and the vehicles it owns.
pub(super) fn prepare_plant(
    args: &RoleArgs,
    id: u32,
    vehicles: &Option<Vec<VehicleId>>,
) -> Result<(Prepared, Vec<Arrival>), String> {
    if id >= args.plants {
        return Err(format!("--id {id} must be below --plants {}", args.plants));
    }
    let prepared = prepare(args, Member::Plant(id))?;
    prepared
        .scenario
        .check_plants(args.plants)
        .map_err(|e| format!("{}: {e}", args.scenario.display()))?;
    let schedule = &prepared.schedule;
    let owned: Vec<Arrival> = match (vehicles, &prepared.secure) {
        (Some(list), _) => {
            for v in list {
                if !schedule.iter().any(|a| a.vehicle == *v) {
                    return Err(format!(
                        "--vehicles: vehicle {v} is not in the scenario (it has {} vehicles)",
                        schedule.len()
                    ));
                }
            }
            schedule
                .iter()
                .filter(|a| list.contains(&a.vehicle))
                .copied()
                .collect()
        }
        // A secure run's set says which plant owns which vehicle (`mergebed certs --owner`).
        (None, Some(secure)) => {
            let mine = secure.policy().owned_by(id);
            schedule
                .iter()
                .filter(|a| mine.contains(&a.vehicle))
                .copied()
                .collect()
        }
        (None, None) => owned_by(schedule, id, args.plants),
    };
    if let Some(secure) = &prepared.secure {
        let mut ids: Vec<VehicleId> = owned.iter().map(|a| a.vehicle).collect();
        ids.sort_unstable();
        let granted = secure.policy().owned_by(id);
        if ids != granted {
            return Err(format!(
                "--vehicles: the certificate set in {} gives plant {id} vehicles {granted:?}",
                secure.dir().display()
            ));
        }
    }
    Ok((prepared, owned))
}

async fn serve_plant(args: RoleArgs, id: u32, owned: Vec<Arrival>, ctx: Ctx) -> Result<(), String> {
    let setup = plant_setup(&ctx, id, &owned, None);
    let plant = Plant::new(
        id,
        ctx.model.clone(),
        args.mode,
        args.clock,
        ctx.scenario.seed,
        owned,
    );
    serve(&args, ctx, plant, setup).await
}

/// How a plant process (simulated or robots) joins its run: it waits for everyone, watches
/// its vehicles' tokens and ticks on the wall clock in realtime.
fn plant_setup(ctx: &Ctx, id: u32, owned: &[Arrival], lead: Option<Lead>) -> Setup {
    let ids: Vec<VehicleId> = owned.iter().map(|a| a.vehicle).collect();
    Setup {
        member: Member::Plant(id),
        inputs: ctx.link.keys.plant_inputs(&ids),
        watch_peers: true,
        wait_for_everyone: true,
        ticks: true,
        vehicles: Some(ids),
        owners: None,
        lead,
    }
}

/// `mergebed robots`: `role` is the plant with robots for bodies; `lead` runs once everyone
/// else is up, before this plant announces itself.
pub(super) async fn serve_robot_plant<R>(
    args: RoleArgs,
    id: u32,
    owned: Vec<Arrival>,
    prepared: Prepared,
    role: R,
    lead: Lead,
) -> Result<(), String>
where
    R: Role,
    R::Figures: Into<RoleFigures>,
{
    let ctx = connect(&args, prepared).await?;
    let setup = plant_setup(&ctx, id, &owned, Some(lead));
    serve(&args, ctx, role, setup).await
}

/// `mergebed coordinator`.
pub async fn coordinator(args: RoleArgs) -> Result<(), String> {
    let prepared = prepare(&args, Member::Coordinator)?;
    let owners = plant_owners(&prepared);
    let ctx = connect(&args, prepared).await?;
    serve_coordinator(args, ctx, owners).await
}

/// Which plant owns which vehicle, when the run fixes it: a secure run's certificate set.
fn plant_owners(prepared: &Prepared) -> Option<BTreeMap<VehicleId, PlantId>> {
    Some(prepared.secure.as_ref()?.policy().plant_owners())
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
    pub async fn run(self, session: zenoh::Session, stop: Stop) -> Result<(), String> {
        match self {
            InLauncher::Coordinator { role: args } => {
                let prepared = prepare(&args, Member::Coordinator)?;
                let owners = plant_owners(&prepared);
                let ctx = attach(&args, prepared, session, Some(stop));
                serve_coordinator(args, ctx, owners).await
            }
            InLauncher::Plant(p) => {
                let (prepared, owned) = prepare_plant(&p.role, p.id, &p.vehicles)?;
                let ctx = attach(&p.role, prepared, session, Some(stop));
                serve_plant(p.role, p.id, owned, ctx).await
            }
        }
    }
}

async fn serve_coordinator(
    args: RoleArgs,
    ctx: Ctx,
    owners: Option<BTreeMap<VehicleId, PlantId>>,
) -> Result<(), String> {
    let roads = ctx.schedule.iter().map(|a| (a.vehicle, a.road)).collect();
    let mut coordinator = Coordinator::new(roads, args.plants, args.clock, args.mode, &ctx.model);
    coordinator.set_owners(owners.clone());
    let setup = Setup {
        member: Member::Coordinator,
        inputs: ctx.link.keys.coordinator_inputs(),
        watch_peers: true,
        wait_for_everyone: false,
        ticks: false,
        vehicles: None,
        owners,
        lead: None,
    };
    serve(&args, ctx, coordinator, setup).await
}

/// `mergebed vehicle`.
pub async fn vehicle(args: RoleArgs, id: VehicleId) -> Result<(), String> {
    let prepared = prepare_vehicle(&args, id)?;
    serve_vehicle(args, id, prepared).await
}

/// A vehicle's checks before it joins: its scenario has it, and in a secure run its own
/// certificate (`vehicle-<id>`) is for this run.
fn prepare_vehicle(args: &RoleArgs, id: VehicleId) -> Result<Prepared, String> {
    let prepared = prepare(args, Member::Vehicle(id))?;
    if !prepared.schedule.iter().any(|a| a.vehicle == id) {
        return Err(format!(
            "--id {id}: the scenario has vehicles 1..={}",
            prepared.schedule.len()
        ));
    }
    Ok(prepared)
}

async fn serve_vehicle(args: RoleArgs, id: VehicleId, prepared: Prepared) -> Result<(), String> {
    let ctx = connect(&args, prepared).await?;
    let vehicle = Vehicle::new(id, args.mode, args.clock, ctx.model.clone());
    let setup = Setup {
        member: Member::Vehicle(id),
        inputs: ctx.link.keys.vehicle_inputs(id),
        watch_peers: false,
        wait_for_everyone: false,
        ticks: false,
        vehicles: None,
        owners: None,
        lead: None,
    };
    serve(&args, ctx, vehicle, setup).await
}

/// What `{id}` in a `mergebed vehicles --record` path becomes.
pub const RECORD_ID: &str = "{id}";

/// `mergebed vehicles`: many vehicle roles in one process. Each is exactly what `mergebed
/// vehicle --id <i>` would be (its own Zenoh session, keys, liveliness token, figures file,
/// recording and, in a secure run, its own certificate), run as one task of this process's
/// runtime through the same [`serve`] loop; only the process (and so a crash or a kill -9) is
/// shared. Every vehicle is checked before any joins; the process ends when all have.
pub async fn vehicles(args: RoleArgs, ids: Vec<VehicleId>) -> Result<(), String> {
    if ids.is_empty() {
        return Err("--ids: no vehicle".into());
    }
    if let Some(path) = &args.record {
        if ids.len() > 1 && !path.to_string_lossy().contains(RECORD_ID) {
            return Err(format!(
                "--record {}: with several vehicles the path must contain {RECORD_ID} (each \
                 vehicle records into its own file, e.g. vehicle-{RECORD_ID}.mcap)",
                path.display()
            ));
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
        Err(failed.join("; "))
    }
}
