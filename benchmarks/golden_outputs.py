"""Byte-for-byte output snapshot of every command, to check that a refactor changes no behaviour.

    python benchmarks/golden_outputs.py snapshot OUT_DIR      # run everything, write OUT_DIR/manifest.json
    python benchmarks/golden_outputs.py compare A_DIR B_DIR   # exit 1 and list the files that differ

``snapshot`` runs, on the shipped sample logs: a laser-only and a fused replay of every log (with
``--mcap-out``), ``evaluate`` over all of them, ``tag-survey`` from the ground truth, ``calibrate-odometry``,
``experiment --seeds 2`` and a small ``batch``. Every output file is hashed (sha256). Timings and other
fields that legitimately vary between runs (wall time, real-time factor, absolute temporary paths) are
removed from JSON files before hashing; every other byte counts. Run it before and after a change,
from the same checkout location, with the same installed packages, then ``compare``.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
LOGS = {
    "corridor_low": ("sample_logs/corridor_low.bag", "maps/corridor.yaml", "maps/corridor_tags.yaml"),
    "corridor_high": ("sample_logs/corridor_high.bag", "maps/corridor.yaml", "maps/corridor_tags.yaml"),
    "office": ("sample_logs/office", "maps/office.yaml", "maps/office_tags.yaml"),
    "symmetric_kidnap": ("sample_logs/symmetric_kidnap.mcap", "maps/symmetric.yaml", "maps/symmetric_tags.yaml"),
}
# JSON keys whose values are timings or machine-dependent; removed (at any depth) before hashing.
VOLATILE_KEYS = {"wall_s", "wall_time_s", "elapsed_s", "realtime_factor", "updates_per_s", "seconds",
                 "duration_wall_s", "started", "finished", "created", "timestamp", "timings", "time_s",
                 "cases_per_min", "host", "python", "version", "engine_startup_s"}
# Caches of the inputs' paths and modification times, not outputs.
SKIP_FILES = {"manifest.json", ".digests.json"}
BATCH_MANIFEST = """\
logs:
  - log: {root}/sample_logs/corridor_low.bag
    map: {root}/maps/corridor.yaml
    tags: {root}/maps/corridor_tags.yaml
    name: corridor_low
params:
  amcl: {{mode: amcl, max_particles: 1000}}
  fused: {{mode: fused, max_particles: 1000}}
