"""Writes a feed (the rows `ros2_publisher.py` publishes) as a rosbag2-style MCAP file, with an
independent writer: the `mcap` package for the file, Cyclone DDS's Python IDL layer for the
CDR of each message (relocd's reader shares neither).

Usage: ros2_bag_writer.py FEED_CSV OUT_MCAP [--odometry /odom] [--left T] [--right T]
       [--compression zstd|lz4|none] [--image-every N]
       [--odometry-schema NAME] [--image-schema NAME]

Channels use message encoding `cdr` and schemas named as rosbag2 names them
(`nav_msgs/msg/Odometry`, `sensor_msgs/msg/Image`, encoding `ros2msg`); log and publish
times are the message stamps. --image-every N keeps the images of every N-th row only (a
slower camera, a smaller file). --odometry-schema and --image-schema register other schema
names (a tool that writes ROS 1 style `nav_msgs/Odometry`, as a test of relocd's refusal). As with the live publisher, a row with odometry 0 has only its
images (the VIO lost track).
"""
import argparse
import os
import sys

from mcap.writer import CompressionType, Writer

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ros2_publisher import image, odometry, read_feed, stereo_pixels  # noqa: E402

# The message definitions as rosbag2 stores them (the top type, then each nested type).
SEP = "\n" + "=" * 80 + "\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
ODOMETRY_DEF = SEP.join([
    "std_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist",
    HEADER,
    TIME,
    "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance",
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z",
    "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance",
    "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
])
IMAGE_DEF = SEP.join([
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
    "uint8 is_bigendian\nuint32 step\nuint8[] data",
    HEADER,
    TIME,
])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("feed")
    ap.add_argument("out")
    ap.add_argument("--odometry", default="/odom")
    ap.add_argument("--left", default="/stereo/left/image_raw")
    ap.add_argument("--right", default="/stereo/right/image_raw")
    ap.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    ap.add_argument("--image-every", type=int, default=1)
    ap.add_argument("--odometry-schema", default="nav_msgs/msg/Odometry")
    ap.add_argument("--image-schema", default="sensor_msgs/msg/Image")
    a = ap.parse_args()
    compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                   "none": CompressionType.NONE}[a.compression]
    rows = read_feed(a.feed)
    with open(a.out, "wb") as f:
        w = Writer(f, compression=compression)
        w.start(profile="ros2", library="relocd ros2_bag_writer.py (python mcap)")
        odo_schema = w.register_schema(a.odometry_schema, "ros2msg", ODOMETRY_DEF.encode())
        img_schema = w.register_schema(a.image_schema, "ros2msg", IMAGE_DEF.encode())
        odo_ch = w.register_channel(a.odometry, "cdr", odo_schema)
        left_ch = w.register_channel(a.left, "cdr", img_schema)
        right_ch = w.register_channel(a.right, "cdr", img_schema)
        for seq, (nums, left, right, is_black) in enumerate(rows):
            t_ns = nums[0]
            if nums[1]:
                w.add_message(odo_ch, log_time=t_ns, publish_time=t_ns, sequence=seq,
                              data=odometry(t_ns, nums).serialize())
            if seq % a.image_every:
                continue
            l_px, r_px = stereo_pixels(left, right, is_black)
            w.add_message(left_ch, log_time=t_ns, publish_time=t_ns, sequence=seq,
                          data=image(t_ns, l_px).serialize())
            w.add_message(right_ch, log_time=t_ns, publish_time=t_ns, sequence=seq,
                          data=image(t_ns, r_px).serialize())
        w.finish()
    print(f"ros2_bag_writer: {len(rows)} frames into {a.out}", flush=True)


if __name__ == "__main__":
    main()
