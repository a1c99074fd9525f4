//! Event-triggered CBF: worst-case rows over box-intersect-safe-set, and event detection.
//!
//! At an event CAV i fixes a box around its own measured state and around the last known states
//! of i_p and i_c (half-widths from [`Model::guard_box`], cut to the physically reachable part:
//! see [`StateBox::around`]). Each CBF row is replaced by
//! b_min_f + b_min_g u + b_min_gamma >= 0, the minima taken over the box intersected with the safe
//! set C (b_q >= 0, speeds within their limits). Everything is exact and closed form or vertex
//! enumeration: no LP solver.
//!
//! - Rear end (b1): L_f b1 and b1 are linear, so the joint minimum is a linear program over a box
//!   cut by the half-space b1 >= 0: its optimum is a box corner inside the half-space or a point
//!   where b1 = 0 crosses a box edge. Component-wise minima are closed form.
//! - Merging (b2): L_f b2 is concave in v_i and b2 bilinear in x_i v_i. For fixed (x_i, v_i) the
//!   minimizing x_c is the smallest one keeping b2 >= 0; what remains is concave along v_i and
//!   linear along x_i, so the minimum sits at a corner of the (x_i, v_i) box or where a b2 = 0
//!   curve (for x_c at its low or high end) crosses a box edge.
//! - L_g b2 = -phi x_i / L < 0 depends on the state. With the paper's sign rule the event QP uses
//!   min L_g b2 (x_i largest) if u >= 0 and max L_g b2 (x_i smallest) otherwise, u's sign coming
//!   from a plain QP solved first. (The authors' code has this backwards.) [`MergeBound`] also
//!   offers both rows at once, which is exact for either sign.
//!
//! If the box does not meet the safe set at all (the constraint is already violated everywhere in
//! the box), the minima are taken over the whole box instead: the rows then demand recovery, which
//! is the most the controller can do.

use crate::cbf::CbfRow;
use crate::dynamics::State;
use crate::model::Model;
use crate::scenario::{Minima, XV};
use mergebed_protocol::timebase::{Tick, Timebase};
use mergebed_protocol::Mode;
use serde::{Deserialize, Serialize};

/// A closed interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    pub fn around(c: f64, half: f64) -> Interval {
        Interval {
            lo: c - half,
            hi: c + half,
        }
    }

    fn meet(self, lo: f64, hi: f64) -> Interval {
        let cut = Interval {
            lo: self.lo.max(lo),
            hi: self.hi.min(hi),
        };
        // An empty cut can only come from a measurement far outside the physical range; keep the
        // raw interval rather than invent a state.
        if cut.lo <= cut.hi {
            cut
        } else {
            self
        }
    }

    pub fn contains(&self, y: f64) -> bool {
        y >= self.lo && y <= self.hi
    }
}

/// The box of possible states of one vehicle over the interval between two events.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StateBox {
    pub x: Interval,
    pub v: Interval,
}

impl StateBox {
    /// The box of half-widths `half` around a measured `centre`, cut to what the vehicle can
    /// physically reach: 0 <= v <= v_max, and, because a vehicle never reverses, its position
    /// from the centre's time on is at least the true position then, itself at least the
    /// measured one minus the noise bound. (The paper's symmetric box would also guard positions
    /// behind the vehicle that it can never be at, doubling the rear-end and merging
    /// conservativeness for nothing.)
    pub fn around(centre: State, half: XV, m: &Model) -> StateBox {
        let behind = half.x.min(m.noise.x);
        StateBox {
            x: Interval {
                lo: centre.x - behind,
                hi: centre.x + half.x,
            }
            .meet(0.0, f64::INFINITY),
            v: Interval::around(centre.v, half.v).meet(0.0, m.v_max),
        }
    }

    /// The controlled vehicle's own box is also cut by its speed CBFs (b3, b4 >= 0 are in C).
    pub fn own(centre: State, half: XV, m: &Model) -> StateBox {
        let b = StateBox::around(centre, half, m);
        StateBox {
            x: b.x,
            v: b.v.meet(m.v_min, m.v_max),
        }
    }

    pub fn contains(&self, s: State) -> bool {
        self.x.contains(s.x) && self.v.contains(s.v)
    }
}

