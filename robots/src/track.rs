//! The lab's track in the mocap plane: each road as a chain of line and arc segments from its
//! origin (x = 0, the entry of the control zone), the merging point at the scenario's
//! `road.length` along both, and the projection of a robot's pose to (road, x along it,
//! lateral offset, heading error).
//!
//! A robot keeps the road it was given (the scenario's road of its vehicle) or, when none is
//! given, the first road its pose fits unambiguously; it never changes roads afterwards, and
//! its position along the road moves on continuously ([`Projector`]), so near the merging point,
//! where both roads run side by side and then coincide, it cannot jump to the other one.

use crate::frame::{wrap, PlanePose};
use serde::{Deserialize, Serialize};

/// A road of the scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoadName {
    Main,
    Ramp,
}

/// The scenario's road a track road is: the merging road is the track's ramp.
impl From<mergebed_protocol::Road> for RoadName {
    fn from(road: mergebed_protocol::Road) -> RoadName {
        match road {
            mergebed_protocol::Road::Main => RoadName::Main,
            mergebed_protocol::Road::Merge => RoadName::Ramp,
        }
    }
}

impl From<RoadName> for mergebed_protocol::Road {
    fn from(road: RoadName) -> mergebed_protocol::Road {
        match road {
            RoadName::Main => mergebed_protocol::Road::Main,
            RoadName::Ramp => mergebed_protocol::Road::Merge,
        }
    }
}

/// One piece of a road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Segment {
    /// Straight, `length` m.
    Line { length: f64 },
    /// A circular arc of `radius` m turning `angle` rad (positive: to the left).
    Arc { radius: f64, angle: f64 },
}

impl Segment {
    fn length(&self) -> f64 {
        match *self {
            Segment::Line { length } => length,
            Segment::Arc { radius, angle } => radius * angle.abs(),
        }
    }
}

/// One road as the track file gives it: where x = 0 is, which way it starts, its pieces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadSpec {
    /// The road's origin in the plane, m.
    pub origin: [f64; 2],
    /// Its heading there, rad, counter-clockwise from the plane's x.
    pub heading: f64,
    pub segments: Vec<Segment>,
}

/// The track file's geometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackSpec {
    pub main: RoadSpec,
    pub ramp: RoadSpec,
    /// How far the two roads' merging points may lie apart, m (measurement of the taped
    /// track); 0.02 by default.
    #[serde(default = "default_tolerance")]
    pub merge_tolerance: f64,
}

fn default_tolerance() -> f64 {
    0.02
}

/// A piece of a road with where it starts.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Piece {
    segment: Segment,
    /// Arc length at its start.
    s0: f64,
    start: [f64; 2],
    heading: f64,
}

/// A road ready for projection.
#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    pub name: RoadName,
    pieces: Vec<Piece>,
    length: f64,
}

/// Where a point projects onto a road.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Foot {
    /// Arc length from the road's origin (negative before it, past the end beyond it).
    pub s: f64,
    /// Signed distance, positive to the left of the direction of travel, m.
    pub lateral: f64,
    /// The road's heading there.
    pub heading: f64,
    /// From the point to the foot, m (the lateral offset's size for a foot inside a piece; more
    /// for one clamped to a piece's end, which is then a worse candidate).
    pub distance: f64,
}

fn foot_of(p: [f64; 2], q: [f64; 2], s: f64, h: f64) -> Foot {
    let d = unit(h);
    let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
    Foot {
        s,
        lateral: d[0] * dy - d[1] * dx,
        heading: h,
        distance: (dx * dx + dy * dy).sqrt(),
    }
}

fn unit(h: f64) -> [f64; 2] {
    [h.cos(), h.sin()]
}

impl Road {
    fn new(name: RoadName, spec: &RoadSpec) -> Result<Road, String> {
        let what = format!("{name:?} road").to_lowercase();
        if spec.segments.is_empty() {
            return Err(format!("track: the {what} has no segment"));
        }
        if !(spec.origin.iter().all(|v| v.is_finite()) && spec.heading.is_finite()) {
            return Err(format!(
                "track: the {what}'s origin and heading must be numbers"
            ));
        }
        let mut pieces = Vec::new();
        let (mut s, mut p, mut h) = (0.0, spec.origin, spec.heading);
        for (i, seg) in spec.segments.iter().enumerate() {
            let ok = match *seg {
                Segment::Line { length } => length > 0.0 && length.is_finite(),
                Segment::Arc { radius, angle } => {
                    radius > 0.0 && radius.is_finite() && angle != 0.0 && angle.abs() < 6.3
                }
            };
            if !ok {
                return Err(format!(
                    "track: the {what}'s segment {} ({seg:?}) needs a positive length, or a \
                     positive radius and a non-zero angle below a full turn",
                    i + 1
                ));
            }
            pieces.push(Piece {
                segment: *seg,
                s0: s,
                start: p,
                heading: h,
            });
            let l = seg.length();
            let (end, h1) = point_at(seg, p, h, l);
            s += l;
            p = end;
            h = h1;
        }
        Ok(Road {
            name,
            pieces,
            length: s,
        })
    }

