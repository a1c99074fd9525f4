//! The Delta grid a time-driven controller decides on.
//!
//! Lockstep: the QP instants of the shared grid (every `qp_every` ticks), so every process agrees
//! on them. Realtime: the first decision point of each Delta period, the grid as the wall clock
//! delivers it (inputs come when they come).

use mergebed_common::event::own_trigger;
use mergebed_common::model::Model;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::{Clock, Mode};

#[derive(Debug, Clone, Default)]
pub struct DeltaGrid {
    lockstep: bool,
    /// Realtime: the Delta period of the last decision on the grid.
    last_slot: Option<u64>,
}

impl DeltaGrid {
    pub fn new(clock: Clock) -> DeltaGrid {
        DeltaGrid {
            lockstep: clock.is_lockstep(),
            last_slot: None,
        }
    }

    /// Whether a decision at `tick` is on the grid (and, realtime, takes its period).
    pub fn due(&mut self, tick: Tick, model: &Model) -> bool {
        let tb = &model.timebase;
        let slot = tick / tb.qp_every;
        let due = if self.lockstep {
            own_trigger(Mode::Time, tb, tick, None, None, model.s)
        } else {
            self.last_slot.is_none_or(|last| slot > last)
        };
        if due {
            self.last_slot = Some(slot);
        }
        due
    }
}
