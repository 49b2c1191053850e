"""Fused replay from a log's images against from its recorded detections: accuracy and speed.

Usage::

    tagloc simulate --sample corridor_low --out cl.bag --detections apriltag_ros
    tagloc simulate --sample corridor_low --out cl2 --format ros2-sqlite3 --detections apriltag_msgs
    python benchmarks/recorded_detections.py cl.bag cl2 --maps maps --seeds 3

For each log, each tag source (``images`` and ``detections``) and each seed: a fused replay
(the experiment's: the paper's resample update, starting at the first ground-truth pose), its
mean position error against the log's ground truth, and the replay's speed (x real time). The
images are detected by ``--detector`` (default: the official library, which apriltag_ros uses).
Prints one line per (log, source) and the detections' error relative to the images'.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from tagloc_cli.errors import LogError
from tagloc_cli.evaluation import evaluate_runs
from tagloc_cli.mcl import AmclParams
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay, write_run


def _case(log: Path, maps: Path, source: str, seed: int, out: Path, detector: str
          ) -> tuple[float, float]:
    cfg = ReplayConfig(log_path=log, map_path=maps / "corridor.yaml", mode="fused",
                       fusion={"tag_update": "resample", "tag_source": source,
                               "tag_detector": detector},
                       tags_path=maps / "corridor_tags.yaml", seed=seed,
                       initial=InitialPose("gt", source="benchmark"))
    t0 = time.perf_counter()
    result = run_replay(cfg)
    wall = time.perf_counter() - t0
    write_run(result, out, AmclParams.from_mapping({}).to_dict())
    run = evaluate_runs([out]).runs[0]
    return float(run.metrics.position_m.mean), result.log_duration_s / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--maps", type=Path, default=Path("maps"))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--detector", default="apriltag",
                    help="the images' detector (apriltag: the official library, as apriltag_ros)")
    ap.add_argument("--runs", type=Path, default=Path("/tmp/tagloc_recorded_runs"))
    args = ap.parse_args()
    for log in args.logs:
        means: dict[str, float] = {}
        for source in ("images", "detections"):
            errs, speeds = [], []
            for seed in range(args.seeds):
                try:
                    e, x = _case(log, args.maps, source, seed,
                                 args.runs / f"{log.name}_{source}_{seed}", args.detector)
                except LogError as exc:  # a detections-only log has no images
                    print(f"{log.name:24s} {source:10s} {exc}", flush=True)
                    break
                errs.append(e)
                speeds.append(x)
            if not errs:
                continue
            means[source] = statistics.fmean(errs)
            print(f"{log.name:24s} {source:10s} mean position error {means[source]:.4f} m "
                  f"(seeds: {', '.join(f'{e:.4f}' for e in errs)}); replay x"
                  f"{statistics.median(speeds):.0f} real time", flush=True)
        if len(means) < 2:
            continue
        rel = means["detections"] / means["images"] - 1.0
        print(f"{log.name:24s} detections vs images: {100 * rel:+.1f} %", flush=True)


if __name__ == "__main__":
    main()
