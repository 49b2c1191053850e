"""The tag survey's orchestration: :func:`survey_tags` runs the stages in order.

Parameters checked, then robot poses (:mod:`.poses`) -> sightings gathered from the log's
images (:mod:`.sightings`) -> per tag: robust aggregate (:mod:`.aggregate`), joint refinement
kept or not (:mod:`.refine`), snapping to the map's wall (:mod:`.snap`), quality flags -> the
result and its tag map (:mod:`.result`). Also :func:`parse_tag_sizes` for ``--tag-sizes``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.errors import LogError, MapError, ParamError
from tagloc_cli.tagmap import TagMap, TagPose
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detect import TagDetector, make_detector
from tagloc_cli.tags.survey.aggregate import AggregateOptions, aggregate_sightings
from tagloc_cli.tags.survey.poses import GROUND_TRUTH, NS_PER_S, ground_truth_poses, run_poses
from tagloc_cli.tags.survey.refine import refine_tag_pose
from tagloc_cli.tags.survey.result import SurveyResult
from tagloc_cli.tags.survey.sightings import Progress, gather_sightings
from tagloc_cli.tags.survey.snap import snap_to_wall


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
    backend: str = "apriltag",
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
    tag_source: str = "auto",
) -> SurveyResult:
    """Survey the tags of ``log_path`` with robot poses from the ground truth or a run folder.

    ``poses`` is ``"ground-truth"`` (the log's ground-truth role, in the map frame) or a
    ``tagloc replay`` run folder. See the package docstring (:mod:`tagloc_cli.tags.survey`)
    for the method. ``tag_source`` (images | detections | auto): where the tags come from
    (``tags.survey.sightings.gather_sightings``).
    """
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
        try:
            robot = ground_truth_poses(log, ground_truth_topic, max_gap_ns)
        except LogError:
            # No ground truth: but when there is no camera either, --poses RUN_DIR (the first
            # error's advice) would not help; say what blocks the survey first.
            from tagloc_cli.tags.survey.sightings import check_tag_source

            check_tag_source(log, image_topic, tag_source)
            raise
    else:
        robot = run_poses(poses, log, max_gap_ns=max_gap_ns)
    det = detector if detector is not None else make_detector(family, backend)
    warnings = list(robot.warnings)

    seen = gather_sightings(log, robot, det, camera=camera, image_topic=image_topic,
                            base_frame=base_frame, tag_size_m=tag_size_m, tag_sizes_m=sizes,
                            sigma_px=sigma_px, max_gap_s=max_gap_s, progress=progress,
                            tag_source=tag_source)
    warnings.extend(seen.warnings)
    by_tag = seen.by_tag
    result = SurveyResult(TagMap(family=det.family, default_size_m=tag_size_m), {},
                          str(log), seen.image_topic, robot.kind, robot.source,
                          n_frames=seen.n_frames,
                          n_frames_with_detections=seen.n_frames_with_detections,
                          n_frames_no_pose=seen.n_frames_no_pose,
                          n_frames_no_camera=seen.n_frames_no_camera,
                          n_frames_no_tf=seen.n_frames_no_tf, n_detections=seen.n_detections,
                          n_sightings=seen.n_sightings, n_degenerate=seen.n_degenerate)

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

