//! Lockstep only: the barrier of each instant. Once every plant has announced the instant, its
//! measurements are applied at once, the vehicles are released in dependency order (each `Go`
//! says how many updates to wait for) and `Done` closes the instant when all have decided. It is
//! apart because realtime never gets here: there every input is taken as it comes, and what
//! both clocks share (routing, lifecycle, localization) must not depend on any of this.

use crate::Coordinator;
use mergebed_common::event::own_trigger;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, Sync};
use mergebed_protocol::{PlantId, Rejection, VehicleId};
use std::collections::{BTreeMap, BTreeSet};

/// Book-keeping of the lockstep instant in progress.
#[derive(Debug, Default)]
pub(crate) struct InstantState {
    tick: Tick,
    plants: BTreeSet<PlantId>,
    started: bool,
    participants: Vec<VehicleId>,
    released: BTreeSet<VehicleId>,
    decided: BTreeSet<VehicleId>,
    /// Decided messages whose reports are not all in yet: vehicle -> (reports, commands).
    waiting: BTreeMap<VehicleId, (u32, u32)>,
    reports: BTreeMap<VehicleId, u32>,
    commands: BTreeMap<VehicleId, u32>,
    neighbour_sent: BTreeMap<VehicleId, u32>,
    index_sent: BTreeMap<VehicleId, u32>,
}

impl InstantState {
    /// Counts what this instant sent to each vehicle: its `Go` says how many to wait for.
    fn count_sent(&mut self, messages: &[Message]) {
        for m in messages {
            match m {
                Message::NeighbourUpdate(n) => *self.neighbour_sent.entry(n.to).or_default() += 1,
                Message::Index(i) => *self.index_sent.entry(i.vehicle).or_default() += 1,
                _ => {}
            }
        }
    }
}

impl Coordinator {
    /// Lockstep: send `Go` to every vehicle of the queue at every instant, as earlier builds
    /// did, whether it has something to decide or not. Only for tests that check that skipping
    /// the vehicles with nothing to decide changes no decision.
    pub fn go_to_everyone(&mut self, on: bool) {
        self.go_to_everyone = on;
    }

    /// The barrier counts a report once it reached the process, whatever the emulated network
    /// does with it.
    pub(crate) fn count_report(&mut self, vehicle: VehicleId) {
        if let Some(i) = self.instant.as_mut() {
            *i.reports.entry(vehicle).or_default() += 1;
        }
    }

    /// A report routed on arrival sends updates of the instant too: the `Go`s say how many to
    /// wait for.
    pub(crate) fn count_routed(&mut self, routed: &[Message]) {
        if let Some(i) = self.instant.as_mut() {
            i.count_sent(routed);
        }
    }

    /// A plant's `Instant` (checked already): its measurements wait until every plant is in.
    pub(crate) fn on_instant(
        &mut self,
        plant: PlantId,
        tick: Tick,
        measured: &[Measurement],
        finished: bool,
    ) -> Result<(), Rejection> {
        let instant = self.instant.get_or_insert_with(|| InstantState {
            tick,
            ..InstantState::default()
        });
        if instant.tick != tick || instant.started {
            return Err(Rejection::WrongInstant);
        }
        instant.plants.insert(plant);
        for m in measured {
            self.pending.insert(m.vehicle, *m);
        }
        if finished {
            self.finished_plants.insert(plant);
        }
        Ok(())
    }

    /// A vehicle's acknowledgement counts only once the reports it announces are in (see
    /// [`Coordinator::advance`]): its followers must not go before they can hear of it.
    pub(crate) fn on_decided(
        &mut self,
        vehicle: VehicleId,
        tick: Tick,
        reports: u32,
        commands: u32,
    ) -> Result<(), Rejection> {
        match self.instant.as_mut() {
            Some(i) if i.started && i.tick == tick => {
                i.waiting.insert(vehicle, (reports, commands));
                Ok(())
            }
            _ => Err(Rejection::WrongInstant),
        }
    }

