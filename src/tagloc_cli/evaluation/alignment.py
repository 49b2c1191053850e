"""Aligning an estimate onto the ground truth before measuring errors (optional).

- ``none`` (the default): the estimate is compared as it is. Localization in a known map must
  report its error in the map frame; aligning it away would hide a constant offset.
- ``origin``: one rigid SE(2) transform moves the first matched estimate pose exactly onto the
  ground truth at the same stamp (evo ``--align_origin``).
- ``se2``: the rotation (about z) and translation, without scale, that minimise the summed
  squared x, y distances (2D Umeyama / Kabsch); the yaw of every estimate is rotated by the same
  angle. For planar trajectories (z = 0, yaw-only rotation) this equals evo's ``-a`` (SE(3)
  Umeyama without scale).

Every function returns the transform ``T`` (SE(2) ``[tx, ty, theta]``) with
``aligned = T ∘ estimate``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError

F64 = NDArray[np.float64]

AlignMode = Literal["none", "origin", "se2"]
ALIGN_MODES: tuple[str, ...] = ("none", "origin", "se2")


def origin_transform(est_poses: ArrayLike, gt_poses: ArrayLike) -> F64:
    """T with ``T ∘ est[0] == gt[0]``."""
    est = np.asarray(est_poses, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 3)
    if est.shape[0] == 0:
        raise EvaluationError("cannot align at the origin: no matched poses")
    return geometry.se2_ominus(gt[0], est[0])


def se2_umeyama_transform(est_xy: ArrayLike, gt_xy: ArrayLike) -> F64:
    """Least-squares rotation + translation (no scale) taking ``est_xy`` onto ``gt_xy``."""
    src = np.asarray(est_xy, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(gt_xy, dtype=np.float64).reshape(-1, 2)
    if src.shape[0] < 2:
        raise EvaluationError(
            f"cannot align in SE(2): {src.shape[0]} matched pose(s); expected at least 2"
        )
    mu_s = src.mean(axis=0)
    mu_d = dst.mean(axis=0)
    a = src - mu_s
    b = dst - mu_d
    # The 2x2 Kabsch problem has a closed form: the angle maximising sum(b · R a).
    dot = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    spread = float(np.sum(a * a))
    if spread <= 1e-18 * max(1.0, float(np.sum(src * src))) or (dot == 0.0 and cross == 0.0):
        raise EvaluationError(
            "cannot align in SE(2): the matched estimate positions do not spread out "
            "(all at one point), so the rotation is undetermined; use --align origin or none"
        )
    theta = float(np.arctan2(cross, dot))
    c, s = np.cos(theta), np.sin(theta)
    tx = mu_d[0] - (c * mu_s[0] - s * mu_s[1])
    ty = mu_d[1] - (s * mu_s[0] + c * mu_s[1])
    return np.array([tx, ty, theta])


def apply_transform(transform: ArrayLike, poses: ArrayLike) -> F64:
    """``T ∘ poses`` for planar poses (N, 3)."""
    return geometry.se2_compose(np.asarray(transform, np.float64)[None, :], poses)


#: Below this gap two trajectories' extents are never called apart (a robot standing still spans
#: ~0 m: a filter 0.3 m off it is an error to measure, not another frame).
MIN_APART_M = 1.0


def extents_apart(a_xy: ArrayLike, b_xy: ArrayLike) -> tuple[float, float, float] | None:
    """(gap, diameter of a, diameter of b) when the bounding boxes of the positions ``a_xy`` and
    ``b_xy`` are farther apart than either box's diagonal (and than :data:`MIN_APART_M`): two
    trajectories that share no ground at all, as one in another frame (odom for map, a datum
    1000 m off) does; None when they overlap or are near, or either is empty."""
    a = np.asarray(a_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b_xy, dtype=np.float64).reshape(-1, 2)
    if not (len(a) and len(b)):
        return None
    a_lo, a_hi, b_lo, b_hi = a.min(axis=0), a.max(axis=0), b.min(axis=0), b.max(axis=0)
    gap = float(np.hypot(*np.maximum(0.0, np.maximum(b_lo - a_hi, a_lo - b_hi))))
    da, db = float(np.hypot(*(a_hi - a_lo))), float(np.hypot(*(b_hi - b_lo)))
    return (gap, da, db) if gap > max(da, db, MIN_APART_M) else None


def alignment_transform(mode: str, est_poses: ArrayLike, gt_poses: ArrayLike) -> F64:
    """The transform for ``mode`` (``none`` gives the identity)."""
    if mode == "none":
        return np.zeros(3)
    if mode == "origin":
        return origin_transform(est_poses, gt_poses)
    if mode == "se2":
        e = np.asarray(est_poses, dtype=np.float64).reshape(-1, 3)
        g = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 3)
        return se2_umeyama_transform(e[:, :2], g[:, :2])
    raise EvaluationError(f"alignment {mode!r} unknown; expected one of {list(ALIGN_MODES)}")
