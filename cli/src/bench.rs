//! `mergebed bench`: the scale and speed figures, measured on this machine. A
//! measuring tool, not a test: it starts `mergebed run` as a child process per case (so every
//! figure includes start-up, the router and every process of a run, as a user sees it), reads
//! the run's report and figures, and samples CPU time and peak RSS of the run's processes from
//! `/proc` while it goes.
//!
//! Parts (`--only`):
//! - `lockstep`: simulated seconds per wall second on lab-5 with road.length = 60 and on
//!   table1-sparse (102 processes).
//! - `realtime`: crowd.toml at speed 1: vehicles in the zone, tick lateness, latency measurement
//!   -> command, QP solve times, CPU and memory per vehicle; once as `--per-process` says (one
//!   process per vehicle by default) and once hosted (`--crowd-hosted`, 13 vehicles per process
//!   by default: ten processes for 130 vehicles), the two ways one machine holds many vehicles. On a
//!   2-core machine the two differ most in the latency (docs/benchmarks.md).
//! - `dense`: the dense slice (table1-sparse, 40 vehicles, 0.5 veh/s per road, 1.5 s headway,
//!   100 m exit) event-triggered against time-driven, in lockstep and in realtime; and lab-5
//!   realtime event-triggered QPs against lockstep's.
//! - `sweep`: `mergebed compare` of table1-paper over 4 and over 20 alphas as child processes:
//!   wall time, bytes written, and the QP solve time in those runs.
//! - `external` (only when asked for: it needs Python with python/requirements.txt, `--python`):
//!   lockstep lab-5, time-driven, with the Python OCBF of python/examples/ocbf_time.py serving
//!   every vehicle over loopback, against the same run with mergebed's own controller: the
//!   query round trip p50 and p99 and simulated seconds per wall second.

use mergebed_common::metrics::percentile;
use mergebed_common::report::Report;
use mergebed_common::scenario::Scenario;
use mergebed_net::launcher::read_figures;
use mergebed_run::figures::ProcessFigures;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::str::FromStr;
use std::time::{Duration, Instant};

const LAB5: &str = include_str!("../../scenarios/lab-5-robots.toml");
const TABLE1: &str = include_str!("../../scenarios/table1-sparse.toml");
const CROWD: &str = include_str!("../../scenarios/crowd.toml");
const PAPER: &str = include_str!("../../scenarios/table1-paper.toml");

/// The dense slice: event-triggered against time-driven on table1-sparse.
const DENSE: [&str; 5] = [
    "arrivals.poisson.count=40",
    "arrivals.poisson.rate_main=0.5",
    "arrivals.poisson.rate_merge=0.5",
    "arrivals.poisson.min_headway=1.5",
    "road.exit_length=100",
];

/// One part of the bench.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Lockstep,
    Realtime,
    Dense,
    Sweep,
    External,
}

impl Part {
    pub const ALL: [Part; 4] = [Part::Lockstep, Part::Realtime, Part::Dense, Part::Sweep];

    /// Its name on the command line (`--only`) and as a folder (`--baseline`'s runs).
    pub fn name(self) -> &'static str {
        match self {
            Part::Lockstep => "lockstep",
            Part::Realtime => "realtime",
            Part::Dense => "dense",
            Part::Sweep => "sweep",
            Part::External => "external",
        }
    }
}

impl FromStr for Part {
    type Err = String;
    fn from_str(s: &str) -> Result<Part, String> {
        let mut every = Part::ALL.into_iter().chain([Part::External]);
        match every.find(|p| p.name() == s) {
            Some(p) => Ok(p),
            None => Err(format!(
                "unknown bench part `{s}`: use lockstep, realtime, dense, sweep or external"
            )),
        }
    }
}

/// What to bench.
#[derive(Debug, Clone)]
pub struct Bench {
    pub parts: Vec<Part>,
    pub per_process: u32,
    /// Also run the realtime crowd with this many vehicles per process (not when it is 1 or
    /// equals `per_process`: that run is the first one).
    pub crowd_hosted: u32,
    /// Every run's `--place` items, e.g. `coordinator=launcher`.
    pub place: Vec<String>,
    /// Small settings (a check that the bench runs, not a measurement).
    pub quick: bool,
    pub out: PathBuf,
    /// Give up on one run after this many wall seconds.
    pub timeout: f64,
    /// The Python of the `external` part (with python/requirements.txt installed).
    pub python: PathBuf,
    /// The mergebed every case starts (this binary, or the baseline's: [`run_repeated`]).
    pub exe: PathBuf,
    /// Another mergebed binary (a build before a change, say) to run every part with too, in
    /// turns with this one, so that each figure comes with its baseline measured in the same
    /// minutes: the machine's speed drifts 1.5x within an hour.
    pub baseline: Option<PathBuf>,
}

