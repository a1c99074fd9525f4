//! Command-line values checked once, where they are parsed, for every command that takes them
//! (so `run`, `sim` and the role processes can never disagree on what is valid).

pub use mergebed_protocol::members::Placed;
use mergebed_protocol::{Clock, Mode};
use std::str::FromStr;

/// `--mode event|time|both`: which modes a launcher or the simulator runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modes {
    One(Mode),
    Both,
}

impl Modes {
    pub fn list(self) -> Vec<Mode> {
        match self {
            Modes::One(m) => vec![m],
            Modes::Both => Mode::ALL.to_vec(),
        }
    }
}

impl FromStr for Modes {
    type Err = String;
    fn from_str(s: &str) -> Result<Modes, String> {
        match s {
            "both" => Ok(Modes::Both),
            other => other
                .parse::<Mode>()
                .map(Modes::One)
                .map_err(|_| format!("unknown mode `{s}`: use event, time or both")),
        }
    }
}

/// `--mode event|time` of one role process.
pub fn mode(s: &str) -> Result<Mode, String> {
    s.parse()
}

/// `--clock lockstep|realtime` (the simulator's clock is not a process clock).
pub fn process_clock(s: &str) -> Result<Clock, String> {
    match s.parse::<Clock>() {
        Ok(Clock::Sim) | Err(_) => Err(format!(
            "unknown clock `{s}`: use lockstep or realtime (`mergebed sim` is the in-process clock)"
        )),
        Ok(c) => Ok(c),
    }
}

/// `--speed X`: simulated seconds per wall second, a positive finite number.
pub fn speed(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(format!("must be a positive number, got {s}"))
    }
}

/// `--plants N`: at least one plant.
pub fn plants(s: &str) -> Result<u32, String> {
    match s.parse::<u32>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("must be a whole number >= 1, got {s}")),
    }
}

/// `--timeout S` and the like: a positive number of seconds.
pub fn seconds(s: &str) -> Result<f64, String> {
    speed(s)
}

/// `--owner P=LIST`: plant P owns exactly the vehicles of LIST (comma-separated ids).
pub fn owner(s: &str) -> Result<(u32, Vec<u32>), String> {
    let bad = || format!("`{s}`: write PLANT=VEHICLE,VEHICLE..., e.g. 1=3");
    let (p, list) = s.split_once('=').ok_or_else(bad)?;
    let p: u32 = p.trim().parse().map_err(|_| bad())?;
    let list = list
        .split(',')
        .map(|v| v.trim().parse::<u32>().ok().filter(|v| *v >= 1))
        .collect::<Option<Vec<u32>>>()
        .ok_or_else(bad)?;
    Ok((p, list))
}

/// `--rebatch`: how `mergebed replay` re-cuts a vehicle's recorded inputs.
pub fn rebatch(s: &str) -> Result<mergebed_record::replay::Rebatch, String> {
    use mergebed_record::replay::Rebatch;
    match s {
        "each-input" => Ok(Rebatch::EachInput),
        "reversed" => Ok(Rebatch::Reversed),
        "pairs" => Ok(Rebatch::Pairs),
        _ => Err(format!(
            "`{s}` is not a way to re-cut inputs: use each-input, reversed or pairs"
        )),
    }
}

/// `--ids LIST`: vehicle ids as ranges and single ids, e.g. `1-50` or `1,3,7-9` (each id >= 1,
/// no id twice); the ids in ascending order.
pub fn ids(s: &str) -> Result<Vec<u32>, String> {
    let bad = |part: &str| {
        format!(
            "`{part}` in `{s}`: write ids >= 1 as A-B ranges or single ids, e.g. 1-50 or 1,3,7-9"
        )
    };
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim) {
        let id = |x: &str| x.trim().parse::<u32>().ok().filter(|v| *v >= 1);
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (
                id(a).ok_or_else(|| bad(part))?,
                id(b).ok_or_else(|| bad(part))?,
            ),
            None => {
                let v = id(part).ok_or_else(|| bad(part))?;
                (v, v)
            }
        };
        if a > b {
            return Err(format!("`{part}` in `{s}`: a range goes from low to high"));
        }
        out.extend(a..=b);
    }
    out.sort_unstable();
    if let Some(w) = out.windows(2).find(|w| w[0] == w[1]) {
        return Err(format!("vehicle {} is listed twice in `{s}`", w[0]));
    }
    Ok(out)
}

/// `--per-process N`: vehicles per process, at least one.
pub fn per_process(s: &str) -> Result<u32, String> {
    plants(s)
}

/// Compact form of a sorted id list for a command line: `1-3,5` (the protocol's, so that a
/// host request's process names and the command lines agree).
pub use mergebed_protocol::ids::ids_text;

/// A machine's agent name (`mergebed host --name`, `run --hosts`): letters, digits, `-`, `_`
/// and `.`, at most 63, so that it is one chunk of a key expression and a certificate name.
/// `local` is taken: `--place ROLE=local` means the launcher's own machine.
pub fn host_name(s: &str) -> Result<String, String> {
    mergebed_protocol::names::check_host(s)?;
    if s == LOCAL || s == LAUNCHER {
        return Err(format!(
            "host name `{s}` is taken: in --place, `{LOCAL}` means a process on the launcher's \
             machine and `{LAUNCHER}` the launcher's own process"
        ));
    }
    Ok(s.to_string())
}

