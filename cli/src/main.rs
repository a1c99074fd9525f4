//! `mergebed`: the in-process simulator (`sim`, `compare`), the launcher (`run`) and the role
//! processes (`plant`, `coordinator`, `vehicle`).

mod bench;

use clap::{Args, Parser, Subcommand};
use mergebed_common::arrivals;
use mergebed_common::scenario::{Scenario, ScenarioError};
use mergebed_net::args::{self, Modes};
use mergebed_net::launcher::{self, Launch, SecureRun};
use mergebed_net::roles::{self, RoleArgs};
use mergebed_net::secure::{certs, Identity, Policy, SecureError};
use mergebed_net::{threads, NetArgs};
use mergebed_protocol::{Clock, Mode};
use mergebed_record::replay::Rebatch;
use mergebed_run::{margins, output};
use mergebed_sim::bus::{self, SimOptions};
use mergebed_sim::compare;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::str::FromStr;

/// The embedded default scenario: the paper's 5-robot lab experiment.
pub const DEFAULT_SCENARIO: &str = include_str!("../../scenarios/lab-5-robots.toml");

/// What `--help` says of the exit codes (and README.md, "Exit codes").
const EXIT_CODES: &str = "Exit codes: 0 completed; 1 `replay`: the replay decided otherwise \
than the recording; 2 failed (the error is printed); 3 interrupted (Ctrl-C, a signal or \
--timeout: the partial results were written and the report says interrupted)";

/// The exit codes, as [`EXIT_CODES`] says.
mod exit {
    pub const DIFFERS: u8 = 1;
    pub const FAILED: u8 = 2;
    pub const INTERRUPTED: u8 = 3;
}

#[derive(Parser)]
#[command(
    name = "mergebed",
    version,
    about = "Event-triggered CBF merging test bed over Zenoh",
    after_help = EXIT_CODES
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct ScenarioArgs {
    /// Override the scenario's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Override any scenario field, e.g. --set control.alpha=0.4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Output folder (default: runs/<scenario>-<mode>-<clock>-seed<N>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Solve every QP with both the exact solver and clarabel, and report where they disagree
    /// (`qp_verify` in report.json; the same as --set control.verify_qp=true).
    #[arg(long)]
    verify_qp: bool,
    /// The vehicles' controller: ocbf (the paper's, event-triggered or time-driven by --mode),
    /// full-throttle (always u_max: deliberately unsafe, for the shield), idm (the intelligent
    /// driver model on the vehicle's own sensor, no V2I: a human-like baseline) or external (an
    /// outside process answers each decision over Zenoh: `mergebed run` only; see python/); the
    /// same as --set control.kind=KIND.
    #[arg(long, value_name = "KIND")]
    controller: Option<String>,
    /// Pass every command through the braking-aware CBF rows (the closest control that keeps
    /// them); the same as --set control.shield=true.
    #[arg(long)]
    shield: bool,
}

#[derive(Args, Clone)]
struct RecordArgs {
    /// Record the run into this MCAP file: every message as sent, every role's inputs call by
    /// call (for `mergebed replay`) and decoded channels for Foxglove. Default: run.mcap in the
    /// run folder (with --mode both, the mode is added to the file name).
    #[arg(long, value_name = "FILE.mcap")]
    record: Option<PathBuf>,
    /// Do not record the run.
    #[arg(long, conflicts_with = "record")]
    no_record: bool,
}

