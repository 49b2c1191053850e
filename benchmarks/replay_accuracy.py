"""Laser-only tracking accuracy of ``tagloc replay`` over several seeds, against the log's ground truth.

    python benchmarks/replay_accuracy.py [--log sample_logs/office] [--map maps/office.yaml]
        [--seeds 5] [--params FILE] [--set sigma_hit=0.1 --set laser_model_type=beam ...]
        [--diagnose] [--nav2-python /work/amcl-venv/bin/python] [--calibrate-from LOG]

Each seed is one replay (mode ``amcl``, no tags, started at the first ground-truth pose with the
parameters' initial covariance, as ``tagloc replay`` does by default), written to a temporary run
folder and evaluated by ``tagloc_cli.evaluation.evaluate_runs`` with its defaults (no alignment),
so the figures are those of ``tagloc replay`` + ``tagloc evaluate``. Per seed it prints the mean
position error, the mean |yaw error| and the signed mean yaw error (estimate - truth: a
systematic bias shows there), then mean +- std (sample std) over the seeds.

With ``--calibrate-from LOG`` the alphas are first fitted to LOG's odometry and ground truth by
``tagloc_cli.calibrate.calibrate_odometry`` (what ``tagloc calibrate-odometry`` does) with the
run's gate and motion model, and the replays use them. Pass a different log of the same robot
(e.g. ``sample_logs/corridor_low.bag`` for the office) so that nothing is fitted to the log that
is measured.

With ``--diagnose`` it also prints, for the first seed: the particle cloud's median standard
deviations (the published covariance: x, y, yaw), and for every 5th scan of the log, the laser
model alone at the ground-truth pose of the scan's stamp: where its likelihood peaks over yaw
offsets of +-0.06 rad (mean and std of the argmax: a mount, angle or timing error would show
there as a bias), and how much log-likelihood a yaw offset of 0.01 / 0.03 / 0.1 rad costs.

With ``--nav2-python`` the scans at which tagloc's gate opened (update_min_d / update_min_a, odometry
interpolated at each scan's stamp) are also fed, with the same odometry, initial pose and
covariance, to the nav2_amcl C core (the ``amcl`` Python package, in a separate venv: it is GPL and never a
tagloc dependency). That binding has the beam model only and seeds its own generator, so it is
one deterministic run; it is printed as a reference for the beam model (``--set
laser_model_type=beam``). Caution: the binding never sets pf_err / pf_z, so pf_alloc's
hard-coded 0.01 / 3 apply (nav2's amcl_node overrides them with the parameters, 0.05 / 0.99 by
default) and it keeps far more particles than nav2 or tagloc with the same parameters. Compare
like for like with ``--set pf_err=0.01 --set pf_z=3`` on the tagloc side, or at a fixed count
(``--set min_particles=N --set max_particles=N``).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]


def parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected name=value")
        out[key.strip().replace("-", "_")] = yaml.safe_load(value)
    return out


def one_seed(log: Path, map_path: Path, params: dict[str, Any], seed: int, tmp: Path
             ) -> dict[str, Any]:
    from tagloc_cli import geometry as geo
    from tagloc_cli.evaluation import evaluate_runs
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay, write_run

    cfg = ReplayConfig(log_path=log, map_path=map_path, params=params, seed=seed,
                       initial=InitialPose.parse("gt"))
    result = run_replay(cfg)
    out = tmp / f"seed{seed}"
    write_run(result, out, AmclParams.from_mapping(params).to_dict())
    ev = evaluate_runs([out]).runs[0]
    e = ev.evaluation
    signed = geo.wrap_angle(e.matched_est[:, 2] - e.association.gt_poses[:, 2])
    return {"seed": seed, "pos": float(ev.metrics.position_m.mean),
            "yaw": float(ev.metrics.yaw_rad.mean), "yaw_signed": float(np.mean(signed)),
            "n": len(signed), "result": result}


def stats(values: list[float]) -> str:
    v = np.asarray(values, dtype=np.float64)
    sd = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return f"{v.mean():.4f} +- {sd:.4f}"


def diagnose(log: Path, params: dict[str, Any], result: Any) -> None:
    from tagloc_cli import geometry as geo
    from tagloc_cli.evaluation.association import interpolate_poses
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
    from tagloc_cli.logs import OdomEvent, ScanEvent, open_log
    from tagloc_cli.maps import load_map
    from tagloc_cli.mcl import AmclParams, LaserObservation, make_laser_model

    cov = np.array([r.cov for r in result.records])
    sd = np.sqrt(np.median(np.stack([cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]], axis=1), axis=0))
    print(f"particle cloud, median std: x {sd[0]:.3f} m, y {sd[1]:.3f} m, yaw {sd[2]:.3f} rad")
    p = AmclParams.from_mapping(params)
    model = make_laser_model(p, load_map(result.config.map_path))
    gt = read_log_ground_truth(log)
    offsets = np.linspace(-0.06, 0.06, 121)
    probes = np.array([0.0, 0.01, 0.03, 0.1])
    peaks, drops = [], []
    reader = open_log(log)
    try:
        tf = reader.tf_buffer()
        base = next((ev.child_frame_id for ev in reader.events(roles={"odom"})
                     if isinstance(ev, OdomEvent)), None) or "base_link"
        scans = [ev for ev in reader.events(roles={"scan"}) if isinstance(ev, ScanEvent)][::5]
        idx, truth = interpolate_poses(gt, np.array([s.stamp_ns for s in scans], dtype=np.int64),
                                       max_gap_ns=100_000_000)
        for j, pose in zip(idx.tolist(), truth, strict=True):
            s = scans[j]
            mount = geo.se3_to_se2(tf.lookup(base, s.frame_id, int(s.stamp_ns)))
            obs = LaserObservation(s.ranges_m, s.angles_rad, mount, s.range_min_m, s.range_max_m)
            for yaws, keep in ((offsets, peaks), (probes, drops)):
                poses = np.tile(pose, (yaws.size, 1))
                poses[:, 2] += yaws
                ll = model.log_likelihood(poses, obs)
                if ll is None:
                    break
                keep.append(yaws[np.argmax(ll)] if keep is peaks else ll[1:] - ll[0])
    finally:
        reader.close()
    pk = np.asarray(peaks)
    print(f"laser model alone at the true pose ({pk.size} scans): likelihood peak at yaw offset "
          f"{pk.mean():+.4f} +- {pk.std():.4f} rad")
    d = np.mean(drops, axis=0)
    print("mean log-likelihood change at yaw offsets 0.01 / 0.03 / 0.1 rad: "
          + " / ".join(f"{v:+.2f}" for v in d))


# --------------------------------------------------------------------------- nav2 reference


NAV2_WORKER = r'''
import math, sys
import numpy as np
import amcl
d = np.load(sys.argv[1], allow_pickle=True)
p = {k: float(v) for k, v in zip(d["pnames"], d["pvalues"])}
grid = amcl.create_occupancy_grid_from_list(d["grid"].astype(int).tolist(), float(d["res"]),
                                            float(d["origin"][0]), float(d["origin"][1]))
loc = amcl.AMCL(int(p["min_particles"]), int(p["max_particles"]), p["recovery_alpha_slow"],
                p["recovery_alpha_fast"],
                amcl.MotionParameters(p["alpha1"], p["alpha2"], p["alpha3"], p["alpha4"], p["alpha5"]),
                amcl.LaserParameters(p["z_hit"], p["z_short"], p["z_max"], p["z_rand"], p["sigma_hit"],
                                     p["lambda_short"], 0.0, int(p["max_beams"])), "differential")
loc.set_map(grid)
m = d["mount"]
loc.set_laser_pose(amcl.Vector3D(float(m[0]), float(m[1]), float(m[2])))
cov = amcl.Matrix3D()
for i, v in enumerate(d["init_cov"]):
    cov.set(i, i, float(v))
t = d["init"]
loc.set_initial_pose(amcl.Vector3D(float(t[0]), float(t[1]), float(t[2])), cov)
# Seed 0 is the binding as it comes: pf_init reseeds drand48 from pf_pdf_gaussian_alloc's counter,
# so every run is the same. Any other seed reseeds libc's drand48 (the only generator the C core
# draws from) after the initial cloud is drawn: the same start, another motion/resampling stream.
if len(sys.argv) > 2 and int(sys.argv[2]) != 0:
    import ctypes
    ctypes.CDLL(None).srand48(int(sys.argv[2]))
for r, a, rmax, o in zip(d["ranges"], d["angles"], d["range_max"], d["odom"]):
    scan = amcl.create_laser_scan_from_list([[float(x), float(b)] for x, b in zip(r, a)], float(rmax))
    loc.update(scan, amcl.Vector3D(float(o[0]), float(o[1]), float(o[2])))
    e = loc.get_pose_mean()
    print(e.x, e.y, e.theta, flush=True)
'''


def nav2_reference(python: str, log: Path, map_path: Path, params: dict[str, Any],
                   result: Any, tmp: Path) -> dict[str, float]:
    """The nav2 C core on the scans tagloc updated at (beam model); errors as tagloc's."""
    from tagloc_cli import geometry as geo
    from tagloc_cli.evaluation.association import interpolate_poses
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
    from tagloc_cli.logs import ScanEvent, open_log
    from tagloc_cli.maps import load_map
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.mcl.laser import prepare_scan

    p = AmclParams.from_mapping(params)
    occ = load_map(map_path)
    if abs(occ.origin[2]) > 1e-12:
        raise SystemExit("the nav2 binding takes no map origin yaw")
    stamps = [r.stamp_ns for r in result.records]
    want = set(stamps)
    scans: dict[int, Any] = {}
    reader = open_log(log)
    try:
        tf = reader.tf_buffer()
        for ev in reader.events(roles={"scan"}):
            if isinstance(ev, ScanEvent) and ev.stamp_ns in want and ev.stamp_ns not in scans:
                scans[int(ev.stamp_ns)] = ev
        first = scans[stamps[0]]
        base = "base_link"
        mount = geo.se3_to_se2(tf.lookup(base, first.frame_id, int(first.stamp_ns)))
    finally:
        reader.close()
    from tagloc_cli.mcl import LaserObservation

    ranges, angles, rmax = [], [], []
    for s in stamps:
        ev = scans[s]
        # nav2's own range rules (amcl_node.cpp): readings <= range_min become range_max; the
        # binding does the beam subsampling itself
        obs = LaserObservation(ev.ranges_m, ev.angles_rad, np.zeros(3), ev.range_min_m,
                               ev.range_max_m)
        q = p.__class__.from_mapping({**params, "max_beams": max(2, ev.ranges_m.size)})
        prep = prepare_scan(obs, q)
        ranges.append(prep.ranges_m)
        angles.append(ev.angles_rad)
        rmax.append(prep.range_max_m)
    gt = read_log_ground_truth(log)
    matched, truth = interpolate_poses(gt, np.asarray(stamps, dtype=np.int64),
                                       max_gap_ns=100_000_000)
    if matched.size == 0 or matched[0] != 0:
        raise SystemExit("no ground truth at the first update")
    init = truth[0]
    names = ["min_particles", "max_particles", "recovery_alpha_slow", "recovery_alpha_fast",
             "alpha1", "alpha2", "alpha3", "alpha4", "alpha5", "z_hit", "z_short", "z_max",
             "z_rand", "sigma_hit", "lambda_short", "max_beams"]
    npz = tmp / "nav2_inputs.npz"
    np.savez(npz, grid=occ.grid, res=occ.resolution_m, origin=occ.origin, mount=mount,
             init=init, init_cov=np.array([p.initial_cov_xx, p.initial_cov_yy, p.initial_cov_aa]),
             ranges=np.array(ranges, dtype=object), angles=np.array(angles, dtype=object),
             range_max=np.array(rmax), odom=np.array([r.odom_pose for r in result.records]),
             pnames=np.array(names), pvalues=np.array([float(getattr(p, n)) for n in names]))
    out = subprocess.run([python, "-c", NAV2_WORKER, str(npz)], capture_output=True, text=True,
                         check=True).stdout
    est = np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])
    est = est[matched]
    dyaw = geo.wrap_angle(est[:, 2] - truth[:, 2])
    return {"pos": float(np.mean(np.hypot(*(est[:, :2] - truth[:, :2]).T))),
            "yaw": float(np.mean(np.abs(dyaw))), "yaw_signed": float(np.mean(dyaw))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", type=Path, default=ROOT / "sample_logs" / "office")
    ap.add_argument("--map", type=Path, default=ROOT / "maps" / "office.yaml")
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1")
    ap.add_argument("--params", type=Path, help="parameters file (as tagloc replay --params)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a filter parameter (nav2 name); repeatable; wins over --params")
    ap.add_argument("--diagnose", action="store_true",
                    help="also print the cloud's spread and the laser model's yaw profile")
    ap.add_argument("--nav2-python", help="interpreter with the `amcl` Python package (beam model)")
    ap.add_argument("--calibrate-from", type=Path, metavar="LOG",
                    help="first fit the alphas to LOG's odometry and ground truth (as tagloc "
                         "calibrate-odometry) and replay with them; --set wins over them")
    args = ap.parse_args()

    from tagloc_cli.params import load_params_file, split_overrides

    raw = load_params_file(args.params) if args.params else {}
    if args.calibrate_from is not None:
        from tagloc_cli.calibrate import calibrate_odometry
        from tagloc_cli.mcl import AmclParams

        gate = AmclParams.from_mapping(split_overrides({**raw, **parse_sets(args.set)})[0])
        cal = calibrate_odometry(args.calibrate_from, robot_model_type=gate.robot_model_type,
                                 update_min_d=gate.update_min_d, update_min_a=gate.update_min_a)
        print(f"alphas fitted to {args.calibrate_from} ({cal.fit.n_increments} increments, "
              f"{cal.fit.n_outliers} outliers left out)")
        raw = {**raw, **cal.params()}
    params, fusion = split_overrides({**raw, **parse_sets(args.set)})
    if fusion:
        raise SystemExit(f"laser-only benchmark: fusion parameters {sorted(fusion)} do not apply")
    print(f"log {args.log}  map {args.map}  params {params or 'nav2 defaults'}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for seed in range(args.seeds):
            row = one_seed(args.log, args.map, params, seed, tmp)
            rows.append(row)
            print(f"seed {seed}: position {row['pos']:.4f} m  |yaw| {row['yaw']:.4f} rad  "
                  f"signed yaw {row['yaw_signed']:+.4f} rad  ({row['n']} estimates)", flush=True)
        print(f"over {len(rows)} seeds: position {stats([r['pos'] for r in rows])} m  "
              f"|yaw| {stats([r['yaw'] for r in rows])} rad  "
              f"signed yaw {stats([r['yaw_signed'] for r in rows])} rad")
        if args.diagnose:
            diagnose(args.log, params, rows[0]["result"])
        if args.nav2_python:
            from tagloc_cli.mcl import AmclParams

            if AmclParams.from_mapping(params).laser_model_type != "beam":
                print("nav2 reference: the binding has the beam model only; its figures are for "
                      "laser_model_type=beam", file=sys.stderr)
            ref = nav2_reference(args.nav2_python, args.log, args.map, params, rows[0]["result"], tmp)
            print(f"nav2 C core (beam, same updates, one run): position {ref['pos']:.4f} m  "
                  f"|yaw| {ref['yaw']:.4f} rad  signed yaw {ref['yaw_signed']:+.4f} rad")
    if not all(math.isfinite(r["pos"]) for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
