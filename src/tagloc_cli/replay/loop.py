"""Replay a log through the filter: log events in stamp order -> estimates -> a run folder.

The loop, per scan (in header-stamp order):

1. odometry poses are kept in a short history; the scan waits until odometry has passed its
   stamp, then takes the odometry pose interpolated at that stamp (nav2 looks up odom -> base
   at the scan's stamp the same way);
2. the laser's pose in the base frame comes from the log's TF at the scan's stamp;
3. the filter's gate (update_min_d / update_min_a) decides whether this scan updates;
4. when it does: predict with the odometry increment, weight by the laser (and in fused mode
   by / with tag fixes: :mod:`tagloc_cli.fusion`), resample, estimate.

Nothing here prints: progress goes through ``progress(ReplayProgress)``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli import __version__
from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError, ParamError
from tagloc_cli.io_utils import atomic_path
from tagloc_cli.maps import OccupancyMap, load_map
from tagloc_cli.mcl.laser import range_limits
from tagloc_cli.replay.odometry import OdomHistory
from tagloc_cli.trajectory import format_tum

# Odometry holes longer than this are not interpolated across (the scan is skipped).
MAX_ODOM_GAP_NS = 500_000_000
# A jump of odometry between two consecutive messages beyond these is a reset, not motion.
ODOM_JUMP_M = 1.0
ODOM_JUMP_RAD = 1.0


@dataclass
class InitialPose:
    """How the filter starts: a pose with covariance, the first ground-truth pose, or global."""

    kind: str = "pose"  # "pose" | "gt" | "global"
    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # None: the filter parameters' initial_cov_xx / _yy / _aa (nav2: 0.25, 0.25, (pi/12)^2)
    cov_diag: tuple[float, float, float] | None = None

    @classmethod
    def from_nav2(cls, value: Any, cov_diag: tuple[float, float, float] | None = None) -> InitialPose:
        """nav2's ``initial_pose: {x, y, z, yaw}`` (or a 3-list) from a parameters file."""
        if isinstance(value, dict):
            try:
                vals = [float(value.get("x", 0.0)), float(value.get("y", 0.0)), float(value.get("yaw", 0.0))]
            except (TypeError, ValueError):
                raise ParamError(f"initial_pose: expected numbers x, y, yaw, got {value!r}") from None
        else:
            return cls.parse(",".join(str(v) for v in value), cov_diag)
        return cls("pose", np.array(vals), cov_diag)

    @classmethod
    def parse(cls, text: str | None, cov_diag: tuple[float, float, float] | None = None) -> InitialPose:
        cov = cov_diag
        if text is None or text == "gt":
            return cls("gt", np.zeros(3), cov)
        if text == "global":
            return cls("global", np.zeros(3), cov)
        parts = text.split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            vals = []
        if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
            raise ParamError(f"--initial-pose: expected 'x,y,yaw', 'gt' or 'global', got {text!r}")
        return cls("pose", np.array(vals), cov)


@dataclass
class ReplayProgress:
    log_time_s: float
    log_duration_s: float
    updates: int
    wall_s: float


@dataclass
class ReplayConfig:
    log_path: Path
    map_path: Path
    mode: str = "amcl"  # "amcl" | "fused"
    params: dict[str, Any] = field(default_factory=dict)  # filter parameters (nav2 names)
    fusion: dict[str, Any] = field(default_factory=dict)  # tag fusion parameters
    tags_path: Path | None = None
    seed: int = 0
    initial: InitialPose = field(default_factory=InitialPose)
    topics: dict[str, str] = field(default_factory=dict)
    camera_info_path: Path | None = None
    camera_frame: str | None = None
    base_frame: str | None = None  # default: the odometry's child frame
    odom_frame: str = "odom"  # odometry from TF odom_frame -> base when the log has no odom topic
    mcap_out: bool = False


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
    particles: np.ndarray | None = None  # kept only when an MCAP is written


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


ProgressFn = Callable[[ReplayProgress], None]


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


