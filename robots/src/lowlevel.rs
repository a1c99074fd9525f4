//! The robot's low level, as the paper's test bed does it: the controller's acceleration u
//! is integrated into a speed set-point, v*(t + ΔT) = v*(t) + u·ΔT, at the motion loop's rate
//! (ΔT a fraction of the sensing period), clamped to the scenario's and the robot's limits and
//! kept within a window of the measured speed (a robot held back does not wind its set-point
//! up); the robot's drive tracks v*, and lane keeping turns it onto its road's centre line.
//! Integrating rather than restarting from the measured speed matters: a drive that lags its
//! set-point by 0.15 s would otherwise deliver only ΔT / 0.15 of u.
//!
//! Lane keeping is a PD law on the lateral offset with the road's curvature fed forward: for a
//! unicycle near the line, ė ≈ v ψ and ψ̇ = ω − v κ, so ω = v κ − k_ψ ψ − k_e v e gives
//! ë + k_ψ ė + k_e v² e = 0 (critically damped at k_ψ² = 4 k_e v²). A car-like robot steers
//! δ = atan(L ω / v) for that ω.

use serde::{Deserialize, Serialize};

/// How the robot turns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Drive {
    /// Differential drive (a unicycle): commands (v, ω).
    Differential {
        /// Largest turn rate, rad/s.
        omega_max: f64,
    },
    /// Car-like: commands (v, δ).
    Ackermann {
        /// Axle distance, m.
        wheelbase: f64,
        /// Largest steering angle, rad.
        steer_max: f64,
    },
}

/// Lane-keeping gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaneGains {
    /// On the lateral offset, 1/m².
    pub k_lateral: f64,
    /// On the heading error, 1/s.
    pub k_heading: f64,
}

impl Default for LaneGains {
    /// Critically damped at 0.5 m/s: k_ψ² = 4 k_e v².
    fn default() -> LaneGains {
        LaneGains {
            k_lateral: 16.0,
            k_heading: 4.0,
        }
    }
}

/// What the robot is told to do, before it is put in its message type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveCommand {
    /// Speed set-point, m/s.
    pub speed: f64,
    /// Turn rate, rad/s (differential drive).
    pub omega: f64,
    /// Steering angle, rad (Ackermann).
    pub steer: f64,
}

impl DriveCommand {
    /// Standing still, wheels straight.
    pub const STOP: DriveCommand = DriveCommand {
        speed: 0.0,
        omega: 0.0,
        steer: 0.0,
    };
}

/// How far the set-point may run ahead of (or behind) the measured speed, m/s.
pub const SETPOINT_WINDOW: f64 = 0.3;

/// The next speed set-point for acceleration `u` after set-point `v` (the speed the robot is
/// driven at): v + u·ΔT, within `[lo, hi]` (the scenario's v limits, the robot's own top
/// speed).
pub fn speed_setpoint(v: f64, u: f64, dt: f64, lo: f64, hi: f64) -> f64 {
    (v + u * dt).clamp(lo.max(0.0), hi.max(lo.max(0.0)))
}

/// The turn that brings the robot back to its road: lateral offset `lateral` (positive left),
/// heading error `heading_error`, speed `v`, the road's curvature `curvature` there (positive
/// turning left).
pub fn lane_keeping(
    drive: &Drive,
    gains: &LaneGains,
    lateral: f64,
    heading_error: f64,
    v: f64,
    curvature: f64,
) -> (f64, f64) {
    let omega = v * curvature - gains.k_heading * heading_error - gains.k_lateral * v * lateral;
    match *drive {
        Drive::Differential { omega_max } => (omega.clamp(-omega_max, omega_max), 0.0),
        Drive::Ackermann {
            wheelbase,
            steer_max,
        } => {
            // At a standstill a car cannot turn: keep the wheels at the road's own curvature.
            let steer = if v.abs() < 1e-3 {
                (wheelbase * curvature).atan()
            } else {
                (wheelbase * omega / v).atan()
            };
            let steer = steer.clamp(-steer_max, steer_max);
            (v * steer.tan() / wheelbase, steer)
        }
    }
}

impl Drive {
    pub fn check(&self) -> Result<(), String> {
        match *self {
            Drive::Differential { omega_max } if !(omega_max > 0.0 && omega_max.is_finite()) => {
                Err("drive.omega_max must be a positive number of rad/s".into())
            }
            Drive::Ackermann {
                wheelbase,
                steer_max,
            } if !(wheelbase > 0.0
                && wheelbase.is_finite()
                && steer_max > 0.0
                && steer_max < std::f64::consts::FRAC_PI_2) =>
            {
                Err("drive: wheelbase must be positive, steer_max between 0 and pi/2 rad".into())
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_set_point_is_v_plus_u_dt_within_the_limits() {
        assert!((speed_setpoint(0.5, 1.0, 0.0067, 0.0, 1.0) - 0.5067).abs() < 1e-12);
        assert_eq!(speed_setpoint(0.99, 2.0, 0.1, 0.0, 1.0), 1.0);
        assert_eq!(speed_setpoint(0.05, -2.0, 0.1, 0.0, 1.0), 0.0);
        // A negative lower limit never makes the robot reverse.
        assert_eq!(speed_setpoint(0.0, -1.0, 0.1, -1.0, 1.0), 0.0);
    }

    #[test]
    fn lane_keeping_turns_back_to_the_line_and_follows_its_curvature() {
        let diff = Drive::Differential { omega_max: 2.0 };
        let g = LaneGains::default();
        // Left of a straight line, heading along it: turn right.
        let (w, _) = lane_keeping(&diff, &g, 0.05, 0.0, 0.5, 0.0);
        assert!(w < 0.0);
        // On an arc of radius 1 m to the left, on the line: turn at v/R.
        let (w, _) = lane_keeping(&diff, &g, 0.0, 0.0, 0.5, 1.0);
        assert!((w - 0.5).abs() < 1e-12);
        let (w, _) = lane_keeping(&diff, &g, 1.0, 0.0, 1.0, 0.0);
        assert_eq!(w, -2.0, "clamped");
        let car = Drive::Ackermann {
            wheelbase: 0.2,
            steer_max: 0.5,
        };
        let (w, steer) = lane_keeping(&car, &g, 0.0, 0.0, 0.5, 1.0);
        assert!((steer - 0.2f64.atan()).abs() < 1e-12 && (w - 0.5).abs() < 1e-9);
    }

    /// The closed loop on a unicycle converges to the line without overshooting far.
    #[test]
    fn the_closed_loop_settles_on_the_line() {
        let diff = Drive::Differential { omega_max: 3.0 };
        let g = LaneGains::default();
        let (mut e, mut psi, v, dt) = (0.1f64, 0.0f64, 0.5, 0.005);
        let mut worst = 0.0f64;
        for k in 0..2000 {
            let (w, _) = lane_keeping(&diff, &g, e, psi, v, 0.0);
            e += v * psi.sin() * dt;
            psi += w * dt;
            if k > 200 {
                worst = worst.max(e.abs());
            }
        }
        assert!(e.abs() < 1e-3, "{e}");
        assert!(worst < 0.1, "{worst}");
    }

    #[test]
    fn bad_drives_are_named() {
        assert!(Drive::Differential { omega_max: 0.0 }.check().is_err());
        assert!(Drive::Ackermann {
            wheelbase: 0.2,
            steer_max: 2.0
        }
        .check()
        .is_err());
    }
}
