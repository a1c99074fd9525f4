//! A safety shield for any controller (`control.shield`), as Robotarium's barrier certificates
//! wrap every user's controller: each command passes through the braking-aware CBF rows at the
//! measured states before it reaches the plant.
//!
//! The rows are the two that keep vehicles apart, rear-end (h1) and merging (h2); the speed
//! ceiling is the plant's (it saturates at v_max), so a command the shield changes is one that
//! safety changed. Each bounds u alone (docs/model.md, "Braking-aware rows"), so the closest
//! control that satisfies them both and the input bounds, the one-variable QP
//! `min (u - u_cmd)^2` over them, is `u_cmd` clamped to the interval they leave. Where they
//! leave none (a state outside their safe set: an entry closer than braking allows, say), the
//! shield brakes at u_min, as an infeasible QP's fallback does. Inside their safe set the
//! interval always holds u_min, so a shielded vehicle can always brake.
//!
//! The rows are those of the braking-aware time-driven QP, evaluated on the vehicle's own
//! measurement and its neighbours' latest reports: what a vehicle process knows, never truth.

use crate::dynamics::State;
use crate::model::Model;
use crate::ocbf::{plain_input, Neighbours};
use crate::qp::{ROW_MERGE, ROW_REAR};
use crate::reference::Target;
use crate::scenario::CbfRows;
use serde::{Deserialize, Serialize};

/// How far below a row's bound the interval may close before it counts as empty.
const TOLERANCE: f64 = 1e-9;

/// The shield of one vehicle.
#[derive(Debug, Clone)]
pub struct Shield {
    /// The run's model with the braking-aware rows.
    model: Model,
}

/// What the shield did with one command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shielded {
    /// The control that goes to the plant.
    pub u: f64,
    /// `|u - u_cmd|`: 0 when the command already kept every row.
    pub change: f64,
}

/// What a vehicle's shield did over a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ShieldCounts {
    /// Commands it passed.
    pub commands: u64,
    /// Commands it changed.
    pub changed: u64,
    /// The largest change, and the sum of all (for the mean).
    pub change_max: f64,
    pub change_sum: f64,
}

impl ShieldCounts {
    pub fn add(&mut self, s: &Shielded) {
        self.commands += 1;
        if s.change > 0.0 {
            self.changed += 1;
            self.change_max = self.change_max.max(s.change);
            self.change_sum += s.change;
        }
    }

    pub fn merge(&mut self, o: &ShieldCounts) {
        self.commands += o.commands;
        self.changed += o.changed;
        self.change_max = self.change_max.max(o.change_max);
        self.change_sum += o.change_sum;
    }
}

impl Shield {
    pub fn new(model: &Model) -> Shield {
        let mut model = model.clone();
        model.rows = CbfRows::BrakingAware;
        Shield { model }
    }

    /// Full braking: what the shield does when the vehicle knows it has a neighbour but has no
    /// report of it (no row can guard it).
    pub fn brake(&self, u_cmd: f64) -> Shielded {
        let u = self.model.u_min;
        Shielded {
            u,
            change: self.change(u, u_cmd),
        }
    }

    /// The closest control to `u_cmd` that keeps the braking-aware rows at `me` against the
    /// neighbours `nb` (a NaN or infinite command is treated as no command: full braking).
    pub fn filter(&self, u_cmd: f64, me: State, nb: &Neighbours) -> Shielded {
        let m = &self.model;
        // The rows do not depend on the target; only the CLF row would, and it is not used.
        let target = Target {
            u_ref: 0.0,
            v_ref: me.v,
        };
        let mut input = plain_input(State::new(me.x.max(0.0), me.v), nb, target, m);
        for (row, bound) in input.cbf.iter_mut().enumerate() {
            if row != ROW_REAR && row != ROW_MERGE {
                *bound = None;
            }
        }
        let (lo, hi, empty) = input.u_interval(TOLERANCE);
        // A row that is no number (an overflow on absurd inputs) bounds nothing it could be
        // trusted with: brake.
        let broken = input
            .cbf
            .iter()
            .flatten()
            .any(|b| !b.a.is_finite() || !b.r.is_finite());
        let empty = empty || broken;
        let (lo, hi) = (lo.max(m.u_min), hi.min(m.u_max));
        let u = if !u_cmd.is_finite() || empty || lo > hi + TOLERANCE {
            m.u_min
        } else {
            u_cmd.clamp(lo, hi.max(lo))
        };
        Shielded {
            u,
            change: self.change(u, u_cmd),
        }
    }

    /// `|u - u_cmd|`, and for a command that is no number the widest change there is.
    fn change(&self, u: f64, u_cmd: f64) -> f64 {
        if u_cmd.is_finite() {
            (u - u_cmd).abs()
        } else {
            self.model.u_max - self.model.u_min
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cbf::{braking_rear_row, h_rear};

    fn model() -> Model {
        Model::from_scenario(&crate::testing::table1_paper())
    }

    #[test]
    fn a_safe_command_passes_and_an_unsafe_one_is_cut_to_the_rows() {
        let m = model();
        let shield = Shield::new(&m);
        let me = State::new(100.0, 20.0);
        // Nobody ahead: full throttle is fine, even at the speed ceiling (the plant's).
        for v in [20.0, m.v_max] {
            let free = shield.filter(m.u_max, State::new(100.0, v), &Neighbours::default());
            assert_eq!(free.u, m.u_max);
            assert_eq!(free.change, 0.0);
        }
        // A slow leader close ahead: full throttle is cut to what its row allows, which the
        // braking-aware rear row then keeps with equality.
        // The leader just far enough ahead to be in the safe set (h1 a little above 0).
        let ahead = |d: f64| State::new(me.x + d, 10.0);
        let d = (0..4000)
            .map(|i| i as f64 * 0.05)
            .find(|d| h_rear(me, ahead(*d), &shield.model) > 0.5)
            .unwrap();
        let nb = Neighbours {
            leader: Some(ahead(d)),
            merge: None,
        };
        let cut = shield.filter(m.u_max, me, &nb);
        assert!(cut.u < m.u_max && cut.change > 0.0, "{cut:?}");
        let braking = braking_rear_row(me, nb.leader.unwrap(), &shield.model);
        assert!(
            braking.value(cut.u).abs() < 1e-6,
            "{}",
            braking.value(cut.u)
        );
        // Braking is always allowed inside the safe set, and left alone.
        let brake = shield.filter(m.u_min, me, &nb);
        assert_eq!(brake.change, 0.0);
    }

    #[test]
    fn outside_the_safe_set_or_on_a_bad_command_it_brakes() {
        let m = model();
        let shield = Shield::new(&m);
        let me = State::new(100.0, 30.0);
        let nb = Neighbours {
            leader: Some(State::new(101.0, 0.0)),
            merge: None,
        };
        assert_eq!(shield.filter(0.0, me, &nb).u, m.u_min);
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let s = shield.filter(bad, State::new(0.0, 10.0), &Neighbours::default());
            assert_eq!(s.u, m.u_min, "{bad}");
        }
    }
}
