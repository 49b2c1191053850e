"""Summarise plan_tags_loop.sh's runs, and put a run's error curve beside a plan's stretches.

    python benchmarks/plan_tags_summary.py LOOP_DIR
    python benchmarks/plan_tags_summary.py --curve EVAL_DIR --log LOG --stretches PLAN_stretches.csv

The first form prints, per layout folder under LOOP_DIR (``LOOP_DIR/<name>/s<seed>/eval``),
each seed's mean position error and the mean over seeds (with ``--split-s``: before and after
that time of log, too), and each layout's ratio to the one named ``shipped``. The second prints a run's
position error binned by distance along the route (the log's ground truth gives the distance at
each stamp), marking the bins inside the plan's blind stretches: where laser-only AMCL's error
grows against where plan-tags predicts it.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path

import numpy as np


def _mean_position(eval_dir: Path) -> float:
    m = json.loads((eval_dir / "metrics.json").read_text())
    return float(m["runs"][0]["metrics"]["position_m"]["mean"])


def _split_means(eval_dir: Path, split_s: float) -> tuple[float, float]:
    rows = list(csv.DictReader((eval_dir / "errors.csv").open()))
    t = np.array([float(r["time_s"]) for r in rows])
    e = np.array([float(r["position_error_m"]) for r in rows])
    return float(e[t < split_s].mean()), float(e[t >= split_s].mean())


def summary(root: Path, split_s: float | None = None) -> None:
    means: dict[str, list[float]] = {}
    for layout in sorted(p for p in root.iterdir() if p.is_dir()):
        seeds = sorted((p for p in layout.glob("s*") if (p / "eval" / "metrics.json").is_file()),
                       key=lambda p: int(p.name[1:]))
        if not seeds:
            continue
        vals = [_mean_position(s / "eval") for s in seeds]
        means[layout.name] = vals
        print(f"{layout.name}: {len(vals)} seeds ({', '.join(s.name for s in seeds)}); mean position "
              f"error per seed " + " ".join(f"{v:.4f}" for v in vals)
              + f"; mean {statistics.mean(vals):.4f} m, sd {statistics.pstdev(vals):.4f} m")
        if split_s is not None:
            parts = np.array([_split_means(s / "eval", split_s) for s in seeds])
            print(f"   before {split_s:g} s of log: mean {parts[:, 0].mean():.4f} m; from then on: "
                  f"{parts[:, 1].mean():.4f} m (means over seeds)")
    if "shipped" in means:
        ref = statistics.mean(means["shipped"])
        for name, vals in means.items():
            print(f"{name} / shipped: {statistics.mean(vals) / ref:.3f}")


def curve(eval_dir: Path, log: Path, stretches_csv: Path | None, bin_m: float) -> None:
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth

    gt = read_log_ground_truth(log)
    xy = gt.poses[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    rows = list(csv.DictReader((eval_dir / "errors.csv").open()))
    stamps = np.array([int(r["stamp_ns"]) for r in rows])
    err = np.array([float(r["position_error_m"]) for r in rows])
    s_at = np.interp(stamps.astype(np.float64), gt.stamps_ns.astype(np.float64), s)
    blind: list[tuple[float, float]] = []
    if stretches_csv is not None:
        blind = [(float(r["start_m"]), float(r["end_m"])) for r in csv.DictReader(stretches_csv.open())]
    print(f"{eval_dir}: position error by distance along the route ({bin_m:g} m bins); "
          "* = inside a blind stretch of the plan")
    for lo in np.arange(0.0, s[-1], bin_m):
        sel = (s_at >= lo) & (s_at < lo + bin_m)
        if not sel.any():
            continue
        mid = lo + bin_m / 2
        mark = "*" if any(a <= mid <= b for a, b in blind) else " "
        print(f"  {mark} {lo:5.1f}-{lo + bin_m:5.1f} m: mean {err[sel].mean():.3f}, max "
              f"{err[sel].max():.3f} m ({int(sel.sum())} updates)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("loop_dir", type=Path, nargs="?")
    ap.add_argument("--curve", type=Path, help="an evaluate output folder (errors.csv)")
    ap.add_argument("--log", type=Path, help="the log whose ground truth gives the distance")
    ap.add_argument("--stretches", type=Path, help="a plan's _stretches.csv")
    ap.add_argument("--bin-m", type=float, default=2.0)
    ap.add_argument("--split-s", type=float, help="also the mean error before / after this "
                    "time of log (corridor_low's route reaches the turn at about 61 s)")
    args = ap.parse_args()
    if args.curve is not None:
        if args.log is None:
            ap.error("--curve needs --log")
        curve(args.curve, args.log, args.stretches, args.bin_m)
    if args.loop_dir is not None:
        summary(args.loop_dir, args.split_s)


if __name__ == "__main__":
    main()
