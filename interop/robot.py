"""A ROS 2 robot on real DDS, for mergebed's interop test (interop/README.md).

It shares no code with mergebed: the DDS stack is Eclipse Cyclone DDS (PyPI's `cyclonedds`,
whose wheels bundle the C library), the messages are declared here from their ROS 2 definitions,
and Cyclone serializes them. What it does is what a lab's robot and motion capture do, as seen
from DDS:

- two ROS 2 nodes in one DDS participant, announced on `ros_discovery_info` as rmw does (the
  bridge routes only topics of announced nodes): the driver (`limo_base`, a subscription to its
  cmd_vel, geometry_msgs/Twist) and the motion capture client (`vrpn_mocap_client_node`, a
  publisher of PoseStamped);
- a unicycle whose speed follows the commanded linear.x with a first-order lag and an
  acceleration bound, turning at angular.z, stopped by its driver when no command came for
  `--command-timeout` (as Limo's ROS 2 driver does not, and a careful lab's does);
- motion capture at `--mocap-hz`, best effort, as Motive streams by default: Y up, millimetres
  (the plane's y is mocap -z), stamped with the UNIX time;
- carried back to its start once it has driven and then stood still, told to stand, for
  `--carry-back-after` seconds, as a person does between the runs of `--mode both`.

`--no-driver` leaves the driver out (no cmd_vel subscription): the robot is seen, but nothing
takes its commands, as when the driver is not running.

Topic names on DDS are ROS 2's (`rt/` then the name without its `/`); the samples are XCDR1,
as rmw_cyclonedds writes them; USER_DATA carries the type hash as Iron and later do.

Prints one line per event on stdout (flushed): `ready`, `driver matched N`, `carried back`, and
at the end (SIGTERM or SIGINT) a JSON summary line `summary {...}`.
"""

import argparse
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field

from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
import cyclonedds.idl.types as t
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

# ROS 2 message definitions (builtin_interfaces, std_msgs, geometry_msgs; rmw_dds_common for
# the discovery topic), with the DDS type names rmw registers.


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32
    nanosec: t.uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64
    y: t.float64
    z: t.float64
    w: t.float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64
    y: t.float64
    z: t.float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    # Iron and later: 16 bytes (Humble's has 24).
    data: t.array[t.uint8, 16]


@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str
    node_name: str
    reader_gid_seq: t.sequence[Gid]
    writer_gid_seq: t.sequence[Gid]


@dataclass
class ParticipantEntitiesInfo(
    IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"
):
    gid: Gid
    node_entities_info_seq: t.sequence[NodeEntitiesInfo]


# The RIHS01 type hashes (Jazzy's), as rmw puts them in USER_DATA: the same as mergebed's
# robots/src/ros2.rs, which rosbags checked (docs/ros2.md).
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
POSE_STAMPED_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"


def dds_topic(ros_name):
    """ROS 2's DDS name of a topic: `rt` then the fully qualified name."""
    if not ros_name.startswith("/") or ros_name.endswith("/") or "//" in ros_name:
        raise SystemExit(f"robot: topic {ros_name!r} is not a fully qualified ROS name")
    return "rt" + ros_name


def gid_of(entity):
    return Gid(data=list(entity.guid.bytes))


def qos(*policies, type_hash=None):
    # XCDR1, as rmw_cyclonedds writes ROS 2 samples; the type hash as Iron and later give it.
    extra = [Policy.DataRepresentation(use_cdrv0_representation=True)]
    if type_hash:
        extra.append(Policy.Userdata(f"typehash={type_hash};".encode()))
    return Qos(*policies, *extra)


