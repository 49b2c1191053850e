"""Laser-only accuracy on the real logs of ``../shared/real_logs`` (tagloc's models and nav2's C core).

    python benchmarks/real_logs.py [--logs intel aces jarvis_complex jarvis_circular]
        [--variants default likelihood_field beam likelihood_field_prob]
        [--variant NAME:key=value,key=value ...] [--seeds 3] [--jobs 2]
        [--nav2-python /work/amcl-venv/bin/python] [--results FILE.jsonl] [--table-only]
        [--data /work/shared/real_logs] [--dump DIR] [--split DIR]

Each (log, variant, seed) is one ``run_replay`` (mode ``amcl``, no tags) from the log's start pose
(the first ground-truth pose, given as ``--initial-pose`` in the real logs' README) with the
parameters' initial covariance (nav2's default), on the log's scan topic and base frame. Scoring
is the README's: every estimate is paired with the ground-truth pose nearest in time (the TUM file
next to the log), kept when that pose is within 0.2 s; the figures are the mean position error
and the mean |yaw error| over the run, then mean +- std (sample std) over the seeds. The median
of the published position covariance (xx + yy, m^2) is printed too: a cloud that never contracts
shows there. A second position and yaw figure score against the ground truth interpolated at the
estimate's stamp (see :func:`score_interpolated`: the jarvis logs' nearest pose is 0.04-0.08 s off).

Variants: ``default`` is tagloc's defaults (whatever ``laser_model_type`` they name), each nav2
model name is nav2's defaults with that model, and ``--variant NAME:key=value,...`` adds any
parameter set (nav2 names and tagloc extras), e.g. ``--variant lf_tuned:z_hit=0.9,z_rand=0.1``.

The replay's own odometry rules apply (issue 13: a reset only for physically implausible motion,
gaps bridged up to 10 s, as nav2 reads odometry through tf2). Before them, this benchmark patched
replay's fixed 1 m / 1 rad reset rule and 0.5 s gap limit away; rows cached then are labelled
``lenient`` and not reused.

With ``--nav2-python`` the nav2_amcl C core (the ``amcl`` Python package, beam model only, GPL: a separate venv,
never a tagloc dependency) gets the very scans tagloc updated at (the first variant's seed 0 run:
the update gate depends on the odometry only) with the same odometry poses, laser mount, start
pose and covariance, and nav2's default beam parameters, once per ``--nav2-seeds`` (default: as many
as ``--seeds``). Seed 0 is the binding as it comes: it reseeds libc's drand48 itself when the
initial cloud is drawn, so that run is the same every time (the figure earlier notes quote). Seed
k > 0 reseeds drand48 with k right after the initial cloud: the same start, another motion and
resampling stream, so nav2's row has a spread like tagloc's. Its KLD bound uses pf_alloc's
hard-coded pf_err 0.01 / pf_z 3, so it keeps more particles than nav2's node would (see benchmarks/replay_accuracy.py).

``--split DIR`` adds the halves benchmarks/split_real_logs.py cut into DIR (``intel_a``,
``intel_b``, ``aces_a``, ``aces_b``: each from its own first ground-truth pose) to ``--logs``'
choices. With ``--dump``, nav2's estimates are written there too (``<log>_nav2_seed<k>.tum``), so they
can be scored by ``tagloc evaluate`` exactly as tagloc's runs are.

Every result is appended to ``--results`` (JSON lines; rows already there for the same log,
variant, parameters, seed and odometry rules are reused, not rerun), and one table per log is
printed from the file: ``--table-only`` just prints them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "real_logs"  # ../shared/ beside the checkout
MAX_GT_GAP_NS = 200_000_000


@dataclass(frozen=True)
class RealLog:
    name: str
    bag: str
    map: str
    gt: str
    start: tuple[float, float, float]
    scan_topic: str | None = None
    base_frame: str | None = None


LOGS = {
    "intel": RealLog("intel", "freiburg/intel/intel.bag", "freiburg/intel/map.yaml",
                     "freiburg/intel/gt.tum", (0.600266, -0.0320327, -0.354665)),
    "aces": RealLog("aces", "freiburg/aces/aces.bag", "freiburg/aces/map.yaml",
                    "freiburg/aces/gt.tum", (0.89706, -0.180771, -0.454003)),
    "jarvis_complex": RealLog(
        "jarvis_complex", "jarvis/jarvis_complex_path_fast.bag", "jarvis/maps/i-108_10mm.yaml",
        "jarvis/jarvis_complex_path_fast.gt.tum", (19.3063, 4.6334, 3.1144),
        "/driver_laser_navigation/laser_scan", "base_footprint"),
    "jarvis_circular": RealLog(
        "jarvis_circular", "jarvis/jarvis_circular_path_fast.bag", "jarvis/maps/i-108_10mm.yaml",
        "jarvis/jarvis_circular_path_fast.gt.tum", (14.8847, 6.0476, 3.1202),
        "/driver_laser_navigation/laser_scan", "base_footprint"),
}
NAV2_MODELS = ("likelihood_field", "beam", "likelihood_field_prob")


def add_split_logs(folder: Path) -> None:
    """The halves of benchmarks/split_real_logs.py (absolute paths: ``data / abs`` is abs)."""
    for d in sorted(Path(folder).resolve().glob("*_[ab]")):
        start = tuple(float(v) for v in (d / "start.txt").read_text().split(","))
        assert len(start) == 3
        LOGS[d.name] = RealLog(d.name, str(d / f"{d.name}.bag"), str(d / "map.yaml"), str(d / "gt.tum"),
                               (start[0], start[1], start[2]))


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    name, _, rest = spec.partition(":")
    params: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--variant {spec!r}: expected NAME:key=value,...")
        params[key.strip()] = yaml.safe_load(value)
    return name, params


def score(gt_stamps: np.ndarray, gt_poses: np.ndarray, stamps: np.ndarray, est: np.ndarray
          ) -> tuple[float, float, int]:
    """Mean position and |yaw| error against the nearest ground-truth pose within 0.2 s."""
    from tagloc_cli import geometry as geo

    j = np.clip(np.searchsorted(gt_stamps, stamps), 1, gt_stamps.size - 1)
    prev_closer = np.abs(stamps - gt_stamps[j - 1]) <= np.abs(gt_stamps[j] - stamps)
    j = np.where(prev_closer, j - 1, j)
    keep = np.abs(gt_stamps[j] - stamps) <= MAX_GT_GAP_NS
    truth, e = gt_poses[j[keep]], est[keep]
    pos = np.hypot(e[:, 0] - truth[:, 0], e[:, 1] - truth[:, 1])
    yaw = np.abs(geo.wrap_angle(e[:, 2] - truth[:, 2]))
    return float(pos.mean()), float(yaw.mean()), int(keep.sum())


def score_interpolated(gt_stamps: np.ndarray, gt_poses: np.ndarray, stamps: np.ndarray,
                       est: np.ndarray) -> tuple[float, float]:
    """Mean position and |yaw| error against the ground truth interpolated at each estimate's stamp
    (yaw along the shorter turn between the two poses), where
    the two ground-truth poses around it are at most 0.25 s apart (else the nearest within 0.2 s,
    as :func:`score`). On the jarvis logs the ground truth is one pose per scan shifted by the
    clock offset (+0.07 to +0.09 s): the nearest pose is then 0.04-0.08 s away from the scan,
    2-4 cm along the path at 0.45 m/s, which penalizes a filter for following the scan."""
    from tagloc_cli import geometry as geo

    j = np.clip(np.searchsorted(gt_stamps, stamps), 1, gt_stamps.size - 1)
    t0, t1 = gt_stamps[j - 1], gt_stamps[j]
    bracket = (t0 <= stamps) & (stamps <= t1) & (t1 - t0 <= 250_000_000)
    f = np.where(bracket, (stamps - t0) / np.maximum(1, t1 - t0), 0.0)
    truth = geo.se2_interpolate(gt_poses[j - 1], gt_poses[j], f)
    prev_closer = np.abs(stamps - t0) <= np.abs(t1 - stamps)
    near = np.where(prev_closer, j - 1, j)
    ok_near = np.abs(gt_stamps[near] - stamps) <= MAX_GT_GAP_NS
    truth = np.where(bracket[:, None], truth, gt_poses[near])
    keep = bracket | ok_near
    e, truth = est[keep], truth[keep]
    yaw = np.abs(geo.wrap_angle(e[:, 2] - truth[:, 2]))
    return float(np.hypot(*(e[:, :2] - truth[:, :2]).T).mean()), float(yaw.mean())


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
    from tagloc_cli.trajectory import read_tum

    if task["log"] not in LOGS and task.get("split"):  # a spawned worker
        add_split_logs(Path(task["split"]))
    log = LOGS[task["log"]]
    data = Path(task["data"])
    topics = {"scan": log.scan_topic} if log.scan_topic else {}
    cfg = ReplayConfig(log_path=data / log.bag, map_path=data / log.map, params=task["params"],
                       seed=task["seed"], initial=InitialPose("pose", np.array(log.start)),
                       topics=topics, base_frame=log.base_frame)
    t0 = time.perf_counter()
    result = run_replay(cfg)
    wall = time.perf_counter() - t0
    gt = read_tum(data / log.gt)
    est = result.poses()
    pos, yaw, n = score(gt.stamps_ns, gt.poses, result.stamps_ns(), est)
    pos_interp, yaw_interp = score_interpolated(gt.stamps_ns, gt.poses, result.stamps_ns(), est)
    cov = np.array([r.cov[0, 0] + r.cov[1, 1] for r in result.records])
    row = {k: task[k] for k in ("log", "variant", "params", "seed", "odom_rules")}
    row.update(pos=pos, yaw=yaw, n=n, pos_interp=pos_interp, yaw_interp=yaw_interp,
               cov_med=float(np.median(cov)), wall_s=round(wall, 1),
               particles_med=float(np.median([r.n_particles for r in result.records])),
               counts=result.counters.counts)
    if task.get("dump"):
        name = f"{task['log']}_{task['variant']}_seed{task['seed']}.tum"
        from tagloc_cli.trajectory import format_tum

        Path(task["dump"]).mkdir(parents=True, exist_ok=True)
        (Path(task["dump"]) / name).write_text(format_tum(result.stamps_ns(), est))
    if task.get("keep_updates"):
        row["update_stamps"] = result.stamps_ns().tolist()
        row["update_odom"] = [r.odom_pose.tolist() for r in result.records]
    return row


# --------------------------------------------------------------------------- nav2 C core


# The same worker as replay_accuracy.py's (one script drives the binding for both benchmarks).
from replay_accuracy import NAV2_WORKER  # noqa: E402


def run_nav2(python: str, task: dict[str, Any], stamps: list[int], odom: list[list[float]],
             seeds: int = 1) -> list[dict[str, Any]]:
    """nav2's C core on the scans (stamps) tagloc updated at, with the same odometry poses.

    One row per seed 0 .. seeds-1 (see the module's docstring for what a nav2 seed is)."""
    from tagloc_cli import geometry as geo
    from tagloc_cli.logs import ScanEvent, open_log
    from tagloc_cli.maps import load_map
    from tagloc_cli.mcl import AmclParams, LaserObservation
    from tagloc_cli.mcl.laser import prepare_scan
    from tagloc_cli.trajectory import read_tum

    log = LOGS[task["log"]]
    data = Path(task["data"])
    p = AmclParams.from_mapping({"laser_model_type": "beam"})
    occ = load_map(data / log.map)
    if abs(occ.origin[2]) > 1e-12:
        raise SystemExit("the nav2 binding takes no map origin yaw")
    want = set(stamps)
    scans: dict[int, Any] = {}
    reader = open_log(data / log.bag, topics={"scan": log.scan_topic} if log.scan_topic else None)
    try:
        tf = reader.tf_buffer()
        for ev in reader.events(roles={"scan"}):
            if isinstance(ev, ScanEvent) and ev.stamp_ns in want and ev.stamp_ns not in scans:
                scans[int(ev.stamp_ns)] = ev
        first = scans[stamps[0]]
        T = tf.lookup(log.base_frame or "base_link", first.frame_id, int(first.stamp_ns))
    finally:
        reader.close()
    mount = geo.se3_to_se2(T)
    sign = -1.0 if T[2, 2] < 0.0 else 1.0  # upside down: beams turn the other way (as replay)
    ranges, angles, rmax = [], [], []
    for s in stamps:
        ev = scans[s]
        # nav2's own range rules (amcl_node.cpp); the binding subsamples the beams itself
        obs = LaserObservation(ev.ranges_m, ev.angles_rad, np.zeros(3), ev.range_min_m,
                               ev.range_max_m)
        q = AmclParams.from_mapping({"laser_model_type": "beam",
                                     "max_beams": max(2, ev.ranges_m.size)})
        prep = prepare_scan(obs, q)
        ranges.append(prep.ranges_m)
        angles.append(sign * ev.angles_rad)
        rmax.append(prep.range_max_m)
    names = ["min_particles", "max_particles", "recovery_alpha_slow", "recovery_alpha_fast",
             "alpha1", "alpha2", "alpha3", "alpha4", "alpha5", "z_hit", "z_short", "z_max",
             "z_rand", "sigma_hit", "lambda_short", "max_beams"]
    gt = read_tum(data / log.gt)
    st = np.asarray(stamps, dtype=np.int64)
    out_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        npz = Path(tmp) / "nav2_inputs.npz"
        np.savez(npz, grid=occ.grid, res=occ.resolution_m, origin=occ.origin, mount=mount,
                 init=np.array(log.start),
                 init_cov=np.array([p.initial_cov_xx, p.initial_cov_yy, p.initial_cov_aa]),
                 ranges=np.array(ranges, dtype=object), angles=np.array(angles, dtype=object),
                 range_max=np.array(rmax), odom=np.array(odom),
                 pnames=np.array(names), pvalues=np.array([float(getattr(p, n)) for n in names]))
        for seed in range(seeds):
            t0 = time.perf_counter()
            out = subprocess.run([python, "-c", NAV2_WORKER, str(npz), str(seed)],
                                 capture_output=True, text=True, check=True).stdout
            est = np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])
            pos, yaw, n = score(gt.stamps_ns, gt.poses, st, est)
            pos_interp, yaw_interp = score_interpolated(gt.stamps_ns, gt.poses, st, est)
            if task.get("dump"):
                from tagloc_cli.trajectory import format_tum

                Path(task["dump"]).mkdir(parents=True, exist_ok=True)
                (Path(task["dump"]) / f"{task['log']}_nav2_seed{seed}.tum").write_text(
                    format_tum(st, est))
            out_rows.append({"log": task["log"], "variant": "nav2 C core (beam)", "params": {},
                             "seed": seed, "odom_rules": task["odom_rules"], "pos": pos,
                             "yaw": yaw, "n": n, "pos_interp": pos_interp,
                             "yaw_interp": yaw_interp, "cov_med": math.nan,
                             "wall_s": round(time.perf_counter() - t0, 1)})
    return out_rows


