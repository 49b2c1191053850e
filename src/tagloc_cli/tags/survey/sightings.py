"""Sightings: one map-frame pose per detection of a tag, from the image's robot pose and camera.

``T_map_tag = T_map_base(stamp) · T_base_cam · T_cam_tag``, with the robot pose at the image
stamp (:mod:`tagloc_cli.tags.survey.poses`), the camera mount from the log's TF and PnP on the
detected corners (``tags.pose``); a sighting keeps what the later stages need (both IPPE
solutions, the PnP variances, the undistorted corners and the camera matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.pose import TagPoseEstimate

F64 = NDArray[np.float64]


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
