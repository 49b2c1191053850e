"""The level-base refinement and eq. 1 of many tags at once (the fast path of :mod:`.level`).

PERF: :func:`tagloc_cli.tags.level.level_tag_fixes` refines one tag's two IPPE solutions by a
Levenberg-Marquardt on 10 residuals and 6 unknowns: some 40 numpy calls on 3x3 and 10x6 arrays
per iteration, about 1.4 ms a solve, which made the tag path the replay's largest cost. Here the
same problems are solved side by side: :class:`LevelBatch` runs every problem's own LM (its own
damping, acceptance and stopping, exactly the rules of ``LevelTagProblem.solve``) as one state
machine over arrays of problems, so a pass costs the same few numpy calls whatever the number of
tags. :func:`observations` then does what ``level_tag_fixes`` does with the solutions (order by
cost, the ambiguity test, eq. 1 with its Jacobian) on arrays too. ``level_tag_fixes`` stays the
reference; the tests compare the two (the same fixes to 1e-9: only the rounding of the batched
products differs).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.errors import ParamError
from tagloc_cli.tags.level import TagObservation, _corner_whitening, _so3_exp_batch

F64 = NDArray[np.float64]

_MAX_ITER = 20  # LevelTagProblem.solve's default


@dataclass
class LevelItem:
    """One tag to refine: what :func:`~tagloc_cli.tags.level.level_tag_fixes` takes."""

    est: Any  # TagPoseEstimate
    det: Any  # Detection (``pose_only``: taken as it is)
    camera: Any
    T_map_tag: F64
    T_base_cam: F64
    stamp_ns: int


class LevelBatch:
    """B level-base problems (``LevelTagProblem``'s residuals and Jacobian, batched)."""

    def __init__(self, K: F64, und: F64, obj: F64, whiten: F64, R_map_tag: F64, z_in_cam: F64,
                 sigma_tilt_rad: float) -> None:
        self.fx, self.fy = K[:, 0, 0], K[:, 1, 1]
        self.cx, self.cy, self.skew = K[:, 0, 2], K[:, 1, 2], K[:, 0, 1]
        self.und = und  # (B, 4, 2)
        self.obj = obj  # (B, 4, 3)
        self.whiten = whiten  # (B, 4, 2, 2)
        self.R_map_tag = R_map_tag  # (B, 3, 3)
        self.z_in_cam = z_in_cam  # (B, 3)
        self.inv_tilt = 0.0 if sigma_tilt_rad <= 0 else 1.0 / float(sigma_tilt_rad)
        A = np.zeros((len(K), 2, 2))
        A[:, 0, 0], A[:, 0, 1], A[:, 1, 1] = self.fx, self.skew, self.fy
        self.whiten_A = whiten @ A[:, None]  # (B, 4, 2, 2)
        self.skew_z = geo.skew(z_in_cam)  # (B, 3, 3)
        self.n_res = 8 if self.inv_tilt == 0.0 else 10

    def residuals(self, R: F64, t: F64, ix: NDArray[np.intp]) -> F64:
        """Problems ``ix`` at (R (n, 3, 3), t (n, 3)) -> whitened residuals (n, 8 or 10)."""
        pc = np.einsum("bij,bkj->bki", R, self.obj[ix]) + t[:, None, :]
        u = pc[..., 0] / pc[..., 2]
        v = pc[..., 1] / pc[..., 2]
        px = np.stack([self.fx[ix, None] * u + self.skew[ix, None] * v + self.cx[ix, None],
                       self.fy[ix, None] * v + self.cy[ix, None]], axis=-1)
        r = np.einsum("bkij,bkj->bki", self.whiten[ix], px - self.und[ix]).reshape(len(ix), 8)
        if self.inv_tilt == 0.0:
            return np.asarray(r)
        tilt = np.einsum("bij,bkj,bk->bi", self.R_map_tag[ix], R, self.z_in_cam[ix])
        return np.concatenate([r, tilt[:, :2] * self.inv_tilt], axis=1)

    def jacobian(self, R: F64, t: F64, ix: NDArray[np.intp]) -> F64:
        """d residuals / d[δt, δr] (n, 8 or 10, 6): ``LevelTagProblem.jacobian`` batched."""
        n = len(ix)
        q = np.einsum("bkj,bij->bki", self.obj[ix], R)  # (n, 4, 3)
        p = q + t[:, None, :]
        iz = 1.0 / p[..., 2]
        d_uv = np.zeros((n, 4, 2, 3))
        d_uv[..., 0, 0] = iz
        d_uv[..., 1, 1] = iz
        d_uv[..., 0, 2] = -p[..., 0] * iz * iz
        d_uv[..., 1, 2] = -p[..., 1] * iz * iz
        M = self.whiten_A[ix] @ d_uv  # (n, 4, 2, 3)
        J = np.zeros((n, self.n_res, 6))
        J[:, :8, :3] = M.reshape(n, 8, 3)
        J[:, :8, 3:] = -(M @ geo.skew(q)).reshape(n, 8, 3)
        if self.inv_tilt != 0.0:
            P = self.R_map_tag[ix] @ np.swapaxes(R, 1, 2) @ self.skew_z[ix]
            J[:, 8:, 3:] = self.inv_tilt * P[:, :2]
        return J

    def solve(self, T0: F64) -> tuple[F64, F64, F64]:
        """Every problem's LM from ``T0`` (B, 4, 4): (T_cam_tag (B, 4, 4), cost (B,), cov (B, 6, 6)).

        The rules of ``LevelTagProblem.solve``, per problem: at most 20 outer iterations, each
        recomputing the Jacobian; damped steps tried with λ growing x10 until one lowers the cost
        (λ then x0.1), stopping on a relative decrease below 1e-6, a step below 1e-9 or λ > 1e8.
        """
        B = len(T0)
        R = np.array(T0[:, :3, :3], dtype=np.float64)
        t = np.array(T0[:, :3, 3], dtype=np.float64)
        every = np.arange(B)
        r = self.residuals(R, t, every)
        cost = np.einsum("bi,bi->b", r, r)
        lam = np.full(B, 1e-3)
        outer = np.zeros(B, dtype=np.int64)
        H = np.zeros((B, 6, 6))
        g = np.zeros((B, 6))
        need_j = np.ones(B, dtype=bool)
        active = every.copy()
        while len(active):
            jx = active[need_j[active]]
            if len(jx):
                J = self.jacobian(R[jx], t[jx], jx)
                Jt = np.swapaxes(J, 1, 2)
                H[jx] = Jt @ J
                g[jx] = (Jt @ r[jx][:, :, None])[..., 0]
                need_j[jx] = False
                outer[jx] += 1
            Ha = H[active]
            diag = np.diagonal(Ha, axis1=1, axis2=2)
            A = Ha + (lam[active, None] * (diag + 1e-12))[:, :, None] * np.eye(6)
            step = -_solve6(A, g[active])
            Rn = _so3_exp_batch(step[:, 3:]) @ R[active]
            tn = t[active] + step[:, :3]
            ok = tn[:, 2] > 0
            rn = np.zeros((len(active), self.n_res))
            if ok.any():
                rn[ok] = self.residuals(Rn[ok], tn[ok], active[ok])
            cn = np.einsum("bi,bi->b", rn, rn)
            c0 = cost[active]
            accept = ok & (cn <= c0)
            done = np.zeros(len(active), dtype=bool)
            if accept.any():
                a = active[accept]
                ca, cna = c0[accept], cn[accept]
                small = ((ca - cna) <= 1e-6 * np.maximum(ca, 1e-2)) | (np.abs(step[accept]).max(axis=1) < 1e-9)
                R[a], t[a], r[a], cost[a] = Rn[accept], tn[accept], rn[accept], cna
                lam[a] = np.maximum(lam[a] * 0.1, 1e-9)
                need_j[a] = True
                done[accept] = small | (outer[a] >= _MAX_ITER)
            rej = ~accept
            if rej.any():
                b = active[rej]
                lam[b] *= 10.0
                done[rej] = lam[b] > 1e8
            active = active[~done]
        J = self.jacobian(R, t, every)
        info = np.swapaxes(J, 1, 2) @ J
        cov = _inv6(0.5 * (info + np.swapaxes(info, 1, 2)))
        T = np.zeros((B, 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = t
        T[:, 3, 3] = 1.0
        return T, cost, 0.5 * (cov + np.swapaxes(cov, 1, 2))


def _solve6(A: F64, b: F64) -> F64:
    """Batched ``np.linalg.solve`` (LAPACK per matrix); a singular one gives a zero step, as
    ``LevelTagProblem.solve`` does."""
    try:
        return np.asarray(np.linalg.solve(A, b[..., None])[..., 0])
    except np.linalg.LinAlgError:
        out = np.zeros_like(b)
        for i in range(len(A)):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[i] = np.linalg.solve(A[i], b[i])
        return out


def _inv6(A: F64) -> F64:
    try:
        return np.asarray(np.linalg.inv(A))
    except np.linalg.LinAlgError:
        out = np.empty_like(A)
        for i in range(len(A)):
            try:
                out[i] = np.linalg.inv(A[i])
            except np.linalg.LinAlgError:
                out[i] = np.linalg.pinv(A[i], hermitian=True)
        return out


def _so3_log_batch(R: F64) -> F64:
    """Rotation vectors (B, 3) of rotation matrices (B, 3, 3) (what cv2.Rodrigues gives)."""
    tr = np.trace(R, axis1=1, axis2=2)
    c = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sin(th)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where((s > 1e-12)[:, None], th[:, None] / (2.0 * s[:, None]), 0.5)
    out = w * k
    near_pi = th > math.pi - 1e-6
    for i in np.flatnonzero(near_pi):  # rare: the axis from R + I (cv2 handles this case too)
        import cv2

        out[i] = np.asarray(cv2.Rodrigues(np.asarray(R[i]))[0]).reshape(3)
    return np.asarray(out)


def check_transforms(T: F64, name: str) -> None:
    """``tags.fix._check_se3`` for a stack of transforms (the first bad one named)."""
    ok_shape = T.ndim == 3 and T.shape[1:] == (4, 4)
    if not ok_shape or not np.all(np.isfinite(T)):
        shape = T.shape[1:] if T.ndim == 3 else T.shape
        raise ParamError(f"{name}: expected a finite 4x4 transform, got shape {shape}")
    r = T[:, :3, :3]
    orth = np.abs(r @ np.swapaxes(r, 1, 2) - np.eye(3)).max(axis=(1, 2)) > 1e-6
    if np.any(orth | (np.linalg.det(r) < 0)):
        raise ParamError(f"{name}: rotation part is not a rotation matrix")


def eq1_batch(T_map_tag: F64, T_base_cam: F64, T_cam_tag: F64, cov_cam_tag: F64
              ) -> tuple[F64, F64, F64, F64]:
    """Eq. 1 and its covariance (``tags.fix.robot_pose_from_tag``) for stacks of (B, 4, 4):
    poses (B, 3), covariances (B, 3, 3), z_m (B,), tilt_rad (B,)."""
    cam_base = geo.se3_inverse(T_base_cam)
    T_map_base = T_map_tag @ geo.se3_inverse(T_base_cam @ T_cam_tag)
    R_A = T_map_tag[:, :3, :3]
    R, t = T_cam_tag[:, :3, :3], T_cam_tag[:, :3, 3]
    P = R_A @ np.swapaxes(R, 1, 2)
    w = cam_base[:, :3, 3] - t
    q0 = cam_base[:, :3, 0]
    J = np.zeros((len(P), 3, 6))
    J[:, :2, :3] = -P[:, :2]
    J[:, :2, 3:] = (P @ geo.skew(w))[:, :2]
    m = np.einsum("bij,bj->bi", P, q0)
    G = P @ geo.skew(q0)
    J[:, 2, 3:] = ((m[:, 0, None] * G[:, 1] - m[:, 1, None] * G[:, 0])
                   / (m[:, 0] * m[:, 0] + m[:, 1] * m[:, 1])[:, None])
    cov = J @ cov_cam_tag @ np.swapaxes(J, 1, 2)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    pose = geo.se3_to_se2(T_map_base)
    tilt = np.arccos(np.clip(T_map_base[:, 2, 2], -1.0, 1.0))
    return pose, cov, T_map_base[:, 2, 3], tilt


def observations(items: Sequence[LevelItem], sigma_px: float, sigma_tilt_rad: float,
                 ambiguity_chi2: float) -> list[TagObservation]:
    """``level_tag_fixes`` of every item (one TagObservation each, in order), batched."""
    from tagloc_cli.tags.camera import OFFICIAL_TO_CAMERA_PX
    from tagloc_cli.tags.fix import TagFix
    from tagloc_cli.tags.pose import tag_object_points

    if not items:
        return []
    # The problems: one per IPPE solution of each corner item (``starts`` of level_tag_fixes).
    K, und, obj, whiten, R_mt, z_cam, T0, owner = [], [], [], [], [], [], [], []
    refined = [i for i, it in enumerate(items) if not getattr(it.det, "pose_only", False)]
    # PERF: the corners of an undistorted camera are their own ideal pixels and share one whitening
    plain: dict[int, bool] = {}
    corners_all = (np.asarray([items[i].det.corners_px for i in refined], dtype=np.float64).reshape(-1, 4, 2)
                   + OFFICIAL_TO_CAMERA_PX)
    flat_w = np.broadcast_to(np.eye(2) / sigma_px, (4, 2, 2))
    for n, i in enumerate(refined):
        it = items[i]
        corners = corners_all[n]
        cam = it.camera
        if id(cam) not in plain:
            plain[id(cam)] = not cam.has_distortion
        if plain[id(cam)]:
            u, w = corners, flat_w
        else:
            u, w = cam.undistort_points(corners), _corner_whitening(cam, corners, sigma_px)
        o = tag_object_points(it.est.size_m)
        starts = [it.est.T_cam_tag]
        if math.isfinite(it.est.alt_reprojection_error_px):
            starts.append(it.est.alt_T_cam_tag)
        R_mt_i = np.asarray(it.T_map_tag, dtype=np.float64)[:3, :3]
        z_i = np.asarray(it.T_base_cam, dtype=np.float64)[:3, :3].T[:, 2]
        for T in starts:
            K.append(cam.K)
            und.append(u)
            obj.append(o)
            whiten.append(w)
            R_mt.append(R_mt_i)
            z_cam.append(z_i)
            T0.append(T)
            owner.append(i)
    sol_T = np.zeros((0, 4, 4))
    sol_c = np.zeros(0)
    sol_cov = np.zeros((0, 6, 6))
    if T0:
        batch = LevelBatch(np.asarray(K, dtype=np.float64), np.asarray(und), np.asarray(obj),
                           np.asarray(whiten), np.asarray(R_mt), np.asarray(z_cam), sigma_tilt_rad)
        sol_T, sol_c, sol_cov = batch.solve(np.asarray(T0, dtype=np.float64))
    # Per item: its solutions best first (a stable sort by cost, as sorted() of the reference)
    sols: dict[int, list[int]] = {}
    for k, i in enumerate(owner):
        sols.setdefault(i, []).append(k)
    for i, ks in sols.items():
        if len(ks) == 2 and sol_c[ks[1]] < sol_c[ks[0]]:
            sols[i] = [ks[1], ks[0]]
    # The second solution is a candidate too unless it is the same pose (within the best's cov).
    pairs = [(i, ks[0], ks[1]) for i, ks in sols.items() if len(ks) == 2]
    distinct: dict[int, bool] = {}
    if pairs:
        a = np.array([p[1] for p in pairs])
        b = np.array([p[2] for p in pairs])
        d = np.concatenate([sol_T[b, :3, 3] - sol_T[a, :3, 3],
                            _so3_log_batch(sol_T[b, :3, :3] @ np.swapaxes(sol_T[a, :3, :3], 1, 2))], axis=1)
        x = _solve6(sol_cov[a] + 1e-12 * np.eye(6), d)
        m2 = np.einsum("bi,bi->b", d, x)
        distinct = {p[0]: bool(v >= 1.0) for p, v in zip(pairs, m2, strict=True)}
    # Eq. 1 for every candidate: (item, T_cam_tag, cov) rows.
    rows: list[tuple[int, F64, F64]] = []
    for i, it in enumerate(items):
        if i not in sols:
            rows.append((i, np.asarray(it.est.T_cam_tag, dtype=np.float64),
                         np.asarray(it.est.cov_cam_tag, dtype=np.float64)))
            continue
        ks = sols[i]
        rows.append((i, sol_T[ks[0]], sol_cov[ks[0]]))
        if len(ks) == 2 and distinct[i]:
            rows.append((i, sol_T[ks[1]], sol_cov[ks[1]]))
    T_mt = np.asarray([items[i].T_map_tag for i, _, _ in rows], dtype=np.float64)
    T_bc = np.asarray([items[i].T_base_cam for i, _, _ in rows], dtype=np.float64)
    check_transforms(T_mt, "T_map_tag")
    check_transforms(T_bc, "T_base_cam")
    T_ct = np.asarray([r[1] for r in rows])
    pose, cov, z, tilt = eq1_batch(T_mt, T_bc, T_ct, np.asarray([r[2] for r in rows]))
    dist = np.sqrt(np.einsum("bi,bi->b", T_ct[:, :3, 3], T_ct[:, :3, 3]))
    fixes: dict[int, list[Any]] = {}
    for k, (i, _T, _c) in enumerate(rows):
        est = items[i].est
        fixes.setdefault(i, []).append(TagFix(
            tag_id=int(est.tag_id), stamp_ns=int(items[i].stamp_ns), pose=pose[k], cov=cov[k],
            distance_m=float(dist[k]), reprojection_error_px=float(est.reprojection_error_px),
            ambiguous=bool(est.ambiguous), decision_margin=float(est.decision_margin),
            z_m=float(z[k]), tilt_rad=float(tilt[k])))
    out = []
    for i, it in enumerate(items):
        cands = fixes[i]
        gap = math.inf
        if i in sols and len(sols[i]) == 2 and distinct[i]:
            gap = float(sol_c[sols[i][1]] - sol_c[sols[i][0]])
        ambiguous = gap < ambiguity_chi2
        out.append(TagObservation(int(it.det.id), cands if ambiguous else cands[:1], bool(ambiguous), gap))
    return out
