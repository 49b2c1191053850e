"""The messages of run.mcap (:mod:`tagloc_cli.replay.mcap_out`) as CDR bytes.

The ones written at every update are packed here field by field (:class:`Cdr`): rosbags'
message objects would cost more per update than the filter does (a PoseArray of hundreds of
Pose objects). The rare ones (the map, the markers) are rosbags message objects of the ROS2
typestore. The tests check the packed bytes against rosbags' own serialization.

Frames and stamps are arguments; poses are planar ``(x, y, yaw)`` unless a 4x4 is given.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo

MARKER_ARROW = 0
MARKER_CUBE = 1
MARKER_TEXT = 9  # TEXT_VIEW_FACING


class Cdr:
    """A CDR (little endian) message packed field by field. Alignment counts from the start of
    the body, after the 4-byte encapsulation header."""

    __slots__ = ("b",)

    def __init__(self) -> None:
        self.b = bytearray(b"\x00\x01\x00\x00")

    def align(self, n: int) -> None:
        self.b.extend(b"\0" * ((-(len(self.b) - 4)) % n))

    def u32(self, v: int) -> None:
        self.align(4)
        self.b.extend(struct.pack("<I", v))

    def string(self, text: bytes) -> None:
        self.align(4)
        self.b.extend(struct.pack("<I", len(text) + 1))
        self.b.extend(text + b"\0")

    def header(self, t: int, frame: bytes) -> None:
        self.align(4)
        self.b.extend(struct.pack("<iI", t // 1_000_000_000, t % 1_000_000_000))
        self.string(frame)

    def f64(self, *values: float) -> None:
        self.align(8)
        self.b.extend(struct.pack(f"<{len(values)}d", *values))

    def f32(self, *values: float) -> None:
        self.align(4)
        self.b.extend(struct.pack(f"<{len(values)}f", *values))

    def planar_pose(self, x: float, y: float, yaw: float) -> None:
        """geometry_msgs/Pose (or Transform: the same 7 doubles) of a planar pose."""
        self.f64(x, y, 0.0, 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))

    def raw(self, data: bytes, alignment: int) -> None:
        self.align(alignment)
        self.b.extend(data)


def tf_cdr(t: int, edges: list[tuple[str, str, Any]]) -> bytes:
    """tf2_msgs/TFMessage of ``(parent, child, T)`` at ``t``: T a planar pose or a 4x4."""
    c = Cdr()
    c.u32(len(edges))
    for p, ch, m in edges:
        c.header(t, p.encode())
        c.string(ch.encode())
        if len(m) == 3:
            c.planar_pose(float(m[0]), float(m[1]), float(m[2]))
        else:
            t3, q4 = geo.se3_to_tq(np.asarray(m, dtype=np.float64))
            c.f64(*(float(v) for v in np.concatenate([np.ravel(t3), np.ravel(q4)])))
    return bytes(c.b)


def scan_cdr(scan: Any) -> bytes:
    """sensor_msgs/LaserScan of a ScanEvent as the filter read it: the log's ranges and timing
    (time_increment, scan_time), no intensities, angle_max from angle_min and the increment (as
    build.laser_scan makes it)."""
    ranges = np.asarray(scan.ranges_m, dtype="<f4").reshape(-1)
    inc = float(scan.angle_increment_rad)
    c = Cdr()
    c.header(int(scan.stamp_ns), scan.frame_id.lstrip("/").encode())
    c.f32(float(scan.angle_min_rad), float(scan.angle_min_rad + (len(ranges) - 1) * inc), inc,
          float(scan.time_increment_s), float(scan.scan_time_s), float(scan.range_min_m), float(scan.range_max_m))
    c.u32(len(ranges))
    c.raw(ranges.tobytes(), 4)
    c.u32(0)  # intensities
    return bytes(c.b)


def pose_cov_cdr(t: int, frame: str, pose: Any, cov: Any) -> bytes:
    """geometry_msgs/PoseWithCovarianceStamped: the planar 3x3 covariance in the 6x6 (x, y, yaw)."""
    cv = np.asarray(cov, dtype=np.float64)
    cov6 = np.zeros((6, 6))
    cov6[:2, :2] = cv[:2, :2]
    cov6[5, 5] = cv[2, 2]
    cov6[0, 5] = cov6[5, 0] = cv[0, 2]
    cov6[1, 5] = cov6[5, 1] = cv[1, 2]
    c = Cdr()
    c.header(t, frame.encode())
    c.planar_pose(float(pose[0]), float(pose[1]), float(pose[2]))
    c.raw(cov6.astype("<f8").tobytes(), 8)
    return bytes(c.b)


def pose_stamped_cdr(t: int, frame: str, pose: Any) -> bytes:
    """geometry_msgs/PoseStamped of a planar pose."""
    c = Cdr()
    c.header(t, frame.encode())
    c.planar_pose(float(pose[0]), float(pose[1]), float(pose[2]))
    return bytes(c.b)


def float64_cdr(value: float) -> bytes:
    """std_msgs/Float64."""
    c = Cdr()
    c.f64(float(value))
    return bytes(c.b)


def pose_array_cdr(t: int, frame: str, poses: np.ndarray) -> bytes:
    """geometry_msgs/PoseArray of planar poses ``(N, 3)``, packed by numpy."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    body = np.zeros((p.shape[0], 7), dtype="<f8")
    body[:, 0] = p[:, 0]
    body[:, 1] = p[:, 1]
    half = 0.5 * p[:, 2]
    body[:, 5] = np.sin(half)
    body[:, 6] = np.cos(half)
    c = Cdr()
    c.header(t, frame.encode())
    c.u32(p.shape[0])
    c.raw(body.tobytes(), 8)
    return bytes(c.b)


