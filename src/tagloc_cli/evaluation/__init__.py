"""Trajectory evaluation: association, alignment, metrics (pure math), reports and figures.

Entry points: :func:`evaluate_runs` / :func:`evaluate_trajectory` (``api``) and
:func:`write_report` (``report``, imported lazily because it pulls in matplotlib). What they read:
run folders (``run_folder``) and ground truth (``ground_truth``); what they give back: ``results``.
"""

from __future__ import annotations

from typing import Any

from tagloc_cli.evaluation.api import evaluate_runs, evaluate_trajectory
from tagloc_cli.evaluation.results import EvaluationResult, RunEvaluation, TrajectoryEvaluation


def write_report(*args: Any, **kwargs: Any) -> Any:
    """See :func:`tagloc_cli.evaluation.report.write_report`."""
    from tagloc_cli.evaluation.report import write_report as _write_report

    return _write_report(*args, **kwargs)


__all__ = [
    "EvaluationResult", "RunEvaluation", "TrajectoryEvaluation", "evaluate_runs",
    "evaluate_trajectory", "write_report",
]
