//! The instant grid every clock shares.
//!
//! Time is an integer tick count, never an accumulated float, so that every process agrees on
//! what "the same instant" is. One tick is `1 / (rate_hz * m)` seconds with the smallest `m` for
//! which both the sensing period and the time-driven period Delta are whole numbers of ticks
//! (30 Hz and Delta = 0.05 s give 60 ticks per second: sensing every 2 ticks, QPs every 3).
//! The plant integrates exactly once per tick; the safety monitor checks every tick.

use serde::{Deserialize, Serialize};

/// A point on the instant grid.
pub type Tick = u64;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Timebase {
    /// Seconds per tick.
    pub dt: f64,
    /// Ticks per sensing period.
    pub sense_every: u64,
    /// Ticks per time-driven period Delta.
    pub qp_every: u64,
}

impl Timebase {
    /// The coarsest grid that holds both periods exactly; an error when none with at most 1000
    /// ticks per sensing period does.
    pub fn new(rate_hz: f64, delta_t: f64) -> Result<Timebase, String> {
        for m in 1..=1000u64 {
            let ticks_per_second = rate_hz * m as f64;
            let qp = delta_t * ticks_per_second;
            if (qp - qp.round()).abs() < 1e-6 && qp.round() >= 1.0 {
                return Ok(Timebase {
                    dt: 1.0 / ticks_per_second,
                    sense_every: m,
                    qp_every: qp.round() as u64,
                });
            }
        }
        Err(format!(
            "Delta = {delta_t} s is not a rational multiple of the sensing period 1/{rate_hz} s \
             (up to 1/1000 of it): pick a Delta such as 0.05 for 30 Hz"
        ))
    }

    /// The time of a tick, s.
    pub fn time(&self, tick: Tick) -> f64 {
        tick as f64 * self.dt
    }

    /// The first tick at or after time `t` (arrivals are rounded up onto the grid).
    pub fn tick_at_or_after(&self, t: f64) -> Tick {
        let k = t / self.dt;
        let nearest = k.round();
        if (k - nearest).abs() < 1e-9 {
            nearest as Tick
        } else {
            k.ceil() as Tick
        }
    }

    /// A duration as a whole number of ticks, if it is one.
    pub fn ticks_in(&self, seconds: f64) -> Option<u64> {
        let k = seconds / self.dt;
        ((k - k.round()).abs() < 1e-6 && k.round() >= 1.0).then(|| k.round() as u64)
    }

    pub fn is_sensing(&self, tick: Tick) -> bool {
        tick.is_multiple_of(self.sense_every)
    }

    pub fn is_qp(&self, tick: Tick) -> bool {
        tick.is_multiple_of(self.qp_every)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lab_grid_is_sixty_hertz() {
        let tb = Timebase::new(30.0, 0.05).unwrap();
        assert_eq!((tb.sense_every, tb.qp_every), (2, 3));
        assert!((tb.dt - 1.0 / 60.0).abs() < 1e-15);
        assert_eq!(tb.tick_at_or_after(0.5), 30);
        assert_eq!(tb.tick_at_or_after(0.501), 31);
    }

    #[test]
    fn unaligned_delta_is_refused() {
        assert!(Timebase::new(30.0, 0.0123457).is_err());
        let tb = Timebase::new(30.0, 1.0 / 30.0).unwrap();
        assert_eq!((tb.sense_every, tb.qp_every), (1, 1));
    }
}
