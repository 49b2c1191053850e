"""Tag fusion: AprilTag fixes into the particle filter (the paper's Algorithm 1, and beyond).

Per filter update (when the odometry gate opens), :class:`TagFusion`:

1. takes the image frames seen since the last update (then clears them), decodes and detects
   only the ones the update needs (``tag_frames``: the newest frame, every frame in the window,
   or every frame as it arrives: the slow path, kept to measure it);
2. estimates each tag's pose in the camera optical frame: IPPE gives two candidate solutions
   (the planar-target ambiguity); each is refined by least squares on the corner pixels plus a
   *level-base prior* (base_link's roll and pitch in the map are 0 ± ``tag_level_sigma_rad``:
   the robot drives on a floor). The mirror solution of a wall tag implies a base tilted by
   0.1-0.6 rad, so the prior tells the two apart where the pixels alone cannot (oblique tags at
   2-4 m); the costs of the two decide, and only a gap below ``tag_ambiguity_chi2`` leaves the
   tag ambiguous. An ambiguous tag takes the solution that agrees with the filter's estimate
   when exactly one does, and is dropped otherwise (``tag_skip_ambiguous``);
3. moves the tag pose into base_link through the log's TF and computes the robot's map pose by
   eq. 1, ξ_R = ξ_T ⊖ (^Rξ_C ⊕ ^Cξ_T) (:mod:`tagloc_cli.tags.fix`); all tags of a frame are
   fused (information-weighted); carries the fix from the image stamp to the scan stamp with
   the odometry increment between them;
4. applies it by ``tag_update``:

   - ``resample`` (the paper): a fraction ``tag_resample_fraction`` of the particles is drawn
     anew around the fix, with the covariance inflated by ``tag_single_inflation`` when the
     frame held one tag (the paper's contribution 2); w_slow / w_fast are reset after an
     injection (the paper's conclusion). Not gated, as in the paper.
   - ``weight``: the fix is a measurement: every particle's log-weight gains
     log N(fix; particle, Σ_fix) in the same update as the laser. Gated. When the filter is
     lost (below), it is re-initialised at the fix, as a new initial pose would.
   - ``hybrid``: weights as ``weight``; when the filter is lost, injects as ``resample``
     instead of re-initialising (the laser may still prefer the old particles).

Injected particles (resample, hybrid) are drawn from the fix fused with the filter's yaw:
DEPARTURE from the paper, which draws them from the fix alone. A tag fix's position error is
mostly the robot's azimuth around the tag, so position and yaw errors are strongly correlated,
and given a better yaw the position is better than its marginal. The filter's yaw (whole-set
circular variance) is a prior on the injected particles' yaw only when the fix's yaw agrees
with it (χ², 1 dof, 99.9 %); otherwise (kidnapped, global start) the fix alone. With nav2's
default motion noise the cloud's own yaw spread is about 0.2 rad, wider than a near tag's
0.03-0.06 rad, so on the sample logs this changes little.

Yaw in ``resample`` mode: once tags pin the position along the corridor, KLD sampling keeps far
fewer particles (about 700 instead of 1600 on corridor_low), and with a 0.2 rad cloud the yaw
of the cluster mean is then noisier than laser-only AMCL's; at a fixed particle count the
resample mode's yaw is better than AMCL's (``benchmarks/fusion_accuracy.py``, case 1b).
``weight`` / ``hybrid`` also use the fix's yaw as a measurement and beat AMCL either way.

Gating (``weight`` and ``hybrid``): a fix whose Mahalanobis distance to the estimate (the
heaviest cluster's mean and covariance, plus the fix's covariance) exceeds ``tag_gate_chi2``
times :meth:`TagFusion.gate_scale` is rejected, so a wrong id or a tag moved since the survey
cannot drag a converged filter away. The scale calibrates the predicted innovation covariance
on the innovations of the accepted fixes (``tag_gate_adaptive``): nav2's defaults predict them
tens of times too large, and an uncalibrated 99.9 % gate lets a 1 m survey error through.
After a global start (nothing accepted yet) there is no estimate to gate against: the first
fix relocalises the filter. The filter counts as *lost* when

- nav2's recovery ratio w_fast / w_slow falls below ``tag_lost_ratio`` (only with
  recovery_alpha_* set), or
- rejected fixes that agree with each other (carried to a common time by odometry) come for at
  least ``tag_lost_s`` and ``tag_lost_fixes`` frames, and either they come from at least two
  different tag ids (a single wrong tag cannot make two ids agree), or from one id while the
  filter had no accepted fix for ``tag_confirm_s`` and no rejected fix of another id since then
  contradicts them. One id alone cannot tell "this tag is wrong" from "the filter is wrong";
  the rule trusts a recently tag-confirmed estimate over one disagreeing tag, and a kidnapping
  is still recovered (after at most ``tag_confirm_s``, or at the second tag id). A given
  initial pose counts as a confirmation at the first update.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError, ParamError, TaglocError

F64 = NDArray[np.float64]

TAG_UPDATES = ("resample", "weight", "hybrid")
TAG_FRAMES = ("latest", "window", "all")

# χ² quantile, 1 dof, 99.9 %: the fix's yaw agrees with the filter's.
_YAW_AGREE_CHI2 = 10.83
# Adaptive gate: innovations of this many recent accepted fixes, once at least _NIS_MIN of them.
_NIS_WINDOW = 32
_NIS_MIN = 8
_NIS_MIN_SCALE = 1e-3  # only against degenerate data; real scales here are 0.01-1


@dataclass
class FusionParams:
    """Tag-fusion parameters (tagloc names; nav2 has none of these)."""

    # DEPARTURE from the paper: hybrid is the default. It beats the paper's plain resampling on
    # every measured case (benchmarks/fusion_accuracy.py) and resists wrong or moved tags;
    # --tag-update resample gives the paper's Algorithm 1 unchanged.
    tag_update: str = "hybrid"  # hybrid | weight | resample (the paper)
    tag_resample_fraction: float = 0.1  # share of particles drawn around a fix
    tag_single_inflation: float = 4.0  # covariance scale for single-tag frames (paper contrib. 2)
    tag_max_distance_m: float = 6.0  # farther detections are ignored
    tag_max_age_s: float = 0.5  # frames older than this at the update are ignored
    tag_min_decision_margin: float = 0.0  # detections below are ignored (nan margin: kept)
    tag_max_reprojection_px: float = 2.0  # PnP solutions worse than this are ignored
    tag_sigma_px: float = 1.0  # corner pixel noise propagated into the fix covariance
    tag_min_sigma_xy_m: float = 0.02  # floor of the fix's position std (mount, map error)
    tag_min_sigma_yaw_rad: float = 0.01  # floor of the fix's yaw std
    tag_level_sigma_rad: float = 0.03  # prior std of base roll/pitch (floor, mount); 0: no prior
    tag_ambiguity_chi2: float = 9.0  # cost gap between the two pose solutions below: ambiguous
    tag_skip_ambiguous: bool = True  # drop ambiguous tags the estimate cannot decide
    tag_yaw_prior: bool = True  # injected particles' yaw fused with the filter's (module doc)
    tag_frames: str = "latest"  # latest | window | all (detect every frame: the slow path)
    tag_gate_chi2: float = 16.27  # Mahalanobis² gate, 3 dof (99.9 %)
    tag_gate_adaptive: bool = True  # scale the gate by the accepted fixes' innovations (doc)
    tag_lost_ratio: float = 0.1  # w_fast / w_slow below this: lost (needs recovery_alpha_*)
    tag_lost_s: float = 1.0  # consistent rejected fixes for this long: lost (see module doc)
    tag_lost_fixes: int = 3  # ... and at least this many frames of them
    tag_confirm_s: float = 10.0  # one tag id overrules a filter confirmed longer ago than this
    tag_detector: str = "opencv"  # opencv | apriltag (pupil-apriltags)
    tag_family: str = ""  # empty: the tag map's family

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> FusionParams:
        names = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key not in names:
                import difflib

                close = difflib.get_close_matches(key, list(names), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ParamError(f"unknown tag-fusion parameter {key!r}{hint}")
            default = getattr(cls, key)
            try:
                if isinstance(default, bool):
                    kwargs[key] = _as_bool(value)
                elif isinstance(default, int):
                    if isinstance(value, float) and not value.is_integer():
                        raise ValueError(value)
                    kwargs[key] = int(value)
                elif isinstance(default, float):
                    kwargs[key] = float(value)
                else:
                    kwargs[key] = str(value)
            except (TypeError, ValueError):
                raise ParamError(f"tag-fusion parameter {key}: expected {type(default).__name__}, "
                                 f"got {value!r}") from None
        p = cls(**kwargs)
        p.validate()
        return p

    def validate(self) -> None:
        if self.tag_update not in TAG_UPDATES:
            raise ParamError(f"tag_update: expected one of {list(TAG_UPDATES)}, got {self.tag_update!r}")
        if self.tag_frames not in TAG_FRAMES:
            raise ParamError(f"tag_frames: expected one of {list(TAG_FRAMES)}, got {self.tag_frames!r}")
        if not 0.0 < self.tag_resample_fraction <= 1.0:
            raise ParamError(f"tag_resample_fraction: expected a number in (0, 1], got "
                             f"{self.tag_resample_fraction}")
        for name in ("tag_single_inflation", "tag_max_distance_m", "tag_max_age_s", "tag_sigma_px",
                     "tag_gate_chi2", "tag_max_reprojection_px"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ParamError(f"{name}: expected a positive number, got {v}")
        for name in ("tag_min_sigma_xy_m", "tag_min_sigma_yaw_rad", "tag_lost_s", "tag_lost_ratio",
                     "tag_level_sigma_rad", "tag_ambiguity_chi2", "tag_confirm_s"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ParamError(f"{name}: expected a non-negative number, got {v}")
        if self.tag_lost_ratio > 1.0:
            raise ParamError(f"tag_lost_ratio: expected a number in [0, 1], got {self.tag_lost_ratio}")
        if self.tag_lost_fixes < 1:
            raise ParamError(f"tag_lost_fixes: expected at least 1, got {self.tag_lost_fixes}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _as_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return bool(value)
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise ValueError(value)


# ---------------------------------------------------------------------- Gaussian pieces


def fix_log_likelihood(poses: np.ndarray, fix_pose: np.ndarray, fix_cov: np.ndarray) -> np.ndarray:
    """log N(fix; particle, Σ) for every particle (up to a constant), yaw residual wrapped."""
    d = np.empty_like(poses)
    d[:, 0] = poses[:, 0] - fix_pose[0]
    d[:, 1] = poses[:, 1] - fix_pose[1]
    d[:, 2] = geo.wrap_angle(poses[:, 2] - fix_pose[2])
    info = np.linalg.inv(fix_cov)
    return -0.5 * np.einsum("ni,ij,nj->n", d, info, d)


def mahalanobis2(a: np.ndarray, b: np.ndarray, cov: np.ndarray) -> float:
    """(a - b)ᵀ cov⁻¹ (a - b) for SE(2) poses, the yaw difference wrapped."""
    d = np.array([a[0] - b[0], a[1] - b[1], float(geo.wrap_angle(a[2] - b[2]))])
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
    nu = float(geo.wrap_angle(yaw_rad - pose[2]))
    if nu * nu / s > gate_chi2:
        return pose.copy(), cov.copy(), False
    k = cov[:, 2] / s
    out = pose + k * nu
    out[2] = float(geo.wrap_angle(out[2]))
    c = cov - np.outer(k, cov[2, :])
    return out, 0.5 * (c + c.T), True


def chi2_3_cdf(x: float) -> float:
    """CDF of the χ² distribution with 3 degrees of freedom."""
    if x <= 0.0:
        return 0.0
    return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)


def chi2_3_quantile(q: float) -> float:
    """Inverse of :func:`chi2_3_cdf` for q in (0, 1) (bisection; the CDF is monotone)."""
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


# ---------------------------------------------------------------------- level-base tag pose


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

    def jacobian(self, R: F64, t: F64, h: float = 1e-6) -> F64:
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


# ---------------------------------------------------------------------- the fusion layer


@dataclass
class _Frame:
    event: Any
    detected: list[TagObservation] | None = None  # once detected (tag_frames == "all")


@dataclass
class _Rejected:
    stamp_ns: int
    tag_ids: frozenset[int]
    pose: F64  # the fix, at stamp_ns
    cov: F64
    odom: F64  # odometry pose at stamp_ns


class TagFusion:
    """Turns image events into tag fixes and applies them to the filter at each update."""

    def __init__(self, params: FusionParams, tagmap: Any, camera: Any | None, tf: Any,
                 camera_frame: str | None, counters: Counters, image_topic: str,
                 global_start: bool = False) -> None:
        from tagloc_cli.tags.detect import make_detector

        self.p = params
        self.tagmap = tagmap
        self.camera = camera
        self.tf = tf
        self.camera_frame = camera_frame
        self.counters = counters
        self.image_topic = image_topic
        family = params.tag_family or tagmap.family
        self.detector = make_detector(family, params.tag_detector)
        self.tag_poses = {tid: t.T_map_tag for tid, t in tagmap.tags.items()}
        self.frames: deque[_Frame] = deque(maxlen=64)
        self.odom: Any = None
        self.base_frame = "base_link"
        self._T_base_cam: dict[str, np.ndarray] = {}
        self._last_tag_ns: int | None = None
        self._unknown_ids: dict[int, int] = {}
        self._rejected: list[_Rejected] = []
        self._nis: deque[float] = deque(maxlen=_NIS_WINDOW)
        # stamp of the last accepted fix (a given initial pose counts as one; a global start not)
        self._confirmed_ns: int | None = None
        self._global_start = bool(global_start)
        self._started = False
        self.fixes_log: list[dict[str, Any]] = []
        self.n_detect_frames = 0
        self.n_lost = 0

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_config(cls, config: Any, reader: Any, tf: Any, occ_map: Any, counters: Counters) -> TagFusion:
        from tagloc_cli.tagmap import load_tagmap
        from tagloc_cli.tags.camera import CameraModel, load_camera_yaml

        params = FusionParams.from_mapping(config.fusion)
        if config.tags_path is None:
            raise ParamError("--mode fused needs --tags TAGMAP.yaml")
        tagmap = load_tagmap(config.tags_path)
        log = str(config.log_path)
        if "image" not in reader.roles:
            raise LogError(f"--mode fused: log {log!r} has no image topic "
                           f"(sensor_msgs/Image or CompressedImage); topics: {sorted(reader.topics)}")
        camera = None
        if config.camera_info_path is not None:
            camera = load_camera_yaml(config.camera_info_path)
        elif "camera_info" in reader.roles:
            for ev in reader.events(roles={"camera_info"}):
                camera = CameraModel.from_camera_info_event(ev, f"{reader.roles['camera_info']}")
                break
        if camera is None:
            raise LogError(f"--mode fused: log {log!r} has no CameraInfo for the images on "
                           f"{reader.roles['image']!r}; give --camera-info FILE (a ROS camera "
                           "calibration YAML)")
        _check_camera_tf(config, reader, tf, log)
        initial = getattr(config, "initial", None)
        return cls(params, tagmap, camera, tf, config.camera_frame, counters, reader.roles["image"],
                   global_start=getattr(initial, "kind", "") == "global")

    def roles(self) -> set[str]:
        return {"image"}

    def bind(self, odom_history: Any, base_frame: str) -> None:
        self.odom = odom_history
        self.base_frame = base_frame

    # ------------------------------------------------------------------ events

    def on_event(self, ev: Any) -> None:
        if type(ev).__name__ != "ImageEvent":
            return
        self.counters.add("images")
        frame = _Frame(ev)
        if self.p.tag_frames == "all":
            frame.detected = self._detect(ev)
        self.frames.append(frame)

    def _camera_T(self, ev: Any) -> np.ndarray | None:
        from tagloc_cli.logs.tf import TfError

        cam_frame = self.camera_frame or ev.frame_id
        if cam_frame in self._T_base_cam:
            return self._T_base_cam[cam_frame]
        try:
            T = self.tf.lookup(self.base_frame, cam_frame, int(ev.stamp_ns))
        except TfError as exc:
            if not self._T_base_cam and self.counters.counts.get("image_no_tf", 0) > 20:
                raise LogError(f"--mode fused: no TF from {self.base_frame!r} to the camera frame "
                               f"{cam_frame!r} ({exc}); give --camera-frame") from None
            self.counters.warn_once("image_no_tf", f"no TF from {self.base_frame!r} to camera frame "
                                    f"{cam_frame!r} for some images; skipped")
            return None
        if self.tf.is_static_chain(self.base_frame, cam_frame):
            self._T_base_cam[cam_frame] = T
        return np.asarray(T)

    def _detect(self, ev: Any) -> list[TagObservation]:
        """Decode one frame, detect, and return its usable tag observations (image stamp)."""
        from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

        try:
            gray = ev.gray()
        except TaglocError:
            self.counters.warn_once("images_corrupt", f"corrupt frames on {self.image_topic!r} were "
                                    "skipped")
            return []
        self.n_detect_frames += 1
        assert self.camera is not None  # from_config refuses fused mode without intrinsics
        T_base_cam = self._camera_T(ev)
        if T_base_cam is None:
            return []
        dets = self.detector.detect(gray)
        self.counters.add("detections", len(dets))
        out: list[TagObservation] = []
        p = self.p
        for det in dets:
            if det.id not in self.tag_poses:
                self._unknown_ids[det.id] = self._unknown_ids.get(det.id, 0) + 1
                self.counters.add("detections_unknown_id")
                continue
            if not math.isnan(det.decision_margin) and det.decision_margin < p.tag_min_decision_margin:
                self.counters.add("detections_low_margin")
                continue
            try:
                est = estimate_tag_pose(det, self.camera, self.tagmap.size_of(det.id), sigma_px=p.tag_sigma_px)
            except DegenerateTagError:
                self.counters.add("detections_degenerate")
                continue
            if est.distance_m > p.tag_max_distance_m:
                self.counters.add("detections_too_far")
                continue
            if est.reprojection_error_px > p.tag_max_reprojection_px:
                self.counters.add("detections_bad_reprojection")
                continue
            obs = level_tag_fixes(est, det, self.camera, self.tag_poses[det.id], T_base_cam,
                                  p.tag_sigma_px, p.tag_level_sigma_rad, p.tag_ambiguity_chi2,
                                  int(ev.stamp_ns))
            if obs.ambiguous:
                self.counters.add("detections_ambiguous")
            out.append(obs)
        return out

    # ------------------------------------------------------------------ per update

    def _frame_fix(self, observations: list[TagObservation], estimate: Any) -> tuple[Any, F64] | None:
        """One fix and its covariance from a frame's tags; ambiguous tags resolved or dropped.

        The covariance of a single-tag frame is inflated by ``tag_single_inflation`` (the
        paper's contribution 2) for every use: injection spread, gate and weighting. For the
        weighting it is also a tempering: the fix is far narrower than nav2's particle cloud
        (yaw 0.03 rad against 0.2 rad with the default alphas), and a likelihood that narrow
        leaves few particles (measured on corridor_low, weight mode, 6 seeds: no inflation
        0.030 m / 0.0093 rad, inflated 0.027 m / 0.0081 rad).
        """
        from tagloc_cli.tags.fix import combine_fixes

        p = self.p
        chosen = []
        for obs in observations:
            if not obs.ambiguous:
                chosen.append(obs.candidates[0])
                continue
            if not p.tag_skip_ambiguous:
                chosen.append(obs.candidates[0])
                continue
            # For fusion the natural tie-break is the filter: take the solution that agrees
            # with the estimate when exactly one does.
            est = estimate()
            agree = [f for f in obs.candidates
                     if mahalanobis2(f.pose, est.pose, np.asarray(est.cluster_cov) + self._floored(f.cov))
                     <= p.tag_gate_chi2]
            if len(agree) == 1:
                self.counters.add("detections_ambiguous_resolved")
                chosen.append(agree[0])
            else:
                self.counters.add("detections_ambiguous_dropped")
        if not chosen:
            return None
        fix = combine_fixes(chosen)
        cov = np.array(fix.cov, dtype=np.float64)
        if len(chosen) == 1:
            cov = cov * p.tag_single_inflation
        return fix, self._floored(cov)

    def _floored(self, cov: F64) -> F64:
        # floors: the tag map and the camera mount are not exact, whatever the pixels say
        p = self.p
        c = np.array(cov, dtype=np.float64)
        c[0, 0] = max(c[0, 0], p.tag_min_sigma_xy_m ** 2)
        c[1, 1] = max(c[1, 1], p.tag_min_sigma_xy_m ** 2)
        c[2, 2] = max(c[2, 2], p.tag_min_sigma_yaw_rad ** 2)
        return c

    def _fixes_for_update(self, stamp_ns: int, odom_now: np.ndarray,
                          estimate: Any) -> list[tuple[Any, F64, F64]]:
        """Fixes from the frames since the last update, carried to ``stamp_ns``."""
        max_age_ns = int(self.p.tag_max_age_s * 1e9)
        frames = [f for f in self.frames if 0 <= stamp_ns - int(f.event.stamp_ns) <= max_age_ns]
        later = [f for f in self.frames if int(f.event.stamp_ns) > stamp_ns]
        self.counters.add("images_too_old", len(self.frames) - len(frames) - len(later))
        self.frames = deque(later, maxlen=64)
        if self.p.tag_frames == "latest" and frames:
            frames = frames[-1:]
        out = []
        for f in frames:
            observations = f.detected if f.detected is not None else self._detect(f.event)
            if not observations:
                continue
            res = self._frame_fix(observations, estimate)
            if res is None:
                continue
            fix, cov = res
            odom_then = self.odom.at(int(f.event.stamp_ns), 500_000_000) if self.odom is not None else None
            if odom_then is None:
                self.counters.add("fixes_no_odom")
                continue
            delta = geo.se2_between(odom_then, odom_now)
            pose_now = geo.se2_compose(fix.pose, delta)
            out.append((fix, pose_now, cov))
        return out

    def before_laser(self, amcl: Any, stamp_ns: int, odom_now: np.ndarray) -> list[int]:
        """Apply the fixes of this update; returns the tag ids used."""
        if not self._started:
            self._started = True
            if not self._global_start:
                self._confirmed_ns = int(stamp_ns)  # a given initial pose vouches for the start
        if not self.frames:
            return []
        cache: list[Any] = []

        def estimate() -> Any:  # the clustering costs; only frames with tags need it
            if not cache:
                cache.append(amcl.estimate())
            return cache[0]

        fixes = self._fixes_for_update(stamp_ns, odom_now, estimate)
        if not fixes:
            return []
        used: list[int] = []
        mode = self.p.tag_update
        odom_now = np.asarray(odom_now, dtype=np.float64)
        for fix, pose, cov in fixes:
            ids = frozenset(int(t) for t in fix.tag_ids)
            action = "inject"
            if mode == "resample":
                self.inject(amcl, pose, cov)
                accepted = True
            else:
                action = self.decide(amcl, stamp_ns, ids, pose, cov, odom_now, estimate())
                accepted = action != "reject"
                if action == "lost":
                    self.n_lost += 1
                    if mode == "hybrid":
                        self.inject(amcl, pose, cov)
                    else:
                        self.reinit(amcl, pose, cov)
                if accepted:
                    amcl.correct(fix_log_likelihood(amcl.filter.poses, pose, cov))
                    self.counters.add("fixes_weighted")
                    cache.clear()  # the next fix of this update gates against the new estimate
            self.fixes_log.append({"stamp_ns": int(stamp_ns), "tags": sorted(ids),
                                   "pose": [round(float(v), 4) for v in pose],
                                   "accepted": bool(accepted), "action": action})
            if accepted:
                used.extend(ids)
                self._last_tag_ns = stamp_ns
        return sorted(set(used))

    # ------------------------------------------------------------------ actions

    def _proposal(self, amcl: Any, pose: F64, cov: F64) -> tuple[F64, F64]:
        """Where injected particles are drawn: the fix, fused with the filter's yaw (module doc)."""
        if not self.p.tag_yaw_prior or amcl.filter.n == 0:
            return pose, cov
        est = amcl.estimate()
        out, c, used = fuse_yaw_prior(pose, cov, float(est.pose[2]), float(est.cov[2, 2]))
        if used:
            self.counters.add("fixes_yaw_prior")
        return out, c

    def inject(self, amcl: Any, pose: F64, cov: F64) -> None:
        """The paper's partial resampling: ``tag_resample_fraction`` of the particles drawn
        around the fix (with the filter's yaw when they agree), w_slow / w_fast reset."""
        n = max(1, round(self.p.tag_resample_fraction * amcl.filter.n))
        mean, c = self._proposal(amcl, pose, cov)
        amcl.filter.inject(sample_around(mean, c, n, amcl.rng))
        amcl.filter.reset_recovery()
        self.counters.add("fixes_injected")

    def reinit(self, amcl: Any, pose: F64, cov: F64) -> None:
        """Start the filter again at the fix, as a new initial pose would (weight mode, lost).

        The fix alone: when the filter is lost its yaw is no prior worth having."""
        amcl.filter.init_gaussian(pose, cov)
        self.counters.add("fixes_reinit")

    # ------------------------------------------------------------------ gating and lost

    def gate_scale(self) -> float:
        """Scale of the innovation covariance the gate uses (1 until enough fixes were seen).

        nav2's default motion noise (alpha1..4 = 0.2) and a pessimistic corner noise make the
        predicted innovation covariance Σ_est + Σ_fix much larger than the innovations really
        are (normalized innovation² of accepted fixes on corridor_low: mean 0.12, 99th
        percentile 0.7, against 3 and 11.3 for a calibrated filter), so a 1 m survey error
        (normalized innovation² about 20) would pass the 99.9 % gate. If the innovations are
        c·χ²(3), the largest of the last n is about c·F⁻¹(n / (n + 1)) (its order statistic);
        that estimates c (innovation-based adaptive estimation). The largest, not the mean,
        because the real innovations are heavier-tailed than χ²: the gate then sits at least
        16.27 / 8.9 = 1.8 times above every recent accepted innovation. It only ever tightens
        the gate (scale <= 1).
        """
        n = len(self._nis)
        if not self.p.tag_gate_adaptive or n < _NIS_MIN:
            return 1.0
        ref = chi2_3_quantile(n / (n + 1.0))
        return float(min(1.0, max(_NIS_MIN_SCALE, max(self._nis) / ref)))

    def _lost_by_recovery(self, amcl: Any) -> bool:
        # nav2's w_diff = max(0, 1 - w_fast / w_slow); it stays 0 unless recovery_alpha_* are set
        return bool(amcl.filter.w_diff > 1.0 - self.p.tag_lost_ratio)

    def decide(self, amcl: Any, stamp_ns: int, tag_ids: frozenset[int], pose: F64, cov: F64,
               odom_now: F64, est: Any | None = None) -> str:
        """Gate one fix (weight / hybrid): 'accept', 'lost' (accept and relocalise) or 'reject'.

        ``pose`` / ``cov``: the fix at ``stamp_ns``; ``odom_now``: the odometry pose then (to
        carry earlier rejected fixes to this time); ``est``: ``amcl.estimate()`` if at hand.
        Only the bookkeeping changes (rejected fixes, innovations); the filter is untouched.
        """
        ids = frozenset(int(t) for t in tag_ids)
        pose = np.asarray(pose, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        odom_now = np.asarray(odom_now, dtype=np.float64)
        if est is None:
            est = amcl.estimate()
        action = self._decide(amcl, est, int(stamp_ns), ids, pose, cov, odom_now)
        if action != "reject":
            self._confirmed_ns = int(stamp_ns)
            self._rejected.clear()
        return action

    def _decide(self, amcl: Any, est: Any, stamp_ns: int, ids: frozenset[int], pose: F64,
                cov: F64, odom_now: F64) -> str:
        p = self.p
        if self._confirmed_ns is None:
            # a global start (or nothing accepted since): no estimate to gate against
            self.counters.add("lost_unconfirmed")
            return "lost"
        d2 = mahalanobis2(pose, est.pose, np.asarray(est.cluster_cov) + cov)
        if d2 <= p.tag_gate_chi2 * self.gate_scale():
            self._nis.append(d2)
            return "accept"
        if self._lost_by_recovery(amcl):
            self.counters.add("lost_by_recovery")
            return "lost"
        if self._lost_by_tags(stamp_ns, ids, pose, cov, odom_now):
            self.counters.add("lost_by_tags")
            return "lost"
        self.counters.add("fixes_rejected")
        return "reject"

    def _lost_by_tags(self, stamp_ns: int, ids: frozenset[int], pose: F64, cov: F64,
                      odom_now: F64) -> bool:
        p = self.p
        agree: list[_Rejected] = []
        contradict = False
        for r in self._rejected:
            carried = geo.se2_compose(r.pose, geo.se2_between(r.odom, odom_now))
            if mahalanobis2(pose, carried, cov + r.cov) <= p.tag_gate_chi2:
                agree.append(r)
            elif not (r.tag_ids & ids):
                contradict = True  # another tag disagrees with both the filter and this one
        self._rejected.append(_Rejected(int(stamp_ns), ids, np.asarray(pose, dtype=np.float64).copy(),
                                        np.asarray(cov, dtype=np.float64).copy(), odom_now.copy()))
        if len(self._rejected) > 256:
            self._rejected = self._rejected[-256:]
        first_ns = min([r.stamp_ns for r in agree], default=int(stamp_ns))
        span_s = (stamp_ns - first_ns) / 1e9
        if len(agree) + 1 < p.tag_lost_fixes or span_s < p.tag_lost_s:
            return False
        all_ids = set(ids)
        for r in agree:
            all_ids |= r.tag_ids
        if len(all_ids) >= 2:
            return True
        if contradict:
            return False
        age_s = math.inf if self._confirmed_ns is None else (stamp_ns - self._confirmed_ns) / 1e9
        return age_s >= p.tag_confirm_s

    # ------------------------------------------------------------------ outputs

    def segment(self, stamp_ns: int) -> str:
        if self._last_tag_ns is not None and stamp_ns - self._last_tag_ns <= 3_000_000_000:
            return "tags"
        return "no_tags"

    def stats(self) -> dict[str, Any]:
        return {
            "params": self.p.to_dict(),
            "frames_detected": self.n_detect_frames,
            "unknown_tag_ids": {str(k): v for k, v in sorted(self._unknown_ids.items())},
            "fixes": len(self.fixes_log),
            "fixes_accepted": sum(1 for f in self.fixes_log if f["accepted"]),
            "lost": self.n_lost,
            "fix_log": self.fixes_log,
        }


def _check_camera_tf(config: Any, reader: Any, tf: Any, log: str) -> None:
    """Refuse fused mode up front when the camera frame cannot be placed on the robot."""
    cam_frame = config.camera_frame
    if cam_frame is None:
        for ev in reader.events(roles={"image"}):
            cam_frame = ev.frame_id
            break
    if not cam_frame:
        raise LogError(f"--mode fused: the images on {reader.roles['image']!r} in {log!r} have no "
                       "frame_id; give --camera-frame (the camera's optical frame in TF)")
    base = config.base_frame
    if base is None and "odom" in reader.roles:
        for ev in reader.events(roles={"odom"}):
            base = ev.child_frame_id or "base_link"
            break
    base = base or "base_link"
    if not tf.can_transform(base, cam_frame):
        frames = tf.frames()
        raise LogError(f"--mode fused: no TF from {base!r} to the camera frame {cam_frame!r} in "
                       f"{log!r}; TF frames: {frames}; give --camera-frame FRAME")