# --------------------------------------------------------------------------- tables


def key(row: dict[str, Any]) -> tuple[Any, ...]:
    return (row["log"], row["variant"], json.dumps(row["params"], sort_keys=True), row["seed"],
            row["odom_rules"])


def mean_std(values: list[float]) -> str:
    v = np.asarray(values, dtype=np.float64)
    sd = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return f"{v.mean():.3f} ± {sd:.3f}"


def print_tables(rows: list[dict[str, Any]], logs: list[str], odom_rules: str) -> None:
    for log in logs:
        mine = [r for r in rows if r["log"] == log and r["odom_rules"] == odom_rules]
        if not mine:
            continue
        print(f"\n### {log} (odometry rules: {odom_rules})\n")
        print("| variant | seeds | position (m) | yaw (rad) | position, interpolated gt (m) "
              "| yaw, interpolated gt (rad) | median cov xx+yy (m²) | params |")
        print("|---|---|---|---|---|---|---|---|")
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in mine:
            groups.setdefault((r["variant"], json.dumps(r["params"], sort_keys=True)), []).append(r)
        for (variant, params), rs in groups.items():
            rs = sorted(rs, key=lambda r: r["seed"])
            cov = np.nanmedian([r["cov_med"] for r in rs]) if any(
                math.isfinite(r["cov_med"]) for r in rs) else math.nan
            interp = [r["pos_interp"] for r in rs if "pos_interp" in r]
            yaw_interp = [r["yaw_interp"] for r in rs if "yaw_interp" in r]
            print(f"| {variant} | {len(rs)} | {mean_std([r['pos'] for r in rs])} | "
                  f"{mean_std([r['yaw'] for r in rs])} | "
                  f"{mean_std(interp) if len(interp) == len(rs) else '-'} | "
                  f"{mean_std(yaw_interp) if len(yaw_interp) == len(rs) else '-'} | "
                  f"{'-' if not math.isfinite(cov) else f'{cov:.3f}'} | {params} |")


