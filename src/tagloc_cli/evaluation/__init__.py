"""Trajectory evaluation: association, alignment, metrics (pure math), reports and figures.

Entry points: :func:`evaluate_runs` / :func:`evaluate_trajectory` (``api``) and
:func:`write_report` (``report``, which pulls in matplotlib). What they read: run folders
(``run_folder``) and ground truth (``ground_truth``); what they give back: ``results``.

The names load on first use (as tagloc_cli.mcl and tagloc_cli.fusion do): a replay's start check
uses :func:`tagloc_cli.evaluation.agreement.end_points` without paying for the API's imports.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from tagloc_cli.lazy_exports import lazy_exports

if TYPE_CHECKING:
    from tagloc_cli.evaluation.api import evaluate_runs, evaluate_trajectory
    from tagloc_cli.evaluation.report import write_report
    from tagloc_cli.evaluation.results import EvaluationResult, RunEvaluation, TrajectoryEvaluation

_EXPORTS = {
    "evaluate_runs": "tagloc_cli.evaluation.api",
    "evaluate_trajectory": "tagloc_cli.evaluation.api",
    "write_report": "tagloc_cli.evaluation.report",
    "EvaluationResult": "tagloc_cli.evaluation.results",
    "RunEvaluation": "tagloc_cli.evaluation.results",
    "TrajectoryEvaluation": "tagloc_cli.evaluation.results",
}

__getattr__, __dir__ = lazy_exports(globals(), _EXPORTS)

__all__ = [
    "EvaluationResult", "RunEvaluation", "TrajectoryEvaluation", "evaluate_runs",
    "evaluate_trajectory", "write_report",
]
