//! When an entry is viable (`arrivals.insertion = "when-safe"`): traffic simulators hold a
//! vehicle back at insertion until the gap lets it in safely; so does the plant.
//!
//! An entry is viable when braking at u_min from it keeps the rear-end and merging constraints
//! whatever its neighbours do: the leader and the merge neighbour are taken at their worst, also
//! braking at u_min (until they cross the merging point, after which the plant cruises them).
//! Both constraints grow with the neighbours' positions and speeds and shrink with the
//! newcomer's, and u_min makes the newcomer's smallest and the neighbours' smallest at every
//! instant; so if this worst case keeps b1, b2 >= 0, no admissible behaviour of anyone makes the
//! entry unavoidably unsafe (the safety monitor's `unavoidable` class). The check runs until the
//! newcomer stops or reaches the merging point: at rest its margins can only grow.

use crate::cbf::{b_merge, b_rear};
use crate::dynamics::{self, State};
use crate::model::Model;

/// One tick of a body braking at u_min until the merging point, then cruising (as the plant
/// carries bodies past it).
fn worst_step(s: State, m: &Model) -> State {
    let u = if s.x >= m.length { 0.0 } else { m.u_min };
    dynamics::step(s, u, m.timebase.dt, 0.0, m.v_max).state
}

/// Is entering at `newcomer` (x = 0) viable with these neighbours' true states now?
pub fn viable(newcomer: State, leader: Option<State>, merge: Option<State>, m: &Model) -> bool {
    let tol = 1e-9;
    let (mut me, mut lead, mut other) = (newcomer, leader, merge);
    // Braking at u_min from v_max stops in v_max / |u_min| s: a bound on the ticks to check.
    let limit = (m.v_max / -m.u_min / m.timebase.dt).ceil() as u64 + 2;
    for _ in 0..=limit {
        if lead.is_some_and(|p| b_rear(me, p, m) < -tol) {
            return false;
        }
        if other.is_some_and(|c| b_merge(me, c, m) < -tol) {
            return false;
        }
        if me.v <= 0.0 || me.x >= m.length {
            return true;
        }
        me = dynamics::step(me, m.u_min, m.timebase.dt, 0.0, m.v_max).state;
        lead = lead.map(|p| worst_step(p, m));
        other = other.map(|c| worst_step(c, m));
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lab() -> Model {
        let s = crate::testing::lab5();
        Model::from_scenario(&s)
    }

    #[test]
    fn room_behind_a_leader_is_viable_a_tight_gap_behind_a_slower_one_is_not() {
        let m = lab();
        let me = State::new(0.0, 0.8);
        assert!(viable(me, None, None, &m));
        assert!(viable(me, Some(State::new(1.0, 0.8)), None, &m));
        // 0.3 m ahead at 0.2 m/s: b1 = 0.3 - 0.144 - 0.15 > 0 now, but the leader brakes to a
        // stop within 1 cm while the newcomer needs 16 cm: unsafe.
        assert!(!viable(me, Some(State::new(0.3, 0.2)), None, &m));
        // b1 < 0 at once.
        assert!(!viable(me, Some(State::new(0.2, 0.8)), None, &m));
    }

    #[test]
    fn a_merge_neighbour_just_ahead_and_slower_blocks_the_entry() {
        let m = lab();
        let me = State::new(0.0, 0.9);
        // The merge neighbour 0.16 m in, nearly stopped: b2 = 0.16 - 0.15 at entry, then the
        // newcomer's own travel eats it.
        assert!(!viable(me, None, Some(State::new(0.16, 0.05)), &m));
        // Far ahead: fine.
        assert!(viable(me, None, Some(State::new(1.5, 0.5)), &m));
    }
}
