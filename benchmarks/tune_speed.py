"""Wall time, CPU time (the local workers' included) and trials per minute of one ``tagloc tune``.

    python benchmarks/tune_speed.py -- TUNE_ARGS...     # e.g. -- tune.yaml --space space.yaml
                                                        #   --trials 4 --seeds 3 --jobs 2 --out out

Runs the command in this process (so that the forkserver's workers can be counted, see
``benchmarks/worker_cpu.py``), then prints one line: wall s, CPU s, trials, trials per minute
(the trials ``trials.csv`` lists, the baseline included), the load average before and after.
Run it from two checkouts (PYTHONPATH) one after the other for a before / after.
"""

from __future__ import annotations

import csv
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worker_cpu import cpu_s


def main() -> None:
    args = sys.argv[1:]
    if args[:1] == ["--"]:
        args = args[1:]
    if "--out" not in args:
        raise SystemExit("give the tune's --out folder")
    out = Path(args[args.index("--out") + 1])
    from tagloc_cli.cli.app import app

    load0 = os.getloadavg()
    t, c = time.perf_counter(), cpu_s()
    try:
        app(["tune", *args], standalone_mode=False)
    except SystemExit as exc:  # typer's exit codes: report and go on to the figures
        if exc.code not in (0, None):
            raise
    wall, cpu = time.perf_counter() - t, cpu_s() - c
    with open(out / "trials.csv", newline="") as fh:
        n = len(list(csv.DictReader(fh)))
    load1 = os.getloadavg()
    print(f"wall {wall:.1f} s, CPU {cpu:.1f} s, {n} trials, {n / wall * 60:.2f} trials/min; "
          f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (2 cores)")


if __name__ == "__main__":
    main()
