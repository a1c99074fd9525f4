"""A controller that answers badly on purpose, for tests/e2e/python.rs: of every 8 decisions,
7 get a reply the vehicle must refuse (each for another reason) and 1 a good one (hold speed,
report). It returns raw bytes where a Reply cannot say what it means to send."""

from __future__ import annotations

import json

from mergebed_controller import SCHEMA, Controller, Query, Reply


class BadReplies(Controller):
    def decide(self, q: Query):
        body = {"schema": SCHEMA, "vehicle": q.vehicle, "decision": q.decision, "u": 0.0,
                "report": True}
        kind = q.decision % 8
        if kind == 0:
            body["u"] = float("nan")  # json.dumps writes NaN
        elif kind == 1:
            body["u"] = 5.0 * self.model.u_max
        elif kind == 2:
            body["vehicle"] = q.vehicle + 100
        elif kind == 3:
            body["decision"] = q.decision - 1
        elif kind == 4:
            return b"not json"
        elif kind == 5:
            body["schema"] = "mergebed-controller/9"
        elif kind == 6:
            raise RuntimeError("a controller's bug")
        else:
            return Reply(u=0.0, report=True)
        return json.dumps(body).encode()
