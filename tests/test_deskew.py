"""Scan de-skew (issue 13): a robot turning during a laser's sweep, its beams moved to the stamp.

The tiny logs are a robot turning on the spot in a 4 m x 3 m room, its 360-degree laser taking
0.1 s per sweep (beam i at stamp + i * time_increment): without de-skew the end points are
smeared by the turn and the filter's heading is pulled half a sweep's rotation ahead.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from logbuild import room_ranges
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import ParamError
from tagloc_cli.geometry import se2_between
from tagloc_cli.logs import LogWriter, build, open_log
from tagloc_cli.logs.events import AngleCache, scan_event
from tagloc_cli.maps import OccupancyMap, save_map
from tagloc_cli.mcl import AmclParams
from tagloc_cli.mcl.deskew import beam_offsets_ns, deskew_beams, sweep_problem
from tagloc_cli.mcl.laser import LaserObservation, LikelihoodFieldModel, prepare_scan
from tagloc_cli.mcl.laser_beam import BeamModel
from tagloc_cli.mcl.laser_tempered import BeamTemperedModel
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.replay.odometry import OdomHistory
from tagloc_cli.replay.scans import beam_motion, sweep_end_ns
from tagloc_cli.trajectory.interpolation import interpolate_planar

T0 = 1_700_000_000_000_000_000
S = 1_000_000_000
OMEGA = 1.5  # rad/s, turning on the spot
SWEEP_S = 0.1
N_BEAMS = 360
LASER = np.array([0.1, 0.0, 0.0])  # 10 cm ahead of the base
START = np.array([1.3, 1.1, 0.2])




def _room() -> OccupancyMap:
    g = np.zeros((60, 80), np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    return OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0]))


def _pose_at(t_s: np.ndarray) -> np.ndarray:
    """The turning robot's base pose at ``t_s`` (s after T0)."""
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    return np.column_stack([np.full_like(t, START[0]), np.full_like(t, START[1]), START[2] + OMEGA * t])


def _skewed_ranges(t_s: float, angles: np.ndarray, time_increment_s: float) -> np.ndarray:
    """What the laser really measures: beam i from the laser's pose at t + i * time_increment."""
    base = _pose_at(t_s + np.arange(angles.size) * time_increment_s)
    lx = base[:, 0] + np.cos(base[:, 2]) * LASER[0]
    ly = base[:, 1] + np.sin(base[:, 2]) * LASER[0]
    out = np.empty(angles.size)
    for i in range(angles.size):  # each beam from its own origin
        out[i] = room_ranges(lx[i], ly[i], base[i, 2], angles[i:i + 1])[0]
    return out


def _scan_log(path: Path, time_increment_s: float, scan_time_s: float, n_scans: int = 40,
              first_beam_s: float = 0.0, fmt: str = "ros1", odom_jump_ns: int | None = None) -> Path:
    """Beam i of each scan measured at its stamp + first_beam_s + i * time_increment_s; the
    odometry jumps 5 m (a reset) from ``odom_jump_ns`` on."""
    angles = np.arange(N_BEAMS) * (2 * math.pi / N_BEAMS)
    with LogWriter(path, fmt) as w:
        s = w.store
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0.1, 0, 0.2),
                                                        (0.0, 0.0, 0.0, 1.0))]))
        # odometry at 50 Hz, exact (odom frame == map frame), from before the first scan's sweep
        # to after the last one's (a negative time_increment measures before the stamp)
        for k in range(-10, n_scans * 5 + 15):
            t = T0 + k * 20_000_000
            pose = _pose_at((t - T0) / S)[0] + (5.0 if odom_jump_ns is not None and t >= odom_jump_ns else 0.0)
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", tuple(pose)))
        for i in range(n_scans):
            t = T0 + i * 100_000_000
            r = _skewed_ranges((t - T0) / S + first_beam_s, angles, time_increment_s)
            w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 2 * math.pi / N_BEAMS, r, 0.05, 8.0,
                                                 scan_time_s=scan_time_s, time_increment_s=time_increment_s))
    return path


