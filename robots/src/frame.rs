//! From a motion-capture pose to the track's plane: which mocap axes are the plane's x and y
//! (Motive streams Y-up by default, so the floor is its x-z plane), the unit (mm or m), and a
//! yaw offset (the rigid body's forward axis against the robot's).

use crate::msgs::{Pose, Quaternion};
use serde::{Deserialize, Serialize};

/// One mocap axis, with its sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Axis {
    #[serde(rename = "x")]
    X,
    #[serde(rename = "-x")]
    NegX,
    #[serde(rename = "y")]
    Y,
    #[serde(rename = "-y")]
    NegY,
    #[serde(rename = "z")]
    Z,
    #[serde(rename = "-z")]
    NegZ,
}

impl Axis {
    fn pick(self, v: [f64; 3]) -> f64 {
        match self {
            Axis::X => v[0],
            Axis::NegX => -v[0],
            Axis::Y => v[1],
            Axis::NegY => -v[1],
            Axis::Z => v[2],
            Axis::NegZ => -v[2],
        }
    }

    fn index(self) -> usize {
        match self {
            Axis::X | Axis::NegX => 0,
            Axis::Y | Axis::NegY => 1,
            Axis::Z | Axis::NegZ => 2,
        }
    }

    fn sign(self) -> f64 {
        match self {
            Axis::X | Axis::Y | Axis::Z => 1.0,
            _ => -1.0,
        }
    }
}

/// Length unit of the mocap stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Unit {
    M,
    Mm,
}

impl Unit {
    fn metres(self) -> f64 {
        match self {
            Unit::M => 1.0,
            Unit::Mm => 1e-3,
        }
    }
}

/// How a robot's mocap pose becomes a point and a heading in the track's plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameTransform {
    /// The mocap axis that is the plane's x (east).
    pub x: Axis,
    /// The mocap axis that is the plane's y (north); with `x`, it fixes "up" by the right hand.
    pub y: Axis,
    pub unit: Unit,
    /// Added to the heading measured in the plane, rad.
    #[serde(default)]
    pub yaw_offset: f64,
}

impl Default for FrameTransform {
    /// A z-up stream in metres (vrpn_mocap with Motive set to z-up, most ROS drivers).
    fn default() -> FrameTransform {
        FrameTransform {
            x: Axis::X,
            y: Axis::Y,
            unit: Unit::M,
            yaw_offset: 0.0,
        }
    }
}

/// A point and a heading in the track's plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanePose {
    pub x: f64,
    pub y: f64,
    /// Heading, rad, counter-clockwise from the plane's x.
    pub yaw: f64,
}

fn rotate(q: &Quaternion, v: [f64; 3]) -> [f64; 3] {
    // v' = q v q*, written out.
    let (w, x, y, z) = (q.w, q.x, q.y, q.z);
    let t = [
        2.0 * (y * v[2] - z * v[1]),
        2.0 * (z * v[0] - x * v[2]),
        2.0 * (x * v[1] - y * v[0]),
    ];
    [
        v[0] + w * t[0] + (y * t[2] - z * t[1]),
        v[1] + w * t[1] + (z * t[0] - x * t[2]),
        v[2] + w * t[2] + (x * t[1] - y * t[0]),
    ]
}

impl FrameTransform {
    /// Refuses two axes on one line (the plane needs two directions).
    pub fn check(&self) -> Result<(), String> {
        if self.x.index() == self.y.index() {
            return Err(format!(
                "frame: x = {:?} and y = {:?} are the same mocap axis",
                self.x, self.y
            ));
        }
        if !self.yaw_offset.is_finite() {
            return Err("frame: yaw_offset must be a number".into());
        }
        Ok(())
    }

    /// The mocap axis whose direction the robot's forward is taken along: the plane's x axis
    /// in the rigid body's frame, rotated by the body's orientation, then read in the plane.
    pub fn apply(&self, pose: &Pose) -> PlanePose {
        let p = pose.position;
        let v = [p.x, p.y, p.z];
        let s = self.unit.metres();
        // The rigid body's forward: its local axis that maps to the plane's x when the body
        // sits at the identity orientation.
        let mut forward = [0.0; 3];
        forward[self.x.index()] = self.x.sign();
        let f = rotate(&pose.orientation, forward);
        PlanePose {
            x: self.x.pick(v) * s,
            y: self.y.pick(v) * s,
            yaw: wrap(self.y.pick(f).atan2(self.x.pick(f)) + self.yaw_offset),
        }
    }
}

