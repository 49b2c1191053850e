"""Scan events per second: tagloc's reader vs bare rosbags, on the same logs, same run.

Builds, in a temporary folder, a log of N LaserScans (360 ranges, 10 Hz stamps) in each
format, then times

- tagloc: ``open_log(path).events({"scan"})`` (ScanEvent stream, REP-117 ranges, angles,
  header-stamp reorder buffer);
- rosbags: ``AnyReader.messages()`` + ``AnyReader.deserialize`` (standalone ros1-profile
  MCAP: ``mcap.reader.make_reader(...).iter_messages()`` + ``Typestore.deserialize_ros1``,
  since AnyReader refuses that profile).

Each side runs ``--repeats`` times in adjacent pairs (order alternating). Prints the best
scans/s of each side, their ratio, and the median of the per-pair ratios (the figure least
disturbed by other jobs on a shared machine).

    python benchmarks/read_speed.py [--scans 10000] [--repeats 9]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from tagloc_cli.logs import LogWriter, build, open_log, typestore_for

FORMATS = [
    ("ros1", "log.bag"),
    ("ros2-sqlite3", "log_db3"),
    ("ros2-mcap", "log_mcap"),
    ("mcap", "log.mcap"),
    ("mcap-ros1", "log_ros1.mcap"),
]


def build_log(path: Path, fmt: str, n: int) -> None:
    rng = np.random.default_rng(0)
    store = typestore_for(fmt)
    inc = 2 * np.pi / 360
    with LogWriter(path, fmt) as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        for i in range(n):
            t = 1_000_000_000 + i * 100_000_000
            ranges = rng.uniform(0.05, 12.0, 360)
            w.write("/scan", t, build.laser_scan(store, t, "laser", -np.pi, inc, ranges, 0.1, 10.0))


def run_tagloc(path: Path) -> int:
    n = 0
    with open_log(path) as r:
        for _e in r.events({"scan"}):
            n += 1
    return n


def run_rosbags(path: Path, fmt: str) -> int:
    n = 0
    if fmt == "mcap-ros1":
        store = typestore_for(fmt)
        with path.open("rb") as f:
            for schema, _ch, m in make_reader(f).iter_messages():
                assert schema is not None
                pkg, name = schema.name.split("/")
                store.deserialize_ros1(m.data, f"{pkg}/msg/{name}")
                n += 1
        return n
    with AnyReader([path], default_typestore=typestore_for(fmt)) as r:
        for conn, _t, raw in r.messages():
            r.deserialize(raw, conn.msgtype)
            n += 1
    return n


def timed(fn: Callable[[], int]) -> float:
    t0 = time.perf_counter()
    n = fn()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    print(f"{args.scans} scans x 360 ranges, {args.repeats} alternating pairs of runs")
    print(f"load average before: {_load()}")
    print(
        f"{'format':<14}{'tagloc scans/s':>16}{'rosbags scans/s':>17}{'best/best':>11}"
        f"{'median pair':>13}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, name in FORMATS:
            path = Path(tmp) / name
            build_log(path, fmt, args.scans)
            assert run_tagloc(path) == args.scans == run_rosbags(path, fmt)
            ours: list[float] = []
            theirs: list[float] = []
            for i in range(args.repeats):
                # Pairs of adjacent runs see the same machine load (the machine is shared);
                # the order inside a pair alternates.
                pair = [lambda p=path: run_tagloc(p), lambda p=path, f=fmt: run_rosbags(p, f)]
                if i % 2:
                    b = timed(pair[1])
                    a = timed(pair[0])
                else:
                    a = timed(pair[0])
                    b = timed(pair[1])
                ours.append(a)
                theirs.append(b)
            ratios = [a / b for a, b in zip(ours, theirs, strict=True)]
            print(
                f"{fmt:<14}{max(ours):>16,.0f}{max(theirs):>17,.0f}"
                f"{max(ours) / max(theirs):>11.2f}{statistics.median(ratios):>13.2f}"
            )
    print(f"load average after: {_load()}")


def _load() -> str:
    # The machine is shared: the figures mean little without the load they ran under.
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


if __name__ == "__main__":
    main()
