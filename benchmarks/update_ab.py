"""This checkout's filter update against another checkout's, paired in one process.

    python benchmarks/update_ab.py OTHER_SRC [--models likelihood_field beam beam_tempered]
        [--counts 2000] [--steps 200] [--block 10]

OTHER_SRC is the other checkout's ``src`` folder (e.g. a ``git worktree add --detach`` of the
base commit). Its ``tagloc_cli`` package is copied to a temporary folder as ``tagloc_other``
(its imports renamed), so both versions live in this process; this checkout's is the one on
``PYTHONPATH`` / installed. Each tree gets filter_speed.py's map, path and scans, one Amcl per
model (min_particles = max_particles = N, the same seed), and the trees take turns every
``--block`` updates (all of a tree's models, as filter_speed runs them), so that load from
other jobs and the machine's slow and fast phases hit both alike: on a shared machine two
separate runs of filter_speed differ by more than a few-percent change (nav2's own update
varies 23-35 ms between runs). Printed per model: the median CPU time of an update (this
thread's ``time.thread_time``) of each tree, their ratio, the median of the per-block ratios,
and whether both trees left the same particles bit for bit (they must, for an exact change).
"""

from __future__ import annotations

import argparse
import importlib
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from filter_speed import make_amcl, make_inputs


def copy_as(src: Path, dest_root: Path, name: str) -> None:
    """``src/tagloc_cli`` as package ``name`` under ``dest_root`` (imports renamed)."""
    dest = dest_root / name
    shutil.copytree(src / "tagloc_cli", dest, ignore=shutil.ignore_patterns("__pycache__"))
    for py in dest.rglob("*.py"):
        py.write_text(re.sub(r"\btagloc_cli\b", name, py.read_text()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("other_src", type=Path, help="the other checkout's src folder")
    ap.add_argument("--models", nargs="+", default=["likelihood_field", "beam", "beam_tempered"])
    ap.add_argument("--counts", type=int, nargs="+", default=[2000])
    ap.add_argument("--steps", type=int, default=200, help="updates per tree and model (<= 350)")
    ap.add_argument("--block", type=int, default=10, help="updates a tree makes in its turn")
    args = ap.parse_args()
    if not (args.other_src / "tagloc_cli" / "__init__.py").is_file():
        raise SystemExit(f"{args.other_src}: no tagloc_cli package there (give a checkout's src)")
    if not 2 * args.block <= args.steps <= 350:
        raise SystemExit(f"--steps must be in [2 x --block, 350], got {args.steps}")
    this = importlib.import_module("tagloc_cli")
    print(f"this tree: {Path(this.__file__).parent.parent}, other: {args.other_src.resolve()}")
    inputs = make_inputs(360)
    with tempfile.TemporaryDirectory() as tmp:
        copy_as(args.other_src, Path(tmp), "tagloc_other")
        sys.path.insert(0, tmp)
        for n in args.counts:
            trees = {t: {m: make_amcl(inputs, m, n, pkg) for m in args.models}
                     for t, pkg in (("other", "tagloc_other"), ("this", "tagloc_cli"))}
            cpu: dict[tuple[str, str], list[float]] = {(t, m): [] for t in trees for m in args.models}
            for k, lo in enumerate(range(0, args.steps, args.block)):
                for t in (("other", "this") if k % 2 == 0 else ("this", "other")):
                    for m, (amcl, scans) in trees[t].items():
                        for i in range(lo, min(args.steps, lo + args.block)):
                            c0 = time.thread_time()
                            amcl.step(inputs["odom"][i], scans[i], force=True)
                            if lo > 0:  # the first block warms up
                                cpu[(t, m)].append(time.thread_time() - c0)
            for m in args.models:
                a, b = np.array(cpu[("other", m)]), np.array(cpu[("this", m)])
                blocks = [float(np.median(b[j:j + args.block]) / np.median(a[j:j + args.block]))
                          for j in range(0, a.size, args.block)]
                same = np.array_equal(trees["other"][m][0].filter.poses,
                                      trees["this"][m][0].filter.poses)
                print(f"{m}, {n} particles: other {np.median(a) * 1e3:.4f} ms, this "
                      f"{np.median(b) * 1e3:.4f} ms, this / other {np.median(b) / np.median(a):.4f} "
                      f"(median of {len(blocks)} blocks' ratios {np.median(blocks):.4f}); "
                      f"same particles: {same}")


if __name__ == "__main__":
    main()