impl RecordArgs {
    /// Where the run of `mode` is recorded, given its run folder.
    fn path(&self, dir: &Path, modes: Modes, mode: mergebed_protocol::Mode) -> Option<PathBuf> {
        if self.no_record {
            return None;
        }
        match (&self.record, modes) {
            (None, _) => Some(dir.join("run.mcap")),
            (Some(p), Modes::Both) => {
                let stem = p
                    .file_stem()
                    .map_or("run".into(), |s| s.to_string_lossy().into_owned());
                Some(p.with_file_name(format!("{stem}-{}.mcap", mode.name())))
            }
            (Some(p), Modes::One(_)) => Some(p.clone()),
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario in-process on the in-memory bus (the reference simulator).
    Sim(SimArgs),
    /// Run a scenario as real processes over Zenoh (coordinator, plant(s), one process per
    /// vehicle) and collect their figures. No SCENARIO: the embedded 5-robot lab scenario.
    #[command(after_help = EXIT_CODES)]
    Run(RunArgs),
    /// A machine's agent: joins a launcher's network and runs the role processes a launcher
    /// (`mergebed run --hosts NAME`) assigns to this machine, reports their exits and figures
    /// back, and stops them when the run ends or the launcher goes away. It only starts
    /// mergebed roles, from a typed request it checks; it serves one run at a time.
    Host(HostArgs),
    /// Collect over Zenoh the figures of a run whose roles were started by hand (each
    /// publishes its figures at its end) and write its run folder, as `mergebed report` does
    /// from files. Start it before the run ends (before it starts, to be sure).
    Collect(CollectArgs),
    /// Assemble the run folder of a run started by hand (roles started on their own with
    /// --figures DIR, e.g. on several machines) from its processes' figures files, gathered in
    /// one folder: the same report.json, summary and plots as `mergebed run` writes.
    Report(ReportArgs),
    /// Replay a recording: feed each role's recorded inputs to a fresh state machine and check
    /// that it decides the same (prints the first difference; exit code 1 if there is one).
    #[command(after_help = EXIT_CODES)]
    Replay(ReplayArgs),
    /// Make a run's certificate set for `--secure`: a run CA and one certificate and key per
    /// identity (coordinator, plant-<p>, vehicle-<i>, host-<name>, launcher, monitor).
    Certs(CertsArgs),
    /// Run one plant process of a run (it owns --vehicles, or its round-robin share).
    Plant(roles::PlantArgs),
    /// Run a plant whose bodies are ROS 2 robots (motion capture in, drive commands out, over
    /// the robots' own Zenoh network); realtime only. `mergebed run --robots FILE` starts it.
    Robots(mergebed_net::robots::RobotsArgs),
    /// Simulate a robots file's robots on the ROS 2 side (same keys and types as real ones),
    /// for `mergebed robots` to drive: a lab without robots, and CI.
    FakeRobots(mergebed_net::robots::fake::FakeRobotsArgs),
    /// Run the coordinator process of a run.
    Coordinator(CoordinatorArgs),
    /// Run one vehicle's process.
    Vehicle(VehicleArgs),
    /// Run many vehicles in one process (`mergebed run --per-process N` starts these): each
    /// vehicle is still its own Zenoh session, keys, liveliness token, figures file and, in a
    /// secure run, certificate; only the process is shared.
    Vehicles(VehiclesArgs),
    /// Measure speed and scale on this machine: lockstep simulated seconds per wall second
    /// (lab-5 with road.length=60, table1-sparse), realtime crowd.toml at speed 1 (tick
    /// lateness, latency, CPU and memory per vehicle, QP solve times), event-triggered against
    /// time-driven on dense traffic, and `compare` sweeps (wall time, bytes, QP solve time).
    /// Prints a table and writes bench.json (a measurement, not a test: the full bench takes
    /// 25 to 35 minutes).
    Bench(BenchArgs),
    /// Event-triggered against time-driven on the same traffic, printed like Table I.
    Compare(CompareArgs),
}

/// `mergebed host`'s options.
#[derive(Args)]
struct HostArgs {
    /// This machine's name in `run --hosts` (letters, digits, -, _, .).
    #[arg(long, value_parser = args::host_name)]
    name: String,
    /// Where the runs' scenario, figures and keys are kept while they run: a folder of this
    /// user that nobody else can write (default: $XDG_RUNTIME_DIR/mergebed/host-<name>, else
    /// ~/.local/state/mergebed/host-<name>; made mode 0700).
    #[arg(long)]
    work: Option<PathBuf>,
    /// The most processes the agent runs at once; a request for more is refused.
    #[arg(long, default_value_t = mergebed_net::host::DEFAULT_MAX_PROCESSES, value_parser = clap::value_parser!(u32).range(1..))]
    max_processes: u32,
    /// Link lease, s: how long a silent launcher is waited for before its run is stopped.
    #[arg(long, default_value = "1", value_parser = args::seconds)]
    lease: f64,
    /// Join over mutual TLS as `host-<name>` of this certificate set (`mergebed certs
    /// --hosts`), and serve that set's run only. Without it, anyone who reaches the agent
    /// can make it start mergebed processes.
    #[arg(long, value_name = "DIR")]
    secure: Option<PathBuf>,
    #[command(flatten)]
    net: NetArgs,
}

/// `mergebed collect`'s options.
#[derive(Args)]
struct CollectArgs {
    /// The run (the processes' --run-id).
    #[arg(long)]
    run_id: String,
    /// The scenario file the processes ran (with the same --set overrides).
    #[arg(long)]
    scenario: PathBuf,
    /// Give up after this many seconds without the coordinator's figures.
    #[arg(long, default_value = "3600", value_parser = args::seconds)]
    timeout: f64,
    /// Once the coordinator's figures are in (the run is over), how long to wait for the
    /// others', s.
    #[arg(long, default_value = "5", value_parser = args::seconds)]
    grace: f64,
    /// A secure run: collect as `launcher` of this certificate set (the collector does the
    /// launcher's part of a hand-started run: it is the router, and takes the figures).
    #[arg(long, value_name = "DIR")]
    secure: Option<PathBuf>,
    #[command(flatten)]
    args: ScenarioArgs,
    #[command(flatten)]
    net: NetArgs,
}

/// `mergebed report`'s options.
#[derive(Args)]
struct ReportArgs {
    /// The folder holding the figures files (<role>-<id>.json).
    figures: PathBuf,
    /// The scenario file the processes ran (with the same --set overrides).
    #[arg(long)]
    scenario: PathBuf,
    #[command(flatten)]
    args: ScenarioArgs,
}

/// `mergebed replay`'s options.
#[derive(Args)]
struct ReplayArgs {
    /// The recording (run.mcap of a run folder, or a role process's --record file).
    recording: PathBuf,
    /// Only this vehicle's controller (default: every member of the run).
    #[arg(long)]
    vehicle: Option<u32>,
    /// Instead of checking, re-cut each vehicle's recorded inputs into other batches
    /// (each-input, reversed, pairs) and print how many commands it decides then against
    /// the run: realtime decisions should not depend on how the driver batched its inputs.
    #[arg(long, value_parser = args::rebatch)]
    rebatch: Option<Rebatch>,
}

/// `mergebed certs`'s options.
#[derive(Args)]
struct CertsArgs {
    /// The run the set is for (the processes' --run-id).
    #[arg(long)]
    run_id: String,
    /// The folder to write (new or empty).
    #[arg(long)]
    out: PathBuf,
    /// The run's vehicles are 1..=N.
    #[arg(
        long,
        conflicts_with = "scenario",
        required_unless_present = "scenario"
    )]
    vehicles: Option<u32>,
    /// Take the vehicles from this scenario file.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Override scenario fields, as for `run`.
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "scenario")]
    set: Vec<String>,
    /// Number of plant processes (vehicles split round robin, as `run` splits them).
    #[arg(long, default_value = "1", value_parser = args::plants)]
    plants: u32,
    /// Plant P owns exactly these vehicles, e.g. --owner 1=3 for a robot bridge as plant 1
    /// owning vehicle 3 (repeatable); the others go round robin over the other plants.
    #[arg(long = "owner", value_name = "P=LIST", value_parser = args::owner)]
    owner: Vec<(u32, Vec<u32>)>,
    /// Also make host-<name> identities for these machines' agents.
    #[arg(long, value_delimiter = ',')]
    hosts: Vec<String>,
    /// Another name or address clients reach the router by (repeatable); 127.0.0.1,
    /// localhost, ::1 and this machine's host name are always in.
    #[arg(long = "san", value_name = "NAME")]
    san: Vec<String>,
    /// The one identity that serves TLS as the run's router: launcher (`mergebed run
    /// --listen`), coordinator (a hand-started coordinator that listens) or host-<name> (an
    /// agent that listens). No other certificate of the set can serve.
    #[arg(long, default_value = "launcher", value_name = "IDENTITY")]
    router: String,
    /// Validity of the certificates, days.
    #[arg(long, default_value_t = 30)]
    days: u32,
}

