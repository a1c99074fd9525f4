//! The CBF rows b1..b4 and the soft CLF row of the OCBF QP (docs/model.md, "CBF and CLF rows").
//!
//! Every CBF condition has the shape L_f b + L_g b u + gamma(b) >= 0 with a linear class-K
//! gamma(b) = k b. [`CbfRow`] keeps the three terms apart because the event-triggered QP replaces
//! each with a worst case; [`CbfRow::bound`] turns a row into the solver's `a u <= r` form.

use crate::dynamics::State;
use crate::model::Model;
use serde::{Deserialize, Serialize};

/// L_f b + L_g b * u + gamma >= 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CbfRow {
    pub lf: f64,
    pub lg: f64,
    pub gamma: f64,
}

/// A constraint `a u <= r` on the control alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct UBound {
    pub a: f64,
    pub r: f64,
}

impl CbfRow {
    pub fn bound(&self) -> UBound {
        UBound {
            a: -self.lg,
            r: self.lf + self.gamma,
        }
    }

    /// The row's value at control `u` (>= 0 means satisfied).
    pub fn value(&self, u: f64) -> f64 {
        self.lf + self.lg * u + self.gamma
    }
}

/// b1 = x_ip - x_i - phi v_i - delta (rear end).
pub fn b_rear(me: State, leader: State, m: &Model) -> f64 {
    leader.x - me.x - m.phi * me.v - m.delta
}

/// b2 = x_ic - x_i - phi x_i v_i / L - delta (safe merging, relaxed with Phi(x) = phi x / L).
pub fn b_merge(me: State, other: State, m: &Model) -> f64 {
    other.x - me.x - m.phi * me.x * me.v / m.length - m.delta
}

/// Row of b1: (v_ip - v_i) - phi u + k1 b1 >= 0.
pub fn rear_row(me: State, leader: State, m: &Model) -> CbfRow {
    CbfRow {
        lf: leader.v - me.v,
        lg: -m.phi,
        gamma: m.k[0] * b_rear(me, leader, m),
    }
}

/// Row of b2: (v_ic - v_i - phi v_i^2 / L) - (phi x_i / L) u + k2 b2 >= 0.
pub fn merge_row(me: State, other: State, m: &Model) -> CbfRow {
    CbfRow {
        lf: other.v - me.v - m.phi * me.v * me.v / m.length,
        lg: -m.phi * me.x / m.length,
        gamma: m.k[1] * b_merge(me, other, m),
    }
}

/// Row of b3 = v_max - v_i: -u + k3 b3 >= 0.
pub fn speed_max_row(me: State, m: &Model) -> CbfRow {
    CbfRow {
        lf: 0.0,
        lg: -1.0,
        gamma: m.k[2] * (m.v_max - me.v),
    }
}

/// Row of b4 = v_i - v_min: u + k4 b4 >= 0.
pub fn speed_min_row(me: State, m: &Model) -> CbfRow {
    CbfRow {
        lf: 0.0,
        lg: 1.0,
        gamma: m.k[3] * (me.v - m.v_min),
    }
}

/// The soft CLF row on V = (v - v_ref)^2: 2 (v - v_ref) u + c3 V <= e, written as
/// `coef_u * u - e <= rhs`. (The v_ref' term is neglected, as the authors do.)
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClfRow {
    pub coef_u: f64,
    pub rhs: f64,
}

pub fn clf_row(me: State, v_ref: f64, m: &Model) -> ClfRow {
    let err = me.v - v_ref;
    ClfRow {
        coef_u: 2.0 * err,
        rhs: -m.c3 * err * err,
    }
}