def run_replay(config: ReplayConfig, progress: ProgressFn | None = None) -> ReplayResult:
    """Replay ``config.log_path`` through the filter and return every update's estimate."""
    from tagloc_cli.logs import OdomEvent, ScanEvent, open_log
    from tagloc_cli.logs.tf_odometry import odometry_events, resolve_odometry
    from tagloc_cli.mcl import Amcl, AmclParams, LaserObservation

    t_wall0 = time.perf_counter()
    if config.mode not in ("amcl", "fused"):
        raise ParamError(f"--mode: expected 'amcl' or 'fused', got {config.mode!r}")
    params = AmclParams.from_mapping(config.params)
    occ_map: OccupancyMap = load_map(config.map_path)
    rng = np.random.default_rng(config.seed)
    counters = Counters()

    reader = open_log(config.log_path, topics=config.topics or None)
    try:
        roles = dict(reader.roles)
        if "scan" not in roles:
            raise LogError(f"log {str(config.log_path)!r} has no scan topic (sensor_msgs/LaserScan); "
                           f"topics: {sorted(reader.topics)}; choose one with --scan-topic")
        tf = reader.tf_buffer()
        # As nav2's AMCL does when there is no odom topic: odometry from TF odom_frame -> base.
        tf_odom = resolve_odometry(reader, config.odom_frame, config.base_frame)
        if tf_odom is not None:
            roles["odom"] = roles.get("tf", "/tf")
            roles["odom_from_tf"] = tf_odom.describe()

        fusion = None
        if config.mode == "fused":
            from tagloc_cli.fusion import TagFusion

            fusion = TagFusion.from_config(config, reader, tf, occ_map, counters)

        # Initialise at the first scan's stamp.
        first_scan_ns = _first_stamp(reader, "scan")
        if first_scan_ns is None:
            raise LogError(f"scan topic {roles['scan']!r} in {str(config.log_path)!r} has no messages")
        amcl = Amcl(params, occ_map, rng)
        if config.initial.kind == "global":
            amcl.initialize_global()
        else:
            mean = (_first_ground_truth(reader, first_scan_ns) if config.initial.kind == "gt"
                    else config.initial.pose)
            amcl.initialize_gaussian(
                mean, None if config.initial.cov_diag is None else np.diag(config.initial.cov_diag))

        records: list[UpdateRecord] = []
        odom = OdomHistory()
        pending_scans: list[Any] = []
        base_frame = config.base_frame
        laser_pose_cache: dict[str, tuple[np.ndarray, bool]] = {}
        last_odom_pose: np.ndarray | None = None
        last_scan_ns = -1
        laser_range_m: float | None = None
        log_start_ns: int | None = None
        log_end_ns = 0
        # total duration for progress: cheap estimate from topic infos when present
        duration_hint_s = _duration_hint(reader)
        last_progress = 0.0

        want = {"scan", "odom"} | (fusion.roles() if fusion is not None else set())
        for ev in odometry_events(reader, want, tf_odom):
            stamp = int(ev.stamp_ns)
            if log_start_ns is None:
                log_start_ns = stamp
            log_end_ns = max(log_end_ns, stamp)
            if isinstance(ev, OdomEvent):
                if base_frame is None:
                    base_frame = ev.child_frame_id or "base_link"
                pose = np.asarray(ev.pose, dtype=np.float64)
                if not np.all(np.isfinite(pose)):
                    # A driver's NaN (e.g. an uninitialised quaternion) would poison every particle.
                    counters.warn_once("odom_not_finite", f"odometry on {ev.topic!r} with NaN/inf poses "
                                       "was skipped")
                    continue
                if last_odom_pose is not None:
                    if odom.last_stamp_ns is not None and stamp < odom.last_stamp_ns:
                        counters.warn_once("odom_backwards", f"odometry on {ev.topic!r} went back in "
                                           "time; those messages were skipped")
                        continue
                    d = pose - last_odom_pose
                    if math.hypot(d[0], d[1]) > ODOM_JUMP_M or abs(geo.wrap_angle(d[2])) > ODOM_JUMP_RAD:
                        counters.warn_once("odom_jump", f"odometry on {ev.topic!r} jumped by "
                                           f"{math.hypot(d[0], d[1]):.2f} m at t={stamp / 1e9:.3f} s; "
                                           "treated as a reset (no motion applied)")
                        # the next update restarts from here without motion (as after init)
                        amcl.odom_at_update = None
                        odom.reset()
                last_odom_pose = pose
                odom.push(stamp, pose)
                # release scans that odometry has now passed
                while pending_scans and odom.last_stamp_ns is not None and \
                        pending_scans[0].stamp_ns <= odom.last_stamp_ns:
                    scan = pending_scans.pop(0)
                    rec = _process_scan(scan, amcl, odom, tf, base_frame, laser_pose_cache,
                                        counters, fusion, LaserObservation, config)
                    if rec is not None:
                        records.append(rec)
            elif isinstance(ev, ScanEvent):
                counters.add("scans")
                if stamp <= last_scan_ns:
                    counters.warn_once("scan_backwards", f"scans on {ev.topic!r} with non-increasing "
                                       "stamps (bursts or time going back) were skipped")
                    continue
                last_scan_ns = stamp
                if laser_range_m is None and math.isfinite(ev.range_max_m):
                    laser_range_m = float(ev.range_max_m)
                pending_scans.append(ev)
                if len(pending_scans) > 200:
                    # odometry stopped: do not keep scans forever
                    pending_scans.pop(0)
                    counters.warn_once("scan_no_odom", "scans without odometry after them were "
                                       "skipped")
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
        if counters.counts.get("scans", 0) == 0:
            raise LogError(f"scan topic {roles['scan']!r} in {str(config.log_path)!r} has no messages")
        if not records:
            raise LogError(f"no scan of {roles['scan']!r} in {str(config.log_path)!r} could be used "
                           f"(counts: {counters.counts}); check the odometry topic and the TF from "
                           "the base frame to the laser frame")
        if progress is not None:
            progress(ReplayProgress(duration_hint_s, duration_hint_s, len(records),
                                    time.perf_counter() - t_wall0))
        counters.counts["updates"] = len(records)
        counters.counts.setdefault("warnings", 0)
        counters.counts["warnings"] = len(counters.warnings)
        return ReplayResult(
            config=config, records=records, topics=roles, counters=counters,
            wall_s=time.perf_counter() - t_wall0, log_start_ns=log_start_ns or 0,
            log_end_ns=log_end_ns, laser_range_m=laser_range_m,
            fusion_stats=fusion.stats() if fusion is not None else {},
        )
    finally:
        reader.close()