    /// Its length, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// The point and heading at arc length `s` (extended straight before the origin and past
    /// the end).
    pub fn at(&self, s: f64) -> ([f64; 2], f64) {
        let first = &self.pieces[0];
        if s < 0.0 {
            let d = unit(first.heading);
            return (
                [first.start[0] + s * d[0], first.start[1] + s * d[1]],
                first.heading,
            );
        }
        let piece = self
            .pieces
            .iter()
            .rev()
            .find(|p| p.s0 <= s)
            .expect("s >= 0 lies in or after the first piece");
        let within = s - piece.s0;
        let l = piece.segment.length();
        if within <= l {
            return point_at(&piece.segment, piece.start, piece.heading, within);
        }
        let (end, h) = point_at(&piece.segment, piece.start, piece.heading, l);
        let d = unit(h);
        let past = within - l;
        ([end[0] + past * d[0], end[1] + past * d[1]], h)
    }

    /// The curvature at arc length `s`, 1/m, positive turning left (0 on lines and on the
    /// straight extensions).
    pub fn curvature(&self, s: f64) -> f64 {
        if s < 0.0 || s > self.length {
            return 0.0;
        }
        let piece = self
            .pieces
            .iter()
            .rev()
            .find(|p| p.s0 <= s)
            .expect("s >= 0 lies in or after the first piece");
        match piece.segment {
            Segment::Line { .. } => 0.0,
            Segment::Arc { radius, angle } => angle.signum() / radius,
        }
    }

    /// The feet of `p` on each piece (and on the straight extensions before the origin and past
    /// the end): every local candidate.
    fn feet(&self, p: [f64; 2]) -> Vec<Foot> {
        let mut feet = Vec::with_capacity(self.pieces.len() + 2);
        let line_foot = |start: [f64; 2], h: f64, s0: f64, lo: f64, hi: f64| {
            let d = unit(h);
            let rel = [p[0] - start[0], p[1] - start[1]];
            let t = (rel[0] * d[0] + rel[1] * d[1]).clamp(lo, hi);
            let q = [start[0] + t * d[0], start[1] + t * d[1]];
            foot_of(p, q, s0 + t, h)
        };
        let first = &self.pieces[0];
        feet.push(line_foot(
            first.start,
            first.heading,
            0.0,
            f64::NEG_INFINITY,
            0.0,
        ));
        for piece in &self.pieces {
            match piece.segment {
                Segment::Line { length } => {
                    feet.push(line_foot(piece.start, piece.heading, piece.s0, 0.0, length))
                }
                Segment::Arc { radius, angle } => {
                    let turn = angle.signum();
                    let n = unit(piece.heading + turn * std::f64::consts::FRAC_PI_2);
                    let c = [
                        piece.start[0] + radius * n[0],
                        piece.start[1] + radius * n[1],
                    ];
                    // The angle swept from the start, in the arc's turning direction.
                    let a0 = (piece.start[1] - c[1]).atan2(piece.start[0] - c[0]);
                    let a = (p[1] - c[1]).atan2(p[0] - c[0]);
                    let full = 2.0 * std::f64::consts::PI;
                    let swept = (turn * (a - a0)).rem_euclid(full);
                    // Outside the arc: its nearer end, by angle.
                    let swept = if swept <= angle.abs() {
                        swept
                    } else if swept - angle.abs() < full - swept {
                        angle.abs()
                    } else {
                        0.0
                    };
                    let t = swept * radius;
                    let (q, h) = point_at(&piece.segment, piece.start, piece.heading, t);
                    feet.push(foot_of(p, q, piece.s0 + t, h));
                }
            }
        }
        let (end, h) = self.at(self.length);
        feet.push(line_foot(end, h, self.length, 0.0, f64::INFINITY));
        feet
    }