    /// Whether `vehicle` may decide something at the lockstep instant `st`: it is sent an index
    /// or neighbour update at this instant, or the instant is on the Delta grid (time-driven),
    /// or (event-triggered) its latest measurement lies outside the box of its latest report
    /// (its own event): the vehicle's own rule, [`own_trigger`]. A vehicle for which none holds has no
    /// trigger: its decision would be to do nothing, so it needs no `Go`.
    ///
    /// The last instant (every plant finished) is the exception: everyone acknowledges it, so
    /// that each vehicle holds all its measurements before `End` and what it receives never
    /// depends on delivery order.
    fn has_work(&self, st: &InstantState, vehicle: VehicleId) -> bool {
        if self.go_to_everyone
            || self.faulty
            || self.finished_plants.len() as u32 == self.plants
            || st.index_sent.contains_key(&vehicle)
            || st.neighbour_sent.contains_key(&vehicle)
        {
            return true;
        }
        own_trigger(
            self.mode,
            &self.timebase,
            st.tick,
            self.anchors.get(&vehicle).copied(),
            self.measured.get(&vehicle).map(|(_, now)| *now),
            self.s,
        )
    }

    /// Moves the lockstep instant forward as far as the inputs allow.
    pub(crate) fn advance(&mut self, out: &mut Vec<Message>) {
        if self.ended {
            return;
        }
        let Some(mut st) = self.instant.take() else {
            return;
        };
        if !st.started {
            // A plant that said it finished announces no more instants.
            let all_plants = (0..self.plants)
                .all(|p| st.plants.contains(&p) || self.finished_plants.contains(&p));
            if !all_plants {
                self.instant = Some(st);
                return;
            }
            let tick = st.tick;
            // In vehicle-id order, whichever plant's `Instant` came first.
            let measurements: Vec<Measurement> =
                std::mem::take(&mut self.pending).into_values().collect();
            st.started = true;
            for m in &measurements {
                self.undelivered.insert(m.vehicle, *m);
            }
            let mut sent = self.take_measurements(&measurements, tick);
            sent.extend(self.release_reports(tick));
            st.count_sent(&sent);
            // A vehicle dropped from the queue at this instant still takes part in it (it
            // decides nothing, then leaves): its process must not leave while messages of the
            // instant are on their way to it, or what it receives would depend on timing.
            let dropped = sent.iter().filter_map(|m| match m {
                Message::Index(i) if i.index < 0 => Some(i.vehicle),
                _ => None,
            });
            let mut participants: BTreeSet<VehicleId> = self.queue.ids().into_iter().collect();
            participants.extend(dropped);
            st.participants = participants
                .into_iter()
                .filter(|v| !self.lost.contains(v))
                .collect();
            out.extend(sent);
        }
        // Decided vehicles whose reports are all in.
        let ready: Vec<VehicleId> = st
            .waiting
            .iter()
            .filter(|(v, (r, _))| st.reports.get(v).copied().unwrap_or(0) >= *r)
            .map(|(v, _)| *v)
            .collect();
        for v in ready {
            let (_, commands) = st.waiting.remove(&v).expect("listed");
            st.decided.insert(v);
            if commands > 0 {
                st.commands.insert(v, commands);
            }
        }
        // Lost vehicles count as decided.
        st.decided.extend(
            st.participants
                .iter()
                .filter(|v| self.lost.contains(v))
                .copied(),
        );
        self.release(&mut st, out);
        if st.participants.iter().all(|v| st.decided.contains(v)) {
            let tick = st.tick;
            if self.finished_plants.len() as u32 == self.plants {
                self.ended = true;
                out.push(Message::Sync(Sync::End { tick }));
            } else {
                out.push(Message::Sync(Sync::Done {
                    tick,
                    commands: st.commands.iter().map(|(v, c)| (*v, *c)).collect(),
                }));
            }
        } else {
            self.instant = Some(st);
        }
    }

