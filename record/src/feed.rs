//! The feed of one role: every call its driver made, in order, with what the call produced.
//!
//! A recording keeps one feed per member of the run (plant, coordinator, vehicle). Replaying a
//! feed into a fresh state machine must give back the same outputs, because a role has no input
//! but its calls: the messages it was handed (kept as the exact bytes the driver decoded), the
//! batch boundaries ([`Call::Idle`]), the wall-clock ticks and the lost peers, and `now` (which
//! only stamps latency figures and measurement stamps).
//!
//! An entry is bincode 2 with the wire's configuration (little endian, fixed-width integers;
//! PROTOCOL.md, "Recordings"): `seq u64`, `now_us Option<u64>`, the call (`u32` variant, then its
//! fields), the outcome (`u32` variant, then its fields).

use mergebed_protocol::wire::Message;
use serde::{Deserialize, Serialize};

/// The message encoding (and schema encoding) of feed channels.
pub const ENCODING: &str = "mergebed-feed-v1";

/// One call a driver made: the role's own [`Call`] (its variants are numbered in that order).
pub use mergebed_common::role::Call;

/// What a call gave.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Outcome {
    /// This many messages were published, in order (they follow in the member's output stream).
    Published(u32),
    /// The input was refused, with its [`mergebed_protocol::Rejection::reason`].
    Refused(String),
}

impl Outcome {
    /// What a call's result is in a feed, and the messages it published (none if refused).
    pub fn of<'a>(
        result: Result<&'a [Message], &mergebed_protocol::Rejection>,
    ) -> (Outcome, &'a [Message]) {
        match result {
            Ok(out) => (Outcome::Published(out.len() as u32), out),
            Err(why) => (Outcome::Refused(why.reason().to_string()), &[]),
        }
    }
}

/// One entry of a feed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Position in the member's feed, from 0, without gaps.
    pub seq: u64,
    /// The `now` the call was given (realtime only).
    pub now_us: Option<u64>,
    pub call: Call,
    pub outcome: Outcome,
}

fn config() -> impl bincode::config::Config {
    // The limit bounds what a corrupted length could make the decoder allocate.
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<{ 64 << 20 }>()
}

pub fn encode(entry: &Entry) -> Vec<u8> {
    bincode::serde::encode_to_vec(entry, config()).expect("feed entries always encode")
}

/// Decodes one entry; every byte must be used.
pub fn decode(bytes: &[u8]) -> Result<Entry, String> {
    let (entry, used): (Entry, usize) =
        bincode::serde::decode_from_slice(bytes, config()).map_err(|e| e.to_string())?;
    if used != bytes.len() {
        return Err(format!("{} bytes after the entry", bytes.len() - used));
    }
    Ok(entry)
}

/// The schema text of feed channels (what a reader in another language needs).
pub const SCHEMA: &str = "mergebed feed entry, bincode 2 little endian fixed-width (see PROTOCOL.md, Recordings):
seq u64; now_us Option<u64> (u8 0|1 then u64);
call u32: 0 Start | 1 Input { channel u32 (0 measurement,1 command,2 state,3 neighbour,4 index,5 sync), payload Vec<u8> (u64 length, bytes: the wire message) } | 2 Idle | 3 Tick | 4 PeerLost { vehicle u32 } | 5 Stop { done u8 };
outcome u32: 0 Published(u32 count of messages that follow in the member's output stream) | 1 Refused(String reason: u64 length, UTF-8)";

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_protocol::keys::Channel;

    #[test]
    fn entries_round_trip_and_keep_the_documented_layout() {
        let e = Entry {
            seq: 7,
            now_us: Some(1234),
            call: Call::Input {
                channel: Channel::Command,
                payload: vec![1, 2, 3],
            },
            outcome: Outcome::Refused("stale".into()),
        };
        let b = encode(&e);
        assert_eq!(decode(&b).unwrap(), e);
        assert_eq!(&b[0..8], &7u64.to_le_bytes());
        assert_eq!(b[8], 1);
        assert_eq!(&b[9..17], &1234u64.to_le_bytes());
        assert_eq!(&b[17..21], &1u32.to_le_bytes()); // Input
        assert_eq!(&b[21..25], &1u32.to_le_bytes()); // command
        assert_eq!(&b[25..33], &3u64.to_le_bytes());
        assert_eq!(&b[36..40], &1u32.to_le_bytes()); // Refused
        let mut long = b.clone();
        long.push(0);
        assert!(decode(&long).is_err());
        assert!(decode(&b[..b.len() - 1]).is_err());
        for n in 0..64u8 {
            let junk: Vec<u8> = (0..n).map(|i| i.wrapping_mul(91).wrapping_add(n)).collect();
            let _ = decode(&junk);
        }
    }
}
