"""Recorded detection arrays read straight from their bytes (the :mod:`.fastmsg` idea for the
detections role): ROS1 ``apriltag_ros/AprilTagDetectionArray`` and CDR (ROS2)
``apriltag_msgs/msg/AprilTagDetectionArray``.

PERF: rosbags' generic deserializer builds a header, a nested PoseWithCovarianceStamped and its
arrays per tag (about 60 us a message here); a fused replay from a detections topic reads every
message twice (ahead, for the batched tag fixes, and in the events pass). This parser reads the
fixed layout with ``struct`` into the same :class:`~tagloc_cli.logs.events.DetectionsEvent` as
``events.detections_event``; a message that does not fit the layout exactly returns None and goes
through rosbags (tests check both give the same events). Only logs whose definitions are the
standard ones use it (``fastmsg.standard_layout``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from tagloc_cli.logs import events as ev

ROS1_DETECTIONS_TYPE = "apriltag_ros/msg/AprilTagDetectionArray"
DETECTION_NAMES = (ROS1_DETECTIONS_TYPE, "apriltag_ros/msg/AprilTagDetection", "std_msgs/msg/Header",
                   "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseWithCovariance",
                   "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion")
CDR_DETECTIONS_TYPE = "apriltag_msgs/msg/AprilTagDetectionArray"
CDR_DETECTION_NAMES = (CDR_DETECTIONS_TYPE, "apriltag_msgs/msg/AprilTagDetection", "apriltag_msgs/msg/Point",
                       "std_msgs/msg/Header", "builtin_interfaces/msg/Time")

# (stamp_ns, the event) as the reader's fast path takes it
Fields = tuple[int, ev.DetectionsEvent]
_ERRORS = (struct.error, ValueError, UnicodeDecodeError, IndexError)
_U32 = struct.Struct("<I")
_HEAD = struct.Struct("<4xiII")  # seq (skipped), stamp sec, nsec, frame_id length
_POSE = struct.Struct("<7d")
_MSGTYPE = ev.ros2_name(ROS1_DETECTIONS_TYPE)


def ros1_detections_parser(topic: str) -> Callable[[Any], Fields | None]:
    """A parser of ``topic``'s ROS1 apriltag_ros detection arrays (None: not the standard layout)."""
    names: dict[bytes, str] = {}
    nan = math.nan

    def name(b: bytes) -> str:
        s = names.get(b)
        if s is None:
            s = names[b] = ev.frame(b.decode())
        return s

    def parse(raw: Any) -> Fields | None:
        try:
            sec, nsec, n = _HEAD.unpack_from(raw, 0)
            p = 16 + n
            fid = name(bytes(raw[16:p]))
            (count,) = _U32.unpack_from(raw, p)
            p += 4
            tags = []
            for _ in range(count):
                (n,) = _U32.unpack_from(raw, p)
                ids = struct.unpack_from(f"<{n}i", raw, p + 4)
                p += 4 + 4 * n
                (n,) = _U32.unpack_from(raw, p)
                sizes = struct.unpack_from(f"<{n}d", raw, p + 4)
                p += 4 + 8 * n
                (n,) = _U32.unpack_from(raw, p + 12)  # the pose's own header: seq, stamp, frame_id
                p += 16 + n
                tx, ty, tz, qx, qy, qz, qw = _POSE.unpack_from(raw, p)
                cov = np.frombuffer(raw, dtype="<f8", count=36, offset=p + 56).reshape(6, 6).astype(np.float64)
                p += 56 + 288
                m = ev.se3_scalar(tx, ty, tz, qx, qy, qz, qw)  # (the 4x4 only: no planar pose)
                tags.append(ev.RecordedTag(ids[0] if ids else -1, "", None, nan, -1,
                                           sizes[0] if sizes else nan, m, cov,
                                           tuple(ids) if len(ids) != 1 else ()))
        except _ERRORS:
            return None
        if p != len(raw):
            return None
        stamp = sec * 1_000_000_000 + nsec
        return stamp, ev.DetectionsEvent(stamp, topic, fid, _MSGTYPE, tuple(tags))

    return parse