/// What the CPU and memory of one process of a run came to (its last sample).
#[derive(Debug, Clone, Default)]
struct Usage {
    role: String,
    vehicles: usize,
    cpu_s: f64,
    hwm_kib: u64,
}

/// One measured run.
struct Measured {
    report: Report,
    lateness_ms: Vec<f64>,
    /// CPU of the launcher and every process it waited for (getrusage of the children).
    cpu_total_s: f64,
    procs: Vec<Usage>,
    wall_s: f64,
}

impl Measured {
    fn sim_per_wall(&self) -> f64 {
        self.report.sim_time / self.wall_s
    }

    fn of_role(&self, role: &str) -> impl Iterator<Item = &Usage> {
        let role = role.to_string();
        self.procs.iter().filter(move |u| u.role == role)
    }

    fn vehicle_usage(&self) -> (usize, f64, u64) {
        let mut n = 0;
        let mut cpu = 0.0;
        let mut kib = 0;
        for u in self.of_role("vehicle").chain(self.of_role("vehicles")) {
            n += u.vehicles;
            cpu += u.cpu_s;
            kib += u.hwm_kib;
        }
        (n, cpu, kib)
    }
}

fn children_cpu_s() -> f64 {
    // SAFETY: getrusage(2) fills the struct we pass; nothing else is touched.
    let mut r: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe {
        libc::getrusage(libc::RUSAGE_CHILDREN, &mut r);
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(r.ru_utime) + tv(r.ru_stime)
}

fn clock_ticks() -> f64 {
    // SAFETY: sysconf(3) reads a constant of the system.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// The CPU time (s) and parent of a process, from /proc/<pid>/stat.
fn stat_of(pid: u32, ticks: f64) -> Option<(u32, f64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: fields resume after it.
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the name: state (3), ppid (4), ..., utime (14), stime (15).
    let ppid = f.get(1)?.parse().ok()?;
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((ppid, (utime + stime) / ticks))
}

fn hwm_of(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
}

/// The role and number of vehicles of a run's process, from its command line; `None` until
/// it is a role's: between fork and exec a child still shows the launcher's `mergebed run`
/// command line, and taking that for its role lost the process from the counts (a busy machine
/// makes that window long enough to be sampled).
fn role_of(pid: u32) -> Option<(String, usize)> {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let args: Vec<String> = raw
        .split(|b| *b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let role = args.get(1)?.clone();
    let vehicles = match role.as_str() {
        "vehicle" => 1,
        "vehicles" => args
            .iter()
            .position(|a| a == "--ids")
            .and_then(|i| args.get(i + 1))
            .and_then(|l| mergebed_net::args::ids(l).ok())
            .map_or(0, |v| v.len()),
        "coordinator" | "plant" => 0,
        _ => return None,
    };
    Some((role, vehicles))
}

/// Samples the launcher `parent` and every child of it into `seen` (the last sample of each
/// process is kept).
fn sample(parent: u32, ticks: f64, seen: &mut BTreeMap<u32, Usage>) {
    if let Some((_, cpu_s)) = stat_of(parent, ticks) {
        let slot = seen.entry(parent).or_default();
        slot.role = "launcher".into();
        slot.cpu_s = slot.cpu_s.max(cpu_s);
        if let Some(h) = hwm_of(parent) {
            slot.hwm_kib = slot.hwm_kib.max(h);
        }
    }
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Some((ppid, cpu_s)) = stat_of(pid, ticks) else {
            continue;
        };
        if ppid != parent {
            continue;
        }
        let slot = seen.entry(pid).or_default();
        if slot.role.is_empty() {
            match role_of(pid) {
                Some((role, vehicles)) => {
                    slot.role = role;
                    slot.vehicles = vehicles;
                }
                None => continue,
            }
        }
        slot.cpu_s = slot.cpu_s.max(cpu_s);
        if let Some(h) = hwm_of(pid) {
            slot.hwm_kib = slot.hwm_kib.max(h);
        }
    }
}

fn scenario(text: &str, origin: &str, set: &[String]) -> Result<Scenario, String> {
    Scenario::from_toml(text)
        .and_then(|s| s.with_overrides(set))
        .map_err(|e| format!("{origin}: {e}"))
}

impl Bench {
    /// Runs one case with `--per-process` vehicles per process: [`Bench::run_hosted`].
    fn run(&self, name: &str, s: &Scenario, mode: &str, clock: &str) -> Result<Measured, String> {
        self.run_hosted(name, s, mode, clock, self.per_process, &[], None)
    }

    /// Lockstep lab-5, time-driven, with the Python OCBF as every vehicle's controller: the
    /// controller is started first, on the run's router endpoint, and stopped after the run.
    fn run_external(&self, s: &Scenario, example: &str) -> Result<Measured, String> {
        let python_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python");
        let example = python_dir.join("examples").join(example);
        let name = format!(
            "external-lab5-{}",
            example.file_stem().unwrap_or_default().to_string_lossy()
        );
        if !example.exists() {
            return Err(format!(
                "bench external: {} is missing (run the bench from a clone of the repository)",
                example.display()
            ));
        }
        let port = mergebed_net::free_port()?;
        let log_path = self.out.join(format!("{name}.log"));
        std::fs::create_dir_all(&self.out).map_err(|e| e.to_string())?;
        let log = std::fs::File::create(&log_path).map_err(|e| e.to_string())?;
        let mut controller = Command::new(&self.python)
            .args(["-m", "mergebed_controller", "--connect"])
            .arg(format!("tcp/127.0.0.1:{port}"))
            .arg(&example)
            .env("PYTHONPATH", &python_dir)
            .stdin(Stdio::null())
            .stdout(log.try_clone().map_err(|e| e.to_string())?)
            .stderr(log)
            .spawn()
            .map_err(|e| {
                format!(
                    "bench external: cannot start {}: {e}",
                    self.python.display()
                )
            })?;
        let run = self.run_hosted(
            &name,
            s,
            "time",
            "lockstep",
            1,
            &["--controller", "external"],
            Some(port),
        );
        let _ = Command::new("kill")
            .args(["-TERM", &controller.id().to_string()])
            .status();
        let _ = controller.wait();
        run.map_err(|e| format!("{e} (the controller's output: {})", log_path.display()))
    }

    /// Runs one case: `mergebed run` of `s` at speed 1 in a child process, `per_process`
    /// vehicles per process, sampled until it ends.
    // The run's settings, each as its `mergebed run` flag.
    #[allow(clippy::too_many_arguments)]
    fn run_hosted(
        &self,
        name: &str,
        s: &Scenario,
        mode: &str,
        clock: &str,
        per_process: u32,
        extra: &[&str],
        port: Option<u16>,
    ) -> Result<Measured, String> {
        let (dir, file) = case_input(&self.out, name, s)?;
        let log = dir.join("stderr.log");
        let stderr = std::fs::File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?;
        let exe = &self.exe;
        eprintln!("bench: {name} ({} vehicles, {mode}, {clock})", {
            mergebed_common::arrivals::schedule(s).len()
        });
        let cpu0 = children_cpu_s();
        let started = Instant::now();
        let mut child = Command::new(exe)
            .arg("run")
            .arg(&file)
            .arg("--out")
            .arg(dir.join("run"))
            .args(["--mode", mode, "--clock", clock, "--speed", "1"])
            .args(["--per-process", &per_process.to_string()])
            .args(self.place.iter().flat_map(|p| ["--place", p.as_str()]))
            .args(["--timeout", &self.timeout.to_string(), "--no-record"])
            .args(extra)
            .args([
                "--listen",
                &format!(
                    "tcp/127.0.0.1:{}",
                    port.map_or_else(mergebed_net::free_port, Ok)?
                ),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .map_err(|e| format!("cannot start mergebed run: {e}"))?;
        let ticks = clock_ticks();
        let mut seen = BTreeMap::new();
        // The end is looked for every 5 ms (a lockstep run is over in about a second, and a
        // 100 ms poll made its wall up to 7% long); memory is sampled every 100 ms.
        let mut sampled: Option<Instant> = None;
        let status = loop {
            if let Some(status) = child.try_wait().map_err(|e| e.to_string())? {
                break status;
            }
            if sampled.is_none_or(|t| t.elapsed() >= Duration::from_millis(100)) {
                sample(child.id(), ticks, &mut seen);
                sampled = Some(Instant::now());
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        let wall_s = started.elapsed().as_secs_f64();
        let cpu1 = children_cpu_s();
        let run = dir.join("run");
        let text = std::fs::read_to_string(run.join("report.json")).map_err(|e| {
            format!(
                "{name}: the run wrote no report ({status}; see {}): {e}",
                log.display()
            )
        })?;
        let report: Report =
            serde_json::from_str(&text).map_err(|e| format!("{name}: report.json: {e}"))?;
        let figures: Vec<ProcessFigures> = read_figures(&run.join("figures"));
        let lateness_ms = figures.into_iter().flat_map(|f| f.lateness_ms).collect();
        Ok(Measured {
            report,
            lateness_ms,
            cpu_total_s: cpu1 - cpu0,
            procs: seen.into_values().collect(),
            wall_s,
        })
    }
}

/// One printed row: what, value, target.
struct Table {
    text: String,
}

impl Table {
    fn new() -> Table {
        Table {
            text: String::from("| figure | measured | target |\n|---|---|---|\n"),
        }
    }
    fn row(&mut self, what: &str, value: String, target: &str) {
        let _ = writeln!(self.text, "| {what} | {value} | {target} |");
    }
}

fn f(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// Runs the bench; prints the table and writes `bench.json` in `out`.
pub fn run(b: &Bench) -> Result<Value, String> {
    std::fs::create_dir_all(&b.out).map_err(|e| format!("{}: {e}", b.out.display()))?;
    let mut table = Table::new();
    let mut out = serde_json::Map::new();
    out.insert("per_process".into(), json!(b.per_process));
    out.insert("place".into(), json!(b.place));
    out.insert("quick".into(), json!(b.quick));
    let q = b.quick;
    if b.parts.contains(&Part::Lockstep) {
        let lab_set: Vec<String> = if q {
            vec![]
        } else {
            vec!["road.length=60".into()]
        };
        let lab = scenario(LAB5, "lab-5-robots", &lab_set)?;
        let t1_set: Vec<String> = if q {
            vec!["arrivals.poisson.count=6".into()]
        } else {
            vec![]
        };
        let t1 = scenario(TABLE1, "table1-sparse", &t1_set)?;
        let a = b.run("lockstep-lab5", &lab, "event", "lockstep")?;
        let t = b.run("lockstep-table1", &t1, "event", "lockstep")?;
        let lab_name = if q { "lab-5" } else { "lab-5 road.length=60" };
        table.row(
            &format!("lockstep {lab_name}: simulated s per wall s"),
            format!(
                "{:.1}x ({:.1} s in {:.2} s)",
                a.sim_per_wall(),
                a.report.sim_time,
                a.wall_s
            ),
            ">= 100x",
        );
        table.row(
            &format!(
                "lockstep table1-sparse ({} vehicles): simulated s per wall s",
                t.report.vehicles
            ),
            format!(
                "{:.1}x ({:.1} s in {:.2} s)",
                t.sim_per_wall(),
                t.report.sim_time,
                t.wall_s
            ),
            ">= 60x",
        );
        out.insert(
            "lockstep".into(),
            json!({
                "lab5": {
                    "road_length": lab.road.length,
                    "sim_s": a.report.sim_time,
                    "wall_s": a.wall_s,
                    "sim_per_wall": a.sim_per_wall(),
                    "cpu_total_s": a.cpu_total_s,
                },
                "table1": {
                    "vehicles": t.report.vehicles,
                    "sim_s": t.report.sim_time,
                    "wall_s": t.wall_s,
                    "sim_per_wall": t.sim_per_wall(),
                    "cpu_total_s": t.cpu_total_s,
                },
            }),
        );
    }
    if b.parts.contains(&Part::Realtime) {
        let set: Vec<String> = if q {
            vec!["arrivals.poisson.count=8".into(), "road.length=300".into()]
        } else {
            vec![]
        };
        let crowd = scenario(CROWD, "crowd", &set)?;
        out.insert(
            "realtime".into(),
            crowd_case(b, &mut table, &crowd, b.per_process)?,
        );
        if b.crowd_hosted > 1 && b.crowd_hosted != b.per_process {
            out.insert(
                "realtime_hosted".into(),
                crowd_case(b, &mut table, &crowd, b.crowd_hosted)?,
            );
        }
    }
    if b.parts.contains(&Part::Dense) {
        let mut set: Vec<String> = DENSE.iter().map(|s| s.to_string()).collect();
        if q {
            set[0] = "arrivals.poisson.count=8".into();
        }
        let dense = scenario(TABLE1, "table1-sparse (dense slice)", &set)?;
        let mut dense_json = serde_json::Map::new();
        for clock in ["lockstep", "realtime"] {
            let e = b.run(&format!("dense-{clock}-event"), &dense, "event", clock)?;
            let t = b.run(&format!("dense-{clock}-time"), &dense, "time", clock)?;
            let (er, tr) = (&e.report, &t.report);
            let qp = ratio(er.qp_solved, tr.qp_solved);
            let v2i = ratio(er.messages.v2i_sent(), tr.messages.v2i_sent());
            table.row(
                &format!(
                    "dense {clock}: event-triggered QPs / V2I messages, share of time-driven's"
                ),
                format!(
                    "{} / {} ({} / {} QPs, {} / {} V2I)",
                    f(qp.map(|x| 100.0 * x), 1) + "%",
                    f(v2i.map(|x| 100.0 * x), 1) + "%",
                    er.qp_solved,
                    tr.qp_solved,
                    er.messages.v2i_sent(),
                    tr.messages.v2i_sent()
                ),
                "<= 50% / <= 50%",
            );
            table.row(
                &format!("dense {clock}: controller violations event / time"),
                format!(
                    "{} / {}",
                    er.safety.violations_controller, tr.safety.violations_controller
                ),
                "0",
            );
            dense_json.insert(
                clock.into(),
                json!({
                    "event": {"qp_solved": er.qp_solved, "qp_aux": er.qp_aux, "v2i_sent": er.messages.v2i_sent(),
                              "events": er.events, "controller_violations": er.safety.violations_controller,
                              "completed": er.completed, "latency_ms_p99": er.timing.latency_ms_p99},
                    "time": {"qp_solved": tr.qp_solved, "v2i_sent": tr.messages.v2i_sent(),
                             "controller_violations": tr.safety.violations_controller,
                             "completed": tr.completed, "latency_ms_p99": tr.timing.latency_ms_p99},
                    "qp_ratio": qp,
                    "v2i_ratio": v2i,
                }),
            );
        }
        let lab = scenario(LAB5, "lab-5-robots", &[])?;
        let l = b.run("lab5-lockstep-event", &lab, "event", "lockstep")?;
        let r = b.run("lab5-realtime-event", &lab, "event", "realtime")?;
        let x = ratio(r.report.qp_solved, l.report.qp_solved);
        table.row(
            "lab-5 event-triggered QPs, realtime / lockstep",
            format!(
                "{}x ({} / {}; infeasible {} / {})",
                f(x, 2),
                r.report.qp_solved,
                l.report.qp_solved,
                r.report.qp_infeasible,
                l.report.qp_infeasible
            ),
            "<= 1.25x",
        );
        dense_json.insert(
            "lab5_realtime_vs_lockstep".into(),
            json!({
                "realtime_qp_solved": r.report.qp_solved,
                "lockstep_qp_solved": l.report.qp_solved,
                "realtime_qp_infeasible": r.report.qp_infeasible,
                "lockstep_qp_infeasible": l.report.qp_infeasible,
                "ratio": x,
            }),
        );
        out.insert("dense".into(), Value::Object(dense_json));
    }
    if b.parts.contains(&Part::Sweep) {
        let set: Vec<String> = if q {
            vec!["arrivals.poisson.count=8".into()]
        } else {
            vec![]
        };
        let paper = scenario(PAPER, "table1-paper", &set)?;
        let mut sweep_json = serde_json::Map::new();
        let twenty: Vec<String> = (0..20)
            // As `compare` names its folders: 0.05, not 0.0500.
            .map(|i| ((0.05 + 0.0225 * f64::from(i)) * 1e4).round() / 1e4)
            .map(|a| a.to_string())
            .collect();
        for (name, alphas, target) in [
            ("compare-4", vec!["0.1", "0.25", "0.4", "0.5"], "<= 3 s"),
            (
                "compare-20",
                twenty.iter().map(String::as_str).collect(),
                "<= 15 s",
            ),
        ] {
            let c = compare_case(&b.exe, &b.out, name, &paper, &alphas.join(","))?;
            table.row(
                &format!(
                    "compare table1-paper, {} alphas x 2 modes: wall, written",
                    alphas.len()
                ),
                format!("{:.2} s, {:.1} MB", c.wall_s, c.bytes as f64 / 1e6),
                target,
            );
            if let Some((p50, p99)) = c.qp_us {
                table.row(
                    &format!("QP solve p50 / p99 in those runs ({name}, event-triggered)"),
                    format!("{p50:.2} / {p99:.2} us"),
                    "p50 <= 10 us",
                );
            }
            sweep_json.insert(
                name.into(),
                json!({"points": alphas.len(), "wall_s": c.wall_s, "bytes": c.bytes,
                       "qp_us_p50": c.qp_us.map(|q| q.0), "qp_us_p99": c.qp_us.map(|q| q.1)}),
            );
        }
        out.insert("sweep".into(), Value::Object(sweep_json));
    }
    if b.parts.contains(&Part::External) {
        let lab = scenario(LAB5, "lab-5-robots", &[])?;
        let own = b.run_hosted(
            "external-baseline-lab5",
            &lab,
            "time",
            "lockstep",
            1,
            &[],
            None,
        )?;
        // The path's own cost, with a controller that computes next to nothing; then the
        // paper's OCBF in Python, whose cvxopt solves are most of its round trip.
        let path = b.run_external(&lab, "hold_gap.py")?;
        let ext = b.run_external(&lab, "ocbf_time.py")?;
        let rtt = |m: &Measured| {
            let t = &m.report.timing;
            format!(
                "{} / {} ms ({} queries)",
                f(t.control_rtt_ms_p50, 3),
                f(t.control_rtt_ms_p99, 3),
                m.report.external.as_ref().map_or(0, |e| e.queries)
            )
        };
        table.row(
            "external path (python/examples/hold_gap.py), lockstep lab-5: query round trip p50 / p99",
            rtt(&path),
            "p50 <= 0.3 ms",
        );
        table.row(
            "external Python OCBF (cvxopt), lockstep lab-5: query round trip p50 / p99",
            rtt(&ext),
            "-",
        );
        let t = &ext.report.timing;
        table.row(
            "external controller, lockstep lab-5: simulated s per wall s (mergebed's own OCBF, same run)",
            format!(
                "{:.1}x ({:.1}x with its own)",
                ext.sim_per_wall(),
                own.sim_per_wall()
            ),
            ">= 5x",
        );
        out.insert(
            "external".into(),
            json!({
                "path_rtt_ms_p50": path.report.timing.control_rtt_ms_p50,
                "path_rtt_ms_p99": path.report.timing.control_rtt_ms_p99,
                "rtt_ms_p50": t.control_rtt_ms_p50,
                "rtt_ms_p99": t.control_rtt_ms_p99,
                "queries": ext.report.external.as_ref().map(|e| e.queries),
                "sim_per_wall": ext.sim_per_wall(),
                "own_sim_per_wall": own.sim_per_wall(),
                "completed": ext.report.completed,
                "qp_solved": ext.report.qp_solved,
            }),
        );
    }
    let value = Value::Object(out);
    let file = b.out.join("bench.json");
    let text = serde_json::to_string_pretty(&value).expect("bench json") + "\n";
    std::fs::write(&file, text).map_err(|e| format!("{}: {e}", file.display()))?;
    let md = b.out.join("bench.md");
    std::fs::write(&md, &table.text).map_err(|e| format!("{}: {e}", md.display()))?;
    println!("{}", table.text);
    println!("bench.json: {}", file.display());
    Ok(value)
}

/// Runs the bench `repeat` times, each into `out/run-<i>`, then prints each figure of
/// `bench.json` (every number in it, by its path) with its median and spread over the runs, and
/// writes them to `out/repeated.json` and `out/repeated.md`: the machine's speed drifts within
/// an hour, so one run's figure says little on its own.
///
/// With a baseline ([`Bench::baseline`]), each part is run with both binaries in turns (this one
/// first in odd rounds, the baseline first in even ones), the baseline's into
/// `out/baseline-<i>/<part>`, and each figure also gets the baseline's median and the ratio of
/// the two medians (this / baseline).
pub fn run_repeated(b: &Bench, repeat: u32) -> Result<Value, String> {
    if repeat <= 1 && b.baseline.is_none() {
        return run(b);
    }
    let mut this: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut base: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    match &b.baseline {
        None => {
            for i in 1..=repeat {
                eprintln!("bench: run {i} of {repeat}");
                let mut one = b.clone();
                one.out = b.out.join(format!("run-{i}"));
                numbers("", &run(&one)?, &mut this);
            }
        }
        Some(baseline) => {
            if !baseline.is_file() {
                return Err(format!(
                    "--baseline {}: no such file (give the path of another mergebed binary)",
                    baseline.display()
                ));
            }
            for part in &b.parts {
                for i in 1..=repeat {
                    let mut order = [
                        (b.exe.clone(), "run", &mut this),
                        (baseline.clone(), "baseline", &mut base),
                    ];
                    if i % 2 == 0 {
                        order.reverse();
                    }
                    for (exe, folder, into) in order {
                        eprintln!(
                            "bench: {}, round {i} of {repeat}, {}",
                            part.name(),
                            exe.display()
                        );
                        let one = Bench {
                            parts: vec![*part],
                            out: b.out.join(format!("{folder}-{i}")).join(part.name()),
                            exe,
                            baseline: None,
                            ..b.clone()
                        };
                        let v = run(&one).map_err(|e| match folder {
                            "baseline" => format!("the baseline ({}): {e}", baseline.display()),
                            _ => e,
                        })?;
                        numbers("", &v, into);
                    }
                }
            }
        }
    }
    let spread = |values: &[f64]| {
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let median = percentile(&sorted, 50.0).unwrap_or(f64::NAN);
        (median, sorted[0], sorted[sorted.len() - 1])
    };
    let mut text = match b.baseline {
        None => format!("| figure ({repeat} runs) | median | min | max |\n|---|---|---|---|\n"),
        Some(_) => format!(
            "| figure ({repeat} runs each) | median | min | max | baseline median | this / baseline |\n|---|---|---|---|---|---|\n"
        ),
    };
    let mut out = serde_json::Map::new();
    for (path, values) in &this {
        let (median, min, max) = spread(values);
        let mut entry = json!({"median": median, "min": min, "max": max, "values": values});
        match base.get(path) {
            Some(bv) => {
                let (bmedian, bmin, bmax) = spread(bv);
                let ratio = median / bmedian;
                let _ = writeln!(
                    text,
                    "| {path} | {median:.4} | {min:.4} | {max:.4} | {bmedian:.4} | {ratio:.3} |"
                );
                entry["baseline"] =
                    json!({"median": bmedian, "min": bmin, "max": bmax, "values": bv});
                entry["ratio"] = json!(ratio);
            }
            None if b.baseline.is_some() => {
                let _ = writeln!(
                    text,
                    "| {path} | {median:.4} | {min:.4} | {max:.4} | - | - |"
                );
            }
            None => {
                let _ = writeln!(text, "| {path} | {median:.4} | {min:.4} | {max:.4} |");
            }
        }
        out.insert(path.clone(), entry);
    }
    let value = Value::Object(out);
    std::fs::create_dir_all(&b.out).map_err(|e| format!("{}: {e}", b.out.display()))?;
    let file = b.out.join("repeated.json");
    let json_text = serde_json::to_string_pretty(&value).expect("bench json") + "\n";
    std::fs::write(&file, json_text).map_err(|e| format!("{}: {e}", file.display()))?;
    let md = b.out.join("repeated.md");
    std::fs::write(&md, &text).map_err(|e| format!("{}: {e}", md.display()))?;
    println!("{text}");
    println!("repeated.json: {}", file.display());
    Ok(value)
}

/// Every number under `v`, by its dotted path (`lockstep.lab5.sim_per_wall`).
fn numbers(path: &str, v: &Value, into: &mut BTreeMap<String, Vec<f64>>) {
    match v {
        Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                into.entry(path.to_string()).or_default().push(x);
            }
        }
        Value::Object(map) => {
            for (k, x) in map {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                numbers(&p, x, into);
            }
        }
        _ => {}
    }
}

/// A fresh folder for case `name` under `out`, holding `s` as `input.toml`: (folder, file).
fn case_input(out: &Path, name: &str, s: &Scenario) -> Result<(PathBuf, PathBuf), String> {
    let dir = out.join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let file = dir.join("input.toml");
    std::fs::write(&file, s.to_toml()).map_err(|e| format!("{}: {e}", file.display()))?;
    Ok((dir, file))
}

/// One `mergebed compare` measured as a user runs it.
struct Compared {
    wall_s: f64,
    /// Everything it wrote under its output folder.
    bytes: u64,
    /// QP solve p50 / p99 (us) of its first point's event-triggered run.
    qp_us: Option<(f64, f64)>,
}

/// `mergebed compare` of `s` over `alphas` (comma-separated) in a child process.
fn compare_case(
    exe: &Path,
    out: &Path,
    name: &str,
    s: &Scenario,
    alphas: &str,
) -> Result<Compared, String> {
    let (dir, file) = case_input(out, name, s)?;
    eprintln!("bench: {name} (compare, alphas {alphas})");
    let started = Instant::now();
    let status = Command::new(exe)
        .arg("compare")
        .arg(&file)
        .args(["--alpha", alphas, "--out"])
        .arg(dir.join("out"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map_err(|e| format!("cannot start mergebed compare: {e}"))?;
    let wall_s = started.elapsed().as_secs_f64();
    if !status.success() {
        return Err(format!("{name}: mergebed compare failed ({status})"));
    }
    let first = alphas.split(',').next().unwrap_or_default();
    let report = dir
        .join("out")
        .join(format!("alpha-{first}"))
        .join("event")
        .join("report.json");
    let qp_us = std::fs::read_to_string(&report)
        .ok()
        .and_then(|t| serde_json::from_str::<Report>(&t).ok())
        .and_then(|r| Some((r.timing.qp_us_p50?, r.timing.qp_us_p99?)));
    Ok(Compared {
        wall_s,
        bytes: bytes_under(&dir.join("out")),
        qp_us,
    })
}

/// The bytes of every file under `dir`.
fn bytes_under(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => bytes_under(&e.path()),
            _ => e.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}

/// How a run hosts its vehicles, for the bench's row titles.
fn deployment(per_process: u32) -> String {
    if per_process > 1 {
        format!("{per_process} vehicles per process")
    } else {
        "one process per vehicle".to_string()
    }
}

/// The realtime crowd at speed 1 with `per_process` vehicles per process: its rows of the
/// table, and its figures for bench.json.
fn crowd_case(
    b: &Bench,
    table: &mut Table,
    crowd: &Scenario,
    per_process: u32,
) -> Result<Value, String> {
    let name = if per_process > 1 {
        format!("realtime-crowd-{per_process}-per-process")
    } else {
        "realtime-crowd".to_string()
    };
    let m = b.run_hosted(&name, crowd, "event", "realtime", per_process, &[], None)?;
    let label = deployment(per_process);
    let title = |what: &str| format!("realtime crowd ({label}): {what}");
    let r = &m.report;
    let (n, cpu, kib) = m.vehicle_usage();
    let per = |x: f64| (n > 0).then(|| x / n as f64);
    let cpu_pct = per(cpu).map(|c| 100.0 * c / m.wall_s);
    let rss_mib = per(kib as f64 / 1024.0);
    let plant_cpu: f64 = m.of_role("plant").map(|u| u.cpu_s).sum();
    let mib = |us: &mut dyn Iterator<Item = &Usage>| {
        us.map(|u| u.hwm_kib).max().unwrap_or(0) as f64 / 1024.0
    };
    let coord_cpu: f64 = m.of_role("coordinator").map(|u| u.cpu_s).sum();
    // A role placed inside the launcher has no process of its own: its CPU is the launcher's.
    let own_cpu = |role: &str, s: f64| {
        if m.of_role(role).next().is_some() {
            format!("{s:.1}")
        } else {
            "in the launcher".to_string()
        }
    };
    let late50 = percentile(&m.lateness_ms, 50.0);
    let late99 = percentile(&m.lateness_ms, 99.0);
    table.row(
        &title("vehicles in the zone at once / completed"),
        format!("{} / {} of {}", r.max_in_zone, r.completed, r.vehicles),
        ">= 100, all",
    );
    table.row(
        &title("tick lateness p50 / p99 (ms)"),
        format!("{} / {}", f(late50, 2), f(late99, 2)),
        "p99 <= 5",
    );
    table.row(
        &title("latency measurement -> command p50 / p99 (ms)"),
        format!(
            "{} / {}",
            f(r.timing.latency_ms_p50, 2),
            f(r.timing.latency_ms_p99, 2)
        ),
        // One process per vehicle wakes 130 processes a tick on the same cores as the router
        // (docs/benchmarks.md, "Where the realtime latency goes"): its target is looser.
        if per_process > 1 {
            "p99 <= 10"
        } else {
            "p99 <= 15"
        },
    );
    table.row(
        &title("QP solve p50 / p99 (us)"),
        format!(
            "{} / {}",
            f(r.timing.qp_us_p50, 2),
            f(r.timing.qp_us_p99, 2)
        ),
        "",
    );
    table.row(
        &title("CPU per vehicle (% of a core) / peak RSS per vehicle (MiB)"),
        format!("{} / {}", f(cpu_pct, 2), f(rss_mib, 1)),
        "",
    );
    table.row(
        &title("CPU s launcher (router) / plant / coordinator / all vehicles / whole run"),
        format!(
            "{:.1} / {} / {} / {cpu:.1} / {:.1} (wall {:.0} s)",
            m.of_role("launcher").map(|u| u.cpu_s).sum::<f64>(),
            own_cpu("plant", plant_cpu),
            own_cpu("coordinator", coord_cpu),
            m.cpu_total_s,
            m.wall_s
        ),
        "",
    );
    // Every member of the crowd is legitimate: any refusal is a message lost for nothing.
    let mut refused: BTreeMap<String, u64> = BTreeMap::new();
    for c in mergebed_protocol::keys::Channel::ALL {
        for (why, n) in &r.messages.get(c).rejected_by_reason {
            *refused.entry(format!("{c}.{why}")).or_default() += n;
        }
    }
    if !refused.is_empty() {
        eprintln!(
            "{}",
            title(&format!(
                "REFUSED messages of legitimate members: {refused:?}"
            ))
        );
    }
    Ok(json!({
        "refused": refused,
        "per_process": per_process,
        "scenario": r.scenario,
        "vehicles": r.vehicles,
        "completed": r.completed,
        "max_in_zone": r.max_in_zone,
        "controller_violations": r.safety.violations_controller,
        "tick_lateness_ms_p50": late50,
        "tick_lateness_ms_p99": late99,
        "latency_ms_p50": r.timing.latency_ms_p50,
        "latency_ms_p99": r.timing.latency_ms_p99,
        "qp_us_p50": r.timing.qp_us_p50,
        "qp_us_p99": r.timing.qp_us_p99,
        "cpu_pct_per_vehicle": cpu_pct,
        "cpu_s_per_vehicle": per(cpu),
        "peak_rss_mib_per_vehicle": rss_mib,
        "peak_rss_mib_plant": mib(&mut m.of_role("plant")),
        "peak_rss_mib_coordinator": mib(&mut m.of_role("coordinator")),
        "peak_rss_mib_launcher": mib(&mut m.of_role("launcher")),
        "cpu_s_launcher": m.of_role("launcher").map(|u| u.cpu_s).sum::<f64>(),
        "cpu_s_plant": plant_cpu,
        "cpu_s_coordinator": coord_cpu,
        "cpu_s_vehicles": cpu,
        "cpu_s_total": m.cpu_total_s,
        "vehicle_processes": m.of_role("vehicle").chain(m.of_role("vehicles")).count(),
        "wall_s": m.wall_s,
        "sim_s": r.sim_time,
        "interrupted": r.interrupted,
    }))
}

/// Where the bench writes by default.
pub fn default_out() -> PathBuf {
    Path::new("runs").join("bench")
}
