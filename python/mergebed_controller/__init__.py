"""Controllers for mergebed, written in Python.

A vehicle of a run whose scenario says ``control.kind = "external"`` hands each decision to an
outside process: one Zenoh query per decision on ``mergebed/<run>/control/<vehicle>``, with the
JSON of PROTOCOL.md ("External controllers"; schema ``mergebed-controller/1``). This package is
that outside process: subclass :class:`Controller`, give the file to the runner::

    python -m mergebed_controller --connect tcp/127.0.0.1:7447 examples/ocbf_time.py

and it serves every vehicle of the run, one instance of your class per vehicle.

A controller sees what the vehicle process knows (its measurements, its entry, its place in the
queue, its neighbours' reports as the coordinator routed them, its last report, the control in
force, the scenario's parameters) and never ground truth. It answers with a :class:`Reply`: the
control to hold (or ``None``: keep the one in force), whether to publish the vehicle's state now
(V2I: its followers learn of it only then), and optionally the outcome of the QP it solved.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Optional

SCHEMA = "mergebed-controller/1"

__all__ = ["SCHEMA", "Controller", "Query", "Reply", "parse_query", "encode_reply"]


def _namespace(value: Any) -> Any:
    """JSON objects as attribute namespaces (``q.own.x``), lists and scalars as they are."""
    if isinstance(value, dict):
        return SimpleNamespace(**{k: _namespace(v) for k, v in value.items()})
    if isinstance(value, list):
        return [_namespace(v) for v in value]
    return value


@dataclass(frozen=True)
class Query:
    """One decision a vehicle asks for (PROTOCOL.md, "External controllers", the query)."""

    vehicle: int
    decision: int
    mode: str  # "event" or "time": the run's mode
    clock: str  # "lockstep" or "realtime"
    tick: int  # the instant decided at
    own: SimpleNamespace  # tick, t, road, x, v, departed
    entry: Optional[SimpleNamespace]  # t, x, v of its first measurement
    place: Optional[SimpleNamespace]  # index, leader, merge (vehicle ids or None)
    leader: Optional[SimpleNamespace]  # vehicle, x, v: the leader's latest report
    merge: Optional[SimpleNamespace]  # vehicle, x, v: the merge neighbour's latest report
    last_report: Optional[SimpleNamespace]  # tick, x, v: what it last reported of itself
    u: float  # the control in force
    model: SimpleNamespace  # the scenario's road, limits and parameters


@dataclass(frozen=True)
class Reply:
    """What to do. ``u``: the control to hold from now on (m/s^2, within [u_min, u_max]), or
    None to keep the one in force. ``report``: publish the vehicle's state now. ``qp``:
    "solved", "infeasible" or "failed" if a QP was solved at this decision (the report counts
    them), else None."""

    u: Optional[float] = None
    report: bool = False
    qp: Optional[str] = None


class Controller:
    """One vehicle's controller. The runner makes one instance per vehicle (``cls(vehicle,
    model)``) at its first query and calls :meth:`decide` for each of its decisions, in order."""

    def __init__(self, vehicle: int, model: SimpleNamespace) -> None:
        self.vehicle = vehicle
        self.model = model

    def decide(self, q: Query) -> Reply:
        raise NotImplementedError


def parse_query(payload: bytes) -> Query:
    """A query's JSON payload as a :class:`Query`; ValueError when it is not this schema."""
    d = json.loads(payload)
    if d.get("schema") != SCHEMA:
        raise ValueError(f"schema {d.get('schema')!r}, this package speaks {SCHEMA!r}")
    fields = {k: _namespace(d.get(k)) for k in Query.__dataclass_fields__}
    return Query(**fields)


def encode_reply(q: Query, r: Reply) -> bytes:
    """The reply to ``q`` as the JSON the vehicle reads."""
    body = {
        "schema": SCHEMA,
        "vehicle": q.vehicle,
        "decision": q.decision,
        "u": None if r.u is None else float(r.u),
        "report": bool(r.report),
    }
    if r.qp is not None:
        body["qp"] = r.qp
    return json.dumps(body, allow_nan=True).encode()