def path_cdr(t: int, frame: str, poses: list[tuple[int, float, float, float]]) -> bytes:
    """nav_msgs/Path of timed planar poses ``(stamp_ns, x, y, yaw)``."""
    fb = frame.encode()
    c = Cdr()
    c.header(t, fb)
    c.u32(len(poses))
    for stamp, x, y, yaw in poses:
        c.header(stamp, fb)
        c.planar_pose(x, y, yaw)
    return bytes(c.b)


# ---------------------------------------------------------------------- message objects


def header_msg(store: Any, t: int, frame: str) -> Any:
    T = store.types
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
        frame_id=frame)


def pose_msg(store: Any, pose: Any) -> Any:
    """geometry_msgs/Pose of ``(x, y, yaw)`` or ``(t_xyz, q_xyzw)``."""
    if len(pose) == 2:
        t = np.asarray(pose[0], dtype=np.float64).reshape(3)
        q = geo.quat_normalize(np.asarray(pose[1], dtype=np.float64).reshape(4))
    else:
        p = np.asarray(pose, dtype=np.float64).reshape(3)
        t, q = np.array([p[0], p[1], 0.0]), geo.quat_from_yaw(p[2])
    T = store.types
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def grid_msg(store: Any, t: int, frame: str, occ_map: Any) -> Any:
    """nav_msgs/OccupancyGrid of the map (values as nav2 holds them: 0 free, 100 occupied, -1
    unknown). OccupancyGrid is row-major from cell (0, 0) at the origin: the grid's own order."""
    T = store.types
    info = T["nav_msgs/msg/MapMetaData"](
        map_load_time=T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000),
        resolution=float(occ_map.resolution_m), width=int(occ_map.cols), height=int(occ_map.rows),
        origin=pose_msg(store, occ_map.origin))
    return T["nav_msgs/msg/OccupancyGrid"](header=header_msg(store, t, frame), info=info,
                                           data=np.ascontiguousarray(occ_map.grid, dtype=np.int8).reshape(-1))


def marker(store: Any, t: int, frame: str, ns: str, mid: int, mtype: int, pose: Any,
           scale: tuple[float, float, float], rgba: tuple[float, float, float, float], text: str = "",
           lifetime_ns: int = 0) -> Any:
    """visualization_msgs/Marker (ADD) with every other field empty."""
    T = store.types
    empty = np.zeros(0, np.uint8)
    return T["visualization_msgs/msg/Marker"](
        header=header_msg(store, t, frame), ns=ns, id=int(mid), type=int(mtype), action=0, pose=pose,
        scale=T["geometry_msgs/msg/Vector3"](x=scale[0], y=scale[1], z=scale[2]),
        color=T["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=lifetime_ns // 1_000_000_000,
                                                     nanosec=lifetime_ns % 1_000_000_000),
        frame_locked=False, points=[], colors=[], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=header_msg(store, 0, ""), format="", data=empty),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=empty), mesh_use_embedded_materials=False)


def tags_msg(store: Any, t: int, frame: str, tagmap: Any) -> Any:
    """visualization_msgs/MarkerArray of a tag map: each tag a thin square in its frame's x-y
    plane (ns ``tags``) and a ``tag N`` label above it (ns ``tag_ids``), both with the tag's id."""
    markers = []
    up = np.array([0.0, 0.0, 0.0, 1.0])
    for tid in tagmap.ids():
        tag = tagmap.tags[tid]
        size = float(tag.size_m)
        square = pose_msg(store, (tag.position_m, tag.orientation_xyzw))
        markers.append(marker(store, t, frame, "tags", tid, MARKER_CUBE, square, (size, size, 0.01),
                              (0.1, 0.1, 0.1, 0.9)))
        above = np.asarray(tag.position_m, dtype=np.float64) + np.array([0.0, 0.0, 0.5 * size + 0.15])
        markers.append(marker(store, t, frame, "tag_ids", tid, MARKER_TEXT, pose_msg(store, (above, up)),
                              (0.0, 0.0, 0.2), (1.0, 1.0, 1.0, 1.0), text=f"tag {tid}"))
    return store.types["visualization_msgs/msg/MarkerArray"](markers=markers)
