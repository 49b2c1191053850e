"""Tag pose from its four corners (IPPE square PnP) with a covariance from pixel noise.

The pose is the OFFICIAL AprilTag frame (x right, y down, z into the tag) in the camera OPTICAL
frame (z forward, x right, y down). With corners in the official order p0..p3 = tag points
(-1, +1), (+1, +1), (+1, -1), (-1, -1), the object points (-s/2, s/2, 0), (s/2, s/2, 0),
(s/2, -s/2, 0), (-s/2, -s/2, 0) give that frame directly.

Covariance parameterisation (``cov_cam_tag``, 6x6), in this order::

    [tx, ty, tz, rx, ry, rz]

``t`` is the tag origin in the camera optical frame (metres, additive: t_true = t_est + δt).
``r`` is a small rotation vector in the CAMERA frame, LEFT-multiplied:
R_true = Exp(δr) @ R_est, where R = R_cam_tag. This is a perturbation of (t, R) as a product
space, not of the SE(3) Lie algebra: the position block is exactly the covariance of the tag
position in the camera frame, whatever the rotation error.

The covariance is the first-order (Gauss-Newton) propagation of isotropic corner noise
``sigma_px`` (in the raw, distorted image) through the projection:
cov = (Jᵀ W J)⁻¹, J = d(projected corners)/d(δt, δr) (8x6, central differences), W the inverse
of the corner noise after undistortion (σ² I for an undistorted camera, σ² J_u J_uᵀ per corner
otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import ParamError
from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX, CameraModel
from tagloc_cli.tags.detection import Detection

F64 = NDArray[np.float64]

# Condition number of the 6x6 information matrix above which it is treated as singular.
_SINGULAR_COND = 1e12


class DegenerateTagError(ValueError):
    """The corners give no pose (collinear corners, tag behind the camera)."""


@dataclass
class TagPoseEstimate:
    """Pose of one tag in the camera optical frame, with both IPPE solutions."""

    tag_id: int
    size_m: float
    T_cam_tag: F64  # (4, 4) the chosen solution (smaller reprojection error)
    reprojection_error_px: float  # RMS corner distance, ideal (undistorted) pixels
    alt_T_cam_tag: F64  # (4, 4) the other IPPE solution (the planar ambiguity)
    alt_reprojection_error_px: float
    ambiguous: bool  # the other solution explains the corners about as well (see below)
    cov_cam_tag: F64  # (6, 6) over [tx, ty, tz, rx, ry, rz], module docstring
    cov_singular: bool = False  # information matrix was near singular: pinv was used
    decision_margin: float = math.nan
    hamming: int = -1
    sigma_px: float = 1.0

    @property
    def distance_m(self) -> float:
        """Distance from the camera centre to the tag centre."""
        return float(np.linalg.norm(self.T_cam_tag[:3, 3]))

    @property
    def position_m(self) -> F64:
        return self.T_cam_tag[:3, 3].copy()


def tag_object_points(size_m: float) -> F64:
    """Tag corners in the official tag frame, official order (4, 3)."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def so3_exp(w: F64) -> F64:
    """Rotation matrix of the rotation vector ``w`` (3,)."""
    r, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return np.asarray(r, dtype=np.float64)


def so3_log(r: F64) -> F64:
    w, _ = cv2.Rodrigues(np.asarray(r, dtype=np.float64))
    return np.asarray(w, dtype=np.float64).reshape(3)


def perturb_pose(T: F64, delta: F64) -> F64:
    """Apply ``[δt, δr]`` in this module's parameterisation: t + δt, Exp(δr) @ R."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = so3_exp(delta[3:6]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + delta[:3]
    return out


def pose_difference(T: F64, T_ref: F64) -> F64:
    """The ``[δt, δr]`` that takes ``T_ref`` to ``T`` (inverse of :func:`perturb_pose`)."""
    return np.concatenate([T[:3, 3] - T_ref[:3, 3], so3_log(T[:3, :3] @ T_ref[:3, :3].T)])


def _intrinsics(K: F64) -> tuple[F64, F64, F64]:
    """``K``'s focal lengths, principal point and skew row, as :func:`_project_with` takes them."""
    return np.array([K[0, 0], K[1, 1]]), np.array([K[0, 2], K[1, 2]]), np.array([K[0, 1], 0.0])


