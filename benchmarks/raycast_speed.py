"""The beam models' ray caster alone: construction and one update's casting, per map.

    python benchmarks/raycast_speed.py MAP.yaml [MAP.yaml ...] [--particles 500 2000]
        [--beams 60] [--range-max 30] [--reps 9] [--seed 0]

Per map: the RangeCaster's construction (CPU seconds, the fastest of 3), its table size and cone
set; then, per particle count, ``cast_reduce`` of one scan's worth of rays (a cloud of particles
around a random free cell, sigma 0.1 m / 0.05 rad, ``--beams`` bearings over 360 degrees, every
beam limited to 2 m as the beam model limits a ray to its reading + cutoff) with a plain row sum
as the reduce: CPU ms per call (median of ``--reps``, after one warm-up), ns per ray, and the
numpy passes the rays made (ray-passes per ray, and how many rays the final cell-by-cell walk
took). A new cloud is drawn for every rep (the same ones for every run with the same seed).
Times are this thread's CPU time (``time.thread_time``): on a shared machine they leave out the
waits for a core. To compare two checkouts, run this script with each one's ``src`` on
PYTHONPATH (an older checkout without the walk prints 0 walked rays).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np


def _cpu(fn: Callable[[], object], reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t = time.thread_time()
        fn()
        out.append(time.thread_time() - t)
    return out


def _clouds(free: np.ndarray, n: int, count: int, rng: np.random.Generator
            ) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for _ in range(count):
        c = free[rng.integers(0, len(free))]
        out.append((c + rng.normal(0.0, 0.1, (n, 2)),
                    rng.uniform(-math.pi, math.pi) + rng.normal(0.0, 0.05, n)))
    return out


def _passes(rc: Any, clouds: list[tuple[np.ndarray, np.ndarray]], bearings: np.ndarray,
            range_max: float, limit: np.ndarray) -> tuple[int, int]:
    """(ray-passes, rays walked) over casts of ``clouds``, counted by wrapping the passes."""
    from tagloc_cli.mcl import raycast

    passes, walked = [0], [0]
    # (an older checkout has no _walk: its figure is then 0)
    orig_pass, orig_walk = raycast.RangeCaster._pass, getattr(raycast.RangeCaster, "_walk", None)

    def count_pass(self: Any, ws: Any, bs: np.ndarray, *a: Any) -> None:
        passes[0] += bs.shape[0]
        orig_pass(self, ws, bs, *a)

    def count_walk(self: Any, bs: np.ndarray, *a: Any) -> None:
        walked[0] += bs.shape[0]
        assert orig_walk is not None
        orig_walk(self, bs, *a)

    raycast.RangeCaster._pass = count_pass  # type: ignore[method-assign]
    if orig_walk is not None:
        raycast.RangeCaster._walk = count_walk  # type: ignore[method-assign]
    try:
        for xy, yaw in clouds:
            rc.cast(xy, yaw, bearings, range_max, limit)
    finally:
        raycast.RangeCaster._pass = orig_pass  # type: ignore[method-assign]
        if orig_walk is not None:
            raycast.RangeCaster._walk = orig_walk  # type: ignore[method-assign]
    return passes[0], walked[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("maps", nargs="+", type=Path)
    ap.add_argument("--particles", type=int, nargs="+", default=[500, 2000])
    ap.add_argument("--beams", type=int, default=60)
    ap.add_argument("--range-max", type=float, default=30.0)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from tagloc_cli.maps import load_map
    from tagloc_cli.mcl.raycast import RangeCaster

    print("| map | construction s | table MB | cones | particles | ms per cast | ns per ray "
          "| ray-passes per ray | walked rays per cast |")
    print("|---|---|---|---|---|---|---|---|---|")
    bearings = np.linspace(-math.pi, math.pi, args.beams, endpoint=False)
    limit = np.full(args.beams, 2.0)
    for path in args.maps:
        m = load_map(path)
        build = min(_cpu(partial(RangeCaster, m), 3))
        rc = RangeCaster(m)
        free = m.free_cells_world()
        rng = np.random.default_rng(args.seed)
        for n in args.particles:
            clouds = _clouds(free, n, args.reps + 1, rng)
            passes, walked = _passes(rc, clouds[1:], bearings, args.range_max, limit)
            it = iter(clouds)
            times = _cpu(lambda: rc.cast_reduce(*next(it), bearings, args.range_max,  # noqa: B023
                                                lambda r: r.sum(axis=1), limit), args.reps + 1)
            ms = float(np.median(times[1:])) * 1e3
            rays = n * args.beams
            print(f"| {path.parent.name}/{path.name} | {build:.3f} | {rc.nbytes / 2**20:.0f} "
                  f"| {len(rc.cone_qs)} | {n} | {ms:.3f} | {ms * 1e6 / rays:.1f} "
                  f"| {passes / (rays * args.reps):.2f} | {walked / args.reps:.0f} |")


if __name__ == "__main__":
    main()
