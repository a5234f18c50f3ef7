"""A ROS 2 VIO and stereo camera stand-in built on Eclipse Cyclone DDS (independent of relocd's
RustDDS-based bridge).

Usage: ros2_publisher.py FEED_CSV --published OUT_CSV [--odometry /odom] [--left T] [--right T]
       [--rate 1.0] [--match-timeout-s 30] [--bad]

Publishes, with ROS 2 type names on `rt/` topics, one nav_msgs/Odometry and one stereo pair of
sensor_msgs/Image (mono8) per FEED_CSV row, paced on the rows' stamps (times RATE). A row with
odometry 0 publishes only its images: the VIO has lost track, as a ROS VIO that stops
publishing while it re-initialises. Rows: t_ns, odometry (0/1), position x y z (m, world),
orientation x y z w (world from child frame), linear velocity x y z (m/s, child frame),
left PNG, right PNG, black (0/1: a blocked camera, black images).

Publishing starts once the bridge's three readers have matched (or --match-timeout-s runs
out, an error). OUT_CSV gets one line per row: index, wall-clock ns (UNIX epoch) of its
publication. --bad first publishes one of each malformed input the bridge must drop and count
(an unknown encoding, a left/right size mismatch, odometry out of order), then the feed.

The DDS configuration comes from CYCLONEDDS_URI; the caller sets it (the SITL replay confines
it to loopback unicast: lo, AllowMulticast false, Peer 127.0.0.1).
"""
import argparse
import csv
import sys
import time
from dataclasses import dataclass

import numpy as np
from PIL import Image as PILImage
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


# 1 cm and 0.5 deg standard deviations on the diagonal, as a tracking stereo VIO reports.
POSE_COVARIANCE = [0.0] * 36
for i, v in enumerate([1e-4, 1e-4, 1e-4, 7.6e-5, 7.6e-5, 7.6e-5]):
    POSE_COVARIANCE[7 * i] = v


def stamp(t_ns):
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def odometry(t_ns, row):
    p, q, v = row[2:5], row[5:9], row[9:12]
    return Odometry(
        header=Header(stamp=stamp(t_ns), frame_id="odom"),
        child_frame_id="imu",
        pose=PoseWithCovariance(
            pose=Pose(position=Point(*p), orientation=Quaternion(*q)),
            covariance=POSE_COVARIANCE,
        ),
        twist=TwistWithCovariance(
            twist=Twist(linear=Vector3(*v), angular=Vector3(0.0, 0.0, 0.0)),
            covariance=[0.0] * 36,
        ),
    )


def image(t_ns, pixels, encoding="mono8"):
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    return Image(
        header=Header(stamp=stamp(t_ns), frame_id="camera"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * channels,
        data=pixels.tobytes(),
    )


def read_feed(path):
    """The feed's rows: ([t_ns, odometry, 10 pose and velocity numbers], left, right, black)."""
    rows = []
    with open(path) as f:
        for r in csv.reader(f):
            if not r or r[0].startswith("#"):
                continue
            nums = [int(r[0]), int(r[1])] + [float(x) for x in r[2:12]]
            rows.append((nums, r[12], r[13], r[14] == "1"))
    return rows


def stereo_pixels(left, right, black):
    """A row's mono8 images: its PNGs, or black images of their size (a blocked camera)."""
    l_px = np.asarray(PILImage.open(left).convert("L"))
    if black:
        return np.zeros_like(l_px), np.zeros_like(l_px)
    return l_px, np.asarray(PILImage.open(right).convert("L"))


def wait_matched(writers, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(len(w.get_matched_subscriptions()) > 0 for w in writers):
            return
        time.sleep(0.05)
    names = [w.topic.name for w in writers if not w.get_matched_subscriptions()]
    sys.exit(f"ros2_publisher: no reader matched {names} within {timeout_s} s")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("feed")
    ap.add_argument("--published", required=True)
    ap.add_argument("--odometry", default="/odom")
    ap.add_argument("--left", default="/stereo/left/image_raw")
    ap.add_argument("--right", default="/stereo/right/image_raw")
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--match-timeout-s", type=float, default=30.0)
    ap.add_argument("--bad", action="store_true")
    a = ap.parse_args()

    rows = read_feed(a.feed)

    dp = DomainParticipant(a.domain)
    # Sensor-data QoS for the images (best effort, as camera drivers publish); the odometry
    # reliable, as VIO nodes publish it. Both keep a short history.
    sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(4))
    reliable = Qos(Policy.Reliability.Reliable(1_000_000_000), Policy.History.KeepLast(50))
    topic = lambda name, ty: Topic(dp, "rt/" + name.lstrip("/"), ty)
    odo_w = DataWriter(dp, topic(a.odometry, Odometry), qos=reliable)
    left_w = DataWriter(dp, topic(a.left, Image), qos=sensor)
    right_w = DataWriter(dp, topic(a.right, Image), qos=sensor)
    wait_matched([odo_w, left_w, right_w], a.match_timeout_s)
    # Matching is seen on this side first; give the bridge's side a moment to finish (a
    # best-effort sample sent before the reader has matched this writer is lost).
    time.sleep(1.0)
    print("ros2_publisher: readers matched, publishing", flush=True)

    first = rows[0][0][0]
    if a.bad:
        t = first - 10_000_000
        w = PILImage.open(rows[0][1]).size[0]
        left_w.write(image(t, np.zeros((4, 4, 2), np.uint8), encoding="mono16"))
        left_w.write(image(t + 1, np.zeros((8, w), np.uint8)))
        right_w.write(image(t + 1, np.zeros((9, w), np.uint8)))
        odo_w.write(odometry(t - 1_000_000, rows[0][0]))
        odo_w.write(odometry(t - 2_000_000, rows[0][0]))
        time.sleep(0.5)

    start = time.monotonic()
    with open(a.published, "w") as out:
        for i, (nums, left, right, is_black) in enumerate(rows):
            t_ns = nums[0]
            due = start + (t_ns - first) * 1e-9 / a.rate
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            l_px, r_px = stereo_pixels(left, right, is_black)
            wall_ns = time.time_ns()
            if nums[1]:
                odo_w.write(odometry(t_ns, nums))
            left_w.write(image(t_ns, l_px))
            right_w.write(image(t_ns, r_px))
            out.write(f"{i},{wall_ns}\n")
    # Let the last samples leave before the participant goes.
    time.sleep(0.5)
    print(f"ros2_publisher: published {len(rows)} frames", flush=True)


if __name__ == "__main__":
    main()
