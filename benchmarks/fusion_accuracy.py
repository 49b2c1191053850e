"""Accuracy and robustness of tag fusion on the shipped sample logs (tagloc issue 5).

Prints, over seeds 0..N-1 (mean ± std):

1. corridor_low, 2. corridor_high: position / yaw error of laser-only AMCL and of each
   ``--tag-update`` mode, with the ratios to AMCL the issue asks for (fused <= 0.6x / 0.8x AMCL
   in position; yaw at most 10 % above AMCL's);
1b. corridor_low again with min_particles = max_particles = 2000 (KLD off): the yaw at equal
   particle counts (the tags shrink the cloud, so KLD keeps fewer particles in fused mode);
3. symmetric_kidnap started with --global: in how many seeds the estimate is within 0.3 m of the
   truth from 5 s to 6 s after the first tag sighting, and after the first sighting following
   the kidnapping (sightings: frames in which the detector finds a tag of the map within
   tag_max_distance_m; the kidnapping: the ground-truth jump), for AMCL and each mode;
4. office: each mode against AMCL (fused no worse than AMCL by more than 5 %);
5. corridor_low with a corrupted tag map: tag 4 moved 1 m along its wall ("misplaced"); the
   printed tag 4 carrying an id the map lists 9 m away ("wrong_id"); ids 3 and 4 swapped
   ("swapped", two wrong tags in a row); each mode against its own clean run (the gated modes
   within 10 % of the clean mean error).

    python benchmarks/fusion_accuracy.py [--seeds 10] [--jobs 2] [--cases corridor,fixedn,symmetric,office,robust]
        [--modes amcl,resample,weight,hybrid] [--set tag_lost_s=1.0 ...]

Run from the repository root (reads sample_logs/ and maps/).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from dataclasses import dataclass, field
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "sample_logs"
MAPS = ROOT / "maps"
MODES = ("amcl", "resample", "weight", "hybrid")


@dataclass
class Job:
    case: str
    log: str
    map: str
    tags: str | None
    mode: str  # amcl | resample | weight | hybrid
    seed: int
    initial: str | None = None  # None: first ground-truth pose; "global"
    fusion: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)  # filter parameters (nav2 names)
    events: dict[str, int] = field(default_factory=dict)  # name -> stamp_ns (symmetric)


_GT: dict[str, Any] = {}


def _ground_truth(log: str) -> Any:
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth

    if log not in _GT:
        _GT[log] = read_log_ground_truth(log)
    return _GT[log]


def run_job(job: Job) -> dict[str, Any]:
    from tagloc_cli.evaluation.api import evaluate_trajectory
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
    from tagloc_cli.trajectory.types import Trajectory

    fused = job.mode != "amcl"
    cfg = ReplayConfig(Path(job.log), Path(job.map), mode="fused" if fused else "amcl",
                       tags_path=Path(job.tags) if (fused and job.tags) else None, seed=job.seed,
                       fusion={"tag_update": job.mode, **job.fusion} if fused else {},
                       params=dict(job.params), initial=InitialPose.parse(job.initial))
    r = run_replay(cfg)
    ev = evaluate_trajectory(_ground_truth(job.log), Trajectory(r.stamps_ns(), r.poses()))
    out: dict[str, Any] = {
        "pos": float(ev.metrics.position_m.mean), "yaw": float(ev.metrics.yaw_rad.mean),
        "rtf": float(r.realtime_factor), "lost": int(r.fusion_stats.get("lost", 0)) if fused else 0,
    }
    stamps = ev.stamps_ns
    err = ev.position_error_m
    for name, t_ns in job.events.items():
        sel = (stamps >= t_ns + 5_000_000_000) & (stamps <= t_ns + 6_000_000_000)
        out[name] = bool(sel.any() and np.all(err[sel] < 0.3))
        # seconds from the event until the error stays below 0.3 m for 2 s (inf: never)
        out[name + "_s"] = _settle_s(stamps, err, t_ns)
    return out


def _settle_s(stamps: np.ndarray, err: np.ndarray, t_ns: int, hold_ns: int = 2_000_000_000) -> float:
    idx = np.flatnonzero(stamps >= t_ns)
    for k in idx:
        window = (stamps >= stamps[k]) & (stamps <= stamps[k] + hold_ns)
        if stamps[k] + hold_ns <= stamps[-1] and np.all(err[window] < 0.3):
            return (int(stamps[k]) - t_ns) / 1e9
    return math.inf


# --------------------------------------------------------------------------- inputs


def sightings_ns(log: Path, tags: Path, max_distance_m: float = 6.0) -> np.ndarray:
    """Stamps of the frames where the detector finds a tag of the map within range."""
    from tagloc_cli.logs import open_log
    from tagloc_cli.tagmap import load_tagmap
    from tagloc_cli.tags.camera import log_camera
    from tagloc_cli.tags.detect import make_detector
    from tagloc_cli.tags.pose import DegenerateTagError, estimate_tag_pose

    tm = load_tagmap(tags)
    det = make_detector(tm.family)  # the default backend, the one the fused replays use
    out = []
    with open_log(log) as reader:
        cam = log_camera(reader)
        assert cam is not None
        for ev in reader.events(roles={"image"}):
            for d in det.detect(ev.gray()):
                if d.id not in tm.tags:
                    continue
                try:
                    if estimate_tag_pose(d, cam, tm.size_of(d.id)).distance_m <= max_distance_m:
                        out.append(int(ev.stamp_ns))
                        break
                except DegenerateTagError:
                    continue
    return np.array(out, dtype=np.int64)


def kidnap_ns(log: Path) -> int:
    gt = _ground_truth(str(log))
    step = np.hypot(*np.diff(gt.poses[:, :2], axis=0).T)
    k = int(np.argmax(step))
    if step[k] < 1.0:
        raise SystemExit(f"{log}: no kidnapping (ground-truth jump > 1 m) found")
    return int(gt.stamps_ns[k + 1])


def corrupted_tagmaps(tmp: Path) -> dict[str, Path]:
    """maps/corridor_tags.yaml with tag 4 moved 1 m along its wall ("misplaced"); with the
    printed tag 4 carrying an id the map lists 9 m away (the map gives id 4 the pose of tag 7:
    "wrong_id"); with ids 3 and 4 swapped ("swapped": two wrong tags in a row)."""
    import copy

    from tagloc_cli.tagmap import load_tagmap, save_tagmap

    clean = load_tagmap(MAPS / "corridor_tags.yaml")
    moved = copy.deepcopy(clean)
    t = moved.tags[4]
    t.position_m = np.asarray(t.position_m, dtype=np.float64) + np.array([1.0, 0.0, 0.0])  # wall along x
    wrong = copy.deepcopy(clean)
    wrong.tags[4].position_m = np.array(clean.tags[7].position_m, dtype=np.float64)
    wrong.tags[4].orientation_xyzw = np.array(clean.tags[7].orientation_xyzw, dtype=np.float64)
    swapped = copy.deepcopy(clean)
    a, b = swapped.tags[3], swapped.tags[4]
    a.id, b.id = 4, 3
    swapped.tags[3], swapped.tags[4] = b, a
    paths = {"misplaced": tmp / "corridor_tags_misplaced.yaml", "wrong_id": tmp / "corridor_tags_wrong_id.yaml",
             "swapped": tmp / "corridor_tags_swapped.yaml"}
    save_tagmap(moved, paths["misplaced"])
    save_tagmap(wrong, paths["wrong_id"])
    save_tagmap(swapped, paths["swapped"])
    return paths


# --------------------------------------------------------------------------- output


def _ms(values: list[float]) -> str:
    a = np.asarray(values, dtype=np.float64)
    return f"{a.mean():.4f} ± {a.std():.4f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cases", default="corridor,fixedn,symmetric,office,robust")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="tag-fusion parameter for every fused run (repeatable)")
    args = ap.parse_args()
    cases = set(args.cases.split(","))
    modes = [m for m in args.modes.split(",") if m]
    fusion: dict[str, Any] = {}
    for item in args.set:
        k, _, v = item.partition("=")
        fusion[k] = v
    seeds = range(args.seeds)
    t_start = time.perf_counter()
    tmp_dir = tempfile.TemporaryDirectory(prefix="fusion_accuracy_")
    tmp = Path(tmp_dir.name)

    jobs: list[Job] = []
    corridor_map = str(MAPS / "corridor.yaml")
    corridor_tags = str(MAPS / "corridor_tags.yaml")
    if "corridor" in cases or "robust" in cases:
        for which in ("low", "high") if "corridor" in cases else ("low",):
            log = str(LOGS / f"corridor_{which}.bag")
            for m in modes:
                jobs += [Job(f"corridor_{which}", log, corridor_map, corridor_tags, m, s, fusion=fusion)
                         for s in seeds]
    if "fixedn" in cases:
        for m in modes:
            jobs += [Job("corridor_low_2000", str(LOGS / "corridor_low.bag"), corridor_map, corridor_tags, m, s,
                         fusion=fusion, params={"min_particles": 2000, "max_particles": 2000}) for s in seeds]
    if "robust" in cases:
        for name, path in corrupted_tagmaps(tmp).items():
            for m in modes:
                if m != "amcl":
                    jobs += [Job(f"robust_{name}", str(LOGS / "corridor_low.bag"), corridor_map, str(path),
                                 m, s, fusion=fusion) for s in seeds]
    sym_info = ""
    if "symmetric" in cases:
        log_p = LOGS / "symmetric_kidnap.mcap"
        tags_p = MAPS / "symmetric_tags.yaml"
        seen = sightings_ns(log_p, tags_p)
        k_ns = kidnap_ns(log_p)
        after = seen[seen > k_ns]
        events = {"first": int(seen[0])}
        if len(after):
            events["kidnap"] = int(after[0])
        t0 = int(_ground_truth(str(log_p)).stamps_ns[0])
        sym_info = (f"first sighting at {(seen[0] - t0) / 1e9:.2f} s, kidnapping at {(k_ns - t0) / 1e9:.2f} s, "
                    f"next sighting at {(after[0] - t0) / 1e9:.2f} s" if len(after) else "no sighting after")
        for m in modes:
            jobs += [Job("symmetric", str(log_p), str(MAPS / "symmetric.yaml"), str(tags_p), m, s,
                         initial="global", fusion=fusion, events=events) for s in seeds]
    if "office" in cases:
        log = str(LOGS / "office")
        for m in modes:
            jobs += [Job("office", log, str(MAPS / "office.yaml"), str(MAPS / "office_tags.yaml"), m, s,
                         fusion=fusion) for s in seeds]

    with Pool(max(1, args.jobs)) as pool:
        results = pool.map(run_job, jobs, chunksize=1)
    tmp_dir.cleanup()
    by: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for job, res in zip(jobs, results, strict=True):
        by.setdefault((job.case, job.mode), []).append(res)

    print(f"# tag fusion accuracy: {args.seeds} seeds, {len(jobs)} runs, {args.jobs} jobs, "
          f"{time.perf_counter() - t_start:.0f} s; fusion overrides: {fusion or 'none'}")

    def table(case: str, title: str, ref: str = "amcl") -> None:
        base = by.get((case, ref))
        print(f"\n## {title}")
        print(f"{'mode':9} {'position m':>17} {'yaw rad':>17} {'pos/AMCL':>9} {'yaw/AMCL':>9} {'rtf':>6}")
        for m in modes:
            rs = by.get((case, m))
            if not rs:
                continue
            p = [r["pos"] for r in rs]
            y = [r["yaw"] for r in rs]
            rp = ry = ""
            if base and m != ref:
                rp = f"{np.mean(p) / np.mean([r['pos'] for r in base]):.3f}"
                ry = f"{np.mean(y) / np.mean([r['yaw'] for r in base]):.3f}"
            print(f"{m:9} {_ms(p):>17} {_ms(y):>17} {rp:>9} {ry:>9} {np.mean([r['rtf'] for r in rs]):6.1f}")

    if "corridor" in cases:
        table("corridor_low", "1. corridor_low (5 m laser): target fused pos <= 0.6x AMCL, yaw <= 1.1x AMCL")
        table("corridor_high", "2. corridor_high (20 m laser): target fused pos <= 0.8x AMCL")
    if "fixedn" in cases:
        table("corridor_low_2000", "1b. corridor_low with a fixed particle count (min = max = 2000): "
              "the yaw difference without KLD adapting the count")
    if "symmetric" in cases:
        print(f"\n## 3. symmetric_kidnap, --global ({sym_info}): within 0.3 m from 5 to 6 s after the "
              "sighting; target >= 95 % of seeds")
        print(f"{'mode':9} {'first tag':>10} {'kidnap':>8} {'settle s (median)':>18} {'mean pos m':>11}")
        for m in modes:
            rs = by.get(("symmetric", m))
            if not rs:
                continue
            n = len(rs)
            a = sum(r.get("first", False) for r in rs)
            b = sum(r.get("kidnap", False) for r in rs)
            s1 = np.median([r.get("first_s", math.inf) for r in rs])
            s2 = np.median([r.get("kidnap_s", math.inf) for r in rs])
            print(f"{m:9} {f'{a}/{n}':>10} {f'{b}/{n}':>8} {f'{s1:.1f} / {s2:.1f}':>18} "
                  f"{np.mean([r['pos'] for r in rs]):11.3f}")
    if "office" in cases:
        table("office", "4. office: target fused pos no worse than 1.05x AMCL")
    if "robust" in cases:
        print("\n## 5. corridor_low with a corrupted tag map (misplaced: tag 4 moved 1 m along the wall; "
              "wrong_id: id 4 listed at tag 7's place, 9 m on; swapped: ids 3 and 4 swapped): target gated "
              "modes (weight, hybrid) within 1.10x their clean run")
        print(f"{'map':10} {'mode':9} {'position m':>17} {'yaw rad':>17} {'/clean pos':>10} {'lost':>5}")
        for name in ("misplaced", "wrong_id", "swapped"):
            for m in modes:
                rs = by.get((f"robust_{name}", m))
                clean = by.get(("corridor_low", m))
                if not rs or not clean:
                    continue
                p = [r["pos"] for r in rs]
                ratio = np.mean(p) / np.mean([r["pos"] for r in clean])
                print(f"{name:10} {m:9} {_ms(p):>17} {_ms([r['yaw'] for r in rs]):>17} {ratio:10.3f} "
                      f"{np.mean([r['lost'] for r in rs]):5.1f}")


if __name__ == "__main__":
    main()
