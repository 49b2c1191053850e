"""The header pass's speed (``LogReader.scan_topics``: what ``tagloc inspect`` and
``evaluate --reference log`` read first), on real or sample logs.

    PYTHONPATH=<checkout>/src python benchmarks/header_pass_speed.py LOG [LOG ...] [--repeats 5]

Per log: the best wall time of ``--repeats`` header passes over every topic (the log opened once;
each pass reads it again), the messages read and the TF messages among them. Run it against two
checkouts in turn (PYTHONPATH) to compare them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tagloc_cli.logs import open_log
from tagloc_cli.logs.roles import ROLE_TYPES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    for log in args.logs:
        with open_log(log) as reader:
            best = float("inf")
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                infos = reader.scan_topics()
                best = min(best, time.perf_counter() - t0)
            n = sum(int(i.count or 0) for i in infos.values())
            n_tf = sum(int(i.count or 0) for i in infos.values() if i.msgtype in ROLE_TYPES["tf"])
        print(f"{log.name}: header pass {best * 1e3:.1f} ms (best of {args.repeats}), {n} messages, "
              f"{n_tf} of them TF")


if __name__ == "__main__":
    main()
