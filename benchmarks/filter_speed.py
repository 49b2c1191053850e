"""Time one filter update (motion + laser + resample + estimate) per particle count and laser model.

    python benchmarks/filter_speed.py [--counts 500 2000 10000 100000] [--reps 7] [--rounds 5] [--block 10]
        [--nav2-python /work/amcl-venv/bin/python]

The map is a 0.05 m corridor built here: 30 m along x, then an L-turn 10 m along y, 2 m wide,
walls 0.1 m, unknown outside. A robot drives along it; scans have 360 beams (range_max 30 m,
1 cm noise) of which the models use 60 (max_beams, nav2's subsampling). The particle count is
fixed (min_particles = max_particles = N) so every model and nav2 do the same work.

With ``--nav2-python`` the same map, initial pose, odometry and scans are run through the nav2_amcl
C core (the Python package ``amcl``, beam model only, GPL: install it only in a separate venv, never
as a tagloc dependency) in a subprocess with that interpreter, one particle count at a time,
taking turns with tagloc. Its ``update`` is nav2's odometry update + beam sensor update +
``pf_update_resample`` (which also computes the cluster statistics). Figures are medians in ms;
ratios are tagloc / nav2 from the same run (the machine is shared: absolute numbers are noisy).
Each side's CPU time (``time.thread_time``) is measured too: it leaves out the time a process
waits for a core while other jobs run, so its ratio moves less with the machine's load. With
``--rounds R`` the alternation runs R times in one process and every round's ratio is printed.
Tagloc's process sleeps while nav2's worker runs its update, and on this machine an update
that follows a ~20 ms sleep costs up to twice the CPU time of one that follows other work
(``benchmarks/update_profile.py --idle-ms``): the first tagloc model after nav2 pays it, which
weighs most on the fastest update (likelihood_field at 2 000 particles). Overlapping nav2's
update with tagloc's does not help: the two then share the cores and both slow down (nav2's
CPU time 23 -> 35 ms at 2 000 in one such trial). ``--block K`` lets each side make K updates in a
row in its turn (the same steps, in order): only the first of each K follows a wait, as in a
replay, where one update follows another, and the medians are of steady-state updates.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RES = 0.05
RANGE_MAX = 30.0
N_RAYS = 360


# --------------------------------------------------------------------------- shared inputs


def corridor_grid() -> np.ndarray:
    w, h = int(32 / RES), int(14 / RES)
    g = np.full((h, w), -1, dtype=np.int8)

    def box(x0: float, x1: float, y0: float, y1: float, val: int) -> None:
        g[round(y0 / RES):round(y1 / RES), round(x0 / RES):round(x1 / RES)] = val

    box(0.9, 31.1, 0.9, 3.1, 100)
    box(28.9, 31.1, 0.9, 13.1, 100)
    box(1.0, 31.0, 1.0, 3.0, 0)
    box(29.0, 31.0, 1.0, 13.0, 0)
    return g


def trajectory(n_steps: int) -> np.ndarray:
    """Poses every 0.1 m along the corridor's centre line, turning into the L at the end."""
    poses = []
    x, y, yaw = 3.0, 2.0, 0.0
    for _ in range(n_steps):
        poses.append((x, y, yaw))
        if x < 30.0:
            x += 0.1
        else:
            yaw = min(math.pi / 2, yaw + 0.2)
            y += 0.1 if yaw > 1.0 else 0.0
    return np.array(poses)


