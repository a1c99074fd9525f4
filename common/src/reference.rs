//! The unconstrained optimal reference (docs/model.md, "The reference u_ref").
//!
//! For min beta (t_m - t_0) + integral u^2/2 with x(t_0) = 0, v(t_0) = v_0, x(t_m) = L and free
//! terminal speed and time, the extremal is u*(t) = a t + b with, for tau = t_m - t_0,
//!   2 beta tau^4 = 3 (v_0 tau - L)(v_0 tau - 3L),   tau in (0, L/v_0)
//! and a = 3 (v_0 tau - L) / tau^3, b = -a t_m. The quartic has a second, spurious root above
//! 3L/v_0; on (0, L/v_0) the left side increases from 0 and the right side decreases to 0, so the
//! root there is unique and bisection finds exactly it (no starting-point luck involved).
//!
//! The reference is computed once, at arrival, and never recomputed.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    pub t0: f64,
    pub tm: f64,
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
}

/// What the QP tracks at one time: the clamped u_ref and v_ref.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub u_ref: f64,
    pub v_ref: f64,
}

impl Reference {
    /// The optimal reference of a vehicle arriving at `t0` with speed `v0` on a zone of length
    /// `length`, travel-time weight `beta`. Requires `v0 > 0` or `beta > 0`.
    pub fn new(t0: f64, v0: f64, length: f64, beta: f64) -> Reference {
        assert!(length > 0.0 && beta >= 0.0 && v0 >= 0.0);
        assert!(v0 > 0.0 || beta > 0.0, "v0 = 0 with beta = 0 never arrives");
        let tau = travel_time(v0, length, beta);
        let a = 3.0 * (v0 * tau - length) / tau.powi(3);
        let tm = t0 + tau;
        let b = -a * tm;
        let c = v0 - a * t0 * t0 / 2.0 - b * t0;
        let d = -(a * t0.powi(3) / 6.0 + b * t0 * t0 / 2.0 + c * t0);
        Reference { t0, tm, a, b, c, d }
    }

    pub fn u(&self, t: f64) -> f64 {
        self.a * t + self.b
    }

    pub fn v(&self, t: f64) -> f64 {
        self.a * t * t / 2.0 + self.b * t + self.c
    }

    pub fn x(&self, t: f64) -> f64 {
        self.a * t.powi(3) / 6.0 + self.b * t * t / 2.0 + self.c * t + self.d
    }

    /// The target the QP tracks at time `t`, kept inside the limits.
    ///
    /// Rule after t_m (the formula would keep decelerating): u_ref = 0 and v_ref = v*(t_m), i.e.
    /// cruise at the optimal exit speed. Before use, u_ref is clamped into [u_min, u_max] and v_ref
    /// into [v_min, v_max].
    pub fn target(&self, t: f64, u_lim: (f64, f64), v_lim: (f64, f64)) -> Target {
        let (u, v) = if t >= self.tm {
            (0.0, self.v(self.tm))
        } else {
            (self.u(t), self.v(t))
        };
        Target {
            u_ref: u.clamp(u_lim.0, u_lim.1),
            v_ref: v.clamp(v_lim.0, v_lim.1),
        }
    }
}

