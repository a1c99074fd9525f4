//! A run's members and their text forms: one writer ([`fmt::Display`]) and one reader
//! ([`FromStr`]) per form, so that a member written in one place reads back the same everywhere.
//!
//! | form | vehicle 3 | plant 0 | coordinator | where |
//! |---|---|---|---|---|
//! | [`Member`]'s own `Display` | `vehicle 3` | `plant 0` | `coordinator` | prose: messages, errors (not read back) |
//! | [`KeyName`] | `vehicle/3` | `plant/0` | `coordinator/0` | key expressions (liveliness, figures), a recording's member topics |
//! | [`FileName`] | `vehicle-3` | `plant-0` | `coordinator-0` | file names (figures `.json`, recordings `.mcap`) |
//! | [`IdentityName`] | `vehicle-3` | `plant-0` | `coordinator` | certificate identities, access rules |
//! | [`Placed`] | `vehicle-3` | `plant-0` (or `plant`: every plant) | `coordinator` | `--place ROLE=HOST` |
//!
//! One rule for the numbers in every form: decimal digits, no sign, no leading zero (`0` itself
//! only); vehicles are numbered from 1, plants from 0, and the coordinator's number, where a form
//! writes one, is 0. So `plant-01`, `vehicle/0` and `vehicle-+3` are refused by every reader.

use crate::{PlantId, VehicleId};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A role instance of a run: a process (or, hosted, one of a process's vehicles) of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Member {
    Coordinator,
    Plant(PlantId),
    Vehicle(VehicleId),
}

impl Member {
    /// The role's name in every form: `coordinator`, `plant`, `vehicle`.
    pub fn role(self) -> &'static str {
        match self {
            Member::Coordinator => "coordinator",
            Member::Plant(_) => "plant",
            Member::Vehicle(_) => "vehicle",
        }
    }

    /// The instance number (the coordinator is `0`).
    pub fn number(self) -> u32 {
        match self {
            Member::Coordinator => 0,
            Member::Plant(p) => p,
            Member::Vehicle(v) => v,
        }
    }

    /// The member of `role` numbered `number`, if that is one (vehicles from 1, the
    /// coordinator only as 0).
    fn of(role: &str, number: u32) -> Option<Member> {
        match role {
            "coordinator" if number == 0 => Some(Member::Coordinator),
            "plant" => Some(Member::Plant(number)),
            "vehicle" if number >= 1 => Some(Member::Vehicle(number)),
            _ => None,
        }
    }

    /// `ROLE<sep>N`, as every form with a number writes it.
    fn parse_numbered(s: &str, sep: char) -> Option<Member> {
        let (role, n) = s.split_once(sep)?;
        Member::of(role, number(n)?)
    }
}

/// The prose form, for messages: `vehicle 3`, `plant 0`, `coordinator`.
impl fmt::Display for Member {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Member::Coordinator => f.write_str("coordinator"),
            other => write!(f, "{} {}", other.role(), other.number()),
        }
    }
}

/// A number as every form writes it: decimal digits, no sign, no leading zero.
fn number(s: &str) -> Option<u32> {
    let digits = !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    let canonical = s == "0" || !s.starts_with('0');
    if digits && canonical {
        s.parse().ok()
    } else {
        None
    }
}

/// Why a text is not a member in the form it was read in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NotAMember {
    pub text: String,
    /// What the form looks like, for the message.
    pub expected: &'static str,
}

impl fmt::Display for NotAMember {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "`{}` is not a member: write {} (numbers without leading zeros, vehicles from 1)",
            self.text.escape_debug(),
            self.expected
        )
    }
}

impl std::error::Error for NotAMember {}

macro_rules! form {
    ($(#[$doc:meta])* $name:ident, $expected:literal, |$m:ident, $f:ident| $write:expr, |$s:ident| $read:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
        pub struct $name(pub Member);

        impl fmt::Display for $name {
            fn fmt(&self, $f: &mut fmt::Formatter<'_>) -> fmt::Result {
                let $m = self.0;
                $write
            }
        }

        impl FromStr for $name {
            type Err = NotAMember;
            fn from_str($s: &str) -> Result<$name, NotAMember> {
                let read: Option<Member> = $read;
                read.map($name).ok_or_else(|| NotAMember {
                    text: $s.to_string(),
                    expected: $expected,
                })
            }
        }
    };
}

form!(
    /// `vehicle/3`, `plant/0`, `coordinator/0`: a member in key expressions and in a recording's
    /// member topics.
    KeyName,
    "coordinator/0, plant/P or vehicle/I",
    |m, f| write!(f, "{}/{}", m.role(), m.number()),
    |s| Member::parse_numbered(s, '/')
);

form!(
    /// `vehicle-3`, `plant-0`, `coordinator-0`: a member's files (`<form>.json` figures,
    /// `<form>.mcap` recordings), without the extension.
    FileName,
    "coordinator-0, plant-P or vehicle-I",
    |m, f| write!(f, "{}-{}", m.role(), m.number()),
    |s| Member::parse_numbered(s, '-')
);

form!(
    /// `vehicle-3`, `plant-0`, `coordinator`: a member's certificate identity.
    IdentityName,
    "coordinator, plant-P or vehicle-I",
    |m, f| match m {
        Member::Coordinator => f.write_str("coordinator"),
        m => write!(f, "{}-{}", m.role(), m.number()),
    },
    |s| match s {
        "coordinator" => Some(Member::Coordinator),
        s => Member::parse_numbered(s, '-').filter(|m| *m != Member::Coordinator),
    }
);

/// What `--place ROLE=HOST` puts somewhere: `coordinator`, `plant` (every plant), `plant-P` or
/// `vehicle-I` (the identity form, and `plant` for all of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Placed {
    Coordinator,
    /// `plant`: every plant; `plant-P`: plant P.
    Plant(Option<PlantId>),
    /// `vehicle-I`.
    Vehicle(VehicleId),
}