/// min of c . y over the box [lo, hi] intersected with g . y + g0 >= 0, by vertex enumeration.
/// `None` when the intersection is empty.
fn min_linear_box_halfspace<const N: usize>(
    c: [f64; N],
    lo: [f64; N],
    hi: [f64; N],
    g: [f64; N],
    g0: f64,
) -> Option<f64> {
    let dot = |a: &[f64; N], y: &[f64; N]| a.iter().zip(y).map(|(p, q)| p * q).sum::<f64>();
    let tol = 1e-12 * (1.0 + g0.abs());
    let mut best: Option<f64> = None;
    let mut consider = |y: &[f64; N]| {
        if dot(&g, y) + g0 >= -tol {
            let val = dot(&c, y);
            best = Some(best.map_or(val, |b: f64| b.min(val)));
        }
    };
    for corner in 0..(1usize << N) {
        let y: [f64; N] = std::array::from_fn(|d| if corner >> d & 1 == 1 { hi[d] } else { lo[d] });
        consider(&y);
        // Edges from this corner along every axis where it sits at `lo`: where does g.y + g0 = 0?
        for axis in 0..N {
            if corner >> axis & 1 == 1 || g[axis] == 0.0 {
                continue;
            }
            let rest = dot(&g, &y) - g[axis] * y[axis] + g0;
            let t = -rest / g[axis];
            if t > lo[axis] && t < hi[axis] {
                let mut p = y;
                p[axis] = t;
                consider(&p);
            }
        }
    }
    best
}

/// Worst case of the rear-end row over the boxes of i and i_p.
pub fn rear_bound(me: &StateBox, leader: &StateBox, m: &Model) -> CbfRow {
    let (phi, delta, k1) = (m.phi, m.delta, m.k[0]);
    // b1 at its largest over the boxes: is the safe set met at all?
    let b1_max = leader.x.hi - me.x.lo - phi * me.v.lo - delta;
    let meets_safe_set = b1_max >= 0.0;
    let lg = -phi;
    match m.minima {
        Minima::ComponentWise => {
            if meets_safe_set {
                // max v_i with b1 >= 0: v_i <= (x_ip - x_i - delta) / phi at x_ip high, x_i low.
                let vi_max = me.v.hi.min((leader.x.hi - me.x.lo - delta) / phi);
                let b1_min = (leader.x.lo - me.x.hi - phi * me.v.hi - delta).max(0.0);
                CbfRow {
                    lf: leader.v.lo - vi_max,
                    lg,
                    gamma: k1 * b1_min,
                }
            } else {
                CbfRow {
                    lf: leader.v.lo - me.v.hi,
                    lg,
                    gamma: k1 * (leader.x.lo - me.x.hi - phi * me.v.hi - delta),
                }
            }
        }
        Minima::Joint => {
            // L_f b1 + gamma1 = v_p - v_i + k1 (x_p - x_i - phi v_i - delta); v_p does not enter
            // b1 so it sits at its low end. Remaining variables y = (x_p, x_i, v_i).
            let c = [k1, -k1, -(1.0 + k1 * phi)];
            let lo = [leader.x.lo, me.x.lo, me.v.lo];
            let hi = [leader.x.hi, me.x.hi, me.v.hi];
            let g = [1.0, -1.0, -phi];
            let constant = leader.v.lo - k1 * delta;
            let min = min_linear_box_halfspace(c, lo, hi, g, -delta)
                .or_else(|| {
                    // Box misses the safe set: minimum over the whole box.
                    min_linear_box_halfspace(c, lo, hi, [0.0; 3], 0.0)
                })
                .expect("a box is never empty");
            CbfRow {
                lf: constant + min,
                lg,
                gamma: 0.0,
            }
        }
    }
}

/// Worst case of the merging row: the L_f and gamma part, and the range of L_g b2.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MergeBound {
    /// min L_f b2 (+ min gamma2 when component-wise, or the joint minimum of the sum).
    pub lf_gamma: f64,
    /// min L_g b2 over the set (x_i at its largest).
    pub lg_min: f64,
    /// max L_g b2 over the set (x_i at its smallest).
    pub lg_max: f64,
}

impl MergeBound {
    /// The row for the paper's sign rule: min L_g b2 if u >= 0, max L_g b2 otherwise.
    pub fn row_for_sign(&self, u_nonnegative: bool) -> CbfRow {
        CbfRow {
            lf: self.lf_gamma,
            lg: if u_nonnegative {
                self.lg_min
            } else {
                self.lg_max
            },
            gamma: 0.0,
        }
    }

    /// Both rows together bound L_g b2 u from below for either sign of u: exact without a sign.
    pub fn rows_for_any_sign(&self) -> [CbfRow; 2] {
        [self.row_for_sign(true), self.row_for_sign(false)]
    }
}

