"""The tag fix of the paper's eq. 1: the robot pose in the map from one seen tag.

    ξ_R = ξ_T ⊖ (^Rξ_C ⊕ ^Cξ_T),   i.e.   T_map_base = T_map_tag · (T_base_cam · T_cam_tag)⁻¹

``T_map_tag`` comes from the tag map (official tag frame), ``T_base_cam`` is the camera OPTICAL
frame in base_link (from the log's TF), ``T_cam_tag`` from :func:`tags.pose.estimate_tag_pose`.
The 3-D result is projected onto the plane as ``[x, y, yaw]`` (``geometry.se3_to_se2``) and the
tag pose covariance (6x6, ``tags.pose`` parameterisation) is carried through the chain by its
Jacobian (closed form; central differences as the reference) to a 3x3 covariance of
``[x, y, yaw]`` in the map frame. The tag map and the camera mount are taken as exact.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import ParamError
from tagloc_cli.tags.pose import TagPoseEstimate, perturb_pose

F64 = NDArray[np.float64]

_DIFF_STEP = 1e-6  # metres / radians, for the central differences


@dataclass
class TagFix:
    """One robot pose in the map from the tags of one frame (one tag, or several fused)."""

    tag_id: int  # the tag's id; -1 when several tags were fused (see tag_ids)
    stamp_ns: int  # the image stamp
    pose: F64  # (3,) [x_m, y_m, yaw_rad] of base_link in the map
    cov: F64  # (3, 3) covariance of pose
    distance_m: float  # camera-to-tag distance (the nearest tag when fused)
    reprojection_error_px: float  # (the worst tag when fused)
    ambiguous: bool  # (any tag when fused)
    decision_margin: float  # (the smallest when fused; nan when the detector gives none)
    tag_ids: tuple[int, ...] = ()
    z_m: float = 0.0  # height of base_link in the map implied by the tag (≈ 0 on a flat floor)
    tilt_rad: float = 0.0  # angle between base_link's z and the map's z implied by the tag

    def __post_init__(self) -> None:
        if not self.tag_ids:
            self.tag_ids = (int(self.tag_id),)


def _planar(T_map_base: F64) -> F64:
    return geo.se3_to_se2(T_map_base)


def base_in_map(T_map_tag: F64, T_base_cam: F64, T_cam_tag: F64) -> F64:
    """Eq. 1 in SE(3): T_map_base = T_map_tag · (T_base_cam · T_cam_tag)⁻¹."""
    return geo.se3_ominus(T_map_tag, geo.se3_compose(T_base_cam, T_cam_tag))


def _check_se3(T: F64, name: str) -> F64:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ParamError(f"{name}: expected a finite 4x4 transform, got shape {a.shape}")
    r = a[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
        raise ParamError(f"{name}: rotation part is not a rotation matrix")
    return a


def fix_jacobian(T_map_tag: F64, T_base_cam: F64, T_cam_tag: F64) -> F64:
    """d[x, y, yaw]/d[δt, δr] (3x6) of eq. 1 w.r.t. the tag pose perturbation, in closed form.

    PERF: what :func:`fix_jacobian_numeric` (central differences, twelve 4x4 chains) gives, to
    its own accuracy (tests compare them), in a few small products. With T_cam_tag' = (Exp(δr) R,
    t + δt) and (R_c, t_c) = T_base_cam⁻¹: T_map_base = T_map_tag · T_cam_tag'⁻¹ · T_base_cam⁻¹,
    whose translation is R_A R'ᵀ (t_c - t - δt) + t_A and whose rotation is R_A R'ᵀ R_c, with
    R'ᵀ ≈ Rᵀ (I - [δr]x). So d t/dδt = -R_A Rᵀ, d t/dδr = R_A Rᵀ [t_c - t]x, and the yaw of the
    rotation's first column m (m + R_A Rᵀ [R_c e_x]x δr) moves by (m_x dm_y - m_y dm_x) / (m_x² + m_y²).
    """
    R_A = np.asarray(T_map_tag, dtype=np.float64)[:3, :3]
    R, t = np.asarray(T_cam_tag, dtype=np.float64)[:3, :3], np.asarray(T_cam_tag, dtype=np.float64)[:3, 3]
    cam_base = geo.se3_inverse(T_base_cam)
    P = R_A @ R.T
    w = cam_base[:3, 3] - t
    q0 = cam_base[:3, 0]
    J = np.zeros((3, 6))
    J[:2, :3] = -P[:2]
    J[:2, 3:] = (P @ geo.skew(w))[:2]
    m = P @ q0
    G = P @ geo.skew(q0)
    J[2, 3:] = (m[0] * G[1] - m[1] * G[0]) / (m[0] * m[0] + m[1] * m[1])
    return J


def fix_jacobian_numeric(T_map_tag: F64, T_base_cam: F64, T_cam_tag: F64) -> F64:
    """:func:`fix_jacobian` by central differences (the yaw difference wrapped): the reference."""
    J = np.empty((3, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = _DIFF_STEP
        plus = _planar(base_in_map(T_map_tag, T_base_cam, perturb_pose(T_cam_tag, d)))
        minus = _planar(base_in_map(T_map_tag, T_base_cam, perturb_pose(T_cam_tag, -d)))
        diff = plus - minus
        diff[2] = geo.wrap_angle(diff[2])
        J[:, k] = diff / (2 * _DIFF_STEP)
    return J


def robot_pose_from_tag(
    T_map_tag: F64, T_base_cam: F64, est: TagPoseEstimate, stamp_ns: int = 0
) -> TagFix:
    """The robot pose ``[x, y, yaw]`` in the map, with covariance, from one tag (eq. 1)."""
    T_map_tag = _check_se3(T_map_tag, "T_map_tag")
    T_base_cam = _check_se3(T_base_cam, "T_base_cam")
    T_map_base = base_in_map(T_map_tag, T_base_cam, est.T_cam_tag)
    J = fix_jacobian(T_map_tag, T_base_cam, est.T_cam_tag)
    cov = J @ est.cov_cam_tag @ J.T
    cov = 0.5 * (cov + cov.T)
    return TagFix(
        tag_id=int(est.tag_id), stamp_ns=int(stamp_ns), pose=_planar(T_map_base), cov=cov,
        distance_m=est.distance_m, reprojection_error_px=float(est.reprojection_error_px),
        ambiguous=bool(est.ambiguous), decision_margin=float(est.decision_margin),
        z_m=float(T_map_base[2, 3]),
        tilt_rad=float(np.arccos(np.clip(T_map_base[2, 2], -1.0, 1.0))),
    )


def fixes_for_frame(
    estimates: Sequence[TagPoseEstimate | None],
    tag_poses: Mapping[int, F64],
    T_base_cam: F64,
    stamp_ns: int,
) -> list[TagFix]:
    """A fix for every estimate whose tag is in ``tag_poses`` (id -> T_map_tag)."""
    return [
        robot_pose_from_tag(tag_poses[e.tag_id], T_base_cam, e, stamp_ns)
        for e in estimates
        if e is not None and e.tag_id in tag_poses
    ]


def _information(cov: F64) -> F64:
    c = 0.5 * (cov + cov.T)
    try:
        info = np.linalg.inv(c)
        if np.all(np.isfinite(info)) and np.linalg.cond(c) < 1e14:
            return np.asarray(info, dtype=np.float64)
    except np.linalg.LinAlgError:
        pass
    return np.asarray(np.linalg.pinv(c, hermitian=True), dtype=np.float64)


def combine_fixes(fixes: Sequence[TagFix]) -> TagFix:
    """Information-weighted fusion of fixes from the same frame: every tag seen is used.

    Yaw: the fixes' yaws are first averaged on the circle, weighted by their yaw information
    (1/var); each fix is then linearised about that mean (yaw residuals wrapped) and the
    standard information fusion Λ = ΣΛᵢ, x = Λ⁻¹ ΣΛᵢxᵢ gives the pose, whose yaw is re-wrapped.

    DEPARTURE: the fixes are treated as independent. They share the camera mount and the
    image, so their errors are somewhat correlated and the fused covariance is optimistic
    when many tags are seen; the mount and the tag map are taken as exact in each fix anyway.
    """
    if not fixes:
        raise ParamError("combine_fixes needs at least one fix")
    if len(fixes) == 1:
        return fixes[0]
    stamps = {f.stamp_ns for f in fixes}
    if len(stamps) > 1:
        raise ParamError(f"combine_fixes: fixes come from different frames (stamps {sorted(stamps)})")
    infos = [_information(f.cov) for f in fixes]
    w_yaw = np.array([max(float(L[2, 2]), 0.0) for L in infos])
    if not np.any(w_yaw > 0):
        w_yaw = np.ones(len(fixes))
    yaws = np.array([f.pose[2] for f in fixes])
    ref = math.atan2(float(np.sum(w_yaw * np.sin(yaws))), float(np.sum(w_yaw * np.cos(yaws))))
    total = np.zeros((3, 3))
    vec = np.zeros(3)
    for f, L in zip(fixes, infos, strict=True):
        x = np.array([f.pose[0], f.pose[1], geo.wrap_scalar(float(f.pose[2] - ref))])
        total += L
        vec += L @ x
    cov = _information(total)
    cov = 0.5 * (cov + cov.T)
    mean = cov @ vec
    pose = np.array([mean[0], mean[1], geo.wrap_scalar(float(mean[2] + ref))])
    ids: list[int] = []
    for f in fixes:
        ids.extend(f.tag_ids)
    margins = [f.decision_margin for f in fixes if not math.isnan(f.decision_margin)]
    return TagFix(
        tag_id=-1, stamp_ns=fixes[0].stamp_ns, pose=pose, cov=cov,
        distance_m=min(f.distance_m for f in fixes),
        reprojection_error_px=max(f.reprojection_error_px for f in fixes),
        ambiguous=any(f.ambiguous for f in fixes),
        decision_margin=min(margins) if margins else math.nan,
        tag_ids=tuple(ids),
        z_m=float(np.mean([f.z_m for f in fixes])),
        tilt_rad=max(f.tilt_rad for f in fixes),
    )