def _replay(tmp_path: Path, log: Path, **params: object) -> object:
    map_yaml = tmp_path / "room.yaml"
    if not map_yaml.exists():
        save_map(_room(), map_yaml)
    p = {"max_particles": 400, "min_particles": 100, "update_min_a": 0.1, **params}
    cfg = ReplayConfig(log, map_yaml, params=p, seed=2,
                       initial=InitialPose("pose", START.copy(), cov_diag=(0.01, 0.01, 0.01)))
    return run_replay(cfg)


def _yaw_bias(result: object) -> float:
    """Mean signed heading error of the estimates (after the first five updates)."""
    stamps = result.stamps_ns()  # type: ignore[attr-defined]
    truth = _pose_at((stamps - T0) / S)
    err = np.angle(np.exp(1j * (result.poses()[:, 2] - truth[:, 2])))  # type: ignore[attr-defined]
    return float(err[5:].mean())


# ------------------------------------------------------------------------------ the models


def _observation(t_s: float, deskew: bool) -> LaserObservation:
    angles = np.arange(N_BEAMS) * (2 * math.pi / N_BEAMS)
    ti = SWEEP_S / N_BEAMS
    r = _skewed_ranges(t_s, angles, ti)
    motion = None
    if deskew:
        motion = se2_between(_pose_at(t_s)[0], _pose_at(t_s + beam_offsets_ns(N_BEAMS, ti) / S))
    return LaserObservation(r, angles, LASER, 0.05, 8.0, beam_motion=motion)


@pytest.mark.parametrize("model", ["likelihood_field", "beam", "beam_tempered"])
def test_a_skewed_scan_is_scored_right_only_when_deskewed(model: str) -> None:
    params = AmclParams.from_mapping({"laser_model_type": model, "max_beams": 60})
    cls = {"likelihood_field": LikelihoodFieldModel, "beam": BeamModel, "beam_tempered": BeamTemperedModel}
    m = cls[model](params, _room())
    truth = _pose_at(0.4)[0]
    dyaw = np.linspace(-0.15, 0.15, 61)  # 5 mrad steps
    poses = np.tile(truth, (dyaw.size, 1))
    poses[:, 2] += dyaw
    best = {}
    for deskew in (False, True):
        ll = m.log_likelihood(poses, _observation(0.4, deskew))
        assert ll is not None
        best[deskew] = dyaw[int(np.argmax(ll))]
    # the turn during the sweep (0.15 rad) pulls the heading about half of it ahead...
    assert best[False] > 0.04
    # ...and the de-skewed scan is best at the true heading
    assert abs(best[True]) <= 0.011


def test_deskew_moves_end_points_to_where_the_beams_really_ended() -> None:
    obs = _observation(0.4, True)
    params = AmclParams.from_mapping({"max_beams": N_BEAMS})
    prep = prepare_scan(obs, params)
    truth = _pose_at(0.4)[0]
    c, s = math.cos(truth[2]), math.sin(truth[2])
    ox = truth[0] + c * prep.offset_xy[0] - s * prep.offset_xy[1]
    oy = truth[1] + s * prep.offset_xy[0] + c * prep.offset_xy[1]
    ex = ox + prep.ranges_m * np.cos(truth[2] + prep.bearings_rad)
    ey = oy + prep.ranges_m * np.sin(truth[2] + prep.bearings_rad)
    # every end point on a wall of the room (inner faces x = 0.05 / 3.95, y = 0.05 / 2.95)
    d = np.minimum.reduce([np.abs(ex - 0.05), np.abs(ex - 3.95), np.abs(ey - 0.05), np.abs(ey - 2.95)])
    assert d.max() < 1e-6  # (beam times are whole nanoseconds)
    plain = prepare_scan(_observation(0.4, False), params)
    ex = ox + plain.ranges_m * np.cos(truth[2] + plain.bearings_rad)
    ey = oy + plain.ranges_m * np.sin(truth[2] + plain.bearings_rad)
    d = np.minimum.reduce([np.abs(ex - 0.05), np.abs(ex - 3.95), np.abs(ey - 0.05), np.abs(ey - 2.95)])
    assert d.max() > 0.1