def _project_with(intr: tuple[F64, F64, F64], T: F64, obj: F64) -> F64:
    # PERF: the intrinsics' three small arrays are built once per tag (estimate_tag_pose
    # projects three poses), not once per projection; the same operations in the same order
    f, c, skew = intr
    pc = obj @ T[:3, :3].T + T[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3]
    return uv * f + c + uv[:, 1:2] * skew


def _rms(a: F64, b: F64) -> float:
    # sum / n is what np.mean computes (the same add.reduce, then one division), without its
    # Python wrapper; math.sqrt and np.sqrt are both the correctly rounded square root
    sq = np.add.reduce((a - b) ** 2, axis=1)
    return math.sqrt(float(np.add.reduce(sq)) / sq.shape[0])


def _rt_to_T(rvec: NDArray[Any], tvec: NDArray[Any]) -> F64:
    T = np.eye(4)
    T[:3, :3] = so3_exp(rvec)  # (OpenCV's rvec: float64 (3, 1), taken as it is)
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def projection_jacobian(K: F64, T: F64, obj: F64, step: float = 1e-6) -> F64:
    """d(projected corners, flattened x0 y0 x1 y1 ...)/d([δt, δr]) by central differences."""
    J = np.empty((2 * len(obj), 6))
    intr = _intrinsics(K)
    for k in range(6):
        d = np.zeros(6)
        d[k] = step
        J[:, k] = (_project_with(intr, perturb_pose(T, d), obj)
                   - _project_with(intr, perturb_pose(T, -d), obj)).ravel() / (2 * step)
    return J