/// Worst case of the merging row over the boxes of i and i_c.
pub fn merge_bound(me: &StateBox, other: &StateBox, m: &Model) -> MergeBound {
    let (phi, delta, k2, l) = (m.phi, m.delta, m.k[1], m.length);
    // x_c needed for b2 = 0 at (x_i, v_i).
    let need = |x: f64, v: f64| x * (1.0 + phi * v / l) + delta;
    let lf = |v: f64| -v - phi * v * v / l;
    let meets_safe_set = need(me.x.lo, me.v.lo) <= other.x.hi;
    let vc = other.v.lo;

    // L_g b2 range over the (feasible part of the) box.
    let x_hi_feasible = if meets_safe_set {
        me.x.hi
            .min((other.x.hi - delta) / (1.0 + phi * me.v.lo / l))
    } else {
        me.x.hi
    };
    let lg_min = -phi * x_hi_feasible / l;
    let lg_max = -phi * me.x.lo / l;

    let lf_gamma = match (m.minima, meets_safe_set) {
        (Minima::ComponentWise, true) => {
            let v_hi_feasible = if me.x.lo > 0.0 {
                me.v.hi
                    .min(((other.x.hi - delta) / me.x.lo - 1.0) * l / phi)
            } else {
                me.v.hi
            };
            let b2_min = (other.x.lo - need(me.x.hi, me.v.hi)).max(0.0);
            vc + lf(v_hi_feasible) + k2 * b2_min
        }
        (Minima::ComponentWise, false) => {
            vc + lf(me.v.hi) + k2 * (other.x.lo - need(me.x.hi, me.v.hi))
        }
        (Minima::Joint, true) => {
            // Candidates (x_i, v_i): corners, and the curves need = x_c_lo, need = x_c_hi
            // crossing the box edges.
            let mut candidates: Vec<(f64, f64)> = Vec::with_capacity(20);
            for &x in &[me.x.lo, me.x.hi] {
                for &v in &[me.v.lo, me.v.hi] {
                    candidates.push((x, v));
                }
            }
            for &target in &[other.x.lo, other.x.hi] {
                for &v in &[me.v.lo, me.v.hi] {
                    let x = (target - delta) / (1.0 + phi * v / l);
                    if me.x.contains(x) {
                        candidates.push((x, v));
                    }
                }
                for &x in &[me.x.lo, me.x.hi] {
                    if x > 0.0 {
                        let v = ((target - delta) / x - 1.0) * l / phi;
                        if me.v.contains(v) {
                            candidates.push((x, v));
                        }
                    }
                }
            }
            let tol = 1e-12 * (1.0 + other.x.hi.abs());
            candidates
                .iter()
                .filter(|&&(x, v)| need(x, v) <= other.x.hi + tol)
                .map(|&(x, v)| {
                    let xc = other.x.lo.max(need(x, v));
                    vc + lf(v) + k2 * (xc - need(x, v))
                })
                .fold(f64::INFINITY, f64::min)
        }
        (Minima::Joint, false) => {
            // Concave in v_i, linear in x_i: corners of the whole box.
            let mut best = f64::INFINITY;
            for &x in &[me.x.lo, me.x.hi] {
                for &v in &[me.v.lo, me.v.hi] {
                    best = best.min(vc + lf(v) + k2 * (other.x.lo - need(x, v)));
                }
            }
            best
        }
    };
    MergeBound {
        lf_gamma,
        lg_min,
        lg_max,
    }
}

