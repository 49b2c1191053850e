"""Choosing the tags: the fewest candidates that bring the predicted drift below a target.

Greedy set cover with the drift model as the coverage test (not a plain "is seen" cover: a
tag seen just before a blind stretch helps it as much as one inside it). The elements to cover
are the route poses whose predicted drift exceeds the target; each round adds the candidate
that leaves the fewest such poses, ties broken by the smaller *excess* (the route integral of
``max(0, drift - target)``, so a tag that only shrinks an uncovered stretch still counts);
rounds stop when no pose exceeds the target, when no candidate reduces the excess any more
(the rest is out of every tag's reach: reported, not hidden), or at ``max_tags``. A last pass
drops any chosen tag the others make redundant (greedy's usual leftover), in the order chosen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.planning.information import DriftModel, predict_drift

F64 = NDArray[np.float64]

_CHUNK = 512  # candidates evaluated at once (memory: chunk x poses x 2 x 2)


@dataclass(frozen=True)
class CoverResult:
    chosen: list[int]  # candidate indices, in the order chosen
    drift_before_m: F64  # (N,) worst-direction std without tags
    drift_after_m: F64  # (N,) with the chosen tags
    reached: bool  # every pose at or below the target


def excess(drift_m: F64, target_m: float, step_m: F64) -> F64:
    """Route integral of the drift above the target, m * m (per row of ``drift_m``)."""
    return np.sum(np.maximum(drift_m - target_m, 0.0) * step_m, axis=-1)


def _score(drift_m: F64, target_m: float, step_m: F64) -> F64:
    """Poses over the target first, excess second (one number: the excess is < 1e6 m^2)."""
    return np.sum(drift_m > target_m, axis=-1) * 1e6 + excess(drift_m, target_m, step_m)


def greedy_cover(xy: F64, laser_info: F64, fix_info: F64, model: DriftModel, target_m: float,
                 max_tags: int, progress: Callable[[int, float], None] | None = None,
                 before: F64 | None = None) -> CoverResult:
    """``fix_info`` ``(N, C)``: the isotropic information a fix from candidate c gives at pose k.
    ``before``: the drift without tags, when the caller has it (``predict_drift``'s first output)."""
    step = np.concatenate([[0.0], np.hypot(*np.diff(xy, axis=0).T)])
    step = np.maximum(step, 1e-3)
    if before is None:
        before, _ = predict_drift(xy, laser_info, model)
    extra = np.zeros(len(xy))
    current = before
    cur_excess = float(_score(current, target_m, step))
    chosen: list[int] = []
    pool = np.flatnonzero(fix_info.any(axis=0))
    tol = 1e-9
    while current.max() > target_m and len(chosen) < max_tags:
        free = np.setdiff1d(pool, chosen)
        if free.size == 0:
            break
        best_i, best_e, best_drift = -1, cur_excess, current
        for i0 in range(0, free.size, _CHUNK):
            idx = free[i0:i0 + _CHUNK]
            trial = extra[None, :] + fix_info[:, idx].T
            drift, _ = predict_drift(xy, laser_info, model, trial)
            e = _score(drift, target_m, step)
            j = int(np.argmin(e))
            if e[j] < best_e - tol:
                best_i, best_e, best_drift = int(idx[j]), float(e[j]), drift[j]
        if best_i < 0:
            break
        chosen.append(best_i)
        extra = extra + fix_info[:, best_i]
        current, cur_excess = best_drift, best_e
        if progress is not None:
            progress(len(chosen), float(current.max()))
    # Redundancy pass: a tag whose removal keeps the excess (and so the target) is dropped.
    for c in list(chosen):
        rest = [t for t in chosen if t != c]
        trial_extra = fix_info[:, rest].sum(axis=1) if rest else np.zeros(len(xy))
        drift, _ = predict_drift(xy, laser_info, model, trial_extra[None, :])
        if float(_score(drift[0], target_m, step)) <= cur_excess + tol:
            chosen = rest
            current = drift[0]
    return CoverResult(chosen, before, current, bool(current.max() <= target_m))


def stretches(drift_m: F64, target_m: float) -> list[tuple[int, int]]:
    """Runs of poses ``[i0, i1]`` (inclusive) whose drift exceeds the target."""
    over = np.concatenate([[False], drift_m > target_m, [False]])
    edges = np.flatnonzero(np.diff(over.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


__all__ = ["CoverResult", "excess", "greedy_cover", "stretches"]
