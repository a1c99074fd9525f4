//! The arrival schedule of a run: explicit, or seeded shifted-Poisson per road.
//!
//! Vehicle ids are arrival numbers from 1, in time order (main road first on a tie), so every
//! process that reads the same scenario derives the same ids. Arrival times are rounded up onto
//! the instant grid.

use crate::scenario::{PoissonSpec, Scenario};
use mergebed_protocol::timebase::{Tick, Timebase};
use mergebed_protocol::{PlantId, Road, VehicleId};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Arrival {
    pub vehicle: VehicleId,
    pub road: Road,
    /// Arrival time as given or drawn, s.
    pub t: f64,
    /// The instant the vehicle appears at its origin.
    pub tick: Tick,
    pub v0: f64,
}

/// Which plant owns a vehicle when the vehicles are split over `plants` plants (round robin by
/// id). Every driver and every plant process uses this one rule.
pub fn owner(vehicle: VehicleId, plants: u32) -> PlantId {
    (vehicle - 1) % plants.max(1)
}

/// Each plant's vehicles when `explicit` fixes some plants' lists (`(p, list)`: plant `p` owns
/// exactly `list`, e.g. a robot plant): the other vehicles go round robin over the plants not
/// named there, by [`owner`] when none is.
pub fn split_owners(
    vehicles: &[VehicleId],
    plants: u32,
    explicit: &[(PlantId, Vec<VehicleId>)],
) -> Result<Vec<Vec<VehicleId>>, String> {
    if plants == 0 {
        return Err("a run needs at least one plant".into());
    }
    let mut lists: Vec<Option<Vec<VehicleId>>> = vec![None; plants as usize];
    for (p, list) in explicit {
        let slot = lists
            .get_mut(*p as usize)
            .ok_or_else(|| format!("plant {p} does not exist: the run has {plants} plants"))?;
        if slot.is_some() {
            return Err(format!("plant {p}'s vehicles are given twice"));
        }
        *slot = Some(list.clone());
    }
    let taken: std::collections::BTreeSet<VehicleId> =
        lists.iter().flatten().flatten().copied().collect();
    let free: Vec<PlantId> = (0..plants)
        .filter(|p| lists[*p as usize].is_none())
        .collect();
    let rest: Vec<VehicleId> = vehicles
        .iter()
        .copied()
        .filter(|v| !taken.contains(v))
        .collect();
    let mut filled: Vec<Vec<VehicleId>> =
        lists.into_iter().map(|l| l.unwrap_or_default()).collect();
    if free.is_empty() {
        if let Some(v) = rest.first() {
            return Err(format!(
                "vehicle {v} is owned by no plant (every plant has an explicit list)"
            ));
        }
    } else if free.len() == plants as usize {
        // No explicit list: exactly the round robin.
        for v in rest {
            filled[owner(v, plants) as usize].push(v);
        }
    } else {
        for (i, v) in rest.into_iter().enumerate() {
            filled[free[i % free.len()] as usize].push(v);
        }
    }
    Ok(filled)
}

/// The arrivals plant `plant` of `plants` owns under [`owner`].
pub fn owned_by(schedule: &[Arrival], plant: PlantId, plants: u32) -> Vec<Arrival> {
    schedule
        .iter()
        .filter(|a| owner(a.vehicle, plants) == plant)
        .copied()
        .collect()
}

