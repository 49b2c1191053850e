"""Typed events the log reader yields, and their construction from rosbags messages.

Every event has ``stamp_ns`` (the header stamp, int ns), ``topic`` and ``frame_id`` (leading
``/`` removed, as tf2 does). Arrays are float64 numpy arrays; events are frozen.

LaserScan ranges follow REP-117: NaN, -inf and values below ``range_min`` become NaN
(invalid reading); +inf and values above ``range_max`` become +inf (no return within range),
unless ``range_max`` is not above ``range_min`` (0 or NaN from a faulty driver): then no reading
is taken for a no-return.
Drivers that report "no return" as exactly ``range_max`` keep that value: it cannot be told
apart from a real reading at the maximum range, so consumers treat ``>= range_max_m`` as
max-range (as nav2's AMCL does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs import images
from tagloc_cli.logs.fastmsg import OdomFields, TfRow
from tagloc_cli.logs.typestores import ros2_name

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

__all__ = [
    "CameraInfoEvent",
    "DetectionsEvent",
    "Event",
    "GroundTruthEvent",
    "ImageEvent",
    "OdomEvent",
    "ScanEvent",
    "TfEvent",
]


def _ro(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class ScanEvent:
    stamp_ns: int
    topic: str
    frame_id: str
    angles_rad: F64
    ranges_m: F64
    range_min_m: float
    range_max_m: float
    angle_min_rad: float
    angle_increment_rad: float
    # sensor_msgs/LaserScan: the time between two beams (beam i at stamp + i * time_increment, the
    # header stamp being the first beam's) and between two scans; 0 when the driver does not say.
    time_increment_s: float = 0.0
    scan_time_s: float = 0.0
    # as the message says (the last beam's angle); NaN when not read. Only checked (replay warns
    # when it disagrees with angle_min + (n-1) * increment), never used for the beams' angles.
    angle_max_rad: float = math.nan


def angle_max_problem(scan: ScanEvent) -> str | None:
    """Why ``scan``'s angle_max disagrees with angle_min + (n-1) * angle_increment (ROS: the
    last beam's angle) by more than one increment, or None. One increment off is not said:
    some drivers write angle_min + n * increment, harmless as tagloc never uses angle_max."""
    n = len(scan.ranges_m)
    inc = scan.angle_increment_rad
    last = scan.angle_min_rad + (n - 1) * inc
    # (float32 fields: a relative slack on the one-increment tolerance)
    if not math.isfinite(scan.angle_max_rad) or n < 2 or abs(last - scan.angle_max_rad) <= 1.001 * abs(inc) + 1e-6:
        return None
    return (f"scans on {scan.topic!r}: angle_min {math.degrees(scan.angle_min_rad):.1f} deg + ({n} - 1) x "
            f"angle_increment {math.degrees(inc):.4g} deg = {math.degrees(last):.1f} deg, but angle_max says "
            f"{math.degrees(scan.angle_max_rad):.1f} deg; the beams were placed from angle_min and "
            "angle_increment (a wrong increment misplaces them all: check the driver)")


@dataclass(frozen=True, slots=True)
class OdomEvent:
    stamp_ns: int
    topic: str
    frame_id: str
    child_frame_id: str
    pose: F64  # (3,) [x, y, yaw] of child in frame_id
    pose_se3: F64  # (4, 4)
    twist: F64  # (3,) [vx, vy, wz] in child frame
    pose_cov: F64  # (6, 6)


@dataclass(frozen=True, slots=True)
class GroundTruthEvent:
    stamp_ns: int
    topic: str
    frame_id: str
    child_frame_id: str  # "" when the message type has none (PoseStamped)
    pose: F64
    pose_se3: F64


@dataclass(frozen=True, slots=True)
class ImageEvent:
    """An image kept encoded; ``gray()`` / ``bgr()`` decode on every call (nothing cached)."""

    stamp_ns: int
    topic: str
    frame_id: str
    encoding: str  # raw: "mono8", "bgr8", ...; compressed: "jpeg" or "png"
    width: int  # 0 for a compressed image (unknown until decoded)
    height: int
    compressed: bool
    data: U8 = field(repr=False)
    step: int = 0
    is_bigendian: bool = False

    def _where(self) -> str:
        return f"image on {self.topic!r} at stamp {self.stamp_ns} ns"

    def gray(self) -> U8:
        """uint8 (H, W)."""
        return self._decode(color=False)

    def bgr(self) -> U8:
        """uint8 (H, W, 3)."""
        return self._decode(color=True)

    def _decode(self, color: bool) -> U8:
        if self.compressed:
            return images.decode_compressed(self.data, color, self._where())
        raw = images.raw_bgr if color else images.raw_gray
        return raw(self.data, self.encoding, self.width, self.height, self.step, self.is_bigendian,
                   self._where())

    def raw(self) -> NDArray[np.generic]:
        """Raw images only: pixels in their own dtype (uint16 for mono16), padding removed."""
        if self.compressed:
            raise LogError(f"{self._where()}: raw() needs a raw Image, this one is {self.encoding}")
        return images.raw_array(
            self.data,
            self.encoding,
            self.width,
            self.height,
            self.step,
            self.is_bigendian,
            self._where(),
        )


@dataclass(frozen=True, slots=True)
class CameraInfoEvent:
    stamp_ns: int
    topic: str
    frame_id: str
    width: int
    height: int
    K: F64  # (3, 3)
    D: F64  # (k,)
    distortion_model: str
    P: F64  # (3, 4)


@dataclass(frozen=True, slots=True)
class TfEvent:
    stamp_ns: int  # the latest stamp among the transforms
    topic: str
    frame_id: str  # parent of the first transform
    static: bool
    transforms: list[tuple[int, str, str, F64]]  # (stamp_ns, parent, child, T_parent_child)


@dataclass(frozen=True, slots=True)
class RecordedTag:
    """One tag of a recorded detection message, whichever of the three types it came from.

    ``corners_px`` (4, 2) in the official order and pixel convention (the detector's own, as
    apriltag_ros publishes them), None when the message has no corners (ROS1 apriltag_ros).
    ``T_cam_tag`` (4, 4) the tag pose in the message's frame, None when it has none
    (apriltag_msgs); ``cov`` (6, 6) its covariance as the message gives it (ROS order x, y, z,
    rotation about x, y, z), all zero when unset.
    """

    id: int
    family: str
    corners_px: F64 | None
    decision_margin: float
    hamming: int
    size_m: float  # nan when the message does not say
    T_cam_tag: F64 | None
    cov: F64 | None
    ids: tuple[int, ...] = ()  # a ROS1 bundle's ids (more than one): not a single tag


@dataclass(frozen=True, slots=True)
class DetectionsEvent:
    stamp_ns: int
    topic: str
    frame_id: str
    msgtype: str  # the ROS2 spelling of the message type
    tags: tuple[RecordedTag, ...]


Event = (ScanEvent | OdomEvent | GroundTruthEvent | ImageEvent | CameraInfoEvent | TfEvent
         | DetectionsEvent)


# --------------------------------------------------------------------------- conversion


def frame(fid: str) -> str:
    return fid[1:] if fid.startswith("/") else fid


def stamp_of(header: Any) -> int:
    st = header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


class AngleCache:
    """Beam angles ``angle_min + i * increment`` shared (read-only) between scans."""

    def __init__(self) -> None:
        self._cache: dict[tuple[float, float, int], F64] = {}
        self._last_key: tuple[float, float, int] = (np.nan, np.nan, -1)
        self._last: F64 = np.zeros(0)

    def get(self, angle_min: float, increment: float, n: int) -> F64:
        last = self._last_key
        # The usual case: one laser, fixed geometry. PERF: compared field by field, no tuple built.
        if n == last[2] and angle_min == last[0] and increment == last[1]:
            return self._last
        key = (angle_min, increment, n)
        a = self._cache.get(key)
        if a is None:
            if len(self._cache) > 64:  # scans whose angles change every message
                self._cache.clear()
            a = _ro(angle_min + increment * np.arange(n, dtype=np.float64))
            self._cache[key] = a
        self._last_key, self._last = key, a
        return a


def scan_event(msg: Any, topic: str, stamp_ns: int, angles: AngleCache) -> ScanEvent:
    return scan_event_from_fields(
        topic,
        stamp_ns,
        msg.header.frame_id,
        float(msg.angle_min),
        float(msg.angle_increment),
        float(msg.range_min),
        float(msg.range_max),
        np.asarray(msg.ranges),
        angles,
        float(msg.time_increment),
        float(msg.scan_time),
        float(msg.angle_max),
    )


def scan_event_from_fields(
    topic: str,
    stamp_ns: int,
    frame_id: str,
    angle_min: float,
    increment: float,
    rmin: float,
    rmax: float,
    ranges: np.ndarray,
    angles: AngleCache,
    time_increment: float = 0.0,
    scan_time: float = 0.0,
    angle_max: float = math.nan,
) -> ScanEvent:
    r = ranges.astype(_F64)
    # REP-117. NaN < x is False, so NaN stays NaN without its own test.
    r[r < rmin] = _NAN
    if rmax > rmin:
        r[r > rmax] = _INF
    # else: range_max 0 or NaN (a driver bug) gives no maximum to compare with; the readings are
    # kept as they are (mcl.laser.range_limits then takes laser_max_range).
    # PERF: built through the slot descriptors (see _s_stamp below), not __init__.
    o = _object_new(ScanEvent)
    _s_stamp(o, stamp_ns)
    _s_topic(o, topic)
    _s_frame(o, frame_id[1:] if frame_id[:1] == "/" else frame_id)
    _s_angles(o, angles.get(angle_min, increment, len(r)))
    _s_ranges(o, r)
    _s_rmin(o, rmin)
    _s_rmax(o, rmax)
    _s_amin(o, angle_min)
    _s_inc(o, increment)
    _s_tinc(o, time_increment)
    _s_stime(o, scan_time)
    _s_amax(o, angle_max)
    return o


_F64 = np.float64
_NAN = np.nan
_INF = np.inf
_object_new = object.__new__


# PERF: a frozen dataclass's __init__ goes through object.__setattr__ once per field (about
# 1 us for ScanEvent, an eighth of a scan's whole read cost). Setting the slot descriptors
# directly builds the same object (equal, still frozen) in half the time.
(_s_stamp, _s_topic, _s_frame, _s_angles, _s_ranges, _s_rmin, _s_rmax, _s_amin, _s_inc, _s_tinc,
 _s_stime, _s_amax) = (
    getattr(ScanEvent, name).__set__ for name in ScanEvent.__dataclass_fields__
)


def se3_scalar(tx: float, ty: float, tz: float, qx: float, qy: float, qz: float, qw: float) -> F64:
    """``geometry.se3_from_tq`` for one transform, in Python floats: the same operations in the
    same order (the norm summed left to right, as numpy reduces four values), so bit-identical
    (tests compare both), ten times faster than numpy's array path for one 4x4. An all-zero
    quaternion (unset orientation) is the identity."""
    if not (qx or qy or qz or qw):
        qw = 1.0
    n = _sqrt(((qx * qx + qy * qy) + qz * qz) + qw * qw)
    if n == 0.0:
        raise ValueError("zero-length quaternion")
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
        [0.0, 0.0, 0.0, 1.0]], dtype=np.float64)


def tf_matrices(rows: list[TfRow]) -> F64:
    """``(N, 4, 4)`` of :data:`TfRow` s in one vectorized call (bit-identical to :func:`se3_scalar`
    row by row: numpy's norm over the last axis of four sums left to right too)."""
    if not rows:
        return np.zeros((0, 4, 4))
    return tf_matrices_of(np.array([r[3:] for r in rows], dtype=np.float64))


def tf_matrices_of(v: F64) -> F64:
    """:func:`tf_matrices` of ``(N, 7)`` rows ``[tx, ty, tz, qx, qy, qz, qw]`` (changed in place);
    silent on absurd quaternions (>= 1e154, inf) as :func:`se3_scalar` is: same bits, and stderr
    must not depend on whether a topic took the batch path."""
    q = v[:, 3:]
    q[~np.any(q, axis=1)] = (0.0, 0.0, 0.0, 1.0)  # unset orientation: identity
    with np.errstate(over="ignore", invalid="ignore"):
        return geometry.se3_from_tq(v[:, :3], q)


def _pose_arrays(p: Any) -> tuple[F64, F64]:
    pos, o = p.position, p.orientation
    return pose_from_tq(float(pos.x), float(pos.y), float(pos.z), float(o.x), float(o.y), float(o.z),
                        float(o.w))


def pose_from_tq(tx: float, ty: float, tz: float, qx: float, qy: float, qz: float,
                 qw: float) -> tuple[F64, F64]:
    """The planar pose ``[x, y, yaw]`` and the 4x4 of a position and orientation."""
    m = se3_scalar(tx, ty, tz, qx, qy, qz, qw)
    return np.array([tx, ty, float(_arctan2(m[1, 0], m[0, 0]))]), m


_sqrt = math.sqrt
_arctan2 = np.arctan2  # numpy's, as geometry.yaw_from_matrix: the same bits on every platform


def odom_event(msg: Any, topic: str, stamp_ns: int) -> OdomEvent:
    pose, m = _pose_arrays(msg.pose.pose)
    tw = msg.twist.twist
    return OdomEvent(
        stamp_ns,
        topic,
        frame(msg.header.frame_id),
        frame(msg.child_frame_id),
        pose,
        m,
        np.array([tw.linear.x, tw.linear.y, tw.angular.z], dtype=np.float64),
        np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6).copy(),
    )


