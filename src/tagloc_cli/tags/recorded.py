"""A log's recorded detections (its ``detections`` role) as :class:`~.detect.FrameDetections`.

What ``tagloc detect LOG`` and ``tag-survey --tag-source detections`` read instead of images:
one frame per detection-array message. Corners (apriltag_msgs, isaac_ros) are kept as recorded
(the official order and pixel convention, as apriltag_ros publishes them) and the pose is
tagloc's own PnP with the CameraInfo (``camera``, else the log's), as for images. A pose-only
detection (ROS1 apriltag_ros) keeps its recorded pose, scaled by the given size over the
message's when they differ (a pose from a wrong size is off by that ratio).

Pose-only covariance model (:func:`pose_only_estimate`). A pose-only detection whose message
covariance is all zero (apriltag_ros leaves it unset) gets the covariance an image detection of
the same tag at the same pose would get: its corners are projected from the recorded pose through
the camera (the CameraInfo, else a reference 640x480 pinhole of focal length
``REFERENCE_FOCAL_PX``) and go through tagloc's own IPPE, whose covariance is the
first-order propagation of isotropic corner noise ``sigma_px`` (``tags.pose``). That is a model of
distance and viewing angle: for a tag of side ``s`` at distance ``d`` seen by a focal length ``f``,
roughly ``σ_lateral ≈ σ d / f``, ``σ_depth ≈ σ d² / (f s)`` and a tilt error that grows as the
tag is seen face-on or edge-on, exactly as the pixels would have said. The pose is the recorded
one (the projected corners reproduce it); IPPE's second solution (the planar ambiguity) comes
with it, so that the fusion's level-base refinement and ambiguity handling work as for images.
A non-zero message covariance is used as it is (ROS order x, y, z, rotation about x, y, z of the
camera frame: the order and left-multiplied camera-frame rotation of ``tags.pose``); the pose is
then taken as recorded, with no refinement.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import CameraError, LogError
from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.detection import Detection, quad_center, quad_centers
from tagloc_cli.tags.families import tagloc_family
from tagloc_cli.tags.pose import DegenerateTagError, TagPoseEstimate, estimate_tag_pose

if TYPE_CHECKING:  # PERF: tags.detect (the detectors) is imported where frames are made, not by
    # a replay from recorded detections, which needs only the pose-only model here
    from tagloc_cli.tags.detect import FrameDetections, TagSize

#: focal length of the reference camera (the covariance model's when there is no CameraInfo)
REFERENCE_FOCAL_PX = 600.0
F64 = NDArray[np.float64]


def reference_camera() -> CameraModel:
    """A 640x480 pinhole of focal length ``REFERENCE_FOCAL_PX``, centred, undistorted (projected
    corners may fall outside its image: they are only a model)."""
    f = REFERENCE_FOCAL_PX
    K = np.array([[f, 0.0, 319.5], [0.0, f, 239.5], [0.0, 0.0, 1.0]])
    return CameraModel(K, np.zeros(5), "plumb_bob", 640, 480)


def project_corners(T_cam_tag: np.ndarray, size_m: float, camera: CameraModel) -> np.ndarray:
    """The official-order corners (official pixel convention) of a tag at ``T_cam_tag``."""
    import cv2

    from tagloc_cli.tags.pose import tag_object_points

    rvec, _ = cv2.Rodrigues(np.asarray(T_cam_tag[:3, :3], dtype=np.float64))
    uv, _ = cv2.projectPoints(tag_object_points(size_m), rvec,
                              np.asarray(T_cam_tag[:3, 3], dtype=np.float64), camera.K, camera.D)
    return np.asarray(uv, dtype=np.float64).reshape(4, 2) - OFFICIAL_TO_CAMERA_PX


def pose_only_estimate(tag_id: int, T_cam_tag: F64, size_m: float, camera: CameraModel,
                       sigma_px: float, margin: float = math.nan, hamming: int = -1,
                       covariance: bool = True) -> tuple[Detection, TagPoseEstimate]:
    """The model of a pose-only detection (module doc): projected corners and their IPPE estimate
    (``covariance``: as :func:`tagloc_cli.tags.pose.estimate_tag_pose`'s).

    Raises ``DegenerateTagError`` for a pose the camera cannot see (behind it, edge-on).
    """
    c = project_corners(T_cam_tag, size_m, camera)
    det = Detection(tag_id, c, quad_center(c), margin, hamming)
    return det, estimate_tag_pose(det, camera, size_m, sigma_px=sigma_px, covariance=covariance)


def pose_only_estimates(tags: list[tuple[int, F64, float, float, int]], camera: CameraModel,
                        sigma_px: float) -> list[tuple[Detection, TagPoseEstimate] | None]:
    """:func:`pose_only_estimate` (``covariance=False``) of many ``(tag_id, T_cam_tag, size_m,
    margin, hamming)`` at once; None where it raises ``DegenerateTagError``.

    PERF: the projection and IPPE (:func:`tagloc_cli.tags.ippe.ippe_square`) batched, for an
    undistorted, skew-free camera and tags in front of it (any other tag goes through
    :func:`pose_only_estimate`). DEPARTURE from :func:`tagloc_cli.tags.pose.estimate_tag_pose`:
    no Levenberg-Marquardt polish of the best solution, which on corners projected without noise
    is already the least-squares pose (both differ from OpenCV's by about 1e-12 m; tests compare).
    """
    from tagloc_cli.tags.ippe import ippe_square
    from tagloc_cli.tags.pose import tag_object_points

    out: list[tuple[Detection, TagPoseEstimate] | None] = [None] * len(tags)
    if not tags:
        return out
    K = camera.K
    fast = not camera.has_distortion and K[0, 1] == 0.0
    T = np.asarray([t[1] for t in tags], dtype=np.float64)
    size = np.asarray([t[2] for t in tags], dtype=np.float64)
    obj = tag_object_points(1.0)[None] * 2.0 * (0.5 * size)[:, None, None]  # the same bits
    pc = np.einsum("bij,bkj->bki", T[:, :3, :3], obj) + T[:, None, :3, 3]
    front = np.all(pc[..., 2] > 1e-9, axis=1) & np.all(np.isfinite(pc), axis=(1, 2)) & fast
    slow = [i for i in range(len(tags)) if not front[i]]
    for i in slow:
        tid, Ti, s, margin, hamming = tags[i]
        try:
            out[i] = pose_only_estimate(tid, Ti, s, camera, sigma_px, margin, hamming, covariance=False)
        except DegenerateTagError:
            out[i] = None
    ix = np.flatnonzero(front)
    if not len(ix):
        return out
    f = np.array([K[0, 0], K[1, 1]])
    c = np.array([K[0, 2], K[1, 2]])
    uv = pc[ix, :, :2] / pc[ix, :, 2:3] * f + c  # ideal pixels, K's convention
    corners = uv - OFFICIAL_TO_CAMERA_PX
    und = corners + OFFICIAL_TO_CAMERA_PX  # estimate_tag_pose's round trip, the same bits
    Ra, ta, Rb, tb = ippe_square(und, K, size[ix])

    def rms(R: F64, t: F64) -> F64:
        q = np.einsum("bij,bkj->bki", R, obj[ix]) + t[:, None, :]
        e = q[..., :2] / q[..., 2:3] * f + c - und
        return np.asarray(np.sqrt(np.mean(np.sum(e * e, axis=2), axis=1)))

    ea, eb = rms(Ra, ta), rms(Rb, tb)
    ok_a = np.isfinite(Ra).all(axis=(1, 2)) & np.isfinite(ta).all(axis=1) & (ta[:, 2] > 0)
    ok_b = np.isfinite(Rb).all(axis=(1, 2)) & np.isfinite(tb).all(axis=1) & (tb[:, 2] > 0)
    centres = quad_centers(corners)
    for n, i in enumerate(ix.tolist()):
        tid, _Ti, s, margin, hamming = tags[i]
        sols = [(e, R, t) for e, R, t, ok in ((ea[n], Ra[n], ta[n], ok_a[n]), (eb[n], Rb[n], tb[n], ok_b[n]))
                if ok]
        if not sols:
            continue
        sols.sort(key=lambda x: float(x[0]))
        best = np.eye(4)
        best[:3, :3], best[:3, 3] = sols[0][1], sols[0][2]
        if len(sols) > 1:
            alt = np.eye(4)
            alt[:3, :3], alt[:3, 3] = sols[1][1], sols[1][2]
            alt_err = float(sols[1][0])
        else:
            alt, alt_err = best.copy(), math.inf
        best_err = float(sols[0][0])
        cn = corners[n].copy()
        det = Detection(tid, cn, centres[n], margin, hamming)
        out[i] = (det, TagPoseEstimate(
            tag_id=int(tid), size_m=float(s), T_cam_tag=best, reprojection_error_px=best_err,
            alt_T_cam_tag=alt, alt_reprojection_error_px=alt_err,
            ambiguous=bool(alt_err <= 1.5 * max(best_err, sigma_px)),
            cov_cam_tag=np.full((6, 6), np.nan), decision_margin=float(margin), hamming=int(hamming),
            sigma_px=float(sigma_px)))
    return out


def recorded_frames(path: Path, reader: Any, *, camera: CameraModel | None, tag_size_m: TagSize,
                    sigma_px: float, warnings: list[str],
                    progress: Callable[[str], None] | None = None) -> Iterator[FrameDetections]:
    """The frames of ``reader``'s detections topic (``reader`` an open log of ``path``).

    A size mismatch of a pose-only detection is said once in ``warnings``.
    """
    from tagloc_cli.tags.detect import FrameDetections, _size_for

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
                              t.hamming, tagloc_family(t.family))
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
            if t.cov is not None and np.any(t.cov):
                c = project_corners(T, size, frame_cam)
                dets.append(Detection(t.id, c, quad_center(c), t.decision_margin, t.hamming))
                poses.append(TagPoseEstimate(t.id, size, T, 0.0, T, math.inf, False, t.cov,
                                             sigma_px=sigma_px))
                continue
            try:
                d, est = pose_only_estimate(t.id, T, size, frame_cam, sigma_px, t.decision_margin,
                                            t.hamming)
            except DegenerateTagError:
                continue
            dets.append(d)
            poses.append(est)
        yield FrameDetections(source=f"{path}:{topic}@{ev.stamp_ns}", detections=dets, poses=poses,
                              width=frame_cam.width if frame_cam else 0,
                              height=frame_cam.height if frame_cam else 0, log_path=str(path),
                              topic=topic, stamp_ns=int(ev.stamp_ns), frame_id=ev.frame_id,
                              camera=frame_cam)


def frames_of_inputs(inputs: list[Path], detector: Any, *, tag_source: str, camera: CameraModel | None,
                     tag_size_m: TagSize, image_topic: str | None, sigma_px: float,
                     keep_images: bool, warnings: list[str],
                     keep_going: bool = False) -> Iterator[FrameDetections]:
    """``detect_inputs``, with each log's recorded detections instead of its images when
    ``tag_source`` is ``detections``, or ``auto`` and the log has detections and no images.
    ``keep_going``: as ``detect_inputs``, an unreadable input is a frame with its error."""
    from tagloc_cli.errors import TaglocError
    from tagloc_cli.tags.detect import detect_inputs, is_image_path

    if tag_source not in ("auto", "images", "detections"):
        raise LogError(f"--tag-source {tag_source!r}: expected auto, images or detections")
    for p in [Path(x) for x in inputs]:
        if is_image_path(p) or tag_source == "images" or not p.exists():
            yield from detect_inputs([p], detector, camera=camera, tag_size_m=tag_size_m,
                                     image_topic=image_topic, sigma_px=sigma_px,
                                     keep_images=keep_images, keep_going=keep_going)
            continue
        from tagloc_cli.logs import open_log

        try:
            opened = open_log(p)
        except TaglocError:
            if not keep_going:
                raise
            # the image path reports the unreadable log as this input's error
            yield from detect_inputs([p], detector, camera=camera, tag_size_m=tag_size_m,
                                     image_topic=image_topic, sigma_px=sigma_px,
                                     keep_images=keep_images, keep_going=True)
            continue
        with opened as reader:
            use = tag_source == "detections" or ("image" not in reader.roles
                                                 and "detections" in reader.roles)
            if use:
                yield from recorded_frames(p, reader, camera=camera, tag_size_m=tag_size_m,
                                           sigma_px=sigma_px, warnings=warnings)
                continue
        yield from detect_inputs([p], detector, camera=camera, tag_size_m=tag_size_m,
                                 image_topic=image_topic, sigma_px=sigma_px, keep_images=keep_images,
                                 keep_going=keep_going)
