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

// ---------------------------------------------------------------------------------------------
// Braking-aware rows (docs/model.md, "Braking-aware rows").
//
// Each of b1 and b2 is replaced by its minimum along the emergency trajectory: the vehicle and
// its neighbour both brake at u_min = -D until they stand. That minimum is closed form for a
// constraint `z - H v_i - delta` with a headway H that stays constant along the trajectory:
//
//   closing speed d = v_i - v_l <= H D:  h = z - H v_i - delta           (the minimum is now)
//   d > H D:                             h = z + v_l^2/(2D) - v_i^2/(2D) - H^2 D/2 - delta
//                                        (the leader stands first; the minimum is when the
//                                        vehicle has slowed to H D)
//
// For the rear end H = phi. For the merge the paper's headway is Phi(x_i) = phi x_i / L, which
// grows as the vehicle moves; along the emergency trajectory it never exceeds
// H = phi min(L, x_i + v_i^2/(2D)) / L, the value at the vehicle's stopping point, so the same
// formula with that H bounds b2 from below. h is invariant under u = u_min: at u_min its row
// holds with slack (H D - d)^+ + k h >= 0 against any neighbour braking at most at u_min.
// ---------------------------------------------------------------------------------------------

/// The headway of a braking-aware constraint and how it moves: dH/dt = `rate` (1 + u / D).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Headway {
    pub h: f64,
    pub rate: f64,
}

impl Headway {
    /// The rear end's constant headway phi.
    pub fn rear(m: &Model) -> Headway {
        Headway {
            h: m.phi,
            rate: 0.0,
        }
    }

    /// The merge's headway at the stopping point of a vehicle at `me`: phi min(L, x_s) / L with
    /// x_s = x + v^2 / (2D). Under u = u_min x_s does not move, so neither does H.
    pub fn merge(me: State, m: &Model) -> Headway {
        let stop = me.x + me.v * me.v / (2.0 * brake(m));
        if stop < m.length {
            Headway {
                h: m.phi * stop / m.length,
                rate: m.phi * me.v / m.length,
            }
        } else {
            Headway {
                h: m.phi,
                rate: 0.0,
            }
        }
    }

    /// The merge's headway formula without its cap at L. Its L_g (see `braking_row`) is never
    /// above the capped one's at the same state, and it falls monotonically with x and v, so
    /// its value at a box's far corner bounds L_g over the whole box.
    pub fn merge_uncapped(me: State, m: &Model) -> Headway {
        let stop = me.x + me.v * me.v / (2.0 * brake(m));
        Headway {
            h: m.phi * stop / m.length,
            rate: m.phi * me.v / m.length,
        }
    }
}

/// D = |u_min|, the hardest braking of every vehicle.
pub fn brake(m: &Model) -> f64 {
    -m.u_min
}

/// Does the leader stand before the vehicle has slowed to H D (the second form of h)?
fn closing_fast(me: State, leader: State, hw: Headway, m: &Model) -> bool {
    me.v - leader.v > hw.h * brake(m)
}

/// The braking-aware value h of a constraint `z - H v_i - delta` (z = x_leader - x_i).
pub fn braking_value(me: State, leader: State, hw: Headway, m: &Model) -> f64 {
    let d = brake(m);
    let z = leader.x - me.x;
    if closing_fast(me, leader, hw, m) {
        z + (leader.v * leader.v - me.v * me.v) / (2.0 * d) - hw.h * hw.h * d / 2.0 - m.delta
    } else {
        z - hw.h * me.v - m.delta
    }
}

/// The row of h: dh/dt + k h >= 0, with the neighbour's own braking at u_min as its worst case
/// (h grows with the neighbour's speed, so any gentler neighbour only helps).
fn braking_row(me: State, leader: State, hw: Headway, k: f64, m: &Model) -> CbfRow {
    let d = brake(m);
    let gamma = k * braking_value(me, leader, hw, m);
    if closing_fast(me, leader, hw, m) {
        // dh = (v_l - v_i) + (v_l/D) u_l - (v_i/D) u - H D dH, u_l = -D.
        CbfRow {
            lf: -me.v - hw.h * d * hw.rate,
            lg: -me.v / d - hw.h * hw.rate,
            gamma,
        }
    } else {
        // dh = (v_l - v_i) - H u - v_i dH.
        CbfRow {
            lf: leader.v - me.v - me.v * hw.rate,
            lg: -hw.h - me.v * hw.rate / d,
            gamma,
        }
    }
}

