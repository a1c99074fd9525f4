//! The localization stream, in either clock: the plants' `Instant`s (a lockstep instant's
//! announcement, or a realtime frame) are checked the same way in both, and a vehicle whose own
//! report cannot be counted on (lost, or its report lost) is reported for from them. Only the
//! realtime frame is taken here at once; a lockstep instant waits for the barrier.

use crate::Coordinator;
use mergebed_common::dynamics::State;
use mergebed_common::event::left_box;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, StateReport, Sync};
use mergebed_protocol::{PlantId, Rejection, VehicleId};
use std::collections::{BTreeMap, BTreeSet};

impl Coordinator {
    /// Which plant owns which vehicle (a secure run's certificate set, `mergebed certs
    /// --owner`). The measurements come inside the plants' `Instant`s (in either clock), which
    /// the router's access rules cannot look into: an `Instant` that measures a vehicle of
    /// another plant is refused whole, the plant's other vehicles with it. Without it, any plant
    /// may measure any vehicle, once per instant.
    pub fn set_owners(&mut self, owners: Option<BTreeMap<VehicleId, PlantId>>) {
        self.owners = owners;
    }

    /// A plant's `Instant`, in either clock, refused whole unless it can be right.
    pub(crate) fn check_instant(
        &self,
        plant: PlantId,
        tick: Tick,
        measured: &[Measurement],
    ) -> Result<(), Rejection> {
        if plant >= self.plants {
            return Err(Rejection::UnknownPlant(plant));
        }
        // An instant that measures a vehicle outside the run, or at another instant,
        // cannot be right: refuse it whole.
        if let Some(m) = measured
            .iter()
            .find(|m| !self.roads.contains_key(&m.vehicle))
        {
            return Err(Rejection::UnknownVehicle(m.vehicle));
        }
        if measured.iter().any(|m| m.tick != tick) {
            return Err(Rejection::WrongInstant);
        }
        // A vehicle is measured by its own plant only, and once per instant: a second
        // measurement (another plant's, or a copy) would make the instant depend on
        // which `Instant` came last.
        let mut once = BTreeSet::new();
        if let Some(m) = measured.iter().find(|m| {
            let owned = self
                .owners
                .as_ref()
                .is_none_or(|o| o.get(&m.vehicle) == Some(&plant));
            !owned || !once.insert(m.vehicle) || self.pending.contains_key(&m.vehicle)
        }) {
            return Err(Rejection::NotMine(m.vehicle));
        }
        Ok(())
    }