def odom_event_from_fields(topic: str, stamp_ns: int, fields: OdomFields) -> OdomEvent:
    """:func:`odom_event` from :func:`tagloc_cli.logs.fastmsg.odom_parser`'s fields (the same event)."""
    _stamp, fid, child, v = fields
    pose, m = pose_from_tq(*v[:7])
    return OdomEvent(stamp_ns, topic, frame(fid), frame(child), pose, m,
                     np.array([v[43], v[44], v[48]], dtype=np.float64),
                     np.array(v[7:43], dtype=np.float64).reshape(6, 6))


def ground_truth_event(msg: Any, topic: str, stamp_ns: int) -> GroundTruthEvent:
    child = ""
    if hasattr(msg, "child_frame_id"):  # nav_msgs/Odometry
        child = frame(msg.child_frame_id)
        p = msg.pose.pose
    elif hasattr(msg.pose, "covariance"):  # PoseWithCovarianceStamped
        p = msg.pose.pose
    else:  # PoseStamped
        p = msg.pose
    pose, m = _pose_arrays(p)
    return GroundTruthEvent(stamp_ns, topic, frame(msg.header.frame_id), child, pose, m)


def ground_truth_event_from_fields(topic: str, stamp_ns: int, fields: OdomFields) -> GroundTruthEvent:
    """:func:`ground_truth_event` of a nav_msgs/Odometry from
    :func:`tagloc_cli.logs.fastmsg.odom_parser`'s fields (the same event)."""
    _stamp, fid, child, v = fields
    pose, m = pose_from_tq(*v[:7])
    return GroundTruthEvent(stamp_ns, topic, frame(fid), frame(child), pose, m)