def _undistortion_jacobians(camera: CameraModel, px: F64, step: float = 1e-2) -> F64:
    """(N, 2, 2) d(undistorted)/d(distorted) per point, central differences."""
    n = len(px)
    out = np.empty((n, 2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = step
        plus = camera.undistort_points(px + d)
        minus = camera.undistort_points(px - d)
        out[:, :, k] = (plus - minus) / (2 * step)
    return out


def pose_covariance(
    camera: CameraModel, T: F64, obj: F64, corners_camera_px: F64, sigma_px: float
) -> tuple[F64, bool]:
    """Covariance (6x6) of ``[δt, δr]`` from isotropic noise ``sigma_px`` on raw corners.

    Returns ``(cov, singular)``; ``singular`` says the information matrix was near singular
    and its pseudo-inverse was used.
    """
    J = projection_jacobian(camera.K, T, obj)
    info = np.zeros((6, 6))
    if camera.has_distortion:
        Ju = _undistortion_jacobians(camera, corners_camera_px)
    else:
        Ju = np.broadcast_to(np.eye(2), (len(obj), 2, 2))
    for i in range(len(obj)):
        S = sigma_px**2 * (Ju[i] @ Ju[i].T)
        Ji = J[2 * i: 2 * i + 2]
        info += Ji.T @ np.linalg.solve(S, Ji)
    info = 0.5 * (info + info.T)
    cond = np.linalg.cond(info)
    if not np.isfinite(cond) or cond > _SINGULAR_COND:
        pinv = np.asarray(np.linalg.pinv(info, rcond=1.0 / _SINGULAR_COND, hermitian=True),
                          dtype=np.float64)
        return pinv, True
    cov = np.linalg.inv(info)
    return 0.5 * (cov + cov.T), False


def estimate_tag_pose(
    det: Detection,
    camera: CameraModel,
    size_m: float,
    sigma_px: float = 1.0,
    ambiguity_ratio: float = 1.5,
    refine: bool = True,
    covariance: bool = True,
) -> TagPoseEstimate:
    """Pose of the tag of ``det`` (official tag frame) in the camera optical frame.

    Steps: corners from the official pixel convention to the camera's (-0.5 px), undistorted
    to ideal pinhole pixels, ``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)``; both solutions are
    kept and ranked by RMS reprojection error; the better one is polished by Levenberg-Marquardt
    (``refine``) so that it is the least-squares estimate the covariance describes.

    ``ambiguous`` is set when the other solution's RMS error is at most ``ambiguity_ratio``
    times the larger of the chosen one's error and ``sigma_px`` (frontal or small, far tags).
    Why 1.5: with a near-perfect best fit, alt RMS < 1.5 σ means the alternative's sum of
    squared corner residuals (4 corners) is below 9 σ², a likelihood ratio above about 1 % against
    it, so corner noise of size σ could well have swapped the two. Raises
    :class:`DegenerateTagError` when no pose exists.

    ``covariance=False`` leaves ``cov_cam_tag`` NaN: for callers that replace it (tag fusion's
    level-base refinement, :mod:`tagloc_cli.tags.level`, computes its own), the pixel-noise
    covariance is a third of the estimate's cost.
    """
    if not (size_m > 0 and math.isfinite(size_m)):
        raise ParamError(f"tag size {size_m!r} m: expected a positive number of metres")
    if not (sigma_px > 0 and math.isfinite(sigma_px)):
        raise ParamError(f"sigma_px {sigma_px!r}: expected a positive number of pixels")
    # DEPARTURE from apriltag_ros, which hands the official-convention corners (pixel centre
    # at i + 0.5) straight to a K calibrated in OpenCV's convention (centre at i): a 0.5 px
    # bias, about 1 mrad at f = 500 px. The corners are moved into K's convention first.
    corners = np.asarray(det.corners_px, dtype=np.float64).reshape(4, 2) + OFFICIAL_TO_CAMERA_PX
    und = camera.undistort_points(corners)
    if not np.all(np.isfinite(und)):
        raise DegenerateTagError(f"tag {det.id}: corners cannot be undistorted")
    obj = tag_object_points(size_m)
    K = camera.K
    try:
        n, rvecs, tvecs, _errs = cv2.solvePnPGeneric(
            obj, und.reshape(-1, 1, 2), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error as exc:
        raise DegenerateTagError(f"tag {det.id}: PnP failed ({exc.err})") from None
    if n < 1:
        raise DegenerateTagError(f"tag {det.id}: PnP found no pose")
    sols = [_rt_to_T(r, t) for r, t in zip(rvecs, tvecs, strict=False)]
    sols = [T for T in sols if np.isfinite(T).all() and T[2, 3] > 0]
    if not sols:
        raise DegenerateTagError(f"tag {det.id}: no PnP solution in front of the camera")
    intr = _intrinsics(K)
    errs = [_rms(_project_with(intr, T, obj), und) for T in sols]
    order = np.argsort(errs)
    best = sols[order[0]]
    best_err = errs[order[0]]
    if len(sols) > 1:
        alt, alt_err = sols[order[1]], errs[order[1]]
    else:
        alt, alt_err = best.copy(), math.inf
    if refine:
        r0, _ = cv2.Rodrigues(best[:3, :3])
        r1, t1 = cv2.solvePnPRefineLM(obj, und.reshape(-1, 1, 2), K, None, r0.copy(),
                                      best[:3, 3].reshape(3, 1).copy())
        polished = _rt_to_T(r1, t1)
        err1 = _rms(_project_with(intr, polished, obj), und)
        if np.isfinite(polished).all() and polished[2, 3] > 0 and err1 <= best_err:
            best, best_err = polished, err1
    if covariance:
        cov, singular = pose_covariance(camera, best, obj, corners, sigma_px)
    else:
        cov, singular = np.full((6, 6), np.nan), False
    ambiguous = bool(alt_err <= ambiguity_ratio * max(best_err, sigma_px))
    return TagPoseEstimate(
        tag_id=int(det.id), size_m=float(size_m), T_cam_tag=best,
        reprojection_error_px=float(best_err), alt_T_cam_tag=alt,
        alt_reprojection_error_px=float(alt_err), ambiguous=ambiguous, cov_cam_tag=cov,
        cov_singular=singular, decision_margin=float(det.decision_margin),
        hamming=int(det.hamming), sigma_px=float(sigma_px),
    )