seeds: 1
"""


def _tagloc(*args: str) -> None:
    cmd = [sys.executable, "-m", "tagloc_cli", *args]
    t0 = time.perf_counter()
    # This checkout's sources, whatever checkout the environment's editable install points at.
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    print(f"{time.perf_counter() - t0:6.1f} s  tagloc {' '.join(args)}", file=sys.stderr)
    if proc.returncode != 0:
        sys.exit(f"failed ({proc.returncode}): tagloc {' '.join(args)}\n{proc.stderr[-2000:]}")


def snapshot(out: Path, quick: bool) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    runs = out / "runs"
    runs.mkdir()
    run_dirs: list[str] = []
    for name, (log, map_yaml, tags) in LOGS.items():
        _tagloc("replay", log, "--map", map_yaml, "--out", str(runs / f"{name}_amcl"), "--mcap-out", "-q")
        _tagloc("replay", log, "--map", map_yaml, "--mode", "fused", "--tags", tags,
                "--out", str(runs / f"{name}_fused"), "--mcap-out", "-q")
        run_dirs += [str(runs / f"{name}_amcl"), str(runs / f"{name}_fused")]
    _tagloc("evaluate", *run_dirs, "--out", str(out / "evaluate"))
    _tagloc("evaluate", str(runs / "office_amcl"), "--align", "se2", "--out", str(out / "evaluate_se2"))
    _tagloc("tag-survey", "sample_logs/office", "--poses", "ground-truth", "--out", str(out / "survey_office.yaml"))
    _tagloc("tag-survey", "sample_logs/corridor_low.bag", "--poses", str(runs / "corridor_low_fused"),
            "--map", "maps/corridor.yaml", "--out", str(out / "survey_corridor_run.yaml"))
    _tagloc("calibrate-odometry", "sample_logs/office", "--out", str(out / "alphas_office.yaml"), "--json")
    _tagloc("calibrate-odometry", "sample_logs/corridor_low.bag", "--out", str(out / "alphas_corridor.yaml"))
    if not quick:
        _tagloc("experiment", "--seeds", "2", "--jobs", "2", "--out", str(out / "experiment"), "-q")
        manifest = out / "batch.yaml"
        manifest.write_text(BATCH_MANIFEST.format(root=ROOT))
        _tagloc("batch", str(manifest), "--out", str(out / "batch"), "--jobs", "2", "-q")
    hashes = {str(p.relative_to(out)): _digest(p, out) for p in sorted(out.rglob("*"))
              if p.is_file() and p.name not in SKIP_FILES}
    (out / "manifest.json").write_text(json.dumps(hashes, indent=1, sort_keys=True) + "\n")
    print(f"{len(hashes)} files hashed into {out / 'manifest.json'}", file=sys.stderr)


def _scrub(value: Any, base: str) -> Any:
    if isinstance(value, dict):
        return {k: _scrub(v, base) for k, v in value.items() if k not in VOLATILE_KEYS}
    if isinstance(value, list):
        return [_scrub(v, base) for v in value]
    if isinstance(value, str):
        return _paths(value, base)
    return value


# A temporary folder's random name (``.experiment.k3j2.tmp``) is not an output's content.
_TMP_RE = re.compile(r"\.([A-Za-z_]+)\.[A-Za-z0-9_]{6,}\.tmp")


def _paths(text: str, base: str) -> str:
    return _TMP_RE.sub(r".\1.<TMP>.tmp", text.replace(base, "<OUT>").replace(str(ROOT), "<ROOT>"))


def _scrub_csv(text: str) -> str:
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return text
    keep = [i for i, name in enumerate(rows[0]) if not (name.startswith("wall_s") or name in VOLATILE_KEYS)]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([[r[i] for i in keep if i < len(r)] for r in rows])
    return buf.getvalue()


def _digest(path: Path, out: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".json":
        try:
            parsed = json.loads(data)
        except ValueError:
            pass
        else:
            data = json.dumps(_scrub(parsed, str(out)), sort_keys=True).encode()
    elif path.suffix == ".csv":
        data = _scrub_csv(_paths(data.decode(), str(out))).encode()
    elif path.suffix in (".md", ".yaml", ".html", ".tum", ".txt"):
        data = _paths(data.decode(), str(out)).encode()
    return hashlib.sha256(data).hexdigest()


def compare(a: Path, b: Path) -> int:
    ha = json.loads((a / "manifest.json").read_text())
    hb = json.loads((b / "manifest.json").read_text())
    # The manifest itself is not an output; figures (PNG) embed matplotlib metadata but are compared too.
    bad = 0
    for key in sorted(set(ha) | set(hb)):
        if Path(key).name in SKIP_FILES:
            continue
        if ha.get(key) != hb.get(key):
            bad += 1
            what = "only in " + (str(a) if key in ha else str(b)) if (key in ha) != (key in hb) else "differs"
            print(f"{what}: {key}")
    print(f"{len(ha)} vs {len(hb)} files, {bad} differ", file=sys.stderr)
    return 1 if bad else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("snapshot")
    s.add_argument("out", type=Path)
    s.add_argument("--quick", action="store_true", help="skip experiment and batch")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args()
    os.environ.setdefault("PYTHONHASHSEED", "0")
    if args.cmd == "snapshot":
        snapshot(args.out.resolve(), args.quick)
    else:
        sys.exit(compare(args.a, args.b))


if __name__ == "__main__":
    main()
