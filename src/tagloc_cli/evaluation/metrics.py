"""Error metrics over associated (and optionally aligned) poses. Pure numpy, no I/O.

- Absolute errors per matched estimate: position error ``‖xy_est − xy_gt‖`` (m) and yaw error
  ``|wrap(yaw_est − yaw_gt)|`` (rad). For planar poses these equal evo's APE with
  ``-r trans_part`` and ``-r angle_rad``. DEPARTURE: evo's trans_part includes z; the
  position error here is planar (the estimate has no z; a ground truth at robot height would
  otherwise add a constant).
- Statistics as evo reports them: mean, median, RMSE, std (population, ddof 0), min, max.
- Relative pose error over a travelled distance ``delta_m``: for each matched estimate ``i`` the
  first later estimate ``j`` whose ground-truth travelled distance from ``i`` reaches ``delta_m``
  (pairs whose actual distance is more than 10 % off ``delta_m`` are dropped, evo's tolerance);
  the error is ``(gt_i⁻¹ gt_j)⁻¹ (est_i⁻¹ est_j)``, split into translation norm and |yaw|.
- Time to converge: seconds from the first estimate to the first matched estimate that starts a
  stretch of consecutive matched estimates, all with position error below the threshold, lasting
  at least ``hold_s`` (from its first to its last sample). None when it never converges.
- Fraction of time lost: time-weighted share of matched estimates with position error above the
  threshold; each estimate weighs the time until the next matched estimate (zero-order hold).
- Segments: the same statistics restricted to the estimates carrying one segment label (RPE over
  the pairs starting in it; no convergence time, which has no meaning for interleaved pieces).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

RPE_REL_TOL = 0.1


def _num(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


@dataclass(frozen=True)
class ErrorStats:
    n: int
    mean: float
    median: float
    rmse: float
    std: float
    min: float
    max: float

    @staticmethod
    def of(values: ArrayLike) -> ErrorStats:
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.size == 0:
            nan = math.nan
            return ErrorStats(0, nan, nan, nan, nan, nan, nan)
        return ErrorStats(
            n=int(v.size),
            mean=float(np.mean(v)),
            median=float(np.median(v)),
            rmse=float(np.sqrt(np.mean(v * v))),
            std=float(np.std(v)),
            min=float(np.min(v)),
            max=float(np.max(v)),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n, "mean": _num(self.mean), "median": _num(self.median),
            "rmse": _num(self.rmse), "std": _num(self.std), "min": _num(self.min),
            "max": _num(self.max),
        }


def position_errors(est_poses: ArrayLike, gt_poses: ArrayLike) -> F64:
    e = np.asarray(est_poses, dtype=np.float64)
    g = np.asarray(gt_poses, dtype=np.float64)
    return np.hypot(e[:, 0] - g[:, 0], e[:, 1] - g[:, 1])


def yaw_errors(est_poses: ArrayLike, gt_poses: ArrayLike) -> F64:
    e = np.asarray(est_poses, dtype=np.float64)
    g = np.asarray(gt_poses, dtype=np.float64)
    return np.abs(geometry.wrap_angle(e[:, 2] - g[:, 2]))


def travelled_distance(positions: ArrayLike) -> F64:
    """Cumulative path length along ``positions`` (N, 2 or 3); starts at 0."""
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[0] == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass(frozen=True)
class RelativeError:
    delta_m: float
    n_pairs: int
    translation: ErrorStats
    yaw: ErrorStats

    def to_dict(self) -> dict[str, Any]:
        return {
            "delta_m": self.delta_m, "n_pairs": self.n_pairs,
            "translation_m": self.translation.to_dict(), "yaw_rad": self.yaw.to_dict(),
        }


def rpe_pairs(travelled_m: ArrayLike, delta_m: float) -> tuple[I64, I64]:
    """Index pairs (i, j): j the first index whose distance from i reaches ``delta_m``."""
    d = np.asarray(travelled_m, dtype=np.float64)
    if d.size < 2 or delta_m <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i = np.arange(d.size, dtype=np.int64)
    j = np.searchsorted(d, d + delta_m, side="left").astype(np.int64)
    ok = (j < d.size) & (j > i)
    i, j = i[ok], j[ok]
    ok = np.abs((d[j] - d[i]) - delta_m) <= RPE_REL_TOL * delta_m
    return i[ok], j[ok]


def relative_errors(
    est_poses: ArrayLike, gt_poses: ArrayLike, i: I64, j: I64
) -> tuple[F64, F64]:
    """Translation (m) and |yaw| (rad) parts of the relative pose error of pairs (i, j)."""
    e = np.asarray(est_poses, dtype=np.float64)
    g = np.asarray(gt_poses, dtype=np.float64)
    rel_gt = geometry.se2_between(g[i], g[j])
    rel_est = geometry.se2_between(e[i], e[j])
    err = geometry.se2_between(rel_gt, rel_est)
    return np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 2])


def hold_weights(stamps_ns: ArrayLike) -> F64:
    """Seconds each sample stands for: the time until the next one (the last: 0)."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    if t.size == 0:
        return np.zeros(0)
    return np.append(np.diff(t).astype(np.float64) / 1e9, 0.0)