/// `--place ROLE=local`: a process on the launcher's machine.
pub const LOCAL: &str = "local";

/// `--place coordinator=launcher` (or a plant): inside the launcher's own process, on its router
/// session.
pub const LAUNCHER: &str = "launcher";

/// One `--place ROLE=HOST` item: `coordinator`, `plant`, `plant-P` or `vehicle-I` on a host of
/// `--hosts` or on `local`.
pub fn place(s: &str) -> Result<(Placed, String), String> {
    let bad = || {
        format!("`{s}`: write ROLE=HOST with ROLE coordinator, plant, plant-P or vehicle-I, e.g. plant=b,vehicle-3=local")
    };
    let (role, host) = s.split_once('=').ok_or_else(bad)?;
    let (role, host) = (role.trim(), host.trim());
    let placed: Placed = role
        .parse()
        .map_err(|e| format!("`{s}`: {e}, e.g. plant=b,vehicle-3=local"))?;
    let host = if host == LOCAL {
        LOCAL.to_string()
    } else if host == LAUNCHER {
        if let Placed::Vehicle(_) = placed {
            return Err(format!(
                "`{s}`: vehicles run in processes of their own; the coordinator and plants can \
                 run inside the launcher (`coordinator={LAUNCHER}`, `plant={LAUNCHER}`)"
            ));
        }
        LAUNCHER.to_string()
    } else {
        host_name(host).map_err(|e| format!("`{s}`: {e}"))?
    };
    Ok((placed, host))
}

/// A `--place` item as `place` reads it.
pub fn place_text(what: &Placed, host: &str) -> String {
    format!("{what}={host}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_checked_where_they_are_parsed() {
        assert_eq!("both".parse::<Modes>(), Ok(Modes::Both));
        assert_eq!("time".parse::<Modes>(), Ok(Modes::One(Mode::Time)));
        assert!("fast".parse::<Modes>().is_err());
        assert_eq!(process_clock("realtime"), Ok(Clock::Realtime));
        assert!(process_clock("sim").is_err());
        assert_eq!(speed("2.5"), Ok(2.5));
        for bad in ["0", "-1", "inf", "NaN", "x"] {
            assert!(speed(bad).is_err(), "{bad}");
        }
        assert_eq!(plants("3"), Ok(3));
        assert_eq!(owner("1=3"), Ok((1, vec![3])));
        assert_eq!(owner("0=1, 2,4"), Ok((0, vec![1, 2, 4])));
        for bad in ["1", "=3", "1=", "1=0", "x=1", "1=a"] {
            assert!(owner(bad).is_err(), "{bad}");
        }
        assert!(plants("0").is_err());
        assert_eq!(ids("1-3"), Ok(vec![1, 2, 3]));
        assert_eq!(ids("7, 1,3-4"), Ok(vec![1, 3, 4, 7]));
        for bad in ["", "0", "1-", "-2", "3-1", "1,1", "1-3,2", "a", "1..3"] {
            assert!(ids(bad).is_err(), "{bad}");
        }
        assert_eq!(ids_text(&[1, 2, 3, 5, 7, 8]), "1-3,5,7-8");
        assert_eq!(
            ids(&ids_text(&[1, 2, 3, 5, 7, 8])),
            Ok(vec![1, 2, 3, 5, 7, 8])
        );
    }

    #[test]
    fn hosts_and_places_are_checked_where_they_are_parsed() {
        assert_eq!(host_name("lab-b.1"), Ok("lab-b.1".into()));
        for bad in ["", "a/b", "a*", "local", "launcher", &"x".repeat(64)] {
            assert!(host_name(bad).is_err(), "{bad}");
        }
        assert_eq!(place("plant=b"), Ok((Placed::Plant(None), "b".into())));
        assert_eq!(place("plant-1=b"), Ok((Placed::Plant(Some(1)), "b".into())));
        assert_eq!(
            place("coordinator=a"),
            Ok((Placed::Coordinator, "a".into()))
        );
        assert_eq!(
            place("vehicle-3=local"),
            Ok((Placed::Vehicle(3), "local".into()))
        );
        for bad in [
            "plant",
            "=b",
            "vehicle-0=b",
            "plant-01=b",
            "vehicle-+3=b",
            "vehicle=b",
            "robot-1=b",
            "plant-x=b",
            "plant=a/b",
            "vehicle-2=launcher",
        ] {
            assert!(place(bad).is_err(), "{bad}");
        }
        assert_eq!(
            place("coordinator=launcher"),
            Ok((Placed::Coordinator, "launcher".into()))
        );
        assert_eq!(
            place("plant=launcher"),
            Ok((Placed::Plant(None), "launcher".into()))
        );
        for item in [
            "coordinator=b",
            "plant=launcher",
            "plant-1=local",
            "vehicle-3=c",
        ] {
            let (what, host) = place(item).unwrap();
            assert_eq!(place_text(&what, &host), item);
        }
    }
}
