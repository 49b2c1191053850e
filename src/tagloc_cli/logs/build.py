"""Plain numpy -> rosbags message objects, for either typestore (ROS1 noetic or ROS2 humble).

Hides the ROS1/ROS2 differences: ``Header.seq`` exists only in ROS1; ``CameraInfo`` fields
are ``D, K, R, P`` in ROS1 and ``d, k, r, p`` in ROS2. Every function takes the typestore
first (``typestore_for(fmt)``, or a writer's ``.store``) and stamps in int nanoseconds.

Poses are given as ``(x_m, y_m, yaw_rad)`` or as ``(t_xyz, q_xyzw)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike
from rosbags.typesys.store import Typestore

from tagloc_cli import geometry
from tagloc_cli.errors import LogError
from tagloc_cli.logs.typestores import is_ros1_store

Pose = Sequence[float] | tuple[ArrayLike, ArrayLike]

__all__ = [
    "camera_info",
    "compressed_image",
    "encode_image",
    "header",
    "image",
    "laser_scan",
    "odometry",
    "pose_stamped",
    "pose_with_covariance_stamped",
    "tf_message",
    "transform_stamped",
]


def _t(store: Typestore, name: str) -> Any:
    return store.types[name]


def time_msg(store: Typestore, stamp_ns: int) -> Any:
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise LogError(f"stamp must be >= 0 ns, got {stamp_ns}")
    return _t(store, "builtin_interfaces/msg/Time")(
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )


def header(store: Typestore, stamp_ns: int, frame_id: str, seq: int = 0) -> Any:
    """``std_msgs/Header``; ``seq`` is used only by the ROS1 typestore."""
    cls = _t(store, "std_msgs/msg/Header")
    if is_ros1_store(store):
        return cls(seq=int(seq), stamp=time_msg(store, stamp_ns), frame_id=frame_id)
    return cls(stamp=time_msg(store, stamp_ns), frame_id=frame_id)


def _tq(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, yaw) or (t_xyz, q_xyzw) -> (t (3,), q (4,))."""
    if len(pose) == 2:
        t = np.asarray(pose[0], dtype=np.float64).reshape(3)
        q = geometry.quat_normalize(np.asarray(pose[1], dtype=np.float64).reshape(4))
        return t, q
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (3,):
        raise LogError(f"pose must be (x, y, yaw) or (t_xyz, q_xyzw), got shape {p.shape}")
    return np.array([p[0], p[1], 0.0]), geometry.quat_from_yaw(p[2])


def _point(store: Typestore, t: np.ndarray) -> Any:
    return _t(store, "geometry_msgs/msg/Point")(x=float(t[0]), y=float(t[1]), z=float(t[2]))


