//! The FIFO queue table S(t) kept by the coordinator.
//!
//! Indices 1..=n are the CAVs in the control zone in arrival order; index 0 is the CAV that most
//! recently crossed the merging point (kept, because it can still be someone's i_p or i_c). An
//! arriving CAV gets index n + 1, which is N(t), the cardinality of S(t) counting slot 0 (the
//! paper's rule; before anyone has left, slot 0 is simply empty). When a CAV crosses the merging
//! point, every index drops by one: the CAV at index 0 goes to -1 and is dropped, the crossing
//! CAV becomes index 0.
//!
//! A crossing out of FIFO order (possible only if a constraint was already broken) is handled
//! the same way: the crossing CAV becomes index 0 and the ones behind it move up.

use mergebed_protocol::{Neighbour, Road, VehicleId};
use serde::{Deserialize, Serialize};

/// What a vehicle needs to know about its place in the queue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Place {
    pub index: usize,
    /// i_p: the vehicle ahead on the same road.
    pub leader: Option<VehicleId>,
    /// i_c: the vehicle just ahead in the queue, when it is on the other road.
    pub merge: Option<VehicleId>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct Entry {
    id: VehicleId,
    road: Road,
}

#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct QueueTable {
    /// Slot 0: the most recently departed CAV, if any.
    departed: Option<Entry>,
    /// Indices 1..=n in order.
    zone: Vec<Entry>,
}

/// A change of one vehicle's place caused by an arrival or a departure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaceChange {
    Moved(VehicleId, Place),
    Dropped(VehicleId),
}

impl QueueTable {
    pub fn new() -> QueueTable {
        QueueTable::default()
    }

    fn entry_at(&self, index: usize) -> Option<Entry> {
        if index == 0 {
            self.departed
        } else {
            self.zone.get(index - 1).copied()
        }
    }

    fn index_of(&self, id: VehicleId) -> Option<usize> {
        if self.departed.is_some_and(|e| e.id == id) {
            return Some(0);
        }
        self.zone.iter().position(|e| e.id == id).map(|p| p + 1)
    }

    pub fn contains(&self, id: VehicleId) -> bool {
        self.index_of(id).is_some()
    }

    pub fn is_empty(&self) -> bool {
        self.zone.is_empty() && self.departed.is_none()
    }

    /// All vehicles in index order (index 0 first, when present).
    pub fn ids(&self) -> Vec<VehicleId> {
        self.departed
            .iter()
            .chain(self.zone.iter())
            .map(|e| e.id)
            .collect()
    }

    pub fn place(&self, id: VehicleId) -> Option<Place> {
        let index = self.index_of(id)?;
        let me = self.entry_at(index)?;
        let leader = (0..index)
            .rev()
            .filter_map(|j| self.entry_at(j))
            .find(|e| e.road == me.road)
            .map(|e| e.id);
        let merge = index
            .checked_sub(1)
            .and_then(|j| self.entry_at(j))
            .filter(|e| e.road != me.road)
            .map(|e| e.id);
        Some(Place {
            index,
            leader,
            merge,
        })
    }

    /// The followers a state update from `id` affects: the next CAV behind it on its road (its
    /// leader is `id`), and the CAV right behind it in the queue if that one is on the other
    /// road (its merge neighbour is `id`). At most two.
    pub fn affected_by(&self, id: VehicleId) -> Vec<(VehicleId, Neighbour)> {
        let mut out = Vec::with_capacity(2);
        for other in self.ids() {
            if let Some(place) = self.place(other) {
                if place.leader == Some(id) {
                    out.push((other, Neighbour::Leader));
                }
                if place.merge == Some(id) {
                    out.push((other, Neighbour::Merge));
                }
            }
        }
        out
    }

    fn places(&self) -> Vec<(VehicleId, Place)> {
        self.ids()
            .into_iter()
            .filter_map(|id| self.place(id).map(|p| (id, p)))
            .collect()
    }

    fn diff(before: &[(VehicleId, Place)], after: &QueueTable) -> Vec<PlaceChange> {
        let mut out = Vec::new();
        for (id, place) in after.places() {
            if before.iter().find(|(b, _)| *b == id).map(|(_, p)| *p) != Some(place) {
                out.push(PlaceChange::Moved(id, place));
            }
        }
        for (id, _) in before {
            if !after.contains(*id) {
                out.push(PlaceChange::Dropped(*id));
            }
        }
        out
    }

