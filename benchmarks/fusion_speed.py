"""Replay speed with tag fusion, and what decoding fewer images costs in accuracy (tagloc issue 5).

For each corridor sample log and each ``tag_frames`` policy, replays in THIS process (one run at
a time, so the timing is not shared with another job) and prints the real-time factor (log
duration / wall time; median over seeds), the frames decoded and run through the detector,
and the position / yaw error (mean over seeds):

- ``latest``: at each filter update only the newest frame since the last update is decoded;
- ``window``: every frame since the last update (within tag_max_age_s) is decoded at the update;
- ``all``: every frame is decoded as it arrives (the slow path).

    python benchmarks/fusion_speed.py [--seeds 3] [--modes resample,weight] [--logs corridor_low,corridor_high]

Target: real-time factor >= 20 with fusion on the corridor logs. Run from the repository root.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from tagloc_cli.evaluation.api import evaluate_trajectory
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
    from tagloc_cli.trajectory.types import Trajectory

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--modes", default="resample,weight")
    ap.add_argument("--logs", default="corridor_low,corridor_high")
    args = ap.parse_args()
    print(f"# fusion speed: {args.seeds} seeds per row, one run at a time")
    print(f"{'log':14} {'mode':9} {'tag_frames':10} {'rtf':>6} {'wall s':>7} {'images':>7} {'decoded':>8} "
          f"{'position m':>11} {'yaw rad':>8}")
    for name in args.logs.split(","):
        log = ROOT / "sample_logs" / f"{name}.bag"
        gt = read_log_ground_truth(log)
        rows: list[tuple[str, str]] = [("amcl", "-")]
        rows += [(m, f) for m in args.modes.split(",") for f in ("latest", "window", "all")]
        for mode, frames in rows:
            rtf, wall, pos, yaw = [], [], [], []
            images = decoded = 0
            for seed in range(args.seeds):
                fused = mode != "amcl"
                cfg = ReplayConfig(log, ROOT / "maps" / "corridor.yaml", mode="fused" if fused else "amcl",
                                   tags_path=ROOT / "maps" / "corridor_tags.yaml" if fused else None,
                                   seed=seed, initial=InitialPose.parse(None),
                                   fusion={"tag_update": mode, "tag_frames": frames} if fused else {})
                t0 = time.perf_counter()
                r = run_replay(cfg)
                wall.append(time.perf_counter() - t0)
                rtf.append(r.realtime_factor)
                ev = evaluate_trajectory(gt, Trajectory(r.stamps_ns(), r.poses()))
                pos.append(ev.metrics.position_m.mean)
                yaw.append(ev.metrics.yaw_rad.mean)
                images = r.counters.counts.get("images", 0)
                decoded = int(r.fusion_stats.get("frames_detected", 0))
            print(f"{name:14} {mode:9} {frames:10} {np.median(rtf):6.1f} {np.median(wall):7.2f} {images:7d} "
                  f"{decoded:8d} {np.mean(pos):11.4f} {np.mean(yaw):8.4f}", flush=True)


if __name__ == "__main__":
    main()
