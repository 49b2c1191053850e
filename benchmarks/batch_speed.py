"""How fast ``tagloc batch`` runs the shipped sample logs: 1 local job, 2 local jobs, Ray (2 CPUs).

    /work/venv/bin/python benchmarks/batch_speed.py [--seeds 2] [--sets amcl,fused] [--repeat 1]
                                                    [--no-ray]

The batch: every log of ``sample_logs/`` (with its map and tag map from ``maps/``) x the chosen
parameter sets (nav2 defaults in mode amcl / fused) x seeds 0..N-1. Each engine runs the whole
batch from scratch (``force``) into its own folder. Ray runs on a local instance started before
the timing (``ray.init(num_cpus=2)``), so its start-up is printed on its own. Prints the wall
times (the fastest of ``--repeat`` interleaved runs), the speed-up of 2 jobs over 1, Ray against
the local pool, whether every engine gave the same metrics and the same trajectories bit for
bit, and the load average before and after (the machine may be shared).
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

from tagloc_cli.batch import EngineSpec, load_manifest, run_batch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from worker_cpu import cpu_s

ROOT = Path(__file__).resolve().parent.parent
LOGS = [  # (log, map, tag map) of the shipped samples
    ("sample_logs/corridor_low.bag", "maps/corridor.yaml", "maps/corridor_tags.yaml"),
    ("sample_logs/corridor_high.bag", "maps/corridor.yaml", "maps/corridor_tags.yaml"),
    ("sample_logs/office", "maps/office.yaml", "maps/office_tags.yaml"),
    ("sample_logs/symmetric_kidnap.mcap", "maps/symmetric.yaml", "maps/symmetric_tags.yaml"),
]
METRICS = ("case", "status", "pos_mean", "pos_rmse", "pos_max", "yaw_mean", "yaw_rmse",
           "converge_time_s", "lost_fraction", "n_updates", "key", "error")


def write_manifest(folder: Path, sets: list[str], seeds: int) -> Path:
    lines = ["logs:"]
    for log, map_path, tags in LOGS:
        if not (ROOT / log).exists():
            raise SystemExit(f"missing {ROOT / log}: generate the samples with "
                             "'tagloc simulate --sample all --out sample_logs --write-maps maps'")
        lines += [f"  - log: {ROOT / log}", f"    map: {ROOT / map_path}", f"    tags: {ROOT / tags}"]
    lines.append("params:")
    lines += [f"  {s}: {{mode: {s}}}" for s in sets]
    lines.append(f"seeds: {seeds}")
    m = folder / "manifest.yaml"
    m.write_text("\n".join(lines) + "\n")
    return m


def rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as fh:
        return [{k: r[k] for k in METRICS} for r in csv.DictReader(fh)]


def same_trajectories(a: Path, b: Path, cases: list[str]) -> bool:
    return all((a / c / "run" / "trajectory.csv").read_bytes()
               == (b / c / "run" / "trajectory.csv").read_bytes() for c in cases)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--sets", default="amcl,fused")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of each engine, interleaved; the fastest is kept (the machine is shared)")
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    sets = [s for s in args.sets.split(",") if s]
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="tagloc-batch-bench-") as tmp:
        folder = Path(tmp)
        manifest = load_manifest(write_manifest(folder, sets, args.seeds))
        n_cases = len(manifest.logs) * len(manifest.sets) * len(manifest.seeds)
        print(f"batch: {len(manifest.logs)} logs x {len(sets)} sets {sets} x {args.seeds} seeds "
              f"= {n_cases} cases; load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
        configs: list[tuple[str, EngineSpec]] = [("local, 1 job", EngineSpec(jobs=1)),
                                                 ("local, 2 jobs", EngineSpec(jobs=2))]
        ray_start = ray_stop = None
        if not args.no_ray:
            import ray

            t = time.perf_counter()
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.ERROR, object_store_memory=256 * 1024 * 1024)
            ray_start = time.perf_counter() - t
            configs.append(("ray, 2 CPUs", EngineSpec(engine="ray", jobs=2)))
        walls: dict[str, list[float]] = {name: [] for name, _ in configs}
        cpus: dict[str, list[float]] = {name: [] for name, _ in configs}
        outs: dict[str, Path] = {}
        for rep in range(args.repeat):
            for name, spec in configs:
                out = folder / f"{name.replace(' ', '').replace(',', '_')}"
                t, c = time.perf_counter(), cpu_s()
                res = run_batch(manifest, out, spec, force=True)
                walls[name].append(time.perf_counter() - t)
                cpus[name].append(cpu_s() - c)  # the workers' CPU too (not Ray's)
                outs[name] = out
                cpu = f"CPU {cpus[name][-1]:7.2f} s" if spec.engine == "local" else "CPU n/a"
                print(f"  run {rep + 1} {name:14s} {walls[name][-1]:7.2f} s wall, {cpu}, "
                      f"{n_cases / walls[name][-1] * 60:.1f} cases/min  ({len(res.failed)} failed)",
                      flush=True)
        if not args.no_ray:
            t = time.perf_counter()
            ray.shutdown()
            ray_stop = time.perf_counter() - t
        med = {k: min(v) for k, v in walls.items()}
        ref = rows(outs["local, 1 job"])
        cases = [r["case"] for r in ref]
        print("wall time (fastest of the runs):")
        for name in med:
            print(f"  {name:14s} {med[name]:7.2f} s")
        print(f"speed-up, 2 local jobs over 1: {med['local, 1 job'] / med['local, 2 jobs']:.2f}x")
        if ray_start is not None:
            r = med["ray, 2 CPUs"] / med["local, 2 jobs"]
            print(f"Ray (2 CPUs) / local pool (2 jobs): {r:.3f} ({(r - 1) * 100:+.1f} %)")
            print(f"Ray start-up (ray.init, local instance): {ray_start:.2f} s; shutdown "
                  f"{ray_stop:.2f} s (not in the times above)")
        for name, out in outs.items():
            same = rows(out) == ref and same_trajectories(outs["local, 1 job"], out, cases)
            print(f"results of {name:14s} identical to local, 1 job (metrics and trajectory "
                  f"bytes): {same}")
        sums = [float(r["pos_mean"]) for r in ref if r["pos_mean"]]
        print(f"cases ok: {sum(r['status'] == 'ok' for r in ref)}/{len(ref)}; mean pos_mean "
              f"{sum(sums) / max(1, len(sums)):.3f} m")
    load1 = os.getloadavg()
    print(f"load average after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (2 cores)")


if __name__ == "__main__":
    main()
