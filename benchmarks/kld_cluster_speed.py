"""CPU time of the KLD count and the clustering on particle clouds of a given size and spread.

    python benchmarks/kld_cluster_speed.py [--counts 2000 10000 100000] [--spreads 0.3 3.0]
        [--reps 31]

The filter's fixed-count benchmarks (``filter_speed.py``, ``update_profile.py``: min_particles =
max_particles) skip the KLD count, which every replay with nav2's defaults runs at each
resampling. Here each cloud is N poses ~ N(0, spread^2) in x and y (metres) and
N(0, (spread / 3)^2) in yaw, binned as nav2 (0.5 m, 10 degrees); per N and spread it prints the
median CPU time (``time.thread_time``) of:

* ``kld_cut(bin_keys(...))``: the packed keys and np.unique's sort (the reference);
* ``kld_keep(...)``: the same count from a dense bin grid (the filter's path);
* ``cluster_labels(...)``: the estimate's clusters.

Both counts are checked equal on every cloud.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np


def cpu_us(fn: Callable[[], object], reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.thread_time()
        fn()
        times.append(time.thread_time() - t0)
    return float(np.median(times)) * 1e6


def main() -> None:
    from tagloc_cli.mcl.cluster import cluster_labels
    from tagloc_cli.mcl.kld import bin_keys, kld_cut, kld_keep

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[2000, 10000, 100000])
    ap.add_argument("--spreads", type=float, nargs="+", default=[0.3, 3.0])
    ap.add_argument("--reps", type=int, default=31)
    args = ap.parse_args()
    bxy, byaw, err, z = 0.5, math.radians(10), 0.05, 0.99
    print("| particles | spread m | kld_cut(bin_keys) us | kld_keep us | ratio | clusters us |"
          " kept | clusters |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.counts:
        reps = args.reps if n < 50000 else max(5, args.reps // 4)
        for spread in args.spreads:
            rng = np.random.default_rng(0)
            p = rng.normal(0.0, [spread, spread, spread / 3.0], (n, 3))
            p[:, 2] = np.mod(p[:, 2] + math.pi, 2 * math.pi) - math.pi
            lo = max(1, n // 20)
            want = kld_cut(bin_keys(p, bxy, byaw), err, z, lo, n)
            got = kld_keep(p, bxy, byaw, err, z, lo, n)
            assert got == want, (n, spread, got, want)
            ref = cpu_us(lambda: kld_cut(bin_keys(p, bxy, byaw), err, z, lo, n), reps)  # noqa: B023
            new = cpu_us(lambda: kld_keep(p, bxy, byaw, err, z, lo, n), reps)  # noqa: B023
            clu = cpu_us(lambda: cluster_labels(p, bxy, byaw), reps)  # noqa: B023
            k = cluster_labels(p, bxy, byaw)[1]
            print(f"| {n:,} | {spread:g} | {ref:.1f} | {new:.1f} | {ref / new:.2f}x | {clu:.1f} |"
                  f" {got:,} | {k} |", flush=True)


if __name__ == "__main__":
    main()