def image_event(msg: Any, topic: str, stamp_ns: int) -> ImageEvent:
    data = np.asarray(msg.data, dtype=np.uint8)
    if hasattr(msg, "encoding"):  # sensor_msgs/Image
        return ImageEvent(
            stamp_ns,
            topic,
            frame(msg.header.frame_id),
            str(msg.encoding),
            int(msg.width),
            int(msg.height),
            False,
            data,
            int(msg.step),
            bool(msg.is_bigendian),
        )
    return ImageEvent(
        stamp_ns,
        topic,
        frame(msg.header.frame_id),
        images.compressed_encoding(data, str(msg.format)),
        0,
        0,
        True,
        data,
    )


def _field(msg: Any, name: str) -> Any:
    # ROS1 CameraInfo spells its matrices D, K, R, P; ROS2 d, k, r, p.
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.lower())


def camera_info_event(msg: Any, topic: str, stamp_ns: int) -> CameraInfoEvent:
    where = f"camera_info on {topic!r} at stamp {stamp_ns} ns"
    k = np.asarray(_field(msg, "K"), dtype=np.float64)
    p = np.asarray(_field(msg, "P"), dtype=np.float64)
    if k.size != 9 or p.size != 12:
        raise LogError(f"{where}: K has {k.size} values (expected 9), P has {p.size} (expected 12)")
    return CameraInfoEvent(
        stamp_ns,
        topic,
        frame(msg.header.frame_id),
        int(msg.width),
        int(msg.height),
        k.reshape(3, 3).copy(),
        np.asarray(_field(msg, "D"), dtype=np.float64).copy(),
        str(msg.distortion_model),
        p.reshape(3, 4).copy(),
    )


