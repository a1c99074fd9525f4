"""mergebed against the real zenoh-bridge-ros2dds and a robot on real DDS (interop/README.md).

Each case starts its own bridge (interop/bridge: Eclipse's zenoh-plugin-ros2dds) and robot
(interop/robot.py: Cyclone DDS), on loopback with no multicast, then `mergebed run` with
`--robots`, and checks the run's report and what the robot saw. Every wait is bounded; every
process it starts is stopped at the end. Prints one line per check and closes with
`interop: N passed, N failed`; exits 1 if any failed.

    python3 interop/run.py --bridge BIN --python VENV/bin/python [--mergebed BIN] [--only CASE]
"""

import argparse
import json
import math
import os
import queue
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "lab-5-robots.toml"
ROBOTS = ROOT / "scenarios" / "lab-robots.toml"
ROBOT_PY = Path(__file__).resolve().parent / "robot.py"
# mergebed's robots/src/bridge.rs RUN_UP_SETTLE: the run-up's settling time at its arrival speed.
RUN_UP_SETTLE = 0.5

# Cyclone DDS on loopback only, with no multicast: discovery by unicast to 127.0.0.1, each
# participant on a port of its own index.
CYCLONE = (
    "<CycloneDDS><Domain id=\"any\"><General><Interfaces><NetworkInterface name=\"lo\"/>"
    "</Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery>"
    "<ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30</MaxAutoParticipantIndex>"
    "<Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery></Domain></CycloneDDS>"
)


