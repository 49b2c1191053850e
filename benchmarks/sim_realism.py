"""Which simulator degradations reproduce the paper's AMCL errors in the corridor (issue 19).

    python benchmarks/sim_realism.py --set odom.slip_rate_hz=0.2 --set laser.noise_std_m=0.03 \
        [--seeds 3] [--modes amcl] [--jobs 2] [--work DIR]

Writes the two corridor logs (the shipped samples' exact configurations, same seed, with the
``--set`` settings on top), replays ``--modes`` x {low, high} x ``--seeds`` as ``tagloc
experiment`` does (first ground-truth pose, no alignment), and prints mean +- std over seeds of
the mean position and |yaw| error beside the paper's Table 1 (AMCL 0.31 / 0.28 m, 0.053 /
0.054 rad). The settings that land within the issue's tolerance are the README's "realistic" row
(``tagloc experiment --realistic``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from tagloc_cli.experiment import LOGS, PAPER_TABLE1, Case, _run_case
from tagloc_cli.sim.config import apply_overrides
from tagloc_cli.sim.run import simulate
from tagloc_cli.sim.samples import get_sample


def sd(a: np.ndarray) -> float:
    return float(a.std(ddof=1)) if a.size > 1 else 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", action="append", default=[], help="simulator setting key=value")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--modes", nargs="+", default=["amcl"], choices=["amcl", "fused", "hybrid"])
    ap.add_argument("--maps", type=Path, default=Path("maps"))
    ap.add_argument("--work", type=Path, default=None, help="folder for the logs and runs")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="sim_realism_"))
    logs, runs = work / "logs", work / "runs"
    logs.mkdir(parents=True, exist_ok=True)
    runs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for laser, name in LOGS.items():
        cfg = apply_overrides(get_sample(f"corridor_{laser}").config(), list(args.set))
        simulate(cfg, logs / name, force=True)
    sim_s = time.perf_counter() - t0
    print(f"settings: {' '.join(args.set) or '(sample defaults)'}  (logs in {sim_s:.1f} s)")
    for mode in args.modes:
        for laser in LOGS:
            res = [_run_case(Case(mode, laser, s), str(logs), str(args.maps), str(runs), {})
                   for s in range(args.seeds)]
            pos = np.array([r.pos_mean_m for r in res])
            yaw = np.array([r.yaw_mean_rad for r in res])
            paper = PAPER_TABLE1.get((mode, laser), (float("nan"), float("nan")))
            print(f"{mode:7s} {laser:4s} pos {pos.mean():.3f} +- {sd(pos):.3f} m  yaw "
                  f"{yaw.mean():.4f} +- {sd(yaw):.4f} rad   (paper {paper[0]} m, {paper[1]} rad)",
                  flush=True)
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