/// `mergebed bench`'s options.
#[derive(Args)]
struct BenchArgs {
    /// Only these parts (repeatable): lockstep, realtime, dense, sweep, external. Default: all
    /// but external (which needs --python).
    #[arg(long, value_delimiter = ',', value_parser = bench::Part::from_str)]
    only: Vec<bench::Part>,
    /// Vehicles per process in every run (as `run --per-process`).
    #[arg(long, default_value = "1", value_parser = args::per_process)]
    per_process: u32,
    /// Run the realtime crowd a second time with this many vehicles per process (the
    /// other way of holding hundreds of vehicles on one machine; 1, or the value of
    /// --per-process: only once).
    #[arg(long, default_value = "13", value_parser = args::per_process)]
    crowd_hosted: u32,
    /// Place the processes of every run (as `run --place`), e.g.
    /// --place coordinator=launcher,plant=launcher.
    #[arg(long, value_delimiter = ',', value_parser = args::place)]
    place: Vec<(args::Placed, String)>,
    /// Small settings: checks that the bench runs; the figures mean nothing.
    #[arg(long)]
    quick: bool,
    /// Output folder (default: runs/bench).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Give up on one run after this many wall seconds.
    #[arg(long, default_value = "1200", value_parser = args::seconds)]
    timeout: f64,
    /// The Python for `--only external`, with python/requirements.txt installed (the e2e tests
    /// make one under target/python-venv-*).
    #[arg(long, default_value = "python3")]
    python: PathBuf,
    /// Run every part this many times and print each figure's median and spread (repeated.md,
    /// repeated.json beside each run's folder run-<i>).
    #[arg(long, default_value = "1", value_parser = clap::value_parser!(u32).range(1..=20))]
    repeat: u32,
    /// Another mergebed binary (e.g. a build from before a change) to run every part with as
    /// well, in turns with this one: each figure is printed with the baseline's median and the
    /// ratio of the two (repeated.md, repeated.json; the baseline's runs in baseline-<i>/).
    #[arg(long, value_name = "MERGEBED")]
    baseline: Option<PathBuf>,
}

/// `mergebed coordinator`'s options.
#[derive(Args)]
struct CoordinatorArgs {
    #[command(flatten)]
    role: RoleArgs,
}

/// `mergebed vehicle`'s options.
#[derive(Args)]
struct VehicleArgs {
    /// The vehicle (its arrival number, from 1).
    #[arg(long)]
    id: u32,
    #[command(flatten)]
    role: RoleArgs,
}

/// `mergebed vehicles`'s options.
#[derive(Args)]
struct VehiclesArgs {
    /// The vehicles, e.g. --ids 1-50 or --ids 1,3,7-9.
    #[arg(long, value_parser = args::ids)]
    ids: ::std::vec::Vec<u32>,
    /// With --record, the path must contain {id}: each vehicle records into its own file.
    #[command(flatten)]
    role: RoleArgs,
}

/// `mergebed sim`'s options.
#[derive(Args)]
struct SimArgs {
    /// Scenario file (TOML).
    scenario: PathBuf,
    /// event, time or both.
    #[arg(long, default_value = "event", value_parser = Modes::from_str)]
    mode: Modes,
    /// Split the vehicles over this many plants (round robin); the report must not change.
    #[arg(long, default_value = "1", value_parser = args::plants)]
    plants: u32,
    #[command(flatten)]
    common: ScenarioArgs,
    #[command(flatten)]
    record: RecordArgs,
}

/// `mergebed compare`'s options.
#[derive(Args)]
struct CompareArgs {
    /// Scenario file (TOML).
    scenario: PathBuf,
    /// Sweep alpha over these values, e.g. --alpha 0.1,0.25,0.4,0.5 (the sweep of
    /// control.alpha).
    #[arg(long, value_delimiter = ',', conflicts_with = "sweep")]
    alpha: Vec<f64>,
    /// Sweep any scenario field, e.g. --sweep event.s.v=0.25,0.5,1.0.
    #[arg(long, value_name = "KEY=V1,V2,...", value_parser = compare::Sweep::from_str)]
    sweep: Option<compare::Sweep>,
    /// A row per controller instead of event against time: ocbf-event, ocbf-time,
    /// full-throttle, idm, each optionally with +shield, e.g. --controllers
    /// ocbf-event,ocbf-time,idm,full-throttle+shield.
    #[arg(
        long,
        value_delimiter = ',',
        value_parser = mergebed_sim::controllers::ControllerSpec::from_str,
        conflicts_with_all = ["alpha", "sweep"]
    )]
    controllers: Vec<mergebed_sim::controllers::ControllerSpec>,
    /// Also write each run's per-sample rows, QP trace and plots (samples.csv,
    /// qp_trace.jsonl, plots/: tens of MB per run); without it each run keeps its report,
    /// summary, vehicles.csv and events.csv.
    #[arg(long)]
    trace: bool,
    #[command(flatten)]
    common: ScenarioArgs,
}

