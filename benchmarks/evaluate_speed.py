"""How long `tagloc evaluate` takes on a one-hour run: 36 000 estimates at 10 Hz, ground truth at
50 Hz (180 000 TUM rows), with a map and a tag map, end to end through evaluate_runs + write_report.

    /work/venv/bin/python benchmarks/evaluate_speed.py [--runs N]

Prints seconds for reading + association + metrics (evaluate_runs) and for the report (figures,
CSV, JSON, Markdown, HTML).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tagloc_cli import geometry
from tagloc_cli.evaluation import evaluate_runs, write_report
from tagloc_cli.trajectory.tum import write_tum

BASE_NS = 1_700_000_000 * 1_000_000_000
DURATION_S = 3600.0


def truth(t_s: np.ndarray) -> np.ndarray:
    # Laps of a 20 m x 10 m ellipse, heading along the path.
    w = 2 * np.pi / 120.0
    x = 10.0 * np.cos(w * t_s)
    y = 5.0 * np.sin(w * t_s)
    yaw = np.arctan2(5.0 * np.cos(w * t_s), -10.0 * np.sin(w * t_s))
    return np.column_stack([x, y, yaw])


def build(folder: Path, n_runs: int) -> tuple[list[Path], Path]:
    rng = np.random.default_rng(7)
    k = np.arange(int(DURATION_S * 50) + 1)
    write_tum(folder / "gt.tum", BASE_NS + k * 20_000_000, truth(k / 50.0))
    img = np.full((300, 500), 254, np.uint8)
    img[:5, :] = img[-5:, :] = img[:, :5] = img[:, -5:] = 0
    cv2.imwrite(str(folder / "map.pgm"), img)
    (folder / "map.yaml").write_text(
        "image: map.pgm\nresolution: 0.05\norigin: [-12.5, -7.5, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    (folder / "tags.yaml").write_text(
        "tags:\n" + "".join(
            f"  - {{id: {i}, position: [{10 * np.cos(a):.3f}, {5 * np.sin(a):.3f}, 0.5], "
            "orientation: [0.5, -0.5, 0.5, -0.5]}\n"
            for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False))))
    runs = []
    for r in range(n_runs):
        run = folder / f"run{r}"
        run.mkdir()
        ke = np.arange(int(DURATION_S * 10))
        t_s = ke / 10.0 + 0.013  # not on a ground-truth stamp: interpolation everywhere
        stamps = BASE_NS + np.round(t_s * 1e9).astype(np.int64)
        est = truth(t_s)
        est[:, :2] += rng.normal(0, 0.2, (len(ke), 2))
        est[:, 2] = geometry.wrap_angle(est[:, 2] + rng.normal(0, 0.03, len(ke)))
        n_tags = (rng.random(len(ke)) < 0.2).astype(int)
        seg = np.where(n_tags > 0, "tags", "no_tags")
        rows = ["stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,"
                "reason,n_tags,tag_ids,segment"]
        rows += [
            f"{s},{x:.6f},{y:.6f},{a:.6f},0.01,0,0.01,0.001,500,250,gate,{n},"
            f"{'3' if n else ''},{g}"
            for s, (x, y, a), n, g in zip(stamps.tolist(), est.tolist(), n_tags.tolist(),
                                          seg.tolist(), strict=True)
        ]
        (run / "trajectory.csv").write_text("\n".join(rows) + "\n")
        write_tum(run / "trajectory.tum", stamps, est)
        write_tum(run / "odometry.tum", stamps, truth(t_s) * [1.02, 1.0, 1.0])
        (run / "run.json").write_text(json.dumps({
            "command": "replay", "mode": "fused" if r % 2 else "amcl",
            "log": {"path": "x.bag"}, "map": str(folder / "map.yaml"),
            "tags": str(folder / "tags.yaml"), "topics": {"ground_truth": "/gt"},
            "laser_range_m": 5.0 if r < 2 else 20.0,
        }))
        runs.append(run)
    return runs, folder / "gt.tum"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        runs, gt = build(folder, args.runs)
        t0 = time.perf_counter()
        result = evaluate_runs(runs, ground_truth=gt)
        t1 = time.perf_counter()
        write_report(result, folder / "report")
        t2 = time.perf_counter()
        n = sum(r.metrics.n_matched for r in result.runs)
        print(f"runs: {args.runs}, estimates matched: {n}, ground truth rows: 180001")
        print(f"evaluate_runs (read + associate + metrics): {t1 - t0:.2f} s")
        print(f"write_report (figures + files): {t2 - t1:.2f} s")
        print(f"total: {t2 - t0:.2f} s")


if __name__ == "__main__":
    main()