def time_fraction(mask: ArrayLike, weights: ArrayLike, within: ArrayLike | None = None) -> float:
    """Time-weighted share of ``mask`` (among ``within``); by count when no time elapses."""
    m = np.asarray(mask, dtype=bool)
    w = np.asarray(weights, dtype=np.float64)
    sel = np.ones_like(m) if within is None else np.asarray(within, dtype=bool)
    if not np.any(sel):
        return math.nan
    total = float(w[sel].sum())
    if total > 0:
        return float(w[sel & m].sum()) / total
    return float(np.count_nonzero(m[sel])) / float(np.count_nonzero(sel))


def time_to_converge(
    stamps_ns: ArrayLike, errors: ArrayLike, threshold: float, hold_s: float, start_ns: int
) -> float | None:
    """Seconds from ``start_ns`` to the start of the first stretch below ``threshold`` that lasts
    ``hold_s`` (first to last sample of the stretch)."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    below = np.asarray(errors, dtype=np.float64) < threshold
    if not np.any(below):
        return None
    edges = np.diff(np.concatenate([[0], below.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    dur_ns = t[ends] - t[starts]
    ok = np.flatnonzero(dur_ns >= round(hold_s * 1e9))
    if ok.size == 0:
        return None
    return (int(t[starts[ok[0]]]) - int(start_ns)) / 1e9


@dataclass(frozen=True)
class SegmentMetrics:
    label: str
    n: int
    duration_s: float
    position_m: ErrorStats
    yaw_rad: ErrorStats
    lost_fraction: float
    rpe: RelativeError

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.label, "n": self.n, "duration_s": self.duration_s,
            "position_m": self.position_m.to_dict(), "yaw_rad": self.yaw_rad.to_dict(),
            "lost_fraction": _num(self.lost_fraction), "rpe": self.rpe.to_dict(),
        }


@dataclass(frozen=True)
class TrajectoryMetrics:
    n_estimates: int
    n_matched: int
    duration_s: float
    position_m: ErrorStats
    yaw_rad: ErrorStats
    rpe: RelativeError
    converge_time_s: float | None
    lost_fraction: float
    converge_threshold_m: float
    converge_hold_s: float
    lost_threshold_m: float
    segments: dict[str, SegmentMetrics] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_estimates": self.n_estimates, "n_matched": self.n_matched,
            "duration_s": self.duration_s,
            "position_m": self.position_m.to_dict(), "yaw_rad": self.yaw_rad.to_dict(),
            "rpe": self.rpe.to_dict(),
            "converge_time_s": self.converge_time_s,
            "converge_threshold_m": self.converge_threshold_m,
            "converge_hold_s": self.converge_hold_s,
            "lost_fraction": _num(self.lost_fraction),
            "lost_threshold_m": self.lost_threshold_m,
            "segments": {k: v.to_dict() for k, v in self.segments.items()},
        }


def compute_metrics(
    stamps_ns: ArrayLike,
    est_poses: ArrayLike,
    gt_poses: ArrayLike,
    gt_travelled_m: ArrayLike,
    *,
    n_estimates: int,
    start_ns: int,
    delta_m: float = 1.0,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    segments: Sequence[str] | None = None,
) -> TrajectoryMetrics:
    """All metrics for matched estimates (already aligned). ``gt_travelled_m`` is the ground
    truth's travelled distance at each matched stamp."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    e = np.asarray(est_poses, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(gt_travelled_m, dtype=np.float64)
    pos = position_errors(e, g)
    yaw = yaw_errors(e, g)
    w = hold_weights(t)
    lost = pos > lost_threshold_m
    pi, pj = rpe_pairs(d, delta_m)
    rt, ry = relative_errors(e, g, pi, pj)
    rpe = RelativeError(delta_m, int(pi.size), ErrorStats.of(rt), ErrorStats.of(ry))
    seg_metrics: dict[str, SegmentMetrics] = {}
    if segments is not None and len(segments) == t.size:
        labels = np.asarray(segments, dtype=object)
        for label in sorted({s for s in segments if s}):
            m = labels == label
            in_pairs = m[pi]
            seg_metrics[label] = SegmentMetrics(
                label=label,
                n=int(m.sum()),
                duration_s=float(w[m].sum()),
                position_m=ErrorStats.of(pos[m]),
                yaw_rad=ErrorStats.of(yaw[m]),
                lost_fraction=time_fraction(lost, w, m),
                rpe=RelativeError(
                    delta_m, int(in_pairs.sum()), ErrorStats.of(rt[in_pairs]),
                    ErrorStats.of(ry[in_pairs]),
                ),
            )
    return TrajectoryMetrics(
        n_estimates=int(n_estimates),
        n_matched=int(t.size),
        duration_s=float((t[-1] - t[0]) / 1e9) if t.size else 0.0,
        position_m=ErrorStats.of(pos),
        yaw_rad=ErrorStats.of(yaw),
        rpe=rpe,
        converge_time_s=time_to_converge(t, pos, converge_threshold_m, converge_hold_s, start_ns),
        lost_fraction=time_fraction(lost, w) if t.size else math.nan,
        converge_threshold_m=converge_threshold_m,
        converge_hold_s=converge_hold_s,
        lost_threshold_m=lost_threshold_m,
        segments=seg_metrics,
    )
