"""A finished search's folder: best_params.yaml (nav2's parameter file layout), trials.csv,
summary.json and the objective and importance figures, written all at once (:func:`write_tune`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from tagloc_cli import __version__
from tagloc_cli.batch.manifest import Manifest
from tagloc_cli.batch.tune.objective import mean_or_none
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


def _num(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def _trials_csv(result: TuneResult, space: list[Dimension]) -> str:
    """One row per trial: its value, each tuning log's aggregate, each case's value (per seed)."""
    import csv
    import io

    names = [d.name for d in space]
    logs = result.tuning_logs
    seed_cols = [f"{lab}@s{s}" for lab in logs for s in result.seeds]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["number", "role", "state", "value", "worst_ratio", "n_diverged", "pruned_after",
                "prune_reason", "pos_mean", "pos_rmse", "yaw_mean", "matched_min", "n_cases",
                "n_failed", "wall_s", *names, *logs, *seed_cols, "error"])
    from tagloc_cli.batch.tune.generalize import worst_ratio

    for r in result.trials:
        e = r.evaluation
        per_case = {f"{c['log']}@s{c['seed']}": c.get("value") for c in e.per_case}
        value = e.value if r.state == "complete" else None
        wr = worst_ratio(e, result.baseline, logs) if r.state == "complete" else None
        w.writerow([r.number, r.role, r.state, _num(value), _num(wr), e.n_diverged, r.pruned_after,
                    r.prune_reason, _num(e.pos_mean), _num(e.pos_rmse), _num(e.yaw_mean),
                    _num(e.matched_min), e.n_cases, e.n_failed, f"{e.wall_s:.3f}",
                    *[r.params.get(n, "") for n in names], *[_num(e.per_log.get(lab)) for lab in logs],
                    *[_num(per_case.get(c)) for c in seed_cols], e.error])
    return buf.getvalue()


def summary_rows(result: TuneResult) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(overall, per log): the training, cross-validated and held-out figures of the defaults,
    the best trial and the reference; and each log's figures."""
    tl, hl = result.tuning_logs, result.holdout_logs
    ref = result.reference
    hb, hbest = result.holdout_baseline, result.holdout_best
    overall = [
        {"row": "defaults", "training": result.baseline.value, "cv": None,
         "held_out": hb.value if hb is not None else None},
        {"row": f"best (trial {result.best.number})", "training": result.best.evaluation.value,
         "cv": result.cv["value"] if result.cv else None,
         "held_out": hbest.value if hbest is not None else None},
    ]
    if ref is not None:
        overall.append({"row": "reference", "training": mean_or_none([ref[lab] for lab in tl]), "cv": None,
                        "held_out": mean_or_none([ref[lab] for lab in hl])})
    per_log = []
    for role, labels, d_ev, b_ev in (("tuning", tl, result.baseline, result.best.evaluation),
                                     ("held-out", hl, hb, hbest)):
        for lab in labels:
            d = d_ev.per_log.get(lab) if d_ev is not None else None
            b = b_ev.per_log.get(lab) if b_ev is not None else None
            r = ref.get(lab) if ref is not None else None
            n_div = sum(bool(c.get("diverged")) for c in (b_ev.per_case if b_ev is not None else [])
                        if c["log"] == lab)
            per_log.append({"log": lab, "role": role, "defaults": d, "best": b, "reference": r,
                            "best_vs_defaults": b / d if b is not None and d else None,
                            "best_vs_reference": b / r if b is not None and r else None,
                            "best_diverged": n_div})
    return overall, per_log


