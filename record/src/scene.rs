//! The 3-D scene of a run for Foxglove (`foxglove.SceneUpdate` on `/scene`, frame `world`).
//!
//! The main road runs along +x from its origin to the end of the exit stretch; the merging road
//! comes in from below at 30 degrees and meets it at the merging point (x = L, the point both
//! roads' path coordinates reach at `road.length`). A vehicle at path coordinate x on the
//! merging road sits L - x before the merging point along that road; past it, on the main road.
//! A robot (`mergebed robots`) is also drawn where its motion capture sees it: off the centre
//! line by its lateral offset and turned by its heading error, in outline, labelled.
//! Every update replaces the whole scene (delete all, then every entity), so a viewer that
//! connects late draws it all from its first message.

use super::file::ViewSchema;
use super::views::{RobotMark, TruthRow};
use foxglove::messages::{
    line_primitive, scene_entity_deletion, Color, CubePrimitive, LinePrimitive, Point3, Pose,
    Quaternion, SceneEntity, SceneEntityDeletion, SceneUpdate, TextPrimitive, Timestamp, Vector3,
};
use foxglove::Encode;
use mergebed_common::model::Model;
use mergebed_protocol::members::{KeyName, Member};
use mergebed_protocol::Road;
use std::borrow::Cow;

const ANGLE: f64 = std::f64::consts::PI / 6.0;

pub struct Scene {
    length: f64,
    exit: f64,
    /// Vehicle length (the safety distance delta, or L/100 if larger).
    size: f64,
}

fn rgba(r: f32, g: f32, b: f32, a: f32) -> Option<Color> {
    Some(Color {
        r: r as f64,
        g: g as f64,
        b: b as f64,
        a: a as f64,
    })
}

fn point(x: f64, y: f64, z: f64) -> Point3 {
    Point3 { x, y, z }
}

fn stamp(t: f64) -> Option<Timestamp> {
    let t = t.max(0.0);
    Some(Timestamp::new(t.trunc() as u32, (t.fract() * 1e9) as u32))
}

impl Scene {
    pub fn new(model: &Model) -> Scene {
        Scene {
            length: model.length,
            exit: model.exit_length,
            size: model.delta.max(model.length / 100.0).max(1e-3),
        }
    }

    pub fn schema() -> ViewSchema {
        let s = SceneUpdate::get_schema().expect("foxglove messages have schemas");
        ViewSchema {
            name: s.name,
            encoding: s.encoding,
            data: Cow::Owned(s.data.into_owned()),
            message_encoding: SceneUpdate::get_message_encoding(),
        }
    }

    /// Where a vehicle is drawn, and its heading.
    pub fn place(&self, road: Road, x: f64) -> (f64, f64, f64) {
        let l = self.length;
        match road {
            Road::Merge if x < l => {
                let back = l - x;
                (l - back * ANGLE.cos(), -back * ANGLE.sin(), ANGLE)
            }
            _ => (x, 0.0, 0.0),
        }
    }

