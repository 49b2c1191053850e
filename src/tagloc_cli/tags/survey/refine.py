"""Joint refinement: one tag's 6-DoF map pose fitted to the corners of all its kept sightings.

Levenberg-Marquardt on the Huber-robust corner reprojection errors, robot poses and camera
extrinsics fixed, started from the robust mean (:mod:`tagloc_cli.tags.survey.aggregate`).
Whether the fit is kept is the survey's decision (:func:`tagloc_cli.tags.survey.survey_tags`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.tags.pose import so3_exp, tag_object_points
from tagloc_cli.tags.survey.sightings import Sighting

F64 = NDArray[np.float64]


@dataclass
class RefineResult:
    T_map_tag: F64
    rms_before_px: float
    rms_px: float
    iterations: int
    cov: F64  # (6, 6) Gauss-Newton covariance of [δt, δr] (map frame), sigma_px corner noise


class _JointProblem:
    """Corner residuals of one tag pose in all its sightings, vectorized over sightings."""

    def __init__(self, sightings: list[Sighting]) -> None:
        self.obj = tag_object_points(sightings[0].size_m)  # (4, 3)
        T_cam_map = geo.se3_inverse(np.stack([s.T_map_cam for s in sightings]))
        self.Rc = T_cam_map[:, :3, :3]  # (N, 3, 3)
        self.tc = T_cam_map[:, :3, 3]  # (N, 3)
        K = np.stack([s.K for s in sightings])
        self.fx, self.fy = K[:, 0, 0, None], K[:, 1, 1, None]
        self.skew, self.cx, self.cy = K[:, 0, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
        self.obs = np.stack([s.corners_ideal_px for s in sightings])  # (N, 4, 2)

    def residuals(self, T: F64, jacobian: bool = False) -> tuple[F64, F64 | None, bool]:
        """Residuals (N, 4, 2), Jacobian (N, 4, 2, 6) w.r.t. [δt, δr], all points in front."""
        RX = self.obj @ T[:3, :3].T  # (4, 3) tag corners rotated into the map frame
        Xm = RX + T[:3, 3]
        Xc = np.einsum("nij,kj->nki", self.Rc, Xm) + self.tc[:, None, :]  # (N, 4, 3)
        z = Xc[..., 2]
        front = bool(np.all(z > 1e-6))
        zs = np.where(z > 1e-6, z, 1e-6)
        x, y = Xc[..., 0] / zs, Xc[..., 1] / zs
        u = self.fx * x + self.skew * y + self.cx
        v = self.fy * y + self.cy
        r = np.stack([u, v], axis=-1) - self.obs
        if not jacobian:
            return r, None, front
        # d(u, v)/dXc (N, 4, 2, 3)
        Jp = np.zeros((*z.shape, 2, 3))
        Jp[..., 0, 0] = self.fx / zs
        Jp[..., 0, 1] = self.skew / zs
        Jp[..., 0, 2] = -(self.fx * x + self.skew * y) / zs
        Jp[..., 1, 1] = self.fy / zs
        Jp[..., 1, 2] = -self.fy * y / zs
        # dXc/dδt = Rc; dXc/dδr = -Rc [R X]× (R' = Exp(δr) R, left perturbation in the map).
        dt = np.broadcast_to(self.Rc[:, None], (*z.shape, 3, 3))
        dr = -np.einsum("nij,kjl->nkil", self.Rc, geo.skew(RX))
        J = np.concatenate([Jp @ dt, Jp @ dr], axis=-1)
        return r, J, front


def _huber(norms: F64, delta: float) -> tuple[float, F64]:
    """Huber cost and IRLS weights of corner residual norms."""
    quad = norms <= delta
    cost = np.where(quad, 0.5 * norms**2, delta * (norms - 0.5 * delta))
    w = np.where(quad, 1.0, delta / np.maximum(norms, 1e-12))
    return float(cost.sum()), w


def _perturb(T: F64, delta: F64) -> F64:
    out = T.copy()
    out[:3, :3] = so3_exp(delta[3:]) @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + delta[:3]
    return out


def refine_tag_pose(
    T_init: F64, sightings: list[Sighting], *, huber_px: float = 1.5, sigma_px: float = 1.0,
    max_iterations: int = 50,
) -> RefineResult:
    """Joint least squares of one tag's 6-DoF map pose over the corners of ``sightings``.

    Minimises the Huber-robust sum of squared corner reprojection errors (ideal pixels, each
    sighting's own camera, robot pose and extrinsics fixed) by Levenberg-Marquardt from
    ``T_init``. Close sightings pin the tag down more than far ones, which a plain average of
    per-image PnP poses cannot do.
    """
    prob = _JointProblem(sightings)
    T = np.asarray(T_init, dtype=np.float64).copy()
    r, J, front = prob.residuals(T, jacobian=True)
    assert J is not None
    norms = np.linalg.norm(r, axis=-1)
    rms0 = float(np.sqrt(np.mean(norms**2)))
    cost, w = _huber(norms, huber_px)
    if not front:
        cost = math.inf
    lam = 1e-3
    it = 0
    converged = False
    delta = np.zeros(6)
    for it in range(1, max_iterations + 1):  # noqa: B007 (used after the loop)
        Jf = J.reshape(-1, 6)
        wf = np.repeat(w.reshape(-1), 2)
        H = Jf.T @ (Jf * wf[:, None])
        g = Jf.T @ (wf * r.reshape(-1))
        step_taken = False
        while lam < 1e10:
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
            try:
                delta = np.asarray(-np.linalg.solve(A, g), dtype=np.float64)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            T_new = _perturb(T, delta)
            r_new, J_new, front_new = prob.residuals(T_new, jacobian=True)
            assert J_new is not None
            n_new = np.linalg.norm(r_new, axis=-1)
            c_new, w_new = _huber(n_new, huber_px)
            if front_new and c_new <= cost:
                T, r, J, w, norms = T_new, r_new, J_new, w_new, n_new
                converged = cost - c_new <= 1e-12 * max(cost, 1.0)
                cost = c_new
                lam = max(lam / 10.0, 1e-9)
                step_taken = True
                break
            lam *= 10.0
        if not step_taken or converged or float(np.linalg.norm(delta)) < 1e-10:
            break
    Jf = J.reshape(-1, 6)
    wf = np.repeat(w.reshape(-1), 2)
    H = Jf.T @ (Jf * wf[:, None])
    cov = np.asarray(np.linalg.pinv(H) * sigma_px**2, dtype=np.float64)
    return RefineResult(T, rms0, float(np.sqrt(np.mean(norms**2))), it, cov)