/// The braking-aware rear-end value h1 (h1 <= b1).
pub fn h_rear(me: State, leader: State, m: &Model) -> f64 {
    braking_value(me, leader, Headway::rear(m), m)
}

/// The braking-aware merging value h2 (h2 <= b2 now and along the emergency trajectory).
pub fn h_merge(me: State, other: State, m: &Model) -> f64 {
    braking_value(me, other, Headway::merge(me, m), m)
}

/// Row of h1 (with k1). Where the closing speed is at most phi D it is the paper's b1 row.
pub fn braking_rear_row(me: State, leader: State, m: &Model) -> CbfRow {
    braking_row(me, leader, Headway::rear(m), m.k[0], m)
}

/// Row of h2 (with k2).
pub fn braking_merge_row(me: State, other: State, m: &Model) -> CbfRow {
    braking_row(me, other, Headway::merge(me, m), m.k[1], m)
}

#[cfg(test)]
mod braking_tests {
    use super::*;
    use crate::dynamics::step;
    use crate::scenario::Scenario;
    use proptest::prelude::*;

    /// The lab scenario (phi = 0.18 s, delta = 0.15 m, D = 2) and the paper's full-scale one
    /// (phi = 1.8 s, delta = 0, D = 5.886, L = 400 m): the two regimes of phi D against speed.
    fn model(paper_scale: bool) -> Model {
        let toml = if paper_scale {
            crate::testing::TABLE1_PAPER
        } else {
            crate::testing::LAB5
        };
        Model::from_scenario(&Scenario::from_toml(toml).unwrap())
    }

    /// A state pair scaled to the model: `fx` in [0, 1] of the zone, speeds in [0, v_max].
    fn states(m: &Model, fx: f64, fv: f64, gap: f64, fvl: f64) -> (State, State) {
        let me = State::new(fx * m.length, fv * m.v_max);
        (me, State::new(me.x + gap * m.length, fvl * m.v_max))
    }