    /// Realtime: a localization frame (the plant's measurements of one sensing tick), or the
    /// plant's announcement that it finished (once), or both.
    pub(crate) fn on_frame(
        &mut self,
        plant: PlantId,
        tick: Tick,
        measured: &[Measurement],
        finished: bool,
    ) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        let again = finished && self.finished_plants.contains(&plant);
        if again || (measured.is_empty() && !finished) {
            return Err(Rejection::WrongInstant);
        }
        out.extend(self.take_measurements(measured, tick));
        out.extend(self.release_reports(self.latest_tick()));
        if finished {
            self.finished_plants.insert(plant);
            if self.finished_plants.len() as u32 == self.plants && !self.ended {
                self.ended = true;
                out.push(Message::Sync(Sync::End { tick }));
            }
        }
        Ok(out)
    }

    /// The latest measurement tick the coordinator holds (its notion of now).
    pub(crate) fn latest_tick(&self) -> Tick {
        self.measured.values().map(|(t, _)| *t).max().unwrap_or(0)
    }

    /// What the localization stream of one instant causes: arrivals and crossings, then reports
    /// on behalf of lost vehicles.
    pub(crate) fn take_measurements(
        &mut self,
        measurements: &[Measurement],
        tick: Tick,
    ) -> Vec<Message> {
        let previous: Vec<Option<(Tick, State)>> = measurements
            .iter()
            .map(|m| {
                self.measured
                    .insert(m.vehicle, (m.tick, State::new(m.x, m.v)))
            })
            .collect();
        let mut out = self.apply_lifecycle(measurements, tick);
        for (m, previous) in measurements.iter().zip(previous) {
            out.extend(self.report_from_localization(m, previous));
        }
        out
    }

    /// Reports for a vehicle from the localization stream, on its own event rule, when its own
    /// report cannot be counted on:
    /// - its process was lost: whenever its measured state `m` leaves the box around the last
    ///   state forwarded for it;
    /// - fill-in (event-triggered, `network.fill_in`): its `previous` measurement had already
    ///   left that box, so it should have reported on it, and no report came in the sensing
    ///   period since (lost, or held by the network). Its followers would otherwise guard a box
    ///   it has left until its next report gets through; with the fill-in they are at most one
    ///   sensing period late. On a perfect network this never fires in lockstep (every report
    ///   of an instant is in before the next), and in realtime only for a report more than a
    ///   sensing period late.
    fn report_from_localization(
        &mut self,
        m: &Measurement,
        previous: Option<(Tick, State)>,
    ) -> Vec<Message> {
        if !self.queue.contains(m.vehicle) {
            return Vec::new();
        }
        let last = self.last_report.get(&m.vehicle);
        let outside = |s: State| last.is_none_or(|r| left_box(State::new(r.x, r.v), s, self.s));
        let due = if self.lost.contains(&m.vehicle) {
            outside(State::new(m.x, m.v))
        } else if self.fill_in {
            // Never reported at all (its first report was lost): due as well.
            previous.is_some_and(|(tick, s)| last.is_none_or(|r| r.tick < tick) && outside(s))
        } else {
            false
        };
        if !due {
            return Vec::new();
        }
        if !self.lost.contains(&m.vehicle) {
            self.counters.filled_in += 1;
            self.counters.fill_ins.push((m.tick, m.vehicle));
        }
        self.route(
            &StateReport {
                vehicle: m.vehicle,
                tick: m.tick,
                seq: 0,
                t: m.t,
                x: m.x,
                v: m.v,
            },
            m.tick,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    #[test]
    fn the_coordinator_reports_for_a_lost_vehicle_from_localization() {
        let mut c = lab();
        c.handle(&report(4, 10), None).unwrap();
        c.peer_lost(4);
        // Within the box of its last report (x = 1.0): nothing; beyond it: 5 hears about 4.
        let at = |x: f64| {
            Message::Measurement(Measurement {
                vehicle: 4,
                road: Road::Merge,
                tick: 20,
                t: 1.0,
                x,
                v: 0.5,
                departed: false,
                stamp_us: 0,
            })
        };
        assert!(neighbour_updates(&c.handle(&frame(at(1.1)), None).unwrap()).is_empty());
        let out = c.handle(&frame(at(1.3)), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
    }

    #[test]
    fn a_report_that_did_not_come_is_filled_in_from_localization() {
        let at = |tick: Tick, x: f64| {
            Message::Measurement(Measurement {
                vehicle: 4,
                road: Road::Merge,
                tick,
                t: tick as f64 / 60.0,
                x,
                v: 0.5,
                departed: false,
                stamp_us: 0,
            })
        };
        let reported = |tick: Tick, x: f64| {
            Message::StateReport(StateReport {
                vehicle: 4,
                tick,
                seq: 0,
                t: tick as f64 / 60.0,
                x,
                v: 0.5,
            })
        };
        let mut c = lab();
        c.handle(&reported(10, 1.0), None).unwrap();
        // Measured outside the box of its report: it has a sensing period to report on it.
        assert!(neighbour_updates(&c.handle(&frame(at(20, 1.3)), None).unwrap()).is_empty());
        // Its report came in time: nothing to fill in.
        c.handle(&reported(20, 1.3), None).unwrap();
        assert!(neighbour_updates(&c.handle(&frame(at(22, 1.35)), None).unwrap()).is_empty());
        // Outside again, and no report came: the next measurement fills it in.
        assert!(neighbour_updates(&c.handle(&frame(at(24, 1.6)), None).unwrap()).is_empty());
        let out = c.handle(&frame(at(26, 1.65)), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
        assert_eq!(c.figures().counters.filled_in, 1);
        // The late report, older than what was forwarded, is not forwarded.
        assert!(c.handle(&reported(24, 1.6), None).unwrap().is_empty());
        assert_eq!(c.figures().counters.superseded, 1);

        // Without `network.fill_in`, followers wait for the vehicle's own next report.
        let mut m = model();
        m.network.fill_in = false;
        let roads = [(4, Road::Merge), (5, Road::Main)];
        let mut c = Coordinator::new(
            roads.into_iter().collect(),
            1,
            Clock::Realtime,
            Mode::Event,
            &m,
        );
        c.handle(&frame(meas(4, Road::Merge, 1, false)), None)
            .unwrap();
        c.handle(&frame(meas(5, Road::Main, 2, false)), None)
            .unwrap();
        c.handle(&reported(10, 1.0), None).unwrap();
        for (tick, x) in [(20, 1.3), (22, 1.35), (24, 1.6), (26, 1.65)] {
            assert!(neighbour_updates(&c.handle(&frame(at(tick, x)), None).unwrap()).is_empty());
        }
        assert_eq!(c.figures().counters.filled_in, 0);
    }

    #[test]
    fn realtime_frames_are_checked_like_lockstep_instants() {
        use Road::{Main, Merge};
        let mut c = lab();
        // Two measurements of one vehicle in one frame, one of another tick, an empty frame
        // that does not finish: refused whole.
        let twice = instant(
            40,
            &[meas(1, Main, 40, false), meas(1, Main, 40, false)],
            false,
        );
        assert!(matches!(c.handle(&twice, None), Err(Rejection::NotMine(1))));
        let mixed = instant(
            40,
            &[meas(1, Main, 40, false), meas(2, Main, 38, false)],
            false,
        );
        assert!(matches!(
            c.handle(&mixed, None),
            Err(Rejection::WrongInstant)
        ));
        assert!(matches!(
            c.handle(&instant(40, &[], false), None),
            Err(Rejection::WrongInstant)
        ));
        // With the plant owners of a secure run, a frame measuring another plant's vehicle.
        c.set_owners(Some(
            [(1, 0), (2, 0), (3, 1), (4, 1), (5, 0)]
                .into_iter()
                .collect(),
        ));
        let forged = instant_of(0, 40, &[meas(3, Merge, 40, false)], false);
        assert!(matches!(
            c.handle(&forged, None),
            Err(Rejection::NotMine(3))
        ));
        // A frame may also finish; a second `finished` from the same plant is refused.
        assert!(c
            .handle(&instant(50, &[meas(1, Main, 50, true)], true), None)
            .is_ok());
        assert!(matches!(
            c.handle(&instant(52, &[], true), None),
            Err(Rejection::WrongInstant)
        ));
    }
}
