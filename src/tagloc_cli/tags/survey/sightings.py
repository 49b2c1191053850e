"""Sightings: one map-frame pose per detection of a tag, from the image's robot pose and camera.

``T_map_tag = T_map_base(stamp) · T_base_cam · T_cam_tag``, with the robot pose at the image
stamp (:mod:`tagloc_cli.tags.survey.poses`), the camera mount from the log's TF and PnP on the
detected corners (``tags.pose``); a sighting keeps what the later stages need (both IPPE
solutions, the PnP variances, the undistorted corners and the camera matrix).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import EvaluationError, LogError
from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.detect import TagDetector, detect_inputs
from tagloc_cli.tags.pose import DegenerateTagError, TagPoseEstimate, estimate_tag_pose
from tagloc_cli.tags.survey.poses import NS_PER_S, RobotPoses

F64 = NDArray[np.float64]

#: Progress callback: (frames read so far, frames in the log or None when unknown).
Progress = Callable[[int, int | None], None]


@dataclass
class Sighting:
    """One detection of one tag, with everything needed to place it in the map."""

    tag_id: int
    stamp_ns: int
    size_m: float
    T_map_cam: F64  # (4, 4)
    T_map_tag: F64  # (4, 4) from the chosen PnP solution
    alt_T_map_tag: F64  # (4, 4) from the other IPPE solution
    ambiguous: bool
    reprojection_error_px: float
    distance_m: float
    K: F64  # (3, 3) the camera matrix (OpenCV pixel convention)
    corners_ideal_px: F64  # (4, 2) undistorted corners in K's pixel convention
    var_position_m2: float = 1.0  # trace of the PnP position covariance (1 px corner noise)
    var_rotation_rad2: float = 1.0  # trace of the PnP rotation covariance


def make_sighting(est: TagPoseEstimate, corners_px: F64, camera: CameraModel, T_map_cam: F64,
                  stamp_ns: int) -> Sighting:
    """The map-frame sighting of a PnP estimate (``corners_px`` official convention)."""
    und = camera.undistort_points(np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
                                  + OFFICIAL_TO_CAMERA_PX)
    return Sighting(
        tag_id=int(est.tag_id), stamp_ns=int(stamp_ns), size_m=float(est.size_m),
        T_map_cam=T_map_cam, T_map_tag=T_map_cam @ est.T_cam_tag,
        alt_T_map_tag=T_map_cam @ est.alt_T_cam_tag, ambiguous=bool(est.ambiguous),
        reprojection_error_px=float(est.reprojection_error_px), distance_m=est.distance_m,
        K=camera.K.copy(), corners_ideal_px=und,
        var_position_m2=float(np.trace(est.cov_cam_tag[:3, :3]) / est.sigma_px**2),
        var_rotation_rad2=float(np.trace(est.cov_cam_tag[3:, 3:]) / est.sigma_px**2),
    )


class _Sizes(dict[int, float]):
    """Per-id sizes with a default for the others (what ``tags.recorded`` asks with ``get``)."""

    def __init__(self, sizes: Mapping[int, float], default: float) -> None:
        super().__init__(sizes)
        self.default = default

    def get(self, key: int, default: Any = None) -> Any:
        return super().get(key, self.default)


@dataclass
class _Frame:
    stamp_ns: int
    frame_id: str
    camera: CameraModel | None
    detections: list[Any]


@dataclass
class LogSightings:
    """What :func:`gather_sightings` found in a log: the sightings by tag id, and the counts
    and warnings of what it skipped (the survey copies them into its result)."""

    by_tag: dict[int, list[Sighting]]
    image_topic: str
    n_frames: int = 0
    n_frames_with_detections: int = 0
    n_frames_no_pose: int = 0  # frames with detections outside the poses' time range
    n_frames_no_camera: int = 0  # frames with detections but no intrinsics
    n_frames_no_tf: int = 0  # frames whose camera mount TF could not be looked up
    n_detections: int = 0
    n_sightings: int = 0
    n_degenerate: int = 0  # detections PnP could not solve
    warnings: list[str] = field(default_factory=list)


def _tag_topic(reader: Any, log: Path, tag_source: str) -> tuple[str, bool]:
    """(the topic the tags come from, whether it is recorded detections); a LogError naming
    what is missing when the log has neither."""
    recorded = tag_source == "detections" or (
        tag_source == "auto" and "image" not in reader.roles and "detections" in reader.roles)
    if recorded and "detections" not in reader.roles:
        from tagloc_cli.fusion.source_detections import detections_topic

        detections_topic(reader, str(log))  # raises, naming the supported types
    return (reader.roles["detections"] if recorded else reader.topic_for("image")), recorded


def check_tag_source(log: Path | str, image_topic: str | None, tag_source: str = "auto") -> None:
    """Raise what :func:`gather_sightings` would when ``log`` has no images (or detections) to
    survey from, without reading them."""
    from tagloc_cli.logs import open_log

    with open_log(Path(log), topics={"image": image_topic} if image_topic else None) as reader:
        _tag_topic(reader, Path(log), tag_source)


def gather_sightings(
    log: Path,
    robot: RobotPoses,
    det: TagDetector,
    *,
    camera: CameraModel | None,
    image_topic: str | None,
    base_frame: str,
    tag_size_m: float,
    tag_sizes_m: Mapping[int, float],
    sigma_px: float,
    max_gap_s: float,
    progress: Progress | None,
    tag_source: str = "images",
) -> LogSightings:
    """Detect the tags in every image of ``log`` and place each detection in the map.

    The robot pose at the image stamp (``robot``), the camera mount from the log's TF
    (``base_frame`` -> the image's frame_id) and PnP on the corners (``tag_sizes_m`` per id,
    else ``tag_size_m``) give one :class:`Sighting` per detection. Frames outside the poses,
    without CameraInfo or without the mount TF at their stamp are skipped and counted; a
    LogError / EvaluationError when nothing at all can be placed.

    ``tag_source`` ``detections`` reads the log's recorded detections instead of its images
    (``tags.recorded``); ``auto`` does when the log has detections and no images.
    """
    from tagloc_cli.logs import TfError, open_log

    warnings: list[str] = []
    with open_log(log, topics={"image": image_topic} if image_topic else None) as reader:
        topic, recorded = _tag_topic(reader, log, tag_source)
        total = reader.topics[topic].count
        tf = reader.tf_buffer()
        frames: list[_Frame] = []
        n_frames = 0

        def on_frame(_source: str) -> None:
            nonlocal n_frames
            n_frames += 1
            if progress is not None:
                progress(n_frames, total)

        if recorded:
            from tagloc_cli.tags.recorded import recorded_frames

            found = recorded_frames(log, reader, camera=camera, tag_size_m=_Sizes(tag_sizes_m,
                                    tag_size_m), sigma_px=sigma_px, warnings=warnings,
                                    progress=on_frame)
        else:
            found = detect_inputs([log], det, camera=camera, image_topic=topic, sigma_px=sigma_px,
                                  progress=on_frame)
        for fd in found:
            if fd.detections:
                frames.append(_Frame(int(fd.stamp_ns or 0), str(fd.frame_id or ""), fd.camera,
                                     fd.detections))
        result = LogSightings({}, topic, n_frames=n_frames, n_frames_with_detections=len(frames))
        if not frames:
            raise LogError(
                f"no {det.family} tags detected in {n_frames} frames of image topic {topic!r} "
                f"in {str(log)!r}; wrong --family, or tags too small (under ~15 px) or "
                "blurred?")
        stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
        valid, base_poses = robot.at(stamps)
        result.n_frames_no_pose = int((~valid).sum())
        if not valid.any():
            raise EvaluationError(
                f"poses from {robot.source} cover {robot.describe_range()} but none of the "
                f"{len(frames)} frames with detections ({stamps.min() / NS_PER_S:.3f}.."
                f"{stamps.max() / NS_PER_S:.3f} s) fall inside (or within --max-gap "
                f"{max_gap_s:g} s of pose samples); same log and clock?")
        if result.n_frames_no_pose:
            warnings.append(
                f"{result.n_frames_no_pose} of {len(frames)} frames with detections are outside "
                f"the poses' time range ({robot.describe_range()}) or in a gap longer than "
                f"{max_gap_s:g} s; skipped")
        T_map_base = geo.se3_from_se2(base_poses)
        checked: set[str] = set()
        by_tag = result.by_tag
        for k, fr in enumerate(frames):
            result.n_detections += len(fr.detections)
            if not valid[k]:
                continue
            if fr.camera is None:
                result.n_frames_no_camera += 1
                continue
            if fr.frame_id not in checked:
                if not fr.frame_id:
                    raise LogError(f"images on {topic!r} in {str(log)!r} have an empty "
                                   "frame_id; the camera mount cannot be looked up in TF")
                if not tf.can_transform(base_frame, fr.frame_id):
                    raise LogError(
                        f"no TF from {base_frame!r} to the camera frame {fr.frame_id!r} in "
                        f"{str(log)!r}; frames: {tf.frames()} (choose the robot frame with "
                        "--base-frame)")
                checked.add(fr.frame_id)
            try:
                T_base_cam = tf.lookup(base_frame, fr.frame_id, fr.stamp_ns)
            except TfError:
                result.n_frames_no_tf += 1
                continue
            T_map_cam = T_map_base[k] @ T_base_cam
            for d in fr.detections:
                size = tag_sizes_m.get(int(d.id), tag_size_m)
                try:
                    pnp = estimate_tag_pose(d, fr.camera, size, sigma_px=sigma_px)
                except DegenerateTagError:
                    result.n_degenerate += 1
                    continue
                by_tag.setdefault(int(d.id), []).append(
                    make_sighting(pnp, d.corners_px, fr.camera, T_map_cam, fr.stamp_ns))
                result.n_sightings += 1
        if not by_tag:
            if result.n_frames_no_camera:
                raise LogError(f"no CameraInfo for image topic {topic!r} in {str(log)!r}; "
                               "pass --camera-info CALIBRATION.yaml")
            raise LogError(f"no tag pose could be computed from the {result.n_detections} "
                           f"detections on {topic!r} in {str(log)!r} (TF or PnP failures)")
        if result.n_frames_no_camera:
            warnings.append(f"{result.n_frames_no_camera} frames with detections had no "
                            "CameraInfo yet; skipped")
        if result.n_frames_no_tf:
            warnings.append(f"{result.n_frames_no_tf} frames: camera mount TF not available "
                            "at their stamp; skipped")
        warnings.extend(reader.stats.warnings)
    result.warnings = warnings
    return result