def make_inputs(n_steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    from tagloc_cli.maps import OccupancyMap
    from tagloc_cli.mcl.raycast import RangeCaster

    g = corridor_grid()
    m = OccupancyMap(grid=g, resolution_m=RES, origin=np.zeros(3))
    truth = trajectory(n_steps)
    angles = np.linspace(-math.pi, math.pi, N_RAYS, endpoint=False)
    rc = RangeCaster(m)
    rng = np.random.default_rng(seed)
    ranges = np.stack([rc.cast(p[None, :2], p[2:3], angles, RANGE_MAX)[0] for p in truth])
    ranges = np.clip(ranges + rng.normal(0, 0.01, ranges.shape), 0.0, RANGE_MAX)
    return {"grid": g, "truth": truth, "odom": truth.copy(), "angles": angles, "ranges": ranges}


INIT_STD = (0.3, 0.3, 0.2)


# --------------------------------------------------------------------------- tagloc side


def make_amcl(inputs: dict[str, np.ndarray], model: str, n: int,
              pkg: str = "tagloc_cli") -> tuple[Any, list[Any]]:
    """``(amcl, scans)``: package ``pkg``'s Amcl for ``model`` on the corridor map with n
    particles (min_particles = max_particles = n, no update_min_d / update_min_a, seed 1),
    initialised around the path's first pose, and the scans as its LaserObservations: what
    this script, update_profile.py and update_ab.py time. ``pkg`` is imported by name when
    called (update_ab.py's copy of another checkout is ``tagloc_other``)."""
    maps = importlib.import_module(f"{pkg}.maps")
    mcl = importlib.import_module(f"{pkg}.mcl")
    m = maps.OccupancyMap(grid=inputs["grid"], resolution_m=RES, origin=np.zeros(3))
    params = mcl.AmclParams.from_mapping({"laser_model_type": model, "min_particles": n,
                                          "max_particles": n, "update_min_d": 0.0,
                                          "update_min_a": 0.0})
    amcl = mcl.Amcl(params, m, np.random.default_rng(1))
    amcl.initialize_gaussian(inputs["truth"][0], np.diag(np.square(INIT_STD)))
    scans = [mcl.LaserObservation(r, inputs["angles"], range_min_m=0.05, range_max_m=RANGE_MAX)
             for r in inputs["ranges"]]
    return amcl, scans


class TaglocRunner:
    def __init__(self, inputs: dict[str, np.ndarray], model: str, n: int) -> None:
        self.amcl, self.scans = make_amcl(inputs, model, n)
        self.inputs = inputs

    def step(self, i: int) -> tuple[float, float]:
        """One update; (wall ms, CPU ms of this thread)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        est = self.amcl.step(self.inputs["odom"][i], self.scans[i], force=True)
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        assert est is not None
        return dt * 1e3, dc * 1e3


# --------------------------------------------------------------------------- nav2 side


def nav2_worker(npz_path: str, n: int) -> None:
    """Runs inside the interpreter that has the ``amcl`` package (no tagloc import here).

    Reads step numbers on stdin, answers each with the update's wall and CPU time in ms.
    """
    import amcl  # type: ignore[import-not-found]

    d = np.load(npz_path)
    g = d["grid"]
    grid = amcl.create_occupancy_grid_from_list(g.astype(int).tolist(), RES, 0.0, 0.0)
    lp = amcl.LaserParameters(0.5, 0.05, 0.05, 0.5, 0.2, 0.1, 0.0, 60)  # nav2 defaults
    mp = amcl.MotionParameters(0.2, 0.2, 0.2, 0.2, 0.2)
    loc = amcl.AMCL(n, n, 0.0, 0.0, mp, lp, "differential")
    loc.set_map(grid)
    cov = amcl.Matrix3D()
    for i, s in enumerate(INIT_STD):
        cov.set(i, i, s * s)
    t0 = d["truth"][0]
    loc.set_initial_pose(amcl.Vector3D(float(t0[0]), float(t0[1]), float(t0[2])), cov)
    angles = d["angles"]
    print("ready", flush=True)
    for line in sys.stdin:
        i = int(line)
        scan = amcl.create_laser_scan_from_list(
            [[float(r), float(a)] for r, a in zip(d["ranges"][i], angles, strict=True)], RANGE_MAX)
        o = d["odom"][i]
        pose = amcl.Vector3D(float(o[0]), float(o[1]), float(o[2]))
        start, cpu = time.perf_counter(), time.thread_time()
        loc.update(scan, pose)
        print(f"{(time.perf_counter() - start) * 1e3:.6f} {(time.thread_time() - cpu) * 1e3:.6f}",
              flush=True)


class Nav2Runner:
    def __init__(self, python: str, npz_path: str, n: int) -> None:
        self.proc = subprocess.Popen([python, __file__, "--nav2-worker", npz_path, str(n)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the nav2 worker did not start (is `amcl` installed there?)")

    def step(self, i: int) -> tuple[float, float]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        wall, cpu = self.proc.stdout.readline().split()
        return float(wall), float(cpu)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


# --------------------------------------------------------------------------- main


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--nav2-worker":
        nav2_worker(sys.argv[2], int(sys.argv[3]))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[500, 2000, 10000, 100000])
    ap.add_argument("--reps", type=int, default=9, help="timed updates per round (fewer at 1e5)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="rounds of --reps alternating updates in this process; each round's "
                         "medians and ratios are printed, the table uses all rounds")
    ap.add_argument("--block", type=int, default=1,
                    help="consecutive updates each side makes in its turn (1: update by update). "
                         "A side's first update after its turn waits pays the idle penalty "
                         "(module docstring); with a block only one in --block does, as in a "
                         "replay, where updates follow one another")
    ap.add_argument("--models", nargs="+",
                    default=["likelihood_field", "likelihood_field_prob", "beam"])
    ap.add_argument("--nav2-python", help="interpreter with the `amcl` Python package")
    args = ap.parse_args()

    warmup = 1
    max_steps = 360  # the scripted path (corridor, then the L) is this long
    rows = []
    print(f"load average at start: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        npz = str(Path(tmp) / "inputs.npz")
        inputs = make_inputs(max_steps)
        np.savez(npz, **inputs)
        for n in args.counts:
            reps = args.reps if n < 50000 else max(2, args.reps // 3)
            steps = 1 + warmup + reps * args.rounds
            if steps > max_steps:
                raise SystemExit(f"--reps x --rounds + 2 must be <= {max_steps}, got {steps}")
            runners: dict[str, TaglocRunner | Nav2Runner] = {}
            if args.nav2_python:
                runners["nav2 beam"] = Nav2Runner(args.nav2_python, npz, n)
            for model in args.models:
                runners[model] = TaglocRunner(inputs, model, n)
            wall: dict[str, list[float]] = {name: [] for name in runners}
            cpu: dict[str, list[float]] = {name: [] for name in runners}
            # take turns update by update (or --block updates at a time), so that load from other
            # jobs hits every side alike; step 0 is nav2's motion-less first update, then
            # warm-up, then the timed ones
            for lo in range(0, steps, args.block):
                for name, runner in runners.items():
                    for i in range(lo, min(steps, lo + args.block)):
                        dt, dc = runner.step(i)
                        if i > warmup:
                            wall[name].append(dt)
                            cpu[name].append(dc)
            for runner in runners.values():
                if isinstance(runner, Nav2Runner):
                    runner.close()
            if "nav2 beam" in runners and "beam" in runners and args.rounds > 1:
                ratios = []
                for r in range(args.rounds):
                    sl = slice(r * reps, (r + 1) * reps)
                    nv, bm = np.median(wall["nav2 beam"][sl]), np.median(wall["beam"][sl])
                    cr = np.median(cpu["beam"][sl]) / np.median(cpu["nav2 beam"][sl])
                    ratios.append(bm / nv)
                    print(f"{n} particles, round {r + 1}: nav2 {nv:.2f} ms, beam {bm:.2f} ms, "
                          f"beam / nav2 {bm / nv:.2f}x (CPU time {cr:.2f}x)")
                print(f"{n} particles: median of the {args.rounds} rounds' beam / nav2: "
                      f"{np.median(ratios):.2f}x")
            row: dict[str, float] = {"n": n}
            row.update({name: float(np.median(v)) for name, v in wall.items()})
            row.update({f"cpu {name}": float(np.median(v)) for name, v in cpu.items()})
            rows.append(row)
            print(f"... {n} particles done", file=sys.stderr, flush=True)
    print(f"load average at end: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")

    cols = [c for c in ["nav2 beam", *args.models] if c in rows[0]]
    head = "| particles | " + " | ".join(f"{c} ms" for c in cols)
    if "nav2 beam" in cols:
        head += (" | beam / nav2 | beam / nav2 (CPU time) | likelihood_field / nav2 beam"
                 " | likelihood_field / nav2 (CPU time)")
    print(head + " |")
    print("|" + "---|" * head.count("|"))
    for row in rows:
        cells = [f"{row['n']:,}"] + [f"{row[c]:.2f}" for c in cols]
        if "nav2 beam" in cols:
            nv = row["nav2 beam"]
            cells.append(f"{row['beam'] / nv:.2f}x" if "beam" in row else "-")
            cells.append(f"{row['cpu beam'] / row['cpu nav2 beam']:.2f}x" if "beam" in row
                         else "-")
            cells.append(f"{row['likelihood_field'] / nv:.3f}x" if "likelihood_field" in row
                         else "-")
            cells.append(f"{row['cpu likelihood_field'] / row['cpu nav2 beam']:.3f}x"
                         if "likelihood_field" in row else "-")
        print("| " + " | ".join(cells) + " |")
    if "nav2 beam" in cols:
        # every model's CPU time (this thread's) and its ratio to nav2's, from the same run
        print()
        print("| particles | nav2 beam CPU ms | " + " | ".join(
            f"{c} CPU ms | {c} / nav2 (CPU)" for c in args.models) + " |")
        print("|" + "---|" * (2 + 2 * len(args.models)))
        for row in rows:
            nc = row["cpu nav2 beam"]
            cells = [f"{row['n']:,}", f"{nc:.2f}"]
            for c in args.models:
                cells += [f"{row[f'cpu {c}']:.3f}", f"{row[f'cpu {c}'] / nc:.3f}x"]
            print("| " + " | ".join(cells) + " |")
    # linear growth check: time per particle at the largest vs the 2000 count
    by_n = {r["n"]: r for r in rows}
    if 2000 in by_n and len(rows) > 1:
        big = rows[-1]
        for model in args.models:
            per_small = by_n[2000][model] / 2000
            per_big = big[model] / big["n"]
            cpu_growth = big[f"cpu {model}"] / by_n[2000][f"cpu {model}"]
            print(f"{model}: ms per 1000 particles at 2000: {per_small * 1e3:.3f}, "
                  f"at {big['n']:,}: {per_big * 1e3:.3f}; growth 2000 -> {big['n']:,}: "
                  f"{big[model] / by_n[2000][model]:.1f}x (CPU time {cpu_growth:.1f}x)")


if __name__ == "__main__":
    main()