def _plots(result: TuneResult, objective_png: Path, importance_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = objective_figure(result)
    fig.savefig(objective_png)
    plt.close(fig)
    _importance_plot(result, importance_png)


def objective_figure(result: TuneResult) -> Any:
    """The trials' values against their number (a matplotlib Figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = {"mean": "mean position error (m)", "rmse": "position RMSE (m)",
             "weighted": "pos mean + W * yaw mean"}[result.objective]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    # A log axis: a few diverged trials (metres) next to good ones (centimetres apart) would
    # otherwise flatten every good trial into one line.
    done = [r for r in result.trials if r.state == "complete" and r.evaluation.value]
    ok = [r for r in done if not r.evaluation.n_diverged]
    div = [r for r in done if r.evaluation.n_diverged]
    ax.plot([r.number for r in ok], [float(r.evaluation.value or 0) for r in ok], "o",
            color="tab:blue", ms=4, label="trial")
    if div:
        ax.plot([r.number for r in div], [float(r.evaluation.value or 0) for r in div], "o",
                mfc="none", mec="tab:red", ms=6, label="a seed diverged")
    pruned = [r for r in result.trials if r.state == "pruned" and r.intermediate]
    if pruned:
        ax.plot([r.number for r in pruned], [r.intermediate[-1] for r in pruned], "v",
                color="tab:orange", ms=5, label="pruned (value so far)")
    best_x, best_y, cur = [], [], math.inf
    for r in done:
        cur = min(cur, float(r.evaluation.value or 0))
        best_x.append(r.number)
        best_y.append(cur)
    ax.step(best_x, best_y, where="post", color="tab:red", label="best so far (mean)")
    values = [float(r.evaluation.value or 0) for r in done] + [r.intermediate[-1] for r in pruned]
    failed = [r.number for r in result.trials if r.state == "failed"]
    if failed and values:
        ax.plot(failed, [max(values)] * len(failed), "x", color="gray", label="failed")
    if result.baseline.value is not None:
        ax.axhline(result.baseline.value, color="k", ls="--", lw=1, label="defaults")
    if values and min(values) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("trial number")
    ax.set_ylabel(label)
    ax.set_title(f"tagloc tune: {len(result.trials)} trials, best {result.best.evaluation.value:.4g}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _importance_plot(result: TuneResult, importance_png: Path) -> None:
    import matplotlib.pyplot as plt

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


def write_tune(result: TuneResult, space: list[Dimension], manifest: Manifest, seed: int) -> None:
    """DIR: best_params.yaml, trials.csv, objective.png, importance.png, summary.json."""
    import json

    best = result.best
    header = (f"# tagloc tune {__version__}: best of {len(result.trials)} trials (trial "
              f"{best.number}, chosen by {result.selected_by}), objective {result.objective} = "
              f"{best.evaluation.value!r} (defaults {result.baseline.value!r}, set {result.base_set!r})\n")
    text = header + yaml.safe_dump(_nav2_params(result.best_filter_params,
                                                result.best_fusion_params), sort_keys=False)
    overall, per_log = summary_rows(result)
    summary = {
        "tagloc_version": __version__, "manifest": str(manifest.path.resolve()),
        "objective": result.objective, "scoring": result.scoring.to_dict(), "seed": seed,
        "sampler": "optuna TPESampler",
        "pruner": "optuna MedianPruner (after 5 complete trials) + any diverged seed"
                  if result.prune else None,
        "selected_by": result.selected_by, "base_set": result.base_set,
        "space": [d.to_dict() for d in space], "tuning_logs": result.tuning_logs,
        "holdout_logs": result.holdout_logs, "seeds": result.seeds, "trials": len(result.trials),
        "trials_failed": sum(r.state == "failed" for r in result.trials),
        "trials_pruned": sum(r.state == "pruned" for r in result.trials),
        "parallel_trials": result.parallel_trials,
        "table": overall, "per_log": per_log, "cv": result.cv, "reference": result.reference,
        "baseline": result.baseline.to_dict(),
        # trial 0 is the defaults as a point of the space; baseline_trial 0: the "defaults" figures
        # are trial 0's (no separate run), null: a base value lay outside the space (trial0_moved)
        "baseline_trial": result.baseline_trial, "trial0": result.trial0,
        "trial0_moved": result.trial0_moved,
        "best": {"number": best.number, "params": best.params, **best.evaluation.to_dict()},
        "holdout": None if result.holdout_best is None or result.holdout_baseline is None else {
            "baseline": result.holdout_baseline.to_dict(), "best": result.holdout_best.to_dict()},
        "importance": result.importance, "importance_note": result.importance_note,
        "warnings": result.warnings,
        "engine": result.engine, "engine_startup_s": round(result.startup_s, 3),
        "wall_s": round(result.wall_s, 3),
        "trials_per_min": round(60.0 * len(result.trials) / result.wall_s, 3) if result.wall_s > 0 else None,
    }
    out = result.out_dir
    with atomic_path(out, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "best_params.yaml").write_text(text, encoding="utf-8")
        (tmp / "trials.csv").write_text(_trials_csv(result, space), encoding="utf-8")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n",
                                          encoding="utf-8")
        _plots(result, tmp / "objective.png", tmp / "importance.png")
