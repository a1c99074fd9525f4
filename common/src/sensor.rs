//! What a vehicle's own sensor sees (`control.kind = "idm"`): the gap to the body in front of it
//! and that body's speed, as a radar would give them, with noise, and no V2I. The plant, which
//! holds every body, computes it at each sensing tick and sends it to the vehicle on
//! `sensor/<vid>` (PROTOCOL.md, "The sensor").
//!
//! Two echoes, because a vehicle approaching the merge sees two roads:
//! - `ahead`: the nearest body in front on its own lane: on its road and closer to the merging
//!   point, or already past it (the merged lane is in front of both roads);
//! - `beside`: the nearest body on the other road that is closer to the merging point and not
//!   yet past it, projected onto this road by its distance to the merging point (both roads have
//!   length L, so the projected gap is the difference of the two positions). This is the
//!   "virtual leader" of merging models built on car following (e.g. Treiber and Kesting,
//!   *Traffic Flow Dynamics*, 2013, ch. 14, on ramps and zipper merging): each vehicle yields to
//!   the one closer to the merging point, whichever road it is on.
//!
//! Echoes farther than the range are not seen. Gaps are point-to-point (mergebed's vehicles have
//! no length; `safety.delta` is the standstill distance).

use crate::dynamics::State;
use mergebed_protocol::wire::Echo;
use mergebed_protocol::{Road, VehicleId};

/// A body as the sensor's geometry needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seen {
    pub vehicle: VehicleId,
    pub road: Road,
    pub state: State,
    /// Past the merging point.
    pub departed: bool,
}

/// The true echoes of `me` among `bodies` (which may include it), within `range` of it, on a
/// zone of length `length`: (ahead, beside).
pub fn echoes(me: &Seen, bodies: &[Seen], length: f64, range: f64) -> (Option<Echo>, Option<Echo>) {
    let x = me.state.x;
    let nearest = |keep: &dyn Fn(&Seen) -> bool| {
        bodies
            .iter()
            .filter(|b| b.vehicle != me.vehicle && b.state.x > x && b.state.x - x <= range)
            .filter(|b| keep(b))
            .min_by(|a, b| a.state.x.total_cmp(&b.state.x))
            .map(|b| Echo {
                gap: b.state.x - x,
                v: b.state.v,
            })
    };
    let merged = |b: &Seen| b.departed || b.state.x >= length;
    let ahead = nearest(&|b| b.road == me.road || merged(b));
    let beside = if me.departed {
        None
    } else {
        nearest(&|b| b.road != me.road && !merged(b))
    };
    (ahead, beside)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(vehicle: VehicleId, road: Road, x: f64, v: f64) -> Seen {
        Seen {
            vehicle,
            road,
            state: State::new(x, v),
            departed: x >= 3.0,
        }
    }

    #[test]
    fn ahead_is_the_own_lane_and_beside_the_other_road_before_the_merge() {
        let me = body(1, Road::Main, 1.0, 0.5);
        let bodies = [
            me,
            body(2, Road::Main, 2.0, 0.4),
            body(3, Road::Main, 2.5, 0.4),
            body(4, Road::Merge, 1.5, 0.6),
            body(5, Road::Merge, 0.5, 0.6), // behind: not seen
        ];
        let (ahead, beside) = echoes(&me, &bodies, 3.0, 10.0);
        assert_eq!(ahead, Some(Echo { gap: 1.0, v: 0.4 }));
        assert_eq!(beside, Some(Echo { gap: 0.5, v: 0.6 }));
        // A body of the other road past the merge is in the lane ahead.
        let bodies = [me, body(6, Road::Merge, 3.2, 0.9)];
        let (ahead, beside) = echoes(&me, &bodies, 3.0, 10.0);
        assert!((ahead.unwrap().gap - 2.2).abs() < 1e-12);
        assert_eq!(beside, None);
        // Out of range: nothing.
        assert_eq!(echoes(&me, &bodies, 3.0, 1.0), (None, None));
    }
}