    /// Drives the pair for `horizon` s: the vehicle brakes at u_min, the neighbour follows
    /// `accel` (any admissible accelerations, one per 0.1 s). Returns the smallest b seen while
    /// the vehicle is still before the merging point (merge) or at all (rear end).
    fn min_b_while_braking(m: &Model, me: State, other: State, accel: &[f64], merge: bool) -> f64 {
        let dt = 0.01;
        let (mut me, mut other) = (me, other);
        let mut worst = f64::INFINITY;
        for i in 0..4000 {
            let b = if merge {
                b_merge(me, other, m)
            } else {
                b_rear(me, other, m)
            };
            if !(merge && me.x > m.length) {
                worst = worst.min(b);
            }
            if me.v == 0.0 && other.v == 0.0 {
                break;
            }
            let ul = accel[(i / 10) % accel.len()];
            me = step(me, m.u_min, dt, 0.0, m.v_max).state;
            other = step(other, ul, dt, 0.0, m.v_max).state;
        }
        worst
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(3000))]

        /// The derivation: from any state where h >= 0, braking at u_min keeps b >= 0 whatever
        /// the neighbour does within [u_min, u_max], so h is a safe set that u_min keeps. Half
        /// the states are put near the boundary (h in [0, 0.01 L]) and half the neighbours
        /// brake at u_min throughout: where the closed form is tight.
        #[test]
        fn braking_from_the_safe_set_never_violates(
            paper_scale in proptest::bool::ANY, merge in proptest::bool::ANY,
            fx in 0.0f64..1.0, fv in 0.0f64..1.0, gap in 0.0f64..0.6, fvl in 0.0f64..1.0,
            accel in proptest::collection::vec(0.0f64..=1.0, 1..8),
            neighbour_brakes in proptest::bool::ANY,
            near_the_boundary in proptest::bool::ANY, margin in 0.0f64..0.01,
        ) {
            let m = model(paper_scale);
            let (me, mut other) = states(&m, fx, fv, gap, fvl);
            let h_of = |me: State, other: State| {
                if merge { h_merge(me, other, &m) } else { h_rear(me, other, &m) }
            };
            if near_the_boundary {
                // h grows one for one with the neighbour's position.
                other.x += margin * m.length - h_of(me, other);
                prop_assume!(other.x >= me.x);
            }
            let h = h_of(me, other);
            prop_assume!(h >= 0.0);
            let accel: Vec<f64> = if neighbour_brakes {
                vec![m.u_min]
            } else {
                accel.iter().map(|a| m.u_min + a * (m.u_max - m.u_min)).collect()
            };
            let worst = min_b_while_braking(&m, me, other, &accel, merge);
            // The integration steps past the instant of the minimum by at most one step.
            let tol = 1e-6 + 0.01 * 0.01 * m.v_max;
            prop_assert!(worst >= -tol, "h {h} but b reached {worst}");
        }

        /// h never exceeds the paper's b: its safe set lies inside the paper's.
        #[test]
        fn h_is_at_most_b(
            paper_scale in proptest::bool::ANY,
            fx in 0.0f64..1.0, fv in 0.0f64..1.0, gap in -0.1f64..0.6, fvl in 0.0f64..1.0,
        ) {
            let m = model(paper_scale);
            let (me, other) = states(&m, fx, fv, gap, fvl);
            prop_assert!(h_rear(me, other, &m) <= b_rear(me, other, &m) + 1e-9);
            prop_assert!(h_merge(me, other, &m) <= b_merge(me, other, &m) + 1e-9);
        }

        /// Invariance, row by row: at u = u_min the row holds wherever h >= 0.
        #[test]
        fn u_min_satisfies_the_rows_in_the_safe_set(
            paper_scale in proptest::bool::ANY,
            fx in 0.0f64..1.2, fv in 0.0f64..1.0, gap in 0.0f64..0.6, fvl in 0.0f64..1.0,
        ) {
            let m = model(paper_scale);
            let (me, other) = states(&m, fx, fv, gap, fvl);
            if h_rear(me, other, &m) >= 0.0 {
                prop_assert!(braking_rear_row(me, other, &m).value(m.u_min) >= -1e-9);
            }
            if h_merge(me, other, &m) >= 0.0 {
                prop_assert!(braking_merge_row(me, other, &m).value(m.u_min) >= -1e-9);
            }
        }

        /// The rows are the time derivatives: L_f + L_g u is dh/dt with the neighbour braking
        /// at u_min (its worst case), checked by a finite difference away from h's kinks.
        #[test]
        fn rows_are_the_derivative_of_h(
            paper_scale in proptest::bool::ANY, merge in proptest::bool::ANY,
            fx in 0.0f64..1.0, fv in 0.05f64..1.0, gap in 0.0f64..0.6, fvl in 0.05f64..1.0,
            fu in 0.0f64..=1.0,
        ) {
            let m = model(paper_scale);
            let (me, other) = states(&m, fx, fv, gap, fvl);
            let u = m.u_min + fu * (m.u_max - m.u_min);
            let eps = 1e-6;
            let me2 = State::new(me.x + me.v * eps + u * eps * eps / 2.0, me.v + u * eps);
            let other2 = State::new(
                other.x + other.v * eps + m.u_min * eps * eps / 2.0,
                other.v + m.u_min * eps,
            );
            let (h, row, h2) = if merge {
                (h_merge(me, other, &m), braking_merge_row(me, other, &m), h_merge(me2, other2, &m))
            } else {
                (h_rear(me, other, &m), braking_rear_row(me, other, &m), h_rear(me2, other2, &m))
            };
            let hw = if merge { Headway::merge(me, &m) } else { Headway::rear(&m) };
            let hw2 = if merge { Headway::merge(me2, &m) } else { Headway::rear(&m) };
            // Skip the kinks: the two forms of h, and the merge headway's cap at L.
            let side = |a: State, b: State, w: Headway| closing_fast(a, b, w, &m);
            prop_assume!(side(me, other, hw) == side(me2, other2, hw2));
            prop_assume!((hw.rate == 0.0) == (hw2.rate == 0.0));
            let fd = (h2 - h) / eps;
            let analytic = row.lf + row.lg * u;
            prop_assert!((fd - analytic).abs() <= 1e-3 * (1.0 + analytic.abs()),
                "finite difference {fd} against the row's {analytic}");
        }
    }

    #[test]
    fn slow_closing_rear_row_is_the_papers() {
        let m = model(true);
        let (me, leader) = (State::new(100.0, 20.0), State::new(160.0, 18.0));
        assert!(me.v - leader.v <= m.phi * brake(&m));
        assert_eq!(braking_rear_row(me, leader, &m), rear_row(me, leader, &m));
    }
}
