"""A replay's run folder: trajectory.tum, odometry.tum, trajectory.csv, run.json, and with
``--mcap-out`` run.mcap (streamed while the replay runs: :mod:`tagloc_cli.replay.mcap_out`).

:func:`replay_to_folder` is the whole command: the folder is built under a temporary name beside
``out_dir`` (run.mcap inside it as the replay goes) and renamed once everything is written.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import __version__
from tagloc_cli.errors import OutputError
from tagloc_cli.io_utils import atomic_path
from tagloc_cli.log_files import log_size_bytes
from tagloc_cli.replay.config import ProgressFn, ReplayConfig
from tagloc_cli.replay.loop import ReplayResult, run_replay
from tagloc_cli.trajectory import format_tum


def run_json(result: ReplayResult, params_used: dict[str, Any]) -> dict[str, Any]:
    cfg = result.config
    log_path = Path(cfg.log_path)
    return {
        "tagloc_version": __version__,
        "command": "replay",
        "mode": cfg.mode,
        "log": {"path": str(cfg.log_path), "abspath": str(log_path.resolve()),
                "size_bytes": log_size_bytes(log_path)},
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


def _ratio(v: float) -> str:
    """nav2's w_fast / w_slow as written: empty while its averages are unset."""
    return "" if not np.isfinite(v) else f"{v:.6g}"


def fusion_used(result: ReplayResult) -> dict[str, Any]:
    """Every tag-fusion parameter the run used (defaults included), as ``params`` is for the
    filter: what the fusion reported, else the configuration's overrides over the defaults."""
    used = result.fusion_stats.get("params")
    if used is None:
        from tagloc_cli.fusion import FusionParams

        used = FusionParams.from_mapping(result.config.fusion).to_dict()
    return dict(used)


def replay_to_folder(config: ReplayConfig, out_dir: Path, params_used: dict[str, Any],
                     progress: ProgressFn | None = None) -> ReplayResult:
    """Replay ``config`` into the run folder ``out_dir``. With ``config.mcap_out``, run.mcap is
    streamed into the folder during the replay; its cost is ``result.mcap.write_s`` (part of
    ``result.wall_s``)."""
    with _run_folder(out_dir) as tmp:
        if not config.mcap_out:
            result = run_replay(config, progress)
        else:
            # PERF: imported only for run.mcap (the mcap writer and its compressors: ~30 ms a
            # process that replays without --mcap-out paid)
            from tagloc_cli.replay.mcap_out import RunMcap

            mcap = RunMcap(tmp / "run.mcap", odom_frame=config.odom_frame, tags_path=config.tags_path,
                           fused=config.mode == "fused")
            try:
                result = run_replay(config, progress, sink=mcap)
                t0 = time.perf_counter()
                result.mcap = mcap.close()
                result.wall_s += time.perf_counter() - t0
            finally:
                mcap.abort()
        write_run(result, out_dir, params_used, staged=tmp)
    return result


@contextlib.contextmanager
def _run_folder(out_dir: Path, staged: Path | None = None) -> Iterator[Path]:
    """The run's temporary folder beside ``out_dir``, renamed to it at the end (``staged``: one
    made already, by :func:`replay_to_folder`)."""
    if staged is not None:
        yield staged
        return
    with atomic_path(out_dir, directory=True) as tmp:
        tmp.mkdir()
        yield tmp


def write_run(result: ReplayResult, out_dir: Path, params_used: dict[str, Any], *,
              staged: Path | None = None) -> None:
    """Write the run folder atomically (built beside ``out_dir``, then renamed). run.mcap is
    streamed during the replay: a config with ``mcap_out`` goes through :func:`replay_to_folder`."""
    if result.config.mcap_out and staged is None:
        raise OutputError(f"run folder {str(out_dir)!r}: run.mcap is written while replaying; "
                          "use replay_to_folder for a replay with mcap_out")
    stamps = result.stamps_ns()
    poses = result.poses()
    odom = np.array([r.odom_pose for r in result.records]).reshape(-1, 3)
    with _run_folder(out_dir, staged) as tmp:
        (tmp / "trajectory.tum").write_text(format_tum(stamps, poses, header="timestamp tx ty tz qx qy qz qw"))
        (tmp / "odometry.tum").write_text(format_tum(stamps, odom, header="odometry (odom frame) at each update"))
        rows = ["stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,reason,"
                "n_tags,tag_ids,segment,w_fast_w_slow"]
        for r in result.records:
            c = r.cov
            rows.append(f"{r.stamp_ns},{r.pose[0]:.6f},{r.pose[1]:.6f},{r.pose[2]:.6f},{c[0, 0]:.6g},"
                        f"{c[0, 1]:.6g},{c[1, 1]:.6g},{c[2, 2]:.6g},{r.n_particles},{r.n_eff:.2f},"
                        f"{r.reason},{len(r.tag_ids)},{';'.join(str(i) for i in r.tag_ids)},{r.segment},"
                        f"{_ratio(r.w_ratio)}")
        (tmp / "trajectory.csv").write_text("\n".join(rows) + "\n")
        (tmp / "run.json").write_text(json.dumps(run_json(result, params_used), indent=2) + "\n")
