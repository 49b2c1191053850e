"""A trial's value: each case's objective (``mean``, ``rmse`` or ``weighted``, see the package
docstring) from its metrics, each log's robust aggregate over its seeds, and the trial's value:
the mean over the logs (every log counts the same, however many seeds or estimates it has).

Two aggregates over a log's seeds (:class:`Scoring`):

- ``mean`` (the default) with a divergence penalty: a case whose objective exceeds
  ``diverged_m`` counts as diverged and costs ``DIVERGED_COST x diverged_m`` instead of its
  own value. The cap keeps one 12 m run from outweighing everything else by its size (how far a
  lost filter wanders is luck too); the doubling makes any divergence cost more than any gain
  the other seeds can give, so a parameter set that diverges once in 9 seeds loses to one that
  never does.
- ``median``: the median of the seeds' values (penalised the same way), which ignores a minority
  of bad seeds; with 3 seeds it forgives one divergence in three, so it rewards the typical run,
  not the worst.

``diverged_m`` None turns the penalty off (the raw values are aggregated).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

from tagloc_cli.batch.cases import CaseSpec, low_match
from tagloc_cli.batch.engines.base import Outcome
from tagloc_cli.errors import BatchError

OBJECTIVES = ("mean", "rmse", "weighted")
AGGREGATES = ("mean", "median")
#: a diverged case costs this many times --diverged-m
DIVERGED_COST = 2.0


@dataclass(frozen=True)
class Scoring:
    """How a case's metrics become a number and a log's seeds one figure."""

    objective: str = "mean"
    yaw_weight: float = 1.0
    aggregate: str = "mean"
    diverged_m: float | None = 1.0

    def check(self) -> None:
        if self.objective not in OBJECTIVES:
            raise BatchError(f"--objective {self.objective!r}: expected one of {list(OBJECTIVES)}")
        if self.aggregate not in AGGREGATES:
            raise BatchError(f"--aggregate {self.aggregate!r}: expected one of {list(AGGREGATES)}")
        if not math.isfinite(self.yaw_weight) or self.yaw_weight < 0:
            raise BatchError(f"--yaw-weight {self.yaw_weight!r}: expected a number >= 0")
        if self.diverged_m is not None and not (math.isfinite(self.diverged_m) and self.diverged_m > 0):
            raise BatchError(f"--diverged-m {self.diverged_m!r}: expected a number of metres > 0")

    def to_dict(self) -> dict[str, Any]:
        return {"objective": self.objective, "yaw_weight": self.yaw_weight,
                "aggregate": self.aggregate, "diverged_m": self.diverged_m,
                "diverged_cost_m": None if self.diverged_m is None else DIVERGED_COST * self.diverged_m}


def case_objective(metrics: dict[str, Any], objective: str, yaw_weight: float) -> float | None:
    pm, pr, ym = metrics.get("pos_mean"), metrics.get("pos_rmse"), metrics.get("yaw_mean")
    if objective == "mean":
        return float(pm) if pm is not None else None
    if objective == "rmse":
        return float(pr) if pr is not None else None
    if pm is None or ym is None:
        return None
    return float(pm) + yaw_weight * float(ym)


def mean_or_none(values: list[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


def log_aggregate(values: list[float], scoring: Scoring) -> float:
    """One log's figure from its seeds' objective values (penalised, then mean or median)."""
    d = scoring.diverged_m
    cost = [DIVERGED_COST * d if d is not None and v > d else v for v in values]
    if scoring.aggregate == "median":
        return float(statistics.median(cost))
    return math.fsum(cost) / len(cost)


@dataclass
class Evaluation:
    """One parameter assignment over a set of cases."""

    value: float | None
    n_cases: int
    n_failed: int
    pos_mean: float | None
    pos_rmse: float | None
    yaw_mean: float | None
    wall_s: float
    error: str = ""
    per_case: list[dict[str, Any]] = field(default_factory=list)
    per_log: dict[str, float] = field(default_factory=dict)  # log label -> its aggregate
    n_diverged: int = 0
    matched_min: float | None = None  # the lowest fraction of estimates matched in any case

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "n_cases": self.n_cases, "n_failed": self.n_failed,
                "n_diverged": self.n_diverged, "per_log": dict(self.per_log),
                "pos_mean": self.pos_mean, "pos_rmse": self.pos_rmse, "yaw_mean": self.yaw_mean,
                "matched_min": self.matched_min,
                "wall_s": round(self.wall_s, 3), "error": self.error, "cases": self.per_case}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Evaluation:
        """What :meth:`to_dict` wrote (the journal of an interrupted search)."""
        return cls(value=d["value"], n_cases=int(d["n_cases"]), n_failed=int(d["n_failed"]),
                   pos_mean=d["pos_mean"], pos_rmse=d["pos_rmse"], yaw_mean=d["yaw_mean"],
                   wall_s=float(d["wall_s"]), error=str(d.get("error", "")),
                   per_case=list(d.get("cases", [])),
                   per_log={str(k): float(v) for k, v in d.get("per_log", {}).items()},
                   n_diverged=int(d.get("n_diverged", 0)), matched_min=d.get("matched_min"))

    def low_match_cases(self) -> list[str]:
        """'log seed S (F % matched)' for every :func:`~tagloc_cli.batch.cases.low_match` case."""
        return [f"{c['log']} seed {c['seed']} ({100 * c['matched_fraction']:.0f} % matched)"
                for c in self.per_case if low_match(c.get("matched_fraction"))]


def aggregate_cases(cases: list[CaseSpec], outcomes: dict[str, Outcome],
                    scoring: Scoring) -> Evaluation:
    """The evaluation of the cases that have an outcome (a pruned trial's are a prefix of its
    logs); none of value when a case failed or matched no ground truth."""
    pm: list[float] = []
    pr: list[float] = []
    ym: list[float] = []
    errors: list[str] = []
    per_case = []
    by_log: dict[str, list[float]] = {}
    wall = 0.0
    n_div = 0
    matched: list[float] = []
    d = scoring.diverged_m
    ran = [c for c in cases if c.name in outcomes]
    for c in ran:
        o = outcomes[c.name]
        wall += o.wall_s
        if not o.ok:
            errors.append(f"{c.log_label} seed {c.seed}: {o.error}")
            per_case.append({"log": c.log_label, "seed": c.seed, "status": "failed",
                             "error": o.error})
            continue
        m = o.value.get("metrics", {}) if isinstance(o.value, dict) else {}
        v = case_objective(m, scoring.objective, scoring.yaw_weight)
        diverged = False
        if v is None or not math.isfinite(v):
            errors.append(f"{c.log_label} seed {c.seed}: no estimate matched the ground truth")
        else:
            by_log.setdefault(c.log_label, []).append(v)
            diverged = d is not None and v > d
            n_div += diverged
        for lst, k in ((pm, "pos_mean"), (pr, "pos_rmse"), (ym, "yaw_mean")):
            if m.get(k) is not None:
                lst.append(float(m[k]))
        mf = m.get("matched_fraction")
        if mf is not None:
            matched.append(float(mf))
        per_case.append({"log": c.log_label, "seed": c.seed, "status": "ok", "value": v,
                         "diverged": diverged, "matched_fraction": mf,
                         **{k: m.get(k) for k in ("pos_mean", "pos_rmse", "yaw_mean")}})
    per_log = {lab: log_aggregate(vs, scoring) for lab, vs in by_log.items()}
    value = mean_or_none(list(per_log.values())) if not errors and per_log else None
    return Evaluation(value=value, n_cases=len(ran), n_failed=len(ran) - sum(map(len, by_log.values())),
                      pos_mean=mean_or_none(pm), pos_rmse=mean_or_none(pr), yaw_mean=mean_or_none(ym), wall_s=wall,
                      error="; ".join(errors), per_case=per_case, per_log=per_log, n_diverged=n_div,
                      matched_min=min(matched) if matched else None)