def test_deskew_keeps_max_range_and_invalid_readings_what_they_are() -> None:
    r = np.array([1.0, 8.0, np.nan, np.inf, 7.9999])
    angles = np.zeros(5)
    motion = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [-0.5, 0.0, 0.0]])
    out_r, out_b = deskew_beams(r, angles, motion, np.zeros(3), 8.0)
    assert out_r[1] == 8.0 and np.isnan(out_r[2]) and out_r[3] == np.inf  # no end point: reading kept
    assert np.allclose(out_b[:4], 0.1)  # ... and turned by the beam's rotation
    assert out_r[0] == pytest.approx(1.0) and out_b[0] == pytest.approx(0.1)
    assert out_r[4] < 8.0  # a return moved beyond range_max stays a return


def test_beam_times_follow_what_the_stamp_means() -> None:
    assert beam_offsets_ns(5, 0.01).tolist() == [0, 10_000_000, 20_000_000, 30_000_000, 40_000_000]
    assert beam_offsets_ns(5, -0.01).tolist() == [0, -10_000_000, -20_000_000, -30_000_000, -40_000_000]
    assert beam_offsets_ns(5, 0.01, "mid_sweep").tolist() == [-20_000_000, -10_000_000, 0, 10_000_000, 20_000_000]
    assert beam_offsets_ns(5, 0.01, "last_beam").tolist() == [-40_000_000, -30_000_000, -20_000_000, -10_000_000, 0]
    with pytest.raises(ParamError, match="scan_stamp_at"):
        AmclParams.from_mapping({"scan_stamp_at": "middle"})


def test_sweep_timing_checks() -> None:
    assert sweep_problem(1440, 8.686588e-05, 0.125) is None  # the NAV350
    assert sweep_problem(681, -9.765625e-05, 0.1) is None  # reversed sweep: same length
    assert "longer than 1 s" in str(sweep_problem(1000, 0.002, 0.0))
    assert "scan period" in str(sweep_problem(360, 0.001, 0.1))
    assert "not finite" in str(sweep_problem(360, math.nan, 0.1))


def test_history_poses_at_equals_at_and_refuses_what_it_cannot_cover() -> None:
    h = OdomHistory(max_gap_ns=S)
    for k, (x, yaw) in enumerate([(0.0, 3.0), (0.1, -3.1), (0.3, -3.0), (0.35, -2.9)]):
        h.push(T0 + k * 40_000_000 + (2 * S if k == 3 else 0), (x, 0.5 * x, yaw))
    q = np.array([T0, T0 + 10_000_000, T0 + 40_000_000, T0 + 55_000_000, T0 + 79_000_000], dtype=np.int64)
    got = h.poses_at(q)
    assert got is not None
    want = np.array([h.at(int(t)) for t in q])
    # the same bits as at() (on a sample: that sample's pose), yaw across +-pi on the short arc too
    assert got.tobytes() == want.tobytes()
    st = np.array([T0 + k * 40_000_000 for k in range(3)] + [T0 + 120_000_000 + 2 * S], dtype=np.int64)
    valid, ref = interpolate_planar(st, np.array(h._poses), q, S)
    assert valid.all() and got.tobytes() == ref.tobytes()  # the evaluation's rule, the same bits
    assert h.poses_at(np.array([T0 - 1], dtype=np.int64)) is None  # before the history
    assert h.poses_at(np.array([T0 + 100_000_000], dtype=np.int64)) is None  # in a 2 s gap > 1 s


def test_beam_motion_warns_once_for_implausible_timing() -> None:
    h = OdomHistory()
    for k in range(20):
        h.push(T0 + k * 20_000_000, (0.0, 0.0, 0.02 * k))

    class Scan:
        topic, stamp_ns, ranges_m, scan_time_s = "/scan", T0, np.ones(360), 0.1
        time_increment_s = 0.01  # 3.6 s per sweep

    counters = Counters()
    params = AmclParams()
    for _ in range(3):
        assert beam_motion(Scan, h, np.zeros(3), S, params, counters) is None
    assert counters.counts["scan_deskew_implausible"] == 3 and len(counters.warnings) == 1
    assert "3.59 s sweep" in counters.warnings[0] and "'/scan'" in counters.warnings[0]
    Scan.time_increment_s = 0.1 / 360
    motion = beam_motion(Scan, h, np.zeros(3), S, params, counters)
    assert motion is not None and motion[-1, 2] == pytest.approx(0.1 * 359 / 360)
    assert beam_motion(Scan, h, np.zeros(3), S, AmclParams(scan_deskew=False), counters) is None


