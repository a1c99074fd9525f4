//! Its place in the queue and its neighbours' states, in either clock: index updates set the
//! relations, neighbour updates their states, and a lost index update is made up for from the
//! neighbour updates that follow it, so that the vehicle never ignores one it must guard.

use crate::Vehicle;
use mergebed_common::dynamics::State;
use mergebed_common::queue::Place;
use mergebed_protocol::wire::{IndexUpdate, NeighbourUpdate};
use mergebed_protocol::{Neighbour, Rejection};

impl Vehicle {
    /// Counts the updates about `n.about` lost before `n` (sequence 0: not numbered, as from a
    /// bridge that does not number them); true if any was.
    pub(crate) fn note_update_seq(&mut self, n: &NeighbourUpdate) -> bool {
        if n.seq == 0 {
            return false;
        }
        let last = self.update_seq.insert(n.about, n.seq).unwrap_or(0);
        let missed = n.seq.saturating_sub(last + 1) as u64;
        self.counters.missed_updates += missed;
        missed > 0
    }

    /// A neighbour's new state. `missed`: updates about it were lost before this one, so the
    /// current QP may guard a box that neighbour has long left: re-solve, whatever the cascade
    /// rule says.
    pub(crate) fn on_neighbour(
        &mut self,
        n: &NeighbourUpdate,
        missed: bool,
    ) -> Result<(), Rejection> {
        self.adopt_relation(n);
        let place = self.place.ok_or(Rejection::NotANeighbour(n.about))?;
        let state = State::new(n.x, n.v);
        match n.neighbour {
            Neighbour::Leader if place.leader == Some(n.about) => {
                self.leader = Some((n.about, state));
            }
            Neighbour::Merge if place.merge == Some(n.about) => {
                self.merge = Some((n.about, state));
            }
            _ => return Err(Rejection::NotANeighbour(n.about)),
        }
        if let Some(c) = self.decider.local() {
            c.on_neighbour(n.neighbour, state, missed);
        }
        Ok(())
    }

    /// The coordinator addresses updates by its queue table. An update naming a neighbour this
    /// vehicle does not know, sent after the latest index update it took, means that the index
    /// update telling it so was lost (or is late): it takes the relation from the update (a
    /// relation change, so it re-solves) rather than ignore a vehicle it must guard. It never
    /// forgets a neighbour this way: a lost update that removed one only leaves it guarding a
    /// vehicle it no longer needs to.
    fn adopt_relation(&mut self, n: &NeighbourUpdate) {
        let newer = self.last_index_tick.is_none_or(|t| n.tick > t);
        if !newer || self.leaving || self.finished {
            return;
        }
        let mut place = self.place.unwrap_or(Place {
            index: 0,
            leader: None,
            merge: None,
        });
        let slot = match n.neighbour {
            Neighbour::Leader => &mut place.leader,
            Neighbour::Merge => &mut place.merge,
        };
        if *slot == Some(n.about) {
            return;
        }
        *slot = Some(n.about);
        match n.neighbour {
            Neighbour::Leader => self.leader = None,
            Neighbour::Merge => self.merge = None,
        }
        if let Some(c) = self.decider.local() {
            c.on_neighbour_forgotten(n.neighbour);
            c.on_relation_changed();
        }
        self.counters.relations_adopted += 1;
        self.place = Some(place);
    }

