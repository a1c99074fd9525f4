//! `control.kind = "idm"`: the intelligent driver model (Treiber, Hennecke and Helbing, *Congested
//! traffic states in empirical observations and microscopic simulations*, Phys. Rev. E 62, 1805,
//! 2000), a human-like baseline that is not OCBF.
//!
//! It senses what a driver, or a radar, would: the gap to the body in front on its lane and that
//! body's speed, and the same of the nearest vehicle on the other road closer to the merging point,
//! projected onto its own road (the virtual leader of car-following merge models); both with the
//! scenario's measurement noise (`mergebed_common::sensor`). It uses no V2I: it never reports its
//! state and ignores the coordinator's neighbour updates, so its V2I messages are its commands and
//! the index updates it is sent. It follows whichever of the two is nearer:
//!
//!   u = a [1 - (v / v0)^delta - (s*(v, dv) / s)^2],   s* = s0 + max(0, v T + v dv / (2 sqrt(a b)))
//!
//! with s the gap, dv = v - v_leader, clamped into [u_min, u_max]; with nothing in front, the free
//! road term alone. It decides at entry and on the Delta grid (a driver's reaction period), like
//! time-driven control. Parameters (`[control.idm]`, each optional; `Model::idm`): v0 = v_max,
//! T = safety.phi (the paper's time headway), s0 = safety.delta (2 m, Treiber's, when delta = 0),
//! a = 0.73 and b = 1.67 m/s^2 (Treiber's highway values, capped at u_max and |u_min|),
//! delta = 4.

use crate::grid::EntryAndGrid;
use mergebed_common::controller::{Controller, Decision, Situation};
use mergebed_common::model::{IdmParams, Model};
use mergebed_protocol::wire::Echo;
use mergebed_protocol::Clock;

pub struct Idm {
    model: Model,
    when: EntryAndGrid,
}

impl Idm {
    pub fn new(clock: Clock, model: &Model) -> Idm {
        Idm {
            model: model.clone(),
            when: EntryAndGrid::new(clock),
        }
    }
}

/// The IDM acceleration at speed `v` behind `leader` (none: a free road), unclamped.
pub fn acceleration(p: &IdmParams, v: f64, leader: Option<Echo>) -> f64 {
    let free = p.a * (1.0 - (v.max(0.0) / p.v0).powf(p.exponent));
    let Some(l) = leader else { return free };
    if l.gap <= 0.0 {
        return f64::NEG_INFINITY;
    }
    let dv = v - l.v;
    let wanted = p.s0 + (v * p.t_headway + v * dv / (2.0 * (p.a * p.b).sqrt())).max(0.0);
    free - p.a * (wanted / l.gap).powi(2)
}

/// The nearer of the two echoes.
fn nearer(a: Option<Echo>, b: Option<Echo>) -> Option<Echo> {
    match (a, b) {
        (Some(x), Some(y)) => Some(if y.gap < x.gap { y } else { x }),
        (x, y) => x.or(y),
    }
}

impl Controller for Idm {
    fn decide(&mut self, s: &Situation) -> Decision {
        let (decides, events) = self.when.at(s.tick, &self.model);
        if !decides || s.departed {
            return Decision {
                events,
                ..Decision::default()
            };
        }
        let m = &self.model;
        // No reading yet (realtime: it comes on its own key and may trail the first
        // measurement; or a plant that sends none): it does not drive blind, it slows at the
        // comfortable deceleration until it sees.
        let u = match s.sensed {
            Some(x) => acceleration(&m.idm, s.own.v, nearer(x.ahead, x.beside)),
            None => -m.idm.b,
        }
        .clamp(m.u_min, m.u_max);
        Decision {
            command: Some(u),
            events,
            ..Decision::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> IdmParams {
        let s = mergebed_common::testing::table1_paper();
        Model::from_scenario(&s).idm
    }

    #[test]
    fn with_no_reading_it_slows_at_the_comfortable_deceleration() {
        use mergebed_protocol::wire::{Measurement, Sensed};
        use mergebed_protocol::Road;
        let s = mergebed_common::testing::lab5();
        let m = Model::from_scenario(&s);
        let mut c = Idm::new(Clock::Realtime, &m);
        let mut at = Situation::measured(Measurement {
            vehicle: 1,
            road: Road::Main,
            tick: 2,
            t: 0.03,
            x: 0.1,
            v: 0.5,
            departed: false,
            stamp_us: 0,
        });
        let d = c.decide(&at);
        assert_eq!(
            (d.command, d.report, d.events.entry),
            (Some(-m.idm.b), false, 1)
        );
        // Seeing an empty road, it speeds up (the next Delta period).
        at.tick = 6;
        at.sensed = Some(Sensed {
            vehicle: 1,
            tick: 6,
            ahead: None,
            beside: None,
        });
        assert!(c.decide(&at).command.unwrap() > 0.0);
    }

    #[test]
    fn free_road_accelerates_to_the_desired_speed_and_no_further() {
        let p = params();
        assert!((acceleration(&p, 0.0, None) - p.a).abs() < 1e-12);
        assert!(acceleration(&p, 0.5 * p.v0, None) > 0.0);
        assert!(acceleration(&p, p.v0, None).abs() < 1e-12);
        assert!(acceleration(&p, 1.1 * p.v0, None) < 0.0);
    }

    #[test]
    fn it_brakes_behind_a_slower_or_closer_leader_and_stops_short_of_a_standing_one() {
        let p = params();
        let v = 20.0;
        let far = acceleration(&p, v, Some(Echo { gap: 200.0, v }));
        let near = acceleration(&p, v, Some(Echo { gap: 30.0, v }));
        let closing = acceleration(&p, v, Some(Echo { gap: 30.0, v: 10.0 }));
        assert!(far > near && near > closing, "{far} {near} {closing}");
        assert!(closing < -p.b);
        // At the standstill distance behind a standing leader, standing: no creeping on.
        let stand = acceleration(&p, 0.0, Some(Echo { gap: p.s0, v: 0.0 }));
        assert!(stand.abs() < 1e-12, "{stand}");
        assert_eq!(
            acceleration(&p, 1.0, Some(Echo { gap: 0.0, v: 0.0 })),
            f64::NEG_INFINITY
        );
        assert_eq!(
            nearer(
                Some(Echo { gap: 5.0, v: 1.0 }),
                Some(Echo { gap: 3.0, v: 2.0 })
            ),
            Some(Echo { gap: 3.0, v: 2.0 })
        );
    }
}
