"""A trial's value: each case's objective (``mean``, ``rmse`` or ``weighted``, see the package
docstring) from its metrics, and :func:`aggregate_cases`, which turns one parameter assignment's
case outcomes into its :class:`Evaluation` (the mean over the cases; none when a case failed)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from tagloc_cli.batch.cases import CaseSpec
from tagloc_cli.batch.engines.base import Outcome

OBJECTIVES = ("mean", "rmse", "weighted")



def case_objective(metrics: dict[str, Any], objective: str, yaw_weight: float) -> float | None:
    pm, pr, ym = metrics.get("pos_mean"), metrics.get("pos_rmse"), metrics.get("yaw_mean")
    if objective == "mean":
        return float(pm) if pm is not None else None
    if objective == "rmse":
        return float(pr) if pr is not None else None
    if pm is None or ym is None:
        return None
    return float(pm) + yaw_weight * float(ym)


def _mean(values: list[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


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

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "n_cases": self.n_cases, "n_failed": self.n_failed,
                "pos_mean": self.pos_mean, "pos_rmse": self.pos_rmse, "yaw_mean": self.yaw_mean,
                "wall_s": round(self.wall_s, 3), "error": self.error, "cases": self.per_case}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Evaluation:
        """What :meth:`to_dict` wrote (the journal of an interrupted search)."""
        return cls(value=d["value"], n_cases=int(d["n_cases"]), n_failed=int(d["n_failed"]),
                   pos_mean=d["pos_mean"], pos_rmse=d["pos_rmse"], yaw_mean=d["yaw_mean"],
                   wall_s=float(d["wall_s"]), error=str(d.get("error", "")),
                   per_case=list(d.get("cases", [])))


def aggregate_cases(cases: list[CaseSpec], outcomes: dict[str, Outcome], objective: str,
                yaw_weight: float) -> Evaluation:
    vals: list[float] = []
    pm: list[float] = []
    pr: list[float] = []
    ym: list[float] = []
    errors: list[str] = []
    per_case = []
    wall = 0.0
    for c in cases:
        o = outcomes[c.name]
        wall += o.wall_s
        if not o.ok:
            errors.append(f"{c.log_label} seed {c.seed}: {o.error}")
            per_case.append({"log": c.log_label, "seed": c.seed, "status": "failed",
                             "error": o.error})
            continue
        m = o.value.get("metrics", {}) if isinstance(o.value, dict) else {}
        v = case_objective(m, objective, yaw_weight)
        if v is None or not math.isfinite(v):
            errors.append(f"{c.log_label} seed {c.seed}: no estimate matched the ground truth")
        else:
            vals.append(v)
        for lst, k in ((pm, "pos_mean"), (pr, "pos_rmse"), (ym, "yaw_mean")):
            if m.get(k) is not None:
                lst.append(float(m[k]))
        per_case.append({"log": c.log_label, "seed": c.seed, "status": "ok", "value": v,
                         **{k: m.get(k) for k in ("pos_mean", "pos_rmse", "yaw_mean")}})
    n_failed = len(cases) - len(vals)
    return Evaluation(value=_mean(vals) if not errors else None, n_cases=len(cases),
                      n_failed=n_failed, pos_mean=_mean(pm), pos_rmse=_mean(pr), yaw_mean=_mean(ym),
                      wall_s=wall, error="; ".join(errors), per_case=per_case)
