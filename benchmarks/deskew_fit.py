"""How well a real log's scans fit its map at the ground-truth poses, with and without de-skew.

    python benchmarks/deskew_fit.py [--logs jarvis_circular jarvis_complex] [--data DIR]
        [--offsets-ms 0 -62.5 -125]

No filter: every scan of the log (its LaserScan topic of ``benchmarks/real_logs.py``) is placed at
the ground-truth pose interpolated at its stamp (scans more than 0.2 s from a ground-truth pose
are left out), each beam's end point is computed as ``prepare_scan`` gives it to the laser models
(all beams, nav2's range rules), and the distance from each end point to the nearest occupied
cell of the map is looked up (the exact distance field, capped at 1 m). Printed per log: the
median distance and the share of end points within 5 and 10 cm of an occupied cell, for

* ``off``: every beam from the pose at the stamp (nav2, ``scan_deskew: false``);
* ``on``: de-skewed as the replay does it (beam i at ``stamp + i * time_increment``, the
  odometry interpolated at each beam's time; ``mcl.deskew``);
* ``on, first beam at stamp + X ms`` for each ``--offsets-ms`` other than 0: the same with every
  beam's time shifted by X (a driver stamping the sweep's end instead of its start would be
  -125 ms on the NAV350): which timing the log's own data prefers. The pose at the stamp stays
  the reference.

The share of end points near a wall rises when the scans' geometry is closer to the truth; the
jarvis map holds the outer walls only, so 20-30 % of the end points (furniture, people) are far
from any wall whatever the timing. The ground truth is good to a few centimetres (real_logs
README): differences of a few tenths of a percent are within that.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_logs import DATA, LOGS, MAX_GT_GAP_NS


def fit(name: str, data: Path, offsets_ms: list[float]) -> list[tuple[str, float, float, float, int]]:
    from tagloc_cli import geometry as geo
    from tagloc_cli.logs import OdomEvent, ScanEvent, open_log
    from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry
    from tagloc_cli.maps import load_map
    from tagloc_cli.mcl import AmclParams, LaserObservation
    from tagloc_cli.mcl.deskew import beam_offsets_ns
    from tagloc_cli.mcl.laser import prepare_scan
    from tagloc_cli.replay.odometry import OdomHistory
    from tagloc_cli.trajectory import read_tum

    log = LOGS[name]
    occ = load_map(data / log.map)
    gt = read_tum(data / log.gt)
    hist = OdomHistory(max_len=10**7)
    scans = []
    reader = open_log(data / log.bag, topics={"scan": log.scan_topic} if log.scan_topic else None)
    try:
        tf = reader.tf_buffer()
        source = resolve_odometry(reader, "odom", log.base_frame)
        for ev in odometry_events(reader, {"scan", "odom"}, source):
            if isinstance(ev, OdomEvent):
                hist.push(int(ev.stamp_ns), ev.pose)
            elif isinstance(ev, ScanEvent):
                scans.append(ev)
        mount = geo.se3_to_se2(tf.lookup(log.base_frame or "base_link", scans[0].frame_id,
                                         int(scans[0].stamp_ns)))
    finally:
        reader.close()
    variants: list[tuple[str, float | None]] = [("off", None), ("on", 0.0)]
    variants += [(f"on, first beam at stamp {x:+g} ms", x) for x in offsets_ms if x != 0.0]
    dists: dict[str, list[np.ndarray]] = {v: [] for v, _ in variants}
    n_scans = 0
    for ev in scans:
        t = int(ev.stamp_ns)
        j = int(np.searchsorted(gt.stamps_ns, t))
        if j == 0 or j >= gt.stamps_ns.size or gt.stamps_ns[j] - gt.stamps_ns[j - 1] > 2 * MAX_GT_GAP_NS:
            continue
        f = (t - gt.stamps_ns[j - 1]) / (gt.stamps_ns[j] - gt.stamps_ns[j - 1])
        pose = geo.se2_interpolate(gt.poses[j - 1], gt.poses[j], f)
        odom0 = hist.at(t)
        if odom0 is None:
            continue
        n = ev.ranges_m.size
        params = AmclParams.from_mapping({"max_beams": n, "laser_model_type": "beam"})
        ok = True
        per: dict[str, np.ndarray] = {}
        for label, off in variants:
            motion = None
            if off is not None:
                times = t + round(off * 1e6) + beam_offsets_ns(n, ev.time_increment_s)
                poses = hist.poses_at(times)
                if poses is None:
                    ok = False
                    break
                motion = geo.se2_between(odom0, poses)
            prep = prepare_scan(LaserObservation(ev.ranges_m, ev.angles_rad, mount, ev.range_min_m,
                                                 ev.range_max_m, beam_motion=motion), params)
            keep = np.isfinite(prep.ranges_m) & (prep.ranges_m < prep.range_max_m)
            origin = geo.se2_transform_points(pose, prep.offset_xy[None, :])[0]
            b = pose[2] + prep.bearings_rad[keep]
            xy = origin + prep.ranges_m[keep, None] * np.column_stack([np.cos(b), np.sin(b)])
            per[label] = occ.distance_at(xy, 1.0).astype(np.float64)
        if not ok:
            continue
        n_scans += 1
        for label in per:
            dists[label].append(per[label])
    rows = []
    for label, _ in variants:
        d = np.concatenate(dists[label])
        rows.append((label, float(np.median(d)), float(np.mean(d < 0.05)), float(np.mean(d < 0.10)), n_scans))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", nargs="*", default=["jarvis_circular", "jarvis_complex"])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--offsets-ms", nargs="*", type=float, default=[0.0, -62.5, -125.0])
    args = ap.parse_args()
    print("| log | end points | median distance (m) | within 5 cm | within 10 cm | scans |")
    print("|---|---|---|---|---|---|")
    for name in args.logs:
        for label, med, w5, w10, n in fit(name, args.data, args.offsets_ms):
            print(f"| {name} | {label} | {med:.4f} | {100 * w5:.2f} % | {100 * w10:.2f} % | {n} |")


if __name__ == "__main__":
    main()