impl FrameTransform {
    /// The mocap pose of a body at `p` in the plane, `height` m above it: what a motion
    /// capture system streams for it (the fake robots publish this). [`FrameTransform::apply`]
    /// of the result gives `p` back.
    pub fn to_mocap(&self, p: &PlanePose, height: f64) -> Pose {
        let s = self.unit.metres();
        let mut ex = [0.0; 3];
        ex[self.x.index()] = self.x.sign();
        let mut ey = [0.0; 3];
        ey[self.y.index()] = self.y.sign();
        let up = [
            ex[1] * ey[2] - ex[2] * ey[1],
            ex[2] * ey[0] - ex[0] * ey[2],
            ex[0] * ey[1] - ex[1] * ey[0],
        ];
        let v: Vec<f64> = (0..3)
            .map(|i| (ex[i] * p.x + ey[i] * p.y + up[i] * height) / s)
            .collect();
        // A turn about the plane's up axis, which takes ex towards ey.
        let (sin, cos) = ((p.yaw - self.yaw_offset) / 2.0).sin_cos();
        Pose {
            position: crate::msgs::Point {
                x: v[0],
                y: v[1],
                z: v[2],
            },
            orientation: Quaternion {
                x: up[0] * sin,
                y: up[1] * sin,
                z: up[2] * sin,
                w: cos,
            },
        }
    }
}

/// An angle in (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        w + 2.0 * PI
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{from_yaw, Point};
    use std::f64::consts::FRAC_PI_2;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn z_up_metres_is_the_identity() {
        let pose = Pose {
            position: Point {
                x: 1.0,
                y: 2.0,
                z: 0.1,
            },
            orientation: from_yaw(0.5),
        };
        let p = FrameTransform::default().apply(&pose);
        assert!(
            close(p.x, 1.0) && close(p.y, 2.0) && close(p.yaw, 0.5),
            "{p:?}"
        );
    }

    /// Motive's default: y is up, so the floor is x-z; with x east and -z north (right-handed
    /// with y up), in millimetres. A body turned +90 degrees about the up axis (mocap y) faces
    /// plane north.
    #[test]
    fn motive_y_up_in_millimetres() {
        let t = FrameTransform {
            x: Axis::X,
            y: Axis::NegZ,
            unit: Unit::Mm,
            yaw_offset: 0.0,
        };
        t.check().unwrap();
        let (s, c) = (FRAC_PI_2 / 2.0).sin_cos();
        let pose = Pose {
            position: Point {
                x: 1500.0,
                y: 95.0,
                z: -2500.0,
            },
            // +90 degrees about mocap y.
            orientation: Quaternion {
                x: 0.0,
                y: s,
                z: 0.0,
                w: c,
            },
        };
        let p = t.apply(&pose);
        assert!(close(p.x, 1.5) && close(p.y, 2.5), "{p:?}");
        // Rotating +90 about y takes x to -z, which is plane north.
        assert!(close(p.yaw, FRAC_PI_2), "{p:?}");
        let off = FrameTransform {
            yaw_offset: -FRAC_PI_2,
            ..t
        };
        assert!(close(off.apply(&pose).yaw, 0.0));
    }

    #[test]
    fn to_mocap_inverts_apply_for_every_axis_layout() {
        use Axis::*;
        let plane = PlanePose {
            x: 1.25,
            y: -0.5,
            yaw: 2.0,
        };
        for (x, y) in [(X, Y), (X, NegZ), (NegY, X), (Z, X), (Y, NegX)] {
            for unit in [Unit::M, Unit::Mm] {
                let t = FrameTransform {
                    x,
                    y,
                    unit,
                    yaw_offset: 0.3,
                };
                let back = t.apply(&t.to_mocap(&plane, 0.1));
                assert!(
                    close(back.x, plane.x) && close(back.y, plane.y) && close(back.yaw, plane.yaw),
                    "{x:?} {y:?} {unit:?}: {back:?}"
                );
            }
        }
    }

    #[test]
    fn one_axis_twice_is_refused() {
        let t = FrameTransform {
            x: Axis::Z,
            y: Axis::NegZ,
            unit: Unit::M,
            yaw_offset: 0.0,
        };
        assert!(t.check().unwrap_err().contains("same mocap axis"));
    }

    #[test]
    fn wrap_keeps_angles_in_range() {
        use std::f64::consts::PI;
        assert!(close(wrap(3.0 * PI), PI));
        assert!(close(wrap(-PI), PI));
        assert!(close(wrap(0.25), 0.25));
        assert!(close(wrap(-7.0), -7.0 + 2.0 * PI));
    }
}