/// tau = t_m - t_0, the root of 2 beta tau^4 = 3 (v0 tau - L)(v0 tau - 3L) in (0, L/v0).
pub fn travel_time(v0: f64, length: f64, beta: f64) -> f64 {
    if v0 <= 0.0 {
        return (9.0 * length * length / (2.0 * beta)).powf(0.25);
    }
    if beta == 0.0 {
        // Energy only: cruise at v0 (a = 0).
        return length / v0;
    }
    let f =
        |tau: f64| 2.0 * beta * tau.powi(4) - 3.0 * (v0 * tau - length) * (v0 * tau - 3.0 * length);
    // f(0) = -9 L^2 < 0 and f(L/v0) = 2 beta (L/v0)^4 > 0; f is increasing on the interval.
    let (mut lo, mut hi) = (0.0, length / v0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-15 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The five optimality conditions, as residuals.
    fn residuals(r: &Reference, v0: f64, length: f64, beta: f64) -> [f64; 5] {
        [
            r.v(r.t0) - v0,
            r.x(r.t0),
            r.x(r.tm) - length,
            r.u(r.tm),
            beta - r.b * r.b / 2.0 + r.a * r.c,
        ]
    }

    #[test]
    fn optimality_conditions_hold_from_lab_to_full_scale() {
        for &length in &[1.0, 3.04, 50.0, 400.0] {
            for &beta in &[0.05, 0.444, 1.0, 3.85, 17.3, 100.0] {
                for &v0_frac in &[0.0, 0.01, 0.1, 0.33, 0.5, 0.8, 1.0] {
                    // Speeds scale with the zone: 1 m/s in the lab, 30 m/s at full scale.
                    let v0 = v0_frac * if length > 10.0 { 30.0 } else { 1.0 };
                    for &t0 in &[0.0, 7.3, 250.0] {
                        let r = Reference::new(t0, v0, length, beta);
                        let tau = r.tm - r.t0;
                        for (n, res) in residuals(&r, v0, length, beta).iter().enumerate() {
                            // Relative to the scale of the terms involved.
                            let scale = 1.0 + length + beta + (r.b * r.b).abs() + (r.a * r.c).abs();
                            assert!(
                                res.abs() <= 1e-9 * scale,
                                "condition {n} residual {res} (L={length} beta={beta} v0={v0} t0={t0})"
                            );
                        }
                        // Never the spurious root.
                        assert!(tau > 0.0);
                        if v0 > 0.0 {
                            assert!(tau <= length / v0 * (1.0 + 1e-12), "tau {tau}");
                            assert!(tau < 3.0 * length / v0);
                        }
                        assert!(r.a <= 0.0);
                        assert!((r.v(r.tm) - (-beta / r.a)).abs() < 1e-9 * (1.0 + r.v(r.tm)));
                    }
                }
            }
        }
    }

    #[test]
    fn spurious_root_exists_and_is_avoided() {
        // For a small beta the quartic has more roots above 3L/v0; check one is there and that
        // we are not on it.
        let (v0, length, beta) = (1.0, 3.04, 0.0005);
        let tau = travel_time(v0, length, beta);
        let f = |t: f64| 2.0 * beta * t.powi(4) - 3.0 * (v0 * t - length) * (v0 * t - 3.0 * length);
        // f > 0 just above 3L/v0; scan up for where it turns negative, then for the next root.
        let start = 3.0 * length / v0;
        let neg = (1..2000)
            .map(|n| start + n as f64 * 0.01)
            .find(|&t| f(t) < 0.0)
            .unwrap();
        let (mut lo, mut hi) = (neg, 1000.0 * length / v0);
        assert!(f(lo) < 0.0 && f(hi) > 0.0);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if f(mid) < 0.0 {
                lo = mid
            } else {
                hi = mid
            }
        }
        assert!(
            hi - lo < 1e-9 * hi,
            "bisection converged on a sign change of f"
        );
        assert!(tau < length / v0 && lo > 3.0 * length / v0);
    }

    #[test]
    fn after_tm_cruise_at_exit_speed_and_clamp() {
        let r = Reference::new(0.0, 0.3, 3.04, 0.444);
        let t = r.target(r.tm + 1.0, (-2.0, 2.0), (0.0, 1.0));
        assert_eq!(t.u_ref, 0.0);
        assert!((t.v_ref - r.v(r.tm).min(1.0)).abs() < 1e-12);
        let clamped = r.target(r.t0, (-2.0, 0.01), (0.0, 0.2));
        assert_eq!(clamped.u_ref, 0.01);
        assert_eq!(clamped.v_ref, 0.2);
    }
}