    fn roads(&self, t: f64) -> Vec<SceneEntity> {
        let l = self.length;
        let w = self.size * 0.8;
        let line = |points: Vec<Point3>, color| LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            thickness: w,
            points,
            color,
            ..Default::default()
        };
        let entity = |id: &str, lines| SceneEntity {
            timestamp: stamp(t),
            frame_id: "world".into(),
            id: id.into(),
            lines,
            ..Default::default()
        };
        let (mx, my, _) = self.place(Road::Merge, 0.0);
        vec![
            entity(
                "road/main",
                vec![line(
                    vec![point(0.0, 0.0, 0.0), point(l + self.exit, 0.0, 0.0)],
                    rgba(0.55, 0.55, 0.55, 1.0),
                )],
            ),
            entity(
                "road/merge",
                vec![line(
                    vec![point(mx, my, 0.0), point(l, 0.0, 0.0)],
                    rgba(0.45, 0.45, 0.5, 1.0),
                )],
            ),
            entity(
                "merging-point",
                vec![line(
                    vec![point(l, -w * 2.0, 0.01), point(l, w * 2.0, 0.01)],
                    rgba(0.9, 0.1, 0.1, 1.0),
                )],
            ),
        ]
    }

    /// A robot where its motion capture sees it: off its road's centre line by its lateral
    /// offset, turned by its heading error (a black outline and an arrow), labelled.
    fn robot(&self, t: f64, m: &RobotMark) -> SceneEntity {
        let s = self.size;
        let (x, y, heading) = self.place(m.road, m.x);
        // Left of the road's direction.
        let (nx, ny) = (-heading.sin(), heading.cos());
        let (px, py) = (x + m.lateral * nx, y + m.lateral * ny);
        let yaw = heading + m.heading_error;
        let half = yaw / 2.0;
        let pose = |z: f64| Pose {
            position: Some(Vector3 { x: px, y: py, z }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: half.sin(),
                w: half.cos(),
            }),
        };
        let tip = point(px + s * yaw.cos(), py + s * yaw.sin(), s * 0.5);
        SceneEntity {
            timestamp: stamp(t),
            frame_id: "world".into(),
            id: format!("robot/{}", m.vehicle),
            cubes: vec![CubePrimitive {
                pose: Some(pose(s * 0.2)),
                size: Some(Vector3 {
                    x: s * 1.1,
                    y: s * 0.6,
                    z: s * 0.45,
                }),
                color: rgba(0.1, 0.1, 0.1, 0.35),
            }],
            lines: vec![LinePrimitive {
                r#type: line_primitive::Type::LineStrip as i32,
                thickness: s * 0.15,
                points: vec![point(px, py, s * 0.5), tip],
                color: rgba(0.1, 0.1, 0.1, 1.0),
                ..Default::default()
            }],
            texts: vec![TextPrimitive {
                pose: Some(pose(s * 1.4)),
                billboard: true,
                font_size: 12.0,
                scale_invariant: true,
                color: rgba(0.1, 0.1, 0.1, 1.0),
                text: format!("robot {} ({:+.0} mm)", m.vehicle, m.lateral * 1000.0),
            }],
            ..Default::default()
        }
    }

    /// The whole scene at time `t`, encoded (protobuf): the roads, every body, and the robots
    /// where their motion capture sees them.
    pub fn update(&self, t: f64, rows: &[TruthRow], robots: &[RobotMark]) -> Vec<u8> {
        let mut entities = self.roads(t);
        entities.extend(robots.iter().map(|m| self.robot(t, m)));
        let s = self.size;
        for r in rows {
            let (x, y, heading) = self.place(r.road, r.x);
            let unsafe_now = r.b1.is_some_and(|b| b < 0.0) || r.b2.is_some_and(|b| b < 0.0);
            let color = if unsafe_now {
                rgba(0.9, 0.1, 0.1, 1.0)
            } else if r.road == Road::Main {
                rgba(0.12, 0.47, 0.71, 1.0)
            } else {
                rgba(1.0, 0.5, 0.05, 1.0)
            };
            let half = heading / 2.0;
            let pose = |z: f64| Pose {
                position: Some(Vector3 { x, y, z }),
                orientation: Some(Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: half.sin(),
                    w: half.cos(),
                }),
            };
            entities.push(SceneEntity {
                timestamp: stamp(t),
                frame_id: "world".into(),
                id: KeyName(Member::Vehicle(r.vehicle)).to_string(),
                cubes: vec![CubePrimitive {
                    pose: Some(pose(s * 0.2)),
                    size: Some(Vector3 {
                        x: s,
                        y: s * 0.5,
                        z: s * 0.4,
                    }),
                    color,
                }],
                texts: vec![TextPrimitive {
                    pose: Some(pose(s * 0.9)),
                    billboard: true,
                    font_size: 14.0,
                    scale_invariant: true,
                    color: rgba(0.0, 0.0, 0.0, 1.0),
                    text: format!("{}", r.vehicle),
                }],
                ..Default::default()
            });
        }
        let update = SceneUpdate {
            deletions: vec![SceneEntityDeletion {
                timestamp: stamp(t),
                r#type: scene_entity_deletion::Type::All as i32,
                id: String::new(),
            }],
            entities,
        };
        let mut buf = Vec::new();
        update.encode(&mut buf).expect("a Vec grows as needed");
        buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_roads_meet_at_the_merging_point() {
        let s = Scene {
            length: 3.0,
            exit: 3.0,
            size: 0.15,
        };
        let (x, y, _) = s.place(Road::Merge, 3.0);
        assert_eq!((x, y), (3.0, 0.0));
        let (x, y, _) = s.place(Road::Merge, 2.0 - 1e-12);
        assert!(x < 3.0 && y < 0.0);
        let d = ((3.0 - x).powi(2) + y.powi(2)).sqrt();
        assert!((d - 1.0).abs() < 1e-9, "{d}");
        assert_eq!(s.place(Road::Main, 1.5), (1.5, 0.0, 0.0));
        assert!(!s.update(0.5, &[], &[]).is_empty());
    }

    #[test]
    fn a_robot_is_drawn_off_its_centre_line_and_turned() {
        let s = Scene {
            length: 3.0,
            exit: 3.0,
            size: 0.15,
        };
        let m = RobotMark {
            vehicle: 3,
            t: 1.0,
            road: Road::Main,
            x: 1.0,
            lateral: 0.02,
            heading_error: 0.1,
        };
        let e = s.robot(1.0, &m);
        let p = e.cubes[0].pose.as_ref().unwrap().position.as_ref().unwrap();
        assert_eq!((p.x, p.y), (1.0, 0.02));
        let q = e.cubes[0]
            .pose
            .as_ref()
            .unwrap()
            .orientation
            .as_ref()
            .unwrap();
        assert!((2.0 * q.z.atan2(q.w) - 0.1).abs() < 1e-12);
        assert_eq!(e.texts[0].text, "robot 3 (+20 mm)");
        // On the merging road, left of its 30-degree heading.
        let e = s.robot(
            1.0,
            &RobotMark {
                road: Road::Merge,
                heading_error: 0.0,
                ..m
            },
        );
        let p = e.cubes[0].pose.as_ref().unwrap().position.as_ref().unwrap();
        let (x, y, h) = s.place(Road::Merge, 1.0);
        assert!(
            (p.x - (x - 0.02 * h.sin())).abs() < 1e-12
                && (p.y - (y + 0.02 * h.cos())).abs() < 1e-12
        );
    }
}
