//! Inputs as they reach the process, in either clock: each is checked, counted for a lockstep
//! barrier that may wait for it, and handed to the emulated network, which delivers it now,
//! later or never; what it delivers is taken here.

use crate::Vehicle;
use mergebed_common::network::Admit;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, Sensed};
use mergebed_protocol::Rejection;

impl Vehicle {
    /// An input reached the process: count it, advance the clock to its instant and hand it to
    /// the emulated network, which delivers it now or later (or never).
    pub(crate) fn receive(&mut self, message: &Message) -> Result<(), Rejection> {
        let tick = self.arrive(message)?;
        self.clock = self.clock.max(tick);
        if self.edge.admit(message) == Admit::Deliver {
            self.take(message)?;
        }
        Ok(())
    }

    /// An input reached the process: check it is addressed here and count it for the lockstep
    /// barrier (whatever the emulated network does with it next). Its instant.
    fn arrive(&mut self, message: &Message) -> Result<Tick, Rejection> {
        match message {
            Message::Measurement(m) => {
                if m.vehicle != self.id {
                    return Err(Rejection::NotMine(m.vehicle));
                }
                self.arrived_own = Some(self.arrived_own.map_or(m.tick, |t| t.max(m.tick)));
                Ok(m.tick)
            }
            Message::NeighbourUpdate(n) => {
                if n.to != self.id {
                    return Err(Rejection::NotMine(n.to));
                }
                self.count_input(n.tick, |r| r.neighbour_updates += 1);
                Ok(n.tick)
            }
            Message::Index(i) => {
                if i.vehicle != self.id {
                    return Err(Rejection::NotMine(i.vehicle));
                }
                self.count_input(i.tick, |r| r.index_updates += 1);
                Ok(i.tick)
            }
            _ => Err(Rejection::Unexpected),
        }
    }

    /// Takes an input the network delivered.
    fn take(&mut self, message: &Message) -> Result<(), Rejection> {
        match message {
            Message::Measurement(m) => {
                self.on_measurement(m)?;
                self.note_pending(m.tick);
            }
            Message::NeighbourUpdate(n) => {
                let missed = self.note_update_seq(n);
                self.on_neighbour(n, missed)?;
                // A decision is stamped with the instant of the own measurement it uses: the
                // neighbour's report may come from another plant whose clock runs ahead, and a
                // command stamped with that plant's tick would be refused by this one's.
                if let Some(own) = self.own {
                    self.note_pending(own.tick);
                }
            }
            Message::Index(i) => self.on_index(i)?,
            _ => return Err(Rejection::Unexpected),
        }
        Ok(())
    }

    /// Takes the inputs the emulated network held until instant `now`. One that is no longer of
    /// use (stale, or about a neighbour that changed meanwhile) is simply dropped.
    pub(crate) fn take_released(&mut self, now: Tick) {
        for m in self.edge.release(now) {
            let _ = self.take(&m);
        }
    }

    fn on_measurement(&mut self, m: &Measurement) -> Result<(), Rejection> {
        if self.own.is_some_and(|o| o.tick >= m.tick) {
            return Err(Rejection::Stale);
        }
        self.check_decided_on_own();
        self.entry.get_or_insert(*m);
        if let Some(c) = self.decider.local() {
            c.on_measurement(m);
        }
        if m.departed {
            self.departed = true;
        }
        self.own = Some(*m);
        Ok(())
    }

    /// `idm`: its sensor's reading, beside the measurement.
    pub(crate) fn on_sensed(&mut self, s: &Sensed) -> Result<(), Rejection> {
        if s.vehicle != self.id {
            return Err(Rejection::NotMine(s.vehicle));
        }
        if self.sensed.is_some_and(|o| o.tick >= s.tick) {
            return Err(Rejection::Stale);
        }
        self.sensed = Some(*s);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_protocol::wire::Command;

    #[test]
    fn inputs_it_cannot_use_are_refused_with_the_reason() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(&mut v, &[index(4, 1, None), meas(2, 4, 0.0, 0.5)]);
        let r = |v: &mut Vehicle, m: Message| v.handle(&m, None).unwrap_err();
        assert_eq!(r(&mut v, meas(3, 6, 0.0, 0.5)), Rejection::NotMine(3));
        assert_eq!(r(&mut v, meas(2, 2, 0.0, 0.5)), Rejection::Stale);
        assert_eq!(r(&mut v, meas(2, 4, 0.0, 0.5)), Rejection::Stale);
        // Vehicle 1 is not its leader (it has none yet).
        assert_eq!(
            r(&mut v, leader_state(4, 2.0, 0.5)),
            Rejection::NotANeighbour(1)
        );
        // Strictly older only: a second index update of the same instant is taken.
        assert_eq!(r(&mut v, index(2, 1, None)), Rejection::Stale);
        assert!(v.handle(&index(4, 1, None), None).is_ok());
        let command = Message::Command(Command {
            vehicle: 2,
            tick: 4,
            u: 0.0,
            stamp_us: 0,
        });
        assert_eq!(r(&mut v, command).reason(), "unexpected_kind");
    }
}