    /// What the lockstep barrier waits for, in words ([`Role::waiting_for`]): the plants whose
    /// `Instant` is not in, or the vehicles of the instant in progress that have not decided
    /// (a `Go` sent and no `Decided` back, a `Decided` whose state reports are not all in, or
    /// still held back by their leaders). None in realtime and once the run ended.
    ///
    /// [`Role::waiting_for`]: mergebed_common::role::Role::waiting_for
    pub(crate) fn barrier_waits_for(&self) -> Option<String> {
        if self.ended || !self.lockstep {
            return None;
        }
        let plants_missing = |st: Option<&InstantState>| -> Vec<PlantId> {
            (0..self.plants)
                .filter(|p| !st.is_some_and(|st| st.plants.contains(p)))
                .filter(|p| !self.finished_plants.contains(p))
                .collect()
        };
        let Some(st) = self.instant.as_ref().filter(|st| st.started) else {
            let tick = self.instant.as_ref().map(|st| st.tick);
            let at = tick.map_or("the next instant".to_string(), |t| format!("instant {t}"));
            return Some(format!(
                "{at}: the Instant of plant(s) {:?}",
                plants_missing(self.instant.as_ref())
            ));
        };
        let undecided = st
            .participants
            .iter()
            .filter(|v| !st.decided.contains(v) && !self.lost.contains(v));
        let (mut go_sent, mut reports, mut held) = (Vec::new(), Vec::new(), Vec::new());
        for &v in undecided {
            match st.waiting.get(&v) {
                Some((wanted, _)) => reports.push(format!(
                    "vehicle {v}'s {wanted} state report(s) ({} in)",
                    st.reports.get(&v).copied().unwrap_or(0)
                )),
                None if st.released.contains(&v) => go_sent.push(v),
                None => held.push(v),
            }
        }
        let mut parts = Vec::new();
        if !go_sent.is_empty() {
            parts.push(format!(
                "the Decided of vehicle(s) {go_sent:?} (their Go was sent)"
            ));
        }
        parts.extend(reports);
        if !held.is_empty() {
            parts.push(format!("vehicle(s) {held:?}, after their leaders"));
        }
        Some(format!("instant {}: {}", st.tick, parts.join("; ")))
    }