/// `mergebed run`'s options.
#[derive(Args)]
struct RunArgs {
    /// Scenario file (TOML); the embedded default when absent.
    scenario: Option<PathBuf>,
    /// event, time or both.
    #[arg(long, default_value = "event", value_parser = Modes::from_str)]
    mode: Modes,
    /// lockstep or realtime (default: lockstep; realtime with --robots).
    #[arg(long, value_parser = args::process_clock)]
    clock: Option<Clock>,
    /// Realtime pacing: simulated seconds per wall second.
    #[arg(long, default_value = "1", value_parser = args::speed)]
    speed: f64,
    /// Number of plant processes (vehicles split round robin).
    #[arg(long, default_value = "1", value_parser = args::plants)]
    plants: u32,
    /// Stop (and write what was measured) after this many wall seconds.
    #[arg(long, default_value = "1800", value_parser = args::seconds)]
    timeout: f64,
    /// Vehicles per process: 1 (the default) gives each vehicle its own process; N > 1
    /// hosts N vehicle roles per process (`mergebed vehicles`), each still its own Zenoh
    /// session and identity. See README: isolation against memory and start-up.
    #[arg(long, default_value = "1", value_parser = args::per_process)]
    per_process: u32,
    /// Serve a live Foxglove view (WebSocket) on ADDR while the run goes (default
    /// 127.0.0.1:8765; see README).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    foxglove: Option<std::net::SocketAddr>,
    /// A secure run: mutual TLS on every link and the run's access rules on the router.
    /// `--secure` alone makes a fresh certificate set in the run folder (`certs/`);
    /// `--secure=DIR` uses a set made by `mergebed certs` (and its run id).
    #[arg(long, value_name = "DIR", num_args = 0..=1, require_equals = true)]
    secure: Option<Option<PathBuf>>,
    /// Spread the vehicle processes over these machines' agents (`mergebed host --name`),
    /// round robin; waits for them (see --hosts-timeout). Needs --listen on an address
    /// they reach.
    #[arg(long, value_delimiter = ',', value_parser = args::host_name)]
    hosts: Vec<String>,
    /// Put processes somewhere, e.g. --place plant=b,coordinator=a,vehicle-3=b (ROLE:
    /// coordinator, plant, plant-P, vehicle-I; HOST: one of --hosts, or `local` for a
    /// process on this machine). `coordinator=launcher` and `plant=launcher` run those roles
    /// inside the launcher's own process, on its router session: their messages cross one
    /// socket instead of two, none between them (lockstep runs about 2.5 times as fast with
    /// both), but they are no longer processes of their own.
    #[arg(long, value_delimiter = ',', value_parser = args::place)]
    place: Vec<(args::Placed, String)>,
    /// How long to wait for the --hosts agents, s.
    #[arg(long, default_value = "30", value_parser = args::seconds)]
    hosts_timeout: f64,
    /// Real robots for some vehicles: a robot plant (`mergebed robots --config FILE`) runs
    /// beside the simulated plant(s) and owns the file's vehicles; realtime only (README,
    /// "Real robots"). `mergebed fake-robots --config FILE` stands in for the robots.
    #[arg(long, value_name = "FILE")]
    robots: Option<PathBuf>,
    /// Leave these vehicles (e.g. 3,4) to a plant the launcher does not start (a bridge
    /// you wrote): one more plant, numbered after the simulated ones; the launcher prints
    /// its command line and the run starts once it joins (repeatable).
    #[arg(long = "external-plant", value_name = "IDS", value_parser = args::ids)]
    external_plant: Vec<Vec<u32>>,
    #[command(flatten)]
    common: ScenarioArgs,
    #[command(flatten)]
    record: RecordArgs,
    #[command(flatten)]
    net: NetArgs,
}

/// A user-facing error, exit code [`exit::FAILED`]: printed as `error[CODE]: message` when its
/// kind has a stable code (docs/errors.md), else as `error: message`.
struct Fail {
    code: Option<String>,
    message: String,
}

impl Fail {
    fn new(message: impl std::fmt::Display) -> Fail {
        Fail {
            code: None,
            message: message.to_string(),
        }
    }

    /// A scenario error from `origin` (a file, the embedded default), with its code.
    fn scenario(origin: impl std::fmt::Display, e: ScenarioError) -> Fail {
        mergebed_net::Error::scenario(origin, e).into()
    }
}

impl std::fmt::Display for Fail {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.code {
            Some(code) => write!(f, "error[{code}]: {}", self.message),
            None => write!(f, "error: {}", self.message),
        }
    }
}

impl From<String> for Fail {
    fn from(message: String) -> Fail {
        Fail::new(message)
    }
}

impl From<std::io::Error> for Fail {
    fn from(e: std::io::Error) -> Fail {
        Fail::new(e)
    }
}

impl From<serde_json::Error> for Fail {
    fn from(e: serde_json::Error) -> Fail {
        Fail::new(e)
    }
}

impl From<mergebed_net::Error> for Fail {
    fn from(e: mergebed_net::Error) -> Fail {
        Fail {
            code: e.code(),
            message: e.to_string(),
        }
    }
}

impl From<mergebed_net::secure::SecureError> for Fail {
    fn from(e: mergebed_net::secure::SecureError) -> Fail {
        mergebed_net::Error::from(e).into()
    }
}

