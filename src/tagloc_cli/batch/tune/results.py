"""What a search reports while it runs (:class:`TuneProgress`) and gives back: one
:class:`TrialRecord` per trial and the :class:`TuneResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagloc_cli.batch.tune.objective import Evaluation, Scoring


@dataclass
class TrialRecord:
    number: int
    state: str  # "complete" | "pruned" | "failed"
    params: dict[str, Any]
    evaluation: Evaluation
    intermediate: list[float] = field(default_factory=list)  # the value after each tuning log
    pruned_after: str = ""  # the last log a pruned trial ran
    prune_reason: str = ""  # "diverged" | "median" (Optuna's MedianPruner)
    role: str = ""  # trial 0: "defaults", or "defaults, moved onto the space"


@dataclass
class TuneProgress:
    stage: str  # "baseline+trials" | "trials" | "holdout"
    trials_total: int
    trials_done: int
    trials_failed: int
    best_value: float | None
    baseline_value: float | None
    cases_done: int
    cases_running: int
    elapsed_s: float
    trials_pruned: int = 0
    finished: list[TrialRecord] = field(default_factory=list)  # told since the last report


@dataclass
class TuneResult:
    objective: str
    base_set: str
    trials: list[TrialRecord]
    best: TrialRecord
    baseline: Evaluation
    best_filter_params: dict[str, Any]
    best_fusion_params: dict[str, Any]
    holdout_baseline: Evaluation | None
    holdout_best: Evaluation | None
    importance: dict[str, float]
    importance_note: str
    out_dir: Path
    wall_s: float
    engine: str
    startup_s: float
    parallel_trials: int
    scoring: Scoring = field(default_factory=Scoring)
    seeds: list[int] = field(default_factory=list)
    tuning_logs: list[str] = field(default_factory=list)
    holdout_logs: list[str] = field(default_factory=list)
    selected_by: str = "mean"  # "mean" | "cv"
    cv: dict[str, Any] | None = None
    reference: dict[str, float] | None = None  # log label -> reference error
    warnings: list[str] = field(default_factory=list)
    prune: bool = True
    trial0: dict[str, Any] = field(default_factory=dict)  # the defaults as a point of the space
    trial0_moved: list[str] = field(default_factory=list)  # base values moved onto the space
    baseline_trial: int | None = None  # 0 when trial 0 is the baseline (the defaults' figures)