    /// Sends `Go` to every participant whose leader and merge neighbour have decided, if it has
    /// something to decide ([`Coordinator::has_work`]); one that has not counts as decided at
    /// once, which may release its followers in turn.
    fn release(&mut self, st: &mut InstantState, out: &mut Vec<Message>) {
        loop {
            let mut skipped = false;
            let candidates: Vec<VehicleId> = st
                .participants
                .iter()
                .filter(|v| !st.released.contains(v) && !self.lost.contains(v))
                .copied()
                .collect();
            for v in candidates {
                // A vehicle no longer in the queue (dropped at this instant) depends on nobody.
                let leaders_done = self.queue.place(v).is_none_or(|place| {
                    [place.leader, place.merge]
                        .iter()
                        .flatten()
                        .all(|l| st.decided.contains(l) || self.lost.contains(l))
                });
                if !leaders_done {
                    continue;
                }
                st.released.insert(v);
                if !self.has_work(st, v) {
                    st.decided.insert(v);
                    skipped = true;
                    continue;
                }
                out.push(Message::Sync(Sync::Go {
                    vehicle: v,
                    tick: st.tick,
                    // Every vehicle of the queue was measured at least once (it arrived so).
                    measurement: self.measured.get(&v).map_or(st.tick, |(t, _)| *t),
                    neighbour_updates: st.neighbour_sent.get(&v).copied().unwrap_or(0),
                    index_updates: st.index_sent.get(&v).copied().unwrap_or(0),
                    own: self.undelivered.remove(&v),
                }));
            }
            if !skipped {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;

    fn lockstep_in(mode: Mode, roads: &[(VehicleId, Road)]) -> Coordinator {
        let roads = roads.iter().copied().collect();
        Coordinator::new(roads, 1, Clock::Lockstep, mode, &model())
    }

    fn lockstep(roads: &[(VehicleId, Road)]) -> Coordinator {
        lockstep_in(Mode::Event, roads)
    }

    fn decided(vehicle: VehicleId, tick: Tick, reports: u32, commands: u32) -> Message {
        Message::Sync(Sync::Decided {
            vehicle,
            tick,
            reports,
            commands,
        })
    }

    /// What came out, compactly: I(vehicle, index), N(to, about), G(vehicle: neighbour updates,
    /// index updates), Done(commands), End.
    fn said(out: &[Message]) -> Vec<String> {
        out.iter()
            .map(|m| match m {
                Message::Index(i) => format!("I{}:{}", i.vehicle, i.index),
                Message::NeighbourUpdate(n) => format!("N{}<{}", n.to, n.about),
                Message::Sync(Sync::Go {
                    vehicle,
                    neighbour_updates,
                    index_updates,
                    ..
                }) => format!("G{vehicle}:{neighbour_updates}/{index_updates}"),
                Message::Sync(Sync::Done { commands, .. }) => format!("Done{commands:?}"),
                Message::Sync(Sync::End { tick }) => format!("End{tick}"),
                other => format!("{other:?}"),
            })
            .collect()
    }

    fn feed(c: &mut Coordinator, inputs: &[Message]) -> Vec<String> {
        let mut out = Vec::new();
        for m in inputs {
            out.extend(c.handle(m, None).unwrap());
        }
        said(&out)
    }

    #[test]
    fn an_instant_starts_once_every_plant_is_in_and_releases_leaders_first() {
        use Road::Main;
        // Two plants: 1 is plant 0's, 2 plant 1's.
        let roads = [(1, Main), (2, Main)].into_iter().collect();
        let mut c = Coordinator::new(roads, 2, Clock::Lockstep, Mode::Event, &model());
        let plant_1 = instant_of(1, 0, &[meas(2, Main, 0, false)], false);
        assert!(feed(&mut c, &[plant_1]).is_empty());
        // Both plants in: arrivals get their places (in id order, whichever plant came
        // first); 1 has no leader and may decide; 2 waits.
        assert_eq!(
            feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]),
            ["I1:1", "I2:2", "G1:0/1"]
        );
        // 1 reports (forwarded to its follower 2) and decides: now 2 may go, expecting that
        // neighbour update and its index update.
        assert_eq!(feed(&mut c, &[report(1, 0)]), ["N2<1"]);
        assert_eq!(feed(&mut c, &[decided(1, 0, 1, 1)]), ["G2:1/1"]);
        assert_eq!(
            feed(&mut c, &[report(2, 0), decided(2, 0, 1, 1)]),
            ["Done[(1, 1), (2, 1)]"]
        );
    }

    /// What the barrier says it waits for, at each step of the instant above.
    #[test]
    fn the_barrier_names_what_it_waits_for_at_each_step() {
        use mergebed_common::role::Role;
        use Road::Main;
        let roads = [(1, Main), (2, Main)].into_iter().collect();
        let mut c = Coordinator::new(roads, 2, Clock::Lockstep, Mode::Event, &model());
        let waits = |c: &Coordinator| c.waiting_for().unwrap_or_default();
        assert_eq!(
            waits(&c),
            "the next instant: the Instant of plant(s) [0, 1]"
        );
        feed(
            &mut c,
            &[instant_of(1, 0, &[meas(2, Main, 0, false)], false)],
        );
        assert_eq!(waits(&c), "instant 0: the Instant of plant(s) [0]");
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        assert_eq!(
            waits(&c),
            "instant 0: the Decided of vehicle(s) [1] (their Go was sent); vehicle(s) [2], after their leaders"
        );
        // 1's Decided announces a report that is not in yet.
        feed(&mut c, &[decided(1, 0, 1, 1)]);
        assert_eq!(
            waits(&c),
            "instant 0: vehicle 1's 1 state report(s) (0 in); vehicle(s) [2], after their leaders"
        );
        feed(&mut c, &[report(1, 0)]);
        assert_eq!(
            waits(&c),
            "instant 0: the Decided of vehicle(s) [2] (their Go was sent)"
        );
        feed(&mut c, &[report(2, 0), decided(2, 0, 1, 1)]);
        assert_eq!(
            waits(&c),
            "the next instant: the Instant of plant(s) [0, 1]"
        );
        // Realtime has no barrier.
        let roads = [(1, Main)].into_iter().collect();
        let realtime = Coordinator::new(roads, 1, Clock::Realtime, Mode::Event, &model());
        assert_eq!(realtime.waiting_for(), None);
    }

    #[test]
    fn an_instant_may_measure_only_its_own_plants_vehicles_each_once() {
        use Road::Main;
        let roads: BTreeMap<VehicleId, Road> = [(1, Main), (2, Main)].into_iter().collect();
        let two_plants =
            || Coordinator::new(roads.clone(), 2, Clock::Lockstep, Mode::Event, &model());
        // With the owners known (a secure run), plant 0 cannot measure plant 1's vehicle 2.
        let mut c = two_plants();
        c.set_owners(Some([(1, 0), (2, 1)].into_iter().collect()));
        let forged = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&forged, None), Err(Rejection::NotMine(2)));
        // Refused whole: plant 0's instant is still to come, and then the instant runs.
        assert!(feed(
            &mut c,
            &[instant_of(1, 0, &[meas(2, Main, 0, false)], false)]
        )
        .is_empty());
        assert_eq!(
            feed(
                &mut c,
                &[instant_of(0, 0, &[meas(1, Main, 0, false)], false)]
            ),
            ["I1:1", "I2:2", "G1:0/1"]
        );
        // Without owners any plant may measure any vehicle, but only once per instant.
        let mut c = two_plants();
        feed(
            &mut c,
            &[instant_of(1, 0, &[meas(2, Main, 0, false)], false)],
        );
        let twice = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&twice, None), Err(Rejection::NotMine(2)));
        let copy = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(1, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&copy, None), Err(Rejection::NotMine(1)));
    }

    #[test]
    fn a_decision_counts_only_once_its_reports_are_in() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        // Decided arrives before the report it announces: 2 must not be released yet.
        assert!(feed(&mut c, &[decided(1, 0, 1, 1)]).is_empty());
        assert_eq!(feed(&mut c, &[report(1, 0)]), ["N2<1", "G2:1/1"]);
    }

    #[test]
    fn the_last_instant_of_the_last_plant_ends_the_run() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        // 1 reports at x = 1 m: a measurement at x = 0 is outside its box (an own event).
        assert_eq!(
            feed(&mut c, &[report(1, 0), decided(1, 0, 1, 1)]),
            ["Done[(1, 1)]"]
        );
        feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], true)]);
        assert_eq!(feed(&mut c, &[decided(1, 2, 0, 0)]), ["End2"]);
        assert!(c.is_done());
    }

    #[test]
    fn everyone_acknowledges_the_last_instant_even_with_nothing_to_decide() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        assert_eq!(feed(&mut c, &[decided(1, 0, 0, 0)]), ["Done[]"]);
        // 1 never reported (no box): nothing to decide at tick 2, no Go.
        let Message::Measurement(measurement_2) = meas(1, Main, 2, false) else {
            unreachable!()
        };
        assert_eq!(
            feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], false)]),
            ["Done[]"]
        );
        // The last instant (not measuring 1): 1 goes, on its measurement of tick 2, so that it
        // holds it before End.
        let last = c.handle(&instant(4, &[], true), None).unwrap();
        assert_eq!(
            last,
            [Message::Sync(Sync::Go {
                vehicle: 1,
                tick: 4,
                measurement: 2,
                neighbour_updates: 0,
                index_updates: 0,
                // Tick 2 had no Go for 1: this one carries the measurement it names.
                own: Some(measurement_2),
            })]
        );
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 0)]), ["End4"]);
        assert!(c.is_done());
    }

    fn meas_at(vehicle: VehicleId, tick: Tick, x: f64) -> Message {
        Message::Measurement(Measurement {
            vehicle,
            road: Road::Main,
            tick,
            t: 0.0,
            x,
            v: 0.5,
            departed: false,
            stamp_us: 0,
        })
    }

    #[test]
    fn event_triggered_only_vehicles_with_something_to_decide_get_go() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        // Vehicle 1 below skips a report it owes (to show who goes): no fill-in for it here.
        c.fill_in = false;
        // Tick 0: both arrive (index updates: both go, in order) and report at x = 1 m.
        feed(
            &mut c,
            &[instant(0, &[meas_at(1, 0, 1.0), meas_at(2, 0, 1.0)], false)],
        );
        feed(&mut c, &[report(1, 0), decided(1, 0, 1, 1)]);
        assert_eq!(
            feed(&mut c, &[report(2, 0), decided(2, 0, 1, 1)]),
            ["Done[(1, 1), (2, 1)]"]
        );
        // Tick 2: both inside their boxes (|x - 1| < 0.25): no Go, the instant is done at once.
        assert_eq!(
            feed(
                &mut c,
                &[instant(2, &[meas_at(1, 2, 1.2), meas_at(2, 2, 0.9)], false)]
            ),
            ["Done[]"]
        );
        // Tick 4: 1 leaves its box (own event), 2 does not: only 1 goes.
        assert_eq!(
            feed(
                &mut c,
                &[instant(
                    4,
                    &[meas_at(1, 4, 1.25), meas_at(2, 4, 1.0)],
                    false
                )]
            ),
            ["G1:0/0"]
        );
        // 1 decides without reporting: 2 still has nothing to decide.
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 1)]), ["Done[(1, 1)]"]);
        // Tick 6: 1 (still outside) reports; its follower 2 hears of it, so 2 goes too.
        assert_eq!(
            feed(
                &mut c,
                &[instant(6, &[meas_at(1, 6, 1.3), meas_at(2, 6, 1.0)], false)]
            ),
            ["G1:0/0"]
        );
        assert_eq!(feed(&mut c, &[report(1, 6)]), ["N2<1"]);
        assert_eq!(feed(&mut c, &[decided(1, 6, 1, 1)]), ["G2:1/0"]);
        assert_eq!(feed(&mut c, &[decided(2, 6, 0, 0)]), ["Done[(1, 1)]"]);
    }

    #[test]
    fn time_driven_everyone_goes_on_delta_instants_and_nobody_between() {
        use Road::Main;
        let mut c = lockstep_in(Mode::Time, &[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(0, &[meas_at(1, 0, 1.0), meas_at(2, 0, 1.0)], false)],
        );
        feed(&mut c, &[decided(1, 0, 0, 0)]);
        assert_eq!(feed(&mut c, &[decided(2, 0, 0, 0)]), ["Done[]"]);
        // Tick 2: a sensing instant off the Delta grid (every 3 ticks).
        assert_eq!(
            feed(
                &mut c,
                &[instant(2, &[meas_at(1, 2, 1.0), meas_at(2, 2, 1.0)], false)]
            ),
            ["Done[]"]
        );
        // Tick 3: on the grid, not a sensing instant: both go, leader first.
        assert_eq!(feed(&mut c, &[instant(3, &[], false)]), ["G1:0/0"]);
        assert_eq!(feed(&mut c, &[decided(1, 3, 0, 1)]), ["G2:0/0"]);
    }

    #[test]
    fn go_to_everyone_restores_the_earlier_protocol() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        c.go_to_everyone(true);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        feed(&mut c, &[decided(1, 0, 0, 0)]);
        assert_eq!(
            feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], false)]),
            ["G1:0/0"]
        );
    }

    #[test]
    fn a_lost_vehicle_never_holds_the_instant() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        // 1's process dies before deciding: it counts as decided, so its follower goes.
        assert_eq!(said(&c.peer_lost(1)), ["G2:0/1"]);
        assert_eq!(feed(&mut c, &[decided(2, 0, 0, 0)]), ["Done[]"]);
        assert_eq!(c.figures().counters.lost_vehicles, vec![1]);
    }

    #[test]
    fn a_vehicle_dropped_at_an_instant_still_acknowledges_it() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        feed(&mut c, &[decided(1, 0, 0, 0), decided(2, 0, 0, 0)]);
        // 1 crosses at tick 2, 2 at tick 4: 1 (then at index 0) is dropped at tick 4.
        feed(
            &mut c,
            &[instant(
                2,
                &[meas(1, Main, 2, true), meas(2, Main, 2, false)],
                false,
            )],
        );
        feed(&mut c, &[decided(1, 2, 0, 0), decided(2, 2, 0, 0)]);
        let out = feed(
            &mut c,
            &[instant(
                4,
                &[meas(1, Main, 4, true), meas(2, Main, 4, true)],
                false,
            )],
        );
        assert_eq!(out, ["I1:-1", "I2:0", "G1:0/1", "G2:0/1"]);
        // The instant waits for the dropped vehicle too.
        assert!(feed(&mut c, &[decided(2, 4, 0, 0)]).is_empty());
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 0)]), ["Done[]"]);
    }

    #[test]
    fn barrier_messages_that_cannot_be_right_are_refused_with_the_reason() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        let refuse = |c: &mut Coordinator, m: Message| c.handle(&m, None).unwrap_err();
        let from_plant_5 = Message::Sync(Sync::Instant {
            plant: 5,
            tick: 0,
            measured: vec![],
            finished: false,
        });
        assert_eq!(refuse(&mut c, from_plant_5), Rejection::UnknownPlant(5));
        // An instant measuring a vehicle outside the run, or at another tick: refused whole.
        let (one, nine) = (meas(1, Main, 0, false), meas(9, Main, 0, false));
        assert_eq!(
            refuse(&mut c, instant(0, &[one.clone(), nine], false)),
            Rejection::UnknownVehicle(9)
        );
        assert_eq!(
            refuse(&mut c, instant(0, &[meas(1, Main, 2, false)], false)),
            Rejection::WrongInstant
        );
        // Lockstep takes the measurements from the instants, not from the localization stream.
        assert_eq!(refuse(&mut c, one.clone()), Rejection::Unexpected);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        assert_eq!(
            refuse(&mut c, instant(0, &[one], false)),
            Rejection::WrongInstant
        );
        assert_eq!(refuse(&mut c, decided(1, 7, 0, 0)), Rejection::WrongInstant);
        let command = Message::Command(mergebed_protocol::wire::Command {
            vehicle: 1,
            tick: 0,
            u: 0.0,
            stamp_us: 0,
        });
        assert_eq!(refuse(&mut c, command), Rejection::Unexpected);
        // None of this disturbed the instant.
        assert_eq!(feed(&mut c, &[decided(1, 0, 0, 0)]), ["Done[]"]);
    }
}
