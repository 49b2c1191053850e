"""The Gaussian pieces of tag fusion: fix likelihood, Mahalanobis distance, sampling around a fix,
the yaw prior on injected particles, and the χ²(3) distribution the adaptive gate uses.

Pure numpy on SE(2) poses ``[x_m, y_m, yaw_rad]`` (yaw residuals wrapped); shared by the fixes
(ambiguity tie-break), the update policy (gate, weighting, injection) and the lost test.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo

F64 = NDArray[np.float64]

# χ² quantile, 1 dof, 99.9 %: the fix's yaw agrees with the filter's.
_YAW_AGREE_CHI2 = 10.83


def fix_log_likelihood(poses: np.ndarray, fix_pose: np.ndarray, fix_cov: np.ndarray) -> np.ndarray:
    """log N(fix; particle, Σ) for every particle (up to a constant), yaw residual wrapped.

    PERF (every accepted fix, over every particle): ``-0.5 * einsum("ni,ij,nj->n", d, Σ⁻¹, d)``
    without einsum's three-operand loop (2.2x faster at 2 000 particles). The same bits: einsum
    sums, from 0, the terms ``(d_i · Σ⁻¹_ij) · d_j`` in the order (0, 0), (0, 1), ..., (2, 2);
    here the nine terms of every particle are rows of a (9, N) array added row after row in that
    order, in place (tests compare both, N = 1 and 2 among them). Not ``add.reduce`` over axis 0:
    at N == 1 its nine values are contiguous and numpy sums them pairwise, not in order (the
    last bit differs in about half the cases)."""
    n = poses.shape[0]
    d = np.empty((3, n), dtype=poses.dtype)  # the residuals, one row per coordinate
    np.subtract(poses[:, 0], fix_pose[0], out=d[0])
    np.subtract(poses[:, 1], fix_pose[1], out=d[1])
    d[2] = geo.wrap_angle(poses[:, 2] - fix_pose[2])
    info = np.linalg.inv(fix_cov)
    terms = d[:, None, :] * info[:, :, None]  # (3, 3, N): d_i · Σ⁻¹_ij
    terms *= d[None, :, :]
    rows = terms.reshape(9, n)
    acc = rows[0] + 0.0  # einsum's start from 0 (a -0.0 term sums to +0.0)
    for r in rows[1:]:
        acc += r
    return -0.5 * acc


def floor_cov(cov: np.ndarray, min_sigma_xy_m: float, min_sigma_yaw_rad: float) -> F64:
    """``cov`` with its x, y and yaw variances raised to the floors (a copy)."""
    c = np.array(cov, dtype=np.float64)
    c[0, 0] = max(c[0, 0], min_sigma_xy_m ** 2)
    c[1, 1] = max(c[1, 1], min_sigma_xy_m ** 2)
    c[2, 2] = max(c[2, 2], min_sigma_yaw_rad ** 2)
    return c


def mahalanobis2(a: np.ndarray, b: np.ndarray, cov: np.ndarray) -> float:
    """(a - b)ᵀ cov⁻¹ (a - b) for SE(2) poses, the yaw difference wrapped."""
    d = np.array([a[0] - b[0], a[1] - b[1], geo.wrap_scalar(float(a[2] - b[2]))])
    return float(d @ np.linalg.solve(cov, d))


def sample_around(fix_pose: np.ndarray, fix_cov: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` poses drawn from N(fix_pose, fix_cov), yaw wrapped."""
    c = 0.5 * (fix_cov + fix_cov.T)
    w, v = np.linalg.eigh(c)
    a = v * np.sqrt(np.maximum(w, 0.0))
    z = rng.standard_normal((n, 3))
    s = fix_pose[None, :] + z @ a.T
    s[:, 2] = geo.wrap_angle(s[:, 2])
    return s


def fuse_yaw_prior(pose: np.ndarray, cov: np.ndarray, yaw_rad: float, yaw_var: float,
                   gate_chi2: float = _YAW_AGREE_CHI2) -> tuple[F64, F64, bool]:
    """The fix N(pose, cov) conditioned on a yaw measurement N(yaw_rad, yaw_var).

    A Kalman update with H = [0, 0, 1]: the yaw moves towards ``yaw_rad`` and x, y follow
    through the fix's own x-yaw / y-yaw correlations. Returns ``(pose, cov, used)``; the fix
    unchanged (``used`` False) when the yaws disagree (innovation² / S > ``gate_chi2``) or the
    prior carries no information.
    """
    pose = np.asarray(pose, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if not (math.isfinite(yaw_var) and yaw_var >= 0.0 and math.isfinite(yaw_rad)):
        return pose.copy(), cov.copy(), False
    s = float(cov[2, 2]) + yaw_var
    if not s > 0.0:
        return pose.copy(), cov.copy(), False
    nu = geo.wrap_scalar(float(yaw_rad - pose[2]))
    if nu * nu / s > gate_chi2:
        return pose.copy(), cov.copy(), False
    k = cov[:, 2] / s
    out = pose + k * nu
    out[2] = geo.wrap_scalar(float(out[2]))
    c = cov - np.outer(k, cov[2, :])
    return out, 0.5 * (c + c.T), True


def chi2_3_cdf(x: float) -> float:
    """CDF of the χ² distribution with 3 degrees of freedom."""
    if x <= 0.0:
        return 0.0
    return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)


@functools.lru_cache(maxsize=256)
def chi2_3_quantile(q: float) -> float:
    """Inverse of :func:`chi2_3_cdf` for q in (0, 1) (bisection; the CDF is monotone).

    PERF: cached (the adaptive gate asks for the same few n / (n + 1) at every fix)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile {q!r} not in (0, 1)")
    lo, hi = 0.0, 1.0
    while chi2_3_cdf(hi) < q:
        hi *= 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if chi2_3_cdf(mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
