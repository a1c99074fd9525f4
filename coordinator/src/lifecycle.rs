//! Arrivals, crossings and losses, in either clock: the queue table follows the vehicles in and
//! out, and each change of place goes out with the new neighbours' last known states, so that a
//! follower never guards a vehicle it knows nothing about.

use crate::{Coordinator, Loss};
use mergebed_common::queue::{Place, PlaceChange};
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{IndexUpdate, Measurement, Message};
use mergebed_protocol::{Neighbour, VehicleId};
use std::collections::BTreeMap;

impl Coordinator {
    /// A vehicle process went away (liveliness): never wait for it again. A process that leaves
    /// after the queue dropped it (or after the run ended) simply finished and is not lost. Its body keeps going
    /// under its last command in the plant. From then on the coordinator reports for it from the
    /// localization stream, on the vehicle's own event rule (a new report whenever the measured
    /// state leaves the box around the last one), so that its followers never guard a ghost
    /// frozen at its last report.
    pub(crate) fn vehicle_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        let mut out = Vec::new();
        let finished =
            self.ended || (self.seen.contains(&vehicle) && !self.queue.contains(vehicle));
        if self.roads.contains_key(&vehicle) && !finished && self.lost.insert(vehicle) {
            self.counters.lost_vehicles.push(vehicle);
            self.counters.losses.push(Loss {
                vehicle,
                detected_tick: self.latest_tick(),
                last_report_tick: self.last_report.get(&vehicle).map(|r| r.tick),
                back_tick: None,
            });
            if self.lockstep {
                self.advance(&mut out);
            }
        }
        out
    }

    /// A lost vehicle's process is back (it froze, or its link was cut, longer than the lease):
    /// it stays out. Its body is under the plant's watchdog and the coordinator reports for it,
    /// so it is told it has left the queue (index -1), and it stops.
    pub(crate) fn vehicle_back(&mut self, vehicle: VehicleId) -> Vec<Message> {
        if !self.lost.contains(&vehicle) || self.ended {
            return Vec::new();
        }
        let tick = self.latest_tick();
        if let Some(l) = self
            .counters
            .losses
            .iter_mut()
            .rev()
            .find(|l| l.vehicle == vehicle && l.back_tick.is_none())
        {
            l.back_tick = Some(tick);
        }
        vec![Message::Index(IndexUpdate {
            vehicle,
            tick,
            index: -1,
            leader: None,
            merge: None,
        })]
    }

    /// Arrivals (first measurement) and crossings (first departed measurement), in vehicle-id
    /// order, arrivals first.
    pub(crate) fn apply_lifecycle(
        &mut self,
        measurements: &[Measurement],
        tick: Tick,
    ) -> Vec<Message> {
        let mut out = Vec::new();
        let mut sorted: Vec<&Measurement> = measurements.iter().collect();
        sorted.sort_by_key(|m| m.vehicle);
        let mut changes = Vec::new();
        let mut entered = Vec::new();
        for m in &sorted {
            if self.seen.insert(m.vehicle) {
                let road = self.roads[&m.vehicle];
                self.counters.arrivals += 1;
                changes.extend(self.queue.arrive(m.vehicle, road));
                entered.push(m.vehicle);
            }
        }
        for m in &sorted {
            if m.departed && self.crossed.insert(m.vehicle) {
                self.counters.crossings += 1;
                if self.queue.is_out_of_order(m.vehicle) {
                    self.counters.out_of_order_crossings += 1;
                }
                changes.extend(self.queue.depart(m.vehicle));
            }
        }
        // Several changes can concern one vehicle; send its final place once.
        let mut last: BTreeMap<VehicleId, Option<Place>> = BTreeMap::new();
        for c in changes {
            match c {
                PlaceChange::Moved(v, p) => {
                    last.insert(v, Some(p));
                }
                PlaceChange::Dropped(v) => {
                    last.insert(v, None);
                }
            }
        }
        for (v, place) in last {
            if self.lost.contains(&v) {
                continue;
            }
            let (index, leader, merge) = match place {
                Some(p) => (p.index as i32, p.leader, p.merge),
                None => (-1, None, None),
            };
            // A vehicle dropped and re-added in one batch cannot happen: ids arrive once.
            out.push(Message::Index(IndexUpdate {
                vehicle: v,
                tick,
                index,
                leader,
                merge,
            }));
            for (about, neighbour) in [(leader, Neighbour::Leader), (merge, Neighbour::Merge)] {
                let Some(about) = about else { continue };
                if let Some(r) = self.last_report.get(&about).copied() {
                    out.push(self.update(v, neighbour, &r, tick));
                }
            }
        }
        // The reports that came before their vehicles' entries, now that they are in.
        for v in entered {
            if let Some(r) = self.early.remove(&v) {
                out.extend(self.take_report(&r, tick).unwrap_or_default());
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_protocol::Rejection;

    #[test]
    fn arrivals_and_crossings_send_places_and_the_new_neighbours_state() {
        let mut c = lab();
        c.handle(&report(1, 10), None).unwrap();
        c.handle(&report(2, 10), None).unwrap();
        // 1 crosses: everyone moves up; 3's merge neighbour stays 2, 2 keeps its leader 1 (now index 0).
        let out = c
            .handle(&frame(meas(1, Road::Main, 20, true)), None)
            .unwrap();
        let places: Vec<(VehicleId, i32)> = out
            .iter()
            .filter_map(|m| match m {
                Message::Index(i) => Some((i.vehicle, i.index)),
                _ => None,
            })
            .collect();
        assert_eq!(places, vec![(1, 0), (2, 1), (3, 2), (4, 3), (5, 4)]);
        // Index updates re-send the current neighbours' last reports.
        assert!(neighbour_updates(&out).contains(&(2, 1, Neighbour::Leader)));
        assert!(neighbour_updates(&out).contains(&(3, 2, Neighbour::Merge)));
        // 2 crosses: 1 is dropped (index -1).
        let out = c
            .handle(&frame(meas(2, Road::Main, 30, true)), None)
            .unwrap();
        assert!(out
            .iter()
            .any(|m| matches!(m, Message::Index(i) if i.vehicle == 1 && i.index == -1)));
        // 1 crossed and left: its late report is taken, not forwarded, not refused.
        assert!(neighbour_updates(&c.handle(&report(1, 31), None).unwrap()).is_empty());
        assert_eq!(c.counters.after_departure, 1);
        assert!(matches!(
            c.handle(&frame(meas(99, Road::Main, 31, false)), None),
            Err(Rejection::UnknownVehicle(99))
        ));
        // The localization comes in frames only: a measurement on its own is not for it.
        assert!(matches!(
            c.handle(&meas(1, Road::Main, 32, false), None),
            Err(Rejection::Unexpected)
        ));
    }

    #[test]
    fn a_lost_vehicle_that_comes_back_stays_out() {
        let mut c = lab();
        c.handle(&report(4, 10), None).unwrap();
        // Its token at start: nothing to say.
        assert!(c.peer_back(4).is_empty());
        c.peer_lost(4);
        // Back (a freeze or a cut link longer than the lease): its reports are refused, and it
        // is told it has left the queue.
        assert_eq!(
            c.handle(&report(4, 30), None),
            Err(Rejection::VehicleLost(4))
        );
        let out = c.peer_back(4);
        assert!(
            matches!(out.as_slice(), [Message::Index(i)] if i.vehicle == 4 && i.index == -1),
            "{out:?}"
        );
        assert_eq!(c.figures().counters.lost_vehicles, vec![4]);
        let losses = &c.figures().counters.losses;
        assert_eq!(losses.len(), 1);
        assert_eq!(losses[0].last_report_tick, Some(10));
        assert!(losses[0].back_tick.is_some());
    }
}