    /// The nearest foot of `p`. With `near = (s, window)`, the nearest within `window` of arc
    /// length `s` wins if it is at most `slack` farther than the nearest of all, so that where
    /// two parts of the road are about as close, a robot's position moves on continuously, and
    /// after a jump (a dropout) it is found wherever it is.
    pub fn project(&self, p: [f64; 2], near: Option<(f64, f64)>, slack: f64) -> Foot {
        let feet = self.feet(p);
        let best = |it: &mut dyn Iterator<Item = &Foot>| {
            it.min_by(|a, b| a.distance.total_cmp(&b.distance)).copied()
        };
        let all = best(&mut feet.iter()).expect("a road has feet");
        if let Some((s, window)) = near {
            if let Some(f) = best(&mut feet.iter().filter(|f| (f.s - s).abs() <= window)) {
                if f.distance <= all.distance + slack {
                    return f;
                }
            }
        }
        all
    }
}

/// The point and heading `t` m into `segment`, which starts at `p` heading `h`.
fn point_at(segment: &Segment, p: [f64; 2], h: f64, t: f64) -> ([f64; 2], f64) {
    match *segment {
        Segment::Line { .. } => {
            let d = unit(h);
            ([p[0] + t * d[0], p[1] + t * d[1]], h)
        }
        Segment::Arc { radius, angle } => {
            let turn = angle.signum();
            let dh = turn * t / radius;
            let n = unit(h + turn * std::f64::consts::FRAC_PI_2);
            let c = [p[0] + radius * n[0], p[1] + radius * n[1]];
            let back = unit(h + dh - turn * std::f64::consts::FRAC_PI_2);
            (
                [c[0] + radius * back[0], c[1] + radius * back[1]],
                wrap(h + dh),
            )
        }
    }
}

/// How far before the merging point the roads must still be apart, m.
const MEET_CHECK: f64 = 0.25;

/// The track: both roads, checked against the scenario's merging point.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub main: Road,
    pub ramp: Road,
    /// The scenario's `road.length`: the merging point's x on both roads.
    pub merge: f64,
}

impl Track {
    /// Builds the track for a scenario whose merging point is `merge` m along each road (and
    /// whose roads continue `exit` m past it): both roads must reach that far, and their
    /// merging points must coincide (within the tolerance) with one heading.
    pub fn new(spec: &TrackSpec, merge: f64, exit: f64) -> Result<Track, String> {
        let main = Road::new(RoadName::Main, &spec.main)?;
        let ramp = Road::new(RoadName::Ramp, &spec.ramp)?;
        for road in [&main, &ramp] {
            if road.length + 1e-9 < merge + exit {
                return Err(format!(
                    "track: the {:?} road is {:.3} m long, but the scenario needs {:.3} m (road.length {merge} to the merging point, then {exit} of exit)",
                    road.name, road.length, merge + exit
                ).to_lowercase());
            }
        }
        let (pm, hm) = main.at(merge);
        let (pr, hr) = ramp.at(merge);
        let gap = ((pm[0] - pr[0]).powi(2) + (pm[1] - pr[1]).powi(2)).sqrt();
        if gap > spec.merge_tolerance {
            return Err(format!(
                "track: the roads' merging points (road.length = {merge} m along each) are {gap:.3} m apart: main's at ({:.3}, {:.3}), ramp's at ({:.3}, {:.3}); the tolerance is {} m",
                pm[0], pm[1], pr[0], pr[1], spec.merge_tolerance
            ));
        }
        // They must meet there, not before: apart just before the merging point.
        let before = (merge - MEET_CHECK).max(0.0);
        let (qm, _) = main.at(before);
        let (qr, _) = ramp.at(before);
        let apart = ((qm[0] - qr[0]).powi(2) + (qm[1] - qr[1]).powi(2)).sqrt();
        if apart <= spec.merge_tolerance {
            return Err(format!(
                "track: the roads already coincide {MEET_CHECK} m before the merging point (road.length = {merge} m): they must meet there, not before"
            ));
        }
        let turn = wrap(hm - hr).abs();
        if turn > 5f64.to_radians() {
            return Err(format!(
                "track: at the merging point the roads head {:.1} degrees apart: after it they are one road",
                turn.to_degrees()
            ));
        }
        Ok(Track { main, ramp, merge })
    }

    pub fn road(&self, name: RoadName) -> &Road {
        match name {
            RoadName::Main => &self.main,
            RoadName::Ramp => &self.ramp,
        }
    }
}

/// Where a robot is on the track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projection {
    pub road: RoadName,
    /// Position along its road from the road's origin, m: the vehicle's x.
    pub x: f64,
    /// Signed lateral offset from the road's centre line (positive left), m.
    pub lateral: f64,
    /// The robot's heading minus the road's, rad.
    pub heading_error: f64,
}