class Results:
    def __init__(self):
        self.passed = 0
        self.failed = 0

    def check(self, case, what, ok, detail=""):
        if ok:
            self.passed += 1
            print(f"ok    {case}: {what}", flush=True)
        else:
            self.failed += 1
            print(f"FAIL  {case}: {what}" + (f" ({detail})" if detail else ""), flush=True)
        return ok


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process whose stdout lines are read in the background; stderr goes to a file."""

    def __init__(self, name, argv, log_dir, env=None):
        self.name = name
        self.lines = queue.Queue()
        self.seen = []
        self.err_path = log_dir / f"{name}.stderr"
        self.out_path = log_dir / f"{name}.stdout"
        self._err = open(self.err_path, "w")
        self.p = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._err,
            env=env,
            text=True,
            cwd=ROOT,
        )
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        with open(self.out_path, "w") as out:
            for line in self.p.stdout:
                out.write(line)
                out.flush()
                self.lines.put(line.rstrip("\n"))

    def wait_line(self, pattern, limit_s):
        """The first stdout line matching `pattern` within `limit_s`, or None."""
        rx = re.compile(pattern)
        for line in self.seen:
            if rx.search(line):
                return line
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=min(0.2, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                if self.p.poll() is not None and self.lines.empty():
                    return None
                continue
            self.seen.append(line)
            if rx.search(line):
                return line
        return None

    def stop(self, limit_s=10.0):
        """SIGTERM, then SIGKILL after `limit_s`; the exit code."""
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=limit_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=limit_s)
        self._t.join(timeout=limit_s)
        self._err.close()
        while not self.lines.empty():
            self.seen.append(self.lines.get())
        return self.p.returncode

    def stderr(self):
        return self.err_path.read_text(errors="replace")


def robot_start(robots_text):
    """Where robot limo3 (vehicle 3, lab-5's third arrival) must wait: its run-up distance
    behind its road's origin, along the road's first heading (plane m, rad)."""
    robots = tomllib.loads(robots_text)
    scenario = tomllib.loads(SCENARIO.read_text())
    robot = next(r for r in robots["robot"] if r["vehicle"] == 3)
    arrival = scenario["arrivals"]["explicit"][robot["vehicle"] - 1]
    road = robots["track"]["ramp" if arrival["road"] == "merge" else "main"]
    v0, accel = arrival["v0"], robot.get("run_up", 1.0)
    d = v0 * v0 / (2.0 * accel) + v0 * RUN_UP_SETTLE
    h = road["heading"]
    return road["origin"][0] - d * math.cos(h), road["origin"][1] - d * math.sin(h), h, d


def robots_file(path, port, bridge_namespace, start_timeout):
    """The shipped lab file with its robots' network on `port`. With a bridge namespace, the
    robot's topics are named as on its DDS side: `/cmd_vel`, and the mocap's own."""
    text = ROBOTS.read_text()
    edits = [
        ('connect = ["tcp/127.0.0.1:7448"]', f'connect = ["tcp/127.0.0.1:{port}"]'),
        ('estop = "/estop"', f'estop = "/estop"\nstart_timeout = {start_timeout}'),
    ]
    if bridge_namespace != "/":
        edits += [
            ('bridge_namespace = "/"', f'bridge_namespace = "{bridge_namespace}"'),
            ('\nnamespace = "/limo3"\n', '\nnamespace = "/"\n'),
        ]
    for old, new in edits:
        if old not in text:
            raise SystemExit(f"interop: scenarios/lab-robots.toml no longer has {old!r}")
        text = text.replace(old, new, 1)
    path.write_text(text)
    return text


class Case:
    def __init__(self, opts, results, name, work):
        self.opts, self.results, self.name = opts, results, name
        self.dir = work / name
        self.dir.mkdir(parents=True)
        self.procs = []
        self.port = free_port()
        self.env = dict(os.environ)
        self.env["CYCLONEDDS_URI"] = CYCLONE
        # The robot announces itself in Iron's and later's format (16-byte GIDs).
        self.env["ROS_DISTRO"] = "jazzy"
        self.env.pop("ROS_LOCALHOST_ONLY", None)

    def check(self, what, ok, detail=""):
        return self.results.check(self.name, what, ok, detail)

    def start(self, name, argv):
        p = Proc(name, argv, self.dir, self.env)
        self.procs.append(p)
        return p

    def bridge(self, namespace):
        argv = [
            self.opts.bridge,
            "--listen", f"tcp/127.0.0.1:{self.port}",
            "--no-multicast-scouting",
            "--domain", str(self.opts.domain),
        ]
        if namespace != "/":
            argv += ["--namespace", namespace]
        return self.start("bridge", argv)

    def robot(self, cmd_topic, pose_topic, start, driver=True):
        argv = [
            self.opts.python, str(ROBOT_PY),
            "--domain", str(self.opts.domain),
            "--cmd-topic", cmd_topic,
            "--pose-topic", pose_topic,
            "--start", "{:.6f},{:.6f},{:.9f}".format(*start[:3]),
            "--duration", "400",
        ]
        if not driver:
            argv.append("--no-driver")
        return self.start("robot", argv)

    def run(self, robots, mode, timeout_s):
        out = self.dir / "run"
        argv = [
            self.opts.mergebed, "run", str(SCENARIO),
            "--robots", str(robots),
            "--mode", mode,
            "--out", str(out),
            "--timeout", str(timeout_s),
        ]
        return self.start("mergebed", argv), out

    def finish(self, proc, limit_s):
        """Waits for `proc` at most `limit_s` (then stops it); its exit code and seconds."""
        t0 = time.monotonic()
        try:
            proc.p.wait(timeout=limit_s)
        except subprocess.TimeoutExpired:
            self.check(f"{proc.name} ends within {limit_s} s", False)
        return proc.stop(), time.monotonic() - t0

    def stop_all(self):
        codes = {}
        for p in reversed(self.procs):
            codes[p.name] = p.stop()
        return codes


def robot_summary(robot):
    for line in reversed(robot.seen):
        if line.startswith("summary "):
            return json.loads(line[len("summary "):])
    return None


def check_start_line(case, run, start):
    """mergebed says where the robot must wait: where the test put it."""
    m = re.search(
        r"robot limo3 \(vehicle 3\): waits ([0-9.]+) m behind its road's origin \(([-0-9.]+), ([-0-9.]+)\)",
        run.stderr(),
    )
    if not case.check("mergebed names where the robot waits", m is not None):
        return
    d = float(m.group(1))
    ox, oy = float(m.group(2)), float(m.group(3))
    x, y = ox - d * math.cos(start[2]), oy - d * math.sin(start[2])
    case.check(
        "the robot stands where mergebed wants it",
        abs(x - start[0]) < 0.01 and abs(y - start[1]) < 0.01,
        f"mergebed: ({x:.3f}, {y:.3f}); the test: ({start[0]:.3f}, {start[1]:.3f})",
    )


def check_report(case, path, label, unrouted):
    """A lab-5 run with robot limo3 that went well; `unrouted`: what drive_commands_unrouted
    must satisfy. Returns the robot's figures."""
    if not case.check(f"{label}: report.json written", path.exists(), str(path)):
        return None
    r = json.loads(path.read_text())
    case.check(f"{label}: 5 of 5 vehicles completed", r.get("completed") == 5, str(r.get("completed")))
    v = r.get("safety", {}).get("violations")
    case.check(f"{label}: 0 safety violations", v == 0, str(v))
    robots = r.get("robots") or []
    if not case.check(f"{label}: the report has robot limo3", len(robots) == 1 and robots[0].get("name") == "limo3"):
        return None
    me = robots[0]
    case.check(f"{label}: no trip stopped the robot", me.get("trips") == [], json.dumps(me.get("trips")))
    lat = me.get("lateral_error_m", {})
    case.check(
        f"{label}: lateral error p99 under 5 cm",
        (lat.get("samples") or 0) > 100 and (lat.get("p99") or 1.0) < 0.05,
        json.dumps(lat),
    )
    age = me.get("pose_age_ms", {}).get("p50")
    case.check(f"{label}: pose age p50 under 50 ms", age is not None and age < 50.0, str(age))
    sent, lost = me.get("drive_commands", 0), me.get("drive_commands_unrouted")
    case.check(f"{label}: over 100 drive commands sent", sent > 100, str(sent))
    ok, want = unrouted(lost, sent)
    case.check(f"{label}: commands sent with no subscriber known {want}", ok, f"{lost} of {sent}")
    p99 = lat.get("p99")
    print(
        f"      {label}: completed {r.get('completed')}, violations {v}, lateral p99 "
        f"{'-' if p99 is None else f'{1000 * p99:.1f}'} mm, pose age p50 "
        f"{'-' if age is None else f'{age:.1f}'} ms, drive commands {sent}, "
        f"with no subscriber known {lost}",
        flush=True,
    )
    return me


def zero(lost, _sent):
    return lost == 0, "= 0"


def case_both_modes(opts, res, work):
    """lab-5, limo3 through a bridge at `/`, `--mode both` (event, then time-driven)."""
    c = Case(opts, res, "root-namespace-both-modes", work)
    try:
        robots = c.dir / "robots.toml"
        text = robots_file(robots, c.port, "/", 60)
        start = robot_start(text)
        c.bridge("/")
        robot = c.robot("/limo3/cmd_vel", "/vrpn_mocap/limo3/pose", start)
        c.check("the robot's cmd_vel reader matched the bridge's writer",
                robot.wait_line(r"^driver matched [1-9]", 60) is not None, c.dir)
        run, out = c.run(robots, "both", 200)
        code, took = c.finish(run, 300)
        c.check("mergebed run --mode both exits 0", code == 0, f"exit {code}; {run.err_path}")
        check_start_line(c, run, start)
        for mode in ["event", "time"]:
            check_report(c, out / mode / "report.json", mode, zero)
        c.check("the robot was carried back between the runs",
                robot.wait_line(r"^carried back", 1) is not None)
        c.stop_all()
        s = robot_summary(robot)
        c.check("the robot took mergebed's commands over DDS", s is not None and s["commands"] > 100, json.dumps(s))
        c.check("the last command the robot took was a stop",
                s is not None and s["last_command_speed"] == 0.0, json.dumps(s))
        print(f"      robot: {json.dumps(s)}; runs took {took:.1f} s", flush=True)
    finally:
        c.stop_all()


def case_bridge_namespace(opts, res, work):
    """A bridge started with `--namespace /limo3`; the robots file says `bridge_namespace =
    "/limo3"` and names the robot's DDS topics (`/cmd_vel`, `/vrpn_mocap/limo3/pose`)."""
    c = Case(opts, res, "bridge-namespace-limo3", work)
    try:
        robots = c.dir / "robots.toml"
        text = robots_file(robots, c.port, "/limo3", 60)
        start = robot_start(text)
        c.bridge("/limo3")
        robot = c.robot("/cmd_vel", "/vrpn_mocap/limo3/pose", start)
        c.check("the robot's cmd_vel reader matched the bridge's writer",
                robot.wait_line(r"^driver matched [1-9]", 60) is not None)
        run, out = c.run(robots, "event", 120)
        code, _ = c.finish(run, 200)
        c.check("mergebed run exits 0", code == 0, f"exit {code}; {run.err_path}")
        check_start_line(c, run, start)
        check_report(c, out / "report.json", "event", zero)
        c.stop_all()
        s = robot_summary(robot)
        c.check("the robot took mergebed's commands on /cmd_vel", s is not None and s["commands"] > 100, json.dumps(s))
    finally:
        c.stop_all()


def case_no_driver(opts, res, work):
    """The robot is seen (its mocap pose) but nothing subscribes to its cmd_vel: the run is
    refused within the file's start_timeout, naming the topic."""
    c = Case(opts, res, "no-command-subscriber", work)
    try:
        robots = c.dir / "robots.toml"
        text = robots_file(robots, c.port, "/limo3", 8)
        start = robot_start(text)
        c.bridge("/limo3")
        robot = c.robot("/cmd_vel", "/vrpn_mocap/limo3/pose", start, driver=False)
        c.check("the robot without a driver is up", robot.wait_line(r"^ready", 30) is not None)
        run, _ = c.run(robots, "event", 60)
        code, took = c.finish(run, 90)
        err = run.stderr()
        c.check("mergebed run fails", code not in (0, None), f"exit {code}")
        c.check(
            "the refusal names the topic, its key and what to check",
            "no subscriber of robot limo3's command topic /cmd_vel (Zenoh key limo3/cmd_vel)" in err
            and "within 8 s: is the robot's driver running?" in err,
            str(run.err_path),
        )
        c.check("the robot itself was seen at its start", "robots not at their start" not in err, str(run.err_path))
        c.check("refused within 40 s", took < 40, f"{took:.1f} s")
        print(f"      refused after {took:.1f} s", flush=True)
    finally:
        c.stop_all()


def case_late_driver(opts, res, work):
    """The robot comes up after mergebed (the issue's lost commands): the run waits for the
    bridge's route, then goes; the commands sent before it are counted."""
    c = Case(opts, res, "driver-after-mergebed", work)
    try:
        robots = c.dir / "robots.toml"
        text = robots_file(robots, c.port, "/", 60)
        start = robot_start(text)
        c.bridge("/")
        run, out = c.run(robots, "event", 150)
        # mergebed's robot plant is up and sending once it prints where the robot waits.
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and "behind its road's origin" not in run.stderr():
            time.sleep(0.2)
        c.check("mergebed's robot plant started before the robot", "behind its road's origin" in run.stderr())
        time.sleep(2.0)
        robot = c.robot("/limo3/cmd_vel", "/vrpn_mocap/limo3/pose", start)
        code, _ = c.finish(run, 200)
        c.check("mergebed run exits 0", code == 0, f"exit {code}; {run.err_path}")
        c.check("mergebed waited for the command subscriber",
                "robots: still no subscriber of robot limo3's command topic /limo3/cmd_vel" in run.stderr(),
                str(run.err_path))
        check_report(c, out / "report.json", "event",
                     lambda lost, sent: (lost is not None and 0 < lost < sent, "> 0 (sent before the route)"))
    finally:
        c.stop_all()


CASES = {
    "both": case_both_modes,
    "namespace": case_bridge_namespace,
    "no-driver": case_no_driver,
    "late-driver": case_late_driver,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bridge", required=True, help="the zenoh-bridge-ros2dds binary (interop/bridge)")
    ap.add_argument("--python", default=sys.executable, help="a Python with cyclonedds")
    ap.add_argument("--mergebed", default=str(ROOT / "target" / "release" / "mergebed"))
    ap.add_argument("--domain", type=int, default=int(os.environ.get("INTEROP_DDS_DOMAIN", "17")))
    ap.add_argument("--only", choices=sorted(CASES), action="append")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    opts = ap.parse_args()
    for what, path in [("--bridge", opts.bridge), ("--mergebed", opts.mergebed), ("--python", opts.python)]:
        if not (os.path.isfile(path) and os.access(path, os.X_OK)):
            raise SystemExit(f"interop: {what} {path}: not an executable file")
    work = Path(tempfile.mkdtemp(prefix="mergebed-interop-"))
    res = Results()
    t0 = time.monotonic()
    try:
        for name in opts.only or list(CASES):
            t = time.monotonic()
            try:
                CASES[name](opts, res, work)
            except Exception as e:  # a case that breaks is a failure, not the end of the others
                res.check(name, "runs to its end", False, f"{type(e).__name__}: {e}")
            print(f"      {name}: {time.monotonic() - t:.1f} s", flush=True)
    finally:
        if res.failed or opts.keep:
            print(f"interop: logs in {work}", flush=True)
        else:
            shutil.rmtree(work, ignore_errors=True)
    print(f"interop: {time.monotonic() - t0:.0f} s", flush=True)
    print(f"interop: {res.passed} passed, {res.failed} failed", flush=True)
    return 1 if res.failed else 0


if __name__ == "__main__":
    sys.exit(main())
