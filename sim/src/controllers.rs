//! `mergebed compare --controllers`: several controllers on the same arrivals and noise, a row
//! each, with the figures the paper's Table I has (QPs where a controller solves them, V2I
//! messages, violations by cause, travel time, energy, fuel) and what a shield did.

use crate::bus::SimOptions;
use crate::compare::{f, pct, run_all, share, violations};
use mergebed_common::report::Report;
use mergebed_common::scenario::{ControllerKind, Scenario, ScenarioError};
use mergebed_protocol::Mode;
use mergebed_run::output::RunData;
use std::fmt::Write as _;

/// One row: a controller, the mode it runs in, shielded or not. Written `ocbf-event`,
/// `ocbf-time`, `full-throttle`, `idm`, each optionally with `+shield`.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerSpec {
    pub name: String,
    pub kind: ControllerKind,
    pub mode: Mode,
    pub shield: bool,
}

impl std::str::FromStr for ControllerSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<ControllerSpec, String> {
        let name = s.trim();
        let (base, shield) = match name.strip_suffix("+shield") {
            Some(b) => (b, true),
            None => (name, false),
        };
        // OCBF runs in either mode (`ocbf-event`, `ocbf-time`); full throttle and IDM decide
        // on the Delta grid, so only time-driven (`Scenario::check_mode`).
        let ocbf = ControllerKind::Ocbf.name();
        let (kind, mode) = match base.split_once('-') {
            Some((k, m)) if k == ocbf && m == Mode::Event.name() => {
                (ControllerKind::Ocbf, Mode::Event)
            }
            Some((k, m)) if k == ocbf && m == Mode::Time.name() => {
                (ControllerKind::Ocbf, Mode::Time)
            }
            _ if base == ControllerKind::FullThrottle.name() => {
                (ControllerKind::FullThrottle, Mode::Time)
            }
            _ if base == ControllerKind::Idm.name() => (ControllerKind::Idm, Mode::Time),
            _ => {
                return Err(format!(
                    "`{name}` is not a controller: ocbf-event, ocbf-time, full-throttle or idm, \
                     each optionally with +shield"
                ))
            }
        };
        Ok(ControllerSpec {
            name: name.to_string(),
            kind,
            mode,
            shield,
        })
    }
}

impl ControllerSpec {
    /// Its run folder's name (`full-throttle-shield`).
    pub fn folder(&self) -> String {
        self.name.replace('+', "-")
    }

    /// The scenario with this controller, validated.
    pub fn scenario(&self, base: &Scenario) -> Result<Scenario, ScenarioError> {
        let mut set = vec![format!("control.kind={}", self.kind.name())];
        // Only where it changes something: an unset shield stays unset (the same scenario and
        // hash as the file's).
        if base.control.shield.unwrap_or(false) != self.shield {
            set.push(format!("control.shield={}", self.shield));
        }
        base.with_overrides(&set)
    }
}

/// Every controller on `base`'s traffic, as many at a time as there are cores; refused before
/// anything runs if one makes the scenario invalid. The QP trace only when `qp_trace`.
pub fn run(
    base: &Scenario,
    specs: &[ControllerSpec],
    qp_trace: bool,
) -> Result<Vec<RunData>, ScenarioError> {
    let scenarios: Vec<Scenario> = specs
        .iter()
        .map(|c| c.scenario(base))
        .collect::<Result<_, _>>()?;
    let jobs: Vec<(&Scenario, SimOptions)> = scenarios
        .iter()
        .zip(specs)
        .map(|(s, c)| {
            let mut opts = SimOptions::new(c.mode);
            opts.keep_qp_trace = qp_trace;
            (s, opts)
        })
        .collect();
    Ok(run_all(&jobs))
}

/// The table, a row per controller, then where each one's infeasible QPs come from.
pub fn table(specs: &[ControllerSpec], runs: &[RunData]) -> String {
    let mut s = String::new();
    if let Some(r) = runs.first().map(|d| &d.report) {
        let _ = writeln!(
            s,
            "# {}: one row per controller, on the same arrivals and noise (seed {}, {} vehicles)\n",
            r.scenario, r.seed, r.vehicles
        );
    }
    let _ = writeln!(s, "| controller | completed | travel time (s) | avg u^2/2 | fuel (mL) | QPs solved | infeasible QPs (share) | true violations (controller + unavoidable) | min b1 / min b2 (m) | V2I messages sent | shield: changed / commands (max, mean change) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    let first_v2i = runs.first().map_or(0, |d| d.report.messages.v2i_sent());
    for (c, d) in specs.iter().zip(runs) {
        let r: &Report = &d.report;
        let shield = r.shield.map_or("-".to_string(), |sh| {
            format!(
                "{} / {} ({:.2}, {:.2})",
                sh.changed, sh.commands, sh.change_max, sh.change_mean
            )
        });
        let qps = if r.qp_solved == 0 {
            "-".to_string()
        } else {
            r.qp_solved.to_string()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} ({}) | {} | {} , {} | {} ({}) | {} |",
            c.name,
            r.completed,
            f(r.travel_time_avg, 2),
            f(r.energy_avg, 2),
            f(r.fuel_avg, 2),
            qps,
            r.qp_infeasible,
            share(r.qp_infeasible, r.qp_solved),
            violations(r),
            f(r.safety.min_b_rear, 3),
            f(r.safety.min_b_merge, 3),
            r.messages.v2i_sent(),
            pct(r.messages.v2i_sent(), first_v2i),
            shield,
        );
    }
    let _ = writeln!(
        s,
        "\nV2I messages: commands + state reports + neighbour updates + index updates, and in brackets as a share of the first row's. A violation is `unavoidable` when even braking at u_min from entry breaks it, given what the neighbour actually did; otherwise it is the controller's. A controller that solves no QP shows `-`."
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::str::FromStr;

    #[test]
    fn controller_names_parse_and_others_are_refused_naming_the_choices() {
        let c = ControllerSpec::from_str("full-throttle+shield").unwrap();
        assert_eq!(
            (c.kind, c.mode, c.shield, c.folder().as_str()),
            (
                ControllerKind::FullThrottle,
                Mode::Time,
                true,
                "full-throttle-shield"
            )
        );
        let c = ControllerSpec::from_str(" ocbf-event ").unwrap();
        assert_eq!(
            (c.kind, c.mode, c.shield),
            (ControllerKind::Ocbf, Mode::Event, false)
        );
        let e = ControllerSpec::from_str("mpc").unwrap_err();
        assert!(
            e.contains("`mpc` is not a controller") && e.contains("ocbf-time"),
            "{e}"
        );
    }
}
