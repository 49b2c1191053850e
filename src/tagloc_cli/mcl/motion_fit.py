"""Fit the motion model's noise parameters (alpha1..alpha5) to odometry against ground truth.

Pure numpy: the inputs are matched pose pairs, the odometry pose and the true pose at the start
and at the end of each increment (each pair in its own frame: odom and map). Each increment is
decomposed as the motion model decomposes odometry (``mcl.motion``), and the difference between
the true and the measured components is the error the model's noise has to explain:

- differential: (rot1, trans, rot2), variances ``alpha1 r1^2 + alpha2 t^2``,
  ``alpha3 t^2 + alpha4 (r1^2 + r2^2)`` and ``alpha1 r2^2 + alpha2 t^2``;
- omnidirectional: (trans along the odometry bearing, rotation, strafe across it), variances
  ``alpha3 t^2 + alpha4 r^2``, ``alpha1 r^2 + alpha2 t^2`` and ``alpha4 r^2 + alpha5 t^2``,

with r, t the measured rotation magnitudes and translation (nav2's formulas, see
``DifferentialMotionModel.stddevs``). The alphas are the maximum-likelihood non-negative
variance coefficients of zero-mean Gaussian errors. Systematic errors (a wheel radius off by 1 %)
are not removed: the filter's noise has to cover them too, so they count as error; the mean
errors are reported beside the fit so that a bias is visible.

The fit is the fixed-point iteration for variance components (each step multiplies every alpha
by the ratio of the likelihood gradient's two parts; it keeps alphas non-negative and does not
decrease the likelihood), started from the least-squares moment fit. Increments whose error is
far outside the first fit (``outlier_sigmas``) are dropped once and the fit repeated: a Gaussian
noise model cannot explain a ground-truth glitch or a kidnap, and one such increment would
dominate every alpha.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli.geometry import wrap_angle
from tagloc_cli.mcl.motion import differential_increments, noise_magnitude

F64 = NDArray[np.float64]

N_ALPHAS = 5
# Component names of the three errors, per model (for reports).
COMPONENTS = {
    "differential": ("rot1_rad", "trans_m", "rot2_rad"),
    "omnidirectional": ("trans_m", "rot_rad", "strafe_m"),
}
# Which alphas each model's noise uses (alpha5 is the omnidirectional strafe term only).
USED_ALPHAS = {"differential": (1, 2, 3, 4), "omnidirectional": (1, 2, 3, 4, 5)}


@dataclass(frozen=True)
class IncrementErrors:
    """Errors ``(M, 3)`` of M increments and the design ``(M, 3, 5)``: the variance of error j of
    increment m is ``design[m, j] @ alphas``."""

    model: str
    errors: F64
    design: F64
    trans_m: F64  # (M,) measured translation of each increment
    rot_rad: F64  # (M,) measured |rotation| of each increment (the yaw change)


def increment_errors(model: str, odom_start: ArrayLike, odom_end: ArrayLike,
                     truth_start: ArrayLike, truth_end: ArrayLike, *,
                     bearing_min_trans_m: float = 0.05) -> IncrementErrors:
    """Errors of the measured increments ``odom_start -> odom_end`` against the true ones, all
    (M, 3) planar poses. Differential model: below ``bearing_min_trans_m`` of measured
    translation only the total rotation is compared (see below)."""
    o0 = np.asarray(odom_start, dtype=np.float64).reshape(-1, 3)
    o1 = np.asarray(odom_end, dtype=np.float64).reshape(-1, 3)
    g0 = np.asarray(truth_start, dtype=np.float64).reshape(-1, 3)
    g1 = np.asarray(truth_end, dtype=np.float64).reshape(-1, 3)
    m = o0.shape[0]
    design = np.zeros((m, 3, N_ALPHAS))
    if model == "differential":
        r1, t, r2 = differential_increments(o0, o1)
        tr1, tt, tr2 = differential_increments(g0, g1)
        errors = np.stack([wrap_angle(tr1 - r1), tt - t, wrap_angle(tr2 - r2)], axis=1)
        r1n, r2n, t2 = noise_magnitude(r1) ** 2, noise_magnitude(r2) ** 2, t * t
        design[:, 0, 0], design[:, 0, 1] = r1n, t2
        design[:, 1, 2], design[:, 1, 3] = t2, r1n + r2n
        design[:, 2, 0], design[:, 2, 1] = r2n, t2
        # A short translation has no reliable bearing: millimetres of ground-truth jitter over
        # a few centimetres turn into a large rot1 error and the opposite rot2 error. There the
        # split is not compared; the total yaw change is, with the variance of rot1 + rot2
        # (both noises), and the rot1 component carries no information.
        short = t < bearing_min_trans_m
        dyaw_err = wrap_angle(wrap_angle(g1[:, 2] - g0[:, 2]) - wrap_angle(o1[:, 2] - o0[:, 2]))
        errors[short, 0] = 0.0
        errors[short, 2] = dyaw_err[short]
        design[short, 0, :] = 0.0
        design[short, 2, 0] = (r1n + r2n)[short]
        design[short, 2, 1] = 2.0 * t2[short]
        rot = np.abs(wrap_angle(o1[:, 2] - o0[:, 2]))
    elif model == "omnidirectional":
        d_odom = _local_displacement(o0, o1)
        d_true = _local_displacement(g0, g1)
        t = np.hypot(d_odom[:, 0], d_odom[:, 1])
        bearing = np.arctan2(d_odom[:, 1], d_odom[:, 0])
        cb, sb = np.cos(bearing), np.sin(bearing)
        # nav2 moves a particle by trans along the bearing and by strafe along (sin b, -cos b).
        along = d_true[:, 0] * cb + d_true[:, 1] * sb
        across = d_true[:, 0] * sb - d_true[:, 1] * cb
        rot_odom = wrap_angle(o1[:, 2] - o0[:, 2])
        rot_true = wrap_angle(g1[:, 2] - g0[:, 2])
        errors = np.stack([along - t, wrap_angle(rot_true - rot_odom), across], axis=1)
        r2, t2 = rot_odom ** 2, t * t
        design[:, 0, 2], design[:, 0, 3] = t2, r2
        design[:, 1, 0], design[:, 1, 1] = r2, t2
        design[:, 2, 3], design[:, 2, 4] = r2, t2
        rot = np.abs(rot_odom)
    else:
        raise ValueError(f"motion model {model!r}; expected 'differential' or 'omnidirectional'")
    return IncrementErrors(model, errors, design, t, rot)


def _local_displacement(a: F64, b: F64) -> F64:
    """Displacement from a to b in a's frame, (M, 2)."""
    d = b[:, :2] - a[:, :2]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