@pytest.mark.parametrize("time_increment_s", [1e-4, -1e-4])
def test_beam_motion_at_the_used_beams_only_gives_their_bits_and_the_same_verdict(time_increment_s: float) -> None:
    """With the model's subsampling rule the motion is computed at the beams prepare_scan keeps
    (the others NaN), bit for bit as over all beams; a gap the used beams miss still refuses."""
    class Scan:
        topic, stamp_ns, ranges_m, scan_time_s = "/scan", T0, np.ones(100), 0.01
    Scan.time_increment_s = time_increment_s
    params = AmclParams.from_mapping({"max_beams": 3})  # beams 0, 49 and 98 of 100
    h = OdomHistory()
    for k in range(-30, 30):  # 0.5 ms odometry, turning and driving
        h.push(T0 + k * 500_000, (0.01 * k, 0.002 * k, 3.1 + 0.03 * k))
    ref = h.at(T0)
    counters = Counters()
    every = beam_motion(Scan, h, ref, S, params, counters)
    used = beam_motion(Scan, h, ref, S, params, counters, "floor")
    assert every is not None and used is not None
    kept = np.array([0, 49, 98])
    assert used[kept].tobytes() == every[kept].tobytes()
    assert np.isnan(np.delete(used, kept, axis=0)).all()
    obs = [LaserObservation(np.full(100, 2.0), np.linspace(0, 1, 100), LASER, 0.05, 8.0, beam_motion=m)
           for m in (every, used)]
    a, b = (prepare_scan(o, params) for o in obs)
    assert a.ranges_m.tobytes() == b.ranges_m.tobytes() and a.bearings_rad.tobytes() == b.bearings_rad.tobytes()
    # a 2 ms hole in the odometry over beams 21..39 (none of them used), with a 1 ms gap limit
    sign = 1 if time_increment_s > 0 else -1
    g = OdomHistory()
    for k in range(-30, 30):
        if not 4 < sign * k < 8:
            g.push(T0 + k * 500_000, (0.01 * k, 0.0, 0.0))
    assert beam_motion(Scan, g, ref, 1_000_000, params, counters) is None
    assert beam_motion(Scan, g, ref, 1_000_000, params, counters, "floor") is None
    assert counters.counts["scan_deskew_no_odom"] == 2
    assert beam_motion(Scan, g, ref, 2_000_000, params, counters, "floor") is not None  # bridged


# ------------------------------------------------------------------------------ the replay


@pytest.mark.parametrize(("fmt", "name"), [("ros1", "t.bag"), ("ros2-mcap", "t"), ("ros2-sqlite3", "t")])
def test_reader_gives_the_scans_timing(tmp_path: Path, fmt: str, name: str) -> None:
    """Both byte layouts (ROS1, CDR), by the fast parser and by the general deserializer."""
    log = _scan_log(tmp_path / name, -SWEEP_S / N_BEAMS, 0.1, n_scans=2, fmt=fmt)
    with open_log(log) as reader:
        scans = [e for e in reader.events(roles={"scan"})]
        msg = next(m for t, _, m in reader.messages(["/scan"]) if t == "/scan")
    assert scans[0].time_increment_s == pytest.approx(-SWEEP_S / N_BEAMS, rel=1e-6)
    assert scans[0].scan_time_s == pytest.approx(0.1, rel=1e-6)
    slow = scan_event(msg, "/scan", scans[0].stamp_ns, AngleCache())
    assert (slow.time_increment_s, slow.scan_time_s) == (scans[0].time_increment_s, scans[0].scan_time_s)