def _duration_hint(reader: Any) -> float:
    try:
        info = reader.topics[reader.roles["scan"]]
        first, last = info.first_stamp_ns, info.last_stamp_ns
        if first is not None and last is not None:
            return max(0.0, (last - first) / 1e9)
    except (AttributeError, KeyError, TypeError):
        pass
    return 0.0


def _laser_pose(scan: Any, tf: Any, base_frame: str, cache: dict[str, tuple[np.ndarray, bool]],
                counters: Counters) -> tuple[np.ndarray, bool] | None:
    """The laser's planar pose in base_link and whether it is mounted upside down (its z axis
    points down: beam angles then turn the other way in base_link, as nav2 finds by turning
    angle_min and angle_increment through the TF)."""
    if scan.frame_id in cache:
        return cache[scan.frame_id]
    from tagloc_cli.logs.tf import TfError

    try:
        T = tf.lookup(base_frame, scan.frame_id, int(scan.stamp_ns))
    except TfError as exc:
        if counters.counts.get("scan_no_tf", 0) == 0 and not tf.frames():
            raise LogError(f"no TF in the log: the laser frame {scan.frame_id!r} cannot be placed "
                           f"in {base_frame!r}") from None
        counters.warn_once("scan_no_tf", f"no TF from {base_frame!r} to the laser frame "
                           f"{scan.frame_id!r} at some scans ({exc}); those scans were skipped")
        return None
    found = (geo.se3_to_se2(T), bool(T[2, 2] < 0.0))
    if tf.is_static_chain(base_frame, scan.frame_id):
        cache[scan.frame_id] = found
    return found