/// Worst case of a braking-aware row (`cbf::braking_rear_row`, `cbf::braking_merge_row`) over
/// the boxes of i and its neighbour, valid for every admissible u and so free of any sign rule.
///
/// Each state y's row is affine in u; written about u_min = -D it is
/// A(y) + L_g(y) (u + D) >= 0 with A(y) = (H D - d)^+ + k h(y) >= 0 on the safe set and
/// u + D >= 0. The row A_min + G_min (u + D) >= 0, with A_min <= A(y) and G_min <= L_g(y) over
/// the box, therefore implies every state's row, and u = u_min always satisfies it when the box
/// meets the safe set: the event QP is feasible by construction. The bounds are closed form:
/// h decreases in x_i and v_i and increases in x_l and v_l (on both of its pieces, and it is
/// continuous), so min h is at one corner of the box and max h at the opposite one; H grows with
/// x_i and v_i, and L_g (with the merge's headway uncapped, `Headway::merge_uncapped`) falls with
/// them, so its value at the far corner bounds L_g over the box.
fn braking_bound(me: &StateBox, neighbour: &StateBox, merge: bool, k: f64, m: &Model) -> CbfRow {
    use crate::cbf::{braking_value, Headway};
    let headway = |s: State| {
        if merge {
            Headway::merge(s, m)
        } else {
            Headway::rear(m)
        }
    };
    let d = crate::cbf::brake(m);
    let worst_me = State::new(me.x.hi, me.v.hi);
    let best_me = State::new(me.x.lo, me.v.lo);
    let worst_nb = State::new(neighbour.x.lo, neighbour.v.lo);
    let best_nb = State::new(neighbour.x.hi, neighbour.v.hi);
    let (hw_lo, hw_hi) = (headway(best_me), headway(worst_me));
    let h_min = braking_value(worst_me, worst_nb, hw_hi, m);
    let h_max = braking_value(best_me, best_nb, hw_lo, m);
    // min h over the box cut by h >= 0: h is continuous, so it is 0 wherever the box straddles
    // the boundary. A box that misses the safe set keeps its (negative) minimum: recovery.
    let h_floor = if h_max >= 0.0 { h_min.max(0.0) } else { h_min };
    let slack_min = (hw_lo.h * d - (me.v.hi - neighbour.v.lo)).max(0.0);
    let a_min = slack_min + k * h_floor;
    // Closing speed minus H D over the box: which of h's two forms occur in it.
    let may_close_fast = me.v.hi - neighbour.v.lo > hw_lo.h * d;
    let may_close_slowly = me.v.lo - neighbour.v.hi <= hw_hi.h * d;
    let v = worst_me.v;
    let hw = if merge {
        Headway::merge_uncapped(worst_me, m)
    } else {
        hw_hi
    };
    let lg_slow = -hw.h - v * hw.rate / d;
    let lg_fast = -v / d - hw.h * hw.rate;
    let g_min = match (may_close_slowly, may_close_fast) {
        (true, false) => lg_slow,
        (false, true) => lg_fast,
        _ => lg_slow.min(lg_fast),
    };
    CbfRow {
        lf: a_min + g_min * d,
        lg: g_min,
        gamma: 0.0,
    }
}

/// [`braking_bound`] for the rear end.
pub fn braking_rear_bound(me: &StateBox, leader: &StateBox, m: &Model) -> CbfRow {
    braking_bound(me, leader, false, m.k[0], m)
}

/// [`braking_bound`] for the merge.
pub fn braking_merge_bound(me: &StateBox, other: &StateBox, m: &Model) -> CbfRow {
    braking_bound(me, other, true, m.k[1], m)
}

/// Worst case of b3 = v_max - v_i: -u + k3 min b3 >= 0.
pub fn speed_max_bound(me: &StateBox, m: &Model) -> CbfRow {
    CbfRow {
        lf: 0.0,
        lg: -1.0,
        gamma: m.k[2] * (m.v_max - me.v.hi.min(m.v_max)),
    }
}

/// Worst case of b4 = v_i - v_min: u + k4 min b4 >= 0.
pub fn speed_min_bound(me: &StateBox, m: &Model) -> CbfRow {
    CbfRow {
        lf: 0.0,
        lg: 1.0,
        gamma: m.k[3] * (me.v.lo.max(m.v_min) - m.v_min),
    }
}

/// Has a measured state reached the boundary of its event box (|x~(t) - x~(t_k)| >= s in some
/// component)? Samples can overshoot the boundary; the event fires at the first sample on or
/// beyond it, and the guard box covers the overshoot.
pub fn left_box(centre: State, now: State, s: XV) -> bool {
    (now.x - centre.x).abs() >= s.x || (now.v - centre.v).abs() >= s.v
}

/// Whether a vehicle's own state calls for a decision at the lockstep instant `tick` (its own
/// trigger, apart from entries, relation changes and neighbour updates): time-driven, the
/// instant is on the Delta grid; event-triggered, its latest measured state `measured` lies
/// outside the box around `anchor`, its state at its last decision. The vehicle decides on
/// this rule and the coordinator sends a lockstep `Go` on it: one rule, so the two can never
/// disagree on who has something to decide.
pub fn own_trigger(
    mode: Mode,
    timebase: &Timebase,
    tick: Tick,
    anchor: Option<State>,
    measured: Option<State>,
    s: XV,
) -> bool {
    match mode {
        Mode::Time => timebase.is_qp(tick),
        Mode::Event => matches!((anchor, measured), (Some(a), Some(m)) if left_box(a, m, s)),
    }
}

