"""The start check's measure (replay.scans.start_fit) on the sample and real logs: the share of the
first weighed scan's end points within START_FIT_DIST_M of an obstacle at the true start, at
starts a little off it, and at a start in another frame (jarvis' own /pose_ground_truth).

    python benchmarks/start_fit.py [--data /work/shared/real_logs] [--logs NAME ...]

Each row is one ``run_replay`` stopped at its first update: the loop's own check is wrapped to
record the share it computes (so the figure is the loop's, on the scan the loop weighs first).
The true starts are the real logs' README ones (benchmarks/real_logs.py's LOGS) and, for the
sample logs, their ground-truth topic at the first scan (``--initial-pose gt``). "off d m": the
true start moved d m along +x and turned by d / 2 rad (nav2's initial covariance is 0.5 m and
0.26 rad one sigma). Each cell: the share at the start / the best share over the initial cloud
(nav2's default covariance, the poses the check tries). Prints one table; the threshold
(START_FIT_MIN_SHARE) is printed with it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_logs import DATA, LOGS
from tagloc_cli.replay import InitialPose, ReplayConfig, loop, run_replay, scans

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = {  # log, map, mode
    "corridor_low": ("sample_logs/corridor_low.bag", "maps/corridor.yaml"),
    "corridor_high": ("sample_logs/corridor_high.bag", "maps/corridor.yaml"),
    "office": ("sample_logs/office", "maps/office.yaml"),
    "symmetric_kidnap": ("sample_logs/symmetric_kidnap.mcap", "maps/symmetric.yaml"),
}
OFFSETS_M = (0.0, 0.25, 0.5, 1.0)


class _StopError(Exception):
    pass


def measure(config: ReplayConfig) -> tuple[float, float, int, list[float]]:
    seen: list[Any] = []

    def record(obs: Any, pose: np.ndarray, cloud: np.ndarray, occ_map: Any, params: Any,
               counters: Any) -> None:
        at_pose, n = scans.start_fit(obs, pose, occ_map, params)
        best = scans.cloud_fit(obs, cloud, occ_map, params)
        seen.append((float(at_pose[0]), best, n, [float(v) for v in pose]))
        raise _StopError

    real = loop.check_start_fit
    loop.check_start_fit = record  # type: ignore[assignment]
    try:
        run_replay(config)
    except _StopError:
        pass
    finally:
        loop.check_start_fit = real  # type: ignore[assignment]
    return seen[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("TAGLOC_REAL_LOGS", DATA)))
    ap.add_argument("--logs", nargs="+", default=[*SAMPLES, *LOGS, "jarvis_complex_topic_gt",
                                                  "jarvis_circular_topic_gt"])
    args = ap.parse_args()
    print(f"distance {scans.START_FIT_DIST_M} m, warning below {scans.START_FIT_MIN_SHARE:.2f}")
    print(f"{'log':26s} {'start':>30s} " + " ".join(f"{'off ' + format(d, 'g'):>10s}" for d in OFFSETS_M))
    for name in args.logs:
        base = name.removesuffix("_topic_gt")
        if name in SAMPLES:
            log, mp = SAMPLES[name]
            cfg = ReplayConfig(ROOT / log, ROOT / mp, initial=InitialPose("gt"))
            _, _, _, start = measure(cfg)
        else:
            real = LOGS[base]
            topics = {"scan": real.scan_topic} if real.scan_topic else {}
            cfg = ReplayConfig(args.data / real.bag, args.data / real.map, topics=topics,
                               base_frame=real.base_frame, initial=InitialPose("gt" if name != base else "pose",
                                                                             np.array(real.start)))
            _, _, _, start = measure(cfg)
        cells = []
        for d in OFFSETS_M if name == base else (0.0,):
            pose = np.array(start) + np.array([d, 0.0, d / 2])
            cfg.initial = InitialPose("pose", pose)
            share, best, n, _ = measure(cfg)
            cells.append(f"{share:5.2f}/{best:4.2f}")
        print(f"{name:26s} {'(' + ', '.join(f'{v:.2f}' for v in start) + ')':>30s} " + " ".join(cells)
              + f"   ({n} end points)", flush=True)


if __name__ == "__main__":
    main()
