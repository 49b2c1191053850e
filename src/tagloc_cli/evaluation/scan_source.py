"""The run's scans read back from its log at the run's update stamps (the I/O half of map
agreement; the math is :mod:`tagloc_cli.evaluation.agreement`).

Each filter update's stamp is the stamp of the scan it weighed, so the scans are matched by
stamp exactly. The laser's mount, its orientation and the usable readings follow replay's rules
(:mod:`tagloc_cli.replay.scans`, :func:`tagloc_cli.mcl.laser.range_limits` with the run's own
filter parameters), so the end points are those the filter weighed (all beams, not the
``max_beams`` subsample). A run that de-skewed its scans (run.json's ``scan_deskew``,
``scan_stamp_at`` and ``laser_model_type``: :attr:`tagloc_cli.mcl.AmclParams.deskew_enabled`)
has them de-skewed here too, with the log's odometry under replay's rules (resets, the gap
limit: :class:`tagloc_cli.replay.odometry.OdomFeed`) and the same per-beam motion
(:func:`tagloc_cli.replay.scans.beam_motion`); a run.json without ``scan_deskew`` comes from a
tagloc without de-skew, so its scans are not de-skewed.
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
    from tagloc_cli.replay.scans import deskewable, laser_observation, laser_pose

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
        base_frame = base_frame or tf_odometry_base((topics or {}).get("odom_from_tf"))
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
        found_scans: list[tuple[int, Any, tuple[np.ndarray, bool]]] = []
        for ev in reader.events(roles={"scan"}, start_ns=t0, end_ns=t1):
            if not isinstance(ev, ScanEvent):
                continue
            k = int(np.searchsorted(stamps, ev.stamp_ns))
            if k >= stamps.size or int(stamps[k]) != int(ev.stamp_ns):
                continue
            found = laser_pose(ev, tf, base_frame, cache, counters)
            if found is None:
                continue
            found_scans.append((k, ev, found))
            if progress is not None and len(found_scans) % 500 == 0:
                progress(len(found_scans), int(stamps.size))
        # the odometry is read only when some scan is to be de-skewed (a time_increment)
        odometry = (_RunOdometry(reader, base_frame) if any(
            deskewable(ev, amcl_params) for _, ev, _ in found_scans) else None)
        n_found = len(found_scans)
        for k, ev, (pose_in_base, upside_down) in found_scans:
            obs = laser_observation(ev, pose_in_base, upside_down)
            rmin, rmax = range_limits(obs.range_min_m, obs.range_max_m, amcl_params)
            if odometry is not None:
                obs = _deskew(obs, ev, odometry, amcl_params, counters, rmin, rmax)
            rows.setdefault(obs.ranges_m.size, []).append((k, (obs, rmin, rmax)))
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


def tf_odometry_base(described: Any) -> str | None:
    """The base frame in run.json's ``topics.odom_from_tf`` (replay's TfOdometry.describe: "TF
    odom -> base_footprint", or "TF odom -> a (+ static a -> base_link)"): the frame after the
    last arrow; None for anything else. Map agreement and the onboard reference both read it."""
    if not isinstance(described, str) or "->" not in described:
        return None
    return described.rsplit("->", 1)[1].strip().rstrip(")").strip() or None


def _known_params(params: dict[str, Any]) -> dict[str, Any]:
    """The range and de-skew parameters of run.json's ``params`` (the rest are the filter's
    business). Without ``scan_deskew`` the run predates de-skew: its scans were used whole."""
    keys = ("laser_min_range", "laser_max_range", "laser_model_type", "scan_deskew", "scan_stamp_at")
    known = {k: params[k] for k in keys if k in params}
    known.setdefault("scan_deskew", False)
    return known


class _RunOdometry:
    """The log's odometry as the replay kept it (:class:`tagloc_cli.replay.odometry.OdomFeed`'s
    verdicts: skipped messages out, a reset starts a new history), one history per stretch
    between resets, for the per-beam motion of de-skew.

    The gap limit is replay's default (``--odom-max-gap``, not recorded in run.json)."""

    def __init__(self, reader: LogReader, base_frame: str) -> None:
        from tagloc_cli.logs import OdomEvent
        from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry
        from tagloc_cli.replay.odometry import OdomFeed, OdomHistory

        feed = OdomFeed(Counters())  # the replay reported the odometry's warnings already
        self.max_gap_ns = feed.max_gap_ns
        self.histories: list[Any] = []
        source = resolve_odometry(reader, "odom", base_frame)
        current = None
        for ev in odometry_events(reader, {"odom"}, source):
            if not isinstance(ev, OdomEvent):
                continue
            verdict = feed.push(int(ev.stamp_ns), ev.pose, ev.topic)
            if verdict == "skip":
                continue
            if current is None or verdict == "reset":
                current = OdomHistory(max_len=1 << 62, max_gap_ns=self.max_gap_ns)
                self.histories.append(current)
            current.push(int(ev.stamp_ns), ev.pose)
        self._firsts = [h.first_stamp_ns for h in self.histories]

    def history_at(self, stamp_ns: int) -> Any:
        """The history holding ``stamp_ns`` (the last one begun at or before it), or None."""
        import bisect

        i = bisect.bisect_right(self._firsts, stamp_ns) - 1
        return self.histories[i] if i >= 0 else None


def _deskew(obs: Any, scan: Any, odometry: _RunOdometry, params: Any, counters: Counters,
            range_min_m: float, range_max_m: float) -> Any:
    """``obs`` with its readings turned into the de-skewed virtual scan the filter weighed
    (:func:`tagloc_cli.mcl.deskew.deskew_beams`, after prepare_scan's short-reading rule), or
    ``obs`` itself when the replay used this scan as taken at once."""
    from tagloc_cli.mcl.deskew import deskew_beams
    from tagloc_cli.mcl.laser import LaserObservation
    from tagloc_cli.replay.scans import beam_motion, deskewable

    if not deskewable(scan, params):
        return obs
    history = odometry.history_at(int(scan.stamp_ns))
    odom_pose = None if history is None else history.at(int(scan.stamp_ns), odometry.max_gap_ns)
    if odom_pose is None:
        return obs
    motion = beam_motion(scan, history, odom_pose, odometry.max_gap_ns, params, counters)
    if motion is None:
        return obs
    r = obs.ranges_m.copy()
    with np.errstate(invalid="ignore"):
        r[r <= range_min_m] = range_max_m  # as prepare_scan, before de-skew (NaN stays NaN)
    ranges, bearings = deskew_beams(r, obs.angles_rad, motion, obs.laser_pose_in_base, range_max_m)
    # ScanBatch's angles are the laser frame's (its yaw is added back when placing end points)
    return LaserObservation(ranges, bearings - obs.laser_pose_in_base[2], obs.laser_pose_in_base,
                            obs.range_min_m, obs.range_max_m)
