"""What scan de-skew costs per filter update, beside the laser model's own time.

    python benchmarks/deskew_cost.py [--beams 1440] [--particles 2000] [--reps 50]

A NAV350-like scan (``--beams`` over 360 degrees, 0.125 s sweep, 8 Hz) of a robot turning at
0.5 rad/s while driving 0.6 m/s, with 25 Hz odometry, in the 0.05 m corridor map of
``benchmarks/filter_speed.py`` (the readings cast from its first pose). Timed (median CPU time of
this thread, ``time.thread_time``, over ``--reps`` repetitions after a warm-up):

* ``beam_motion``: the replay's per-beam base motion (the odometry interpolated at a beam's
  time, then relative to the stamp's pose), once per update: at the beams the default model
  keeps (``max_beams``; the whole sweep's coverage still checked), as the replay computes it,
  and at every beam, as evaluate's map agreement does;
* ``prepare_scan`` without / with de-skew (the used beams' virtual scan);
* the sensor stage (``log_likelihood``) of ``beam_tempered`` (tagloc's default) and
  ``likelihood_field`` at ``--particles`` particles, without / with de-skew (the models read the
  prepared scan unchanged, so the difference is prepare_scan's).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from filter_speed import RANGE_MAX, RES, make_inputs


def median_ms(fn, reps: int) -> float:  # type: ignore[no-untyped-def]
    fn()
    out = []
    for _ in range(reps):
        t = time.thread_time()
        fn()
        out.append(time.thread_time() - t)
    return 1e3 * statistics.median(out)


def main() -> None:
    from tagloc_cli.diagnostics import Counters
    from tagloc_cli.maps import OccupancyMap
    from tagloc_cli.mcl import AmclParams, LaserObservation
    from tagloc_cli.mcl.laser import LikelihoodFieldModel, prepare_scan, used_beams
    from tagloc_cli.mcl.laser_beam import BeamModel
    from tagloc_cli.mcl.laser_tempered import BeamTemperedModel
    from tagloc_cli.mcl.raycast import RangeCaster
    from tagloc_cli.replay.odometry import OdomHistory
    from tagloc_cli.replay.scans import beam_motion

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--beams", type=int, default=1440)
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--reps", type=int, default=50)
    args = ap.parse_args()

    inputs = make_inputs(1)
    m = OccupancyMap(grid=inputs["grid"], resolution_m=RES, origin=np.zeros(3))
    truth = inputs["truth"][0]
    n = args.beams
    angles = np.arange(n) * (2 * np.pi / n)
    rng = np.random.default_rng(0)
    ranges = RangeCaster(m).cast(truth[None, :2], truth[2:3], angles, RANGE_MAX)[0]
    t0, ti = 1_700_000_000_000_000_000, 0.125 / (n - 1)
    hist = OdomHistory()
    for k in range(-5, 10):  # 25 Hz odometry: 0.6 m/s, 0.5 rad/s
        t = k * 0.04
        hist.push(t0 + round(t * 1e9), (0.6 * t, 0.0, 0.5 * t))

    class Scan:
        topic, stamp_ns, ranges_m, scan_time_s, time_increment_s = "/scan", t0, ranges, 0.125, ti

    params = AmclParams.from_mapping({"max_particles": args.particles})
    counters = Counters()
    odom0 = hist.at(t0)
    motion = beam_motion(Scan, hist, odom0, 10**10, params, counters)
    assert motion is not None
    plain = LaserObservation(ranges, angles, np.array([0.1, 0.0, 0.0]), 0.05, RANGE_MAX)
    skewed = LaserObservation(ranges, angles, np.array([0.1, 0.0, 0.0]), 0.05, RANGE_MAX,
                              beam_motion=motion)
    poses = truth + rng.normal(0.0, [0.1, 0.1, 0.05], (args.particles, 3))
    rule = BeamTemperedModel.rule
    rows = [(f"beam_motion (the {len(used_beams(n, params, rule))} used beams)", "-",
             median_ms(lambda: beam_motion(Scan, hist, odom0, 10**10, params, counters, rule), args.reps)),
            ("beam_motion (all beams)", "-",
             median_ms(lambda: beam_motion(Scan, hist, odom0, 10**10, params, counters), args.reps))]
    rows.append(("prepare_scan", "off", median_ms(lambda: prepare_scan(plain, params), args.reps)))
    rows.append(("prepare_scan", "on", median_ms(lambda: prepare_scan(skewed, params), args.reps)))
    for name, cls in (("beam_tempered", BeamTemperedModel), ("likelihood_field", LikelihoodFieldModel)):
        p = AmclParams.from_mapping({"laser_model_type": name})
        model: BeamModel | LikelihoodFieldModel = cls(p, m)
        for label, obs in (("off", plain), ("on", skewed)):
            rows.append((f"{name} sensor stage, N={args.particles}", label,
                         median_ms(lambda obs=obs, model=model: model.log_likelihood(poses, obs), args.reps)))
    print(f"{'stage':44s} {'deskew':>6s} {'ms':>8s}")
    for stage, label, ms in rows:
        print(f"{stage:44s} {label:>6s} {ms:8.3f}")


if __name__ == "__main__":
    main()
