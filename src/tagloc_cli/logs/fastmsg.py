"""TF messages and Odometry read straight from serialized bytes (ROS1 or CDR), without rosbags'
deserializer: the replay's other two hot message types after LaserScan (:mod:`.fastscan`).

PERF: a real log holds one TF and one Odometry message per odometry tick (20-50 Hz), several per
scan; rosbags' generic deserializer builds nested message objects for each (tens of us). These
parsers read the fixed layout with ``struct`` and return plain values; any message that does not
fit the standard layout exactly returns None and goes through rosbags (tests check both give the
same events). Only logs whose typestore has the standard definitions use them
(:func:`standard_layout`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, cast

from rosbags.typesys.store import Typestore

from tagloc_cli.logs import std_layouts

# (stamp_ns, parent, child, tx, ty, tz, qx, qy, qz, qw); frames as in the message ('/' kept)
TfRow = tuple[int, str, str, float, float, float, float, float, float, float]
# (stamp_ns, frame_id, child_frame_id, the 85 float64 of pose, covariance, twist, covariance)
OdomFields = tuple[int, str, str, tuple[float, ...]]

TF_NAMES = ("tf2_msgs/msg/TFMessage", "geometry_msgs/msg/TransformStamped", "std_msgs/msg/Header",
            "builtin_interfaces/msg/Time", "geometry_msgs/msg/Transform", "geometry_msgs/msg/Vector3",
            "geometry_msgs/msg/Quaternion")
ODOM_NAMES = ("nav_msgs/msg/Odometry", "std_msgs/msg/Header", "builtin_interfaces/msg/Time",
              "geometry_msgs/msg/PoseWithCovariance", "geometry_msgs/msg/TwistWithCovariance",
              "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
              "geometry_msgs/msg/Twist", "geometry_msgs/msg/Vector3")


def standard_layout(store: Typestore, encoding: str, names: tuple[str, ...]) -> bool:
    """True when every type of ``names`` has the default typestore's field layout in ``store``."""
    if encoding not in ("ros1", "cdr"):
        return False
    # PERF: the default typestores' layouts of these few types, not the typestores themselves
    # (building ROS1 noetic's costs ~0.1 s per process: std_layouts)
    default = std_layouts.ROS1 if encoding == "ros1" else std_layouts.CDR
    return all(n in store.fielddefs and n in default and store.fielddefs[n][1] == default[n] for n in names)


_ERRORS = (struct.error, ValueError, UnicodeDecodeError, IndexError)


def _strings() -> Callable[[bytes], str]:
    """A decoder of frame names that remembers the few a log uses."""
    names: dict[bytes, str] = {}

    def name(b: bytes) -> str:
        s = names.get(b)
        if s is None:
            s = names[b] = b.decode()
        return s

    return name


def _cdr_child(raw: Any, p: int, u32: struct.Struct, name: Callable[[bytes], str]) -> tuple[str, int]:
    """After a CDR header's frame_id ending at ``p``: the next string (a child_frame_id) and the
    offset of the 8-aligned float64 block after it (offsets from the buffer start; CDR aligns from
    the payload's, 4)."""
    p += -(p - 4) % 4
    (n,) = u32.unpack_from(raw, p)
    p += 4
    child = name(bytes(raw[p:p + n - 1])) if n else ""
    p += n
    p += -(p - 4) % 8
    return child, p


def tf_parser(encoding: str) -> Callable[[Any], list[TfRow] | None]:
    """A parser of tf2_msgs/TFMessage bytes into :data:`TfRow` s (None: not the standard layout)."""
    name = _strings()
    if encoding == "ros1":
        u32, head, seven = struct.Struct("<I"), struct.Struct("<4xiII"), struct.Struct("<7d")

        def parse_ros1(raw: Any) -> list[TfRow] | None:
            try:
                (count,) = u32.unpack_from(raw, 0)
                p, out = 4, []
                for _ in range(count):
                    sec, nsec, n = head.unpack_from(raw, p)
                    p += 16
                    parent = name(bytes(raw[p:p + n]))
                    p += n
                    (n,) = u32.unpack_from(raw, p)
                    p += 4
                    child = name(bytes(raw[p:p + n]))
                    p += n
                    out.append(cast(TfRow, (sec * 1_000_000_000 + nsec, parent, child, *seven.unpack_from(raw, p))))
                    p += 56
            except _ERRORS:
                return None
            return out if p == len(raw) else None

        return parse_ros1

    def parse_cdr(raw: Any) -> list[TfRow] | None:
        try:
            e = "<" if raw[1] == 1 else ">"
            u32, head, seven = _CDR[e]
            (count,) = u32.unpack_from(raw, 4)
            p, out = 8, []  # offsets from the buffer start; CDR aligns from the payload's (4)
            for _ in range(count):
                p += -(p - 4) % 4
                sec, nsec, n = head.unpack_from(raw, p)
                p += 12
                parent = name(bytes(raw[p:p + n - 1])) if n else ""
                child, p = _cdr_child(raw, p + n, u32, name)
                out.append(cast(TfRow, (sec * 1_000_000_000 + nsec, parent, child, *seven.unpack_from(raw, p))))
                p += 56
        except _ERRORS:
            return None
        return out if p <= len(raw) <= p + 7 else None

    return parse_cdr


_CDR = {e: (struct.Struct(e + "I"), struct.Struct(e + "iII"), struct.Struct(e + "7d")) for e in "<>"}
_ODOM_ROS1 = struct.Struct("<85d")
_ODOM_CDR = {e: struct.Struct(e + "85d") for e in "<>"}


def odom_parser(encoding: str) -> Callable[[Any], OdomFields | None]:
    """A parser of nav_msgs/Odometry bytes into :data:`OdomFields` (None: not the standard layout)."""
    name = _strings()
    if encoding == "ros1":
        u32, head = struct.Struct("<I"), struct.Struct("<4xiII")

        def parse_ros1(raw: Any) -> OdomFields | None:
            try:
                sec, nsec, n = head.unpack_from(raw, 0)
                p = 16 + n
                fid = name(bytes(raw[16:p]))
                (n,) = u32.unpack_from(raw, p)
                p += 4
                child = name(bytes(raw[p:p + n]))
                p += n
                vals = _ODOM_ROS1.unpack_from(raw, p)
            except _ERRORS:
                return None
            return (sec * 1_000_000_000 + nsec, fid, child, vals) if p + 680 == len(raw) else None

        return parse_ros1

    def parse_cdr(raw: Any) -> OdomFields | None:
        try:
            e = "<" if raw[1] == 1 else ">"
            u32, head, _seven = _CDR[e]
            sec, nsec, n = head.unpack_from(raw, 4)
            p = 16
            fid = name(bytes(raw[p:p + n - 1])) if n else ""
            child, p = _cdr_child(raw, p + n, u32, name)
            vals = _ODOM_CDR[e].unpack_from(raw, p)
        except _ERRORS:
            return None
        p += 680
        return (sec * 1_000_000_000 + nsec, fid, child, vals) if p <= len(raw) <= p + 7 else None

    return parse_cdr
