"""Cut the Freiburg real logs (intel, aces) into a first and a second half, for tuning on one half
and holding the other out (issue 20's numbers: a tuned result must hold on data it never saw).

    python benchmarks/split_real_logs.py OUT_DIR [--data /work/shared/real_logs] [--logs intel aces]

For each log: the cut is the middle ground-truth stamp. ``OUT_DIR/<name>_a/`` holds the messages
recorded before it, ``OUT_DIR/<name>_b/`` those from it on plus ``/tf_static`` (recorded once, at
the start: the second half needs the laser mount too). Each half gets its own ``gt.tum`` (the
ground-truth poses inside it), a link to the log's map, and ``start.txt``: the half's first
ground-truth pose as ``x,y,yaw``, which is its start pose. Messages are copied byte for byte.
Prints one line per half: name, duration, ground-truth poses, start pose.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "real_logs"


def _yaw(qz: float, qw: float, qx: float = 0.0, qy: float = 0.0) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def split(name: str, data: Path, out: Path) -> None:
    from rosbags.rosbag1 import Reader, Writer

    src = data / "freiburg" / name
    gt = [ln for ln in (src / "gt.tum").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    stamps = [float(ln.split()[0]) for ln in gt]
    cut_s = stamps[len(stamps) // 2]
    halves = {"a": [ln for ln, t in zip(gt, stamps, strict=True) if t < cut_s],
              "b": [ln for ln, t in zip(gt, stamps, strict=True) if t >= cut_s]}
    for half, lines in halves.items():
        d = out / f"{name}_{half}"
        d.mkdir(parents=True, exist_ok=True)
        bag = d / f"{name}_{half}.bag"
        bag.unlink(missing_ok=True)
        with Reader(src / f"{name}.bag") as r, Writer(bag) as w:
            conns = {}
            for c in r.connections:
                conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                               callerid=c.ext.callerid, latching=c.ext.latching)
            cut_ns = round(cut_s * 1e9)
            for c, t, raw in r.messages():
                keep = (t < cut_ns) if half == "a" else (t >= cut_ns or c.topic == "/tf_static")
                if keep:
                    w.write(conns[c.id], t, raw)
        (d / "gt.tum").write_text("\n".join(lines) + "\n")
        for f in ("map.yaml", "map.pgm"):
            link = d / f
            if not link.exists():
                # absolute: a relative --data (the README's ../shared/real_logs) is relative to
                # the current folder, not to the link's own folder
                link.unlink(missing_ok=True)  # a dangling link of an earlier run
                os.symlink((src / f).resolve(), link)
        p = lines[0].split()
        start = (float(p[1]), float(p[2]), _yaw(float(p[6]), float(p[7]), float(p[4]), float(p[5])))
        (d / "start.txt").write_text(",".join(f"{v:.6f}" for v in start) + "\n")
        t0, t1 = float(lines[0].split()[0]), float(lines[-1].split()[0])
        print(f"{name}_{half}: {t1 - t0:.0f} s, {len(lines)} ground-truth poses, start "
              f"{','.join(f'{v:.6f}' for v in start)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("TAGLOC_REAL_LOGS", DATA)))
    ap.add_argument("--logs", nargs="+", default=["intel", "aces"], choices=["intel", "aces"])
    args = ap.parse_args()
    for name in args.logs:
        split(name, args.data, args.out)


if __name__ == "__main__":
    main()
