"""A tag's pose in the camera frame refined with a level-base prior (both IPPE solutions).

IPPE gives two candidate poses of a planar tag (the planar-target ambiguity). Each is refined by
least squares on the corner pixels plus a *level-base prior*: base_link's roll and pitch in the
map are 0 ± ``sigma_tilt_rad`` (the robot drives on a floor). The mirror solution of a wall tag
implies a base tilted by 0.1-0.6 rad, so the prior tells the two apart where the pixels alone
cannot (oblique tags at 2-4 m); the costs of the two decide (:func:`level_tag_fixes`), and only a
gap below ``ambiguity_chi2`` leaves the tag ambiguous. The result is the tag's fix candidates
(eq. 1, :mod:`tagloc_cli.tags.fix`), best first. The tags modules it calls are imported when it
runs, so that importing this module (and :mod:`tagloc_cli.fusion`) does not load OpenCV.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo

F64 = NDArray[np.float64]


def _so3_exp_batch(w: F64) -> F64:
    """Rotation matrices (B, 3, 3) of rotation vectors (B, 3) (Rodrigues' formula)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(th))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(th))[:, None, None]
    out: F64 = np.eye(3)[None] + s * K + c * (K @ K)
    return out


class LevelTagProblem:
    """Least squares for one tag's pose in the camera frame with a level-base prior.

    Unknown: T_cam_tag, perturbed as :func:`tagloc_cli.tags.pose.perturb_pose` does
    (t + δt, Exp(δr) R), so the resulting 6x6 covariance plugs into ``tags.fix`` unchanged.
    Residuals: the 4 corners' reprojection errors whitened by the corner noise (8), and the x, y
    components of base_link's z axis in the map divided by ``sigma_tilt_rad`` (2; none when
    ``sigma_tilt_rad`` is 0). T_map_base = T_map_tag · (T_base_cam · T_cam_tag)⁻¹ (eq. 1).
    """

    def __init__(self, K: F64, corners_ideal_px: F64, obj: F64, whiten: F64, T_map_tag: F64,
                 T_base_cam: F64, sigma_tilt_rad: float) -> None:
        self.fx, self.fy = float(K[0, 0]), float(K[1, 1])
        self.cx, self.cy, self.skew = float(K[0, 2]), float(K[1, 2]), float(K[0, 1])
        self.und = np.asarray(corners_ideal_px, dtype=np.float64).reshape(4, 2)
        self.obj = np.asarray(obj, dtype=np.float64).reshape(4, 3)
        self.whiten = np.asarray(whiten, dtype=np.float64).reshape(4, 2, 2)
        self.R_map_tag = np.asarray(T_map_tag, dtype=np.float64)[:3, :3]
        # base z axis expressed in the camera frame: R_base_camᵀ e_z
        self.z_in_cam = np.asarray(T_base_cam, dtype=np.float64)[:3, :3].T[:, 2]
        self.inv_tilt = 0.0 if sigma_tilt_rad <= 0 else 1.0 / float(sigma_tilt_rad)
        # the Jacobian's constants: W_k · A (pixels from normalized coordinates), [z]x
        A = np.array([[self.fx, self.skew], [0.0, self.fy]])
        self.whiten_A = self.whiten @ A
        self.skew_z = geo.skew(self.z_in_cam)

    @property
    def n_residuals(self) -> int:
        return 8 if self.inv_tilt == 0.0 else 10

    def residuals(self, R: F64, t: F64) -> F64:
        """R (B, 3, 3), t (B, 3) of T_cam_tag -> whitened residuals (B, 8 or 10)."""
        pc = np.einsum("bij,kj->bki", R, self.obj) + t[:, None, :]
        u = pc[..., 0] / pc[..., 2]
        v = pc[..., 1] / pc[..., 2]
        px = np.stack([self.fx * u + self.skew * v + self.cx, self.fy * v + self.cy], axis=-1)
        r = np.einsum("kij,bkj->bki", self.whiten, px - self.und).reshape(R.shape[0], 8)
        if self.inv_tilt == 0.0:
            return np.asarray(r)
        # base z axis in the map = R_map_tag · R_cam_tagᵀ · (R_base_camᵀ e_z)
        tilt = np.einsum("ij,bkj,k->bi", self.R_map_tag, R, self.z_in_cam)
        return np.concatenate([r, tilt[:, :2] * self.inv_tilt], axis=1)

    def _perturb(self, R: F64, t: F64, d: F64) -> tuple[F64, F64]:
        return _so3_exp_batch(d[:, 3:]) @ R[None], t[None] + d[:, :3]

    def jacobian(self, R: F64, t: F64) -> F64:
        """d residuals / d[δt, δr] (8 or 10 x 6) at T_cam_tag = (R, t), in closed form.

        PERF: the solver's cost was its Jacobian by central differences (12 residual evaluations
        through 12 rotation exponentials per iteration); this is the same derivative exactly
        (:meth:`numeric_jacobian` is kept as the reference the tests compare it with, to 1e-6).
        Corner k: q = R·obj_k, p = q + t; d p/dδt = I, d p/dδr = -[q]x (Exp(δr)·q ≈ q + δr x q);
        pixels A·(X/Z, Y/Z) with A = [[fx, skew], [0, fy]]; whitened by W_k. Tilt: R'ᵀ z ≈
        Rᵀ z + Rᵀ [z]x δr, so d b/dδr = R_map_tag Rᵀ [z]x.
        """
        q = self.obj @ R.T  # (4, 3)
        p = q + t
        iz = 1.0 / p[:, 2]
        d_uv = np.zeros((4, 2, 3))  # d (u, v) / d p
        d_uv[:, 0, 0] = iz
        d_uv[:, 1, 1] = iz
        d_uv[:, 0, 2] = -p[:, 0] * iz * iz
        d_uv[:, 1, 2] = -p[:, 1] * iz * iz
        M = self.whiten_A @ d_uv  # (4, 2, 3): d r_k / d p
        J = np.empty((self.n_residuals, 6))
        J[:8, :3] = M.reshape(8, 3)
        J[:8, 3:] = -(M @ geo.skew(q)).reshape(8, 3)
        if self.inv_tilt != 0.0:
            J[8:, :3] = 0.0
            J[8:, 3:] = self.inv_tilt * (self.R_map_tag @ R.T @ self.skew_z)[:2]
        return J

    def numeric_jacobian(self, R: F64, t: F64, h: float = 1e-6) -> F64:
        """:meth:`jacobian` by central differences (the reference)."""
        d = np.zeros((12, 6))
        d[np.arange(6), np.arange(6)] = h
        d[6 + np.arange(6), np.arange(6)] = -h
        rb, tb = self._perturb(R, t, d)
        rr = self.residuals(rb, tb)
        return np.asarray(((rr[:6] - rr[6:]) / (2.0 * h)).T)

    def solve(self, T0: F64, max_iter: int = 20) -> tuple[F64, float, F64]:
        """Levenberg-Marquardt from ``T0``; returns (T_cam_tag, cost = Σ r², 6x6 covariance)."""
        R = np.array(T0[:3, :3], dtype=np.float64)
        t = np.array(T0[:3, 3], dtype=np.float64)
        r = self.residuals(R[None], t[None])[0]
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(max_iter):
            J = self.jacobian(R, t)
            H = J.T @ J
            g = J.T @ r
            done = False
            while True:
                try:
                    step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
                except np.linalg.LinAlgError:
                    step = np.zeros(6)
                Rn, tn = self._perturb(R, t, step[None])
                if tn[0, 2] > 0:
                    rn = self.residuals(Rn, tn)[0]
                    cn = float(rn @ rn)
                    if cn <= cost:
                        done = (cost - cn) <= 1e-6 * max(cost, 1e-2) or float(np.abs(step).max()) < 1e-9
                        R, t, r, cost = Rn[0], tn[0], rn, cn
                        lam = max(lam * 0.1, 1e-9)
                        break
                lam *= 10.0
                if lam > 1e8:
                    done = True
                    break
            if done:
                break
        J = self.jacobian(R, t)
        info = J.T @ J
        try:
            cov = np.linalg.inv(0.5 * (info + info.T))
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(info, hermitian=True)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        return T, cost, 0.5 * (cov + cov.T)


def _corner_whitening(camera: Any, corners_camera_px: F64, sigma_px: float) -> F64:
    """(4, 2, 2) matrices W with Wᵀ W = S⁻¹, S the corner noise after undistortion."""
    if not camera.has_distortion:
        return np.broadcast_to(np.eye(2) / sigma_px, (4, 2, 2)).copy()
    step = 1e-2
    out = np.empty((4, 2, 2))
    for k in range(2):
        d = np.zeros(2)
        d[k] = step
        out[:, :, k] = (camera.undistort_points(corners_camera_px + d)
                        - camera.undistort_points(corners_camera_px - d)) / (2 * step)
    W = np.empty((4, 2, 2))
    for i in range(4):
        S = sigma_px ** 2 * (out[i] @ out[i].T)
        W[i] = np.linalg.cholesky(np.linalg.inv(S)).T
    return W


@dataclass
class TagObservation:
    """One tag of one frame: its fix candidates (best first) and whether they are ambiguous."""

    tag_id: int
    candidates: list[Any]  # TagFix, 1 or 2
    ambiguous: bool
    cost_gap: float  # cost of the other solution minus the best's (inf: a single solution)


def level_tag_fixes(est: Any, det: Any, camera: Any, T_map_tag: F64, T_base_cam: F64,
                    sigma_px: float, sigma_tilt_rad: float, ambiguity_chi2: float,
                    stamp_ns: int) -> TagObservation:
    """Both IPPE solutions refined with the level-base prior, as fixes, best first.

    DEPARTURE from apriltag_ros and the paper, which use the PnP pose of the tag as it is: the
    pose is the MAP estimate under the level-base prior, and ambiguity is judged on the two
    refined costs (``est.ambiguous``, the pixels-only flag, is not used).
    """
    from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX
    from tagloc_cli.tags.fix import robot_pose_from_tag
    from tagloc_cli.tags.pose import pose_difference, tag_object_points

    if getattr(det, "pose_only", False):  # a recorded pose without corners: nothing to refine
        fix = robot_pose_from_tag(T_map_tag, T_base_cam, est, stamp_ns)
        return TagObservation(int(det.id), [fix], False, math.inf)
    corners = np.asarray(det.corners_px, dtype=np.float64).reshape(4, 2) + OFFICIAL_TO_CAMERA_PX
    und = camera.undistort_points(corners)
    problem = LevelTagProblem(camera.K, und, tag_object_points(est.size_m),
                              _corner_whitening(camera, corners, sigma_px), T_map_tag, T_base_cam,
                              sigma_tilt_rad)
    starts = [est.T_cam_tag]
    if math.isfinite(est.alt_reprojection_error_px):
        starts.append(est.alt_T_cam_tag)
    sols = sorted((problem.solve(T0) for T0 in starts), key=lambda s: s[1])
    T1, c1, cov1 = sols[0]
    fixes = [robot_pose_from_tag(T_map_tag, T_base_cam,
                                 dataclasses.replace(est, T_cam_tag=T1, cov_cam_tag=cov1), stamp_ns)]
    gap = math.inf
    if len(sols) > 1:
        T2, c2, cov2 = sols[1]
        d = pose_difference(T2, T1)
        same = float(d @ np.linalg.solve(cov1 + 1e-12 * np.eye(6), d)) < 1.0
        if not same:
            gap = c2 - c1
            fixes.append(robot_pose_from_tag(
                T_map_tag, T_base_cam, dataclasses.replace(est, T_cam_tag=T2, cov_cam_tag=cov2),
                stamp_ns))
    ambiguous = gap < ambiguity_chi2
    return TagObservation(int(det.id), fixes if ambiguous else fixes[:1], bool(ambiguous), gap)
