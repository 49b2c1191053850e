"""Simulator speed: seconds of log produced per wall-clock second, corridor world, camera on.

    /work/venv/bin/python benchmarks/simulate_speed.py [--repeat 2] [--camera-rate 5]
        [--format ros1] [--detect] [--sample NAME] [--frame-drop 0.5]

Runs ``tagloc_cli.sim.simulate`` with the default configuration (270 deg / 0.5 deg laser at
10 Hz, odometry 30 Hz, ground truth 50 Hz, 640x480 JPEG camera; ``--frame-drop``: that share of
the camera frames dropped) on the corridor world's full scripted path, into a temporary file, and
prints the real-time factor of each repeat and the best one. ``--detect`` then runs OpenCV's
AprilTag 36h11 detector (APRILTAG corner refinement) on every image of the log (or, with
``--sample NAME``, of the shipped ``sample_logs/`` file of that sample, with its own
configuration) and prints the share of frames with a detection and the longest gap between
detections, per stage of the path (and before / after a kidnapping).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from tagloc_cli.logs import open_log
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import build_trajectory, simulate
from tagloc_cli.sim.samples import SAMPLES
from tagloc_cli.sim.worlds import get_world


def detection_rates(log_path: Path, cfg: SimConfig) -> None:
    world = get_world(cfg.world)
    traj = build_trajectory(cfg, world)
    t0 = round(cfg.start_time_s * 1e9)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    per_stage: dict[str, list[tuple[float, int]]] = {}
    with open_log(log_path) as log:
        for ev in log.events(["image"]):
            t_s = (ev.stamp_ns - t0) / 1e9
            stage = world.stage_at(float(traj.arc_length(ev.stamp_ns - t0)[0]))
            if cfg.kidnap_s is not None:
                stage += "_after_kidnap" if t_s >= cfg.kidnap_s else "_before_kidnap"
            _corners, ids, _ = det.detectMarkers(ev.gray())
            per_stage.setdefault(stage, []).append((t_s, 0 if ids is None else len(ids)))
    for stage, rows in per_stage.items():
        times = np.array([t for t, _ in rows])
        hit = np.array([n > 0 for _, n in rows])
        hit_t = times[hit]
        edges = np.concatenate([[times[0]], hit_t, [times[-1]]])
        gap = f"longest gap {np.diff(edges).max():4.1f} s" if hit.any() else "none detected"
        print(f"  {stage:24s} {len(rows):4d} frames, {hit.mean():5.1%} with a detection, "
              f"{int(sum(n for _, n in rows)):4d} detections, {gap}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--camera-rate", type=float, default=5.0)
    ap.add_argument("--format", default="ros1")
    ap.add_argument("--detect", action="store_true")
    ap.add_argument("--sample", default=None,
                    help="with --detect: measure this shipped sample log instead")
    ap.add_argument("--laser-range", type=float, default=20.0)
    ap.add_argument("--frame-drop", type=float, default=0.0, help="camera.frame_drop_prob")
    args = ap.parse_args()
    cfg = SimConfig(world="corridor", format=args.format)
    cfg.camera.rate_hz = args.camera_rate
    cfg.laser.range_max_m = args.laser_range
    cfg.camera.frame_drop_prob = args.frame_drop
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / ("bench.bag" if args.format == "ros1" else "bench.mcap")
        best = 0.0
        for i in range(args.repeat):
            t = time.perf_counter()
            res = simulate(cfg, out, force=True)
            wall = time.perf_counter() - t
            best = max(best, res.duration_s / wall)
            print(f"run {i + 1}: {res.duration_s:.1f} s of log in {wall:.2f} s wall = "
                  f"{res.duration_s / wall:.1f}x real time ({res.bytes / 1e6:.1f} MB, "
                  f"{res.counts.get('/camera/image_raw/compressed', 0)} images)")
        print(f"best: {best:.1f}x real time (corridor, camera {args.camera_rate:g} Hz, "
              f"{cfg.camera.width}x{cfg.camera.height}, frames dropped {args.frame_drop:g}, "
              f"format {args.format})")
        if args.detect:
            if args.sample is not None:
                sample = SAMPLES[args.sample]
                target = Path(__file__).resolve().parents[1] / "sample_logs" / sample.file_name
                cfg = sample.config()
            else:
                target = out
            print(f"OpenCV AprilTag detection on {target.name}:")
            detection_rates(target, cfg)


if __name__ == "__main__":
    main()
