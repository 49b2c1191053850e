"""Which simulator degradations reproduce the paper's AMCL errors in the corridor (issue 19).

    python benchmarks/sim_realism.py --set odom.slip_rate_hz=0.2 --set laser.noise_std_m=0.03 \
        [--seeds 3] [--modes amcl fused hybrid] [--survey high] [--work DIR]

Writes the two corridor logs (the shipped samples' exact configurations, same seed, with the
``--set`` settings on top), replays ``--modes`` x {low, high} x ``--seeds`` as ``tagloc
experiment`` does (first ground-truth pose, no alignment), and prints mean +- std over seeds of
the mean position and |yaw| error beside the paper's Table 1 (AMCL 0.31 / 0.28 m, 0.053 /
0.054 rad). The settings that land within the issue's tolerance are the README's "realistic" row
(README). With ``--survey LASER`` the fused modes use a tag map surveyed (``tag-survey``, the
official detector, refined, snapped to the map's walls) from a laser-only AMCL run (seed 0) on
that range's log, not the world's true tag map; its error against the true map is printed.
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


def _surveyed_maps(maps: Path, log: Path, runs: Path, out: Path, laser: str) -> Path:
    """A maps folder whose corridor_tags.yaml is surveyed from a laser-only run on ``log``."""
    import shutil

    from tagloc_cli.tagmap import load_tagmap, save_tagmap
    from tagloc_cli.tags.survey.api import survey_tags
    from tagloc_cli.tags.survey.result import pose_errors

    out.mkdir(parents=True, exist_ok=True)
    for name in ("corridor.yaml", "corridor.pgm"):
        shutil.copy(maps / name, out / name)
    run = _run_case(Case("amcl", laser, 0), str(log.parent), str(maps), str(runs / "survey"), {})
    truth = load_tagmap(maps / "corridor_tags.yaml")
    res = survey_tags(log, runs / "survey" / run.case.name, map_path=maps / "corridor.yaml",
                      snap_to_map=True, tag_size_m=truth.default_size_m,
                      tag_sizes_m={tid: t.size_m for tid, t in truth.tags.items()})
    save_tagmap(res.tagmap, out / "corridor_tags.yaml")
    errs = pose_errors(res.tagmap, truth)
    pos = np.array([e[0] for e in errs.values()])
    rot = np.array([e[1] for e in errs.values()])
    print(f"surveyed {len(errs)}/{len(truth.tags)} tags from the laser-only run on {log.name} "
          f"(its mean error {run.pos_mean_m:.3f} m): tag position error mean {pos.mean():.3f} m, "
          f"max {pos.max():.3f} m; rotation error mean {np.degrees(rot).mean():.2f} deg")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", action="append", default=[], help="simulator setting key=value")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--modes", nargs="+", default=["amcl"], choices=["amcl", "fused", "hybrid"])
    ap.add_argument("--maps", type=Path, default=Path("maps"))
    ap.add_argument("--work", type=Path, default=None, help="folder for the logs and runs")
    ap.add_argument("--survey", choices=list(LOGS), default=None,
                    help="fused modes use a tag map surveyed from a laser-only run on this log")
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
    maps = args.maps
    if args.survey is not None:
        maps = _surveyed_maps(args.maps, logs / LOGS[args.survey], runs, work / "maps", args.survey)
    for mode in args.modes:
        for laser in LOGS:
            res = [_run_case(Case(mode, laser, s), str(logs), str(maps), str(runs), {})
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