def tf_rows(msg: Any) -> list[TfRow]:
    """A decoded TFMessage's transforms as :data:`TfRow` s (what the fast parser gives from bytes)."""
    out: list[TfRow] = []
    for ts in msg.transforms:
        tr, st = ts.transform, ts.header.stamp
        t, q = tr.translation, tr.rotation
        out.append((int(st.sec) * 1_000_000_000 + int(st.nanosec), ts.header.frame_id, ts.child_frame_id,
                    float(t.x), float(t.y), float(t.z), float(q.x), float(q.y), float(q.z), float(q.w)))
    return out


def tf_transforms(msg: Any) -> list[tuple[int, str, str, F64]]:
    return transforms_from_rows(tf_rows(msg))


def transforms_from_rows(rows: list[TfRow]) -> list[tuple[int, str, str, F64]]:
    """``(stamp_ns, parent, child, T_parent_child)`` of each row, frames without a leading '/'."""
    return [(r[0], frame(r[1]), frame(r[2]), se3_scalar(*r[3:])) for r in rows]


def tf_event(transforms: list[tuple[int, str, str, F64]], topic: str, stamp_ns: int, static: bool) -> TfEvent:
    parent = transforms[0][1] if transforms else ""
    return TfEvent(stamp_ns, topic, parent, static, transforms)