def _vector3(store: Typestore, t: ArrayLike) -> Any:
    v = np.asarray(t, dtype=np.float64).reshape(3)
    return _t(store, "geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(store: Typestore, q: np.ndarray) -> Any:
    return _t(store, "geometry_msgs/msg/Quaternion")(
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
    )


def _pose(store: Typestore, pose: Pose) -> Any:
    t, q = _tq(pose)
    return _t(store, "geometry_msgs/msg/Pose")(position=_point(store, t), orientation=_quat(store, q))


def _cov(cov: ArrayLike | None, what: str) -> np.ndarray:
    if cov is None:
        return np.zeros(36, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    if c.size != 36:
        raise LogError(f"{what} covariance must be 6x6 (36 values), got shape {c.shape}")
    return c.reshape(36).copy()


def laser_scan(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    angle_min_rad: float,
    angle_increment_rad: float,
    ranges_m: ArrayLike,
    range_min_m: float,
    range_max_m: float,
    scan_time_s: float = 0.0,
    time_increment_s: float = 0.0,
    intensities: ArrayLike | None = None,
) -> Any:
    """``sensor_msgs/LaserScan``; ``angle_max`` = angle_min + (N-1) * increment."""
    ranges = np.asarray(ranges_m, dtype=np.float32).reshape(-1)
    inten = (
        np.zeros(0, dtype=np.float32)
        if intensities is None
        else np.asarray(intensities, dtype=np.float32).reshape(-1)
    )
    return _t(store, "sensor_msgs/msg/LaserScan")(
        header=header(store, stamp_ns, frame_id),
        angle_min=float(angle_min_rad),
        angle_max=float(angle_min_rad + (len(ranges) - 1) * angle_increment_rad),
        angle_increment=float(angle_increment_rad),
        time_increment=float(time_increment_s),
        scan_time=float(scan_time_s),
        range_min=float(range_min_m),
        range_max=float(range_max_m),
        ranges=ranges,
        intensities=inten,
    )


def odometry(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    pose: Pose,
    twist: ArrayLike = (0.0, 0.0, 0.0),
    pose_cov: ArrayLike | None = None,
    twist_cov: ArrayLike | None = None,
) -> Any:
    """``nav_msgs/Odometry``; ``twist`` is ``(vx, vy, wz)`` in the child frame."""
    tw = np.asarray(twist, dtype=np.float64).reshape(3)
    twist_msg = _t(store, "geometry_msgs/msg/Twist")(
        linear=_vector3(store, (tw[0], tw[1], 0.0)), angular=_vector3(store, (0.0, 0.0, tw[2]))
    )
    return _t(store, "nav_msgs/msg/Odometry")(
        header=header(store, stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=_t(store, "geometry_msgs/msg/PoseWithCovariance")(
            pose=_pose(store, pose), covariance=_cov(pose_cov, "pose")
        ),
        twist=_t(store, "geometry_msgs/msg/TwistWithCovariance")(
            twist=twist_msg, covariance=_cov(twist_cov, "twist")
        ),
    )


def transform_stamped(
    store: Typestore, stamp_ns: int, parent: str, child: str, t_xyz: ArrayLike, q_xyzw: ArrayLike
) -> Any:
    """``geometry_msgs/TransformStamped``: pose of ``child`` in ``parent``."""
    q = geometry.quat_normalize(np.asarray(q_xyzw, dtype=np.float64).reshape(4))
    return _t(store, "geometry_msgs/msg/TransformStamped")(
        header=header(store, stamp_ns, parent),
        child_frame_id=child,
        transform=_t(store, "geometry_msgs/msg/Transform")(
            translation=_vector3(store, t_xyz), rotation=_quat(store, q)
        ),
    )


def tf_message(
    store: Typestore,
    transforms: Sequence[tuple[int, str, str, ArrayLike, ArrayLike]],
) -> Any:
    """``tf2_msgs/TFMessage`` from ``[(stamp_ns, parent, child, t_xyz, q_xyzw), ...]``."""
    return _t(store, "tf2_msgs/msg/TFMessage")(
        transforms=[transform_stamped(store, *tr) for tr in transforms]
    )


_CHANNELS = {"mono8": 1, "mono16": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}


def image(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    array: ArrayLike,
    encoding: str,
    *,
    row_padding_bytes: int = 0,
    is_bigendian: bool = False,
) -> Any:
    """``sensor_msgs/Image`` of ``array`` (H, W) or (H, W, C) in ``encoding``.

    ``row_padding_bytes`` pads each row (``step`` = width * bytes per pixel + padding), as
    some drivers do; ``is_bigendian`` stores 16-bit data big-endian.
    """
    if encoding not in _CHANNELS:
        raise LogError(f"image encoding {encoding!r} not supported; expected one of {sorted(_CHANNELS)}")
    dtype = np.dtype(">u2" if is_bigendian else "<u2") if encoding == "mono16" else np.dtype("u1")
    a = np.asarray(array)
    channels = _CHANNELS[encoding]
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] != channels:
        raise LogError(f"image of encoding {encoding!r} needs {channels} channel(s), got {a.shape}")
    h, w = a.shape[:2]
    rows = np.ascontiguousarray(a.astype(dtype)).reshape(h, w * channels).view(np.uint8)
    if row_padding_bytes:
        rows = np.concatenate([rows, np.zeros((h, row_padding_bytes), np.uint8)], axis=1)
    return _t(store, "sensor_msgs/msg/Image")(
        header=header(store, stamp_ns, frame_id),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(is_bigendian),
        step=rows.shape[1],
        data=np.ascontiguousarray(rows).reshape(-1),
    )


def encode_image(array: ArrayLike, fmt: str = "jpeg", quality: int = 95) -> bytes:
    """Encode a uint8 gray (H, W) or BGR (H, W, 3) array as JPEG or PNG bytes."""
    ext = {"jpeg": ".jpg", "jpg": ".jpg", "png": ".png"}.get(fmt)
    if ext is None:
        raise LogError(f"image format {fmt!r} not supported; expected 'jpeg' or 'png'")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, np.asarray(array, dtype=np.uint8), params)
    if not ok:
        raise LogError(f"could not encode image as {fmt}")
    return bytes(buf.tobytes())


def compressed_image(store: Typestore, stamp_ns: int, frame_id: str, data: bytes, fmt: str = "jpeg") -> Any:
    """``sensor_msgs/CompressedImage`` holding already-encoded ``data`` (see encode_image)."""
    return _t(store, "sensor_msgs/msg/CompressedImage")(
        header=header(store, stamp_ns, frame_id),
        format=fmt,
        data=np.frombuffer(bytes(data), dtype=np.uint8).copy(),
    )


def camera_info(
    store: Typestore,
    stamp_ns: int,
    frame_id: str,
    width: int,
    height: int,
    K: ArrayLike,
    D: ArrayLike,
    distortion_model: str = "plumb_bob",
    P: ArrayLike | None = None,
) -> Any:
    """``sensor_msgs/CameraInfo``; ``P`` defaults to ``[K | 0]``, ``R`` is the identity."""
    k = np.asarray(K, dtype=np.float64).reshape(3, 3)
    p = np.hstack([k, np.zeros((3, 1))]) if P is None else np.asarray(P, dtype=np.float64)
    p = p.reshape(3, 4)
    d = np.asarray(D, dtype=np.float64).reshape(-1)
    roi = _t(store, "sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    fields = {
        "header": header(store, stamp_ns, frame_id),
        "height": int(height),
        "width": int(width),
        "distortion_model": distortion_model,
        "binning_x": 0,
        "binning_y": 0,
        "roi": roi,
    }
    arrays = {"D": d, "K": k.reshape(9), "R": np.eye(3).reshape(9), "P": p.reshape(12)}
    upper = is_ros1_store(store)
    for name, value in arrays.items():
        fields[name if upper else name.lower()] = value.copy()
    return _t(store, "sensor_msgs/msg/CameraInfo")(**fields)


def pose_stamped(store: Typestore, stamp_ns: int, frame_id: str, pose: Pose) -> Any:
    """``geometry_msgs/PoseStamped``."""
    return _t(store, "geometry_msgs/msg/PoseStamped")(
        header=header(store, stamp_ns, frame_id), pose=_pose(store, pose)
    )


def pose_with_covariance_stamped(
    store: Typestore, stamp_ns: int, frame_id: str, pose: Pose, cov: ArrayLike | None = None
) -> Any:
    """``geometry_msgs/PoseWithCovarianceStamped``."""
    return _t(store, "geometry_msgs/msg/PoseWithCovarianceStamped")(
        header=header(store, stamp_ns, frame_id),
        pose=_t(store, "geometry_msgs/msg/PoseWithCovariance")(
            pose=_pose(store, pose), covariance=_cov(cov, "pose")
        ),
    )
