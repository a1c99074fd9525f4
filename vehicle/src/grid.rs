//! The Delta grid a time-driven controller decides on.
//!
//! Lockstep: the QP instants of the shared grid (every `qp_every` ticks), so every process agrees
//! on them. Realtime: the first decision point of each Delta period, the grid as the wall clock
//! delivers it (inputs come when they come).

use mergebed_common::event::own_trigger;
use mergebed_common::model::Model;
use mergebed_common::report::EventCounts;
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

/// When a controller that decides at entry and on the Delta grid decides (full throttle, IDM).
#[derive(Debug, Clone, Default)]
pub struct EntryAndGrid {
    grid: DeltaGrid,
    entered: bool,
}

impl EntryAndGrid {
    pub fn new(clock: Clock) -> EntryAndGrid {
        EntryAndGrid {
            grid: DeltaGrid::new(clock),
            entered: false,
        }
    }

    /// Whether to decide at `tick`, and the events counted there (the first call is the entry).
    pub fn at(&mut self, tick: Tick, model: &Model) -> (bool, EventCounts) {
        let due = self.grid.due(tick, model);
        let entry = !std::mem::replace(&mut self.entered, true);
        let events = EventCounts {
            entry: entry as u64,
            ..EventCounts::default()
        };
        (due || entry, events)
    }
}