@dataclass
class Body:
    x: float
    y: float
    yaw: float
    v: float = 0.0
    # The command in force (speed, turn rate) and when it came (bridge-independent: own clock).
    cmd: tuple = (0.0, 0.0)
    cmd_at: float = -math.inf
    commands: int = 0
    moved_from_start: float = 0.0
    v_max: float = 0.0
    standing_since: float = None
    carried_back: int = 0
    timed_out: int = 0
    last_command_speed: float = None
    rejected: int = 0
    poses: int = 0
    log: list = field(default_factory=list)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--cmd-topic", required=True, help="fully qualified, e.g. /cmd_vel")
    ap.add_argument("--pose-topic", required=True, help="e.g. /vrpn_mocap/limo3/pose")
    ap.add_argument("--start", required=True, help="X,Y,YAW: where it stands, plane m and rad")
    ap.add_argument("--mocap-hz", type=float, default=100.0)
    ap.add_argument("--step", type=float, default=0.002, help="physics step, s")
    ap.add_argument("--lag", type=float, default=0.15, help="speed time constant, s")
    ap.add_argument("--accel-max", type=float, default=2.5)
    ap.add_argument("--v-max", type=float, default=1.0)
    ap.add_argument("--omega-max", type=float, default=2.5)
    ap.add_argument("--command-timeout", type=float, default=0.5)
    ap.add_argument("--carry-back-after", type=float, default=2.0)
    ap.add_argument("--no-driver", action="store_true")
    ap.add_argument("--duration", type=float, default=600.0, help="stop after this, s")
    args = ap.parse_args()
    try:
        sx, sy, syaw = (float(v) for v in args.start.split(","))
    except ValueError:
        raise SystemExit(f"robot: --start {args.start!r}: expected X,Y,YAW")
    for name, v in [("--mocap-hz", args.mocap_hz), ("--step", args.step), ("--lag", args.lag)]:
        if not (v > 0 and math.isfinite(v)):
            raise SystemExit(f"robot: {name} must be a positive number")

    dp = DomainParticipant(args.domain)
    readers, writers = [], []
    cmd_reader = None
    if not args.no_driver:
        cmd_topic = Topic(dp, dds_topic(args.cmd_topic), Twist)
        cmd_reader = DataReader(
            dp,
            cmd_topic,
            qos=qos(
                Policy.Reliability.Reliable(duration(milliseconds=100)),
                Policy.Durability.Volatile,
                Policy.History.KeepLast(10),
                type_hash=TWIST_HASH,
            ),
        )
        readers.append(cmd_reader)
    pose_topic = Topic(dp, dds_topic(args.pose_topic), PoseStamped)
    pose_writer = DataWriter(
        dp,
        pose_topic,
        qos=qos(
            Policy.Reliability.BestEffort,
            Policy.Durability.Volatile,
            Policy.History.KeepLast(1),
            type_hash=POSE_STAMPED_HASH,
        ),
    )
    writers.append(pose_writer)

    # ros_discovery_info: which node owns which reader and writer (rmw's graph over DDS).
    info_topic = Topic(dp, "ros_discovery_info", ParticipantEntitiesInfo)
    info_writer = DataWriter(
        dp,
        info_topic,
        qos=Qos(
            Policy.Reliability.Reliable(duration(milliseconds=100)),
            Policy.Durability.TransientLocal,
            Policy.History.KeepLast(1),
            Policy.DataRepresentation(use_cdrv0_representation=True),
        ),
    )
    nodes = []
    if cmd_reader is not None:
        nodes.append(
            NodeEntitiesInfo(
                node_namespace="/",
                node_name="limo_base",
                reader_gid_seq=[gid_of(cmd_reader)],
                writer_gid_seq=[],
            )
        )
    nodes.append(
        NodeEntitiesInfo(
            node_namespace="/vrpn_mocap",
            node_name="vrpn_mocap_client_node",
            reader_gid_seq=[],
            # Not the ros_discovery_info writer: rmw lists only a node's own topics.
            writer_gid_seq=[gid_of(pose_writer)],
        )
    )
    info_writer.write(ParticipantEntitiesInfo(gid=gid_of(dp), node_entities_info_seq=nodes))

    stop = {"now": False}

    def on_signal(_sig, _frame):
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def say(line):
        print(line, flush=True)

    body = Body(x=sx, y=sy, yaw=syaw)
    say("ready")
    t0 = time.monotonic()
    sim_t = t0
    next_pose = t0
    matched = -1
    while not stop["now"] and time.monotonic() - t0 < args.duration:
        now = time.monotonic()
        # Commands: the latest wins, as a driver that applies each on arrival.
        if cmd_reader is not None:
            status = cmd_reader.get_subscription_matched_status()
            if status.current_count != matched:
                matched = status.current_count
                say(f"driver matched {matched}")
            for s in cmd_reader.take(N=100):
                if not isinstance(s, Twist):
                    continue
                v, w = s.linear.x, s.angular.z
                if not (math.isfinite(v) and math.isfinite(w)):
                    body.rejected += 1
                    continue
                body.cmd = (min(max(v, -args.v_max), args.v_max),
                            min(max(w, -args.omega_max), args.omega_max))
                body.cmd_at = now
                body.commands += 1
                body.last_command_speed = v
        # Physics up to now, in fixed steps.
        while sim_t + args.step <= now:
            sim_t += args.step
            target, omega = body.cmd
            if sim_t - body.cmd_at > args.command_timeout:
                if body.cmd != (0.0, 0.0) and body.commands > 0:
                    body.timed_out += 1
                target, omega = 0.0, 0.0
                body.cmd = (0.0, 0.0)
            dv = (target - body.v) / args.lag * args.step
            bound = args.accel_max * args.step
            body.v += min(max(dv, -bound), bound)
            if abs(body.v) < 1e-4 and target == 0.0:
                body.v = 0.0
            body.yaw += omega * args.step
            body.x += body.v * math.cos(body.yaw) * args.step
            body.y += body.v * math.sin(body.yaw) * args.step
            body.v_max = max(body.v_max, body.v)
        body.moved_from_start = max(body.moved_from_start, math.hypot(body.x - sx, body.y - sy))
        # Between runs: a robot that drove and now stands, told to stand, is carried back.
        standing = body.v == 0.0 and body.cmd == (0.0, 0.0) and body.moved_from_start > 0.5
        if standing:
            if body.standing_since is None:
                body.standing_since = now
            elif now - body.standing_since >= args.carry_back_after:
                body.x, body.y, body.yaw, body.v = sx, sy, syaw, 0.0
                body.moved_from_start = 0.0
                body.standing_since = None
                body.carried_back += 1
                say("carried back")
        else:
            body.standing_since = None
        # Motion capture: Motive's Y-up millimetres; the plane's yaw is a turn about mocap +Y.
        if now >= next_pose:
            next_pose += 1.0 / args.mocap_hz
            if next_pose < now:
                next_pose = now + 1.0 / args.mocap_hz
            unix = time.time()
            sec = int(unix)
            pose_writer.write(
                PoseStamped(
                    header=Header(
                        stamp=Time(sec=sec, nanosec=int((unix - sec) * 1e9)),
                        frame_id="world",
                    ),
                    pose=Pose(
                        position=Point(x=body.x * 1000.0, y=0.0, z=-body.y * 1000.0),
                        orientation=Quaternion(
                            x=0.0, y=math.sin(body.yaw / 2.0), z=0.0, w=math.cos(body.yaw / 2.0)
                        ),
                    ),
                )
            )
            body.poses += 1
        time.sleep(0.001)
    summary = {
        "commands": body.commands,
        "rejected_commands": body.rejected,
        "poses": body.poses,
        "v_max": round(body.v_max, 4),
        "x": round(body.x, 4),
        "y": round(body.y, 4),
        "v": body.v,
        "carried_back": body.carried_back,
        "timed_out": body.timed_out,
        "last_command_speed": body.last_command_speed,
    }
    say("summary " + json.dumps(summary))


if __name__ == "__main__":
    sys.exit(main())
