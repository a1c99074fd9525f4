//! Who hears which state report, in either clock: each report goes to the followers it affects
//! (at most two) and to no one else, numbered per follower and neighbour. The emulated network's
//! losses and delays on the state channel are met here too, so that both clocks route alike.

use crate::Coordinator;
use mergebed_common::dynamics::State;
use mergebed_common::network::Admit;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Message, NeighbourUpdate, StateReport};
use mergebed_protocol::{Neighbour, Rejection, VehicleId};

impl Coordinator {
    /// A vehicle's state report as it reached the process.
    pub(crate) fn on_report(
        &mut self,
        message: &Message,
        r: &StateReport,
        out: &mut Vec<Message>,
    ) -> Result<(), Rejection> {
        if !self.roads.contains_key(&r.vehicle) {
            return Err(Rejection::UnknownVehicle(r.vehicle));
        }
        // Once lost, the coordinator reports for the vehicle from localization; a
        // report of the process itself (back after a freeze or a cut link) would
        // contradict those.
        if self.lost.contains(&r.vehicle) {
            return Err(Rejection::VehicleLost(r.vehicle));
        }
        self.count_report(r.vehicle);
        if self.edge.admit(message) == Admit::Deliver {
            let routed = self.take_report(r, r.tick)?;
            self.count_routed(&routed);
            out.extend(routed);
        }
        Ok(())
    }

    /// A vehicle's report as the network delivers it: the centre of its event box, forwarded
    /// to its followers stamped with instant `at` (later than its own when it was delayed:
    /// followers count updates by the instant they are sent at).
    pub(crate) fn take_report(
        &mut self,
        r: &StateReport,
        at: Tick,
    ) -> Result<Vec<Message>, Rejection> {
        if !self.seen.contains(&r.vehicle) {
            // Not refused: its vehicle is in the run and decided on a measurement the plant
            // sent before its frame; it is taken as soon as that frame enters the vehicle.
            if self.early.get(&r.vehicle).is_none_or(|e| e.tick <= r.tick) {
                self.early.insert(r.vehicle, *r);
            }
            return Ok(Vec::new());
        }
        self.anchors.insert(r.vehicle, State::new(r.x, r.v));
        if r.seq > 0 {
            let last = self.report_seq.insert(r.vehicle, r.seq).unwrap_or(0);
            self.counters.missed_reports += r.seq.saturating_sub(last + 1) as u64;
        }
        if !self.queue.contains(r.vehicle) {
            if self.crossed.contains(&r.vehicle) {
                self.counters.after_departure += 1;
                return Ok(Vec::new());
            }
            return Err(Rejection::NotInQueue(r.vehicle));
        }
        if self
            .last_report
            .get(&r.vehicle)
            .is_some_and(|l| l.tick > r.tick)
        {
            self.counters.superseded += 1;
            return Ok(Vec::new());
        }
        self.reports.push((r.tick, r.vehicle));
        Ok(self.route(r, at))
    }

    /// The reports the emulated network held until instant `now`, forwarded now. One that can
    /// no longer be used (its vehicle left the queue, or was lost, meanwhile) is dropped.
    pub(crate) fn release_reports(&mut self, now: Tick) -> Vec<Message> {
        let mut out = Vec::new();
        for m in self.edge.release(now) {
            if let Message::StateReport(r) = m {
                if !self.lost.contains(&r.vehicle) {
                    out.extend(self.take_report(&r, now).unwrap_or_default());
                }
            }
        }
        out
    }

    /// Forwards a state report to the followers it affects, as news of instant `at`.
    pub(crate) fn route(&mut self, r: &StateReport, at: Tick) -> Vec<Message> {
        self.last_report.insert(r.vehicle, *r);
        self.counters.reports_routed += 1;
        let mut out = Vec::new();
        for (to, neighbour) in self.queue.affected_by(r.vehicle) {
            if self.lost.contains(&to) {
                continue;
            }
            out.push(self.update(to, neighbour, r, at));
        }
        out
    }

    /// The update telling `to` the state of `r.vehicle`, its `neighbour`, numbered in the
    /// stream of updates about that vehicle to that follower.
    pub(crate) fn update(
        &mut self,
        to: VehicleId,
        neighbour: Neighbour,
        r: &StateReport,
        at: Tick,
    ) -> Message {
        let seq = self.update_seq.entry((to, r.vehicle)).or_default();
        *seq += 1;
        Message::NeighbourUpdate(NeighbourUpdate {
            to,
            about: r.vehicle,
            neighbour,
            tick: at,
            seq: *seq,
            t: r.t,
            x: r.x,
            v: r.v,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    /// A realtime coordinator of vehicles 1 and 2, both on the main road.
    fn two_on_main() -> Coordinator {
        Coordinator::new(
            [(1, Road::Main), (2, Road::Main)].into_iter().collect(),
            1,
            Clock::Realtime,
            Mode::Event,
            &model(),
        )
    }

    /// Realtime: a vehicle's first report can overtake the plant's frame that enters it. It is
    /// held, not refused, and routed once the frame comes.
    #[test]
    fn a_report_before_its_vehicles_entry_is_held_until_the_frame() {
        use Road::*;
        let mut c = two_on_main();
        c.handle(&frame(meas(1, Main, 1, false)), None).unwrap();
        // Vehicle 2's report comes first, then the frame that enters it: vehicle 2 is 1's
        // follower, so nothing routes it yet.
        assert_eq!(c.handle(&report(2, 3), None).unwrap(), vec![]);
        c.handle(&frame(meas(2, Main, 3, false)), None).unwrap();
        assert_eq!(c.last_report.get(&2).map(|r| r.tick), Some(3));
        // Vehicle 1 is in: its report goes to its follower 2 at once.
        let out = c.handle(&report(1, 4), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(2, 1, Neighbour::Leader)]);
        // Once 1 crossed and left the queue (when 2 crossed too), a report of it that comes
        // late is taken, not forwarded, not refused.
        c.handle(&frame(meas(1, Main, 5, true)), None).unwrap();
        c.handle(&frame(meas(2, Main, 6, true)), None).unwrap();
        assert_eq!(c.handle(&report(1, 7), None).unwrap(), vec![]);
        assert_eq!(c.counters.after_departure, 1);
    }

    /// The follower whose leader's report came before the leader's own entry gets it with the
    /// leader's place, as soon as both are in.
    #[test]
    fn a_held_report_reaches_the_followers_when_its_vehicle_enters() {
        use Road::*;
        let mut c = two_on_main();
        assert_eq!(c.handle(&report(1, 2), None).unwrap(), vec![]);
        let out = c
            .handle(
                &instant(
                    3,
                    &[meas(1, Main, 3, false), meas(2, Main, 3, false)],
                    false,
                ),
                None,
            )
            .unwrap();
        assert!(
            neighbour_updates(&out).contains(&(2, 1, Neighbour::Leader)),
            "{out:?}"
        );
    }

    #[test]
    fn a_report_reaches_exactly_the_followers_it_affects() {
        let mut c = lab();
        let out = c.handle(&report(2, 10), None).unwrap();
        assert_eq!(
            neighbour_updates(&out),
            vec![(3, 2, Neighbour::Merge), (5, 2, Neighbour::Leader)]
        );
        let out = c.handle(&report(4, 10), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
        assert!(neighbour_updates(&c.handle(&report(5, 10), None).unwrap()).is_empty());
    }
}