/// Why a pose was not taken as a position on the track.
#[derive(Debug, Clone, PartialEq)]
pub enum OffTrack {
    /// Farther from its road's centre line than the gate.
    Lateral { road: RoadName, lateral: f64 },
    /// Heading too far from its road's.
    Heading { road: RoadName, error: f64 },
    /// No road given and the pose fits both, or neither, well enough to choose.
    NoRoad { main: f64, ramp: f64 },
}

/// Gates on a projection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gates {
    /// The largest lateral offset taken as on the road, m.
    pub lateral: f64,
    /// The largest heading error, rad.
    pub heading: f64,
    /// How far along its road a robot may move between two poses and still be looked for
    /// there first, m.
    pub window: f64,
    /// Without a given road: how much nearer one road must be than the other to be chosen, m.
    pub hysteresis: f64,
}

impl Default for Gates {
    fn default() -> Gates {
        Gates {
            lateral: 0.15,
            heading: 60f64.to_radians(),
            window: 0.5,
            hysteresis: 0.05,
        }
    }
}

/// One robot's projection, with its memory: its road, and where along it it was.
#[derive(Debug, Clone)]
pub struct Projector {
    road: Option<RoadName>,
    last_x: Option<f64>,
    gates: Gates,
}

impl Projector {
    /// `road`: the road of the robot's vehicle, if known (the scenario knows it).
    pub fn new(road: Option<RoadName>, gates: Gates) -> Projector {
        Projector {
            road,
            last_x: None,
            gates,
        }
    }

    pub fn road(&self) -> Option<RoadName> {
        self.road
    }