fn load_scenario(path: Option<&Path>, args: &ScenarioArgs) -> Result<Scenario, Fail> {
    let (text, origin) = match path {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| {
                Fail::new(format!("cannot read scenario file {}: {e}", p.display()))
            })?,
            p.display().to_string(),
        ),
        None => (
            DEFAULT_SCENARIO.to_string(),
            "embedded default (lab-5-robots)".to_string(),
        ),
    };
    let mut overrides = args.set.clone();
    if let Some(seed) = args.seed {
        overrides.push(format!("seed={seed}"));
    }
    if args.verify_qp {
        overrides.push("control.verify_qp=true".into());
    }
    if let Some(kind) = &args.controller {
        overrides.push(format!("control.kind={kind}"));
    }
    if args.shield {
        overrides.push("control.shield=true".into());
    }
    Scenario::from_toml(&text)
        .and_then(|s| s.with_overrides(&overrides))
        .map_err(|e| Fail::scenario(&origin, e))
}

fn default_out(s: &Scenario, what: &str) -> PathBuf {
    PathBuf::from("runs").join(format!("{}-{what}-seed{}", s.name, s.seed))
}

fn sim(a: &SimArgs) -> Result<(), Fail> {
    let (path, mode, plants) = (a.scenario.as_path(), a.mode, a.plants);
    let (args, record) = (&a.common, &a.record);
    let scenario = load_scenario(Some(path), args)?;
    scenario
        .check_plants(plants)
        .map_err(|e| Fail::scenario(path.display(), e))?;
    for m in mode.list() {
        scenario
            .check_mode(m)
            .map_err(|e| Fail::scenario(path.display(), e))?;
    }
    scenario
        .check_clock(Clock::Sim)
        .map_err(|e| Fail::scenario(path.display(), e))?;
    let base = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(&scenario, "sim"));
    for m in mode.list() {
        let mut opts = SimOptions::new(m);
        opts.plants = plants;
        opts.progress = true;
        let dir = if mode == Modes::Both {
            base.join(m.name())
        } else {
            base.clone()
        };
        let data = match record.path(&dir, mode, m) {
            Some(file) => {
                let data = bus::run_recorded(&scenario, &opts, &file).map_err(Fail::new)?;
                println!("recording: {}", file.display());
                data
            }
            None => bus::run(&scenario, &opts),
        };
        output::write_run(&dir, &data)?;
        println!("{}", output::run_summary(&data.report));
        println!("run folder: {}", dir.display());
    }
    Ok(())
}

fn compare_cmd(a: CompareArgs) -> Result<(), Fail> {
    let CompareArgs {
        scenario,
        alpha: alphas,
        sweep,
        controllers,
        trace,
        common: args,
    } = a;
    let (path, alphas, args) = (scenario.as_path(), alphas.as_slice(), &args);
    let scenario = load_scenario(Some(path), args)?;
    scenario
        .check_clock(Clock::Sim)
        .map_err(|e| Fail::scenario(path.display(), e))?;
    if !controllers.is_empty() {
        return compare_controllers(path, &scenario, &controllers, trace, args);
    }
    // Event against time: the controller must run in both.
    for m in [Mode::Event, Mode::Time] {
        scenario.check_mode(m).map_err(|e| {
            let mut fail = Fail::scenario(path.display(), e);
            fail.message += " (or compare controllers with --controllers)";
            fail
        })?;
    }
    let sweep = sweep.or_else(|| {
        (!alphas.is_empty()).then(|| compare::Sweep {
            key: "control.alpha".into(),
            values: alphas.iter().map(|a| a.to_string()).collect(),
        })
    });
    let scenarios = compare::scenarios_for(&scenario, sweep.as_ref()).map_err(|e| {
        let flag = if alphas.is_empty() {
            "--sweep"
        } else {
            "--alpha"
        };
        Fail::scenario(format!("{}: {flag}", path.display()), e)
    })?;
    let key = sweep.as_ref().map_or("run", |s| s.key.as_str());
    let base = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(&scenario, "compare"));
    let started = std::time::Instant::now();
    eprintln!(
        "running {} simulations ({} point(s) x 2 modes)...",
        scenarios.len() * 2,
        scenarios.len()
    );
    let pairs = compare::run(&scenarios, trace);
    let wall = started.elapsed().as_secs_f64();
    let mut fig5 = Vec::new();
    for p in &pairs {
        // alpha-0.1, event.s.v-0.5, or the base folder when nothing is swept.
        let dir = match &sweep {
            None => base.clone(),
            Some(sw) => {
                let name = sw.key.rsplit('.').next().unwrap_or(&sw.key);
                let name = if sw.key == "control.alpha" {
                    "alpha"
                } else {
                    name
                };
                base.join(format!("{name}-{}", p.value))
            }
        };
        for (name, data) in [("event", &p.event), ("time", &p.time)] {
            if trace {
                output::write_run(&dir.join(name), data)?;
            } else {
                output::write_run_brief(&dir.join(name), data)?;
            }
        }
        if let Some((svg, text)) = margins::figure5(&p.event.report.params, &p.event, &p.time) {
            std::fs::write(dir.join("merge_margin.svg"), svg)?;
            fig5.push(format!("- {key} {}: {text}", p.value));
        }
    }
    if let Some(sw) = &sweep {
        for (name, svg) in compare::sweep_plots(&sw.key, &pairs) {
            std::fs::write(base.join(name), svg)?;
        }
    }
    let mut table = compare::table(key, &pairs);
    if !fig5.is_empty() {
        table.push_str("\n## The tightest merge, true and as the lab would have measured it\n\n");
        table.push_str(&fig5.join("\n"));
        table.push('\n');
    }
    std::fs::create_dir_all(&base)?;
    std::fs::write(base.join("summary.md"), &table)?;
    let ratios = serde_json::to_string_pretty(&compare::ratios(key, &pairs))?;
    std::fs::write(base.join("ratios.json"), ratios + "\n")?;
    println!("{table}");
    println!("run folder: {} ({wall:.1} s wall)", base.display());
    Ok(())
}