    pub(crate) fn on_index(&mut self, i: &IndexUpdate) -> Result<(), Rejection> {
        if self.last_index_tick.is_some_and(|t| t > i.tick) {
            return Err(Rejection::Stale);
        }
        self.last_index_tick = Some(i.tick);
        if i.index < 0 {
            self.place = None;
            if self.lockstep {
                self.leaving = true;
            } else {
                self.finished = true;
            }
            return Ok(());
        }
        let new = Place {
            index: i.index as usize,
            leader: i.leader,
            merge: i.merge,
        };
        if let Some(old) = self.place {
            if old.leader != new.leader || old.merge != new.merge {
                if let Some(c) = self.decider.local() {
                    c.on_relation_changed();
                }
            }
        }
        if self.leader.is_some_and(|(id, _)| Some(id) != new.leader) {
            self.leader = None;
            if let Some(c) = self.decider.local() {
                c.on_neighbour_forgotten(Neighbour::Leader);
            }
        }
        if self.merge.is_some_and(|(id, _)| Some(id) != new.merge) {
            self.merge = None;
            if let Some(c) = self.decider.local() {
                c.on_neighbour_forgotten(Neighbour::Merge);
            }
        }
        self.place = Some(new);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_common::scenario::Cascade;

    #[test]
    fn cascade_free_a_vehicle_standing_still_hears_every_move_of_its_leader() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[
                index(0, 2, Some(1)),
                leader_state(0, 0.5, 0.0),
                meas(2, 0, 0.0, 0.0),
                go(0, 0, 1, 1),
            ],
        );
        assert_eq!(v.counters.qp_solved, 1);
        // It stands still (its own box never moves); the leader moves on: it must re-solve,
        // or it would wait for ever.
        feed(
            &mut v,
            &[
                leader_state(2, 0.8, 0.5),
                meas(2, 2, 0.0, 0.0),
                go(2, 2, 1, 0),
            ],
        );
        assert_eq!(v.counters.qp_solved, 2);
    }

    #[test]
    fn cascade_free_a_leader_moving_on_needs_no_resolve_under_the_papers_rule_it_does() {
        for (cascade, solves) in [(Cascade::Guarded, 1), (Cascade::Paper, 2)] {
            let mut m = model();
            m.cascade = cascade;
            m.guard_margin = match cascade {
                Cascade::Paper => mergebed_common::scenario::XV { x: 0.0, v: 0.0 },
                Cascade::Guarded => m.guard_margin,
            };
            let mut v = Vehicle::new(2, Mode::Event, Clock::Lockstep, m);
            feed(&mut v, &entry_behind_leader());
            // The leader re-centred its box further on, at the same speed.
            let out = feed(
                &mut v,
                &[
                    leader_state(2, 2.3, 0.5),
                    meas(2, 2, 0.01, 0.5),
                    go(2, 2, 1, 0),
                ],
            );
            assert_eq!(
                v.counters.qp_solved,
                solves,
                "{cascade:?}: {:?}",
                kinds(&out)
            );
            // The first report of a neighbour always counts (nothing was guarded yet).
            assert_eq!(v.counters.events.leader, solves, "{cascade:?}");
        }
    }

    #[test]
    fn a_neighbours_update_is_judged_on_the_measurement_decided_on_whatever_came_first() {
        // Past the merging point (cascade-free rule) a leader's news calls for nothing. The
        // instant's measurement that says so may come before the update or after it (in
        // lockstep it comes inside the Go, after the instant's updates): the same decision.
        let own = |departed: bool| {
            let Message::Measurement(mut m) = meas(2, 2, 0.01, 0.5) else {
                unreachable!()
            };
            m.departed = departed;
            Message::Measurement(m)
        };
        let update = leader_state(2, 2.6, 0.1);
        for departed in [false, true] {
            let mut decisions = Vec::new();
            for lockstep_order in [
                vec![own(departed), update.clone(), go(2, 2, 1, 0)],
                vec![update.clone(), go_with(2, own(departed), 1, 0)],
            ] {
                let mut v = vehicle(Mode::Event, Clock::Lockstep);
                feed(&mut v, &entry_behind_leader());
                let out = feed(&mut v, &lockstep_order);
                decisions.push((kinds(&out), v.counters.events.leader));
            }
            for realtime_batch in [
                [own(departed), update.clone()],
                [update.clone(), own(departed)],
            ] {
                let mut v = vehicle(Mode::Event, Clock::Realtime);
                // Realtime: the same inputs without the Go.
                feed(&mut v, &entry_behind_leader()[..3]);
                v.on_idle();
                feed(&mut v, &realtime_batch);
                let out = v.on_idle();
                decisions.push((kinds(&out), v.counters.events.leader));
            }
            let (lockstep, realtime) = decisions.split_at(2);
            assert_eq!(
                lockstep[0], lockstep[1],
                "departed {departed}: {decisions:?}"
            );
            assert_eq!(
                realtime[0], realtime[1],
                "departed {departed}: {decisions:?}"
            );
            // The update left what the QP guards: before the merging point it is an event
            // (a QP and its report), past it nothing.
            let expected = if departed { 1 } else { 2 };
            assert_eq!(
                lockstep[0].1, expected,
                "departed {departed}: {decisions:?}"
            );
            assert_eq!(
                realtime[0].1, expected,
                "departed {departed}: {decisions:?}"
            );
        }
    }

    fn numbered(message: Message, seq: u32) -> Message {
        match message {
            Message::NeighbourUpdate(n) => Message::NeighbourUpdate(NeighbourUpdate { seq, ..n }),
            other => other,
        }
    }

    #[test]
    fn a_gap_in_the_update_numbers_makes_the_next_update_an_event() {
        // As in the cascade-free test above, the leader moving on needs no re-solve: unless
        // updates about it were lost in between (then the QP guarded a box it may have left).
        for (seq, solves, missed) in [(2, 1, 0), (5, 2, 3)] {
            let mut v = vehicle(Mode::Event, Clock::Lockstep);
            feed(
                &mut v,
                &[
                    index(0, 2, Some(1)),
                    numbered(leader_state(0, 2.0, 0.5), 1),
                    meas(2, 0, 0.0, 0.5),
                    go(0, 0, 1, 1),
                ],
            );
            feed(
                &mut v,
                &[
                    numbered(leader_state(2, 2.3, 0.5), seq),
                    meas(2, 2, 0.01, 0.5),
                    go(2, 2, 1, 0),
                ],
            );
            assert_eq!(v.counters.qp_solved, solves, "seq {seq}");
            assert_eq!(v.counters.missed_updates, missed, "seq {seq}");
        }
    }

    #[test]
    fn an_update_about_an_unknown_neighbour_after_a_lost_index_update_sets_the_relation() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 2, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        assert_eq!(v.counters.qp_solved, 1);
        // The index update of tick 2 naming leader 1 was lost; its state update came.
        let out = feed(
            &mut v,
            &[
                leader_state(2, 2.0, 0.5),
                meas(2, 2, 0.01, 0.5),
                go(2, 2, 1, 0),
            ],
        );
        assert_eq!(v.counters.relations_adopted, 1);
        assert_eq!(v.counters.qp_solved, 2, "{:?}", kinds(&out));
        assert_eq!(v.leader.map(|(id, _)| id), Some(1));
        // An update older than the latest index update taken changes no relation.
        let mut w = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut w,
            &[index(4, 2, None), meas(2, 4, 0.0, 0.5), go(4, 4, 0, 1)],
        );
        assert!(w.handle(&leader_state(2, 2.0, 0.5), None).is_err());
        assert_eq!(w.counters.relations_adopted, 0);
    }

    #[test]
    fn dropped_from_the_queue_it_is_done() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 1, None), None).unwrap();
        assert!(!v.is_done());
        v.handle(&index(30, -1, None), None).unwrap();
        assert!(v.is_done());
        let f = v.figures();
        assert_eq!(f.id, 2);
    }
}
