"""Recorded detection arrays read straight from their bytes (the :mod:`.fastmsg` idea for the
detections role): ROS1 ``apriltag_ros/AprilTagDetectionArray`` and CDR (ROS2)
``apriltag_msgs/msg/AprilTagDetectionArray``.

PERF: rosbags' generic deserializer builds a header, a nested PoseWithCovarianceStamped and its
arrays per tag (about 60 us a message here); a fused replay from a detections topic reads every
message twice (ahead, for the batched tag fixes, and in the events pass). This parser reads the
fixed layout with ``struct`` into the same :class:`~tagloc_cli.logs.events.DetectionsEvent` as
``events.detections_event``; a message that does not fit the layout exactly returns None and goes
through rosbags (tests check both give the same events). Only logs whose definitions are the
standard ones use it (``fastmsg.standard_layout``). A ROS1 topic the TF pass kept is parsed at once
(:func:`ros1_detections_batch_parser`: the same fields, its tags' matrices in one numpy call).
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
    walk = _ros1_walker()

    def parse(raw: Any) -> Fields | None:
        found = walk(raw)
        if found is None:
            return None
        stamp, fid, walked = found
        tags = tuple(_ros1_tag(ids, sizes, ev.se3_scalar(*pose),  # (the 4x4 only: no planar pose)
                               np.frombuffer(raw, dtype="<f8", count=36, offset=at).reshape(6, 6)
                               .astype(np.float64))
                     for ids, sizes, pose, at in walked)
        return stamp, ev.DetectionsEvent(stamp, topic, fid, _MSGTYPE, tags)

    return parse


def ros1_detections_batch_parser(topic: str) -> Callable[[list[Any]], list[Fields | None]]:
    """:func:`ros1_detections_parser` of many messages at once (a topic the TF pass kept): the same
    fields for each message (None where it gives None).

    PERF: a tag's 4x4 and covariance are most of a message's parse (~10 us a tag: ``se3_scalar``'s
    Python floats and a ``frombuffer`` each); here every tag's are made in two numpy calls
    (``events.tf_matrices_of``: se3_scalar's bits, tests compare both; the covariances' bytes
    joined and read at once), then copied out one array per tag as before."""
    walk = _ros1_walker()

    def parse_many(raws: list[Any]) -> list[Fields | None]:
        walked = [walk(raw) for raw in raws]
        rows = [pose for w in walked if w is not None for _ids, _sizes, pose, _at in w[2]]
        if not rows:
            mats, covs = np.zeros((0, 4, 4)), np.zeros((0, 6, 6))
        else:
            mats = ev.tf_matrices_of(np.array(rows, dtype=np.float64))
            # every tag's 288 covariance bytes joined, read once (native order: no copy on
            # little-endian machines; the tags' own copies are made below)
            covs = np.frombuffer(b"".join([raw[a:a + 288] for raw, w in zip(raws, walked, strict=True)
                                           if w is not None for _ids, _sizes, _pose, a in w[2]]),
                                 dtype="<f8").astype(np.float64, copy=False).reshape(-1, 6, 6)
        out: list[Fields | None] = []
        k = 0
        for w in walked:
            if w is None:
                out.append(None)
                continue
            stamp, fid, tags = w
            made = []
            for ids, sizes, _pose, _at in tags:
                made.append(_ros1_tag(ids, sizes, mats[k].copy(), covs[k].copy()))
                k += 1
            out.append((stamp, ev.DetectionsEvent(stamp, topic, fid, _MSGTYPE, tuple(made))))
        return out

    return parse_many


def _ros1_tag(ids: tuple[int, ...], sizes: tuple[float, ...], T_cam_tag: np.ndarray,
              cov: np.ndarray) -> ev.RecordedTag:
    """The RecordedTag of one ROS1 apriltag_ros detection (both parsers build theirs here): the
    first id (-1: none) and size (NaN: none), no corners, family or decision margin; a bundle's
    ids kept whole (a single tag's: empty, as ``events.detections_event``)."""
    return ev.RecordedTag(ids[0] if ids else -1, "", None, math.nan, -1, sizes[0] if sizes else math.nan,
                          T_cam_tag, cov, tuple(ids) if len(ids) != 1 else ())


# per tag: (ids, sizes, (tx, ty, tz, qx, qy, qz, qw), the covariance's byte offset)
_Walked = tuple[int, str, list[tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...], int]]]


def _ros1_walker() -> Callable[[Any], _Walked | None]:
    """The layout walk of a ROS1 apriltag_ros detection array: its stamp, frame and every tag's
    fields and offsets, read with ``struct`` (None: not the standard layout, or a tag whose
    orientation se3_scalar refuses: a quaternion of zero length that is not all zero)."""
    names: dict[bytes, str] = {}

    def name(b: bytes) -> str:
        s = names.get(b)
        if s is None:
            s = names[b] = ev.frame(b.decode())
        return s

    def walk(raw: Any) -> _Walked | None:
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
                pose = _POSE.unpack_from(raw, p)
                qx, qy, qz, qw = pose[3:]
                if (qx or qy or qz or qw) and ((qx * qx + qy * qy) + qz * qz) + qw * qw == 0.0:
                    return None  # se3_scalar's "zero-length quaternion"
                tags.append((ids, sizes, pose, p + 56))
                p += 56 + 288
        except _ERRORS:
            return None
        if p != len(raw):
            return None
        return sec * 1_000_000_000 + nsec, fid, tags

    return walk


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


# (encoding, msgtype) -> (the message parser's maker, the batch parser's maker or None): the one
# dispatch both makers below read
_PARSERS: dict[tuple[str, str], tuple[Callable[[str], Callable[[Any], Fields | None]],
                                      Callable[[str], Callable[[list[Any]], list[Fields | None]]] | None]] = {
    ("ros1", ROS1_DETECTIONS_TYPE): (ros1_detections_parser, ros1_detections_batch_parser),
    ("cdr", CDR_DETECTIONS_TYPE): (cdr_detections_parser, None),  # CDR: its corners need no 4x4
}


def detections_parser(topic: str, msgtype: str, encoding: str) -> Callable[[Any], Fields | None] | None:
    """The fast parser of a detections topic's type and encoding; None: rosbags for it."""
    makers = _PARSERS.get((encoding, msgtype))
    return None if makers is None else makers[0](topic)


def detections_batch_parser(topic: str, msgtype: str, encoding: str
                            ) -> Callable[[list[Any]], list[Fields | None]] | None:
    """The batch parser of a kept detections topic (:func:`ros1_detections_batch_parser`); None:
    its messages are parsed one by one."""
    makers = _PARSERS.get((encoding, msgtype))
    return None if makers is None or makers[1] is None else makers[1](topic)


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
