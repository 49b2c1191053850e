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
from tagloc_cli.fusion.source import Sighting, apply_ops, camera_and_base_frames
from tagloc_cli.logs.typestores import DETECTION_ARRAY_TYPES
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.families import tagloc_family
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

    def _size_check(self, tid: int, size_m: float, pose_only: bool) -> tuple[float, list[tuple[Any, ...]]]:
        """The factor a pose-only position is scaled by (1 when the sizes agree), and the warning."""
        want = self.tagmap.size_of(tid)
        if not math.isfinite(size_m) or size_m <= 0 or abs(size_m - want) <= _SIZE_TOLERANCE * want:
            return 1.0, []
        how = (f"the positions are scaled by {want / size_m:.4g}" if pose_only
               else "the tag map's size is used with the corners")
        return want / size_m, [("warn", "detections_size_mismatch",
                                f"detections on {self.topic!r}: tag {tid} has size {size_m:g} m, the "
                                f"tag map says {want:g} m; {how}")]

    # A frame is read in two steps: its plan (each tag's drops and what its pose needs, with the
    # counter operations they cause, in order) and the poses. :meth:`_sightings` runs them tag by
    # tag; :meth:`frames_batch` runs the plans of many frames, then every pose at once (PERF:
    # fusion.fixes reads a whole detections topic ahead this way), with the same counts.

    def _plan(self, ev: Any) -> list[tuple[list[tuple[Any, ...]], tuple[Any, ...] | None]]:
        """Per tag of the frame: the counter operations of its checks, and its pose job (None: dropped)."""
        p = self.p
        slots: list[tuple[list[tuple[Any, ...]], tuple[Any, ...] | None]] = [
            ([("add", "detections", len(ev.tags))], None)]
        for tag in ev.tags:
            ops: list[tuple[Any, ...]] = []
            slots.append((ops, None))
            if tag.ids:
                ops.append(("warn", "detections_bundle", f"detections on {self.topic!r}: tag "
                            f"bundles (ids {list(tag.ids)}) are not single tags; skipped"))
                continue
            if tag.family and tagloc_family(tag.family) != self.family:
                # another family's id names another tag (said by fusion.usage when it matters)
                ops.append(("add", "detections_other_family", 1))
                continue
            if tag.id not in self.known_ids:
                ops += [("unknown", tag.id), ("add", "detections_unknown_id", 1)]
                continue
            margin = tag.decision_margin
            if not math.isnan(margin) and margin < p.tag_min_decision_margin:
                ops.append(("add", "detections_low_margin", 1))
                continue
            size = self.tagmap.size_of(tag.id)
            if tag.corners_px is not None and self.calibrated:
                ops += self._size_check(tag.id, tag.size_m, pose_only=False)[1]
                det = Detection(tag.id, tag.corners_px, quad_center(tag.corners_px), margin,
                                tag.hamming, self.family)
                slots[-1] = (ops, ("corners", det, size))
            elif tag.T_cam_tag is not None:
                T = np.array(tag.T_cam_tag, dtype=np.float64)
                scale, size_ops = self._size_check(tag.id, tag.size_m, pose_only=True)
                ops += size_ops
                T[:3, 3] *= scale
                if tag.cov is None or not tag.cov.any():
                    # the model (tags.recorded): the image path on corners projected from the pose
                    ops.append(("add", "detections_model_covariance", 1))
                    slots[-1] = (ops, ("model", tag.id, T, size, margin, tag.hamming))
                else:
                    from tagloc_cli.tags.pose import TagPoseEstimate

                    det = PoseOnlyDetection(tag.id, np.full((4, 2), np.nan), np.full(2, np.nan),
                                            margin, tag.hamming, self.family)
                    est = TagPoseEstimate(tag.id, size, T, 0.0, T, math.inf, False,
                                          np.asarray(tag.cov, dtype=np.float64),
                                          decision_margin=margin, sigma_px=p.tag_sigma_px)
                    slots[-1] = (ops, ("recorded", det, est))
            else:  # corners without a camera: from_config refuses that up front
                ops.append(("add", "detections_no_camera", 1))
        return slots

    def _pose(self, job: tuple[Any, ...], got: tuple[Any, Any] | None = None
              ) -> tuple[list[tuple[Any, ...]], Sighting | None]:
        """A job's sighting (None: dropped) and the counter operations of its drop; ``got``: a
        model job's (det, est) already computed (``pose_only_estimates``), None when degenerate."""
        from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

        p = self.p
        kind = job[0]
        if kind == "corners":
            det, size = job[1], job[2]
            try:
                # PERF: no pixel-noise covariance: the level-base refinement makes its own
                est = estimate_tag_pose(det, self.camera, size, sigma_px=p.tag_sigma_px,
                                        covariance=False)
            except DegenerateTagError:
                return [("add", "detections_degenerate", 1)], None
            if est.reprojection_error_px > p.tag_max_reprojection_px:
                return [("add", "detections_bad_reprojection", 1)], None
        elif kind == "model":
            if got is None:
                return [("add", "detections_degenerate", 1)], None
            det, est = got
            det.family = self.family
        else:
            det, est = job[1], job[2]
        if est.distance_m > p.tag_max_distance_m:
            return [("add", "detections_too_far", 1)], None
        return [], Sighting(det, est)

    def _model(self, job: tuple[Any, ...]) -> tuple[Any, Any] | None:
        from tagloc_cli.tags.pose import DegenerateTagError

        try:
            return pose_only_estimate(job[1], job[2], job[3], self.camera, self.p.tag_sigma_px,
                                      job[4], job[5], covariance=False)
        except DegenerateTagError:
            return None

    def _sightings(self, ev: Any) -> Iterator[Sighting]:
        for ops, job in self._plan(ev):
            apply_ops(self, ops)
            if job is None:
                continue
            drop_ops, sighting = self._pose(job, self._model(job) if job[0] == "model" else None)
            apply_ops(self, drop_ops)
            if sighting is not None:
                yield sighting

    def frames_batch(self, events: list[Any]
                     ) -> list[list[tuple[list[tuple[Any, ...]], Sighting | None]]]:
        """Per frame, per tag: (counter operations, sighting or None), what :meth:`_sightings`
        does to the counters and yields, without doing it (:meth:`replay_ops` does), the pose-only
        model of every frame's tags computed at once (``tags.recorded.pose_only_estimates``)."""
        from tagloc_cli.tags.recorded import pose_only_estimates

        plans = [self._plan(ev) for ev in events]
        jobs = [job for plan in plans for _ops, job in plan if job is not None and job[0] == "model"]
        models = iter(pose_only_estimates([j[1:] for j in jobs], self.camera, self.p.tag_sigma_px))
        out = []
        for plan in plans:
            frame: list[tuple[list[tuple[Any, ...]], Sighting | None]] = []
            for ops, job in plan:
                if job is None:
                    frame.append((ops, None))
                    continue
                drop_ops, sighting = self._pose(job, next(models) if job[0] == "model" else None)
                frame.append((ops + drop_ops, sighting))
            out.append(frame)
        return out

    def replay_ops(self, ops: list[tuple[Any, ...]]) -> None:
        """Apply counter operations :meth:`frames_batch` returned."""
        apply_ops(self, ops)


# ---------------------------------------------------------------------- checks before a fused replay


def detections_camera(config: Any, reader: Any, tf: Any, log: str) -> Any | None:
    """The camera model for the detections (None when they need none); refuses fused mode up front
    for a detections topic of an unknown type, corners without a CameraInfo, or a frame that TF
    does not place on the robot."""
    from tagloc_cli.tags.camera import load_camera_yaml, log_camera

    topic = detections_topic(reader, log)
    msgtype = reader.topics[topic].msgtype
    camera = None
    if config.camera_info_path is not None:
        camera = load_camera_yaml(config.camera_info_path)
    else:
        camera = log_camera(reader)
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
