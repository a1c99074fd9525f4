//! The numbers the control math uses, derived once from a validated [`Scenario`].

use crate::scenario::{Minima, Scenario, XV};
use mergebed_protocol::timebase::Timebase;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// Zone length L, m.
    pub length: f64,
    /// How far past MP a simulated body is carried before it is retired, m.
    pub exit_length: f64,
    pub phi: f64,
    pub delta: f64,
    pub u_min: f64,
    pub u_max: f64,
    pub v_min: f64,
    pub v_max: f64,
    pub k: [f64; 4],
    pub lambda: f64,
    pub c3: f64,
    pub beta: f64,
    pub minima: Minima,
    /// Event box half-widths.
    pub s: XV,
    /// Noise bounds.
    pub noise: XV,
    pub timebase: Timebase,
    /// Ticks between two updates of the applied command (1: commands apply at once).
    pub actuation_every: u64,
    /// Per-tick retention factor of the drive lag, exp(-dt / tau) (0: no lag).
    pub lag_retention: f64,
}

impl Model {
    pub fn from_scenario(s: &Scenario) -> Model {
        let timebase =
            Timebase::new(s.sensing.rate_hz, s.control.delta_t).expect("validated scenario");
        Model {
            length: s.road.length,
            exit_length: s.road.exit_length.unwrap_or(s.road.length),
            phi: s.safety.phi,
            delta: s.safety.delta,
            u_min: s.limits.u_min,
            u_max: s.limits.u_max,
            v_min: s.limits.v_min,
            v_max: s.limits.v_max,
            k: s.control.k,
            lambda: s.control.lambda,
            c3: s.control.c3,
            beta: s.beta(),
            minima: s.control.minima,
            s: s.event.s,
            noise: s.sensing.noise,
            timebase,
            actuation_every: s
                .plant
                .actuation_period
                .and_then(|p| timebase.ticks_in(p))
                .unwrap_or(1),
            lag_retention: s
                .plant
                .tracking_lag
                .map_or(0.0, |tau| (-timebase.dt / tau).exp()),
        }
    }

    /// Half-widths of the worst-case box the event QP guards, around a measured state.
    ///
    /// The event box is `s` around the *measured* state, and events are only seen at samples.
    /// So between two events the *true* state can be off the box centre by s (the event
    /// threshold), plus the noise bound (the centre itself was measured), plus what the state can
    /// move in one sensing period before the sample that shows the event (the sampling caveat of
    /// docs/model.md: at 30 Hz and |u| = 2 the speed moves 0.067 m/s per sample). Guarding this
    /// wider box keeps the theorem's guarantee on the true state, at the price of some
    /// conservativeness.
    pub fn guard_box(&self) -> XV {
        let period = self.timebase.dt * self.timebase.sense_every as f64;
        XV {
            x: self.s.x + self.noise.x + self.v_max * period,
            v: self.s.v + self.noise.v + self.u_max.max(-self.u_min) * period,
        }
    }
}