/// `compare --controllers`: a run per controller on the scenario's traffic, a folder each, and
/// the table.
fn compare_controllers(
    path: &Path,
    scenario: &Scenario,
    specs: &[mergebed_sim::controllers::ControllerSpec],
    trace: bool,
    args: &ScenarioArgs,
) -> Result<(), Fail> {
    use mergebed_sim::controllers;
    let base = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(scenario, "controllers"));
    let started = std::time::Instant::now();
    eprintln!(
        "running {} simulations (one per controller)...",
        specs.len()
    );
    let runs = controllers::run(scenario, specs, trace)
        .map_err(|e| Fail::scenario(format!("{}: --controllers", path.display()), e))?;
    let wall = started.elapsed().as_secs_f64();
    for (c, data) in specs.iter().zip(&runs) {
        let dir = base.join(c.folder());
        if trace {
            output::write_run(&dir, data)?;
        } else {
            output::write_run_brief(&dir, data)?;
        }
    }
    let table = controllers::table(specs, &runs);
    std::fs::create_dir_all(&base)?;
    std::fs::write(base.join("summary.md"), &table)?;
    println!("{table}");
    println!("run folder: {} ({wall:.1} s wall)", base.display());
    Ok(())
}

fn runtime() -> Result<tokio::runtime::Runtime, Fail> {
    // Zenoh needs the multi-threaded runtime.
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Fail::new(format!("cannot start the async runtime: {e}")))
}

#[allow(clippy::too_many_arguments)]
/// `mergebed run`: [`ExitCode::SUCCESS`] when every run completed, [`exit::INTERRUPTED`] when
/// one was interrupted (its partial results written; the runs after it are not started).
fn run_cmd(a: RunArgs) -> Result<ExitCode, Fail> {
    let RunArgs {
        scenario,
        mode,
        clock,
        speed,
        plants,
        timeout,
        per_process,
        foxglove,
        secure,
        hosts,
        place,
        hosts_timeout,
        robots,
        external_plant,
        common: args,
        record,
        net,
    } = a;
    let path = scenario.as_deref();
    let secure = secure.map(|d| d.map_or(SecureRun::Fresh, SecureRun::Set));
    let hosts = &HostsArgs {
        hosts,
        place,
        timeout: hosts_timeout,
    };
    let outside = &OutsideArgs {
        robots,
        external: external_plant,
    };
    let (args, record, net) = (&args, &record, &net);
    if let Some(p) = path {
        if p.join(certs::MANIFEST).exists() {
            return Err(Fail::new(format!(
                "{} is a certificate set, not a scenario: write --secure={}",
                p.display(),
                p.display()
            )));
        }
    }
    let clock = clock.unwrap_or(if outside.robots.is_some() {
        Clock::Realtime
    } else {
        Clock::Lockstep
    });
    let outside_plants = outside.plants()?;
    let mut scenario = load_scenario(path, args)?;
    if outside.robots.is_some()
        && scenario.control.shield.is_none()
        && !scenario.control.kind.senses()
    {
        // Robots are bodies that can be hurt: the shield guards whatever controller drives them.
        scenario = scenario
            .with_overrides(&["control.shield=true".to_string()])
            .map_err(|e| Fail::scenario("--robots", e))?;
        eprintln!(
            "robots: the shield is on (the default with --robots; --set control.shield=false \
             turns it off)"
        );
    }
    // Robots (or outside plants) for every vehicle: nothing is left to simulate.
    let outside_vehicles: std::collections::BTreeSet<u32> = outside_plants
        .iter()
        .flat_map(|o| o.vehicles.iter().copied())
        .collect();
    let plants = if arrivals::schedule(&scenario)
        .iter()
        .all(|a| outside_vehicles.contains(&a.vehicle))
    {
        0
    } else {
        plants
    };
    let origin = path.map_or("embedded default".into(), |p| p.display().to_string());
    scenario
        .check_plants(plants.max(1))
        .map_err(|e| Fail::scenario(&origin, e))?;
    for m in mode.list() {
        scenario
            .check_mode(m)
            .map_err(|e| Fail::scenario(&origin, e))?;
    }
    let base = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(&scenario, &format!("run-{clock}")));
    let rt = runtime()?;
    for m in mode.list() {
        let out = if mode == Modes::Both {
            base.join(m.name())
        } else {
            base.clone()
        };
        let launch = Launch {
            scenario: scenario.clone(),
            mode: m,
            clock,
            speed,
            plants,
            record: record.path(&out, mode, m),
            out,
            net: net.clone(),
            timeout,
            per_process,
            quiet: false,
            foxglove,
            secure: secure.clone(),
            hosts: hosts.hosts.clone(),
            place: hosts.place.clone(),
            hosts_timeout: hosts.timeout,
            outside: outside_plants.clone(),
        };
        let done = rt.block_on(launcher::launch(&launch)).map_err(Fail::from)?;
        println!("{}", output::run_summary(&done.data.report));
        println!("run folder: {}", done.dir.display());
        if let Some(file) = &launch.record {
            println!("recording: {}", file.display());
        }
        if done.interrupted {
            eprintln!("the run was interrupted; partial figures were written");
            return Ok(ExitCode::from(exit::INTERRUPTED));
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `run --robots`, `--external-plant`.
struct OutsideArgs {
    robots: Option<PathBuf>,
    external: Vec<Vec<u32>>,
}

impl OutsideArgs {
    /// The plants beside the simulated ones: the robots' first, then each external one.
    fn plants(&self) -> Result<Vec<launcher::OutsidePlant>, Fail> {
        let mut out = Vec::new();
        if let Some(path) = &self.robots {
            let text = std::fs::read_to_string(path)
                .map_err(|e| Fail::new(format!("--robots: cannot read {}: {e}", path.display())))?;
            let file = mergebed_robots::config::RobotsFile::from_toml(&text)
                .map_err(|e| Fail::new(format!("--robots {}: {e}", path.display())))?;
            out.push(launcher::OutsidePlant {
                vehicles: file.vehicles(),
                robots: Some(path.clone()),
            });
        }
        for list in &self.external {
            out.push(launcher::OutsidePlant {
                vehicles: list.clone(),
                robots: None,
            });
        }
        Ok(out)
    }
}

/// `run --hosts`, `--place`, `--hosts-timeout`.
struct HostsArgs {
    hosts: Vec<String>,
    place: Vec<(args::Placed, String)>,
    timeout: f64,
}

fn host_cmd(h: HostArgs) -> Result<(), Fail> {
    let work = match h.work {
        Some(w) => w,
        None => mergebed_net::workdir::default_work(&h.name)
            .map_err(mergebed_net::Error::UnsafeFolder)?,
    };
    let args = mergebed_net::host::HostArgs {
        name: h.name,
        net: h.net,
        work,
        max_processes: h.max_processes as usize,
        lease_s: h.lease,
        secure: h.secure,
    };
    let rt = runtime()?;
    let done = rt.block_on(mergebed_net::host::agent(args));
    // An agent stopped while still joining leaves zenoh's open running on its thread: the
    // process does not wait for it.
    rt.shutdown_background();
    done.map_err(Fail::from)
}

fn collect_cmd(c: &CollectArgs) -> Result<(), Fail> {
    let (run_id, args, net) = (c.run_id.as_str(), &c.args, &c.net);
    mergebed_protocol::names::check_run_id(run_id)
        .map_err(|e| Fail::new(format!("--run-id: {e}")))?;
    let scenario = load_scenario(Some(&c.scenario), args)?;
    let secure = match &c.secure {
        Some(dir) => {
            let s = mergebed_net::secure::Secure::load(dir, Identity::Launcher)
                .map_err(|e| e.context(format!("--secure {}", dir.display())))?;
            if s.policy().run_id() != run_id {
                return Err(SecureError::WrongRun(format!(
                    "--secure {}: the set is for run {}, not {run_id}",
                    dir.display(),
                    s.policy().run_id()
                ))
                .into());
            }
            Some(s)
        }
        None => None,
    };
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!("{}-collect-{run_id}", scenario.name))
    });
    let figures = out.join("figures");
    let wait = mergebed_net::collect::Wait {
        timeout: std::time::Duration::from_secs_f64(c.timeout),
        grace: std::time::Duration::from_secs_f64(c.grace),
    };
    let g = runtime()?.block_on(mergebed_net::collect::over_zenoh(
        net,
        secure.as_ref(),
        run_id,
        &scenario,
        &figures,
        &wait,
    ))?;
    write_gathered(
        &out,
        &g,
        &format!("collected over Zenoh into {}", figures.display()),
    )
}

