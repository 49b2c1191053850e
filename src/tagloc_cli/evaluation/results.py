"""What an evaluation gives back: :class:`TrajectoryEvaluation` (one estimate against one ground
truth), :class:`RunEvaluation` (a run folder's, with what the report draws) and
:class:`EvaluationResult` (every run and the settings), and the labels of a run's comparison row
(the paper's Table 1 technique and laser range wording)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.evaluation.association import Association
from tagloc_cli.evaluation.metrics import TrajectoryMetrics
from tagloc_cli.trajectory.types import Trajectory

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

LOW_RANGE_MAX_M = 8.0


@dataclass(frozen=True)
class TrajectoryEvaluation:
    """One estimate against one ground truth: association, alignment, per-estimate errors."""

    association: Association
    align: str
    transform: F64  # SE(2) [tx, ty, theta]: aligned = T ∘ estimate
    est_aligned: F64  # (N, 3) every estimate, aligned
    matched_est: F64  # (M, 3) matched estimates, aligned
    position_error_m: F64  # (M,)
    yaw_error_rad: F64  # (M,)
    segments: list[str]  # (M,) segment label per matched estimate ("" when none)
    metrics: TrajectoryMetrics
    start_ns: int  # stamp of the first estimate (matched or not): time zero of the run
    max_gap_s: float = 0.1  # the largest ground-truth gap interpolated across (given, or automatic)

    @property
    def stamps_ns(self) -> I64:
        return self.association.stamps_ns


@dataclass
class RunEvaluation:
    name: str
    path: str
    mode: str | None
    technique: str
    laser_range_m: float | None
    ground_truth: str  # "none" for a run judged without ground truth
    evaluation: TrajectoryEvaluation | None  # None: no ground truth (judged by map agreement)
    ground_truth_traj: Trajectory | None  # the ground truth within the estimate's time span
    odometry_aligned: F64 | None = None  # (N, 3) odometry moved onto the truth at its first pose
    n_tags: I64 | None = None  # per estimate (all of them), when the run has trajectory.csv
    map_path: str | None = None
    tags_path: str | None = None
    warnings: list[str] = field(default_factory=list)
    laser_max_reading_m: float | None = None  # the longest valid reading the run's scans gave
    # evaluation.onboard.OnboardAgreement with --reference log: agreement, never accuracy
    onboard: Any = None
    judgement: Any = None  # evaluation.judge.RunJudgement: map agreement, suspects (with --map)
    estimate: Trajectory | None = None  # the run's estimate as read (drawn when no ground truth)

    @property
    def has_ground_truth(self) -> bool:
        return self.evaluation is not None

    @property
    def gt_evaluation(self) -> TrajectoryEvaluation:
        """The evaluation against ground truth (for code that only meets runs that have one)."""
        if self.evaluation is None:
            raise ValueError(f"run {self.name!r} has no ground truth")
        return self.evaluation

    @property
    def metrics(self) -> TrajectoryMetrics:
        if self.evaluation is None:
            raise ValueError(f"run {self.name!r} has no ground truth: no error metrics")
        return self.evaluation.metrics

    def laser_range_label(self) -> str:
        return laser_range_label(self.laser_range_m, self.laser_max_reading_m)

    def comparison_row(self) -> dict[str, Any]:
        row: dict[str, Any] = {
            "run": self.name,
            "technique": self.technique,
            "laser_range": self.laser_range_label(),
            "laser_range_m": self.laser_range_m,
        }
        if self.evaluation is None:
            row.update({k: None for k in ("position_mean_m", "yaw_mean_rad", "position_rmse_m",
                                          "position_max_m", "yaw_rmse_rad", "yaw_max_rad")})
        else:
            m = self.metrics
            row.update({
                "position_mean_m": _num(m.position_m.mean),
                "yaw_mean_rad": _num(m.yaw_rad.mean),
                "position_rmse_m": _num(m.position_m.rmse),
                "position_max_m": _num(m.position_m.max),
                "yaw_rmse_rad": _num(m.yaw_rad.rmse),
                "yaw_max_rad": _num(m.yaw_rad.max),
            })
        if self.onboard is not None:
            row.update({
                "onboard_position_difference_mean_m": _num(self.onboard.evaluation.metrics.position_m.mean),
                "onboard_yaw_difference_mean_rad": _num(self.onboard.evaluation.metrics.yaw_rad.mean),
            })
        if self.judgement is not None:
            sm = self.judgement.summary()
            row.update({
                "agreement_mean": _num(sm["agreement"]["mean"]),
                "agreement_p10": _num(sm["agreement"]["p10"]),
                "suspect_share": _num(sm["suspect_share"]),
            })
        return row

    def to_dict(self) -> dict[str, Any]:
        judged = None if self.judgement is None else self.judgement.to_dict()
        ev = self.evaluation
        if ev is None:
            return {
                "name": self.name, "path": self.path, "mode": self.mode,
                "technique": self.technique, "laser_range_m": self.laser_range_m,
                "laser_max_reading_m": self.laser_max_reading_m,
                "laser_range": self.laser_range_label(), "ground_truth": None,
                "metrics": None, "agreement": judged, "map": self.map_path,
                "tags": self.tags_path, "warnings": list(self.warnings),
                **({} if self.onboard is None else {"onboard_agreement": self.onboard.to_dict()}),
            }
        a = ev.association
        t = ev.transform
        out = {
            "name": self.name,
            "path": self.path,
            "mode": self.mode,
            "technique": self.technique,
            "laser_range_m": self.laser_range_m,
            "laser_max_reading_m": self.laser_max_reading_m,
            "laser_range": self.laser_range_label(),
            "ground_truth": self.ground_truth,
            "alignment": {
                "mode": ev.align,
                "transform": {"x_m": float(t[0]), "y_m": float(t[1]), "yaw_rad": float(t[2])},
            },
            "association": {
                "n_estimates": a.n_estimates, "n_matched": a.n_matched,
                "n_before_ground_truth": a.n_before, "n_after_ground_truth": a.n_after,
                "n_in_ground_truth_gaps": a.n_in_gaps,
                "max_gap_s": ev.max_gap_s,
            },
            "metrics": self.metrics.to_dict(),
            "map": self.map_path,
            "tags": self.tags_path,
            "warnings": list(self.warnings),
            **({} if self.onboard is None else {"onboard_agreement": self.onboard.to_dict()}),
        }
        if judged is not None:
            out["agreement"] = judged
        return out


@dataclass
class EvaluationResult:
    runs: list[RunEvaluation]
    settings: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    def comparison(self) -> list[dict[str, Any]]:
        rows = [r.comparison_row() for r in self.runs]
        if any(r.judgement is not None for r in self.runs):
            # Ranks (1 = best) by error and by agreement: a user without ground truth ranks by
            # the second; with it, the two orders side by side show whether agreement can be trusted.
            _rank(rows, "position_mean_m", "rank_error", reverse=False)
            _rank(rows, "agreement_mean", "rank_agreement", reverse=True)
        return rows

    def to_dict(self) -> dict[str, Any]:
        return {
            "settings": dict(self.settings),
            "runs": [r.to_dict() for r in self.runs],
            "comparison": self.comparison(),
            "warnings": list(self.warnings),
        }


def _rank(rows: list[dict[str, Any]], key: str, out: str, *, reverse: bool) -> None:
    have = [(r[key], k) for k, r in enumerate(rows) if r.get(key) is not None]
    have.sort(key=lambda p: -p[0] if reverse else p[0])
    for r in rows:
        r[out] = None
    for place, (_, k) in enumerate(have, start=1):
        rows[k][out] = place


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def technique_label(mode: str | None, tag_update: str | None = None) -> str:
    """run.json ``mode`` and the fusion's ``tag_update`` to a Table 1 row name: "AMCL",
    "Proposed (paper)" for the paper's resampling update, "Fused (hybrid)" / "Fused (weight)" for
    tagloc's; a fused run whose run.json does not say which update it used is just "Fused"."""
    if mode == "amcl":
        return "AMCL"
    if mode == "fused":
        if tag_update == "resample":
            return "Proposed (paper)"
        return f"Fused ({tag_update})" if tag_update else "Fused"
    return mode or "unknown"


#: Readings reaching this share of range_max count as reaching it (a 5 m laser in a corridor
#: returns 4.99 m at most, not 5).
_RANGE_REACHED = 0.8


def laser_range_label(range_m: float | None, max_reading_m: float | None = None) -> str:
    """"Low (5 m)" / "High (20 m)", by the laser's range_max, or by the longest reading actually
    seen when that stops well short of it (a scanner rated 250 m whose readings end at 20 m
    indoors is labelled "High (20 m seen, 250 m rated)")."""
    if range_m is None or not math.isfinite(range_m):
        return "unknown"
    if max_reading_m is not None and math.isfinite(max_reading_m) and 0 < max_reading_m < _RANGE_REACHED * range_m:
        seen = math.ceil(max_reading_m)
        kind = "Low" if seen <= LOW_RANGE_MAX_M else "High"
        return f"{kind} ({seen:g} m seen, {range_m:g} m rated)"
    kind = "Low" if range_m <= LOW_RANGE_MAX_M else "High"
    return f"{kind} ({range_m:g} m)"
