"""How long ``tagloc evaluate RUN --map MAP`` (map agreement, no ground truth) takes on an hour-long
log with 10 Hz scans.

    python benchmarks/agreement_speed.py [--hours 1] [--beams 360] [--format ros1] [--keep DIR]

Builds (once, under a temporary folder or ``--keep``) a log of a robot circling a 20 m x 20 m
hall with pillars: 10 Hz LaserScan (``--beams`` over 360 deg, 12 m), 10 Hz odometry, a static
laser mount, no ground truth; and a run folder whose poses are the true ones, one update per
scan (the most updates a run of this log can have: replay's gate would keep fewer). Then times
the whole command in a fresh process (start-up, reading the scans, agreement, suspects, figures,
report), twice, and prints the wall and CPU time of each (the machine's load average with them:
on a shared machine wall time measures the neighbours too).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
T0 = 1_700_000_000_000_000_000


def hall(out: Path) -> tuple[Path, np.ndarray]:
    from tagloc_cli.maps import OccupancyMap, save_map

    res = 0.05
    g = np.zeros((400, 400), np.int8)
    g[:2, :] = g[-2:, :] = g[:, :2] = g[:, -2:] = 100
    for cx in (5.0, 10.0, 15.0):
        for cy in (5.0, 15.0):
            i, j = int(cy / res), int(cx / res)
            g[i - 6:i + 6, j - 6:j + 6] = 100  # 0.6 m pillars
    save_map(OccupancyMap(g, res, np.zeros(3)), out / "hall.yaml")
    return out / "hall.yaml", g


def build(out: Path, hours: float, beams: int, fmt: str) -> tuple[Path, Path]:
    from tagloc_cli.logs import LogWriter
    from tagloc_cli.logs import build as b
    from tagloc_cli.maps import load_map
    from tagloc_cli.sim.raycast import GridRaycaster

    map_path, _ = hall(out)
    occ = load_map(map_path)
    n = int(hours * 3600 * 10)
    k = np.arange(n)
    w = 2 * np.pi / 600.0  # one lap a minute
    poses = np.column_stack([10 + 7.5 * np.cos(w * k), 10 + 7.5 * np.sin(w * k), w * k + np.pi / 2])
    poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    angles = -np.pi + (2 * np.pi / beams) * np.arange(beams)
    caster = GridRaycaster(occ)
    log = out / ("hall.bag" if fmt == "ros1" else "hall.mcap")
    with LogWriter(log, fmt) as lw:
        s = lw.store
        lw.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        lw.add_topic("/odom", "nav_msgs/msg/Odometry")
        lw.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        lw.write("/tf_static", T0, b.tf_message(s, [(T0, "base_link", "laser", (0.0, 0, 0.3), (0, 0, 0, 1))]))
        for i in range(n):
            t = T0 + i * 100_000_000
            r, _ = caster.cast(poses[i, :2], poses[i, 2] + angles, 12.0)
            lw.write("/odom", t, b.odometry(s, t, "odom", "base_link", tuple(poses[i])))
            lw.write("/scan", t, b.laser_scan(s, t, "laser", -np.pi, 2 * np.pi / beams, r, 0.05, 12.0))
    run = out / "run"
    run.mkdir(exist_ok=True)
    rows = ["stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,reason,n_tags,"
            "tag_ids,segment,w_fast_w_slow"]
    rows += [f"{T0 + i * 100_000_000},{x:.6f},{y:.6f},{a:.6f},0.01,0,0.01,0.001,500,500,gate,0,,,1"
             for i, (x, y, a) in enumerate(poses)]
    (run / "trajectory.csv").write_text("\n".join(rows) + "\n")
    (run / "run.json").write_text(json.dumps({
        "mode": "amcl", "log": {"path": str(log), "abspath": str(log.resolve())},
        "map": str(map_path.resolve()), "topics": {"scan": "/scan", "odom": "/odom"}, "params": {}}))
    return run, map_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--beams", type=int, default=360)
    ap.add_argument("--format", default="ros1")
    ap.add_argument("--keep", type=Path, default=None, help="build into (and reuse) this folder")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        run = out / "run"
        if not (run / "run.json").is_file():
            t0 = time.perf_counter()
            run, _ = build(out, args.hours, args.beams, args.format)
            print(f"built {args.hours:g} h log, {int(args.hours * 36000)} scans x {args.beams} beams "
                  f"in {time.perf_counter() - t0:.1f} s")
        map_path = out / "hall.yaml"
        n = sum(1 for _ in (run / "trajectory.csv").open()) - 1
        for k in range(2):
            rep = out / f"report{k}"
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "tagloc_cli", "evaluate", str(run), "--map", str(map_path),
                            "--out", str(rep), "--force", "--quiet"], check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            # CPU time too: on a shared machine the wall time says more about the neighbours
            print(f"evaluate --map, run {k + 1}: {wall:.1f} s wall, {cpu:.1f} s CPU for {n} updates "
                  f"({n / wall:.0f} updates/s wall); load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
