//! Seeded, bounded, uniform measurement noise, one stream per vehicle.
//!
//! A vehicle's noise depends only on the run seed and its id, never on which plant process owns
//! it or on how many other vehicles there are, so splitting the plant changes nothing.

use crate::arrivals::stream_seed;
use crate::dynamics::State;
use crate::scenario::XV;
use mergebed_protocol::VehicleId;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub struct NoiseSource {
    rng: ChaCha8Rng,
    bound: XV,
}

impl NoiseSource {
    pub fn new(seed: u64, vehicle: VehicleId, bound: XV) -> NoiseSource {
        NoiseSource {
            rng: ChaCha8Rng::seed_from_u64(stream_seed(seed, 1000 + vehicle as u64)),
            bound,
        }
    }

    /// A vehicle's sensor noise (`control.kind = "idm"`): its own stream, so that the
    /// measurements of a run with a sensor are those of the same run without one.
    pub fn sensor(seed: u64, vehicle: VehicleId, bound: XV) -> NoiseSource {
        NoiseSource {
            rng: ChaCha8Rng::seed_from_u64(stream_seed(seed, 2000 + vehicle as u64)),
            bound,
        }
    }

    fn draw(&mut self, bound: f64) -> f64 {
        if bound > 0.0 {
            self.rng.random_range(-bound..=bound)
        } else {
            0.0
        }
    }

    /// x~ = x + w, |w| <= bound componentwise.
    pub fn measure(&mut self, truth: State) -> State {
        let wx = self.draw(self.bound.x);
        let wv = self.draw(self.bound.v);
        State::new(truth.x + wx, truth.v + wv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_seeded_and_per_vehicle() {
        let bound = XV { x: 0.02, v: 0.01 };
        let mut a = NoiseSource::new(5, 1, bound);
        let mut b = NoiseSource::new(5, 1, bound);
        let mut c = NoiseSource::new(5, 2, bound);
        let t = State::new(1.0, 0.5);
        let mut differs = false;
        for _ in 0..1000 {
            let (ma, mb, mc) = (a.measure(t), b.measure(t), c.measure(t));
            assert_eq!(ma, mb);
            differs |= ma != mc;
            assert!((ma.x - 1.0).abs() <= 0.02 && (ma.v - 0.5).abs() <= 0.01);
        }
        assert!(differs);
    }
}
