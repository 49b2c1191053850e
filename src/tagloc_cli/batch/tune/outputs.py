"""A finished search's folder: best_params.yaml (nav2's parameter file layout), trials.csv,
summary.json and the objective and importance figures, written all at once (:func:`write_tune`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from tagloc_cli import __version__
from tagloc_cli.batch.manifest import Manifest
from tagloc_cli.batch.tune.results import TuneResult
from tagloc_cli.batch.tune.space import Dimension
from tagloc_cli.io_utils import atomic_path


def _nav2_params(filter_params: dict[str, Any], fusion_params: dict[str, Any]) -> dict[str, Any]:
    amcl = dict(filter_params)
    ip = amcl.get("initial_pose")
    if isinstance(ip, list | tuple) and len(ip) == 3:  # nav2 spells the pose as a mapping
        amcl["initial_pose"] = {"x": float(ip[0]), "y": float(ip[1]), "z": 0.0, "yaw": float(ip[2])}
    doc: dict[str, Any] = {"amcl": {"ros__parameters": amcl}}
    if fusion_params:
        doc["tagloc"] = {"ros__parameters": dict(fusion_params)}
    return doc


def _trials_csv(result: TuneResult, space: list[Dimension]) -> str:
    import csv
    import io

    names = [d.name for d in space]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["number", "state", "value", "pos_mean", "pos_rmse", "yaw_mean", "n_cases",
                "n_failed", "wall_s", *names, "error"])

    def num(v: float | None) -> str:
        return "" if v is None else repr(float(v))

    for r in result.trials:
        e = r.evaluation
        w.writerow([r.number, r.state, num(e.value), num(e.pos_mean), num(e.pos_rmse),
                    num(e.yaw_mean), e.n_cases, e.n_failed, f"{e.wall_s:.3f}",
                    *[r.params.get(n, "") for n in names], e.error])
    return buf.getvalue()


def _plots(result: TuneResult, objective_png: Path, importance_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = {"mean": "mean position error (m)", "rmse": "position RMSE (m)",
             "weighted": "pos mean + W * yaw mean"}[result.objective]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    done = [r for r in result.trials if r.state == "complete"]
    xs = [r.number for r in done]
    ys = [float(r.evaluation.value or 0.0) for r in done]
    ax.plot(xs, ys, "o", color="tab:blue", ms=4, label="trial")
    best_x, best_y, cur = [], [], math.inf
    for x, y in zip(xs, ys, strict=True):
        cur = min(cur, y)
        best_x.append(x)
        best_y.append(cur)
    ax.step(best_x, best_y, where="post", color="tab:red", label="best so far")
    failed = [r.number for r in result.trials if r.state != "complete"]
    if failed and ys:
        ax.plot(failed, [max(ys)] * len(failed), "x", color="gray",
                label="failed")
    if result.baseline.value is not None:
        ax.axhline(result.baseline.value, color="k", ls="--", lw=1, label="baseline")
    ax.set_xlabel("trial number")
    ax.set_ylabel(label)
    ax.set_title(f"tagloc tune: {len(result.trials)} trials, best {result.best.evaluation.value:.4g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(objective_png)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, max(2.5, 0.4 * len(result.importance) + 1.5)), dpi=100)
    if result.importance:
        items = sorted(result.importance.items(), key=lambda kv: kv[1])
        ax.barh([k for k, _ in items], [v for _, v in items], color="tab:blue")
        ax.set_xlabel(f"importance ({result.importance_note.split(' (')[0]})")
    else:
        ax.text(0.5, 0.5, result.importance_note, ha="center", va="center", wrap=True)
        ax.set_axis_off()
    ax.set_title("parameter importance")
    fig.tight_layout()
    fig.savefig(importance_png)
    plt.close(fig)


def write_tune(result: TuneResult, space: list[Dimension], manifest: Manifest, seed: int,
               yaw_weight: float, tune_logs: list[str], held: list[str]) -> None:
    """DIR: best_params.yaml, trials.csv, objective.png, importance.png, summary.json."""
    import json

    best = result.best
    header = (f"# tagloc tune {__version__}: best of {len(result.trials)} trials (trial "
              f"{best.number}), objective {result.objective} = {best.evaluation.value!r}"
              f" (baseline {result.baseline.value!r}, set {result.base_set!r})\n")
    text = header + yaml.safe_dump(_nav2_params(result.best_filter_params,
                                                result.best_fusion_params), sort_keys=False)
    summary = {
        "tagloc_version": __version__, "manifest": str(manifest.path.resolve()),
        "objective": result.objective, "yaw_weight": yaw_weight, "seed": seed,
        "sampler": "optuna TPESampler", "base_set": result.base_set,
        "space": [d.describe() for d in space], "tuning_logs": tune_logs, "holdout_logs": held,
        "seeds": manifest.seeds, "trials": len(result.trials),
        "trials_failed": sum(r.state != "complete" for r in result.trials),
        "parallel_trials": result.parallel_trials,
        "baseline": result.baseline.to_dict(),
        "best": {"number": best.number, "params": best.params, **best.evaluation.to_dict()},
        "holdout": None if result.holdout_best is None or result.holdout_baseline is None else {
            "baseline": result.holdout_baseline.to_dict(), "best": result.holdout_best.to_dict()},
        "importance": result.importance, "importance_note": result.importance_note,
        "engine": result.engine, "engine_startup_s": round(result.startup_s, 3),
        "wall_s": round(result.wall_s, 3),
    }
    out = result.out_dir
    with atomic_path(out, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "best_params.yaml").write_text(text, encoding="utf-8")
        (tmp / "trials.csv").write_text(_trials_csv(result, space), encoding="utf-8")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n",
                                          encoding="utf-8")
        _plots(result, tmp / "objective.png", tmp / "importance.png")