@dataclass(frozen=True)
class AlphaFit:
    """Fitted alphas (index 0 = alpha1) and what the fit saw."""

    model: str
    alphas: F64  # (5,); NaN where the model does not use the alpha or the log never excited it
    observed: tuple[bool, ...]  # per alpha: used by the model and excited by the increments
    n_increments: int  # increments fitted (after dropping outliers)
    n_outliers: int
    mean_error: F64  # (3,) mean signed error per component (a systematic error shows here)
    rms_error: F64  # (3,)
    within_2sigma: float  # fraction of fitted error components within 2 sigma of the fit
    log_likelihood: float
    iterations: int
    kept: NDArray[np.bool_]  # (M,) the increments the final fit used (outliers are False)


# A column of the design whose largest entry is below this (rad^2 or m^2) carries no information
# about its alpha (e.g. alpha1 of a robot that never turned).
_EXCITATION_FLOOR = 1e-8
# An alpha below this contributes less than a micrometre (or microradian) of noise per metre.
_ZERO_ALPHA = 1e-12
# Variances are clamped here so that an increment without motion cannot divide by zero.
_VAR_FLOOR = 1e-18


def fit_alphas(inc: IncrementErrors, *, outlier_sigmas: float = 6.0, max_iterations: int = 5000,
               tolerance: float = 1e-10) -> AlphaFit:
    """Maximum-likelihood alphas for ``inc`` (see the module docstring)."""
    if outlier_sigmas <= 0:
        raise ValueError(f"outlier_sigmas {outlier_sigmas!r}; expected > 0")
    used = np.zeros(N_ALPHAS, dtype=bool)
    used[[k - 1 for k in USED_ALPHAS[inc.model]]] = True
    excited = used & (inc.design.max(axis=(0, 1), initial=0.0) > _EXCITATION_FLOOR)
    alphas, its = _fit(inc.errors, inc.design, excited, max_iterations, tolerance)
    var = np.maximum(inc.design @ alphas, _VAR_FLOOR)
    z = np.abs(inc.errors) / np.sqrt(var)
    keep = np.all(z <= outlier_sigmas, axis=1)
    n_out = int((~keep).sum())
    if n_out and keep.any():
        alphas, its2 = _fit(inc.errors[keep], inc.design[keep], excited, max_iterations, tolerance)
        its += its2
    e, f = inc.errors[keep], inc.design[keep]
    var = np.maximum(f @ alphas, _VAR_FLOOR)
    informative = f.max(axis=2) > 0  # a component without motion term has no variance to test
    z = np.abs(e) / np.sqrt(var)
    within = float(np.mean(z[informative] <= 2.0)) if informative.any() else float("nan")
    ll = float(-0.5 * np.sum((np.log(2 * np.pi * var) + e * e / var)[informative]))
    # The fixed point only approaches a zero variance; below this it is zero.
    alphas = np.where(alphas < _ZERO_ALPHA, 0.0, alphas)
    out = np.where(excited, alphas, np.nan)
    return AlphaFit(
        model=inc.model, alphas=out, observed=tuple(bool(x) for x in excited),
        n_increments=int(keep.sum()), n_outliers=n_out,
        mean_error=e.mean(axis=0) if e.size else np.full(3, np.nan),
        rms_error=np.sqrt(np.mean(e * e, axis=0)) if e.size else np.full(3, np.nan),
        within_2sigma=within, log_likelihood=ll, iterations=its, kept=keep,
    )


