"""The paper's time-driven OCBF, in Python with cvxopt, from docs/model.md.

Sabouni et al. (arXiv 2306.01871): each vehicle tracks the unconstrained optimal reference
(computed once, at its entry) with a QP over z = (u, e),

    min (u - u_ref)^2 / 2 + lambda e^2
    s.t. the rear-end and merging CBF rows, the speed rows, the soft CLF row, u_min <= u <= u_max,

solved every Delta (on the shared grid: every qp_every ticks) and at entry, with u held in
between; each solve reports the vehicle's measured state (V2I). Past the merging point nothing is
controlled, but the vehicle still reports on the grid. An infeasible QP falls back to u_min. A
vehicle that knows a neighbour but not yet its state brakes. This is the paper's row set
(`control.rows = "paper"`); the braking-aware rows are not written here.

On lockstep lab-5 it gives what mergebed's own time-driven controller gives (tests/e2e/python.rs
checks the completions, the violations and that the controls agree within 1e-3).
"""

from __future__ import annotations

import numpy as np
from cvxopt import matrix, solvers

from mergebed_controller import Controller, Query, Reply

solvers.options["show_progress"] = False
# Tighter than cvxopt's defaults: the controls are compared with mergebed's exact solver.
solvers.options["abstol"] = 1e-10
solvers.options["reltol"] = 1e-10
solvers.options["feastol"] = 1e-10


class Reference:
    """u*(t) = a t + b, v*(t) = a t^2/2 + b t + c; docs/model.md, "The reference u_ref"."""

    def __init__(self, t0: float, v0: float, length: float, beta: float) -> None:
        tau = travel_time(v0, length, beta)
        self.a = 3.0 * (v0 * tau - length) / tau**3
        self.tm = t0 + tau
        self.b = -self.a * self.tm
        self.c = v0 - self.a * t0 * t0 / 2.0 - self.b * t0

    def v(self, t: float) -> float:
        return self.a * t * t / 2.0 + self.b * t + self.c

    def target(self, t: float, m) -> tuple[float, float]:
        if t >= self.tm:
            u, v = 0.0, self.v(self.tm)
        else:
            u, v = self.a * t + self.b, self.v(t)
        return min(max(u, m.u_min), m.u_max), min(max(v, m.v_min), m.v_max)


def travel_time(v0: float, length: float, beta: float) -> float:
    """tau: the root of 2 beta tau^4 = 3 (v0 tau - L)(v0 tau - 3L) in (0, L/v0), by bisection."""
    if v0 <= 0.0:
        return (9.0 * length * length / (2.0 * beta)) ** 0.25
    if beta == 0.0:
        return length / v0

    def f(tau: float) -> float:
        return 2.0 * beta * tau**4 - 3.0 * (v0 * tau - length) * (v0 * tau - 3.0 * length)

    lo, hi = 0.0, length / v0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if f(mid) < 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def rows(q: Query, m) -> list[tuple[float, float]]:
    """The CBF rows as (lg, lf + gamma): each says lf + lg u + gamma >= 0 (docs/model.md, "CBF
    and CLF rows")."""
    x, v = q.own.x, q.own.v
    out = []
    if q.leader is not None:  # b1 = x_l - x - phi v - delta
        b1 = q.leader.x - x - m.phi * v - m.delta
        out.append((-m.phi, (q.leader.v - v) + m.k[0] * b1))
    if q.merge is not None:  # b2 = x_c - x - phi x v / L - delta
        L = m.road_length
        b2 = q.merge.x - x - m.phi * x * v / L - m.delta
        out.append((-m.phi * x / L, (q.merge.v - v - m.phi * v * v / L) + m.k[1] * b2))
    out.append((-1.0, m.k[2] * (m.v_max - v)))  # b3 = v_max - v
    out.append((1.0, m.k[3] * (v - m.v_min)))  # b4 = v - v_min
    return out


def solve(q: Query, reference: Reference, m) -> tuple[float, str]:
    u_ref, v_ref = reference.target(q.own.t, m)
    cbf = rows(q, m)
    # Infeasibility comes from the rows in u alone (the CLF row has its slack): they make an
    # interval, which cvxopt's qp cannot certify empty, so check it first (tolerance 1e-9, as
    # mergebed's solver).
    lo, hi = m.u_min, m.u_max
    for lg, r in cbf:
        if lg > 0:
            lo = max(lo, -r / lg)
        elif lg < 0:
            hi = min(hi, -r / lg)
        elif r < -1e-9:
            return m.u_min, "infeasible"
    if lo > hi + 1e-9:
        return m.u_min, "infeasible"
    err = q.own.v - v_ref
    if hi - lo <= 1e-9:
        # A single point (within the tolerance): it is the answer; cvxopt would choke on it.
        c, rhs = 2.0 * err, -m.c3 * err * err
        lam = getattr(m, "lambda")
        free = u_ref if c * u_ref - rhs <= 0.0 else (u_ref + 2 * lam * c * rhs) / (1 + 2 * lam * c * c)
        return min(max(free, lo), hi), "solved"
    G = [[-lg, 0.0] for lg, _ in cbf] + [[2.0 * err, -1.0], [1.0, 0.0], [-1.0, 0.0]]
    h = [r for _, r in cbf] + [-m.c3 * err * err, m.u_max, -m.u_min]
    lam = getattr(m, "lambda")  # a Python keyword, so not m.lambda
    P = matrix(np.diag([1.0, 2.0 * lam]))
    sol = solvers.qp(P, matrix([-u_ref, 0.0]), matrix(np.array(G)), matrix(h))
    if sol["status"] != "optimal":
        return m.u_min, "failed"
    u = float(sol["x"][0])
    return min(max(u, m.u_min), m.u_max), "solved"


class OcbfTime(Controller):
    def __init__(self, vehicle, model) -> None:
        super().__init__(vehicle, model)
        if model.rows != "paper":
            raise ValueError(
                f"examples/ocbf_time.py writes the paper's rows only; this run has "
                f"control.rows = {model.rows!r}"
            )
        self.reference: Reference | None = None
        self.last_slot: int | None = None

    def due(self, q: Query) -> bool:
        """On the Delta grid: lockstep, every qp_every ticks; realtime, the first decision of each
        Delta period (inputs come when they come)."""
        m = self.model
        if q.clock == "lockstep":
            return q.tick % m.qp_every == 0
        slot = q.tick // m.qp_every
        if self.last_slot is None or slot > self.last_slot:
            self.last_slot = slot
            return True
        return False

    def decide(self, q: Query) -> Reply:
        m = self.model
        due = self.due(q)
        entry = self.reference is None
        if entry:
            v0 = min(max(q.entry.v, m.v_min), m.v_max)
            if m.beta == 0.0:
                v0 = max(v0, 1e-3)
            self.reference = Reference(q.entry.t, v0, m.road_length, m.beta)
        if not (due or entry):
            return Reply()
        if q.own.departed:
            # Past the merging point: nothing to control; report a measurement not yet reported.
            reported = q.last_report is not None and q.last_report.tick == q.own.tick
            return Reply(report=not reported)
        place = q.place
        unheard = place is not None and (
            (place.leader is not None and q.leader is None)
            or (place.merge is not None and q.merge is None)
        )
        if unheard:
            return Reply(u=m.u_min, report=True)
        u, status = solve(q, self.reference, m)
        return Reply(u=u, report=True, qp=status)
