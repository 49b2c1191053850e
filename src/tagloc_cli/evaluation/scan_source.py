"""The run's scans read back from its log at the run's update stamps (the I/O half of map
agreement; the math is :mod:`tagloc_cli.evaluation.agreement`).

Each filter update's stamp is the stamp of the scan it weighed, so the scans are matched by
stamp exactly. The laser's mount, its orientation and the usable readings follow replay's rules
(:mod:`tagloc_cli.replay.scans`, :func:`tagloc_cli.mcl.laser.range_limits` with the run's own
filter parameters), so the end points are those the filter weighed (all beams, not the
``max_beams`` subsample).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import EvaluationError
from tagloc_cli.evaluation.agreement import ScanBatch

if TYPE_CHECKING:
    from tagloc_cli.logs import LogReader

I64 = NDArray[np.int64]

#: The roles run.json's ``topics`` may choose that the scan pass needs.
SCAN_ROLES = ("scan", "odom", "tf", "tf_static")


def run_topics(topics: dict[str, Any] | None, roles: tuple[str, ...]) -> dict[str, str]:
    """run.json's ``topics`` choices for ``roles``, to open the run's log with (without the odom
    topic of a TF odometry: replay names /tf as the odom topic then)."""
    chosen = {r: str(t) for r, t in (topics or {}).items() if r in roles and isinstance(t, str)}
    if (topics or {}).get("odom_from_tf"):
        chosen.pop("odom", None)
    return chosen


@contextmanager
def run_log(log_path: str | Path, reader: LogReader | None, topics: dict[str, str]) -> Iterator[LogReader]:
    """``reader`` when the caller has the log open already (left open), else the log opened."""
    if reader is not None:
        yield reader
        return
    from tagloc_cli.logs import open_log

    with open_log(log_path, topics=topics) as opened:
        yield opened


@dataclass(frozen=True)
class RunScans:
    """The scans found at the run's updates: ``index`` (which update each row is, into the run's
    stamps), grouped by beam count; ``n_missing`` updates had no scan at their stamp."""

    groups: list[tuple[I64, ScanBatch]]
    n_found: int
    n_missing: int
    topic: str
    warnings: list[str]
    base_frame: str  # the robot frame the laser was placed in


def read_run_scans(log_path: str | Path, stamps_ns: I64, *, topics: dict[str, Any] | None = None,
                   params: dict[str, Any] | None = None, base_frame: str | None = None,
                   progress: Callable[[int, int], None] | None = None,
                   reader: LogReader | None = None) -> RunScans:
    """The scans of ``log_path`` at ``stamps_ns`` (the run's updates), ready for agreement.

    ``base_frame`` None: the frame replay took by default (the odometry's child frame, or the base
    of the log's TF odometry); ``topics`` is run.json's (its ``odom_from_tf`` names the TF
    odometry's base frame). ``reader``: the log already open with :func:`run_topics` for (at
    least) :data:`SCAN_ROLES`, shared with the tag check (one TF pass)."""
    from tagloc_cli.logs import OdomEvent, ScanEvent
    from tagloc_cli.logs.tf_odometry import resolve_odometry
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.mcl.laser import range_limits
    from tagloc_cli.replay.scans import laser_observation, laser_pose

    stamps = np.asarray(stamps_ns, dtype=np.int64)
    chosen = run_topics(topics, SCAN_ROLES)
    amcl_params = AmclParams.from_mapping(_known_params(params or {}))
    counters = Counters()
    with run_log(log_path, reader, chosen) as reader:
        if "scan" not in reader.roles:
            raise EvaluationError(f"log {str(log_path)!r} has no scan topic "
                                  f"{chosen.get('scan', '(sensor_msgs/LaserScan)')!r} for map agreement")
        topic = reader.roles["scan"]
        tf = reader.tf_buffer()
        base_frame = base_frame or _tf_odometry_base((topics or {}).get("odom_from_tf"))
        if base_frame is None and "odom" not in reader.roles:
            base_frame = resolve_odometry(reader, "odom", None).base_frame  # type: ignore[union-attr]
        elif base_frame is None:
            for ev in reader.events(roles={"odom"}):
                if isinstance(ev, OdomEvent):
                    base_frame = ev.child_frame_id or "base_link"
                    break
        base_frame = base_frame or "base_link"
        t0, t1 = int(stamps[0]), int(stamps[-1]) + 1
        rows: dict[int, list[tuple[int, Any]]] = {}
        cache: dict[str, tuple[np.ndarray, bool]] = {}
        n_found = 0
        for ev in reader.events(roles={"scan"}, start_ns=t0, end_ns=t1):
            if not isinstance(ev, ScanEvent):
                continue
            k = int(np.searchsorted(stamps, ev.stamp_ns))
            if k >= stamps.size or int(stamps[k]) != int(ev.stamp_ns):
                continue
            found = laser_pose(ev, tf, base_frame, cache, counters)
            if found is None:
                continue
            obs = laser_observation(ev, found[0], found[1])
            rmin, rmax = range_limits(obs.range_min_m, obs.range_max_m, amcl_params)
            rows.setdefault(obs.ranges_m.size, []).append((k, (obs, rmin, rmax)))
            n_found += 1
            if progress is not None and n_found % 500 == 0:
                progress(n_found, int(stamps.size))
    groups = []
    for _, items in sorted(rows.items()):
        idx = np.array([k for k, _ in items], dtype=np.int64)
        obs_list = [o for _, (o, _, _) in items]
        groups.append((idx, ScanBatch(
            ranges_m=np.stack([np.asarray(o.ranges_m, dtype=np.float64) for o in obs_list]),
            angles_rad=np.stack([np.asarray(o.angles_rad, dtype=np.float64) for o in obs_list]),
            laser_in_base=np.stack([np.asarray(o.laser_pose_in_base, dtype=np.float64)
                                    for o in obs_list]),
            range_min_m=np.array([r for _, (_, r, _) in items], dtype=np.float64),
            range_max_m=np.array([r for _, (_, _, r) in items], dtype=np.float64),
        )))
    return RunScans(groups, n_found, int(stamps.size) - n_found, topic, list(counters.warnings), base_frame)


def _tf_odometry_base(described: Any) -> str | None:
    """The base frame in run.json's ``topics.odom_from_tf`` ("TF odom -> base_footprint", or
    "TF odom -> a (+ static a -> base_link)"): the frame after the last arrow."""
    if not isinstance(described, str) or "->" not in described:
        return None
    return described.rsplit("->", 1)[1].strip().rstrip(")").strip() or None


def _known_params(params: dict[str, Any]) -> dict[str, Any]:
    """The range parameters of run.json's ``params`` (the rest are the filter's business)."""
    return {k: params[k] for k in ("laser_min_range", "laser_max_range") if k in params}
