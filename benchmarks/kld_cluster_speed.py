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

Both counts are checked equal on every cloud. A function called alone in a loop pages its large
temporaries in afresh on every call (glibc returns the freed top of the heap to the system;
~3 us per 4 KB page on this VM: 750-1 100 page faults per call at 10^5 particles, more than the
work), while inside the filter's update loop the heap stays grown (0.4 faults per update at
10^5). So on glibc the benchmark keeps freed memory (``mallopt``: no trimming, no mmap for
large blocks), as the update loop effectively does; ``--malloc-default`` leaves glibc's
defaults. The page faults per call are printed. Run it with ``PYTHONPATH=<checkout>/src`` to time
another checkout (one without ``kld_keep`` prints "-" in its columns).
"""

from __future__ import annotations

import argparse
import ctypes
import math
import time
from collections.abc import Callable

import numpy as np


def keep_freed_memory() -> bool:
    """glibc only: never trim the heap, never mmap large blocks (see the module docstring)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_trim_threshold, 1 << 30)) and bool(
        libc.mallopt(m_mmap_threshold, 1 << 30))


def faults() -> int:
    try:
        import resource
    except ImportError:  # not on Windows
        return 0
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)


def cpu_us(fn: Callable[[], object], reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.thread_time()
        fn()
        times.append(time.thread_time() - t0)
    return float(np.median(times)) * 1e6


def main() -> None:
    from tagloc_cli.mcl import kld
    from tagloc_cli.mcl.cluster import cluster_labels
    from tagloc_cli.mcl.kld import bin_keys, kld_cut

    # an older checkout (PYTHONPATH=<it>/src) has no kld_keep: its column prints "-"
    kld_keep = getattr(kld, "kld_keep", None)

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[2000, 10000, 100000])
    ap.add_argument("--spreads", type=float, nargs="+", default=[0.3, 3.0])
    ap.add_argument("--reps", type=int, default=31)
    ap.add_argument("--malloc-default", action="store_true",
                    help="leave glibc's heap trimming on (every call pages its temporaries in)")
    args = ap.parse_args()
    tuned = not args.malloc_default and keep_freed_memory()
    print(f"freed memory kept (mallopt): {'yes' if tuned else 'no'}")
    bxy, byaw, err, z = 0.5, math.radians(10), 0.05, 0.99
    print("| particles | spread m | kld_cut(bin_keys) us | kld_keep us | ratio | clusters us |"
          " kept | clusters | page faults per call |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in args.counts:
        reps = args.reps if n < 50000 else max(5, args.reps // 4)
        for spread in args.spreads:
            rng = np.random.default_rng(0)
            p = rng.normal(0.0, [spread, spread, spread / 3.0], (n, 3))
            p[:, 2] = np.mod(p[:, 2] + math.pi, 2 * math.pi) - math.pi
            lo = max(1, n // 20)
            want = kld_cut(bin_keys(p, bxy, byaw), err, z, lo, n)
            ref = cpu_us(lambda: kld_cut(bin_keys(p, bxy, byaw), err, z, lo, n), reps)  # noqa: B023
            cells = ["-", "-"]
            if kld_keep is not None:
                got = kld_keep(p, bxy, byaw, err, z, lo, n)
                assert got == want, (n, spread, got, want)
                new = cpu_us(lambda: kld_keep(p, bxy, byaw, err, z, lo, n), reps)  # noqa: B023
                cells = [f"{new:.1f}", f"{ref / new:.2f}x"]
            f0 = faults()
            clu = cpu_us(lambda: cluster_labels(p, bxy, byaw), reps)  # noqa: B023
            per_call = (faults() - f0) / reps
            k = cluster_labels(p, bxy, byaw)[1]
            print(f"| {n:,} | {spread:g} | {ref:.1f} | {' | '.join(cells)} | {clu:.1f} |"
                  f" {want:,} | {k} | {per_call:.0f} |", flush=True)


if __name__ == "__main__":
    main()