    /// Projects a pose; on success the robot's road is kept and its x remembered.
    pub fn project(&mut self, track: &Track, pose: &PlanePose) -> Result<Projection, OffTrack> {
        let p = [pose.x, pose.y];
        let g = self.gates;
        let road = match self.road {
            Some(r) => r,
            None => {
                let m = track.main.project(p, None, 0.0).distance;
                let r = track.ramp.project(p, None, 0.0).distance;
                if m + g.hysteresis < r && m <= g.lateral {
                    RoadName::Main
                } else if r + g.hysteresis < m && r <= g.lateral {
                    RoadName::Ramp
                } else {
                    return Err(OffTrack::NoRoad { main: m, ramp: r });
                }
            }
        };
        let near = self.last_x.map(|x| (x, g.window));
        let foot = track.road(road).project(p, near, g.hysteresis);
        if foot.lateral.abs() > g.lateral {
            return Err(OffTrack::Lateral {
                road,
                lateral: foot.lateral,
            });
        }
        let error = wrap(pose.yaw - foot.heading);
        if error.abs() > g.heading {
            return Err(OffTrack::Heading { road, error });
        }
        self.road = Some(road);
        self.last_x = Some(foot.s);
        Ok(Projection {
            road,
            x: foot.s,
            lateral: foot.lateral,
            heading_error: error,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    /// A lab-2-like track: the main road straight along +x from (0, 0); the ramp from below,
    /// a straight then a left quarter arc of radius 1 joining the main road's line, both
    /// reaching the merging point at 3.04 m, then 1 m of shared exit.
    fn lab() -> TrackSpec {
        let r = 1.0;
        let arc = r * FRAC_PI_2;
        let ramp_line = 3.04 - arc;
        TrackSpec {
            main: RoadSpec {
                origin: [0.0, 0.0],
                heading: 0.0,
                segments: vec![Segment::Line { length: 4.04 }],
            },
            // Starts below and right so that the arc ends on the main line at x = 3.04.
            ramp: RoadSpec {
                origin: [3.04 - r, -r - ramp_line],
                heading: FRAC_PI_2,
                segments: vec![
                    Segment::Line { length: ramp_line },
                    Segment::Arc {
                        radius: r,
                        angle: -FRAC_PI_2,
                    },
                    Segment::Line { length: 1.0 },
                ],
            },
            merge_tolerance: 0.02,
        }
    }

    fn pose(x: f64, y: f64, yaw: f64) -> PlanePose {
        PlanePose { x, y, yaw }
    }

    #[test]
    fn a_straight_road_projects_to_x_and_the_signed_offset() {
        let t = Track::new(&lab(), 3.04, 1.0).unwrap();
        let f = t.main.project([1.2, 0.05], None, 0.0);
        assert!(close(f.s, 1.2) && close(f.lateral, 0.05) && close(f.heading, 0.0));
        let f = t.main.project([-0.3, -0.02], None, 0.0);
        assert!(close(f.s, -0.3) && close(f.lateral, -0.02), "{f:?}");
        let f = t.main.project([4.5, 0.0], None, 0.0);
        assert!(close(f.s, 4.5), "past the end, extended: {f:?}");
    }

    #[test]
    fn an_arc_projects_along_its_length() {
        let t = Track::new(&lab(), 3.04, 1.0).unwrap();
        let ramp = &t.ramp;
        let line = 3.04 - FRAC_PI_2;
        // Halfway round the right turn (centre at (3.04, -1)): the point at 45 degrees.
        let c = [3.04, -1.0];
        let on = [c[0] - FRAC_PI_4.cos(), c[1] + FRAC_PI_4.sin()];
        let f = ramp.project(on, None, 0.0);
        assert!(close(f.s, line + FRAC_PI_4), "{f:?}");
        assert!(f.lateral.abs() < 1e-9);
        assert!(close(f.heading, FRAC_PI_4));
        // 5 cm outside the turn (away from the centre) is to the left of a right turn.
        let out = [c[0] - 1.05 * FRAC_PI_4.cos(), c[1] + 1.05 * FRAC_PI_4.sin()];
        let f = ramp.project(out, None, 0.0);
        assert!(close(f.lateral, 0.05), "{f:?}");
        let (p, h) = ramp.at(3.04);
        assert!(
            close(p[0], 3.04) && p[1].abs() < 1e-9 && h.abs() < 1e-9,
            "{p:?} {h}"
        );
        assert!(close(ramp.curvature(line + 0.1), -1.0));
        assert_eq!(ramp.curvature(0.5), 0.0);
        assert_eq!(ramp.curvature(-1.0), 0.0);
    }

    #[test]
    fn near_the_merge_a_robot_keeps_its_road() {
        let t = Track::new(&lab(), 3.04, 1.0).unwrap();
        let g = Gates::default();
        // A ramp robot near the end of its arc, a few centimetres from the main road's line:
        // its own road keeps it, with an x along the ramp.
        let mut ramp = Projector::new(Some(RoadName::Ramp), g);
        let mut main = Projector::new(Some(RoadName::Main), g);
        for k in 0..=20 {
            let s = 2.6 + 0.02 * f64::from(k);
            let (p, h) = t.ramp.at(s);
            let got = ramp.project(&t, &pose(p[0], p[1], h)).unwrap();
            assert_eq!(got.road, RoadName::Ramp);
            assert!((got.x - s).abs() < 1e-6, "{s}: {got:?}");
            let (p, h) = t.main.at(s);
            let got = main.project(&t, &pose(p[0], p[1], h)).unwrap();
            assert_eq!(got.road, RoadName::Main);
            assert!((got.x - s).abs() < 1e-6);
        }
        // Without a given road, a pose where both fit is not guessed.
        let mut unknown = Projector::new(None, g);
        let e = unknown.project(&t, &pose(3.04, 0.0, 0.0)).unwrap_err();
        assert!(matches!(e, OffTrack::NoRoad { .. }), "{e:?}");
        // Far before the merge, the ramp is clear; the robot keeps it afterwards.
        let (p, h) = t.ramp.at(0.5);
        assert_eq!(
            unknown.project(&t, &pose(p[0], p[1], h)).unwrap().road,
            RoadName::Ramp
        );
        let (p, h) = t.ramp.at(3.3);
        assert_eq!(
            unknown.project(&t, &pose(p[0], p[1], h)).unwrap().road,
            RoadName::Ramp
        );
    }

    #[test]
    fn gates_refuse_poses_off_the_road_or_heading_away() {
        let t = Track::new(&lab(), 3.04, 1.0).unwrap();
        let mut p = Projector::new(Some(RoadName::Main), Gates::default());
        assert!(matches!(
            p.project(&t, &pose(1.0, 0.3, 0.0)),
            Err(OffTrack::Lateral { .. })
        ));
        assert!(matches!(
            p.project(&t, &pose(1.0, 0.0, 2.0)),
            Err(OffTrack::Heading { .. })
        ));
        let ok = p.project(&t, &pose(1.0, 0.0, 0.3)).unwrap();
        assert!(close(ok.heading_error, 0.3));
    }

    #[test]
    fn a_track_that_disagrees_with_the_scenario_is_refused() {
        let e = Track::new(&lab(), 3.5, 0.0).unwrap_err();
        assert!(e.contains("already coincide"), "{e}");
        let e = Track::new(&lab(), 2.5, 0.0).unwrap_err();
        assert!(e.contains("merging points"), "{e}");
        let e = Track::new(&lab(), 3.04, 2.0).unwrap_err();
        assert!(e.contains("needs"), "{e}");
        let mut bad = lab();
        bad.ramp.segments.push(Segment::Arc {
            radius: 0.0,
            angle: 1.0,
        });
        assert!(Track::new(&bad, 3.04, 1.0)
            .unwrap_err()
            .contains("segment 4"));
    }
}
