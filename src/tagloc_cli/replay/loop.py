"""The replay's event loop: log events in stamp order -> the filter -> one UpdateRecord per update.

The loop, per scan (in header-stamp order):

1. odometry poses are kept in a short history; the scan waits until odometry has passed its
   stamp (a scan to de-skew: its last beam's time), then takes the odometry pose interpolated at
   that stamp (nav2 looks up odom -> base at the scan's stamp the same way)
   (:mod:`tagloc_cli.replay.odometry`), and, to de-skew it, at each beam's time (a scan whose
   sweep an odometry reset cuts is used without de-skew);
2. the laser's pose in the base frame comes from the log's TF at the scan's stamp
   (:mod:`tagloc_cli.replay.scans`);
3. the filter's gate (update_min_d / update_min_a) decides whether this scan updates;
4. when it does: predict with the odometry increment, weight by the laser (and in fused mode
   by / with tag fixes: :mod:`tagloc_cli.fusion`), resample, estimate.

Nothing here prints: progress goes through ``progress(ReplayProgress)``. The run folder is
:mod:`tagloc_cli.replay.outputs`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError, ParamError
from tagloc_cli.maps import OccupancyMap
from tagloc_cli.replay.config import (
    ProgressFn,
    ReplayConfig,
    ReplayProgress,
    ReplaySink,
    check_start_pose,
)
from tagloc_cli.replay.frames import frames_from_params, scan_topic_choice
from tagloc_cli.replay.odometry import OdomFeed
from tagloc_cli.replay.scans import (
    beam_motion,
    check_start_fit,
    has_usable_readings,
    laser_observation,
    laser_pose,
    longest_reading,
    sweep_end_ns,
    warn_unweighted_scans,
    why_no_scan_used,
)
from tagloc_cli.worker_cache import cached_map


@dataclass
class UpdateRecord:
    stamp_ns: int
    pose: np.ndarray
    cov: np.ndarray
    n_particles: int
    n_eff: float
    reason: str
    odom_pose: np.ndarray
    tag_ids: list[int] = field(default_factory=list)
    segment: str = ""
    w_ratio: float = math.nan  # nav2's w_fast / w_slow after the update (NaN while unset)


@dataclass
class ReplayResult:
    config: ReplayConfig
    records: list[UpdateRecord]
    topics: dict[str, str]
    counters: Counters
    wall_s: float
    log_start_ns: int
    log_end_ns: int
    laser_range_m: float | None
    fusion_stats: dict[str, Any] = field(default_factory=dict)
    laser_max_reading_m: float | None = None  # the longest valid reading of any scan
    initial_used: dict[str, Any] = field(default_factory=dict)  # InitialPose.used: run.json's start
    mcap: Any = None  # replay.mcap_out.McapSummary when run.mcap was streamed

    @property
    def log_duration_s(self) -> float:
        return max(0.0, (self.log_end_ns - self.log_start_ns) / 1e9)

    @property
    def realtime_factor(self) -> float:
        return self.log_duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    def stamps_ns(self) -> np.ndarray:
        return np.array([r.stamp_ns for r in self.records], dtype=np.int64)

    def poses(self) -> np.ndarray:
        return np.array([r.pose for r in self.records], dtype=np.float64).reshape(-1, 3)


def _first_ground_truth(reader: Any, at_ns: int | None) -> np.ndarray:
    """The ground-truth pose at (or just after) ``at_ns``, interpolated when possible."""
    if "ground_truth" not in reader.roles:
        raise LogError(f"--initial-pose gt: log {str(reader.path)!r} has no ground-truth topic; "
                       "give --initial-pose x,y,yaw or --global (or --ground-truth-topic)")
    prev = None
    for ev in reader.events(roles={"ground_truth"}):
        if at_ns is None or ev.stamp_ns >= at_ns:
            if prev is None or at_ns is None:
                return np.asarray(ev.pose, dtype=np.float64)
            f = (at_ns - prev.stamp_ns) / max(1, ev.stamp_ns - prev.stamp_ns)
            return geo.se2_interpolate(prev.pose, ev.pose, f)
        prev = ev
    if prev is not None:
        return np.asarray(prev.pose, dtype=np.float64)
    raise LogError(f"--initial-pose gt: ground-truth topic {reader.roles['ground_truth']!r} in "
                   f"{str(reader.path)!r} has no messages")


def _first_stamp(reader: Any, role: str) -> int | None:
    for ev in reader.events(roles={role}):
        return int(ev.stamp_ns)
    return None


# The collector's young-generation threshold while a replay runs (Python's default: 700).
GC_YOUNG_THRESHOLD = 10_000
_gc_lock = threading.Lock()
_gc_state: list[Any] = [0, None]  # replays running, the thresholds before the first of them


@contextlib.contextmanager
def fewer_collections() -> Iterator[None]:
    """The garbage collector's young generation collected after ``GC_YOUNG_THRESHOLD`` new
    container objects instead of 700, while a replay runs; the thresholds restored after.

    PERF: a replay allocates many short-lived containers (events, small arrays' tuples), so the
    default threshold runs ~45 young collections in an 80 s fused replay (145 updates), and a full
    collection over every object of the process (its modules, typer's, rich's): 22-31 ms of a
    CLI replay's CPU in the collector, 4-5 ms with this (measured with gc.callbacks). No
    reference cycle outlives the replay uncollected: the next collection after it takes them.
    A collector switched off (threshold 0) stays off; nested or concurrent replays set it once
    and restore it at the end of the last."""
    with _gc_lock:
        if _gc_state[0] == 0:
            old = gc.get_threshold()
            _gc_state[1] = old
            if old[0] != 0:
                gc.set_threshold(max(old[0], GC_YOUNG_THRESHOLD), *old[1:])
        _gc_state[0] += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_state[0] -= 1
            if _gc_state[0] == 0:
                gc.set_threshold(*_gc_state[1])


def run_replay(config: ReplayConfig, progress: ProgressFn | None = None,
               sink: ReplaySink | None = None) -> ReplayResult:
    """Replay ``config.log_path`` through the filter and return every update's estimate.

    ``sink`` (run.mcap) sees the ground truth and every update as they happen."""
    with fewer_collections():
        return _run_replay(config, progress, sink)


def _run_replay(config: ReplayConfig, progress: ProgressFn | None, sink: ReplaySink | None
                ) -> ReplayResult:
    from tagloc_cli.logs import GroundTruthEvent, OdomEvent, ScanEvent, open_log
    from tagloc_cli.logs.events import angle_max_problem
    from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry
    from tagloc_cli.mcl import Amcl, AmclParams

    t_wall0 = time.perf_counter()
    if config.mode not in ("amcl", "fused"):
        raise ParamError(f"--mode: expected 'amcl' or 'fused', got {config.mode!r}")
    # at most 1e9 s (31 years, longer than any log): its nanoseconds must fit an int64
    if not (math.isfinite(config.odom_max_gap_s) and 0 < config.odom_max_gap_s <= 1e9):
        raise ParamError(f"--odom-max-gap: expected a number of seconds in (0, 1e9], got "
                         f"{config.odom_max_gap_s!r}")
    config.initial.check()
    params = AmclParams.from_mapping(config.params)
    # the map and its tables from this process's cache (a batch worker's next case reuses them)
    occ_map: OccupancyMap = cached_map(config.map_path)
    rng = np.random.default_rng(config.seed)
    counters = Counters()

    reader = open_log(config.log_path, topics=config.topics or None)
    fusion = None
    try:
        # a nav2 parameters file's scan_topic, when --scan-topic was not given and the log has it
        file_scan = scan_topic_choice(config, reader, counters)
        if file_scan is not None:
            reader.choose("scan", file_scan)
            config = dataclasses.replace(config, topics={**config.topics, "scan": file_scan})
        roles = dict(reader.roles)
        if "scan" not in roles and reader.ambiguous.get("scan"):
            reader.topic_for("scan")  # raises: the candidates and --scan-topic
        if "scan" not in roles:
            raise LogError(f"log {str(config.log_path)!r} has no scan topic (sensor_msgs/LaserScan); "
                           f"topics: {sorted(reader.topics)}; choose one with --scan-topic")
        if roles.get("ground_truth") is not None and roles.get("ground_truth") == roles.get("odom"):
            counters.warn_once("ground_truth_is_odom", f"the ground-truth topic {roles['odom']!r} is "
                               "the odometry topic: a start from it (--initial-pose gt) and an "
                               "evaluation against it measure the filter against its own "
                               "odometry; check --ground-truth-topic")
        # One read of the log for TF and the messages the loop reads next, images too (within
        # the pass's budget, else the events pass reads the log again): the kept scans and
        # odometry also let a fused replay foresee its updates (fusion.ahead).
        keep = {"scan", "odom"} | ({"ground_truth"} if sink is not None else set())
        if config.mode == "fused":
            from tagloc_cli.fusion import FusionParams
            from tagloc_cli.fusion.fusion import choose_tag_source

            wanted = FusionParams.from_mapping(config.fusion).tag_source
            recorded = choose_tag_source(wanted, reader, str(config.log_path)) == "detections"
            # (not camera_info: only its first message is read, by a pass of its own that stops
            # there; kept, the TF pass read and held every one of them)
            keep = keep | {"detections" if recorded else "image"}
        reader.keep_for_events(keep)
        tf = reader.tf_buffer()
        base_frame, odom_frame = frames_from_params(config, tf, counters, "odom" not in roles)
        if (base_frame, odom_frame) != (config.base_frame, config.odom_frame):
            config = dataclasses.replace(config, base_frame=base_frame, odom_frame=odom_frame)
        # As nav2's AMCL does when there is no odom topic: odometry from TF odom_frame -> base.
        tf_odom = resolve_odometry(reader, config.odom_frame, config.base_frame)
        if tf_odom is not None:
            roles["odom"] = roles.get("tf", "/tf")
            roles["odom_from_tf"] = tf_odom.describe()

        if config.mode == "fused":
            from tagloc_cli.fusion import TagFusion
            from tagloc_cli.mcl.amcl import UpdateGate

            fusion = TagFusion.from_config(config, reader, tf, occ_map, counters,
                                           gate=UpdateGate(params.update_min_d, params.update_min_a))
        if sink is not None:
            sink.start(occ_map, tf, roles)

        # Initialise at the first scan's stamp.
        first_scan_ns = _first_stamp(reader, "scan")
        if first_scan_ns is None:
            raise LogError(f"scan topic {roles['scan']!r} in {str(config.log_path)!r} has no messages")
        amcl = Amcl(params, occ_map, rng)
        # the start pose the first weighed scan is checked at (a global start has none)
        start_check: list[np.ndarray] = []
        if config.initial.kind == "global":
            amcl.initialize_global()
            initial_used = config.initial.used(None, None, "uniform over the map's free space")
        else:
            mean = (_first_ground_truth(reader, first_scan_ns) if config.initial.kind == "gt"
                    else config.initial.pose)
            check_start_pose(mean, occ_map, config.initial.kind, counters)
            cov_diag = config.initial.cov_diag or (params.initial_cov_xx, params.initial_cov_yy,
                                                   params.initial_cov_aa)
            amcl.initialize_gaussian(mean, np.diag(cov_diag))
            start_check.append(np.asarray(mean, dtype=np.float64))
            initial_used = config.initial.used(mean, cov_diag, (
                f"ground truth {roles['ground_truth']!r} at the first scan's stamp {first_scan_ns}"
                if config.initial.kind == "gt" else "the pose given"))

        records: list[UpdateRecord] = []
        odom = OdomFeed(counters, config.odom_max_gap_s)
        # (scan, the stamp odometry must pass before it is used: its sweep's end, found once)
        pending_scans: list[tuple[Any, int]] = []
        laser_pose_cache: dict[str, tuple[np.ndarray, bool]] = {}
        last_scan_ns = -1
        laser_range_m: float | None = None
        max_reading_m = -math.inf
        log_start_ns: int | None = None
        log_end_ns = 0
        # total duration for progress: cheap estimate from topic infos when present
        duration_hint_s = _duration_hint(reader)
        last_progress = 0.0

        def release(scan: Any, history: Any) -> None:
            rec = _process_scan(scan, amcl, odom, history, tf, base_frame, laser_pose_cache,
                                counters, fusion, config, start_check)
            if rec is not None:
                records.append(rec)
                if sink is not None:
                    assert base_frame is not None  # set by the first odometry message
                    sink.update(rec, scan, amcl, fusion, base_frame)

        want = {"scan", "odom"} | (fusion.roles() if fusion is not None else set())
        want |= sink.roles(roles) if sink is not None else set()
        stats_before = {k: dict(getattr(reader.stats, k)) for k in ("backwards", "late_dropped")}
        for ev in odometry_events(reader, want, tf_odom):
            if isinstance(ev, GroundTruthEvent):  # read for the sink only: the log's span is unchanged
                if sink is not None:
                    sink.ground_truth(ev)
                continue
            stamp = int(ev.stamp_ns)
            if log_start_ns is None:
                log_start_ns = stamp
            log_end_ns = max(log_end_ns, stamp)
            if isinstance(ev, OdomEvent):
                if base_frame is None:
                    base_frame = ev.child_frame_id or "base_link"
                elif ev.child_frame_id and ev.child_frame_id.lstrip("/") != base_frame.lstrip("/"):
                    # the topic's poses move its child frame: taken as the base's motion, they
                    # localize another frame than the one asked for (--base-frame laser: 17 cm)
                    counters.warn_once("odom_child_not_base", f"odometry topic {ev.topic!r} gives "
                                       f"the motion of {ev.child_frame_id!r}, not of the base frame "
                                       f"{base_frame!r}: it is used as the motion of {base_frame!r} "
                                       f"(expected --base-frame {ev.child_frame_id.lstrip('/')!r}, "
                                       "or none)")
                verdict = odom.push(stamp, ev.pose, ev.topic)
                if verdict == "skip":
                    continue
                if verdict == "reset":
                    # Scans the odometry before the reset had reached, waiting for the rest of
                    # their sweep (de-skew), are used as without de-skew: the reset cut their
                    # sweep (beam_motion finds it uncovered, warned once).
                    before = odom.before_reset
                    while (pending_scans and before is not None and before.last_stamp_ns is not None
                           and pending_scans[0][0].stamp_ns <= before.last_stamp_ns):
                        release(pending_scans.pop(0)[0], before)
                    # the next update restarts from here without motion (as after init)
                    amcl.odom_at_update = None
                # release scans that odometry has now passed
                while pending_scans and odom.passed(pending_scans[0][1]):
                    release(pending_scans.pop(0)[0], odom.history)
            elif isinstance(ev, ScanEvent):
                counters.add("scans")
                if stamp <= last_scan_ns:
                    counters.warn_counted("scan_backwards", f"{{n}} scans on {ev.topic!r} with non-increasing "
                                          "stamps (bursts or time going back) were skipped")
                    continue
                last_scan_ns = stamp
                if counters.counts["scans"] == 1 and (odd := angle_max_problem(ev)) is not None:
                    counters.warn_once("scan_angle_max", odd)
                if laser_range_m is None and math.isfinite(ev.range_max_m):
                    laser_range_m = float(ev.range_max_m)
                max_reading_m = max(max_reading_m, longest_reading(ev))
                pending_scans.append((ev, sweep_end_ns(ev, params)))
                # A scan waits for odometry past its stamp, unless the gap it waits in is already
                # longer than can be bridged (odometry stopped, or a hole beyond tf2's buffer).
                # The next odometry comes after this stamp, so once this scan is out of reach of the
                # last odometry sample, every waiting scan is.
                if odom.beyond_reach(stamp):
                    for _ in pending_scans:
                        odom.skip_unbridgeable()
                    pending_scans.clear()
                elif odom.history.last_stamp_ns is None:
                    # No odometry yet: scans that could never be interpolated are not kept forever.
                    while stamp - pending_scans[0][0].stamp_ns > odom.max_gap_ns:
                        pending_scans.pop(0)
                        counters.add("scans_before_odom")
            elif fusion is not None:
                fusion.on_event(ev)
            if progress is not None:
                now = time.perf_counter()
                if now - last_progress > 0.2:
                    last_progress = now
                    progress(ReplayProgress((stamp - (log_start_ns or stamp)) / 1e9, duration_hint_s,
                                            len(records), now - t_wall0))
        if pending_scans:
            counters.add("scans_after_last_odom", len(pending_scans))
        odom.finish()
        _reader_disorder(reader, roles, stats_before, counters)
        if counters.counts.get("scans", 0) == 0:
            raise LogError(f"scan topic {roles['scan']!r} in {str(config.log_path)!r} has no messages")
        if not records:
            raise LogError(f"no scan of {roles['scan']!r} in {str(config.log_path)!r} could be used "
                           f"({why_no_scan_used(counters.counts, config, params, base_frame)}; counts: "
                           f"{counters.counts})")
        if progress is not None:
            progress(ReplayProgress(duration_hint_s, duration_hint_s, len(records),
                                    time.perf_counter() - t_wall0))
        counters.counts["updates"] = len(records)
        # (before the warnings are counted: it may add one, a fused run that used no tags)
        fusion_stats = fusion.finish() if fusion is not None else {}
        warn_unweighted_scans(counters, roles["scan"], log_start_ns or 0)
        counters.counts.setdefault("warnings", 0)
        counters.counts["warnings"] = len(counters.warnings)
        return ReplayResult(
            config=config, records=records, topics=roles, counters=counters,
            wall_s=time.perf_counter() - t_wall0, log_start_ns=log_start_ns or 0,
            log_end_ns=log_end_ns, laser_range_m=laser_range_m,
            laser_max_reading_m=max_reading_m if math.isfinite(max_reading_m) else None,
            fusion_stats=fusion_stats,
            initial_used=initial_used,
        )
    finally:
        if fusion is not None:
            fusion.close()  # its detect-ahead thread joined before the reader's buffers go
        reader.close()


def _reader_disorder(reader: Any, roles: dict[str, str], before: dict[str, dict[str, int]],
                     counters: Counters) -> None:
    """What the reader met in this pass on the scan and odometry topics: messages out of stamp
    order (sorted within its reorder window) and later than that (dropped), counted and said once."""
    from tagloc_cli.logs.reader import DEFAULT_REORDER_WINDOW_NS

    window = f"{DEFAULT_REORDER_WINDOW_NS / 1e9:g} s"
    for role in ("odom", "scan"):
        topic = roles.get(role)
        if topic is None:
            continue
        for kind, key, what in (("backwards", "out_of_order", f"out of stamp order, sorted within the "
                                 f"reader's reorder window ({window})"),
                                ("late_dropped", "late_dropped", f"later than the reorder window ({window}), "
                                 "dropped")):
            n = getattr(reader.stats, kind).get(topic, 0) - before[kind].get(topic, 0)
            if n > 0:
                counters.counts[f"{role}_{key}"] = n
                counters.warnings.append(f"{role} topic {topic!r}: {n} message(s) {what}")


def _duration_hint(reader: Any) -> float:
    try:
        info = reader.topics[reader.roles["scan"]]
        first, last = info.first_stamp_ns, info.last_stamp_ns
        if first is not None and last is not None:
            return max(0.0, (last - first) / 1e9)
    except (AttributeError, KeyError, TypeError):
        pass
    return 0.0


def _process_scan(scan: Any, amcl: Any, odom: OdomFeed, history: Any, tf: Any, base_frame: str | None,
                  laser_cache: dict[str, tuple[np.ndarray, bool]], counters: Counters, fusion: Any,
                  config: ReplayConfig, start_check: list[np.ndarray]) -> UpdateRecord | None:
    """One scan through the filter, its odometry from ``history`` (the feed's, or the one a
    reset closed). ``start_check``: the start pose the first scan weighed is checked at, taken
    out once checked."""
    odom_pose = odom.at_scan(int(scan.stamp_ns), history)
    if odom_pose is None:
        return None
    assert base_frame is not None
    found = laser_pose(scan, tf, base_frame, laser_cache, counters)
    if found is None:
        return None
    pose_in_base, upside_down = found
    if not has_usable_readings(scan, amcl.params, counters):
        return None
    if not amcl.begin_update(odom_pose):
        counters.add("gated_out")
        return None
    motion = beam_motion(scan, history, odom_pose, odom.max_gap_ns, amcl.params, counters, amcl.laser.rule)
    obs = laser_observation(scan, pose_in_base, upside_down, motion)
    reason = "init" if amcl.odom_at_update is None else "gate"
    if start_check:
        # the filter has not moved yet: its first update weighs this scan around the start pose
        check_start_fit(obs, start_check.pop(), amcl.filter.poses, amcl.map, amcl.params, counters)
    amcl.predict(odom_pose)
    tag_ids: list[int] = []
    if fusion is not None:
        fusion.bind(history, base_frame)
        # Algorithm 1: the tag fixes since the last update enter before the laser weighting, so
        # injected particles are weighed by the laser like every other one.
        tag_ids = fusion.before_laser(amcl, int(scan.stamp_ns), odom_pose)
    weighted = amcl.correct_laser(obs)
    if not weighted:
        counters.add("scans_unweighted")
    counters.streak("scans_unweighted", int(scan.stamp_ns), not weighted)
    weighted = weighted or bool(tag_ids)
    amcl.finish_update(odom_pose, weighted)
    est = amcl.estimate()
    if tag_ids:
        reason = "tag"
    segment = fusion.segment(int(scan.stamp_ns)) if fusion is not None else ""
    return UpdateRecord(
        stamp_ns=int(scan.stamp_ns), pose=np.asarray(est.pose, dtype=np.float64).copy(),
        cov=np.asarray(est.cov, dtype=np.float64).copy(), n_particles=int(est.n_particles),
        n_eff=float(est.n_eff), reason=reason, odom_pose=odom_pose.copy(), tag_ids=tag_ids,
        segment=segment, w_ratio=amcl.filter.w_ratio,
    )

