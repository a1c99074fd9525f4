"""A minimal non-OCBF baseline: track the reference speed, and brake when a neighbour is closer
than the safe headway. No QP, no CBF: a few lines to start from.

- cruise: u = k (v_ref - v), v_ref the scenario's optimal exit speed is not known here, so the
  vehicle aims at its entry speed raised towards v_max, with gain 1/s;
- rear end: if x_leader - x < phi v + delta + margin, brake at u_min;
- merge: the same against the merge neighbour, with the merging headway phi x v / L.

It decides at entry and then once per Delta period (the first decision of each), and reports at
each decision (its followers need its state).
Unsafe by design on dense traffic (the margin is fixed, not a barrier): run it with
``control.shield = true`` to see the shield at work.
"""

from __future__ import annotations

from mergebed_controller import Controller, Query, Reply

MARGIN = 0.1  # m


class HoldGap(Controller):
    last_slot = None

    def decide(self, q: Query) -> Reply:
        m = self.model
        slot = q.tick // m.qp_every
        if self.last_slot is not None and slot <= self.last_slot:
            return Reply()
        self.last_slot = slot
        if q.own.departed:
            return Reply(report=q.last_report is None or q.last_report.tick != q.own.tick)
        x, v = q.own.x, q.own.v
        target = min(m.v_max, max(q.entry.v, 0.5 * m.v_max))
        u = 1.0 * (target - v)
        if q.leader is not None and q.leader.x - x < m.phi * v + m.delta + MARGIN:
            u = m.u_min
        if q.merge is not None and q.merge.x - x < m.phi * x * v / m.road_length + m.delta + MARGIN:
            u = m.u_min
        return Reply(u=min(max(u, m.u_min), m.u_max), report=True)
