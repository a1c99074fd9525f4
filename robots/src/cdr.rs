//! ROS 2's wire form of a message: a 4-byte encapsulation header (representation identifier
//! and options, OMG DDS-XTypes 7.6.3.1.2), then the message in plain CDR (XCDR1), aligned from
//! the first byte after the header. ROS 2 publishers write `00 01 00 00` (CDR, little endian);
//! a big-endian `00 00 00 00` sample is read too. The body is cdr-encoding's (the serde CDR
//! implementation of RustDDS), not ours.

use byteorder::{BigEndian, LittleEndian};
use serde::{de::DeserializeOwned, Serialize};
use std::fmt;

/// The encapsulation header of a little-endian CDR sample.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// ... and of a big-endian one.
pub const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// Why a sample did not decode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CdrError {
    /// Shorter than the encapsulation header.
    TooShort(usize),
    /// A representation other than plain CDR (e.g. XCDR2 or a parameter list).
    Representation([u8; 2]),
    /// The body does not hold the message.
    Body(String),
    /// Bytes after the message beyond the alignment padding the header announces.
    Trailing(usize),
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CdrError::TooShort(n) => write!(f, "{n} bytes: shorter than the 4-byte CDR header"),
            CdrError::Representation(r) => write!(
                f,
                "representation {:02x} {:02x} is not plain CDR (00 00 or 00 01)",
                r[0], r[1]
            ),
            CdrError::Body(e) => write!(f, "the CDR body does not hold the message: {e}"),
            CdrError::Trailing(n) => write!(f, "{n} unexpected bytes after the message"),
        }
    }
}

impl std::error::Error for CdrError {}

/// `message` as a ROS 2 sample: the little-endian header and the CDR body.
pub fn encode<T: Serialize>(message: &T) -> Vec<u8> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(message)
        .expect("a ROS message of fixed-size fields, strings and arrays always serializes");
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&CDR_LE);
    out.extend_from_slice(&body);
    out
}

/// A ROS 2 sample's message. The two option bytes may announce up to 3 bytes of padding at
/// the end (their low two bits, as XCDR writers set them); anything else after the message is
/// an error, so that a sample of another type is not taken for this one by accident.
pub fn decode<T: DeserializeOwned>(sample: &[u8]) -> Result<T, CdrError> {
    if sample.len() < 4 {
        return Err(CdrError::TooShort(sample.len()));
    }
    let (header, body) = sample.split_at(4);
    let padding = usize::from(header[3] & 0b11);
    let (value, used) = match [header[0], header[1]] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0x00, 0x00] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        other => return Err(CdrError::Representation(other)),
    }
    .map_err(|e| CdrError::Body(e.to_string()))?;
    let left = body.len() - used;
    if left > padding {
        return Err(CdrError::Trailing(left));
    }
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::*;

    #[test]
    fn a_twist_is_six_doubles_after_the_header() {
        let t = Twist {
            linear: Vector3 {
                x: 1.0,
                y: 0.0,
                z: 0.0,
            },
            angular: Vector3 {
                x: 0.0,
                y: 0.0,
                z: -0.5,
            },
        };
        let bytes = encode(&t);
        assert_eq!(bytes.len(), 4 + 6 * 8);
        assert_eq!(&bytes[..4], &CDR_LE);
        assert_eq!(&bytes[4..12], &1.0f64.to_le_bytes());
        assert_eq!(decode::<Twist>(&bytes), Ok(t));
    }

    #[test]
    fn bad_samples_are_named() {
        assert_eq!(decode::<Twist>(&[0, 1]), Err(CdrError::TooShort(2)));
        let mut xcdr2 = encode(&Twist::default());
        xcdr2[1] = 0x07;
        assert_eq!(
            decode::<Twist>(&xcdr2),
            Err(CdrError::Representation([0, 7]))
        );
        let short = &encode(&Twist::default())[..20];
        assert!(matches!(decode::<Twist>(short), Err(CdrError::Body(_))));
        // A PoseStamped is not a Twist: too many bytes.
        let pose = encode(&PoseStamped::default());
        assert!(decode::<Twist>(&pose).is_err());
        let mut padded = encode(&Twist::default());
        padded.extend([0, 0]);
        assert_eq!(decode::<Twist>(&padded), Err(CdrError::Trailing(2)));
        padded[3] = 2;
        assert!(decode::<Twist>(&padded).is_ok());
    }

    #[test]
    fn big_endian_samples_are_read() {
        let mut be = CDR_BE.to_vec();
        for x in [1.5f64, 0.0, 0.0, 0.0, 0.0, 2.0] {
            be.extend_from_slice(&x.to_be_bytes());
        }
        let t: Twist = decode(&be).unwrap();
        assert_eq!((t.linear.x, t.angular.z), (1.5, 2.0));
    }
}