fn report_cmd(figures: &Path, path: &Path, args: &ScenarioArgs) -> Result<(), Fail> {
    let scenario = load_scenario(Some(path), args)?;
    let g = mergebed_net::collect::from_figures(figures, &scenario).map_err(Fail::new)?;
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("runs").join(format!("{}-report-{}", scenario.name, g.run.run_id))
    });
    write_gathered(&out, &g, &format!("assembled from {}", figures.display()))
}

/// Writes the run folder of a run gathered from its processes' figures (`collect`, `report`):
/// its warnings, the folder, the summary; `how` says where the figures came from.
fn write_gathered(out: &Path, g: &mergebed_net::collect::Gathered, how: &str) -> Result<(), Fail> {
    for w in &g.warnings {
        eprintln!("{w}");
    }
    output::write_run(out, &g.data)?;
    println!(
        "run {}: {} mode, {} clock, {how}",
        g.run.run_id,
        g.run.mode.name(),
        g.run.clock.name(),
    );
    println!("{}", output::run_summary(&g.data.report));
    println!("run folder: {}", out.display());
    Ok(())
}

fn rebatch(path: &Path, how: Rebatch) -> Result<(), Fail> {
    let d = mergebed_record::replay::rebatch(path, how).map_err(Fail::new)?;
    println!("commands decided per vehicle, as recorded / re-cut ({how:?}):");
    for x in &d {
        println!("  vehicle {}: {} / {}", x.vehicle, x.recorded, x.rebatched);
    }
    let (a, b): (usize, usize) = d
        .iter()
        .fold((0, 0), |(a, b), x| (a + x.recorded, b + x.rebatched));
    println!("  total: {a} / {b}");
    Ok(())
}

fn replay(path: &Path, vehicle: Option<u32>) -> Result<ExitCode, Fail> {
    let r = mergebed_record::replay::replay(path, vehicle).map_err(Fail::new)?;
    print!("{}", r.text());
    Ok(if r.differs() {
        ExitCode::from(exit::DIFFERS)
    } else {
        ExitCode::SUCCESS
    })
}

fn certs_cmd(args: &CertsArgs) -> Result<(), Fail> {
    let ids: Vec<u32> = match (args.vehicles, &args.scenario) {
        (Some(n), _) => (1..=n).collect(),
        (None, Some(path)) => {
            let scenario_args = ScenarioArgs {
                seed: None,
                set: args.set.clone(),
                out: None,
                verify_qp: false,
                controller: None,
                shield: false,
            };
            let s = load_scenario(Some(path), &scenario_args)?;
            arrivals::schedule(&s).iter().map(|a| a.vehicle).collect()
        }
        (None, None) => return Err(Fail::new("give --vehicles N or --scenario FILE")),
    };
    if ids.is_empty() {
        return Err(Fail::new("the run has no vehicle"));
    }
    let policy = Policy::split(&args.run_id, &ids, args.plants, &args.owner, &args.hosts)?;
    let router = Identity::parse(&args.router).map_err(|e| Fail::new(format!("--router: {e}")))?;
    let mut names = certs::default_router_names();
    for n in &args.san {
        if !names.contains(n) {
            names.push(n.clone());
        }
    }
    let m = certs::issue(&policy, &router, &names, args.days, &args.out)?;
    println!(
        "certificate set for run {} in {}: {} identities, valid until {}",
        m.run_id,
        args.out.display(),
        m.identities.len(),
        m.not_after
    );
    println!(
        "router: {} (the only certificate that can serve TLS), reached as {}",
        m.router,
        m.router_names.join(", ")
    );
    for (p, list) in m.plants.iter().enumerate() {
        println!("plant-{p} owns vehicles {list:?}");
    }
    Ok(())
}

