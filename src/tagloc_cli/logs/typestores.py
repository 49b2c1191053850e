"""The two default typestores (ROS1 noetic + tf2_msgs, ROS2 humble; both with the AprilTag
detection types) and type-name spelling.

Typestores are built once per process and shared: callers must not register types on them.
"""

from __future__ import annotations

import functools

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from tagloc_cli.errors import LogError

#: Formats whose messages are ROS1-serialized.
ROS1_FORMATS = frozenset({"ros1", "mcap-ros1"})
#: Formats whose messages are CDR-serialized (ROS2).
ROS2_FORMATS = frozenset({"ros2-sqlite3", "ros2-mcap", "mcap"})
WRITE_FORMATS = ROS1_FORMATS | ROS2_FORMATS

_TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms"

# The recorded-detection types (fusion.source_detections), field for field as their packages
# define them, for logs that carry no definitions (ROS2 sqlite3 bags) and for the writer.
_ARRAY_MSG = "std_msgs/Header header\n{pkg}/AprilTagDetection[] detections"
#: ROS1 apriltag_ros: a bundle lists several ids; the pose is the tag's in the camera frame.
ROS1_DETECTION_MSGS = {
    "apriltag_ros/msg/AprilTagDetection": (
        "int32[] id\nfloat64[] size\ngeometry_msgs/PoseWithCovarianceStamped pose"),
    "apriltag_ros/msg/AprilTagDetectionArray": _ARRAY_MSG.format(pkg="apriltag_ros"),
}
#: ROS2 apriltag_msgs (the ROS2 apriltag_ros node: corners, no pose) and Isaac ROS (both).
ROS2_DETECTION_MSGS = {
    "apriltag_msgs/msg/Point": "float64 x\nfloat64 y",
    "apriltag_msgs/msg/AprilTagDetection": (
        "string family\nint32 id\nint32 hamming\nfloat32 goodness\nfloat32 decision_margin\n"
        "apriltag_msgs/Point centre\napriltag_msgs/Point[4] corners\nfloat64[9] homography"),
    "apriltag_msgs/msg/AprilTagDetectionArray": _ARRAY_MSG.format(pkg="apriltag_msgs"),
    "isaac_ros_apriltag_interfaces/msg/AprilTagDetection": (
        "string family\nint32 id\ngeometry_msgs/Point center\ngeometry_msgs/Point[4] corners\n"
        "geometry_msgs/PoseWithCovarianceStamped pose"),
    "isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray": _ARRAY_MSG.format(
        pkg="isaac_ros_apriltag_interfaces"),
}
#: The detection-array types tagloc reads (the ``detections`` role).
DETECTION_ARRAY_TYPES = (
    "apriltag_ros/msg/AprilTagDetectionArray",
    "apriltag_msgs/msg/AprilTagDetectionArray",
    "isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray",
)


def _register(store: Typestore, msgs: dict[str, str]) -> None:
    types: dict[str, object] = {}
    for name, text in msgs.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)  # type: ignore[arg-type]


@functools.cache
def ros1_typestore() -> Typestore:
    """ROS1 noetic typestore with ``tf2_msgs/msg/TFMessage`` added (noetic's store lacks it)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(_TFMESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
    _register(store, ROS1_DETECTION_MSGS)
    return store


@functools.cache
def ros2_typestore() -> Typestore:
    """ROS2 humble typestore with the ROS2 AprilTag detection types (:data:`ROS2_DETECTION_MSGS`)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    _register(store, ROS2_DETECTION_MSGS)
    return store


def typestore_for(fmt: str) -> Typestore:
    """The default typestore of a format name (see :data:`WRITE_FORMATS`) or ``"ros1"/"ros2"``."""
    if fmt in ROS1_FORMATS:
        return ros1_typestore()
    if fmt in ROS2_FORMATS or fmt == "ros2":
        return ros2_typestore()
    raise LogError(f"unknown log format {fmt!r}; expected one of {sorted(WRITE_FORMATS)}")


def is_ros1_store(store: Typestore) -> bool:
    """True for a typestore whose ``std_msgs/msg/Header`` has ``seq`` (ROS1 layout)."""
    fields = store.fielddefs.get("std_msgs/msg/Header")
    return fields is not None and any(name == "seq" for name, _ in fields[1])


def ros2_name(msgtype: str) -> str:
    """ROS1 spelling ``sensor_msgs/LaserScan`` or ROS2 spelling -> ``sensor_msgs/msg/LaserScan``."""
    parts = msgtype.strip("/").split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


def ros1_name(msgtype: str) -> str:
    """``sensor_msgs/msg/LaserScan`` or ``sensor_msgs/LaserScan`` -> ``sensor_msgs/LaserScan``."""
    parts = msgtype.strip("/").split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return "/".join(parts)
