//! mergebed's ROS 2 messages against golden bytes from an independent implementation: PyPI's
//! `rosbags` (scripts/ros2_golden.py wrote tests/fixtures/ros2_golden.json). Each sample's
//! value is encoded and must give the fixture's bytes exactly; the bytes decode to the value
//! and encode back to themselves. Frame ids of 0, 3, 4, 5 and 11 characters put every padding
//! case before the next 8-byte field. The type hashes mergebed puts in rmw_zenoh keys must be
//! rosbags' (which agree with rmw_zenoh's documented `std_msgs/msg/String` hash).

use mergebed_robots::msgs::*;
use mergebed_robots::{cdr, ros2};
use serde::{de::DeserializeOwned, Serialize};
use serde_json::Value;
use std::fmt::Debug;

fn fixtures() -> Value {
    let text = include_str!("fixtures/ros2_golden.json");
    serde_json::from_str(text).unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(text: &str) -> Vec<u8> {
    (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&text[i..i + 2], 16).unwrap())
        .collect()
}

fn check<T: Serialize + DeserializeOwned + PartialEq + Debug>(sample: &Value) {
    let value: T = serde_json::from_value(sample["value"].clone()).unwrap();
    let golden = sample["cdr_hex"].as_str().unwrap();
    let what = format!(
        "{} with a frame id of {} characters",
        sample["type"], sample["frame_id_len"]
    );
    let ours = cdr::encode(&value);
    assert_eq!(hex(&ours), golden, "{what}: our bytes differ from rosbags'");
    let back: T = cdr::decode(&unhex(golden)).unwrap();
    assert_eq!(back, value, "{what}: decoding rosbags' bytes");
    assert_eq!(cdr::encode(&back), ours, "{what}: round trip");
}

#[test]
fn every_message_encodes_to_the_golden_bytes_and_back() {
    let f = fixtures();
    let samples = f["samples"].as_array().unwrap();
    let mut lengths = std::collections::BTreeSet::new();
    for s in samples {
        lengths.insert(s["frame_id_len"].as_u64().unwrap());
        match s["type"].as_str().unwrap() {
            "geometry_msgs/msg/PoseStamped" => check::<PoseStamped>(s),
            "geometry_msgs/msg/Twist" => check::<Twist>(s),
            "geometry_msgs/msg/TwistStamped" => check::<TwistStamped>(s),
            "nav_msgs/msg/Odometry" => check::<Odometry>(s),
            "ackermann_msgs/msg/AckermannDriveStamped" => check::<AckermannDriveStamped>(s),
            other => panic!("a fixture of {other}, which mergebed does not read"),
        }
    }
    assert_eq!(samples.len(), 25);
    assert_eq!(
        lengths.into_iter().collect::<Vec<_>>(),
        vec![0, 3, 4, 5, 11]
    );
}

#[test]
fn type_hashes_are_rosbags_ones() {
    let f = fixtures();
    let hashes = f["type_hashes"].as_object().unwrap();
    for t in ros2::TYPES {
        assert_eq!(hashes[t.ros].as_str(), Some(t.hash), "{}", t.ros);
    }
    // rosbags' hash of std_msgs/msg/String is the one rmw_zenoh's design doc shows.
    assert_eq!(
        hashes["std_msgs/msg/String"].as_str(),
        Some("RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    );
}