def _process_scan(scan: Any, amcl: Any, odom: OdomHistory, tf: Any, base_frame: str | None,
                  laser_cache: dict[str, tuple[np.ndarray, bool]], counters: Counters, fusion: Any,
                  laser_obs_cls: Any, config: ReplayConfig) -> UpdateRecord | None:
    odom_pose = odom.at(int(scan.stamp_ns), MAX_ODOM_GAP_NS)
    if odom_pose is None:
        counters.warn_once("scan_odom_gap", "scans falling in a gap of the odometry were skipped")
        return None
    assert base_frame is not None
    found = _laser_pose(scan, tf, base_frame, laser_cache, counters)
    if found is None:
        return None
    laser_pose, upside_down = found
    if not scan.range_max_m > scan.range_min_m:
        counters.warn_once("scan_bad_range_max", f"scans on {scan.topic!r} give range_max "
                           f"{scan.range_max_m!r} m, not above range_min {scan.range_min_m!r} m: "
                           f"the readings were kept and laser_max_range "
                           f"({amcl.params.laser_max_range:g} m) taken as the maximum")
    _, range_max_m = range_limits(scan.range_min_m, scan.range_max_m, amcl.params)
    r = scan.ranges_m
    # usable: a return short of range_max, or a no-return (+inf); NaN and exact range_max are not
    if not np.any(np.isposinf(r) | (np.isfinite(r) & (r < range_max_m))):
        counters.warn_once("scan_all_invalid", "scans whose ranges were all invalid (NaN) were "
                           "skipped")
        return None
    if not amcl.begin_update(odom_pose):
        counters.add("gated_out")
        return None
    # Upside down, the laser frame's x axis still gives the yaw (se3_to_se2) and a beam at angle a
    # points at yaw - a in base_link.
    angles = -scan.angles_rad if upside_down else scan.angles_rad
    obs = laser_obs_cls(ranges_m=scan.ranges_m, angles_rad=angles, laser_pose_in_base=laser_pose,
                        range_min_m=scan.range_min_m, range_max_m=scan.range_max_m)
    reason = "init" if amcl.odom_at_update is None else "gate"
    amcl.predict(odom_pose)
    tag_ids: list[int] = []
    if fusion is not None:
        fusion.bind(odom, base_frame)
        # Algorithm 1: the tag fixes since the last update enter before the laser weighting, so
        # injected particles are weighed by the laser like every other one.
        tag_ids = fusion.before_laser(amcl, int(scan.stamp_ns), odom_pose)
    weighted = amcl.correct_laser(obs)
    if not weighted:
        counters.add("scans_unweighted")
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
        segment=segment,
        particles=amcl.filter.poses.copy() if config.mcap_out else None,
    )


# ---------------------------------------------------------------------- outputs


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
        "fusion": cfg.fusion if cfg.mode == "fused" else None,
        "seed": cfg.seed,
        "initial_pose": {"kind": cfg.initial.kind, "pose": [float(v) for v in cfg.initial.pose],
                         "cov_diag": None if cfg.initial.cov_diag is None else list(cfg.initial.cov_diag)},
        "laser_range_m": result.laser_range_m,
        "wall_s": round(result.wall_s, 4),
        "log_duration_s": round(result.log_duration_s, 4),
        "realtime_factor": round(result.realtime_factor, 2),
        "counts": dict(sorted(result.counters.counts.items())),
        "warnings": list(result.counters.warnings),
        "fusion_stats": result.fusion_stats,
    }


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
            from tagloc_cli.replay.outputs import write_run_mcap

            write_run_mcap(result, tmp / "run.mcap")
