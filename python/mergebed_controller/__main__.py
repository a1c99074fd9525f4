"""The runner: serves a controller class to the vehicles of a run over Zenoh.

    python -m mergebed_controller --connect tcp/127.0.0.1:7447 [--run RUN] FILE.py
    python -m mergebed_controller --secure CERTS --connect tls/localhost:7447 FILE.py

FILE.py defines one subclass of mergebed_controller.Controller (or names it ``CONTROLLER``).
The runner declares a queryable on ``mergebed/<run>/control/*`` (every run's by default) and
answers each vehicle's queries with the decisions of that vehicle's own instance. It stops on
SIGINT or SIGTERM and prints what it served.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import json
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

import zenoh

from . import SCHEMA, Controller, encode_reply, parse_query


def load_controller(path: Path) -> type[Controller]:
    spec = importlib.util.spec_from_file_location(path.stem, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    named = getattr(module, "CONTROLLER", None)
    if named is not None:
        return named
    found = [
        c
        for _, c in inspect.getmembers(module, inspect.isclass)
        if issubclass(c, Controller) and c is not Controller and c.__module__ == module.__name__
    ]
    if len(found) != 1:
        names = ", ".join(c.__name__ for c in found) or "none"
        raise SystemExit(
            f"{path}: define exactly one Controller subclass, or name one CONTROLLER (found {names})"
        )
    return found[0]


def parse_vehicles(text: str | None) -> set[int] | None:
    if not text:
        return None
    try:
        return {int(v) for v in text.split(",")}
    except ValueError:
        raise SystemExit(f"--vehicles {text!r}: give vehicle ids, e.g. --vehicles 1,3")


class Server:
    """Answers the queries of `mergebed/<run>/control/<vehicle>`, one controller per vehicle."""

    def __init__(self, cls: type[Controller], vehicles: set[int] | None) -> None:
        self.cls = cls
        self.vehicles = vehicles
        self.controllers: dict[tuple[str, int], Controller] = {}
        self.lock = threading.Lock()
        self.served = 0
        self.errors = 0
        self.decide_s: list[float] = []

    def handle(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        parts = key.split("/")
        try:
            run, vehicle = parts[1], int(parts[3])
        except (IndexError, ValueError):
            query.reply_err(f"not a control key: {key}")
            return
        if self.vehicles is not None and vehicle not in self.vehicles:
            return  # another controller process serves it
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if not payload:
            # A probe: the vehicle asks whether anyone serves it before it joins the run.
            query.reply(query.key_expr, json.dumps({"schema": SCHEMA, "ready": True}))
            return
        try:
            q = parse_query(payload)
            with self.lock:
                c = self.controllers.get((run, vehicle))
                # Decision 1 is a vehicle's first: a new run under the same id (a certificate
                # set used again) starts afresh.
                if c is None or q.decision == 1:
                    c = self.cls(vehicle, q.model)
                    self.controllers[(run, vehicle)] = c
                started = time.perf_counter()
                r = c.decide(q)
                self.decide_s.append(time.perf_counter() - started)
                self.served += 1
            # A Reply, or bytes sent as they are (for tests of the vehicle's checks).
            payload = r if isinstance(r, (bytes, bytearray)) else encode_reply(q, r)
            query.reply(query.key_expr, bytes(payload))
        except Exception as e:  # a controller's bug: the vehicle holds its control and counts it
            self.errors += 1
            traceback.print_exc()
            query.reply_err(f"{type(e).__name__}: {e}")

    def summary(self) -> str:
        d = sorted(self.decide_s)
        p50 = d[len(d) // 2] * 1e3 if d else float("nan")
        return (
            f"served {self.served} decisions for {len(self.controllers)} vehicle(s), "
            f"{self.errors} error(s); decide p50 {p50:.3f} ms"
        )


def secure_config(conf: zenoh.Config, certs: Path, connect: list[str], run: str):
    """Mutual TLS with the set's `controller` certificate; the set's run id and vehicles."""
    try:
        manifest = json.loads((certs / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"--secure {certs}: no certificate set here ({e})")
    files = {i["name"]: i for i in manifest.get("identities", [])}
    if "controller" not in files:
        raise SystemExit(f"--secure {certs}: the set has no `controller` identity: make a new "
                         "one with this mergebed (`mergebed certs`)")
    for e in connect:
        if not e.startswith("tls/"):
            raise SystemExit(f"--connect {e}: a secure run's links are tls/HOST:PORT")
    if run not in ("*", manifest["run_id"]):
        raise SystemExit(f"--run {run}: the certificates are for run {manifest['run_id']}")
    me = files["controller"]

    def inside(name: str) -> str:
        # The manifest names files of its own folder: a name that would leave it (a path, an
        # absolute one, `..`) is a planted set, not one `mergebed certs` wrote.
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise SystemExit(f"--secure {certs}: manifest.json names {name!r}, not a file of the set")
        return str(certs / name)

    ca, cert, key = inside(manifest["ca"]), inside(me["cert"]), inside(me["key"])
    tls = "transport/link/tls"
    conf.insert_json5("transport/link/protocols", '["tls"]')
    conf.insert_json5(f"{tls}/root_ca_certificate", json.dumps(ca))
    conf.insert_json5(f"{tls}/enable_mtls", "true")
    conf.insert_json5(f"{tls}/verify_name_on_connect", "true")
    conf.insert_json5(f"{tls}/connect_certificate", json.dumps(cert))
    conf.insert_json5(f"{tls}/connect_private_key", json.dumps(key))
    return manifest["run_id"], [int(v) for v in manifest["vehicles"]]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mergebed_controller", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("controller", type=Path, help="a Python file defining a Controller subclass")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="the run's Zenoh router, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--run", default="*", help="the run id to serve (default: any run)")
    ap.add_argument("--vehicles", help="serve only these vehicles, e.g. 1,3 (default: all)")
    ap.add_argument("--secure", type=Path, metavar="DIR",
                    help="a secure run's certificate set (`mergebed certs`, or the run folder's "
                         "certs/): mutual TLS as its `controller` identity, whose rights are "
                         "the vehicles' decision queries only; the run id is the set's")
    a = ap.parse_args(argv)
    if not a.connect:
        ap.error("give --connect ENDPOINT (the launcher's --listen endpoint)")
    if "/" in a.run or not a.run:
        ap.error(f"--run {a.run!r}: a run id has no '/'")
    cls = load_controller(a.controller)
    server = Server(cls, parse_vehicles(a.vehicles))

    conf = zenoh.Config()
    vehicles = None
    if a.secure is not None:
        a.run, vehicles = secure_config(conf, a.secure, a.connect, a.run)
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    conf.insert_json5("connect/timeout_ms", "30000")
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    if vehicles is None:
        keys = [f"mergebed/{a.run}/control/*"]
    else:
        # A secure run's rules allow this identity each vehicle's key, not a wildcard over them.
        wanted = server.vehicles if server.vehicles is not None else set(vehicles)
        keys = [f"mergebed/{a.run}/control/{v}" for v in sorted(wanted & set(vehicles))]
    queryables = [session.declare_queryable(k, server.handle) for k in keys]
    print(f"serving {cls.__name__} on {', '.join(keys)}", flush=True)

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):
        pass
    for q in queryables:
        q.undeclare()
    session.close()
    print(server.summary(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