impl fmt::Display for Placed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Placed::Coordinator => IdentityName(Member::Coordinator).fmt(f),
            Placed::Plant(None) => f.write_str("plant"),
            Placed::Plant(Some(p)) => IdentityName(Member::Plant(p)).fmt(f),
            Placed::Vehicle(v) => IdentityName(Member::Vehicle(v)).fmt(f),
        }
    }
}

impl FromStr for Placed {
    type Err = NotAMember;
    fn from_str(s: &str) -> Result<Placed, NotAMember> {
        if s == "plant" {
            return Ok(Placed::Plant(None));
        }
        match s.parse::<IdentityName>() {
            Ok(IdentityName(Member::Coordinator)) => Ok(Placed::Coordinator),
            Ok(IdentityName(Member::Plant(p))) => Ok(Placed::Plant(Some(p))),
            Ok(IdentityName(Member::Vehicle(v))) => Ok(Placed::Vehicle(v)),
            Err(_) => Err(NotAMember {
                text: s.to_string(),
                expected: "coordinator, plant, plant-P or vehicle-I",
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn member() -> impl Strategy<Value = Member> {
        prop_oneof![
            Just(Member::Coordinator),
            any::<u32>().prop_map(Member::Plant),
            (1..=u32::MAX).prop_map(Member::Vehicle),
        ]
    }

    proptest! {
        #[test]
        fn every_form_reads_back_what_it_wrote(m in member()) {
            prop_assert_eq!(KeyName(m).to_string().parse(), Ok(KeyName(m)));
            prop_assert_eq!(FileName(m).to_string().parse(), Ok(FileName(m)));
            prop_assert_eq!(IdentityName(m).to_string().parse(), Ok(IdentityName(m)));
            let placed = match m {
                Member::Coordinator => Placed::Coordinator,
                Member::Plant(p) => Placed::Plant(Some(p)),
                Member::Vehicle(v) => Placed::Vehicle(v),
            };
            prop_assert_eq!(placed.to_string().parse(), Ok(placed));
            // A placement names a member as its identity does.
            prop_assert_eq!(placed.to_string(), IdentityName(m).to_string());
        }

        #[test]
        fn no_reader_panics_and_what_it_takes_it_writes_back(s in "[a-z/+0-9-]{0,16}") {
            if let Ok(k) = s.parse::<KeyName>() { prop_assert_eq!(k.to_string(), s.clone()); }
            if let Ok(k) = s.parse::<FileName>() { prop_assert_eq!(k.to_string(), s.clone()); }
            if let Ok(k) = s.parse::<IdentityName>() { prop_assert_eq!(k.to_string(), s.clone()); }
            if let Ok(k) = s.parse::<Placed>() { prop_assert_eq!(k.to_string(), s.clone()); }
        }
    }

    #[test]
    fn one_rule_for_numbers_in_every_form() {
        assert_eq!("vehicle/3".parse(), Ok(KeyName(Member::Vehicle(3))));
        assert_eq!("coordinator/0".parse(), Ok(KeyName(Member::Coordinator)));
        assert_eq!("plant-0".parse(), Ok(FileName(Member::Plant(0))));
        assert_eq!("coordinator-0".parse(), Ok(FileName(Member::Coordinator)));
        assert_eq!("coordinator".parse(), Ok(IdentityName(Member::Coordinator)));
        assert_eq!("plant".parse(), Ok(Placed::Plant(None)));
        for bad in [
            "plant-01",
            "vehicle-0",
            "vehicle-+3",
            "vehicle-",
            "-3",
            "coordinator-1",
            "car-1",
            "",
            "vehicle-3 ",
            "vehicle-4294967296",
        ] {
            assert!(bad.parse::<FileName>().is_err(), "{bad}");
            assert!(bad.parse::<IdentityName>().is_err(), "{bad}");
            assert!(bad.parse::<Placed>().is_err(), "{bad}");
            let key = bad.replace('-', "/");
            assert!(key.parse::<KeyName>().is_err(), "{key}");
        }
        // Each form is its own: the identity's coordinator has no number, the file's has.
        assert!("coordinator-0".parse::<IdentityName>().is_err());
        assert!("coordinator".parse::<FileName>().is_err());
        assert!("vehicle-3".parse::<KeyName>().is_err());
        let e = "plant-01".parse::<Placed>().unwrap_err().to_string();
        assert!(e.contains("plant-01") && e.contains("leading zeros"), "{e}");
    }
}
