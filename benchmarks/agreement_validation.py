"""Does map agreement tell a good run from a bad one without ground truth? (issue 16's numbers)

    python benchmarks/agreement_validation.py [--logs corridor_low ... intel] [--seed 0]
        [--data /work/shared/real_logs] [--window-s 5] [--results FILE.json]

For every log (the four sample logs, and the real logs with ground truth of ``../shared/
real_logs``): one laser-only ``run_replay`` (mode amcl, tagloc's defaults) from the first
ground-truth pose, judged by :func:`tagloc_cli.evaluation.judge.judge_run` against the log's map,
and the same run with every pose perturbed by 0.3 m in a random direction and 5 deg (random sign;
``perturb_poses``, seeded) judged on the very same scans. Printed:

- **perturbed lower**: the share of 5 s windows (by update stamps; windows with at least 2
  updates) in which the perturbed run's mean agreement is below the good run's. Only windows
  where the good run is good (its mean true error < 0.3 m) count: after symmetric_kidnap's
  kidnap the laser-only run is 18 m off, and there "good" is not what is being perturbed;
- **Spearman**: the rank correlation between windowed mean agreement and windowed mean true
  position error, over every window of every good and perturbed run (pooled), and of the good runs
  alone;
- **suspects on symmetric_kidnap**: laser-only runs from the true start (kidnapped at 50 s) and
  from a global start: the share of the time with true error > 0.5 m inside a suspect segment
  (default ``--min-suspect-s`` 2 s), judged by the laser and the cloud alone, then with the tags
  the log's camera saw (``evaluate --tags maps/symmetric_tags.yaml``); and over all good runs of
  all logs (laser and cloud signals), the share of the time with true error < 0.2 m flagged.

True error: against the ground-truth pose nearest in time, kept within 0.2 s (the real logs'
README rule). Time weights: each update holds until the next one; only updates with a true error
count in the time shares.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "real_logs"  # ../shared/ beside the checkout (--data otherwise)
sys.path.insert(0, str(ROOT / "src"))
MAX_GT_GAP_NS = 200_000_000


@dataclass(frozen=True)
class Case:
    name: str
    log: str  # relative to the repo (sample) or to --data (real)
    map: str
    gt: str | None  # TUM next to a real log; None: the log's own ground-truth topic
    start: tuple[float, float, float] | None  # None: the first ground-truth pose
    real: bool = False
    scan_topic: str | None = None
    base_frame: str | None = None


CASES = {
    "corridor_low": Case("corridor_low", "sample_logs/corridor_low.bag", "maps/corridor.yaml", None, None),
    "corridor_high": Case("corridor_high", "sample_logs/corridor_high.bag", "maps/corridor.yaml", None, None),
    "office": Case("office", "sample_logs/office", "maps/office.yaml", None, None),
    "symmetric_kidnap": Case("symmetric_kidnap", "sample_logs/symmetric_kidnap.mcap", "maps/symmetric.yaml",
                             None, None),
    "jarvis_complex": Case("jarvis_complex", "jarvis/jarvis_complex_path_fast.bag", "jarvis/maps/i-108_10mm.yaml",
                           "jarvis/jarvis_complex_path_fast.gt.tum", (19.3063, 4.6334, 3.1144), True,
                           "/driver_laser_navigation/laser_scan", "base_footprint"),
    "jarvis_circular": Case("jarvis_circular", "jarvis/jarvis_circular_path_fast.bag",
                            "jarvis/maps/i-108_10mm.yaml", "jarvis/jarvis_circular_path_fast.gt.tum",
                            (14.8847, 6.0476, 3.1202), True, "/driver_laser_navigation/laser_scan",
                            "base_footprint"),
    "aces": Case("aces", "freiburg/aces/aces.bag", "freiburg/aces/map.yaml", "freiburg/aces/gt.tum",
                 (0.89706, -0.180771, -0.454003), True),
    "intel": Case("intel", "freiburg/intel/intel.bag", "freiburg/intel/map.yaml", "freiburg/intel/gt.tum",
                  (0.600266, -0.0320327, -0.354665), True),
}


def _paths(case: Case, data: Path) -> tuple[Path, Path, Path | None]:
    base = data if case.real else ROOT
    return base / case.log, base / case.map, (base / case.gt if case.gt else None)


def replay(case: Case, data: Path, out: Path, seed: int, global_start: bool = False) -> Path:
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
    from tagloc_cli.replay.outputs import write_run

    log, map_path, _ = _paths(case, data)
    if global_start:
        initial = InitialPose("global")
    elif case.start is not None:
        initial = InitialPose("pose", np.array(case.start))
    else:
        initial = InitialPose("gt")
    cfg = ReplayConfig(log_path=log, map_path=map_path, params={}, seed=seed, initial=initial,
                       topics={"scan": case.scan_topic} if case.scan_topic else {},
                       base_frame=case.base_frame)
    result = run_replay(cfg)
    write_run(result, out, AmclParams.from_mapping({}).to_dict())
    return out


def true_error(case: Case, data: Path, stamps_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Position error against the ground-truth pose nearest in time, kept within 0.2 s (the real
    logs' README rule: aces' and intel's ground truth are a few seconds apart, not interpolable);
    NaN where there is none."""
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
    from tagloc_cli.trajectory.tum import read_tum

    log, _, gt_path = _paths(case, data)
    gt = read_tum(gt_path) if gt_path is not None else read_log_ground_truth(log)
    k = np.clip(np.searchsorted(gt.stamps_ns, stamps_ns), 1, len(gt) - 1)
    near = np.where(np.abs(gt.stamps_ns[k - 1] - stamps_ns) <= np.abs(gt.stamps_ns[k] - stamps_ns), k - 1, k)
    ok = np.abs(gt.stamps_ns[near] - stamps_ns) <= MAX_GT_GAP_NS
    err = np.hypot(poses[:, 0] - gt.poses[near, 0], poses[:, 1] - gt.poses[near, 1])
    return np.where(ok, err, np.nan)


