"""What a search reports while it runs (:class:`TuneProgress`) and gives back: one
:class:`TrialRecord` per trial and the :class:`TuneResult`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagloc_cli.batch.tune.objective import Evaluation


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


@dataclass
class TrialRecord:
    number: int
    state: str  # "complete" | "failed"
    params: dict[str, Any]
    evaluation: Evaluation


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
