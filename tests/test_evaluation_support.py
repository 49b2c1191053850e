"""Builders shared by the evaluation tests: tiny run folders, ground truth, maps, tag maps.

(Named test_* so it sits among the files this area owns; it holds no tests itself.)
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from tagloc_cli import geometry
from tagloc_cli.trajectory.stamps import format_stamp_s
from tagloc_cli.trajectory.tum import write_tum

BASE_NS = 1_700_000_000 * 1_000_000_000


def truth_poses(t_s: np.ndarray) -> np.ndarray:
    """An L-shaped corridor drive: east for 10 s at 1 m/s, then north (yaw follows)."""
    x = np.where(t_s < 10.0, t_s, 10.0)
    y = np.where(t_s < 10.0, 0.0, t_s - 10.0)
    yaw = np.where(t_s < 10.0, 0.0, np.pi / 2)
    return np.column_stack([x, y, yaw])


def make_ground_truth(path: Path, duration_s: float = 20.0, rate_hz: float = 50.0) -> Path:
    k = np.arange(int(duration_s * rate_hz) + 1)
    stamps = BASE_NS + (k * (1e9 / rate_hz)).astype(np.int64)
    write_tum(path, stamps, truth_poses(k / rate_hz))
    return path


def write_run_csv(
    path: Path, stamps_ns: np.ndarray, poses: np.ndarray, *, n_tags: np.ndarray | None = None,
    segment: list[str] | None = None,
) -> None:
    n = len(stamps_ns)
    n_tags = np.zeros(n, dtype=int) if n_tags is None else n_tags
    segment = [""] * n if segment is None else segment
    lines = [
        "stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,reason,"
        "n_tags,tag_ids,segment"
    ]
    for k in range(n):
        ids = ";".join(str(3 + j) for j in range(int(n_tags[k])))
        x, y, yaw = (float(v) for v in poses[k])
        lines.append(
            f"{int(stamps_ns[k])},{x!r},{y!r},{yaw!r},0.01,0,0.01,"
            f"0.001,500,250.5,gate,{int(n_tags[k])},{ids},{segment[k]}"
        )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def make_map(folder: Path) -> Path:
    """A 30 m x 30 m free map at 0.1 m with a wall, origin (-5, -5)."""
    img = np.full((300, 300), 254, dtype=np.uint8)
    img[100:105, :] = 0
    cv2.imwrite(str(folder / "map.pgm"), img)
    (folder / "map.yaml").write_text(
        "image: map.pgm\nresolution: 0.1\norigin: [-5.0, -5.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n", encoding="utf-8")
    return folder / "map.yaml"


def make_tags(folder: Path) -> Path:
    (folder / "tags.yaml").write_text(
        "frame_id: map\nfamily: tag36h11\ndefault_size_m: 0.2\ntags:\n"
        "  - {id: 3, position: [5.0, 1.0, 0.5], orientation: [0.5, -0.5, 0.5, -0.5]}\n"
        "  - {id: 4, position: [11.0, 5.0, 0.5], orientation: [0.5, -0.5, 0.5, -0.5]}\n",
        encoding="utf-8")
    return folder / "tags.yaml"


def make_run(
    folder: Path, *, mode: str = "amcl", laser_range_m: float | None = 5.0,
    offset_m: float = 0.2, noise_m: float = 0.05, yaw_noise_rad: float = 0.01, seed: int = 1,
    duration_s: float = 20.0,
    rate_hz: float = 10.0, t0_s: float = 0.0, log: str = "run.bag", map_path: Path | None = None,
    tags_path: Path | None = None, with_csv: bool = True, with_tum: bool = True,
    tag_update: str | None = "resample",
) -> Path:
    """A run folder as replay writes it: estimate = truth + offset in y + noise."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    k = np.arange(int(duration_s * rate_hz) + 1)
    t_s = t0_s + k / rate_hz
    stamps = BASE_NS + np.round(t_s * 1e9).astype(np.int64)
    est = truth_poses(t_s)
    est[:, 1] += offset_m
    est[:, :2] += rng.normal(0.0, noise_m, (len(k), 2))
    est[:, 2] = geometry.wrap_angle(est[:, 2] + rng.normal(0.0, yaw_noise_rad, len(k)))
    seen = (t_s < 10.0).astype(int)
    segment = ["tags" if s else "no_tags" for s in seen]
    if with_csv:
        write_run_csv(folder / "trajectory.csv", stamps, est, n_tags=seen, segment=segment)
    if with_tum:
        write_tum(folder / "trajectory.tum", stamps, est)
    odo = truth_poses(t_s)
    odo[:, 0] *= 1.05  # odometry that drifts
    write_tum(folder / "odometry.tum", stamps, geometry.se2_compose([1.0, 2.0, 0.3], odo))
    run_json = {
        "tagloc_version": "test", "command": "replay", "mode": mode,
        "log": {"path": log, "abspath": log, "size_bytes": 0},
        "map": str(map_path) if map_path else None,
        "tags": str(tags_path) if tags_path else None,
        "topics": {"scan": "/scan", "odom": "/odom", "ground_truth": "/ground_truth"},
        "params": {}, "seed": seed, "laser_range_m": laser_range_m,
        "fusion": {"tag_update": tag_update} if mode == "fused" and tag_update else None,
        "wall_s": 1.0, "log_duration_s": duration_s, "realtime_factor": duration_s,
        "counts": {"scans": len(k), "updates": len(k), "warnings": 0}, "warnings": [],
    }
    (folder / "run.json").write_text(json.dumps(run_json), encoding="utf-8")
    return folder


def tum_line(stamp_ns: int, x: float, y: float, yaw: float) -> str:
    q = geometry.quat_from_yaw(yaw)
    return f"{format_stamp_s(stamp_ns)} {x} {y} 0 {q[0]} {q[1]} {q[2]} {q[3]}"


def test_laser_range_label_from_the_readings_seen():
    from tagloc_cli.evaluation.results import laser_range_label

    assert laser_range_label(5.0) == "Low (5 m)"
    assert laser_range_label(20.0, 19.7) == "High (20 m)"  # readings reach the rated range
    assert laser_range_label(5.0, 4.99) == "Low (5 m)"
    # A 360-degree scanner rated 250 m whose readings stop at 19.3 m indoors.
    assert laser_range_label(250.0, 19.3) == "High (20 m seen, 250 m rated)"
    assert laser_range_label(30.0, 5.2) == "Low (6 m seen, 30 m rated)"
    assert laser_range_label(None, 3.0) == "unknown"
    assert laser_range_label(20.0, float("nan")) == "High (20 m)"
