"""What ``--mcap-out`` costs a replay: wall time without and with run.mcap, and the file's size.

    python benchmarks/mcap_speed.py [--log sample_logs/office] [--map maps/office.yaml]
        [--tags maps/office_tags.yaml --mode fused] [--repeats 3] [--target 30]

Each run is ``tagloc replay``'s library call (:func:`tagloc_cli.replay.replay_to_folder`) in a fresh
Python process (so one-off costs such as building the ROS2 typestore count), timed around the
call; the figures are the median over ``--repeats`` runs of each kind, alternated so that load on
a shared machine hits both alike. Prints both wall times and both CPU times (the process's own:
what the wall time is on an idle machine), the overheads in per cent, run.mcap's size, the
writer's own time (serializing and writing, ``result.mcap.write_s``) and whether the wall-time
overhead is within ``--target`` per cent. Exit 1 when it is not.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys, time
from pathlib import Path
from tagloc_cli.replay import InitialPose, ReplayConfig, replay_to_folder
log, map_yaml, tags, mode, out, mcap = sys.argv[1:7]
cfg = ReplayConfig(Path(log), Path(map_yaml), mode=mode, tags_path=Path(tags) if tags else None,
                   initial=InitialPose.parse("gt"), mcap_out=mcap == "1")
t0, c0 = time.perf_counter(), time.process_time()
r = replay_to_folder(cfg, Path(out), {})
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
m = r.mcap
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "updates": len(r.records),
                  "mcap_bytes": m.size_bytes if m else 0, "mcap_write_s": m.write_s if m else 0.0}))
"""


def _run(args: argparse.Namespace, out: Path, mcap: bool) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(args.log), str(args.map), str(args.tags or ""),
                           args.mode, str(out), "1" if mcap else "0"],
                          cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"replay failed:\n{proc.stderr[-2000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--log", type=Path, default=ROOT / "sample_logs" / "office")
    ap.add_argument("--map", type=Path, default=ROOT / "maps" / "office.yaml")
    ap.add_argument("--tags", type=Path, default=None)
    ap.add_argument("--mode", default="amcl", choices=["amcl", "fused"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--target", type=float, default=30.0, help="largest acceptable overhead, per cent")
    args = ap.parse_args()
    if args.mode == "fused" and args.tags is None:
        args.tags = ROOT / "maps" / "office_tags.yaml"
    plain: list[dict[str, float]] = []
    with_mcap: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            plain.append(_run(args, Path(tmp) / f"plain{i}", False))
            with_mcap.append(_run(args, Path(tmp) / f"mcap{i}", True))
    a = statistics.median(r["wall_s"] for r in plain)
    b = statistics.median(r["wall_s"] for r in with_mcap)
    ca = statistics.median(r["cpu_s"] for r in plain)
    cb = statistics.median(r["cpu_s"] for r in with_mcap)
    write_s = statistics.median(r["mcap_write_s"] for r in with_mcap)
    size = with_mcap[-1]["mcap_bytes"]
    over = 100.0 * (b - a) / a
    print(f"log {args.log} ({args.mode}, {int(plain[-1]['updates'])} updates), median of {args.repeats}:")
    print(f"  replay without --mcap-out: {a:7.2f} s wall, {ca:6.2f} s CPU")
    print(f"  replay with    --mcap-out: {b:7.2f} s wall, {cb:6.2f} s CPU   (wall +{over:.1f} %, "
          f"CPU +{100.0 * (cb - ca) / ca:.1f} %; target <= {args.target:g} %)")
    print(f"  run.mcap: {size / 1e6:.2f} MB, writer's own time {write_s:.2f} s")
    if over > args.target:
        sys.exit(1)


if __name__ == "__main__":
    main()