#[cfg(test)]
mod trigger_tests {
    use super::*;
    use proptest::prelude::*;

    fn timebase() -> Timebase {
        let s = crate::testing::lab5();
        Model::from_scenario(&s).timebase
    }

    proptest! {
        /// Event-triggered: a trigger exactly when the measured state left the box (on either
        /// side, by either component), never without an anchor or a measurement, whatever the
        /// tick; time-driven: exactly on the Delta grid, whatever the states.
        #[test]
        fn the_own_trigger_is_the_box_or_the_grid(
            ax in -5.0f64..5.0, av in 0.0f64..2.0,
            dx in -0.5f64..0.5, dv in -0.3f64..0.3,
            sx in 0.01f64..0.4, sv in 0.01f64..0.2,
            tick in 0u64..10_000,
        ) {
            let tb = timebase();
            let s = XV { x: sx, v: sv };
            let a = State::new(ax, av);
            let m = State::new(ax + dx, av + dv);
            let outside = dx.abs() >= sx || dv.abs() >= sv;
            prop_assert_eq!(own_trigger(Mode::Event, &tb, tick, Some(a), Some(m), s), outside);
            // The box is symmetric.
            let mirrored = State::new(ax - dx, av - dv);
            prop_assert_eq!(own_trigger(Mode::Event, &tb, tick, Some(a), Some(mirrored), s), outside);
            prop_assert!(!own_trigger(Mode::Event, &tb, tick, None, Some(m), s));
            prop_assert!(!own_trigger(Mode::Event, &tb, tick, Some(a), None, s));
            prop_assert_eq!(own_trigger(Mode::Time, &tb, tick, Some(a), Some(m), s), tb.is_qp(tick));
            prop_assert_eq!(own_trigger(Mode::Time, &tb, tick, None, None, s), tb.is_qp(tick));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cbf::{merge_row, rear_row, speed_max_row, speed_min_row};
    use proptest::prelude::*;

    fn model(minima: Minima) -> Model {
        let s = crate::testing::lab5();
        let mut m = Model::from_scenario(&s);
        m.minima = minima;
        m
    }

    fn sample(b: &StateBox, fx: f64, fv: f64) -> State {
        State::new(
            b.x.lo + fx * (b.x.hi - b.x.lo),
            b.v.lo + fv * (b.v.hi - b.v.lo),
        )
    }

    /// Brute force over a grid: the worst L_f + gamma of a row within the box-intersect-safe-set.
    fn brute_rear(me: &StateBox, lead: &StateBox, m: &Model) -> Option<f64> {
        let n = 12;
        let mut best: Option<f64> = None;
        for a in 0..=n {
            for b in 0..=n {
                for c in 0..=n {
                    for d in 0..=n {
                        let f = |i: usize| i as f64 / n as f64;
                        let y = sample(me, f(a), f(b));
                        let p = sample(lead, f(c), f(d));
                        let row = rear_row(y, p, m);
                        if crate::cbf::b_rear(y, p, m) >= 0.0 {
                            let v = row.lf + row.gamma;
                            best = Some(best.map_or(v, |x: f64| x.min(v)));
                        }
                    }
                }
            }
        }
        best
    }

    #[test]
    fn joint_rear_matches_brute_force_and_beats_component_wise() {
        let mj = model(Minima::Joint);
        let mc = model(Minima::ComponentWise);
        let me = StateBox::own(State::new(1.0, 0.5), XV { x: 0.3, v: 0.1 }, &mj);
        let lead = StateBox::around(State::new(1.35, 0.4), XV { x: 0.3, v: 0.1 }, &mj);
        let joint = rear_bound(&me, &lead, &mj);
        let comp = rear_bound(&me, &lead, &mc);
        let brute = brute_rear(&me, &lead, &mj).unwrap();
        // The grid is coarser than the exact optimum, so the exact minimum is <= brute force,
        // but close to it.
        assert!(joint.lf <= brute + 1e-12, "{} vs {brute}", joint.lf);
        assert!(joint.lf >= brute - 0.05, "{} vs {brute}", joint.lf);
        assert!(joint.lf >= comp.lf + comp.gamma - 1e-12);
    }

    /// Random boxes near the safe set boundary; any state in the boxes (and in C) must satisfy
    /// the original row whenever the worst-case row holds.
    fn check_theorem(minima: Minima, centre: [f64; 6], frac: [f64; 6], u: f64) {
        let m = model(minima);
        let half = m.guard_box();
        let me = StateBox::own(State::new(centre[0], centre[1]), half, &m);
        let lead = StateBox::around(State::new(centre[2], centre[3]), half, &m);
        let other = StateBox::around(State::new(centre[4], centre[5]), half, &m);
        let y = sample(&me, frac[0], frac[1]);
        let p = sample(&lead, frac[2], frac[3]);
        let c = sample(&other, frac[4], frac[5]);

        let rear = rear_bound(&me, &lead, &m);
        if rear.value(u) >= 0.0 && crate::cbf::b_rear(y, p, &m) >= 0.0 {
            assert!(rear_row(y, p, &m).value(u) >= -1e-9, "rear {minima:?}");
        }
        let merge = merge_bound(&me, &other, &m);
        let sign_row = merge.row_for_sign(u >= 0.0);
        if sign_row.value(u) >= 0.0 && crate::cbf::b_merge(y, c, &m) >= 0.0 {
            assert!(merge_row(y, c, &m).value(u) >= -1e-9, "merge {minima:?}");
        }
        let vmax = speed_max_bound(&me, &m);
        if vmax.value(u) >= 0.0 {
            assert!(speed_max_row(y, &m).value(u) >= -1e-9);
        }
        let vmin = speed_min_bound(&me, &m);
        if vmin.value(u) >= 0.0 {
            assert!(speed_min_row(y, &m).value(u) >= -1e-9);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(4000))]
        #[test]
        fn worst_case_rows_imply_the_original_rows(
            xi in 0.0f64..3.0, vi in 0.0f64..1.0,
            dp in 0.0f64..1.5, vp in 0.0f64..1.0,
            dc in -0.5f64..1.5, vc in 0.0f64..1.0,
            frac in proptest::array::uniform6(0.0f64..=1.0),
            u in -2.0f64..2.0,
        ) {
            let centre = [xi, vi, xi + dp, vp, xi + dc, vc];
            check_theorem(Minima::ComponentWise, centre, frac, u);
            check_theorem(Minima::Joint, centre, frac, u);
        }

        #[test]
        fn joint_is_never_more_conservative(
            xi in 0.0f64..3.0, vi in 0.0f64..1.0,
            dp in 0.0f64..1.5, vp in 0.0f64..1.0,
            dc in -0.5f64..1.5, vc in 0.0f64..1.0,
        ) {
            let mj = model(Minima::Joint);
            let mc = model(Minima::ComponentWise);
            let half = mj.guard_box();
            let me = StateBox::own(State::new(xi, vi), half, &mj);
            let lead = StateBox::around(State::new(xi + dp, vp), half, &mj);
            let other = StateBox::around(State::new(xi + dc, vc), half, &mj);
            let (rj, rc) = (rear_bound(&me, &lead, &mj), rear_bound(&me, &lead, &mc));
            prop_assert!(rj.lf + rj.gamma >= rc.lf + rc.gamma - 1e-9);
            let (gj, gc) = (merge_bound(&me, &other, &mj), merge_bound(&me, &other, &mc));
            prop_assert!(gj.lf_gamma >= gc.lf_gamma - 1e-9);
            prop_assert_eq!(gj.lg_min, gc.lg_min);
        }
    }

    #[test]
    fn lg_sign_rule_picks_the_binding_extreme() {
        let m = model(Minima::ComponentWise);
        let me = StateBox::own(State::new(2.0, 0.5), XV { x: 0.3, v: 0.1 }, &m);
        let other = StateBox::around(State::new(3.0, 0.5), XV { x: 0.3, v: 0.1 }, &m);
        let b = merge_bound(&me, &other, &m);
        assert!(b.lg_min < b.lg_max && b.lg_max < 0.0);
        // Accelerating: the most negative L_g (x_i largest) is the worst case.
        assert_eq!(b.row_for_sign(true).lg, b.lg_min);
        assert_eq!(b.row_for_sign(false).lg, b.lg_max);
        // x_i at its smallest: the measured 2.0 less the noise bound (vehicles never reverse).
        assert!((b.lg_max - (-m.phi * (2.0 - m.noise.x) / m.length)).abs() < 1e-12);
    }

    #[test]
    fn events_fire_on_the_box_boundary() {
        let s = XV { x: 0.25, v: 0.05 };
        let c = State::new(1.0, 0.5);
        assert!(!left_box(c, State::new(1.2, 0.53), s));
        assert!(left_box(c, State::new(1.25, 0.5), s));
        assert!(left_box(c, State::new(1.0, 0.44), s));
    }
}
