//! `control.kind = "external"`: the vehicle's side of a controller that answers over Zenoh
//! (PROTOCOL.md, "External controllers"; the schema is `mergebed_common::external`).
//!
//! At a decision point the vehicle asks ([`Remote::ask`]) and its driver sends the query; what
//! came of it (the reply, or none in time, or nobody serving the key) comes back as an input,
//! which [`Remote::answer`] turns into the [`Decision`] the vehicle applies, as it applies a
//! local controller's. So the role stays a pure state machine, a recording holds the replies,
//! and a replay gives the vehicle the same ones. One query is out at a time: in lockstep the
//! vehicle acknowledges its instant only once the answer is in (the run waits for it); in
//! realtime decisions due meanwhile wait for it, then the vehicle decides once on everything
//! new.
//!
//! A refused reply (malformed, another schema, vehicle or decision, a control that is not
//! finite or out of bounds) and a late one leave the control in force: nothing the vehicle has
//! not checked reaches the plant. No controller at all (the query ended with no reply; in
//! lockstep also no reply within `control.external.timeout_s`) is a fault: the vehicle applies
//! `plant.lost_fallback`, as a plant does for a lost vehicle process, and keeps asking; the
//! first valid reply ends the fault.

use mergebed_common::controller::{Decision, Situation, Solve};
use mergebed_common::external::{
    check_reply, ControllerLoss, ControllerModel, Entry, ExternalCounts, Query,
};
use mergebed_common::model::Model;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{ControlQuery, ControlReply, ReplyOutcome};
use mergebed_protocol::{Clock, Mode, Rejection, VehicleId};

/// A decision asked and not yet answered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Awaiting {
    pub decision: u32,
    pub tick: Tick,
    pub situation: Situation,
}

pub struct Remote {
    model: ControllerModel,
    mode: Mode,
    clock: Clock,
    decisions: u32,
    awaiting: Option<Awaiting>,
    pub counts: ExternalCounts,
    pub losses: Vec<ControllerLoss>,
}

impl Remote {
    pub fn new(mode: Mode, clock: Clock, model: &Model) -> Remote {
        Remote {
            model: ControllerModel::of(model),
            mode,
            clock,
            decisions: 0,
            awaiting: None,
            counts: ExternalCounts::default(),
            losses: Vec::new(),
        }
    }

    /// A query is out.
    pub fn is_awaiting(&self) -> bool {
        self.awaiting.is_some()
    }

    /// The query for a decision at `s.tick`, `u` in force.
    pub fn ask(
        &mut self,
        vehicle: VehicleId,
        s: &Situation,
        entry: Option<Entry>,
        u: f64,
    ) -> ControlQuery {
        self.decisions += 1;
        self.counts.queries += 1;
        self.awaiting = Some(Awaiting {
            decision: self.decisions,
            tick: s.tick,
            situation: *s,
        });
        let body = Query::new(
            vehicle,
            self.decisions,
            self.mode,
            self.clock,
            s,
            entry,
            u,
            &self.model,
        )
        .to_json();
        ControlQuery {
            vehicle,
            decision: self.decisions,
            tick: s.tick,
            body,
            brief: self.open_loss().is_some(),
        }
    }

    /// What came of the query out: the decision it asked about and what to do.
    pub fn answer(
        &mut self,
        vehicle: VehicleId,
        r: &ControlReply,
        m: &Model,
    ) -> Result<(Awaiting, Decision), Rejection> {
        if r.vehicle != vehicle {
            return Err(Rejection::NotMine(r.vehicle));
        }
        let Some(a) = self.awaiting.filter(|a| a.decision == r.decision) else {
            return Err(Rejection::Stale);
        };
        self.awaiting = None;
        let decision = match &r.outcome {
            ReplyOutcome::Reply(bytes) => match check_reply(bytes, vehicle, a.decision, m) {
                Ok(reply) => {
                    self.counts.replies += 1;
                    if let Some(open) = self.open_loss() {
                        open.back_tick = Some(a.tick);
                    }
                    Decision {
                        command: reply.u,
                        report: reply.report,
                        solve: reply.qp.map(|status| Solve {
                            status,
                            records: Vec::new(),
                            infeasible_in_safe_set: false,
                        }),
                        ..Decision::default()
                    }
                }
                Err(why) => {
                    self.refuse(why.reason());
                    Decision::default()
                }
            },
            ReplyOutcome::Error(_) => {
                self.refuse("error");
                Decision::default()
            }
            ReplyOutcome::TooLarge(_) => {
                self.refuse("too_large");
                Decision::default()
            }
            ReplyOutcome::Late if !self.clock.is_lockstep() => {
                self.counts.late += 1;
                Decision::default()
            }
            ReplyOutcome::Late | ReplyOutcome::NoController => {
                self.counts.unanswered += 1;
                self.lost(a.tick, m)
            }
        };
        Ok((a, decision))
    }

    fn refuse(&mut self, reason: &str) {
        *self.counts.refused.entry(reason.to_string()).or_default() += 1;
    }

    /// The fault in progress: the controller has not answered since.
    fn open_loss(&mut self) -> Option<&mut ControllerLoss> {
        self.losses.last_mut().filter(|l| l.back_tick.is_none())
    }