def _fit(errors: F64, design: F64, active: NDArray[np.bool_], max_iterations: int,
         tolerance: float) -> tuple[F64, int]:
    e2 = errors * errors
    f = np.where(active[None, None, :], design, 0.0)
    # Start: least squares of e^2 on the design (the moment fit), clipped to stay positive;
    # the fixed point needs a strictly positive start for every alpha it should move.
    a_flat = f.reshape(-1, N_ALPHAS)
    start, *_ = np.linalg.lstsq(a_flat[:, active], e2.reshape(-1), rcond=None)
    alphas = np.zeros(N_ALPHAS)
    scale = float(np.mean(e2)) / max(float(np.mean(a_flat[:, active].sum(axis=1))), _VAR_FLOOR)
    alphas[active] = np.maximum(start, 1e-3 * max(scale, _VAR_FLOOR))
    informative = f.max(axis=2) > 0
    its = 0
    for its in range(1, max_iterations + 1):  # noqa: B007 - the count is reported
        var = np.maximum(np.einsum("mjk,k->mj", f, alphas), _VAR_FLOOR)
        w = np.where(informative, 1.0 / var, 0.0)
        num = np.einsum("mjk,mj->k", f, e2 * w * w)
        den = np.einsum("mjk,mj->k", f, w)
        new = np.where(den > 0, alphas * num / np.where(den > 0, den, 1.0), 0.0)
        change = np.max(np.abs(new - alphas) / np.maximum(new, _VAR_FLOOR), where=active, initial=0.0)
        alphas = new
        if change < tolerance:
            break
    return alphas, its


@dataclass(frozen=True)
class DriftCheck:
    """How the fitted noise predicts the drift over several increments in a row.

    nav2's model takes the increments' errors as independent, so over k increments the yaw and
    distance variances add up. A systematic error (a wheel radius or the track width off) adds
    up linearly instead, and then the observed drift over k increments exceeds the prediction:
    the ratios are observed / predicted mean squared drift, about 1 for independent errors.
    Between laser corrections that matter (a long corridor) the filter needs the noise to cover
    that drift, which is what ``--inflate`` is for."""

    window: int  # increments per window
    n_windows: int
    yaw_ratio: float
    distance_ratio: float

    @property
    def covering_factor(self) -> float:
        """The smallest factor (>= 1) on every alpha whose predicted window drift covers both
        observed ones."""
        return max([1.0] + [r for r in (self.yaw_ratio, self.distance_ratio) if math.isfinite(r)])


def drift_check(inc: IncrementErrors, fit: AlphaFit, chained: ArrayLike, *, window: int = 10,
                min_windows: int = 5) -> DriftCheck | None:
    """The drift ratios over non-overlapping windows of ``window`` consecutive increments.

    ``chained[j]`` says increment ``j + 1`` starts where increment ``j`` ended (no gap, jump or
    outlier between them); a window never spans a break. None with fewer than ``min_windows``
    windows."""
    if window < 2:
        raise ValueError(f"window {window!r}; expected >= 2 increments")
    link = np.asarray(chained, dtype=bool).reshape(-1)
    m = inc.errors.shape[0]
    if link.size != max(m - 1, 0):
        raise ValueError(f"chained has {link.size} entries for {m} increments; expected {max(m - 1, 0)}")
    alphas = np.where(np.isnan(fit.alphas), 0.0, fit.alphas)
    var = inc.design @ alphas
    if inc.model == "differential":
        yaw_e, yaw_v = inc.errors[:, 0] + inc.errors[:, 2], var[:, 0] + var[:, 2]
        dist_e, dist_v = inc.errors[:, 1], var[:, 1]
    else:
        yaw_e, yaw_v = inc.errors[:, 1], var[:, 1]
        dist_e, dist_v = inc.errors[:, 0], var[:, 0]
    # Runs of usable, chained increments, cut into windows.
    usable = fit.kept
    sums = []
    run: list[int] = []
    for j in range(m):
        if not usable[j]:
            run = []
            continue
        if run and not link[j - 1]:
            run = []
        run.append(j)
        if len(run) == window:
            sums.append((yaw_e[run].sum(), yaw_v[run].sum(), dist_e[run].sum(), dist_v[run].sum()))
            run = []
    if len(sums) < min_windows:
        return None
    a = np.asarray(sums)
    ratio = [float(np.sum(a[:, e] ** 2) / np.sum(a[:, v])) if np.sum(a[:, v]) > 0 else float("nan")
             for e, v in ((0, 1), (2, 3))]
    return DriftCheck(window=window, n_windows=len(sums), yaw_ratio=ratio[0], distance_ratio=ratio[1])
