#!/usr/bin/env python3
"""Golden fixtures for mergebed's ROS 2 messages, from an independent implementation.

`rosbags` (PyPI, pure Python) serializes ROS 2 messages to CDR exactly as rmw implementations
put them on the wire (the 4-byte encapsulation header, then little-endian CDR) and computes
their RIHS01 type hashes (REP-2016) from the type descriptions. This script writes, for each
message mergebed reads or writes, a few values (frame ids of lengths 0, 3, 4, 5 and 11 cover
every padding case before the next 8-byte field) with their CDR bytes, and every type's hash,
to robots/tests/fixtures/ros2_golden.json. The Rust tests check mergebed's encoding against
it byte for byte. It is not run in CI; rerun it after changing a message or a value:

    python3 -m venv /tmp/rosbags && /tmp/rosbags/bin/pip install rosbags==0.11.9
    /tmp/rosbags/bin/python scripts/ros2_golden.py
"""

import json
import pathlib

import rosbags
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

STORE = Stores.ROS2_JAZZY

# ackermann_msgs is not in rosbags' Jazzy store: its two definitions, as ackermann_msgs 2.0.2
# ships them (comments left out; they do not enter the type hash).
ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": """
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
""",
    "ackermann_msgs/msg/AckermannDriveStamped": """
std_msgs/Header header
AckermannDrive drive
""",
}


def typestore():
    ts = get_typestore(STORE)
    for name, text in ACKERMANN.items():
        ts.register(get_types_from_msg(text, name))
    return ts


def header(ts, frame_id, sec=1734567890, nanosec=123456789):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def vec3(ts, x, y, z):
    return ts.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def pose(ts, i):
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    return Pose(
        position=Point(x=1.5 + i, y=-2.25 * i, z=0.125),
        orientation=Quaternion(x=0.0, y=0.0, z=0.3826834323650898, w=0.9238795325112867),
    )


def twist(ts, i):
    return ts.types["geometry_msgs/msg/Twist"](
        linear=vec3(ts, 0.35 + 0.01 * i, 0.0, 0.0), angular=vec3(ts, 0.0, 0.0, -0.7 * i)
    )


def messages(ts, i, frame):
    """One value of each type, the `i`-th, with frame id `frame`."""
    import numpy as np

    cov = np.array([0.5 * k + i for k in range(36)], dtype=np.float64)
    T = ts.types
    return {
        "geometry_msgs/msg/PoseStamped": T["geometry_msgs/msg/PoseStamped"](
            header=header(ts, frame), pose=pose(ts, i)
        ),
        "geometry_msgs/msg/Twist": twist(ts, i),
        "geometry_msgs/msg/TwistStamped": T["geometry_msgs/msg/TwistStamped"](
            header=header(ts, frame, nanosec=i), twist=twist(ts, i)
        ),
        "nav_msgs/msg/Odometry": T["nav_msgs/msg/Odometry"](
            header=header(ts, frame),
            child_frame_id=frame[::-1] + "_base" if frame else "",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(ts, i), covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(ts, i), covariance=-cov),
        ),
        "ackermann_msgs/msg/AckermannDriveStamped": T["ackermann_msgs/msg/AckermannDriveStamped"](
            header=header(ts, frame),
            drive=T["ackermann_msgs/msg/AckermannDrive"](
                steering_angle=0.125 * i,
                steering_angle_velocity=0.0,
                speed=0.4,
                acceleration=-0.5,
                jerk=0.0,
            ),
        ),
    }


def plain(value):
    """A message as nested dicts with ROS field names (what serde reads)."""
    import numpy as np

    if hasattr(value, "__dataclass_fields__"):
        return {k: plain(getattr(value, k)) for k in value.__dataclass_fields__ if k != "__msgtype__"}
    if isinstance(value, np.ndarray):
        return [float(x) for x in value]
    return value


def main():
    ts = typestore()
    frames = ["", "map", "odom", "mocap", "limo_3_base"]
    samples = []
    for i, frame in enumerate(frames):
        for name, msg in messages(ts, i, frame).items():
            samples.append(
                {
                    "type": name,
                    "frame_id_len": len(frame),
                    "value": plain(msg),
                    "cdr_hex": bytes(ts.serialize_cdr(msg, name)).hex(),
                }
            )
    # std_msgs/msg/String checks the hash against rmw_zenoh's documented example; Empty is
    # the e-stop topic's type.
    names = list(messages(ts, 0, "").keys()) + ["std_msgs/msg/String", "std_msgs/msg/Empty"]
    out = {
        "generator": f"rosbags {getattr(rosbags, '__version__', '0.11.9')}, store {STORE.name}",
        "type_hashes": {n: ts.hash_rihs01(n) for n in names},
        "samples": samples,
    }
    path = pathlib.Path(__file__).resolve().parent.parent / "robots/tests/fixtures/ros2_golden.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {len(samples)} samples and {len(names)} type hashes to {path}")


if __name__ == "__main__":
    main()