def main() -> None:
    if "--split" in sys.argv[1:-1]:  # before --logs' choices are fixed
        add_split_logs(Path(sys.argv[sys.argv.index("--split") + 1]))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", nargs="+", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--variants", nargs="*", default=["default", *NAV2_MODELS],
                    help="'default' (tagloc's defaults) and / or nav2 model names")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:key=value,...",
                    help="a named parameter set; repeatable")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1")
    ap.add_argument("--jobs", type=int, default=1, help="processes (at most 2 on a shared machine)")
    ap.add_argument("--nav2-python", help="interpreter with the `amcl` Python package")
    ap.add_argument("--nav2-seeds", type=int, help="nav2 runs per log, seeds 0 .. N-1 (default: "
                    "--seeds; seed 0 is the binding's own deterministic run)")
    ap.add_argument("--results", type=Path, default=Path("real_logs_results.jsonl"))
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("TAGLOC_REAL_LOGS", DATA)))
    ap.add_argument("--odom-rules", choices=["replay"], default="replay",
                    help="label of the odometry rules the rows were measured with (replay's own)")
    ap.add_argument("--dump", type=Path, help="also write each run's estimates (TUM) here")
    ap.add_argument("--split", type=Path, help="the folder of benchmarks/split_real_logs.py: its halves "
                    "become logs")
    args = ap.parse_args()

    rows: list[dict[str, Any]] = []
    if args.results.is_file():
        rows = [json.loads(line) for line in args.results.read_text().splitlines() if line.strip()]
    if args.table_only:
        print_tables(rows, args.logs, args.odom_rules)
        return
    variants: list[tuple[str, dict[str, Any]]] = []
    for v in args.variants:
        if v == "default":
            variants.append(("default", {}))
        elif v in NAV2_MODELS:
            variants.append((v, {"laser_model_type": v}))
        else:
            raise SystemExit(f"--variants: unknown {v!r} (use --variant NAME:key=value,...)")
    variants += [parse_variant(s) for s in args.variant]
    done = {key(r) for r in rows}
    tasks = []
    for log in args.logs:
        for i, (name, params) in enumerate(variants):
            for seed in range(args.seeds):
                t = {"log": log, "variant": name, "params": params, "seed": seed,
                     "odom_rules": args.odom_rules, "data": str(args.data),
                     "dump": str(args.dump) if args.dump else None,
                     "split": str(args.split) if args.split else None,
                     "keep_updates": bool(args.nav2_python) and i == 0 and seed == 0}
                if key(t) not in done or t["keep_updates"] or args.dump:
                    tasks.append(t)

    def record(row: dict[str, Any]) -> None:
        slim = {k: v for k, v in row.items() if not k.startswith("update_")}
        if key(slim) not in done:
            done.add(key(slim))
            rows.append(slim)
            with args.results.open("a") as fh:
                fh.write(json.dumps(slim) + "\n")
        print(f"{row['log']} {row['variant']} seed {row['seed']}: position {row['pos']:.4f} m "
              f"|yaw| {row['yaw']:.4f} rad  cov {row['cov_med']:.3f}  ({row['n']} scored, "
              f"{row['wall_s']} s)", file=sys.stderr, flush=True)

    nav2_inputs: dict[str, dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=max(1, min(2, args.jobs))) as pool:
        for row in pool.map(run_one, tasks):
            if "update_stamps" in row:
                nav2_inputs[row["log"]] = row
            record(row)
    if args.nav2_python:
        for log, row in nav2_inputs.items():
            task = {"log": log, "odom_rules": args.odom_rules, "data": str(args.data),
                    "dump": str(args.dump) if args.dump else None}
            for nav2_row in run_nav2(args.nav2_python, task, row["update_stamps"],
                                     row["update_odom"], seeds=args.nav2_seeds or args.seeds):
                record(nav2_row)
    print_tables(rows, args.logs, args.odom_rules)


if __name__ == "__main__":
    main()
