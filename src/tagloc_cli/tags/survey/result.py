"""What a survey returns (:class:`SurveyResult`: the tag map, per-tag estimates, counts and
warnings), and how far a surveyed tag map is from a true one (:func:`pose_errors`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.tagmap import TagMap
from tagloc_cli.tags.survey.aggregate import TagEstimate


@dataclass
class SurveyResult:
    """What :func:`survey_tags` found; ``tagmap`` is ready for ``save_tagmap``."""

    tagmap: TagMap
    tags: dict[int, TagEstimate]
    log_path: str
    image_topic: str
    poses_kind: str  # "ground-truth", "run", "run+odometry"
    poses_source: str
    n_frames: int = 0
    n_frames_with_detections: int = 0
    n_frames_no_pose: int = 0  # frames with detections outside the poses' time range
    n_frames_no_camera: int = 0  # frames with detections but no intrinsics
    n_frames_no_tf: int = 0  # frames whose camera mount TF could not be looked up
    n_detections: int = 0
    n_sightings: int = 0
    n_degenerate: int = 0  # detections PnP could not solve
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {
            "log": self.log_path, "image_topic": self.image_topic, "poses": self.poses_kind,
            "poses_source": self.poses_source, "frames": self.n_frames,
            "frames_with_detections": self.n_frames_with_detections,
            "frames_without_pose": self.n_frames_no_pose, "detections": self.n_detections,
            "sightings": self.n_sightings, "tags": len(self.tags),
        }


def pose_errors(surveyed: TagMap, truth: TagMap) -> dict[int, tuple[float, float]]:
    """``{id: (position error m, rotation error rad)}`` for ids in both maps."""
    out: dict[int, tuple[float, float]] = {}
    for tid in surveyed.ids():
        if tid not in truth.tags:
            continue
        a, b = surveyed.tags[tid].T_map_tag, truth.tags[tid].T_map_tag
        out[tid] = (float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
                    float(geo.rotation_angle(a[:3, :3].T @ b[:3, :3])))
    return out