def windows(stamps_ns: np.ndarray, window_s: float) -> list[np.ndarray]:
    t = (stamps_ns - stamps_ns[0]) / 1e9
    w = np.floor(t / window_s).astype(np.int64)
    return [np.flatnonzero(w == k) for k in np.unique(w) if (w == k).sum() >= 2]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(v.size)
        r[order] = np.arange(v.size, dtype=np.float64)
        # ties share their mean rank
        _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return (sums / counts)[inv]

    rx, ry = ranks(x), ranks(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def judge_folder(case: Case, data: Path, run_dir: Path, rng: np.random.Generator,
                 tags: Path | None = None) -> dict[str, Any]:
    from tagloc_cli.evaluation.agreement import perturb_poses, scan_agreement
    from tagloc_cli.evaluation.judge import judge_run
    from tagloc_cli.evaluation.run_folder import load_run
    from tagloc_cli.evaluation.scan_source import read_run_scans
    from tagloc_cli.maps import load_map

    log, map_path, _ = _paths(case, data)
    run = load_run(run_dir)
    t0 = time.perf_counter()
    j = judge_run(run, log, map_path, tags_path=tags)
    judge_s = time.perf_counter() - t0
    assert run.table is not None and run.run_json is not None
    poses = run.table.poses
    bad_poses = perturb_poses(poses, 0.3, np.radians(5.0), rng)
    scans = read_run_scans(log, run.table.stamps_ns, topics=run.run_json.get("topics") or {},
                           params=run.run_json.get("params") or {}, base_frame=case.base_frame)
    occ = load_map(map_path)
    bad = np.full(poses.shape[0], np.nan)
    for idx, batch in scans.groups:
        bad[idx] = scan_agreement(occ, bad_poses[idx], batch).agreement
    return {"stamps": run.table.stamps_ns, "good": j.agreement, "bad": bad,
            "err": true_error(case, data, run.table.stamps_ns, poses),
            "err_bad": true_error(case, data, run.table.stamps_ns, bad_poses),
            "in_suspect": j.in_suspect, "judge_s": judge_s, "n_updates": int(poses.shape[0]),
            "suspects": [s.to_dict(j.rule) for s in j.suspects]}


def durations(stamps_ns: np.ndarray) -> np.ndarray:
    from tagloc_cli.evaluation.agreement import update_durations_s

    return update_durations_s(stamps_ns)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=list(CASES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--window-s", type=float, default=5.0)
    ap.add_argument("--results", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="write the run folders here (else a temporary one)")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    pooled_a: list[float] = []
    pooled_e: list[float] = []
    good_a: list[float] = []
    good_e: list[float] = []
    correct_t = correct_flagged = 0.0
    report: dict[str, Any] = {"logs": {}}
    print(f"{'log':18s} {'updates':>7s} {'windows':>7s} {'lower':>7s} {'good agr':>8s} "
          f"{'pert agr':>8s} {'mean err':>8s} {'<0.2m s':>8s} {'flagged':>7s} {'judge s':>7s}")
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = str(args.keep) if args.keep else tmp_dir
        Path(tmp).mkdir(parents=True, exist_ok=True)
        for name in args.logs:
            case = CASES[name]
            if case.real and not (args.data / case.log).exists():
                print(f"{name}: {args.data / case.log} not found; skipped")
                continue
            r = judge_folder(case, args.data, replay(case, args.data, Path(tmp) / name, args.seed), rng)
            n_win = n_lower = 0
            for w in windows(r["stamps"], args.window_s):
                ga, ba = np.nanmean(r["good"][w]), np.nanmean(r["bad"][w])
                if not np.isfinite(r["err"][w]).any():
                    continue  # no ground truth in this window
                ge, be = np.nanmean(r["err"][w]), np.nanmean(r["err_bad"][w])
                pooled_a += [ga, ba]
                pooled_e += [ge, be]
                good_a.append(ga)
                good_e.append(ge)
                if np.isfinite(ge) and ge < 0.3 and np.isfinite(ga) and np.isfinite(ba):
                    n_win += 1
                    n_lower += int(ba < ga)
            d = durations(r["stamps"])
            ok = np.isfinite(r["err"]) & (r["err"] < 0.2)
            ok_t, ok_f = float(d[ok].sum()), float(d[ok & r["in_suspect"]].sum())
            correct_t += ok_t
            correct_flagged += ok_f
            share = n_lower / n_win if n_win else float("nan")
            report["logs"][name] = {"updates": r["n_updates"], "windows": n_win, "perturbed_lower": share,
                                    "good_agreement": float(np.nanmean(r["good"])),
                                    "perturbed_agreement": float(np.nanmean(r["bad"])),
                                    "judge_s": r["judge_s"], "suspects": r["suspects"],
                                    "mean_error_m": float(np.nanmean(r["err"])), "correct_s": ok_t,
                                    "correct_flagged_s": ok_f}
            print(f"{name:18s} {r['n_updates']:7d} {n_win:7d} {100 * share:6.1f}% "
                  f"{np.nanmean(r['good']):8.3f} {np.nanmean(r['bad']):8.3f} {np.nanmean(r['err']):8.3f} "
                  f"{ok_t:8.1f} {100 * ok_f / ok_t if ok_t else float('nan'):6.1f}% {r['judge_s']:7.2f}")
        rho_all = spearman(np.array(pooled_a), np.array(pooled_e))
        rho_good = spearman(np.array(good_a), np.array(good_e))
        print(f"Spearman (windowed agreement vs windowed true error): all runs {rho_all:+.3f} "
              f"({len(pooled_a)} windows), good runs alone {rho_good:+.3f} ({len(good_a)} windows)")
        report["spearman_all"], report["spearman_good"] = rho_all, rho_good
        case = CASES["symmetric_kidnap"]
        tag_map = ROOT / "maps" / "symmetric_tags.yaml"
        for label, glob in (("kidnap (true start)", False), ("global start", True)):
            folder = replay(case, args.data, Path(tmp) / f"sym_{glob}", args.seed, global_start=glob)
            for signals, tags in (("laser + cloud", None), ("laser + cloud + tags seen", tag_map)):
                r = judge_folder(case, args.data, folder, rng, tags=tags)
                d = durations(r["stamps"])
                wrong = np.isfinite(r["err"]) & (r["err"] > 0.5)
                cov = float(d[wrong & r["in_suspect"]].sum() / d[wrong].sum()) if wrong.any() else float("nan")
                print(f"symmetric_kidnap {label}, {signals}: error > 0.5 m for {d[wrong].sum():.1f} s of "
                      f"{d.sum():.1f} s; suspects cover {100 * cov:.1f} % of it; suspects "
                      f"{[(round(s['start_s'], 1), round(s['end_s'], 1), s['signals']) for s in r['suspects']]}")
                key = f"symmetric_{'global' if glob else 'kidnap'}_coverage{'_tags' if tags else ''}"
                report[key] = cov
    fp = correct_flagged / correct_t if correct_t else float("nan")
    print(f"correct time (true error < 0.2 m) flagged, over the good runs: {100 * fp:.2f} % of "
          f"{correct_t:.0f} s")
    report["correct_time_flagged"] = fp
    if args.results:
        args.results.write_text(json.dumps(report, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