    /// A CAV enters the zone; returns every place that changed (the newcomer's included).
    pub fn arrive(&mut self, id: VehicleId, road: Road) -> Vec<PlaceChange> {
        if self.contains(id) {
            return Vec::new();
        }
        let before = self.places();
        self.zone.push(Entry { id, road });
        Self::diff(&before, self)
    }

    /// A CAV crosses the merging point; returns every place that changed and who was dropped.
    pub fn depart(&mut self, id: VehicleId) -> Vec<PlaceChange> {
        let Some(pos) = self.zone.iter().position(|e| e.id == id) else {
            return Vec::new();
        };
        let before = self.places();
        let entry = self.zone.remove(pos);
        self.departed = Some(entry);
        Self::diff(&before, self)
    }

    /// True if `id` crossing now would be out of FIFO order.
    pub fn is_out_of_order(&self, id: VehicleId) -> bool {
        self.zone.first().is_some_and(|e| e.id != id) && self.zone.iter().any(|e| e.id == id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Road::*;

    fn table(arrivals: &[(VehicleId, Road)]) -> QueueTable {
        let mut t = QueueTable::new();
        for &(id, road) in arrivals {
            t.arrive(id, road);
        }
        t
    }

    fn place(t: &QueueTable, id: VehicleId) -> (usize, Option<VehicleId>, Option<VehicleId>) {
        let p = t.place(id).unwrap();
        (p.index, p.leader, p.merge)
    }

    #[test]
    fn lab_order_one_main_125_merge_34() {
        let t = table(&[(1, Main), (2, Main), (3, Merge), (4, Merge), (5, Main)]);
        assert_eq!(place(&t, 1), (1, None, None));
        assert_eq!(place(&t, 2), (2, Some(1), None));
        assert_eq!(place(&t, 3), (3, None, Some(2)));
        assert_eq!(place(&t, 4), (4, Some(3), None));
        assert_eq!(place(&t, 5), (5, Some(2), Some(4)));
        assert_eq!(
            t.affected_by(2),
            vec![(3, Neighbour::Merge), (5, Neighbour::Leader)]
        );
        assert_eq!(t.affected_by(4), vec![(5, Neighbour::Merge)]);
        assert_eq!(t.affected_by(5), vec![]);
    }

    #[test]
    fn lab_order_two_main_124_merge_35() {
        let t = table(&[(1, Main), (2, Main), (3, Merge), (4, Main), (5, Merge)]);
        assert_eq!(place(&t, 3), (3, None, Some(2)));
        assert_eq!(place(&t, 4), (4, Some(2), Some(3)));
        // CAV 5 has both constraints: behind 3 on its road, merging after 4.
        assert_eq!(place(&t, 5), (5, Some(3), Some(4)));
        assert_eq!(
            t.affected_by(3),
            vec![(4, Neighbour::Merge), (5, Neighbour::Leader)]
        );
    }

    #[test]
    fn departure_cascade_keeps_index_zero_and_drops_minus_one() {
        let mut t = table(&[(1, Main), (2, Merge), (3, Main)]);
        let changes = t.depart(1);
        // 1 -> 0, 2 -> 1, 3 -> 2 (keeps leader 1 at index 0, merge neighbour 2).
        assert_eq!(place(&t, 1), (0, None, None));
        assert_eq!(place(&t, 2), (1, None, Some(1)));
        assert_eq!(place(&t, 3), (2, Some(1), Some(2)));
        assert_eq!(changes.len(), 3);
        let changes = t.depart(2);
        assert!(changes.contains(&PlaceChange::Dropped(1)));
        assert!(!t.contains(1));
        assert_eq!(place(&t, 2), (0, None, None));
        // 3's leader (1) was dropped; its merge neighbour is 2 at index 0, past the merging point.
        assert_eq!(place(&t, 3), (1, None, Some(2)));
        let changes = t.depart(3);
        assert!(changes.contains(&PlaceChange::Dropped(2)));
        assert_eq!(t.ids(), vec![3]);
        // A newcomer gets N(t) = 2 (slot 0 counts).
        t.arrive(4, Main);
        assert_eq!(place(&t, 4), (1, Some(3), None));
    }

    #[test]
    fn out_of_order_crossing_is_flagged_and_handled() {
        let mut t = table(&[(1, Main), (2, Merge), (3, Main)]);
        assert!(t.is_out_of_order(2));
        t.depart(2);
        assert_eq!(place(&t, 2), (0, None, None));
        assert_eq!(place(&t, 1), (1, None, Some(2)));
        assert_eq!(place(&t, 3), (2, Some(1), None));
    }
}
