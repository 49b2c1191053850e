"""Detector comparison on synthetic frames with exact ground truth: recall, corner error, speed.

Renders ``--frames`` 640x480 frames (tests/tagrender.py: official tag36h11 tags, pinhole
camera f = 500 px, 4x supersampled anti-aliasing), each with 1-3 tags of ``--tag-size`` m at
1-6 m, turned up to ±60° about their vertical axis and ±30° about their horizontal one, rolled
freely, on a smooth random background, with Gaussian blur (σ 0-1.2 px) and pixel noise
(σ 0-6 grey levels). Then runs each detector configuration on every frame (configurations
interleaved frame by frame, one warm-up frame each) and prints, per configuration:

- recall: ground-truth tags found with the right id (all corners within 4 px);
- false: detections that match no ground-truth tag;
- median / 90th-percentile corner error (px) over the found tags' corners, official pixel
  convention, against the exact projected corners;
- recall by distance band;
- ms per frame (median of the per-frame times, one thread unless the configuration says).

``--source sim`` uses the simulator's frames instead: those of the shipped sample logs
(``tagloc_cli.sim.samples``: corridor, office, symmetric), rendered by ``sim.camera`` at
``--frames`` stamps spread over each run, JPEG-encoded at the sample's quality and decoded;
the truth is the drawn tags' exact corners (fully visible tags only). The decision-margin
table (``--margins``) gives, for the default official-library configuration, the recall and the
false detections left by each minimum decision margin.

    python benchmarks/detector_compare.py [--frames 60] [--seed 1] [--tag-size 0.16]
    python benchmarks/detector_compare.py --source sim [--frames 150]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tagloc_cli.errors import ParamError
from tagloc_cli.tags.detect import make_detector
from tagrender import TagSpec, default_K, look_at_tag, project_official, render, texture

W, H = 640, 480
K = default_K(W, H, 500.0)
BANDS = [(0.0, 2.0), (2.0, 4.0), (4.0, 6.0), (6.0, 50.0)]
CONFIGS: list[tuple[str, str, dict[str, object]]] = [
    ("apriltag lib (tagloc default: decimate 1)", "apriltag", {}),
    ("apriltag lib, quad_decimate=1.5", "apriltag", {"quad_decimate": 1.5}),
    ("apriltag lib, quad_decimate=2 (lib default)", "apriltag", {"quad_decimate": 2.0}),
    ("apriltag lib, refine_edges off", "apriltag", {"refine_edges": False}),
    ("apriltag lib, decode_sharpening=0", "apriltag", {"decode_sharpening": 0.0}),
    ("apriltag lib, decode_sharpening=0.5", "apriltag", {"decode_sharpening": 0.5}),
    ("apriltag lib, nthreads=2", "apriltag", {"nthreads": 2}),
    ("opencv apriltag-refine ppc8 ecr1 (opencv default)", "opencv", {}),
    ("opencv apriltag-refine, OpenCV defaults", "opencv",
     {"perspective_remove_pixel_per_cell": 4, "error_correction_rate": 0.6}),
    ("opencv subpix refine", "opencv", {"corner_refinement": "subpix"}),
]
MARGINS = (0.0, 5.0, 10.0, 20.0, 30.0, 50.0)


def make_frames(n: int, rng: np.random.Generator, size_m: float):
    frames = []
    for _ in range(n):
        n_tags = int(rng.integers(1, 4))
        slots = rng.permutation(3)[:n_tags]  # left / centre / right thirds: no overlaps
        specs = []
        depth: dict[int, float] = {}
        ids = rng.choice(587, n_tags, replace=False)
        for slot, tid in zip(slots, ids, strict=True):
            while True:  # redraw until the whole tag (and a little paper) is in view
                d = float(rng.uniform(1.0, 6.0))
                # Horizontal position: the slot's third of the field of view at that depth.
                half_w = d * (W / 2) / K[0, 0]
                x = (slot - 1) * half_w * 0.6 + rng.uniform(-0.1, 0.1) * half_w
                y = rng.uniform(-0.4, 0.4) * d * (H / 2) / K[1, 1]
                T = look_at_tag(d, yaw_rad=float(rng.uniform(-1.05, 1.05)),
                                pitch_rad=float(rng.uniform(-0.52, 0.52)),
                                roll_rad=float(rng.uniform(-np.pi, np.pi)), offset_xy_m=(x, y))
                c = project_official(K, T, size_m * 1.4)
                if c[:, 0].min() > 2 and c[:, 0].max() < W - 2 and c[:, 1].min() > 2 and \
                        c[:, 1].max() < H - 2:
                    break
            specs.append(TagSpec(int(tid), size_m, T))
            depth[int(tid)] = d
        img, truth = render(
            W, H, K, specs, background=texture(rng, W, H),
            blur_sigma_px=float(rng.uniform(0.0, 1.2)), noise_sigma=float(rng.uniform(0, 6)),
            rng=rng,
        )
        frames.append((img, truth, depth))
    return frames


def sim_frames(n_per_sample: int, seed: int):
    """Frames of the shipped sample logs' cameras, truth from the renderer (see the docstring)."""
    import cv2

    from tagloc_cli.sim.camera import CameraRenderer
    from tagloc_cli.sim.raycast import GridRaycaster
    from tagloc_cli.sim.run import build_trajectory
    from tagloc_cli.sim.samples import get_sample
    from tagloc_cli.sim.worlds import get_world
    from tagloc_cli.tags.pose import tag_object_points

    frames = []
    for name in ("corridor_low", "office", "symmetric_kidnap"):
        cfg = get_sample(name).config()
        world = get_world(cfg.world)
        tagmap = world.tag_map()
        renderer = CameraRenderer(cfg.camera, GridRaycaster(world.occupancy_map()), tagmap,
                                  world.wall_height_m)
        traj = build_trajectory(cfg, world)
        dur = cfg.duration_s if cfg.duration_s is not None else traj.natural_duration_s
        stamps = np.linspace(0, round(dur * 1e9) - 1, n_per_sample).astype(np.int64)
        rng = np.random.default_rng(seed)
        w, h = cfg.camera.width, cfg.camera.height
        for pose in traj.truth(stamps):
            img, drawn = renderer.render(pose, rng)
            if cfg.camera.image_format == "jpeg":
                _ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY,
                                                     cfg.camera.jpeg_quality])
                img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
            truth, depth = {}, {}
            for d in drawn:
                obj = tag_object_points(tagmap.size_of(d.tag_id))
                rvec, _ = cv2.Rodrigues(d.T_cam_tag[:3, :3])
                px, _ = cv2.projectPoints(obj, rvec, d.T_cam_tag[:3, 3], renderer.K, renderer.D)
                px = px.reshape(4, 2) + 0.5  # renderer: OpenCV's pixel centres; truth: official
                inside = px.min() > 1 and px[:, 0].max() < w - 1 and px[:, 1].max() < h - 1
                if d.visible_fraction > 0.999 and inside:
                    truth[d.tag_id] = px
                    depth[d.tag_id] = float(np.linalg.norm(d.T_cam_tag[:3, 3]))
                else:  # drawn but cut by a wall or the image edge: neither found nor false
                    depth[d.tag_id] = float("nan")
            frames.append((img, truth, depth))
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tag-size", type=float, default=0.16)
    ap.add_argument("--source", choices=("render", "sim"), default="render")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.source == "sim":
        frames = sim_frames(args.frames, args.seed)
    else:
        frames = make_frames(args.frames, rng, args.tag_size)
    n_truth = sum(len(t) for _, t, _ in frames)
    band_truth = [sum(lo <= d < hi for _, t, ds in frames for i, d in ds.items() if i in t)
                  for lo, hi in BANDS]

    detectors = []
    for name, backend, opts in CONFIGS:
        try:
            det = make_detector("tag36h11", backend, **opts)
        except ParamError as exc:
            print(f"skipping {name}: {exc}")
            continue
        det.detect(frames[0][0])  # warm-up
        detectors.append((name, det))

    stats = {name: {"found": 0, "false": 0, "errs": [], "ms": [], "band": [0] * len(BANDS)}
             for name, _ in detectors}
    margins: dict[str, list[float]] = {"true": [], "false": []}
    for img, truth, dist in frames:
        for name, det in detectors:
            t0 = time.perf_counter()
            dets = det.detect(img)
            stats[name]["ms"].append(1e3 * (time.perf_counter() - t0))
            for d in dets:
                gt = truth.get(d.id)
                if gt is None and d.id in dist:
                    continue  # a partly visible tag (simulator frames): not scored
                e = None if gt is None else np.linalg.norm(d.corners_px - gt, axis=1)
                ok = e is not None and e.max() <= 4.0
                if name == detectors[0][0]:
                    margins["true" if ok else "false"].append(d.decision_margin)
                if not ok:
                    stats[name]["false"] += 1
                    continue
                stats[name]["found"] += 1
                stats[name]["errs"].extend(e.tolist())
                for b, (lo, hi) in enumerate(BANDS):
                    if lo <= dist[d.id] < hi:
                        stats[name]["band"][b] += 1

    if args.source == "sim":
        print(f"{len(frames)} simulator frames of the sample logs ({args.frames} per sample), "
              f"{n_truth} fully visible tags, seed {args.seed}")
    else:
        edge_px = [K[0, 0] * args.tag_size / d for d in (1.0, 6.0)]
        print(f"{len(frames)} frames {W}x{H}, {n_truth} tags of {args.tag_size} m at 1-6 m "
              f"({edge_px[1]:.0f}-{edge_px[0]:.0f} px edge when frontal), seed {args.seed}")
    bands = "  ".join(f"{lo:.0f}-{hi:.0f}m(n={n})" for (lo, hi), n in zip(BANDS, band_truth,
                                                                        strict=True))
    print(f"{'configuration':50s} {'recall':>6s} {'false':>5s} {'med px':>6s} {'p90 px':>6s} "
          f"{'ms/frame':>8s}  recall by distance {bands}")
    for name, _ in detectors:
        s = stats[name]
        errs = np.array(s["errs"]) if s["errs"] else np.array([np.nan])
        by_band = "  ".join(f"{f / max(n, 1):.2f}" for f, n in zip(s["band"], band_truth,
                                                                    strict=True))
        print(f"{name:50s} {s['found'] / n_truth:6.3f} {s['false']:5d} "
              f"{np.median(errs):6.3f} {np.percentile(errs, 90):6.3f} "
              f"{np.median(s['ms']):8.1f}  {by_band}")

    tm, fm = np.array(margins["true"]), np.array(margins["false"])
    print(f"\nminimum decision margin, {detectors[0][0]}:")
    for m in MARGINS:
        print(f"  >= {m:4.0f}: recall {(tm >= m).sum() / n_truth:6.3f}, false {(fm >= m).sum()}")
    if tm.size:
        print(f"  true detections' margins: min {tm.min():.1f}, 1st percentile "
              f"{np.percentile(tm, 1):.1f}; false: {np.sort(fm).round(1).tolist()}")


if __name__ == "__main__":
    main()
