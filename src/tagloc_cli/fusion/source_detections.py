"""Recorded detections as a tag source: the second :class:`~.source.DetectionSource`.

Frames are the messages of the log's ``detections`` role (``logs.events.DetectionsEvent``), of
one of three types:

- ROS2 ``apriltag_msgs/msg/AprilTagDetectionArray`` (the ROS2 apriltag_ros node): corners, no
  pose. Pose and covariance come from tagloc's own IPPE with the log's CameraInfo, exactly as for
  images (``tags.pose.estimate_tag_pose``), with the tag map's size.
- ``isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray``: corners and a pose. With a
  CameraInfo the corners are used as for images (so every corner source is treated alike); without
  one, the message's pose, as a pose-only detection.
- ROS1 ``apriltag_ros/AprilTagDetectionArray``: ids, sizes, pose with covariance; no corners.
  A bundle (several ids in one detection) is not one tag: skipped and counted.

Pose-only detections (no corners, or corners and no CameraInfo) keep the message's covariance
when it is not all zero, and their pose is then used as recorded. A zero covariance (apriltag_ros
leaves it unset) gets the model of :mod:`tagloc_cli.tags.recorded` (documented there): corners
projected from the recorded pose through the camera (the CameraInfo, else a reference pinhole),
then the image path, so the covariance is the pixel-noise one of that distance and viewing angle
and the level-base refinement applies.

Sizes: a detection whose size differs from the tag map's (more than 0.5 %) is warned once. With
corners, the tag map's size is used (the corners do not depend on it); a pose-only detection's
position is scaled by map size / message size (a pose from a wrong size is off by that ratio
along the line of sight) and the warning says so.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.source import Sighting, camera_and_base_frames
from tagloc_cli.logs.typestores import DETECTION_ARRAY_TYPES
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.recorded import pose_only_estimate, reference_camera

__all__ = ["PoseOnlyDetection", "RecordedSource", "detections_camera"]

F64 = NDArray[np.float64]

_SIZE_TOLERANCE = 0.005


@dataclass
class PoseOnlyDetection(Detection):
    """A recorded detection without corners: ``tags.level`` takes its pose as it is."""

    pose_only: bool = True


class RecordedSource:
    """Detection-array frames: each known tag's pose by IPPE from its corners, or as recorded.

    The same drops (and counters) as :class:`~.source.ImageSource`: unknown id, low decision
    margin, no pose, too far, reprojection error too large (corner detections only).
    """

    role = "detections"
    frame_counter = "detection_frames"

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, counters: Counters,
                 topic: str) -> None:
        self.p = params
        self.tagmap = tagmap
        self.counters = counters
        self.topic = topic
        self.family = params.tag_family or tagmap.family
        self.known_ids = frozenset(tagmap.tags)
        # without a CameraInfo (pose-only logs) the reference camera projects the recorded poses
        self.calibrated = camera is not None
        self.camera: Any = camera if camera is not None else reference_camera()
        self.n_frames = 0
        self.unknown_ids: dict[int, int] = {}

    def is_frame(self, ev: Any) -> bool:
        return type(ev).__name__ == "DetectionsEvent"

    def read(self, ev: Any) -> Iterable[Sighting] | None:
        self.n_frames += 1
        return self._sightings(ev)

    def _size_check(self, tid: int, size_m: float, pose_only: bool) -> float:
        """The factor a pose-only position is scaled by (1 when the sizes agree)."""
        want = self.tagmap.size_of(tid)
        if not math.isfinite(size_m) or size_m <= 0 or abs(size_m - want) <= _SIZE_TOLERANCE * want:
            return 1.0
        how = (f"the positions are scaled by {want / size_m:.4g}" if pose_only
               else "the tag map's size is used with the corners")
        self.counters.warn_once("detections_size_mismatch",
                                f"detections on {self.topic!r}: tag {tid} has size {size_m:g} m, the "
                                f"tag map says {want:g} m; {how}")
        return want / size_m

    def _sightings(self, ev: Any) -> Iterator[Sighting]:
        from tagloc_cli.tags.pose import DegenerateTagError, TagPoseEstimate, estimate_tag_pose

        p = self.p
        self.counters.add("detections", len(ev.tags))
        for tag in ev.tags:
            if tag.ids:
                self.counters.warn_once("detections_bundle", f"detections on {self.topic!r}: tag "
                                        f"bundles (ids {list(tag.ids)}) are not single tags; skipped")
                continue
            if tag.id not in self.known_ids:
                self.unknown_ids[tag.id] = self.unknown_ids.get(tag.id, 0) + 1
                self.counters.add("detections_unknown_id")
                continue
            margin = tag.decision_margin
            if not math.isnan(margin) and margin < p.tag_min_decision_margin:
                self.counters.add("detections_low_margin")
                continue
            size = self.tagmap.size_of(tag.id)
            family = self.family
            if tag.corners_px is not None and self.calibrated:
                self._size_check(tag.id, tag.size_m, pose_only=False)
                det = Detection(tag.id, tag.corners_px, quad_center(tag.corners_px), margin,
                                tag.hamming, family)
                try:
                    # PERF: no pixel-noise covariance: the level-base refinement makes its own
                    est = estimate_tag_pose(det, self.camera, size, sigma_px=p.tag_sigma_px,
                                            covariance=False)
                except DegenerateTagError:
                    self.counters.add("detections_degenerate")
                    continue
                if est.reprojection_error_px > p.tag_max_reprojection_px:
                    self.counters.add("detections_bad_reprojection")
                    continue
            elif tag.T_cam_tag is not None:
                T = np.array(tag.T_cam_tag, dtype=np.float64)
                T[:3, 3] *= self._size_check(tag.id, tag.size_m, pose_only=True)
                if tag.cov is None or not np.any(tag.cov):
                    # the model (tags.recorded): the image path on corners projected from the pose
                    self.counters.add("detections_model_covariance")
                    try:
                        det, est = pose_only_estimate(tag.id, T, size, self.camera, p.tag_sigma_px,
                                                      margin, tag.hamming, covariance=False)
                    except DegenerateTagError:
                        self.counters.add("detections_degenerate")
                        continue
                    det.family = family
                else:
                    det = PoseOnlyDetection(tag.id, np.full((4, 2), np.nan), np.full(2, np.nan),
                                            margin, tag.hamming, family)
                    est = TagPoseEstimate(tag.id, size, T, 0.0, T, math.inf, False,
                                          np.asarray(tag.cov, dtype=np.float64),
                                          decision_margin=margin, sigma_px=p.tag_sigma_px)
            else:  # corners without a camera: from_config refuses that up front
                self.counters.add("detections_no_camera")
                continue
            if est.distance_m > p.tag_max_distance_m:
                self.counters.add("detections_too_far")
                continue
            yield Sighting(det, est)


# ---------------------------------------------------------------------- checks before a fused replay


def detections_camera(config: Any, reader: Any, tf: Any, log: str) -> Any | None:
    """The camera model for the detections (None when they need none); refuses fused mode up front
    for a detections topic of an unknown type, corners without a CameraInfo, or a frame that TF
    does not place on the robot."""
    from tagloc_cli.tags.camera import CameraModel, load_camera_yaml

    topic = detections_topic(reader, log)
    msgtype = reader.topics[topic].msgtype
    camera = None
    if config.camera_info_path is not None:
        camera = load_camera_yaml(config.camera_info_path)
    elif "camera_info" in reader.roles:
        for ev in reader.events(roles={"camera_info"}):
            camera = CameraModel.from_camera_info_event(ev, f"{reader.roles['camera_info']}")
            break
    if camera is None and "apriltag_msgs" in msgtype:
        raise LogError(f"--mode fused: the detections on {topic!r} ({msgtype}) carry corners and no "
                       f"pose, and {log!r} has no CameraInfo; give --camera-info FILE")
    check_detections_tf(config, reader, tf, log)
    return camera


def detections_topic(reader: Any, log: str) -> str:
    """The log's detections topic; LogError naming the supported types when there is none."""
    if "detections" in reader.roles:
        return str(reader.roles["detections"])
    odd = sorted(f"{t} ({i.msgtype})" for t, i in reader.topics.items()
                 if "apriltag" in i.msgtype.lower() or "detection" in t.lower())
    what = f"topics of other types: {odd}" if odd else f"topics: {sorted(reader.topics)}"
    raise LogError(f"log {log!r} has no detections topic of a supported type "
                   f"({', '.join(DETECTION_ARRAY_TYPES)}); {what}")


def check_detections_tf(config: Any, reader: Any, tf: Any, log: str) -> None:
    """Refuse fused mode when the detections' frame cannot be placed on the robot."""
    topic = reader.roles["detections"]
    cam_frame, base = camera_and_base_frames(config, reader, "detections", "detections", log)
    if tf.can_transform(base, cam_frame):
        return
    frames = tf.frames()
    if cam_frame not in frames:
        link = f"{cam_frame!r} is not in TF at all (missing link: {base!r} -> {cam_frame!r})"
    else:
        near = [f for f in frames if f != cam_frame and tf.can_transform(cam_frame, f)]
        link = (f"{cam_frame!r} is joined only to {near} (missing link: from those to "
                f"{base!r})")
    raise LogError(f"--mode fused: no TF from {base!r} to the detections' frame {cam_frame!r} "
                   f"on {topic!r} in {log!r}: {link}; TF frames: {frames}; give --camera-frame "
                   "FRAME")