    /// No controller answered at `tick`: a fault begins (unless one is open), and the body
    /// follows `plant.lost_fallback`.
    fn lost(&mut self, tick: Tick, m: &Model) -> Decision {
        if self.open_loss().is_some() {
            return Decision::default();
        }
        self.losses.push(ControllerLoss {
            detected_tick: tick,
            back_tick: None,
        });
        Decision {
            command: m.lost_fallback.command(m.u_min),
            ..Decision::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::qp::QpStatus;
    use mergebed_protocol::wire::Measurement;
    use mergebed_protocol::Road;

    fn model(overrides: &[&str]) -> Model {
        let s = mergebed_common::testing::lab5()
            .with_overrides(&overrides.iter().map(|s| s.to_string()).collect::<Vec<_>>())
            .unwrap();
        Model::from_scenario(&s)
    }

    fn situation(tick: Tick) -> Situation {
        Situation::measured(Measurement {
            vehicle: 2,
            road: Road::Main,
            tick,
            t: tick as f64 / 60.0,
            x: 1.0,
            v: 0.5,
            departed: false,
            stamp_us: 0,
        })
    }

    fn reply(decision: u32, outcome: ReplyOutcome) -> ControlReply {
        ControlReply {
            vehicle: 2,
            decision,
            tick: 0,
            outcome,
        }
    }

    fn json(decision: u32, u: &str) -> ReplyOutcome {
        ReplyOutcome::Reply(
            format!(
                r#"{{"schema":"mergebed-controller/1","vehicle":2,"decision":{decision},"u":{u},"report":true,"qp":"solved"}}"#
            )
            .into_bytes(),
        )
    }

    #[test]
    fn a_reply_answers_only_the_decision_asked_and_bad_ones_hold_the_control() {
        let m = model(&[]);
        let mut r = Remote::new(Mode::Time, Clock::Lockstep, &m);
        let q = r.ask(2, &situation(6), None, 0.0);
        assert_eq!((q.vehicle, q.decision, q.tick), (2, 1, 6));
        assert!(r.is_awaiting());
        // Another vehicle's, or another decision's: refused, still awaiting.
        let other = ControlReply {
            vehicle: 3,
            ..reply(1, json(1, "0.5"))
        };
        assert_eq!(r.answer(2, &other, &m), Err(Rejection::NotMine(3)));
        assert_eq!(
            r.answer(2, &reply(2, json(2, "0.5")), &m),
            Err(Rejection::Stale)
        );
        let (a, d) = r.answer(2, &reply(1, json(1, "0.5")), &m).unwrap();
        assert_eq!(a.tick, 6);
        assert_eq!((d.command, d.report), (Some(0.5), true));
        assert_eq!(d.solve.unwrap().status, QpStatus::Solved);
        assert!(!r.is_awaiting());
        // A reply twice: the second is stale.
        assert_eq!(
            r.answer(2, &reply(1, json(1, "0.5")), &m),
            Err(Rejection::Stale)
        );
        // Out of bounds, NaN, a body naming an old decision: held, counted by reason.
        for (u, body_decision) in [("9.0", 2), ("NaN", 3), ("0.1", 3)] {
            let q = r.ask(2, &situation(12), None, 0.5);
            let (_, d) = r
                .answer(2, &reply(q.decision, json(body_decision, u)), &m)
                .unwrap();
            assert_eq!(d, Decision::default(), "{u}");
        }
        let reasons: Vec<(&str, u64)> = r
            .counts
            .refused
            .iter()
            .map(|(k, n)| (k.as_str(), *n))
            .collect();
        assert_eq!(
            reasons,
            [("not_finite", 1), ("old_decision", 1), ("out_of_bounds", 1)]
        );
        assert_eq!((r.counts.queries, r.counts.replies), (4, 1));
    }

    #[test]
    fn no_controller_is_a_fault_with_the_fallback_and_a_valid_reply_ends_it() {
        let m = model(&["plant.lost_fallback=\"brake\""]);
        let mut r = Remote::new(Mode::Time, Clock::Realtime, &m);
        let q = r.ask(2, &situation(6), None, 0.3);
        let (_, d) = r
            .answer(2, &reply(q.decision, ReplyOutcome::Late), &m)
            .unwrap();
        // Realtime, late: held, not a fault.
        assert_eq!((d.command, r.counts.late), (None, 1));
        assert!(r.losses.is_empty());
        let q = r.ask(2, &situation(8), None, 0.3);
        let (_, d) = r
            .answer(2, &reply(q.decision, ReplyOutcome::NoController), &m)
            .unwrap();
        assert_eq!(d.command, Some(m.u_min));
        // Still gone: it asks briefly, nothing new is commanded, the fault stays one.
        let q = r.ask(2, &situation(10), None, m.u_min);
        assert!(q.brief);
        let (_, d) = r
            .answer(2, &reply(q.decision, ReplyOutcome::NoController), &m)
            .unwrap();
        assert_eq!(d.command, None);
        let q = r.ask(2, &situation(12), None, m.u_min);
        r.answer(2, &reply(q.decision, json(q.decision, "1.0")), &m)
            .unwrap();
        assert_eq!(
            r.losses,
            [ControllerLoss {
                detected_tick: 8,
                back_tick: Some(12)
            }]
        );
        assert_eq!(r.counts.unanswered, 2);
        // Back: full waits again; a reply too large to hand on is refused by its own reason.
        let q = r.ask(2, &situation(14), None, 1.0);
        assert!(!q.brief);
        let (_, d) = r
            .answer(2, &reply(q.decision, ReplyOutcome::TooLarge(1 << 20)), &m)
            .unwrap();
        assert_eq!(d, Decision::default());
        assert_eq!(r.counts.refused.get("too_large"), Some(&1));
        // Lockstep: a late reply is a lost controller too.
        let mut r = Remote::new(Mode::Time, Clock::Lockstep, &m);
        let q = r.ask(2, &situation(6), None, 0.3);
        let (_, d) = r
            .answer(2, &reply(q.decision, ReplyOutcome::Late), &m)
            .unwrap();
        assert_eq!((d.command, r.losses.len()), (Some(m.u_min), 1));
    }
}
