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

The stages, in the order data flows through them, one module each:

- :mod:`.poses`: the robot's map pose at any stamp (ground truth, or a replay run);
- :mod:`.sightings`: detections in the log's images, each placed in the map (one
  :class:`Sighting` per detection);
- :mod:`.aggregate`: one tag's sightings -> its robust mean (:class:`TagEstimate`);
- :mod:`.refine`: the joint corner fit of one tag's pose;
- :mod:`.snap`: a tag onto the nearest wall of an occupancy map;
- :mod:`.result`: :class:`SurveyResult`, and :func:`pose_errors` against a true tag map;
- :mod:`.api`: :func:`survey_tags`, which runs them in that order, and :func:`parse_tag_sizes`.

Every public name of the former single module ``tags/survey.py`` is importable from here.
"""

from tagloc_cli.tags.survey.aggregate import (
    AggregateOptions,
    TagEstimate,
    aggregate_sightings,
    chordal_mean_rotation,
    facing_yaw,
)
from tagloc_cli.tags.survey.api import parse_tag_sizes, survey_tags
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
from tagloc_cli.tags.survey.sightings import Progress, Sighting, make_sighting
from tagloc_cli.tags.survey.snap import SnapResult, snap_to_wall

__all__ = [
    "GROUND_TRUTH", "NS_PER_S", "AggregateOptions", "Progress", "RefineResult", "RobotPoses",
    "Sighting", "SnapResult", "SurveyResult", "TagEstimate", "aggregate_sightings",
    "chordal_mean_rotation", "facing_yaw", "ground_truth_poses", "interpolate_planar",
    "make_sighting", "parse_tag_sizes", "pose_errors", "refine_tag_pose", "run_poses",
    "snap_to_wall", "survey_tags",
]
