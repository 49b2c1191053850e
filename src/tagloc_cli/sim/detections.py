"""The simulator's recorded detections: what apriltag_ros would have published for a frame.

The renderer knows the true pose of every tag it draws (:class:`~tagloc_cli.sim.camera.DrawnTag`),
so the detections are the true corners projected through the camera (distortion included), in
the OFFICIAL order and pixel convention (a pixel's centre at i + 0.5), plus Gaussian corner noise
of ``sigma_px`` (default 0.1 px: the official detector's RMS error per axis on the simulator's
frames, measured against these true corners). A tag is "detected" when the whole of its sheet
is visible, its black square's shortest side is at least ``min_side_px`` (default 6 px, the
smallest the official library finds on those frames) and its four corners lie inside the
image: what that detector finds on the rendered image, give or take the borderline tags.

Message types (``--detections`` of ``tagloc simulate``):

- ``apriltag_msgs`` (ROS2): corners, centre, homography, decision margin; no pose.
- ``isaac_ros`` (ROS2): corners, centre and a pose with a zero covariance (unset).
- ``apriltag_ros`` (ROS1): a pose only (ids, size, pose with a zero covariance).

The poses are what apriltag_ros computes: PnP of the noisy corners (``tags.pose``), so a
pose-only log carries the same noise as the corners, not the true pose.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import SimError
from tagloc_cli.logs import build

F64 = NDArray[np.float64]

#: ``--detections`` name -> message type (ROS2 spelling).
DETECTION_TYPES = {
    "apriltag_msgs": "apriltag_msgs/msg/AprilTagDetectionArray",
    "isaac_ros": "isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray",
    "apriltag_ros": "apriltag_ros/msg/AprilTagDetectionArray",
}
ROS1_ONLY = frozenset({"apriltag_ros"})

# the official library's decision margins on clean tags are in the tens to hundreds
_MARGIN = 80.0


def check_kind(kind: str, ros1: bool) -> None:
    if kind not in DETECTION_TYPES:
        raise SimError(f"--detections {kind!r}: expected one of {sorted(DETECTION_TYPES)} or none")
    if (kind in ROS1_ONLY) != ros1:
        want = sorted(ROS1_ONLY) if ros1 else sorted(set(DETECTION_TYPES) - ROS1_ONLY)
        raise SimError(f"--detections {kind!r} is not a {'ROS1' if ros1 else 'ROS2'} type; "
                       f"for this log format use one of {want}")


def tag_corners(T_cam_tag: F64, size_m: float, K: F64, D: F64) -> F64:
    """The tag's corners (official order p0..p3) in official pixel coordinates, (4, 2)."""
    h = 0.5 * size_m
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    rvec, _ = cv2.Rodrigues(np.asarray(T_cam_tag[:3, :3], dtype=np.float64))
    uv, _ = cv2.projectPoints(obj, rvec, np.asarray(T_cam_tag[:3, 3], dtype=np.float64), K, D)
    return np.asarray(uv, dtype=np.float64).reshape(4, 2) + 0.5  # camera px -> official px


def seen_tags(drawn: list[Any], sizes: dict[int, float], K: F64, D: F64, width: int, height: int,
              sigma_px: float, min_side_px: float, rng: np.random.Generator
              ) -> list[tuple[int, float, F64, F64]]:
    """``(id, size_m, corners_px, T_cam_tag)`` of the tags a detector would report.

    Draws exactly one (4, 2) standard normal per reported tag, in the order of ``drawn``.
    """
    out = []
    for d in drawn:
        if d.visible_fraction < 0.999 or d.min_side_px < min_side_px:
            continue
        size = sizes[d.tag_id]
        c = tag_corners(d.T_cam_tag, size, K, D)
        if np.any(c < 1.0) or np.any(c[:, 0] > width - 1.0) or np.any(c[:, 1] > height - 1.0):
            continue
        c = c + sigma_px * rng.standard_normal((4, 2))
        out.append((int(d.tag_id), size, c, np.asarray(d.T_cam_tag, dtype=np.float64)))
    return out


def _homography(corners: F64) -> F64:
    # The official one maps the tag square (-1..1) to the image; same corner order.
    src = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    H = cv2.getPerspectiveTransform(src.astype(np.float32), corners.astype(np.float32))
    return np.asarray(H, dtype=np.float64)


def _center(corners: F64) -> F64:
    H = _homography(corners)
    return H[:2, 2] / H[2, 2]


def _pnp_pose(corners: F64, tid: int, size_m: float, camera: Any, fallback: F64) -> F64:
    from tagloc_cli.tags.detection import Detection, quad_center
    from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

    try:
        est = estimate_tag_pose(Detection(tid, corners, quad_center(corners)), camera, size_m)
    except DegenerateTagError:
        return fallback
    return np.asarray(est.T_cam_tag, dtype=np.float64)


def detection_array(store: Any, kind: str, stamp_ns: int, frame_id: str, family: str,
                    tags: list[tuple[int, float, F64, F64]], camera: Any = None) -> Any:
    """The detection array message of ``kind`` (:data:`DETECTION_TYPES`) for ``tags``; the poses
    by PnP of the corners with ``camera`` (a ``tags.camera.CameraModel``), else the true ones."""
    msgtype = DETECTION_TYPES[kind]
    T = store.types
    pkg = msgtype.split("/")[0]
    det_cls = T[f"{pkg}/msg/AprilTagDetection"]
    fam = family[3:] if family.startswith("tag") else family  # apriltag_ros spells "36h11"
    dets = []
    for tid, size, c, T_ct in tags:
        if camera is not None and kind != "apriltag_msgs":
            T_ct = _pnp_pose(c, tid, size, camera, T_ct)
        pose = (T_ct[:3, 3], geo.matrix_to_quat(T_ct[:3, :3]))
        if kind == "apriltag_msgs":
            P = T["apriltag_msgs/msg/Point"]
            ctr = _center(c)
            dets.append(det_cls(family=fam, id=tid, hamming=0, goodness=0.0,
                                decision_margin=_MARGIN, centre=P(x=float(ctr[0]), y=float(ctr[1])),
                                corners=[P(x=float(x), y=float(y)) for x, y in c],
                                homography=_homography(c).reshape(9).copy()))
        elif kind == "isaac_ros":
            P = T["geometry_msgs/msg/Point"]
            ctr = _center(c)
            dets.append(det_cls(family=family, id=tid,
                                center=P(x=float(ctr[0]), y=float(ctr[1]), z=0.0),
                                corners=[P(x=float(x), y=float(y), z=0.0) for x, y in c],
                                pose=build.pose_with_covariance_stamped(store, stamp_ns, frame_id,
                                                                         pose)))
        else:
            dets.append(det_cls(id=np.array([tid], dtype=np.int32),
                                size=np.array([size], dtype=np.float64),
                                pose=build.pose_with_covariance_stamped(store, stamp_ns, frame_id,
                                                                         pose)))
    return T[msgtype](header=build.header(store, stamp_ns, frame_id), detections=dets)
