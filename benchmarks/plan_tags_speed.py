"""Time ``plan_tags`` on a 50 m route over a 0.05 m map (the issue's budget: <= 30 s).

    python benchmarks/plan_tags_speed.py [--reps 3] [--map maps/corridor.yaml]

The route: along the shipped corridor map's first corridor from x = 1 m to x = 39 m, then up
the second corridor to y = 13 m (51.0 m in all, every 0.1 m: 510 poses), with a 1 m corner.
Each laser range (5 m, the paper's low-range laser, and 20 m) is planned ``--reps`` times in
this process; the figures are the median wall and CPU (``time.process_time``) seconds and what
the plan chose (on a shared machine the wall time includes waiting for a core; CPU does not).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from tagloc_cli.maps import load_map
from tagloc_cli.planning.plan import plan_tags
from tagloc_cli.planning.route import check_route
from tagloc_cli.planning.sensors import CameraGeometry, LaserGeometry, TagSpec
from tagloc_cli.sim.map_world import route_path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--map", type=Path, default=ROOT / "maps" / "corridor.yaml")
    args = ap.parse_args()
    occ = load_map(args.map)
    path = route_path(np.array([[1.0, 0.0, 0.0], [39.0, 0.0, 0.0], [39.0, 13.0, 0.0]]))
    route = path.pose_at(np.linspace(0.0, path.length_m, 2000))
    check_route(route, occ, "benchmark", str(args.map))
    print(f"map {args.map.name}: {occ.cols}x{occ.rows} cells of {occ.resolution_m} m; route "
          f"{path.length_m:.1f} m")
    for range_m in (5.0, 20.0):
        laser = replace(LaserGeometry(), range_max_m=range_m)
        walls, cpus = [], []
        res = None
        for _ in range(args.reps):
            t0, c0 = time.perf_counter(), time.process_time()
            res = plan_tags(occ, route, laser, CameraGeometry(), TagSpec())
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        assert res is not None
        print(f"laser {range_m:4.0f} m: {len(res.s_m)} poses, {len(res.candidates.xy)} candidates, "
              f"{len(res.chosen)} tags, {len(res.stretches)} blind stretches; wall "
              f"{statistics.median(walls):.2f} s, cpu {statistics.median(cpus):.2f} s "
              f"(median of {args.reps})")


if __name__ == "__main__":
    main()