@pytest.mark.parametrize(("sign", "stamp_at"), [(1.0, "first_beam"), (-1.0, "first_beam"), (1.0, "last_beam")])
def test_replay_of_a_turning_robot_is_right_with_deskew(tmp_path: Path, sign: float, stamp_at: str) -> None:
    """A sweep forwards (beam i after the stamp), backwards (a negative time_increment), or
    stamped at its end (scan_stamp_at: last_beam)."""
    ti = sign * SWEEP_S / N_BEAMS
    first = -(N_BEAMS - 1) * ti if stamp_at == "last_beam" else 0.0
    log = _scan_log(tmp_path / "turn.bag", ti, 0.1, first_beam_s=first)
    on = _replay(tmp_path, log, scan_stamp_at=stamp_at)
    off = _replay(tmp_path, log, scan_deskew=False)
    if stamp_at == "last_beam":  # the whole sweep before the stamp: the heading lags half a sweep
        sign = -1.0
    assert on.counters.counts["scans_deskewed"] == len(on.records)  # type: ignore[attr-defined]
    assert "scans_deskewed" not in off.counters.counts  # type: ignore[attr-defined]
    # without: the heading runs half a sweep's turn (0.075 rad) ahead (behind, sweeping backwards)
    assert sign * _yaw_bias(off) > 0.04
    assert abs(_yaw_bias(on)) < 0.015


def test_no_time_increment_or_implausible_timing_replays_as_before(tmp_path: Path) -> None:
    still = _scan_log(tmp_path / "still.bag", 0.0, 0.0, n_scans=15)
    a, b = _replay(tmp_path, still), _replay(tmp_path, still, scan_deskew=False)
    assert np.array_equal(a.poses(), b.poses()) and np.array_equal(a.stamps_ns(), b.stamps_ns())
    assert a.counters.counts == b.counters.counts
    bad = _scan_log(tmp_path / "bad.bag", 0.01, 0.1, n_scans=15)  # a 3.6 s sweep at 10 Hz
    c, d = _replay(tmp_path, bad), _replay(tmp_path, bad, scan_deskew=False)
    assert np.array_equal(c.poses(), d.poses())
    assert sum("not de-skewed" in w for w in c.counters.warnings) == 1  # type: ignore[attr-defined]


def test_auto_deskews_tagloc_models_but_not_a_named_nav2_model(tmp_path: Path) -> None:
    """scan_deskew "auto": on with tagloc's default model, off with nav2's beam model (nav2 has no
    de-skew, so a parameters file naming its model gets nav2's treatment); "true" forces it."""
    log = _scan_log(tmp_path / "turn.bag", SWEEP_S / N_BEAMS, 0.1)
    default = _replay(tmp_path, log)
    nav2_beam = _replay(tmp_path, log, laser_model_type="beam")
    forced = _replay(tmp_path, log, laser_model_type="beam", scan_deskew=True)
    assert default.counters.counts["scans_deskewed"] == len(default.records)  # type: ignore[attr-defined]
    assert "scans_deskewed" not in nav2_beam.counters.counts  # type: ignore[attr-defined]
    assert forced.counters.counts["scans_deskewed"] == len(forced.records)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("value", "model", "want"), [
    ("auto", "beam_tempered", True), ("auto", "likelihood_field_tempered", True),
    ("auto", "beam", False), ("auto", "likelihood_field", False), ("auto", "likelihood_field_prob", False),
    (True, "beam", True), ("false", "beam_tempered", False), ("TRUE", "likelihood_field", True)])
def test_scan_deskew_resolves_auto_true_and_false(value: object, model: str, want: bool) -> None:
    params = AmclParams.from_mapping({"scan_deskew": value, "laser_model_type": model})
    assert params.deskew_enabled is want


def test_scan_deskew_refuses_other_values() -> None:
    with pytest.raises(ParamError, match="'scan_deskew' = 'sometimes'; expected auto, true or false"):
        AmclParams.from_mapping({"scan_deskew": "sometimes"})


def test_a_scan_whose_sweep_an_odometry_reset_cuts_is_used_without_deskew(tmp_path: Path) -> None:
    """The odometry resets 40 ms into scan 5's 100 ms sweep: the scan is used as without de-skew
    (warned once), not dropped, and the scans after it are de-skewed again."""
    jump = T0 + 5 * 100_000_000 + 40_000_000
    log = _scan_log(tmp_path / "reset.bag", SWEEP_S / N_BEAMS, 0.1, n_scans=10, odom_jump_ns=jump)
    on = _replay(tmp_path, log, update_min_a=0.0, update_min_d=0.0)
    off = _replay(tmp_path, log, update_min_a=0.0, update_min_d=0.0, scan_deskew=False)
    stamps = on.stamps_ns()  # type: ignore[attr-defined]
    assert np.array_equal(stamps, off.stamps_ns())  # type: ignore[attr-defined]
    assert T0 + 5 * 100_000_000 in stamps.tolist()
    counts = on.counters.counts  # type: ignore[attr-defined]
    assert "scan_outside_odom" not in counts
    assert counts["scan_deskew_no_odom"] == 1 and counts["scans_deskewed"] == len(stamps) - 1
    assert sum("does not cover" in w for w in on.counters.warnings) == 1  # type: ignore[attr-defined]


