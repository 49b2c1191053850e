"""Whether a search's result holds on logs it never saw: held-out logs from another manifest
(:func:`holdout_entries`), a reference's errors to compare with (:func:`reference_errors`), and
leave-one-log-out cross-validation over the tuning logs (:func:`cross_validate`).

Cross-validation here: a trial fits nothing to the logs (its parameters are drawn, not
estimated), so the left-out figure of one fixed trial, averaged over the folds, is just its
training figure. What does overfit is the *choice* among trials: a trial can be best because it
is excellent on one log and poor on another. So ``--cv``

- ranks trials by :func:`worst_ratio`: the largest, over the tuning logs, of the trial's figure
  on a log divided by the defaults' on it (a trial at 0.8 everywhere beats one at 0.5 on one log
  and 1.1 on another); and
- reports the leave-one-log-out estimate of that whole choice (:func:`cross_validate`): for each
  tuning log, the trial this rule picks from the *other* logs, scored on the left-out one; the
  figure is the mean over the logs. That is what the search is expected to give on a log like
  these that it never saw.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from tagloc_cli.batch.manifest import LogEntry, Manifest
from tagloc_cli.batch.tune.objective import Evaluation
from tagloc_cli.batch.tune.results import TrialRecord
from tagloc_cli.errors import BatchError
from tagloc_cli.io_utils import check_input_file

REFERENCE_COLUMNS = ("log", "error_m")


def holdout_entries(tuning: Manifest, held: Manifest) -> list[LogEntry]:
    """The held-out manifest's logs; refused when one of them is also a tuning log."""
    tuning_logs = {e.log: e for e in tuning.logs}
    for e in held.logs:
        if e.log in tuning_logs:
            raise BatchError(f"--holdout-manifest {str(held.path)!r}: log {str(e.log)!r} is also in the tuning "
                             f"manifest {str(tuning.path)!r} (as {tuning_logs[e.log].label!r}); a held-out log "
                             "must be one the search never sees")
    return list(held.logs)


def load_reference_errors(path: Path | str) -> dict[str, float]:
    """A CSV with columns ``log`` (a log's label, its name: in the manifest, or its file stem)
    and ``error_m`` (the reference's error on it, in the objective's unit)."""
    path = Path(path)
    check_input_file(path, "reference errors", BatchError)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise BatchError(f"reference errors {str(path)!r} is not a text CSV") from None
    rows = list(csv.DictReader(text.splitlines()))
    if not rows or any(c not in rows[0] for c in REFERENCE_COLUMNS):
        raise BatchError(f"reference errors {str(path)!r}: expected a CSV with the columns "
                         f"{', '.join(REFERENCE_COLUMNS)}")
    out: dict[str, float] = {}
    for i, r in enumerate(rows, start=2):
        try:
            v = float(r["error_m"])
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or v < 0:
            raise BatchError(f"reference errors {str(path)!r} line {i}: error_m {r['error_m']!r}; "
                             "expected metres >= 0")
        out[str(r["log"]).strip()] = v
    return out


def reference_errors(entries: list[LogEntry], given: dict[str, float] | None,
                     source: str) -> dict[str, float] | None:
    """Each log's reference error (``given`` by label, else the manifest's
    ``reference_error_m``); None when there is none at all; refused when some log lacks one."""
    have = {e.label: (given or {}).get(e.label, e.reference_error_m) for e in entries}
    if given is None and all(v is None for v in have.values()):
        return None
    missing = [lab for lab, v in have.items() if v is None]
    if missing:
        raise BatchError(f"{source}: no reference error for log {missing[0]!r}"
                         f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}; "
                         f"every tuning and held-out log needs one (logs: {list(have)})")
    return {k: float(v) for k, v in have.items() if v is not None}


def mean_of(per_log: dict[str, float], labels: list[str]) -> float | None:
    vals = [per_log[lab] for lab in labels if lab in per_log]
    return math.fsum(vals) / len(vals) if vals and len(vals) == len(labels) else None


def worst_ratio(ev: Evaluation, baseline: Evaluation, labels: list[str]) -> float | None:
    """max over ``labels`` of the trial's figure / the defaults' figure (None if one is missing)."""
    ratios = []
    for lab in labels:
        v, b = ev.per_log.get(lab), baseline.per_log.get(lab)
        if v is None or b is None or not b > 0:
            return None
        ratios.append(v / b)
    return max(ratios) if ratios else None


def select(records: list[TrialRecord], baseline: Evaluation, labels: list[str], by_cv: bool
           ) -> TrialRecord | None:
    """The best complete trial on ``labels``: by the mean over them, or by :func:`worst_ratio`."""
    scored = []
    for r in records:
        if r.state != "complete":
            continue
        s = worst_ratio(r.evaluation, baseline, labels) if by_cv else mean_of(r.evaluation.per_log, labels)
        if s is not None:
            scored.append((s, r.number, r))
    return min(scored, key=lambda t: (t[0], t[1]))[2] if scored else None


def cross_validate(records: list[TrialRecord], baseline: Evaluation, labels: list[str]
                   ) -> dict[str, Any] | None:
    """Leave-one-log-out estimate of the ``--cv`` choice (see the module docstring)."""
    if len(labels) < 2:
        return None
    folds: list[dict[str, Any]] = []
    values: list[float] = []
    for lab in labels:
        rest = [x for x in labels if x != lab]
        pick = select(records, baseline, rest, by_cv=True)
        if pick is None:
            return None
        values.append(pick.evaluation.per_log[lab])
        folds.append({"left_out": lab, "trial": pick.number, "value": values[-1],
                      "baseline": baseline.per_log.get(lab)})
    return {"value": math.fsum(values) / len(values), "folds": folds,
            "rule": "per fold: the complete trial with the lowest worst-log ratio to the defaults "
                    "on the other logs, scored on the left-out log"}
