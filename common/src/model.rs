//! The numbers the control math uses, derived once from a validated [`Scenario`].

use crate::dynamics::State;
use crate::event::StateBox;
use crate::network::NetworkModel;
use crate::scenario::{
    Cascade, CbfRows, ControllerKind, ExternalSpec, Insertion, LostFallback, Minima, QpBackend,
    Scenario, XV,
};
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
    /// The QP solver, and whether every QP is cross-checked with the other one.
    pub qp_solver: QpBackend,
    pub verify_qp: bool,
    /// The paper's rear-end and merging rows, or the braking-aware ones.
    pub rows: CbfRows,
    /// The vehicles' controller.
    pub controller: ControllerKind,
    /// Commands pass through the braking-aware rows (`control.shield`).
    pub shield: bool,
    /// `control.kind = "idm"`: its parameters (defaults filled in).
    pub idm: IdmParams,
    /// `control.external`: lockstep reply timeout and realtime reply deadline, s.
    pub external_timeout_s: f64,
    pub external_deadline_s: f64,
    /// Event box half-widths.
    pub s: XV,
    /// When neighbour reports trigger a re-solve.
    pub cascade: Cascade,
    /// How far below a neighbour's announced box a follower guards (`guarded` only).
    pub guard_margin: XV,
    /// Noise bounds.
    pub noise: XV,
    pub timebase: Timebase,
    /// How scheduled arrivals enter.
    pub insertion: Insertion,
    /// Ticks between two updates of the applied command (1: commands apply at once).
    pub actuation_every: u64,
    /// Per-tick retention factor of the drive lag, exp(-dt / tau) (0: no lag).
    pub lag_retention: f64,
    /// What the body of a lost vehicle process does.
    pub lost_fallback: LostFallback,
    /// The emulated network's faults, applied by each receiving role (derived from the
    /// scenario, never serialized on its own).
    #[serde(skip)]
    pub network: NetworkModel,
}

/// The intelligent driver model's parameters (vehicle/src/idm.rs; `[control.idm]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdmParams {
    pub v0: f64,
    pub t_headway: f64,
    pub s0: f64,
    pub a: f64,
    pub b: f64,
    pub exponent: f64,
    pub range: f64,
}

impl IdmParams {
    /// Treiber, Hennecke and Helbing (2000), Table I: a = 0.73 m/s^2, b = 1.67 m/s^2, delta = 4
    /// (their T = 1.6 s, s0 = 2 m and v0 = 120 km/h are the scenario's phi, delta and v_max
    /// here, its own headway and limits).
    pub const TREIBER_A: f64 = 0.73;
    pub const TREIBER_B: f64 = 1.67;
    pub const TREIBER_S0: f64 = 2.0;

    fn of(s: &Scenario) -> IdmParams {
        let spec = s.control.idm.unwrap_or_default();
        let s0 = if s.safety.delta > 0.0 {
            s.safety.delta
        } else {
            IdmParams::TREIBER_S0
        };
        IdmParams {
            v0: spec.v0.unwrap_or(s.limits.v_max),
            t_headway: spec.t_headway.unwrap_or(s.safety.phi),
            s0: spec.s0.unwrap_or(s0),
            a: spec.a.unwrap_or(IdmParams::TREIBER_A.min(s.limits.u_max)),
            b: spec.b.unwrap_or(IdmParams::TREIBER_B.min(-s.limits.u_min)),
            exponent: spec.exponent.unwrap_or(4.0),
            range: spec.range.unwrap_or(s.road.length),
        }
    }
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
            qp_solver: s.control.solver,
            verify_qp: s.control.verify_qp,
            rows: s.control.rows,
            controller: s.control.kind,
            shield: s.control.shield.unwrap_or(false),
            idm: IdmParams::of(s),
            external_timeout_s: s
                .control
                .external
                .map_or(ExternalSpec::DEFAULT_TIMEOUT_S, |e| e.timeout_s),
            external_deadline_s: s
                .control
                .external
                .and_then(|e| e.deadline_s)
                .unwrap_or(s.control.delta_t),
            s: s.event.s,
            cascade: s.event.cascade,
            guard_margin: match s.event.cascade {
                Cascade::Paper => XV { x: 0.0, v: 0.0 },
                Cascade::Guarded => s.event.guard_margin.unwrap_or(XV {
                    x: s.sensing.noise.x,
                    v: s.event.s.v,
                }),
            },
            noise: s.sensing.noise,
            timebase,
            insertion: s.arrivals.insertion,
            actuation_every: s
                .plant
                .actuation_period
                .and_then(|p| timebase.ticks_in(p))
                .unwrap_or(1),
            lag_retention: s
                .plant
                .tracking_lag
                .map_or(0.0, |tau| (-timebase.dt / tau).exp()),
            lost_fallback: s.plant.lost_fallback,
            network: NetworkModel::from_scenario(s, &timebase),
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
    /// conservativeness. On an emulated network that delays V2I messages (or loses reports,
    /// which the coordinator fills in a sensing period late) a follower hears of a new box late,
    /// so the box grows by what the state can move in that lag too
    /// ([`NetworkModel::v2i_lag_s`]).
    pub fn guard_box(&self) -> XV {
        let sensing = self.timebase.dt * self.timebase.sense_every as f64;
        let period = sensing + self.network.v2i_lag_s(self.timebase.dt, sensing);
        XV {
            x: self.s.x + self.noise.x + self.v_max * period,
            v: self.s.v + self.noise.v + self.u_max.max(-self.u_min) * period,
        }
    }

