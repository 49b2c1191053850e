"""Replay speed (x real time) of two source trees side by side, on the same logs, in one run.

    python benchmarks/replay_speed.py --before /path/to/other/checkout [--after CHECKOUT] [--logs l360 intel ...]
        [--data /work/shared/real_logs] [--sim-dir DIR] [--seed 0]

Each log is replayed by ``tagloc replay`` (a fresh process per run, ``PYTHONPATH`` set to each
tree's ``src``), the two trees taking turns log by log, so that load from other jobs on a shared
machine hits both alike. Printed per log and tree:

- ``rtf``: run.json's real-time factor (log duration / the replay's own wall time, in-process);
- ``cpu rtf``: log duration / the process's CPU time (start-up and imports included): the figure
  least disturbed by other jobs on a shared machine;
- the after / before ratio of each, and whether the two trees' trajectory.csv are byte-identical.

Logs: ``l360`` / ``l720`` are simulated here on first use into ``--sim-dir`` (corridor world,
360-degree laser at 10 Hz with 360 / 720 beams, camera off); ``cl_det`` is corridor_low re-simulated
with recorded apriltag_ros detections and no images; ``corridor_low`` is the shipped sample (fused
from its images); ``intel``, ``aces``, ``jarvis_complex``, ``jarvis_circular`` are the real logs of
``--data`` (laser-only, their README's options).
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "real_logs"


def _log_specs(data: Path, sim: Path) -> dict[str, list[str]]:
    fb, jv = data / "freiburg", data / "jarvis"
    jarvis = ["--map", str(jv / "maps" / "i-108_10mm.yaml"), "--scan-topic",
              "/driver_laser_navigation/laser_scan", "--base-frame", "base_footprint"]
    return {
        "l360": [str(sim / "l360.bag"), "--map", str(sim / "maps" / "corridor.yaml")],
        "l720": [str(sim / "l720.bag"), "--map", str(sim / "maps" / "corridor.yaml")],
        "intel": [str(fb / "intel" / "intel.bag"), "--map", str(fb / "intel" / "map.yaml"),
                  "--initial-pose", "0.600266,-0.0320327,-0.354665"],
        "aces": [str(fb / "aces" / "aces.bag"), "--map", str(fb / "aces" / "map.yaml"),
                 "--initial-pose", "0.89706,-0.180771,-0.454003"],
        "jarvis_complex": [str(jv / "jarvis_complex_path_fast.bag"), *jarvis,
                           "--initial-pose", "19.3063,4.6334,3.1144"],
        "jarvis_circular": [str(jv / "jarvis_circular_path_fast.bag"), *jarvis,
                            "--initial-pose", "14.8847,6.0476,3.1202"],
        "corridor_low": [str(ROOT / "sample_logs" / "corridor_low.bag"), "--map", str(ROOT / "maps" / "corridor.yaml"),
                         "--mode", "fused", "--tags", str(ROOT / "maps" / "corridor_tags.yaml")],
        "cl_det": [str(sim / "cl_det.bag"), "--map", str(ROOT / "maps" / "corridor.yaml"), "--mode", "fused",
                   "--tags", str(ROOT / "maps" / "corridor_tags.yaml")],
    }


def _simulate(sim: Path) -> None:
    runs = {
        "l360.bag": ["corridor", "--camera-rate", "0", "--laser-fov", "360", "--laser-step", "1",
                     "--write-maps", str(sim / "maps")],
        "l720.bag": ["corridor", "--camera-rate", "0", "--laser-fov", "360", "--laser-step", "0.5"],
        "cl_det.bag": ["--sample", "corridor_low", "--detections", "apriltag_ros", "--no-images"],
    }
    sim.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    for name, args in runs.items():
        if not (sim / name).exists():
            subprocess.run([sys.executable, "-m", "tagloc_cli", "simulate", *args, "--out", str(sim / name)],
                           check=True, env=env, capture_output=True)


def _replay(tree: Path, args: list[str], out: Path, seed: int) -> tuple[float, float, float]:
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "tagloc_cli", "replay", *args, "--seed", str(seed),
                           "--out", str(out), "-q"], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"replay failed in {tree}: {proc.stderr[-1500:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    run = json.loads((out / "run.json").read_text())
    return float(run["log_duration_s"]) / float(run["wall_s"]), float(run["log_duration_s"]) / cpu, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, help="the other checkout (its src/ is used)")
    ap.add_argument("--after", type=Path, default=ROOT, help="the checkout measured against it (default: this one)")
    ap.add_argument("--logs", nargs="+", default=["l360", "l720", "intel", "aces", "jarvis_complex",
                                                  "corridor_low", "cl_det"])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--sim-dir", type=Path, default=Path(tempfile.gettempdir()) / "tagloc_replay_speed")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    specs = _log_specs(args.data, args.sim_dir)
    unknown = [n for n in args.logs if n not in specs]
    if unknown:
        sys.exit(f"unknown logs {unknown}; known: {sorted(specs)}")
    if {"l360", "l720", "cl_det"} & set(args.logs):
        _simulate(args.sim_dir)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    print(f"# replay speed, one run per log and tree, taking turns; load {os.getloadavg()[0]:.1f}")
    print(f"{'log':16} {'rtf before':>10} {'rtf after':>10} {'ratio':>6} {'cpu rtf before':>15} "
          f"{'cpu rtf after':>14} {'ratio':>6}  same trajectory")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.logs:
            got = {}
            for label, tree in trees.items():
                got[label] = _replay(tree, specs[name], Path(tmp) / f"{name}_{label}", args.seed)
            same = filecmp.cmp(Path(tmp) / f"{name}_before" / "trajectory.csv",
                               Path(tmp) / f"{name}_after" / "trajectory.csv", shallow=False)
            b, a = got["before"], got["after"]
            print(f"{name:16} {b[0]:10.1f} {a[0]:10.1f} {a[0] / b[0]:6.2f} {b[1]:15.1f} {a[1]:14.1f} "
                  f"{a[1] / b[1]:6.2f}  {'yes' if same else 'NO'}", flush=True)
    print(f"# load at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
