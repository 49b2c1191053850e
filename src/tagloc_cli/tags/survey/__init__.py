"""Tag survey: the tag map (where each AprilTag hangs in the map) from a log and robot poses.

For every image with detections, one tag pose in the map per sighting::

    T_map_tag = T_map_base(stamp) · T_base_cam · T_cam_tag

- ``T_map_base``: the robot's planar pose at the image stamp, lifted to 3D with z = 0, either
  interpolated from the log's ground truth (``poses="ground-truth"``) or taken from a
  ``tagloc replay`` run folder (``poses=RUN_DIR``; see :class:`RobotPoses`);
- ``T_base_cam``: the camera mount from the log's TF (base frame -> the image's frame_id);
- ``T_cam_tag``: PnP on the detected corners (``tags.pose``), the official tag frame.

Per tag id the sightings are aggregated robustly (:func:`aggregate_sightings`): sightings
with a large PnP reprojection error are dropped; the planar-ambiguous ones take whichever of
their two PnP solutions agrees with the others; sightings far from the median position or
rotation are dropped; positions are averaged and rotations take their chordal L2 mean (SVD
projection of the summed matrices onto SO(3)), both weighted by the inverse of each
sighting's PnP variance (a tag's depth error grows with the square of its distance).

The mean is then polished (:func:`refine_tag_pose`) by a joint least-squares fit of the tag's
6-DoF map pose to the corners of all its kept sightings (robot poses and extrinsics fixed).
Measured on the simulated corridor log with ground-truth poses (benchmarks/survey_accuracy.py)
this cut the worst position error from 1.6 cm to 0.3 cm and the worst rotation error from
3.5° to 1.5°. The fit is only kept when its corner RMS stays below ``max_refine_rms_px``:
with robot poses that disagree between images (a laser-only replay) no single tag pose fits
the corners, and the fit tilts the tag to share the disagreement out (up to 12° there), so
the robust mean is kept. Finally a tag can be snapped onto the nearest wall of an occupancy
map (:func:`snap_to_wall`).

A tag's *yaw* here is the direction its printed face looks at (its outward normal in the map
plane), the angle :func:`tagloc_cli.tagmap.wall_tag_orientation` takes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.errors import EvaluationError, LogError, MapError, ParamError
from tagloc_cli.tagmap import TagMap, TagPose
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detect import TagDetector, detect_inputs, make_detector
from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose
from tagloc_cli.tags.survey.aggregate import (
    AggregateOptions,
    TagEstimate,
    aggregate_sightings,
    chordal_mean_rotation,
    facing_yaw,
)
from tagloc_cli.tags.survey.poses import (
    GROUND_TRUTH,
    NS_PER_S,
    RobotPoses,
    ground_truth_poses,
    interpolate_planar,
    run_poses,
)
from tagloc_cli.tags.survey.refine import RefineResult, refine_tag_pose
from tagloc_cli.tags.survey.result import SurveyResult, pose_errors
from tagloc_cli.tags.survey.sightings import Sighting, make_sighting
from tagloc_cli.tags.survey.snap import SnapResult, snap_to_wall

#: Progress callback: (frames read so far, frames in the log or None when unknown).
Progress = Callable[[int, int | None], None]


@dataclass
class _Frame:
    stamp_ns: int
    frame_id: str
    camera: CameraModel | None
    detections: list[Any]


def parse_tag_sizes(text: str | None) -> dict[int, float]:
    """``"3=0.16,7=0.25"`` -> ``{3: 0.16, 7: 0.25}`` (ParamError naming the bad item)."""
    out: dict[int, float] = {}
    if not text:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            tid, size = int(key), float(value)
        except ValueError:
            raise ParamError(f"--tag-sizes item {item!r}: expected ID=METRES, e.g. 3=0.16") from None
        if not (size > 0 and math.isfinite(size)):
            raise ParamError(f"--tag-sizes item {item!r}: size must be a positive number of metres")
        out[tid] = size
    return out


def _positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise ParamError(f"{name} {value!r}: expected a positive number")


def survey_tags(
    log_path: Path | str,
    poses: Path | str = GROUND_TRUTH,
    *,
    map_path: Path | str | None = None,
    snap_to_map: bool = False,
    family: str = "tag36h11",
    backend: str = "opencv",
    detector: TagDetector | None = None,
    tag_size_m: float = 0.2,
    tag_sizes_m: Mapping[int, float] | None = None,
    image_topic: str | None = None,
    camera: CameraModel | None = None,
    base_frame: str = "base_link",
    ground_truth_topic: str | None = None,
    min_sightings: int = 5,
    max_spread_m: float = 0.05,
    max_spread_yaw_rad: float = math.radians(5.0),
    refine: bool = True,
    max_refine_rms_px: float = 1.5,
    max_gap_s: float = 1.0,
    sigma_px: float = 1.0,
    aggregate: AggregateOptions | None = None,
    max_snap_m: float = 0.3,
    progress: Progress | None = None,
) -> SurveyResult:
    """Survey the tags of ``log_path`` with robot poses from the ground truth or a run folder.

    ``poses`` is ``"ground-truth"`` (the log's ground-truth role, in the map frame) or a
    ``tagloc replay`` run folder. See the module docstring for the method.
    """
    from tagloc_cli.logs import TfError, open_log

    log = Path(log_path)
    if not log.exists():
        raise LogError(f"log {str(log)!r} does not exist")
    _positive("tag size", tag_size_m)
    sizes = dict(tag_sizes_m or {})
    for tid, s in sizes.items():
        _positive(f"tag size of id {tid}", s)
    _positive("max gap (s)", max_gap_s)
    _positive("max refine RMS (px)", max_refine_rms_px)
    _positive("max spread (m)", max_spread_m)
    _positive("max snap distance (m)", max_snap_m)
    if min_sightings < 1:
        raise ParamError(f"min sightings {min_sightings!r}: expected an integer >= 1")
    if snap_to_map and map_path is None:
        raise ParamError("--snap-to-map needs the occupancy map: pass --map MAP.yaml")
    occ = None
    if map_path is not None:
        from tagloc_cli.maps import load_map

        if not Path(map_path).exists():
            raise MapError(f"map {str(map_path)!r} does not exist")
        occ = load_map(map_path)
    max_gap_ns = round(max_gap_s * NS_PER_S)
    if str(poses) == GROUND_TRUTH:
        robot = ground_truth_poses(log, ground_truth_topic, max_gap_ns)
    else:
        robot = run_poses(poses, log, max_gap_ns=max_gap_ns)
    det = detector if detector is not None else make_detector(family, backend)
    warnings = list(robot.warnings)

    with open_log(log, topics={"image": image_topic} if image_topic else None) as reader:
        topic = reader.topic_for("image")
        total = reader.topics[topic].count
        tf = reader.tf_buffer()
        frames: list[_Frame] = []
        n_frames = 0

        def on_frame(_source: str) -> None:
            nonlocal n_frames
            n_frames += 1
            if progress is not None:
                progress(n_frames, total)

        for fd in detect_inputs([log], det, camera=camera, image_topic=topic,
                                sigma_px=sigma_px, progress=on_frame):
            if fd.detections:
                frames.append(_Frame(int(fd.stamp_ns or 0), str(fd.frame_id or ""), fd.camera,
                                     fd.detections))
        result = SurveyResult(TagMap(family=det.family, default_size_m=tag_size_m), {},
                              str(log), topic, robot.kind, robot.source, n_frames=n_frames,
                              n_frames_with_detections=len(frames))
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
        by_tag: dict[int, list[Sighting]] = {}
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
                size = sizes.get(int(d.id), tag_size_m)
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

    inconsistent: list[int] = []
    for tid in sorted(by_tag):
        est, kept = aggregate_sightings(by_tag[tid], aggregate)
        if refine:
            rr = refine_tag_pose(est.T_map_tag, kept, sigma_px=sigma_px)
            shift = float(np.linalg.norm(rr.T_map_tag[:3, 3] - est.T_map_tag[:3, 3]))
            est.refine_rms_before_px, est.refine_rms_px = rr.rms_before_px, rr.rms_px
            est.refine_shift_m = shift
            if rr.rms_px > max_refine_rms_px:
                # The sightings disagree by more than corner noise: the robot poses (or the
                # extrinsics) are off between images. Corners cannot tell which image is
                # wrong, and the fit then tilts the tag to share out the disagreement (12°
                # on the corridor log with laser-only poses); the robust mean is safer.
                inconsistent.append(tid)
            elif shift <= max(3.0 * est.std_position_m, 0.05):
                est.T_map_tag = rr.T_map_tag
                est.refined = True
            else:
                est.warnings.append(f"joint refinement moved the tag {shift:.3f} m from the "
                                    "mean (more than 3x its spread); mean kept")
                est.flags.append("refine")
        if occ is not None:
            snap = snap_to_wall(est.T_map_tag, occ, max_snap_m=max_snap_m)
            if snap is None:
                est.warnings.append(f"no wall of the map within {max_snap_m:g} m along the "
                                    "tag's normal")
                est.flags.append("no wall")
            else:
                est.wall_offset_m = snap.correction_m
                if snap_to_map:
                    est.T_map_tag = snap.T_map_tag
                    est.snap_correction_m = snap.correction_m
                    est.snap_angle_rad = snap.angle_rad
                    if not snap.wall_direction_known:
                        est.warnings.append("wall direction unclear (corner?); orientation "
                                            "kept")
                        est.flags.append("corner")
        if est.n_used < min_sightings:
            est.warnings.append(f"seen {est.n_used} times (< --min-sightings {min_sightings})")
            est.flags.append("few")
        if est.std_position_m > max_spread_m:
            est.warnings.append(f"position spread {est.std_position_m:.3f} m "
                                f"(> --max-spread-m {max_spread_m:g})")
            est.flags.append("spread")
        if est.std_yaw_rad > max_spread_yaw_rad:
            est.warnings.append(f"yaw spread {math.degrees(est.std_yaw_rad):.1f} deg "
                                f"(> {math.degrees(max_spread_yaw_rad):g} deg)")
            est.flags.append("yaw spread")
        result.tags[tid] = est
        t, q = geo.se3_to_tq(est.T_map_tag)
        result.tagmap.tags[tid] = TagPose(tid, est.size_m, t, q, est.extra())
    if inconsistent:
        warnings.append(
            f"joint refinement not used for {len(inconsistent)} of {len(by_tag)} tags "
            f"({', '.join(map(str, inconsistent))}): their sightings disagree by more than "
            f"{max_refine_rms_px:g} px RMS (robot poses inconsistent between images?); "
            "robust mean kept")
    result.warnings = warnings
    return result


__all__ = [
    "GROUND_TRUTH", "NS_PER_S", "AggregateOptions", "Progress", "RefineResult", "RobotPoses",
    "Sighting", "SnapResult", "SurveyResult", "TagEstimate", "aggregate_sightings",
    "chordal_mean_rotation", "facing_yaw", "ground_truth_poses", "interpolate_planar",
    "make_sighting", "parse_tag_sizes", "pose_errors", "refine_tag_pose", "run_poses",
    "snap_to_wall", "survey_tags",
]