    /// The box a neighbour announces by reporting `report`: its true state stays inside until
    /// its next report (its own event rule, with the margins of [`Model::guard_box`]).
    pub fn announced_box(&self, report: State) -> StateBox {
        StateBox::around(report, self.guard_box(), self)
    }

    /// The box a follower's event QP guards for a neighbour whose latest report is `report`:
    /// the announced box, extended below by the guard margin (docs/model.md, "Cascade-free
    /// triggering"). Only the lower corner of a neighbour's box enters the worst cases, as the
    /// rear-end and merging rows grow with the neighbour's position and speed.
    pub fn guarded_box(&self, report: State) -> StateBox {
        let mut b = self.announced_box(report);
        b.x.lo = (b.x.lo - self.guard_margin.x).max(0.0);
        b.v.lo = (b.v.lo - self.guard_margin.v).max(0.0);
        b
    }

    /// Does a neighbour's new report need a re-solve of a follower that guards `guarded`? Under
    /// the paper's rule always; `guarded`: only when the announced box reaches below the
    /// guarded lower corner, the only part of it the follower's constraint relies on.
    pub fn needs_resolve(&self, guarded: &StateBox, report: State) -> bool {
        match self.cascade {
            Cascade::Paper => true,
            Cascade::Guarded => {
                let announced = self.announced_box(report);
                announced.x.lo < guarded.x.lo || announced.v.lo < guarded.v.lo
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics;
    use crate::event::left_box;
    use crate::noise::NoiseSource;
    use proptest::prelude::*;

    fn model(name: &str) -> Model {
        let text = match name {
            "lab" => crate::testing::LAB5,
            _ => crate::testing::TABLE1_SPARSE,
        };
        Model::from_scenario(&Scenario::from_toml(text).unwrap())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        /// The invariant of cascade-free triggering: a neighbour's true state never leaves the
        /// region its follower guards. The neighbour drives with random piecewise-constant
        /// controls and reports on its event rule (and at random other instants, as when its
        /// own neighbours make it re-solve); the follower re-solves only when a report needs
        /// it, and at random instants of its own. At every tick the neighbour's true position
        /// and speed are above the guarded lower corner: the only part the follower's rear-end
        /// and merging rows depend on.
        #[test]
        fn a_neighbour_stays_inside_what_its_follower_guards(
            lab in any::<bool>(),
            seed in any::<u64>(),
            v0 in 0.0f64..1.0,
            controls in proptest::collection::vec((-1.0f64..=1.0, 1usize..40), 1..30),
            extra_reports in proptest::collection::vec(any::<bool>(), 64),
            follower_solves in proptest::collection::vec(any::<bool>(), 64),
        ) {
            let m = model(if lab { "lab" } else { "table1" });
            prop_assert_eq!(m.cascade, Cascade::Guarded);
            let v0 = v0 * m.v_max;
            let mut noise = NoiseSource::new(seed, 7, m.noise);
            let mut truth = State::new(0.0, v0);
            let mut reported = noise.measure(truth);
            let mut guard = m.guarded_box(reported);
            let mut tick = 0u64;
            let mut k = 0usize;
            for (u_frac, ticks) in controls {
                let u = if u_frac >= 0.0 { u_frac * m.u_max } else { -u_frac * m.u_min };
                for _ in 0..ticks {
                    truth = dynamics::step(truth, u, m.timebase.dt, 0.0, m.v_max).state;
                    tick += 1;
                    if m.timebase.is_sensing(tick) {
                        let measured = noise.measure(truth);
                        k += 1;
                        // The neighbour's event rule, or a re-solve for reasons of its own.
                        if left_box(reported, measured, m.s) || extra_reports[k % 64] {
                            reported = measured;
                            if m.needs_resolve(&guard, reported) || follower_solves[k % 64] {
                                guard = m.guarded_box(reported);
                            }
                        } else if follower_solves[(k * 7) % 64] {
                            // The follower re-solves (an own event) with the latest report.
                            guard = m.guarded_box(reported);
                        }
                    }
                    prop_assert!(
                        truth.x >= guard.x.lo - 1e-12 && truth.v >= guard.v.lo - 1e-12,
                        "tick {}: true {:?} below the guarded corner ({}, {})",
                        tick, truth, guard.x.lo, guard.v.lo
                    );
                }
            }
        }
    }

    #[test]
    fn a_neighbour_that_speeds_up_or_moves_on_needs_no_resolve_one_that_slows_does() {
        let m = model("lab");
        let guard = m.guarded_box(State::new(1.0, 0.6));
        assert!(!m.needs_resolve(&guard, State::new(1.3, 0.6)), "moved on");
        assert!(!m.needs_resolve(&guard, State::new(1.0, 0.7)), "faster");
        assert!(
            !m.needs_resolve(&guard, State::new(1.0, 0.6 - 0.9 * m.s.v)),
            "within the margin"
        );
        assert!(
            m.needs_resolve(&guard, State::new(1.0, 0.6 - 1.1 * m.s.v)),
            "slowed"
        );
        let mut paper = m.clone();
        paper.cascade = Cascade::Paper;
        assert!(paper.needs_resolve(&guard, State::new(1.3, 0.6)));
    }
}