def test_a_waiting_scan_finds_its_sweep_end_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The stamp a scan waits for (its last beam's) is found when it is queued, not again at every
    odometry message while it waits."""
    import tagloc_cli.replay.loop as loop

    calls: list[int] = []

    def counted(scan: object, params: object) -> int:
        calls.append(1)
        return sweep_end_ns(scan, params)

    monkeypatch.setattr(loop, "sweep_end_ns", counted)
    log = _scan_log(tmp_path / "turn.bag", SWEEP_S / N_BEAMS, 0.1, n_scans=6)
    result = _replay(tmp_path, log)
    assert result.counters.counts["scans"] == 6  # type: ignore[attr-defined]
    assert len(calls) == 6  # (it was 6 scans x the ~5 odometry messages each waited for)


# ------------------------------------------------------------------------------ evaluate


def _agreement_at_truth(log: Path, stamps: np.ndarray, params: dict[str, object]) -> np.ndarray:
    from tagloc_cli.evaluation.agreement import scan_agreement
    from tagloc_cli.evaluation.scan_source import read_run_scans

    scans = read_run_scans(log, stamps, params=params)
    assert scans.n_found == stamps.size
    out = np.full(stamps.size, np.nan)
    for idx, batch in scans.groups:
        # the mean distance of the end points to the nearest wall cell's centre (0.025 m behind
        # the walls' inner faces)
        out[idx] = scan_agreement(_room(), _pose_at((stamps[idx] - T0) / S), batch).mean_dist_m
    return out


def test_map_agreement_measures_the_end_points_the_filter_weighed(tmp_path: Path) -> None:
    """evaluate's map agreement de-skews the scans of a run that de-skewed them (run.json's
    params), and reads the scans of a run without de-skew (or from before it) as before."""
    log = _scan_log(tmp_path / "turn.bag", SWEEP_S / N_BEAMS, 0.1, n_scans=4)
    stamps = T0 + np.arange(4, dtype=np.int64) * 100_000_000
    on = _agreement_at_truth(log, stamps, {"scan_deskew": "auto", "scan_stamp_at": "first_beam",
                                           "laser_model_type": "beam_tempered"})
    off = _agreement_at_truth(log, stamps, {"scan_deskew": False})
    old = _agreement_at_truth(log, stamps, {})  # a run.json from before de-skew
    nav2 = _agreement_at_truth(log, stamps, {"scan_deskew": "auto", "laser_model_type": "beam"})
    # odometry is exact here: every de-skewed end point is on a wall (the first scan's sweep too)
    assert on.max() < 0.03
    assert off.min() > 0.2  # the smeared scan: a 0.15 rad turn in the sweep
    assert np.array_equal(off, old) and np.array_equal(off, nav2)


def test_map_agreement_of_scans_without_time_increment_is_unchanged_by_deskew(tmp_path: Path) -> None:
    from tagloc_cli.evaluation.scan_source import read_run_scans

    log = _scan_log(tmp_path / "still.bag", 0.0, 0.0, n_scans=4)
    stamps = T0 + np.arange(4, dtype=np.int64) * 100_000_000
    a = read_run_scans(log, stamps, params={"scan_deskew": True})
    b = read_run_scans(log, stamps, params={"scan_deskew": False})
    for (ia, ba), (ib, bb) in zip(a.groups, b.groups, strict=True):
        assert np.array_equal(ia, ib)
        assert ba.ranges_m.tobytes() == bb.ranges_m.tobytes()
        assert ba.angles_rad.tobytes() == bb.angles_rad.tobytes()
