//! A drive command in the robot's message type, and back (the fake robot reads what the bridge
//! writes, through the same code a lab's driver would decode).

use crate::cdr::{self, CdrError};
use crate::config::CommandType;
use crate::lowlevel::DriveCommand;
use crate::msgs::{AckermannDrive, AckermannDriveStamped, Header, Time, Twist, TwistStamped};

/// The CDR sample of `cmd` as a `kind` message stamped `stamp` (UNIX seconds) in `frame_id`.
pub fn encode(kind: CommandType, frame_id: &str, stamp: f64, cmd: DriveCommand) -> Vec<u8> {
    let header = || Header {
        stamp: Time::from_secs(stamp),
        frame_id: frame_id.to_string(),
    };
    let mut twist = Twist::default();
    twist.linear.x = cmd.speed;
    twist.angular.z = cmd.omega;
    match kind {
        CommandType::Twist => cdr::encode(&twist),
        CommandType::TwistStamped => cdr::encode(&TwistStamped {
            header: header(),
            twist,
        }),
        CommandType::AckermannDriveStamped => cdr::encode(&AckermannDriveStamped {
            header: header(),
            drive: AckermannDrive {
                steering_angle: cmd.steer as f32,
                speed: cmd.speed as f32,
                ..AckermannDrive::default()
            },
        }),
    }
}

/// The drive command in a `kind` sample.
pub fn decode(kind: CommandType, sample: &[u8]) -> Result<DriveCommand, CdrError> {
    Ok(match kind {
        CommandType::Twist => from_twist(&cdr::decode::<Twist>(sample)?),
        CommandType::TwistStamped => from_twist(&cdr::decode::<TwistStamped>(sample)?.twist),
        CommandType::AckermannDriveStamped => {
            let d = cdr::decode::<AckermannDriveStamped>(sample)?.drive;
            DriveCommand {
                speed: f64::from(d.speed),
                omega: 0.0,
                steer: f64::from(d.steering_angle),
            }
        }
    })
}

fn from_twist(t: &Twist) -> DriveCommand {
    DriveCommand {
        speed: t.linear.x,
        omega: t.angular.z,
        steer: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_command_type_round_trips() {
        let cmd = DriveCommand {
            speed: 0.75,
            omega: -0.5,
            steer: 0.25,
        };
        for kind in [
            CommandType::Twist,
            CommandType::TwistStamped,
            CommandType::AckermannDriveStamped,
        ] {
            let back = decode(kind, &encode(kind, "base_link", 1.5, cmd)).unwrap();
            assert_eq!(back.speed, 0.75, "{kind:?}");
            match kind {
                CommandType::AckermannDriveStamped => assert_eq!(back.steer, 0.25),
                _ => assert_eq!(back.omega, -0.5),
            }
        }
        // A Twist is not a TwistStamped.
        let twist = encode(CommandType::Twist, "", 0.0, cmd);
        assert!(decode(CommandType::TwistStamped, &twist).is_err());
    }
}
