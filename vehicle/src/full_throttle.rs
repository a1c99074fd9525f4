//! `control.kind = "full-throttle"`: always u_max. A deliberately unsafe controller, what the
//! shield (`control.shield`) is tested on: alone it drives vehicles into each other; shielded, it
//! may not.
//!
//! It reports at entry and on the Delta grid, as time-driven control does, so that its followers
//! (and their shields) know where it is; past the merging point it only reports.

use crate::grid::EntryAndGrid;
use mergebed_common::controller::{Controller, Decision, Situation};
use mergebed_common::model::Model;
use mergebed_protocol::Clock;

pub struct FullThrottle {
    model: Model,
    when: EntryAndGrid,
}

impl FullThrottle {
    pub fn new(clock: Clock, model: &Model) -> FullThrottle {
        FullThrottle {
            model: model.clone(),
            when: EntryAndGrid::new(clock),
        }
    }
}

impl Controller for FullThrottle {
    fn decide(&mut self, s: &Situation) -> Decision {
        let (decides, events) = self.when.at(s.tick, &self.model);
        if !decides || (s.departed && s.reported_this_measurement()) {
            return Decision {
                events,
                ..Decision::default()
            };
        }
        Decision {
            command: (!s.departed).then_some(self.model.u_max),
            report: true,
            events,
            ..Decision::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::dynamics::State;
    use mergebed_protocol::wire::Measurement;
    use mergebed_protocol::Road;

    #[test]
    fn full_throttle_at_entry_and_on_the_grid_reports_only_once_past_the_merge() {
        let s = mergebed_common::testing::lab5();
        let m = Model::from_scenario(&s);
        let mut c = FullThrottle::new(Clock::Lockstep, &m);
        let own = |tick, departed| Measurement {
            vehicle: 1,
            road: Road::Main,
            tick,
            t: tick as f64 / 60.0,
            x: 1.0,
            v: 0.5,
            departed,
            stamp_us: 0,
        };
        let at = |tick, departed, last: Option<u64>| Situation {
            last_report: last.map(|t| (t, State::new(1.0, 0.5))),
            ..Situation::measured(own(tick, departed))
        };
        let d = c.decide(&at(2, false, None));
        assert_eq!(
            (d.command, d.report, d.events.entry),
            (Some(m.u_max), true, 1)
        );
        // Sensing every 2 ticks, Delta every 3: 4 is off the grid, 6 is on it.
        assert_eq!(c.decide(&at(4, false, Some(2))), Decision::default());
        let d = c.decide(&at(6, false, Some(2)));
        assert_eq!((d.command, d.report), (Some(m.u_max), true));
        let d = c.decide(&at(12, true, Some(6)));
        assert_eq!((d.command, d.report), (None, true));
        assert!(!c.decide(&at(18, true, Some(18))).report);
    }
}
