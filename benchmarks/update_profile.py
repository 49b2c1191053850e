"""Where one filter update's time goes: motion, sensor, weights, resample, cluster/estimate.

    python benchmarks/update_profile.py [--counts 2000 10000 100000] [--reps 9]
        [--models likelihood_field beam beam_tempered]

Same map, path and scans as ``benchmarks/filter_speed.py`` (0.05 m corridor with an L-turn,
360-beam scans, 60 used beams, min_particles = max_particles = N). Each update runs the pieces
of ``Amcl.step`` one by one and times each (median ms over the timed updates):

* ``motion``: ``Amcl.predict`` (the odometry model's sampling);
* ``sensor``: the laser model's log-likelihoods (``Amcl.laser_log_likelihood``: scan
  preparation, end points / ray casting, the per-beam terms and their sum);
* ``weights``: ``ParticleFilter.update`` (add, normalize, w_slow / w_fast);
* ``resample``: ``Amcl.finish_update`` (systematic draw, shuffle, recovery, KLD cut, bins);
* ``estimate``: ``Amcl.estimate`` (clusters, the heaviest cluster's mean, covariances).

Times are CPU time of this thread (``time.thread_time``): on a shared machine they leave out
the waits for a core, so the split stays readable under load. ``total`` is the sum; the last
column is the largest stage and its share. ``--idle-ms``: a sleep before each update (what
filter_speed.py's alternation with nav2's worker does to the process; on this machine an
update that follows a 22 ms sleep costs about twice the CPU time of one that follows another
update, wherever its time goes). The replay-side stages (log
reading, decoding, detection, output) are profiled by the replay benchmarks, not here.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from filter_speed import make_amcl, make_inputs

STAGES = ("motion", "sensor", "weights", "resample", "estimate")


def profile(inputs: dict[str, np.ndarray], model: str, n: int, reps: int,
            warmup: int = 2, idle_ms: float = 0.0) -> dict[str, float]:
    amcl, scans = make_amcl(inputs, model, n)
    times: dict[str, list[float]] = {s: [] for s in STAGES}
    sensor = getattr(amcl, "laser_log_likelihood", None)
    if sensor is None:  # an older checkout (PYTHONPATH=<it>/src): correct_laser's sensor half
        from tagloc_cli.mcl.laser import LikelihoodFieldProbModel

        def sensor(scan: Any) -> np.ndarray | None:
            if isinstance(amcl.laser, LikelihoodFieldProbModel):
                return amcl.laser.log_likelihood(amcl.filter.poses, scan,
                                                 converged=amcl.filter.converged)
            return amcl.laser.log_likelihood(amcl.filter.poses, scan)
    for i in range(warmup + reps):
        odom = inputs["odom"][i]
        if idle_ms > 0.0:
            time.sleep(idle_ms / 1e3)
        t = [time.thread_time()]
        amcl.begin_update(odom, force=True)
        amcl.predict(odom)
        t.append(time.thread_time())
        ll = sensor(scans[i])
        t.append(time.thread_time())
        weighted = ll is not None and amcl.filter.update(ll)
        t.append(time.thread_time())
        amcl.finish_update(odom, weighted)
        t.append(time.thread_time())
        amcl.estimate()
        t.append(time.thread_time())
        if i >= warmup:
            for s, a, b in zip(STAGES, t[:-1], t[1:], strict=True):
                times[s].append((b - a) * 1e3)
    return {s: float(np.median(v)) for s, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[2000, 10000, 100000])
    ap.add_argument("--reps", type=int, default=9, help="timed updates (fewer at 1e5)")
    ap.add_argument("--models", nargs="+", default=["likelihood_field", "beam", "beam_tempered"])
    ap.add_argument("--idle-ms", type=float, default=0.0,
                    help="sleep this long before each update, as filter_speed.py's process "
                         "sleeps while nav2's worker runs its update (~20 ms at 2 000)")
    args = ap.parse_args()
    inputs = make_inputs(2 + args.reps)
    print("| model | particles | " + " | ".join(f"{s} ms" for s in STAGES)
          + " | total ms | largest stage |")
    print("|" + "---|" * (len(STAGES) + 4))
    for model in args.models:
        for n in args.counts:
            reps = args.reps if n < 50000 else max(3, args.reps // 3)
            st = profile(inputs, model, n, reps, idle_ms=args.idle_ms)
            total = sum(st.values())
            top = max(st, key=lambda s: st[s])
            print(f"| {model} | {n:,} | " + " | ".join(f"{st[s]:.3f}" for s in STAGES)
                  + f" | {total:.3f} | {top} {100 * st[top] / total:.0f}% |", flush=True)


if __name__ == "__main__":
    main()
