"""Error metrics over associated (and optionally aligned) poses. Pure numpy, no I/O.

- Absolute errors per matched estimate: position error ``‖xy_est − xy_gt‖`` (m) and yaw error
  ``|wrap(yaw_est − yaw_gt)|`` (rad). For planar poses these equal evo's APE with
  ``-r trans_part`` and ``-r angle_rad``. DEPARTURE: evo's trans_part includes z; the
  position error here is planar (the estimate has no z; a ground truth at robot height would
  otherwise add a constant).
- Statistics as evo reports them: mean, median, RMSE, std (population, ddof 0), min, max.
- Relative pose error over a travelled distance ``delta_m``, paired as evo pairs them
  (``evo_rpe -d DELTA -u m``), by the path length along the (aligned) matched *estimate*, as
  evo measures it, not along the ground truth:

  - ``consecutive`` (evo's default): walking along the estimate, a pose is marked each time the
    distance accumulated since the last mark (from the first pose, for the first mark) reaches
    ``delta_m``; the first mark is therefore the first pose at least ``delta_m`` from the start,
    not the start itself. Each mark is paired with the next mark; there is no tolerance.
  - ``all`` (evo's ``--all_pairs``): every pose ``i`` but the last is paired with the later pose
    whose path distance from ``i`` is closest to ``delta_m`` (the earliest one on a tie), and the
    pair is dropped when that distance is more than ``0.1 * delta_m`` off (evo's
    ``rel_delta_tol``).

  The error is ``(gt_i⁻¹ gt_j)⁻¹ (est_i⁻¹ est_j)`` (evo's ``rpe_base``), split into translation
  norm (evo ``-r trans_part``) and |yaw| (``-r angle_rad``; for yaw-only rotations the rotation
  angle of the error). DEPARTURE (as for the absolute error): planar, z is not part of it.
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tagloc_cli import geometry

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: evo's ``rel_delta_tol``: in ``all`` mode a pair more than this share of ``delta_m`` off is dropped.
RPE_REL_TOL = 0.1
#: How RPE pairs are formed (see the module docstring); ``consecutive`` is evo_rpe's default.
RPE_PAIR_MODES: tuple[str, ...] = ("consecutive", "all")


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
    pairs: str = "consecutive"

    def to_dict(self) -> dict[str, Any]:
        return {
            "delta_m": self.delta_m, "pairs": self.pairs, "n_pairs": self.n_pairs,
            "translation_m": self.translation.to_dict(), "yaw_rad": self.yaw.to_dict(),
        }


def _path_steps(positions: ArrayLike) -> F64:
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[0] < 2:
        return np.zeros(0)
    return np.linalg.norm(np.diff(p, axis=0), axis=1)


def rpe_pairs_consecutive(positions: ArrayLike, delta_m: float) -> tuple[I64, I64]:
    """evo's consecutive pairs by path length (see the module docstring)."""
    steps = _path_steps(positions)
    marks: list[int] = []
    if delta_m > 0:
        # Sequential on purpose: the accumulated distance restarts at 0.0 at each mark, as in
        # evo, so the marks fall on the same poses even when a step lands exactly on delta.
        acc = 0.0
        for k, step in enumerate(steps.tolist(), start=1):
            acc += step
            if acc >= delta_m:
                marks.append(k)
                acc = 0.0
    m = np.asarray(marks, dtype=np.int64)
    return m[:-1].copy(), m[1:].copy()


def _first_true(lo: I64, hi: I64, pred: Callable[[I64, I64], NDArray[np.bool_]]) -> I64:
    """Per row r, the first k in [lo[r], hi[r]) with pred(r, k) (monotone in k), else hi[r]."""
    lo = lo.copy()
    hi = hi.copy()
    rows = np.arange(lo.size, dtype=np.int64)
    while True:
        open_ = lo < hi
        if not np.any(open_):
            return lo
        r = rows[open_]
        mid = (lo[r] + hi[r]) // 2
        ok = pred(r, mid)
        hi[r[ok]] = mid[ok]
        lo[r[~ok]] = mid[~ok] + 1


