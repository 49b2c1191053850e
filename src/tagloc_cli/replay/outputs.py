"""A replay's run folder: trajectory.tum, odometry.tum, trajectory.csv, run.json, and with
``--mcap-out`` run.mcap.

run.mcap is the run for Foxglove: estimate, particles, map -> odom, tag fixes.

Topics: ``/tagloc/pose`` (geometry_msgs/PoseWithCovarianceStamped, map frame),
``/tagloc/particles`` (geometry_msgs/PoseArray), ``/tf`` with map -> odom (REP-105: computed from
the map -> base estimate and the odometry's odom -> base at the same stamp), and in fused mode
``/tagloc/tag_fixes`` (PoseArray of the robot poses the tags implied, at the updates that used
them). Open it beside the original log: the stamps are the log's header stamps.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import __version__
from tagloc_cli import geometry as geo
from tagloc_cli.io_utils import atomic_path
from tagloc_cli.replay.loop import ReplayResult
from tagloc_cli.trajectory import format_tum


def run_json(result: ReplayResult, params_used: dict[str, Any]) -> dict[str, Any]:
    cfg = result.config
    log_path = Path(cfg.log_path)
    size = (sum(f.stat().st_size for f in log_path.rglob("*") if f.is_file())
            if log_path.is_dir() else log_path.stat().st_size)
    return {
        "tagloc_version": __version__,
        "command": "replay",
        "mode": cfg.mode,
        "log": {"path": str(cfg.log_path), "abspath": str(log_path.resolve()), "size_bytes": size},
        "map": str(Path(cfg.map_path).resolve()),
        "tags": str(Path(cfg.tags_path).resolve()) if cfg.tags_path else None,
        "topics": result.topics,
        "params": params_used,
        "fusion": fusion_used(result) if cfg.mode == "fused" else None,
        "seed": cfg.seed,
        # a result built without run_replay's record names at least the kind of start asked for
        "initial_pose": result.initial_used or {"kind": cfg.initial.kind, "source": cfg.initial.source},
        "laser_range_m": result.laser_range_m,
        "laser_max_reading_m": result.laser_max_reading_m,
        "wall_s": round(result.wall_s, 4),
        "log_duration_s": round(result.log_duration_s, 4),
        "realtime_factor": round(result.realtime_factor, 2),
        "counts": dict(sorted(result.counters.counts.items())),
        "warnings": list(result.counters.warnings),
        "fusion_stats": {k: v for k, v in result.fusion_stats.items() if k != "params"},
    }


def fusion_used(result: ReplayResult) -> dict[str, Any]:
    """Every tag-fusion parameter the run used (defaults included), as ``params`` is for the
    filter: what the fusion reported, else the configuration's overrides over the defaults."""
    used = result.fusion_stats.get("params")
    if used is None:
        from tagloc_cli.fusion import FusionParams

        used = FusionParams.from_mapping(result.config.fusion).to_dict()
    return dict(used)


def write_run(result: ReplayResult, out_dir: Path, params_used: dict[str, Any]) -> None:
    """Write the run folder atomically (built beside ``out_dir``, then renamed)."""
    stamps = result.stamps_ns()
    poses = result.poses()
    odom = np.array([r.odom_pose for r in result.records]).reshape(-1, 3)
    with atomic_path(out_dir, directory=True) as tmp:
        tmp.mkdir()
        (tmp / "trajectory.tum").write_text(format_tum(stamps, poses, header="timestamp tx ty tz qx qy qz qw"))
        (tmp / "odometry.tum").write_text(format_tum(stamps, odom, header="odometry (odom frame) at each update"))
        rows = ["stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,reason,"
                "n_tags,tag_ids,segment"]
        for r in result.records:
            c = r.cov
            rows.append(f"{r.stamp_ns},{r.pose[0]:.6f},{r.pose[1]:.6f},{r.pose[2]:.6f},{c[0, 0]:.6g},"
                        f"{c[0, 1]:.6g},{c[1, 1]:.6g},{c[2, 2]:.6g},{r.n_particles},{r.n_eff:.2f},"
                        f"{r.reason},{len(r.tag_ids)},{';'.join(str(i) for i in r.tag_ids)},{r.segment}")
        (tmp / "trajectory.csv").write_text("\n".join(rows) + "\n")
        (tmp / "run.json").write_text(json.dumps(run_json(result, params_used), indent=2) + "\n")
        if result.config.mcap_out:
            write_run_mcap(result, tmp / "run.mcap")


# ---------------------------------------------------------------------- run.mcap


def _pose_msg(store: Any, pose: np.ndarray) -> Any:
    q = geo.quat_from_yaw(pose[2])
    P = store.types["geometry_msgs/msg/Pose"]
    Pt = store.types["geometry_msgs/msg/Point"]
    Q = store.types["geometry_msgs/msg/Quaternion"]
    return P(position=Pt(x=float(pose[0]), y=float(pose[1]), z=0.0),
             orientation=Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def write_run_mcap(result: Any, path: Path) -> None:
    from tagloc_cli.logs import LogWriter, build

    odom_frame = "odom"
    base_frame = result.config.base_frame or "base_link"
    fixes_by_stamp: dict[int, list[list[float]]] = {}
    for f in result.fusion_stats.get("fix_log", []):
        if f.get("accepted"):
            fixes_by_stamp.setdefault(int(f["stamp_ns"]), []).append(f["pose"])
    # LogWriter is atomic itself; ``path`` is already inside the run's temporary folder.
    with LogWriter(path, "mcap") as w:
        s = w.store
        w.add_topic("/tagloc/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
        w.add_topic("/tagloc/particles", "geometry_msgs/msg/PoseArray")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        if fixes_by_stamp:
            w.add_topic("/tagloc/tag_fixes", "geometry_msgs/msg/PoseArray")
        PoseArray = s.types["geometry_msgs/msg/PoseArray"]
        for r in result.records:
            t = int(r.stamp_ns)
            cov6 = np.zeros((6, 6))
            cov6[:2, :2] = r.cov[:2, :2]
            cov6[5, 5] = r.cov[2, 2]
            cov6[0, 5] = cov6[5, 0] = r.cov[0, 2]
            cov6[1, 5] = cov6[5, 1] = r.cov[1, 2]
            w.write("/tagloc/pose", t, build.pose_with_covariance_stamped(s, t, "map", tuple(r.pose), cov6))
            if r.particles is not None:
                msg = PoseArray(header=build.header(s, t, "map"),
                                poses=[_pose_msg(s, p) for p in r.particles])
                w.write("/tagloc/particles", t, msg)
            map_odom = geo.se2_compose(r.pose, geo.se2_inverse(r.odom_pose))
            q = geo.quat_from_yaw(map_odom[2])
            w.write("/tf", t, build.tf_message(s, [(t, "map", odom_frame,
                                                    (map_odom[0], map_odom[1], 0.0), tuple(q))]))
            if t in fixes_by_stamp:
                msg = PoseArray(header=build.header(s, t, "map"),
                                poses=[_pose_msg(s, np.array(p)) for p in fixes_by_stamp[t]])
                w.write("/tagloc/tag_fixes", t, msg)
    del base_frame
