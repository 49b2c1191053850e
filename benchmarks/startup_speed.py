"""Start-up time of the CLI: how long a command takes when it has almost nothing to do.

Each command runs as a fresh process (the installed ``tagloc`` console script when it is on
PATH, else ``python -m tagloc_cli``), once to warm the file cache and then ``--runs`` times;
the median, min and max wall times are printed beside the issue 15 targets:

- ``tagloc --help`` <= 0.3 s;
- ``tagloc detect ONE.jpg --json`` <= 0.6 s, ONE.jpg a 640x480 JPEG with one official
  tag36h11 tag, written to a temporary folder.

Also timed, for context (no target): ``python -c pass`` (the interpreter alone), and
``tagloc replay --help`` / ``tagloc simulate --help`` (their options are built from the
filter's parameter table and the simulator's world names).

    python benchmarks/startup_speed.py [--runs 5]

On a shared machine the numbers move with the load: run it when the machine is quiet, or read
the min column. The commands run without ``PYTHONDONTWRITEBYTECODE`` (removed from their
environment, and said so): with it set, every module compiles from source in every process
(0.1-0.15 s more here), which an installed package, with its .pyc files, does not pay.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tagloc_cli.tags.families import official_tag_image


def _write_one_tag_jpeg(path: Path) -> None:
    img = np.full((480, 640), 200, np.uint8)
    tag = official_tag_image("tag36h11", 7, 10)  # 10x10 cells incl. the white border
    tag = cv2.resize(tag, (160, 160), interpolation=cv2.INTER_NEAREST)
    img[160:320, 240:400] = tag
    if not cv2.imwrite(str(path), img):
        raise SystemExit(f"cannot write {path}")


def _tagloc() -> list[str]:
    exe = shutil.which("tagloc")
    return [exe] if exe else [sys.executable, "-m", "tagloc_cli"]


def _time(argv: list[str], runs: int, env: dict[str, str]) -> list[float]:
    def once() -> float:
        t0 = time.perf_counter()
        res = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             env=env)
        dt = time.perf_counter() - t0
        if res.returncode != 0:
            raise SystemExit(f"{' '.join(argv)} failed ({res.returncode}): {res.stderr.strip()}")
        return dt

    once()  # warm-up: file cache, .pyc files
    return [once() for _ in range(runs)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="timed runs per command (after one warm-up)")
    args = ap.parse_args()
    tagloc = _tagloc()
    env = dict(os.environ)
    if env.pop("PYTHONDONTWRITEBYTECODE", None) is not None:
        print("PYTHONDONTWRITEBYTECODE is set here: the timed commands run without it, so they "
              "read (and the warm-up writes) .pyc files as an installed package does", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        jpg = Path(tmp) / "ONE.jpg"
        _write_one_tag_jpeg(jpg)
        cases: list[tuple[str, list[str], float | None]] = [
            ("python -c pass", [sys.executable, "-c", "pass"], None),
            ("tagloc --help", [*tagloc, "--help"], 0.3),
            ("tagloc detect ONE.jpg --json", [*tagloc, "detect", str(jpg), "--json"], 0.6),
            ("tagloc replay --help", [*tagloc, "replay", "--help"], None),
            ("tagloc simulate --help", [*tagloc, "simulate", "--help"], None),
        ]
        print(f"{'command':<32} {'median s':>9} {'min s':>7} {'max s':>7}  target")
        for label, argv, target in cases:
            times = _time(argv, args.runs, env)
            med = statistics.median(times)
            verdict = "" if target is None else (f"<= {target:.1f} s "
                                                 f"{'met' if med <= target else 'NOT met'}")
            print(f"{label:<32} {med:9.3f} {min(times):7.3f} {max(times):7.3f}  {verdict}")
    print(f"({args.runs} runs each after one warm-up; {' '.join(tagloc)})")


if __name__ == "__main__":
    main()