/// Seed of one random stream of a run, derived from the run seed and a stream label.
pub fn stream_seed(seed: u64, label: u64) -> u64 {
    // splitmix64 of the pair: distinct labels give unrelated streams.
    let mut z = seed ^ label.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// One road's stream of (time, v0).
struct RoadStream {
    rng: ChaCha8Rng,
    rate: f64,
    headway: f64,
    v0: [f64; 2],
    next_t: f64,
}

impl RoadStream {
    fn new(seed: u64, road: Road, rate: f64, p: &PoissonSpec) -> RoadStream {
        let label = match road {
            Road::Main => 1,
            Road::Merge => 2,
        };
        let mut s = RoadStream {
            rng: ChaCha8Rng::seed_from_u64(stream_seed(seed, label)),
            rate,
            headway: p.min_headway,
            v0: p.v0,
            next_t: 0.0,
        };
        s.next_t = s.gap();
        s
    }

    fn gap(&mut self) -> f64 {
        if self.rate <= 0.0 {
            return f64::INFINITY;
        }
        let u: f64 = self.rng.random_range(f64::EPSILON..1.0);
        self.headway - u.ln() / self.rate
    }

    fn pop(&mut self) -> (f64, f64) {
        let t = self.next_t;
        let v0 = if self.v0[0] < self.v0[1] {
            self.rng.random_range(self.v0[0]..=self.v0[1])
        } else {
            self.v0[0]
        };
        self.next_t = t + self.gap();
        (t, v0)
    }
}

/// Vehicles appear at sensing instants: the first one at or after the arrival time. (Whoever
/// indexes a vehicle learns of it from its first measurement, so nothing can happen earlier.)
fn first_sensing_tick(tb: &Timebase, t: f64) -> Tick {
    tb.tick_at_or_after(t).div_ceil(tb.sense_every) * tb.sense_every
}

/// The whole schedule, sorted by arrival.
pub fn schedule(s: &Scenario) -> Vec<Arrival> {
    let tb = Timebase::new(s.sensing.rate_hz, s.control.delta_t).expect("validated scenario");
    let mut list = arrival_times(s, usize::MAX);
    list.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    list.into_iter()
        .enumerate()
        .map(|(n, (road, t, v0))| Arrival {
            vehicle: n as VehicleId + 1,
            road,
            t,
            tick: first_sensing_tick(&tb, t),
            v0,
        })
        .collect()
}

/// Whether the scenario has more than `limit` vehicles, found without making more than
/// `limit + 1` arrivals (a scenario from the network may ask for millions).
pub fn more_than(s: &Scenario, limit: usize) -> bool {
    arrival_times(s, limit.saturating_add(1)).len() > limit
}

/// The arrivals (road, time, speed), unsorted, at most `cap` of them.
fn arrival_times(s: &Scenario, cap: usize) -> Vec<(Road, f64, f64)> {
    match (&s.arrivals.explicit, &s.arrivals.poisson) {
        (Some(items), _) => items
            .iter()
            .take(cap)
            .map(|a| (a.road, a.t, a.v0))
            .collect(),
        (None, Some(p)) => {
            let mut main = RoadStream::new(s.seed, Road::Main, p.rate_main, p);
            let mut merge = RoadStream::new(s.seed, Road::Merge, p.rate_merge, p);
            let mut out = Vec::new();
            loop {
                let (stream, road) = if main.next_t <= merge.next_t {
                    (&mut main, Road::Main)
                } else {
                    (&mut merge, Road::Merge)
                };
                let done = match (p.count, p.horizon) {
                    (Some(n), _) => out.len() >= n,
                    (None, Some(h)) => stream.next_t >= h,
                    (None, None) => true,
                };
                if done || out.len() >= cap || !stream.next_t.is_finite() {
                    break;
                }
                let (t, v0) = stream.pop();
                out.push((road, t, v0));
            }
            out
        }
        (None, None) => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn more_than_counts_without_making_the_whole_schedule() {
        let s = crate::testing::table1_sparse();
        let n = schedule(&s).len();
        assert!(more_than(&s, n - 1) && !more_than(&s, n));
        // A million vehicles, found to be more than 10 after 11 arrivals.
        let huge = s
            .with_overrides(&["arrivals.poisson.count=1000000".into()])
            .unwrap();
        let t0 = std::time::Instant::now();
        assert!(more_than(&huge, 10));
        assert!(t0.elapsed() < std::time::Duration::from_millis(50));
        let lab = crate::testing::lab5();
        assert!(more_than(&lab, 4) && !more_than(&lab, 5));
    }

    #[test]
    fn poisson_schedule_is_seeded_and_respects_headway() {
        let s = crate::testing::table1_sparse();
        let a = schedule(&s);
        let b = schedule(&s);
        assert_eq!(a, b);
        let p = s.arrivals.poisson.as_ref().unwrap();
        assert_eq!(a.len(), p.count.unwrap());
        for road in [Road::Main, Road::Merge] {
            let times: Vec<f64> = a.iter().filter(|x| x.road == road).map(|x| x.t).collect();
            assert!(times
                .windows(2)
                .all(|w| w[1] - w[0] >= p.min_headway - 1e-9));
        }
        assert!(a.iter().all(|x| x.v0 >= p.v0[0] && x.v0 <= p.v0[1]));
        let other = s.with_overrides(&["seed=99".into()]).unwrap();
        assert_ne!(schedule(&other), a);
        assert!(a
            .windows(2)
            .all(|w| w[0].t <= w[1].t && w[0].vehicle + 1 == w[1].vehicle));
    }

    #[test]
    fn explicit_schedule_keeps_the_listed_order() {
        let s = crate::testing::lab5();
        let a = schedule(&s);
        assert_eq!(a.len(), 5);
        assert_eq!(a[0].vehicle, 1);
        assert!(a.windows(2).all(|w| w[0].tick <= w[1].tick));
    }
}