def _corners(pts: Any) -> F64:
    return np.array([[float(p.x), float(p.y)] for p in pts], dtype=np.float64).reshape(4, 2)


def _pose_cov(pwcs: Any) -> tuple[F64, F64]:
    _pose, m = _pose_arrays(pwcs.pose.pose)
    return m, np.asarray(pwcs.pose.covariance, dtype=np.float64).reshape(6, 6).copy()


def detections_event(msg: Any, topic: str, stamp_ns: int) -> DetectionsEvent:
    """A detection array of any of the three supported types (``logs.typestores``)."""
    nan = float("nan")
    tags: list[RecordedTag] = []
    for d in msg.detections:
        if hasattr(d, "homography"):  # apriltag_msgs: corners, no pose
            tags.append(RecordedTag(int(d.id), str(d.family), _corners(d.corners),
                                    float(d.decision_margin), int(d.hamming), nan, None, None))
        elif hasattr(d, "corners"):  # isaac_ros: corners and pose, no size
            m, cov = _pose_cov(d.pose)
            tags.append(RecordedTag(int(d.id), str(d.family), _corners(d.corners), nan, -1, nan,
                                    m, cov))
        else:  # ROS1 apriltag_ros: ids and sizes (one of each for a single tag), pose
            ids = tuple(int(i) for i in d.id)
            sizes = [float(x) for x in d.size]
            m, cov = _pose_cov(d.pose)
            tags.append(RecordedTag(ids[0] if ids else -1, "", None, nan, -1,
                                    sizes[0] if sizes else nan, m, cov,
                                    ids if len(ids) != 1 else ()))
    return DetectionsEvent(stamp_ns, topic, frame(msg.header.frame_id), ros2_name(msg.__msgtype__),
                           tuple(tags))
