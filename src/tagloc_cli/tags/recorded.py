"""A log's recorded detections (its ``detections`` role) as :class:`~.detect.FrameDetections`.

What ``tagloc detect LOG`` and ``tag-survey --tag-source detections`` read instead of images:
one frame per detection-array message. Corners (apriltag_msgs, isaac_ros) are kept as recorded
(the official order and pixel convention, as apriltag_ros publishes them) and the pose is
tagloc's own PnP with the CameraInfo (``camera``, else the log's), as for images. A pose-only
detection (ROS1 apriltag_ros) keeps its recorded pose, scaled by the given size over the
message's when they differ (a pose from a wrong size is off by that ratio), and gets corners
projected from that pose, so that what needs corners (the survey's refinement) still works; with
no camera they are projected by a reference pinhole (``REFERENCE_FOCAL_PX``, principal point at
the origin) and the frame carries that camera. Its covariance is the message's when not all zero, else
:func:`pose_only_covariance`: pixel noise ``σ`` seen at distance ``d`` by a camera of focal length
``f`` (the CameraInfo's fx, else the reference's), for a tag of side ``s`` viewed at an angle ``θ``
between its normal and the line of sight::

    σ_x = σ_y = σ d / f                        (across the line of sight)
    σ_z = σ d² / (f s)                         (depth: from the tag's apparent size)
    σ_tilt = 4 σ d / (f s max(cos θ, 0.25))    (about the tag's in-plane axes x, y)
    σ_roll = σ d / (f s)                       (about the tag's normal)

the first-order propagation of corner noise through the projection of a square, made
conservative for the tilt (poorly observed face-on, where IPPE has its two solutions); the
rotation block is built in the tag frame and turned into the camera frame.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import CameraError, LogError
from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.detect import FrameDetections, TagSize, _size_for
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.pose import DegenerateTagError, TagPoseEstimate, estimate_tag_pose

#: focal length of the reference camera (and of the covariance model) when there is no CameraInfo
REFERENCE_FOCAL_PX = 600.0
F64 = NDArray[np.float64]


def pose_only_covariance(T_cam_tag: F64, size_m: float, sigma_px: float, focal_px: float) -> F64:
    """The model covariance (6, 6) over ``[tx, ty, tz, rx, ry, rz]`` (module doc)."""
    t = np.asarray(T_cam_tag[:3, 3], dtype=np.float64)
    R = np.asarray(T_cam_tag[:3, :3], dtype=np.float64)
    d = max(float(np.linalg.norm(t)), 1e-3)
    cos_view = abs(float(R[:, 2] @ t)) / d
    k = sigma_px / focal_px
    s = max(size_m, 1e-3)
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.diag([(k * d) ** 2, (k * d) ** 2, (k * d * d / s) ** 2])
    tilt = 4.0 * k * d / (s * max(cos_view, 0.25))
    roll = k * d / s
    cov[3:, 3:] = R @ np.diag([tilt ** 2, tilt ** 2, roll ** 2]) @ R.T
    return cov


def reference_camera() -> CameraModel:
    K = np.array([[REFERENCE_FOCAL_PX, 0.0, 0.0], [0.0, REFERENCE_FOCAL_PX, 0.0], [0.0, 0.0, 1.0]])
    return CameraModel(K, np.zeros(5), "plumb_bob", 0, 0)


def project_corners(T_cam_tag: np.ndarray, size_m: float, camera: CameraModel) -> np.ndarray:
    """The official-order corners (official pixel convention) of a tag at ``T_cam_tag``."""
    import cv2

    from tagloc_cli.tags.pose import tag_object_points

    rvec, _ = cv2.Rodrigues(np.asarray(T_cam_tag[:3, :3], dtype=np.float64))
    uv, _ = cv2.projectPoints(tag_object_points(size_m), rvec,
                              np.asarray(T_cam_tag[:3, 3], dtype=np.float64), camera.K, camera.D)
    return np.asarray(uv, dtype=np.float64).reshape(4, 2) - OFFICIAL_TO_CAMERA_PX


def recorded_frames(path: Path, reader: Any, *, camera: CameraModel | None, tag_size_m: TagSize,
                    sigma_px: float, warnings: list[str],
                    progress: Callable[[str], None] | None = None) -> Iterator[FrameDetections]:
    """The frames of ``reader``'s detections topic (``reader`` an open log of ``path``).

    A size mismatch of a pose-only detection is said once in ``warnings``.
    """
    if "detections" not in reader.roles:
        from tagloc_cli.logs.typestores import DETECTION_ARRAY_TYPES

        raise LogError(f"log {str(path)!r} has no detections topic of a supported type "
                       f"({', '.join(DETECTION_ARRAY_TYPES)})")
    topic = reader.roles["detections"]
    roles = ["detections"]
    if camera is None and "camera_info" in reader.roles:
        roles.append("camera_info")
    cam = camera
    warned = False
    for ev in reader.events(roles=roles):
        if type(ev).__name__ == "CameraInfoEvent":
            if cam is None:
                with contextlib.suppress(CameraError):  # an uncalibrated driver's zeros
                    cam = CameraModel.from_camera_info_event(ev, f"{path}: {ev.topic} CameraInfo")
            continue
        if progress:
            progress(f"{path}:{topic}@{ev.stamp_ns}")
        dets: list[Detection] = []
        poses: list[TagPoseEstimate | None] = []
        frame_cam = cam
        for t in ev.tags:
            if t.ids:  # a bundle is not a tag
                continue
            size = _size_for(tag_size_m, t.id)
            if t.corners_px is not None:
                d = Detection(t.id, t.corners_px, quad_center(t.corners_px), t.decision_margin,
                              t.hamming, t.family if t.family.startswith("tag") else f"tag{t.family}")
                pose = None
                if cam is not None and size is not None:
                    try:
                        pose = estimate_tag_pose(d, cam, size, sigma_px=sigma_px)
                    except DegenerateTagError:
                        pose = None
                dets.append(d)
                poses.append(pose)
                continue
            if t.T_cam_tag is None:
                continue
            msg_size = t.size_m if math.isfinite(t.size_m) and t.size_m > 0 else size
            size = size if size is not None else msg_size
            T = np.array(t.T_cam_tag, dtype=np.float64)
            if size is not None and msg_size is not None and abs(size - msg_size) > 0.005 * size:
                T[:3, 3] *= size / msg_size
                if not warned:
                    warned = True
                    warnings.append(f"detections on {topic!r}: tag {t.id} has size {msg_size:g} m, "
                                    f"{size:g} m was given; the recorded poses are scaled by "
                                    f"{size / msg_size:.4g}")
            if size is None:
                continue
            frame_cam = frame_cam or reference_camera()
            c = project_corners(T, size, frame_cam)
            dets.append(Detection(t.id, c, quad_center(c), t.decision_margin, t.hamming))
            cov = t.cov if t.cov is not None and np.any(t.cov) else pose_only_covariance(
                T, size, sigma_px, float(frame_cam.K[0, 0]))
            poses.append(TagPoseEstimate(t.id, size, T, 0.0, T, math.inf, False, cov,
                                         sigma_px=sigma_px))
        yield FrameDetections(source=f"{path}:{topic}@{ev.stamp_ns}", detections=dets, poses=poses,
                              width=frame_cam.width if frame_cam else 0,
                              height=frame_cam.height if frame_cam else 0, log_path=str(path),
                              topic=topic, stamp_ns=int(ev.stamp_ns), frame_id=ev.frame_id,
                              camera=frame_cam)


def frames_of_inputs(inputs: list[Path], detector: Any, *, tag_source: str, camera: CameraModel | None,
                     tag_size_m: TagSize, image_topic: str | None, sigma_px: float,
                     keep_images: bool, warnings: list[str]) -> Iterator[FrameDetections]:
    """``detect_inputs``, with each log's recorded detections instead of its images when
    ``tag_source`` is ``detections``, or ``auto`` and the log has detections and no images."""
    from tagloc_cli.tags.detect import detect_inputs, is_image_path

    if tag_source not in ("auto", "images", "detections"):
        raise LogError(f"--tag-source {tag_source!r}: expected auto, images or detections")
    for p in [Path(x) for x in inputs]:
        if is_image_path(p) or tag_source == "images" or not p.exists():
            yield from detect_inputs([p], detector, camera=camera, tag_size_m=tag_size_m,
                                     image_topic=image_topic, sigma_px=sigma_px,
                                     keep_images=keep_images)
            continue
        from tagloc_cli.logs import open_log

        with open_log(p) as reader:
            use = tag_source == "detections" or ("image" not in reader.roles
                                                 and "detections" in reader.roles)
            if use:
                yield from recorded_frames(p, reader, camera=camera, tag_size_m=tag_size_m,
                                           sigma_px=sigma_px, warnings=warnings)
                continue
        yield from detect_inputs([p], detector, camera=camera, tag_size_m=tag_size_m,
                                 image_topic=image_topic, sigma_px=sigma_px, keep_images=keep_images)