def rpe_pairs_all(
    positions: ArrayLike, delta_m: float, rel_tol: float = RPE_REL_TOL
) -> tuple[I64, I64]:
    """evo's ``--all_pairs`` by path length (see the module docstring).

    evo scans all later poses for each pose (O(N²)); the path distance only grows along the
    trajectory, so a binary search finds the same pose: the last one short of ``delta_m`` or the
    first one reaching it, whichever is closer (the earlier on a tie), moved back to the first
    pose at that same distance. Every comparison uses the same floating-point expressions as the
    scan, ``|(d[k] - d[i]) - delta|``, so the choice is the scan's, ties included."""
    d = travelled_distance(positions)
    n = d.size
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i = np.arange(n - 1, dtype=np.int64)
    end = np.full(n - 1, n, dtype=np.int64)

    def diff(r: I64, k: I64) -> F64:
        return np.abs((d[k] - d[i[r]]) - delta_m)

    # First k > i with (d[k] - d[i]) >= delta (the distances only grow, so this is monotone).
    p = _first_true(i + 1, end, lambda r, k: (d[k] - d[i[r]]) >= delta_m)
    has_after = p < n
    has_before = p - 1 > i
    rows = np.arange(n - 1, dtype=np.int64)
    after = np.where(has_after, diff(rows, np.minimum(p, n - 1)), np.inf)
    before = np.where(has_before, diff(rows, np.maximum(p - 1, 0)), np.inf)
    take_before = before <= after
    cand = np.where(take_before, p - 1, p)
    best = np.where(take_before, before, after)
    # The earliest pose with the same value: the values fall towards the crossing, so on the
    # "before" side the first k whose value is <= best; on the "after" side p is already first.
    first = _first_true(i + 1, cand + 1, lambda r, k: diff(r, k) <= best[r])
    j = np.where(take_before, first, cand)
    ok = (has_after | has_before) & (best <= delta_m * rel_tol)
    return i[ok], j[ok]


def rpe_pairs(positions: ArrayLike, delta_m: float, mode: str = "consecutive") -> tuple[I64, I64]:
    """Index pairs (i, j) over ``positions`` (N, 2 or 3) for the RPE over ``delta_m``."""
    if mode == "consecutive":
        return rpe_pairs_consecutive(positions, delta_m)
    if mode == "all":
        return rpe_pairs_all(positions, delta_m)
    raise ValueError(f"RPE pair mode {mode!r} unknown; expected one of {list(RPE_PAIR_MODES)}")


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
    *,
    n_estimates: int,
    start_ns: int,
    delta_m: float = 1.0,
    rpe_pair_mode: str = "consecutive",
    pair_positions: ArrayLike | None = None,
    converge_threshold_m: float = 0.3,
    converge_hold_s: float = 2.0,
    lost_threshold_m: float = 1.0,
    segments: Sequence[str] | None = None,
) -> TrajectoryMetrics:
    """All metrics for matched estimates (already aligned). RPE pairs are picked along the path of
    ``pair_positions`` (N, 2 or 3; default: the estimates' x, y), as evo picks them along the
    estimate."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    e = np.asarray(est_poses, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_poses, dtype=np.float64).reshape(-1, 3)
    pos = position_errors(e, g)
    yaw = yaw_errors(e, g)
    w = hold_weights(t)
    lost = pos > lost_threshold_m
    path = e[:, :2] if pair_positions is None else np.asarray(pair_positions, dtype=np.float64)
    pi, pj = rpe_pairs(path, delta_m, rpe_pair_mode)
    rt, ry = relative_errors(e, g, pi, pj)
    rpe = RelativeError(delta_m, int(pi.size), ErrorStats.of(rt), ErrorStats.of(ry),
                        rpe_pair_mode)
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
                    ErrorStats.of(ry[in_pairs]), rpe_pair_mode,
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