def cdr_detections_parser(topic: str) -> Callable[[Any], Fields | None]:
    """A parser of ``topic``'s CDR apriltag_msgs detection arrays (None: not the standard layout).

    CDR aligns each primitive to its size, counted from the payload (after the 4-byte
    encapsulation header); the corners are the 8 float64 after the centre's 2."""
    names: dict[bytes, str] = {}
    nan = math.nan
    formats = {e: (struct.Struct(e + "I"), struct.Struct(e + "iI"), struct.Struct(e + "iiff"),
                   struct.Struct(e + "10d")) for e in "<>"}
    msgtype = ev.ros2_name(CDR_DETECTIONS_TYPE)

    def name(b: bytes, strip: bool) -> str:
        s = names.get(b)
        if s is None:
            s = names[b] = ev.frame(b.decode()) if strip else b.decode()
        return s

    def parse(raw: Any) -> Fields | None:
        try:
            e = "<" if raw[1] == 1 else ">"
            u32, stamp_s, four, ten = formats[e]
            sec, nsec = stamp_s.unpack_from(raw, 4)
            (n,) = u32.unpack_from(raw, 12)
            p = 16 + n
            fid = name(bytes(raw[16:p - 1]), True) if n else ""
            p += -(p - 4) % 4
            (count,) = u32.unpack_from(raw, p)
            p += 4
            tags = []
            for _ in range(count):
                p += -(p - 4) % 4
                (n,) = u32.unpack_from(raw, p)
                fam = name(bytes(raw[p + 4:p + 3 + n]), False) if n else ""
                p += 4 + n
                p += -(p - 4) % 4
                tid, hamming, _goodness, margin = four.unpack_from(raw, p)
                p += 16
                p += -(p - 4) % 8
                pts = ten.unpack_from(raw, p)  # centre x, y, then the 4 corners' x, y
                p += 80 + 72  # and the homography's 9
                corners = np.array(pts[2:], dtype=np.float64).reshape(4, 2)
                tags.append(ev.RecordedTag(tid, fam, corners, float(margin), hamming, nan, None, None))
        except _ERRORS:
            return None
        if not p <= len(raw) <= p + 7:
            return None
        stamp = sec * 1_000_000_000 + nsec
        return stamp, ev.DetectionsEvent(stamp, topic, fid, msgtype, tuple(tags))

    return parse


def detections_parser(topic: str, msgtype: str, encoding: str) -> Callable[[Any], Fields | None] | None:
    """The fast parser of a detections topic's type and encoding; None: rosbags for it."""
    if encoding == "ros1" and msgtype == ROS1_DETECTIONS_TYPE:
        return ros1_detections_parser(topic)
    if encoding == "cdr" and msgtype == CDR_DETECTIONS_TYPE:
        return cdr_detections_parser(topic)
    return None


def layout_names(msgtype: str) -> tuple[str, ...]:
    return DETECTION_NAMES if msgtype == ROS1_DETECTIONS_TYPE else CDR_DETECTION_NAMES


def freeze_fields(fields: Fields | None) -> None:
    """A parsed message's arrays (its tags' corners, poses, covariances) set read-only: the
    reader's passes share what a kept topic parsed to, and a pass writing into one would change
    the next pass's."""
    if fields is None:
        return
    for t in fields[1].tags:
        for a in (t.corners_px, t.T_cam_tag, t.cov):
            if a is not None:
                a.setflags(write=False)


def event_from_fields(topic: str, stamp: int, fields: Fields) -> ev.DetectionsEvent:
    """The reader's fast-path event builder: the parsed event, at the reader's stamp (the record
    time when the header's is 0)."""
    e = fields[1]
    return e if e.stamp_ns == stamp else ev.DetectionsEvent(stamp, e.topic, e.frame_id, e.msgtype, e.tags)