/// Runs a role process's task: on zenoh's own thread when [`threads::role_on_zenoh`] says so,
/// else on mergebed's runtime.
fn role(
    on_zenoh: bool,
    f: impl std::future::Future<Output = Result<(), mergebed_net::Error>> + Send + 'static,
) -> Result<(), Fail> {
    let rt = runtime()?;
    let f = rt.block_on(async move {
        match threads::role_on_zenoh(on_zenoh) {
            Some(zenoh) => zenoh.spawn(f).await.unwrap_or_else(|e| {
                Err(mergebed_net::Error::Other(format!(
                    "the role's task failed: {e}"
                )))
            }),
            None => f.await,
        }
    });
    f.map_err(Fail::from)
}

/// How the command's process uses zenoh, if it opens sessions (see [`threads`]).
fn zenoh_use(command: &Command) -> Option<threads::Use> {
    match command {
        Command::Run(_) => Some(threads::Use::Router),
        Command::Host(HostArgs { net, .. }) | Command::Collect(CollectArgs { net, .. }) => {
            Some(net.threads())
        }
        Command::Plant(p) => Some(p.role.net.threads()),
        // Two sessions (the run's, the robots'): zenoh's threads as a router's.
        Command::Robots(_) | Command::FakeRobots(_) => Some(threads::Use::Router),
        Command::Coordinator(CoordinatorArgs { role })
        | Command::Vehicle(VehicleArgs { role, .. })
        | Command::Vehicles(VehiclesArgs { role, .. }) => Some(role.net.threads()),
        Command::Sim(_)
        | Command::Bench(_)
        | Command::Compare(_)
        | Command::Report(_)
        | Command::Replay(_)
        | Command::Certs(_) => None,
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let zenoh = zenoh_use(&cli.command);
    if let Some(how) = zenoh {
        threads::configure(how);
    }
    // A client process: all of zenoh's work is on one thread, which the role's task may share.
    let client = zenoh == Some(threads::Use::Client);
    let result = match cli.command {
        Command::Run(a) => match run_cmd(a) {
            Ok(code) => return code,
            Err(e) => Err(e),
        },
        Command::Bench(BenchArgs {
            only,
            per_process,
            crowd_hosted,
            place,
            quick,
            out,
            timeout,
            python,
            repeat,
            baseline,
        }) => {
            let parts = if only.is_empty() {
                bench::Part::ALL.to_vec()
            } else {
                only
            };
            let place: Vec<String> = place
                .iter()
                .map(|(what, host)| args::place_text(what, host))
                .collect();
            std::env::current_exe()
                .map_err(|e| Fail::new(format!("cannot find the mergebed binary: {e}")))
                .and_then(|exe| {
                    let b = bench::Bench {
                        parts,
                        per_process,
                        crowd_hosted,
                        place,
                        quick,
                        out: out.unwrap_or_else(bench::default_out),
                        timeout,
                        python,
                        exe,
                        baseline,
                    };
                    bench::run_repeated(&b, repeat)
                        .map(|_| ())
                        .map_err(Fail::new)
                })
        }
        Command::Report(ReportArgs {
            figures,
            scenario,
            args,
        }) => report_cmd(&figures, &scenario, &args),
        Command::Replay(ReplayArgs {
            recording,
            vehicle: _,
            rebatch: Some(how),
        }) => rebatch(&recording, how),
        Command::Replay(ReplayArgs {
            recording, vehicle, ..
        }) => match replay(&recording, vehicle) {
            Ok(code) => return code,
            Err(e) => Err(e),
        },
        Command::Plant(p) => {
            // A realtime plant keeps a thread of its own (threads::role_on_zenoh): it publishes
            // every measurement of its vehicles at 30 Hz. A lockstep plant publishes one
            // `Instant` per instant, each waiting for the last, so it shares zenoh's thread.
            let on_zenoh = client && p.role.clock.is_lockstep();
            role(on_zenoh, roles::plant(p.role, p.id, p.vehicles))
        }
        Command::Robots(r) => role(false, mergebed_net::robots::robots(r)),
        Command::FakeRobots(f) => role(false, async move {
            Ok(mergebed_net::robots::fake::fake_robots(f).await?)
        }),
        Command::Certs(args) => certs_cmd(&args),
        Command::Host(h) => host_cmd(h),
        Command::Collect(c) => collect_cmd(&c),
        Command::Coordinator(CoordinatorArgs { role: r }) => {
            // In realtime the coordinator forwards reports as they come, for 100 vehicles and
            // more: like a realtime plant, it keeps a thread of its own.
            let on_zenoh = client && r.clock.is_lockstep();
            role(on_zenoh, roles::coordinator(r))
        }
        Command::Vehicle(VehicleArgs { id, role: r }) => role(client, roles::vehicle(r, id)),
        Command::Vehicles(VehiclesArgs { ids, role: r }) => role(client, roles::vehicles(r, ids)),
        Command::Sim(a) => sim(&a),
        Command::Compare(a) => compare_cmd(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(fail) => {
            eprintln!("{fail}");
            ExitCode::from(exit::FAILED)
        }
    }
}
