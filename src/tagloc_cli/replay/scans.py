"""A scan, made ready for the laser model: where the laser sits on the robot (the log's TF at the
scan's stamp), whether its readings are usable, the base's motion during its sweep (de-skew,
:mod:`tagloc_cli.mcl.deskew`) and the LaserObservation the filter weighs.

Each check counts and warns once through :class:`tagloc_cli.diagnostics.Counters`; a scan that
fails one is skipped by the loop. The first scan the filter weighs is also checked against the map
at the start pose (:func:`start_fit`, :func:`check_start_fit`): a start in another frame.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import LogError
from tagloc_cli.mcl.deskew import beam_offsets_ns, sweep_problem
from tagloc_cli.mcl.laser import LaserObservation, range_limits, used_beams

#: An end point within this distance (m) of an occupied cell centre is on a wall, for the start
#: check: the map agreement's measure (evaluation.agreement) with a looser distance, as a start
#: pose is only known to nav2's initial covariance (0.5 m, 15 deg one sigma) while the walls of a
#: right start are seen through a mapping and registration error of a few centimetres.
START_FIT_DIST_M = 0.2
#: Below this share of the first scan's end points within START_FIT_DIST_M of a wall, at the start
#: pose and at every pose of the initial cloud tried, the start is said to fit the map badly (one
#: warning). Measured by benchmarks/start_fit.py on the sample logs, intel, aces and both jarvis
#: logs: 0.86-1.00 at the true starts; the cloud's best 0.39-1.00 for starts in the right frame up
#: to 1 m and 0.5 rad off (0.64-1.00 up to 0.5 m and 0.25 rad); in another frame (jarvis' own
#: /pose_ground_truth) 0.04-0.05 at the pose and 0.07-0.13 over the cloud. 0.3 lies a factor 2 or
#: more from both sides.
START_FIT_MIN_SHARE = 0.3
#: The start check's distance field is on cells at least this large (PERF: _near_map).
START_FIT_CELL_M = 0.05
#: Every this many particles of the initial cloud are tried (PERF: 400 poses of nav2's 2000), each
#: with at most this many of the scan's beams (evenly spaced; 1440 beams: 180).
_CLOUD_STRIDE = 5
_CLOUD_BEAMS = 180


def laser_pose(scan: Any, tf: Any, base_frame: str, cache: dict[str, tuple[np.ndarray, bool]],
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


def has_usable_readings(scan: Any, params: Any, counters: Counters) -> bool:
    """Whether the scan has a reading the laser model can use (``params``: the filter's
    AmclParams, for laser_max_range when the scan's own range_max is not above range_min)."""
    if not scan.range_max_m > scan.range_min_m:
        counters.warn_once("scan_bad_range_max", f"scans on {scan.topic!r} give range_max "
                           f"{scan.range_max_m!r} m, not above range_min {scan.range_min_m!r} m: "
                           f"the readings were kept and laser_max_range "
                           f"({params.laser_max_range:g} m) taken as the maximum")
    range_min_m, range_max_m = range_limits(scan.range_min_m, scan.range_max_m, params)
    r = scan.ranges_m
    # usable: a return short of range_max, or a no-return (+inf); NaN and exact range_max are not.
    # PERF (every scan): r > -inf & r < max is isfinite(r) & r < max (+inf and NaN fail r < max),
    # and the +inf test only runs when no return is short of the maximum
    if not (np.logical_and(r > -np.inf, r < range_max_m).any() or np.isposinf(r).any()):
        counters.warn_once("scan_all_invalid", f"scans on {scan.topic!r} with no usable reading "
                           f"were skipped (the first: {_unusable(r, range_max_m, scan, params)})")
        return False
    # laser_min_range above the scan's own range_min: nav2 takes every reading at or below it as
    # a max-range one, so a minimum above all of them leaves the laser nothing to weigh (checked
    # only then: the scan's own range_min is the driver's, its readings below it are its invalid;
    # a scan of no return at all, every reading +inf or invalid, has none for the minimum to hide)
    if range_min_m > scan.range_min_m and not np.logical_and(r > range_min_m, r < range_max_m).any():
        longest = float(np.max(r, where=r < range_max_m, initial=-np.inf))  # (+inf, NaN fail)
        if not longest > scan.range_min_m:
            return True
        counters.warn_once("scan_below_min_range", f"scans on {scan.topic!r} whose every reading is "
                           f"at or below laser_min_range {params.laser_min_range:g} m (their longest "
                           f"return: {longest:.3g} m): nav2's rule weighs them all as max-range "
                           "readings, so the laser tells the filter nothing; lower laser_min_range")
    return True


def _unusable(r: np.ndarray, range_max_m: float, scan: Any, params: Any) -> str:
    """What a scan's readings were, none usable (NaN, -inf, at or beyond the maximum range)."""
    nan = int(np.isnan(r).sum())
    neg_inf = int(np.isneginf(r).sum())
    beyond = int(r.size - nan - neg_inf)
    where = ("laser_max_range" if params.laser_max_range > 0.0
             and range_max_m == float(params.laser_max_range) else "the scan's range_max")
    parts = [f"{nan} NaN"] + ([f"{neg_inf} -inf"] if neg_inf else []) + [
        f"{beyond} at or beyond the maximum range {range_max_m:g} m, {where}"]
    return f"{r.size} readings: " + ", ".join(parts)


def longest_reading(scan: Any) -> float:
    """The scan's longest valid reading (finite, short of its range_max): what the laser really
    reaches here, for the run's range label (a scanner rated 250 m may see 20 m indoors)."""
    r = scan.ranges_m
    # PERF (every scan): the largest reading short of range_max (+inf and NaN fail the test), in
    # one masked reduction (no mask of both bounds, no copy of the valid readings): above
    # range_min it is the longest valid reading, else no reading is valid. A zero takes the
    # two-sided mask, which keeps its sign as before (-0.0 or 0.0, the first of them).
    # (m stays a numpy scalar for the test against range_min: compared in the readings' dtype, as
    # the mask compares them)
    m = np.maximum.reduce(r, where=r < scan.range_max_m, initial=-math.inf)
    if not m > scan.range_min_m:
        return -math.inf
    if m != 0.0:
        return float(m)
    ok = np.logical_and(r < scan.range_max_m, r > scan.range_min_m)
    return float(r[ok].max())


def laser_observation(scan: Any, pose_in_base: np.ndarray, upside_down: bool,
                      beam_motion: np.ndarray | None = None) -> LaserObservation:
    """The scan as the laser model weighs it, beams turned into base_link's sense of rotation
    (``beam_motion``: :func:`beam_motion`'s, None for a scan taken at once)."""
    # Upside down, the laser frame's x axis still gives the yaw (se3_to_se2) and a beam at angle a
    # points at yaw - a in base_link.
    angles = -scan.angles_rad if upside_down else scan.angles_rad
    return LaserObservation(ranges_m=scan.ranges_m, angles_rad=angles, laser_pose_in_base=pose_in_base,
                            range_min_m=scan.range_min_m, range_max_m=scan.range_max_m,
                            beam_motion=beam_motion)


def deskewable(scan: Any, params: Any) -> bool:
    """Whether the scan is to be de-skewed: de-skew on (``params.deskew_enabled``), a non-zero
    time_increment and more than one beam (its timing is checked next: :func:`beam_motion`)."""
    return bool(params.deskew_enabled) and scan.time_increment_s != 0.0 and scan.ranges_m.size > 1


def sweep_end_ns(scan: Any, params: Any) -> int:
    """The stamp of the scan's last measured beam when it is to be de-skewed (the scan then
    waits for odometry past it), else its stamp."""
    if not deskewable(scan, params) or sweep_problem(scan.ranges_m.size, scan.time_increment_s,
                                                      scan.scan_time_s) is not None:
        return int(scan.stamp_ns)
    return int(scan.stamp_ns) + int(beam_offsets_ns(scan.ranges_m.size, scan.time_increment_s,
                                                    params.scan_stamp_at).max())


def beam_motion(scan: Any, history: Any, odom_pose: np.ndarray, max_gap_ns: int, params: Any,
                counters: Counters, rule: str | None = None) -> np.ndarray | None:
    """For a scan to de-skew (``scan_deskew`` and a non-zero time_increment), the base's pose at
    each beam's time (``stamp + i * time_increment``) in the base frame at the stamp, from the
    odometry ``history`` (:class:`tagloc_cli.replay.odometry.OdomHistory`) interpolated as for
    the scan (``odom_pose``: its pose at the stamp). None (the scan is used as if taken at once)
    for a scan without a time_increment, implausible timing or odometry not covering the sweep,
    each warned once.

    ``rule``: the laser model's subsampling rule (``LikelihoodFieldModel.rule`` and its kin): the
    motion is computed only at the beams :func:`tagloc_cli.mcl.laser.prepare_scan` keeps with
    it, the other rows are NaN (PERF: 60 of the NAV350's 1440 beams by default); the whole sweep
    is still checked, so the verdict is the same. None: at every beam (map agreement uses all)."""
    if not deskewable(scan, params):
        return None
    n = scan.ranges_m.size
    why = sweep_problem(n, scan.time_increment_s, scan.scan_time_s)
    if why is not None:
        counters.warn_once("scan_deskew_implausible", f"scans on {scan.topic!r}: {why}; those scans "
                           "were not de-skewed (used as if every beam was measured at the stamp)")
        return None
    times = int(scan.stamp_ns) + beam_offsets_ns(n, scan.time_increment_s, params.scan_stamp_at)
    # beam times are monotonic in the beam index: increasing forwards, decreasing backwards
    if not history.covers(times if scan.time_increment_s > 0 else times[::-1], max_gap_ns):
        counters.warn_once("scan_deskew_no_odom", f"scans on {scan.topic!r} whose sweep the odometry "
                           "does not cover (a reset or a gap within it) were not de-skewed")
        return None
    counters.add("scans_deskewed")
    ref = np.asarray(odom_pose, dtype=np.float64)
    if rule is None:
        return geo.se2_between(ref, history.poses_at(times, max_gap_ns))  # ref^-1 (+) poses
    kept = used_beams(n, params, rule)
    motion = np.full((n, 3), np.nan)
    motion[kept] = geo.se2_between(ref, history.poses_at(times[kept], max_gap_ns))
    return motion


def _near_map(occ_map: Any) -> tuple[Any, int]:
    """The map the start check measures distances on, and the factor from ``occ_map``'s cells to
    its cells: ``occ_map`` itself when its cells are at least START_FIT_CELL_M, else a coarse copy
    on cells of at least START_FIT_CELL_M (a coarse cell is occupied when any of its map cells
    is; same origin), built once per map (memo). Either map's own distance field
    (OccupancyMap.distance_field_m) then gives the distances.

    PERF: the exact field of a 1 cm map (jarvis' 2051 x 765 cells) costs 55-140 ms, for one scan;
    on 5 cm cells 2-5 ms. A coarse distance is off the map-cell one by at most a coarse cell's
    half diagonal (0.035 m): small against START_FIT_DIST_M and the threshold's margins."""
    from tagloc_cli.maps import FREE, OCCUPIED, OccupancyMap

    f = max(1, int(START_FIT_CELL_M / occ_map.resolution_m + 1e-9))
    if f == 1:
        return occ_map, 1

    def build() -> OccupancyMap:
        occ = occ_map.occupied
        rows, cols = -(-occ.shape[0] // f), -(-occ.shape[1] // f)
        pad = np.zeros((rows * f, cols * f), dtype=bool)
        pad[: occ.shape[0], : occ.shape[1]] = occ
        coarse = pad.reshape(rows, f, cols, f).any(axis=(1, 3))
        return OccupancyMap(np.where(coarse, OCCUPIED, FREE).astype(np.int8),
                            f * float(occ_map.resolution_m), occ_map.origin)

    return occ_map.memo(("start_fit_near_map", START_FIT_CELL_M), build), f


def start_fit(obs: LaserObservation, poses: np.ndarray, occ_map: Any, params: Any,
              beam_step: int = 1) -> tuple[np.ndarray, int]:
    """For each of ``poses`` (K, 3), the share of the scan's usable end points (finite, above
    range_min and short of range_max with the filter's range rules) within
    :data:`START_FIT_DIST_M` of an obstacle (on cells of at least START_FIT_CELL_M:
    :func:`_near_map`; a point off the map is far) when the robot stands there, and their
    count (0: shares NaN). Every ``beam_step``-th beam counts (1: all, not the laser model's
    subsample)."""
    # the map agreement's end points, the one scan placed at every pose (the evaluation package
    # loads its names lazily: this import costs the agreement module alone)
    from tagloc_cli.evaluation.agreement import ScanBatch, end_points

    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    k = poses.shape[0]
    range_min_m, range_max_m = range_limits(obs.range_min_m, obs.range_max_m, params)
    r = np.asarray(obs.ranges_m, dtype=np.float64)[::beam_step]
    batch = ScanBatch(np.broadcast_to(r, (k, r.size)),
                      np.asarray(obs.angles_rad, dtype=np.float64)[::beam_step],
                      np.asarray(obs.laser_pose_in_base, dtype=np.float64).reshape(1, 3),
                      np.full(k, range_min_m), np.full(k, range_max_m))
    pts, valid = end_points(poses, batch)
    near_map, f = _near_map(occ_map)
    # capped beyond START_FIT_DIST_M (a capped cell must not read as near), at the likelihood
    # field's cap when that is larger: on a map used as it is, the filter's own field
    field_m = near_map.distance_field_m(max(2.0 * START_FIT_DIST_M, float(params.laser_likelihood_max_dist)))
    cells = occ_map.world_to_cell(pts)
    inside = occ_map.in_bounds(cells) & valid
    near = np.zeros(inside.shape, dtype=bool)
    near[inside] = field_m[cells[..., 1][inside] // f, cells[..., 0][inside] // f] <= START_FIT_DIST_M
    n = int(valid[0].sum()) if k else 0  # (the same beams at every pose)
    share = near.sum(axis=1) / n if n else np.full(k, np.nan)
    return share, n


def cloud_fit(obs: LaserObservation, cloud: np.ndarray, occ_map: Any, params: Any) -> float:
    """The best :func:`start_fit` share over the initial cloud (``cloud``: its particles; every
    _CLOUD_STRIDE-th of them, each with at most _CLOUD_BEAMS of the scan's beams); 0 when no end
    point is usable."""
    step = max(1, -(-obs.ranges_m.size // _CLOUD_BEAMS))
    return float(np.nanmax(start_fit(obs, cloud[::_CLOUD_STRIDE], occ_map, params, step)[0], initial=0.0))


def check_start_fit(obs: LaserObservation, pose: np.ndarray, cloud: np.ndarray, occ_map: Any,
                    params: Any, counters: Counters) -> None:
    """One warning when the first scan the filter weighs fits the map badly at the start pose
    and at every pose of the initial cloud (``cloud``: its particles; a start a few decimetres
    off is a start, not a wrong frame): a start in another frame than the map's (a ground-truth
    topic of another frame, a pose copied from another map). The run goes on: the user may know
    better (a map missing most of what the laser sees)."""
    at_pose, n = start_fit(obs, pose, occ_map, params)
    if n == 0 or not at_pose[0] < START_FIT_MIN_SHARE:
        return
    best = cloud_fit(obs, cloud, occ_map, params)
    if best >= START_FIT_MIN_SHARE:
        return
    x, y, yaw = (float(v) for v in pose)
    counters.warn_once("start_fits_badly", f"the first scan fits the map badly at the initial pose "
                       f"({x:.3f}, {y:.3f}, {yaw:.3f}): {100 * at_pose[0]:.0f} % of its {n} end "
                       f"points within {START_FIT_DIST_M:g} m of an obstacle (at most "
                       f"{100 * best:.0f} % at the poses of the initial cloud; "
                       f"{100 * START_FIT_MIN_SHARE:.0f} % expected); a start pose in another "
                       "frame? (--initial-pose; else a map or laser that do not match: --map, "
                       "--scan-topic)")


def why_no_scan_used(counts: dict[str, int], config: Any, params: Any, base_frame: str | None) -> str:
    """Why no scan was used, from the loop's skip counts: each cause found with the option or
    input that governs it (the run's warnings are not shown with an error)."""
    why = []
    if counts.get("scan_odom_gap"):
        why.append(f"{counts['scan_odom_gap']} in odometry gaps longer than --odom-max-gap "
                   f"{config.odom_max_gap_s:g} s: raise it if the odometry really pauses that long")
    if counts.get("scan_all_invalid"):
        why.append(f"{counts['scan_all_invalid']} with no usable reading (NaN, or at or beyond the "
                   f"maximum range; laser_max_range {params.laser_max_range:g} m)")
    if counts.get("scan_no_tf"):
        why.append(f"{counts['scan_no_tf']} without TF from the base frame {base_frame!r} to the "
                   "laser frame: check --base-frame and the log's TF")
    outside = counts.get("scans_before_odom", 0) + counts.get("scan_outside_odom", 0)
    if outside or counts.get("scans_after_last_odom"):
        why.append(f"{outside + counts.get('scans_after_last_odom', 0)} outside the odometry's time "
                   "span: check the odometry topic")
    return "; ".join(why) or (f"check the odometry topic and the TF from the base frame "
                              f"{base_frame!r} to the laser frame")


# A laser blackout this long (first to last unweighted update) is worth its own words: nav2's
# filter runs on odometry alone meanwhile (about 0.4 m of travel at a walking pace).
LONG_BLACKOUT_NS = 1_000_000_000


def warn_unweighted_scans(counters: Counters, topic: str, log_start_ns: int) -> None:
    """One warning for the updates whose scan gave the laser model nothing to weigh (no return
    within range: a blackout, an open space beyond range_max), with the longest stretch when long."""
    n = counters.counts.get("scans_unweighted", 0)
    if n == 0:
        return
    msg = (f"{n} scans on {topic!r} had no return within range: the laser weighed nothing at "
           "those updates (the filter moved on odometry alone)")
    best = counters.longest_streak("scans_unweighted")
    if best is not None and best[1] - best[0] > LONG_BLACKOUT_NS:
        msg += (f"; the longest stretch {(best[1] - best[0]) / 1e9:.1f} s, from "
                f"{(best[0] - log_start_ns) / 1e9:.1f} s into the log")
    counters.warnings.append(msg)
