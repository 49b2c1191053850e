"""Associate estimates with ground truth in time by interpolation.

Each estimate stamp ``t`` is bracketed by the ground-truth samples ``g[i] <= t < g[i+1]``
(``np.searchsorted``, no Python loop). The ground truth at ``t`` is interpolated linearly in
x, y (and z), the yaw along the shorter arc (wrapped), and the 3D orientation by slerp
(:func:`tagloc_cli.geometry.quat_slerp`).

An estimate is **matched** when its stamp equals a ground-truth stamp, or when both bracketing
samples exist and are at most ``max_gap_ns`` apart. Estimates before the first or after the last
ground-truth sample, or inside a longer ground-truth gap, are not matched (a gap means the truth
is unknown there; interpolating across it would invent it). The rule is
:func:`tagloc_cli.trajectory.interpolation.bracket_stamps`, which the tag survey's robot poses share.

DEPARTURE: evo associates by nearest timestamp (``max_diff`` 0.01 s) and does not interpolate.
When estimate stamps are a subset of ground-truth stamps both give the same pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tagloc_cli import geometry
from tagloc_cli.errors import EvaluationError
from tagloc_cli.trajectory.interpolation import bracket_stamps
from tagloc_cli.trajectory.stamps import NS_PER_S
from tagloc_cli.trajectory.types import Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class Association:
    """Estimates matched to interpolated ground truth.

    ``est_index`` (M,) indexes the matched estimates in the estimate trajectory (increasing);
    ``gt_poses`` (M, 3), ``gt_positions`` (M, 3) and ``gt_quats`` (M, 4) are the ground truth
    at their stamps."""

    est_index: I64
    stamps_ns: I64
    gt_poses: F64
    gt_positions: F64
    gt_quats: F64
    n_estimates: int
    n_before: int
    n_after: int
    n_in_gaps: int

    @property
    def n_matched(self) -> int:
        return int(self.est_index.shape[0])

    @property
    def n_unmatched(self) -> int:
        return self.n_estimates - self.n_matched


def _fmt_range(traj: Trajectory) -> str:
    a, b = traj.time_range_s()
    return f"{a:.3f}..{b:.3f} s"


#: The matching gap never goes below this (s): interpolating a ground truth across 0.1 s at robot
#: speeds costs well under a centimetre, and a dense motion-capture stream keeps the tolerance
#: it always had.
MIN_AUTO_MAX_GAP_S = 0.1
#: The automatic matching gap is this many times the ground truth's median sample period.
AUTO_GAP_PERIODS = 1.5


def auto_max_gap_s(ground_truth: Trajectory) -> float:
    """The largest ground-truth gap an estimate may be interpolated across, from the ground
    truth's own rate: 1.5x its median sample period, at least 0.1 s.

    A fixed 0.1 s matches nothing in an 8 Hz ground truth (0.125 s apart) and only a handful of
    estimates in a sparse SLAM-corrected one (0.3-2 s apart); 1.5 periods bridges one regular
    sample spacing and refuses real holes (a dropout of two samples or more)."""
    g = ground_truth.stamps_ns
    if g.shape[0] < 2:
        return MIN_AUTO_MAX_GAP_S
    periods = np.diff(g)
    periods = periods[periods > 0]
    if periods.size == 0:
        return MIN_AUTO_MAX_GAP_S
    return max(MIN_AUTO_MAX_GAP_S, AUTO_GAP_PERIODS * float(np.median(periods)) / NS_PER_S)


def associate(
    ground_truth: Trajectory, estimate: Trajectory, *, max_gap_ns: int,
    require_match: bool = True,
) -> Association:
    """Match each estimate to the ground truth interpolated at its stamp.

    With ``require_match`` an empty result raises :class:`EvaluationError` naming both time
    ranges and the largest-gap setting (``--max-gap``)."""
    if max_gap_ns < 0:
        raise EvaluationError(f"max gap {max_gap_ns / NS_PER_S} s is negative; expected >= 0")
    g = ground_truth.stamps_ns
    t = estimate.stamps_ns
    n_est = int(t.shape[0])
    if g.shape[0] == 0:
        raise EvaluationError(f"ground truth {ground_truth.source!r} has no samples")
    b = bracket_stamps(g, t, max_gap_ns)
    idx = np.flatnonzero(b.valid).astype(np.int64)

    if idx.size == 0 and require_match:
        apart_ns = max(int(g[0]) - int(t[-1]), int(t[0]) - int(g[-1])) if n_est else 0
        if apart_ns > 0:
            # No --max-gap can match these: say the ranges are disjoint, and by how much.
            where = "starts" if g[0] > t[-1] else "ends"
            rel = "after the estimate ends" if g[0] > t[-1] else "before the estimate starts"
            raise EvaluationError(
                f"no estimate of {estimate.source!r} could be matched to ground truth "
                f"{ground_truth.source!r}: their time ranges do not overlap at all (estimate "
                f"covers {_fmt_range(estimate)}, {n_est} poses; ground truth covers "
                f"{_fmt_range(ground_truth)}, {g.shape[0]} samples, and {where} "
                f"{apart_ns / NS_PER_S:.3f} s {rel}); a ground truth of another recording, or "
                "on another clock (--time-offset shifts its stamps)?"
            )
        gaps = np.diff(g)
        largest = float(gaps.max()) / NS_PER_S if gaps.size else 0.0
        raise EvaluationError(
            f"no estimate of {estimate.source!r} could be matched to ground truth "
            f"{ground_truth.source!r}: estimate covers {_fmt_range(estimate)} ({n_est} poses), "
            f"ground truth covers {_fmt_range(ground_truth)} ({g.shape[0]} samples, largest gap "
            f"{largest:.3f} s); estimates must lie inside the ground truth's time range with "
            f"ground-truth samples at most --max-gap {max_gap_ns / NS_PER_S:g} s apart around them "
            "(raise --max-gap, or check that both use the same clock)"
        )

    i0 = b.lo[idx]
    i1 = b.hi[idx]
    frac = b.frac[idx]  # 0 for exact matches (no neighbour needed even at the last sample)

    gt_poses = geometry.se2_interpolate(ground_truth.poses[i0], ground_truth.poses[i1], frac)

    pos = ground_truth.full_positions()
    gt_positions = pos[i0] + frac[:, None] * (pos[i1] - pos[i0])
    q = ground_truth.full_quats()
    gt_quats = (
        geometry.quat_slerp(q[i0], q[i1], frac) if idx.size else np.zeros((0, 4))
    )
    return Association(
        est_index=idx,
        stamps_ns=t[idx],
        gt_poses=gt_poses,
        gt_positions=gt_positions,
        gt_quats=gt_quats,
        n_estimates=n_est,
        n_before=int(b.before.sum()),
        n_after=int(b.after.sum()),
        n_in_gaps=int(b.in_gap.sum()),
    )


def interpolate_poses(
    ground_truth: Trajectory, stamps_ns: I64, *, max_gap_ns: int
) -> tuple[I64, F64]:
    """Ground-truth poses (planar) at ``stamps_ns``; returns (matched index, poses)."""
    est = Trajectory(
        np.asarray(stamps_ns, dtype=np.int64), np.zeros((len(stamps_ns), 3)), source="stamps"
    )
    a = associate(ground_truth, est, max_gap_ns=max_gap_ns, require_match=False)
    return a.est_index, a.gt_poses
