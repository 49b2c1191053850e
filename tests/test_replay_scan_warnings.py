"""Replay's warnings on odd scans: counted stamps going back, laser blackouts."""

from __future__ import annotations

import numpy as np

from tagloc_cli.logs import LogWriter, build
from tagloc_cli.maps import OccupancyMap, save_map
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay

T0 = 1_700_000_000_000_000_000
N = 60  # scans at 10 Hz, the robot at 0.4 m/s along x in a 4 m room


def _room(tmp_path):
    g = np.zeros((80, 80), np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    save_map(OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0])), tmp_path / "room.yaml")
    return tmp_path / "room.yaml"


def _log(path, *, repeat_every=0, blackout=(), inc_scale=1.0, angle_max_beams=179):
    """Scans of the room; every ``repeat_every``-th scan repeats the previous stamp; scans in
    ``blackout`` see nothing (+inf); ``inc_scale`` scales angle_increment, not angle_max, which is
    ``angle_max_beams`` increments after angle_min."""
    angles = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    inc = 2 * np.pi / 180
    with LogWriter(path, "ros1") as w:
        s = w.store
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0.0, 0, 0.2), (0, 0, 0, 1))]))
        prev = T0
        for i in range(N):
            t = T0 + i * 100_000_000
            x = 0.8 + 0.04 * i
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (x, 2.0, 0.0)))
            c, sn = np.cos(angles), np.sin(angles)
            with np.errstate(divide="ignore"):
                tx = np.where(c > 0, (3.95 - x) / c, np.where(c < 0, (0.05 - x) / c, np.inf))
                ty = np.where(sn > 0, 1.95 / sn, np.where(sn < 0, -1.95 / sn, np.inf))
            r = np.minimum(tx, ty)
            if i in blackout:
                r[:] = np.inf
            stamp = prev if repeat_every and i % repeat_every == 0 and i > 0 else t
            msg = build.laser_scan(s, stamp, "laser", -np.pi, inc, r, 0.05, 8.0)
            if inc_scale != 1.0:
                msg.angle_increment = float(inc * inc_scale)  # angle_max kept: they disagree
            msg.angle_max = float(-np.pi + angle_max_beams * inc)
            w.write("/scan", t, msg)
            prev = stamp
    return path


def _run(tmp_path, log):
    cfg = ReplayConfig(log_path=log, map_path=_room(tmp_path), seed=0,
                       initial=InitialPose(pose=(0.8, 2.0, 0.0)),
                       params={"update_min_d": 0.02, "max_particles": 300, "min_particles": 100})
    return run_replay(cfg)


def test_scans_with_stamps_going_back_are_counted_in_the_warning(tmp_path):
    res = _run(tmp_path, _log(tmp_path / "rep.bag", repeat_every=3))
    n = res.counters.counts["scan_backwards"]
    assert n == len(range(3, N, 3))
    said = [w for w in res.counters.warnings if "non-increasing" in w]
    assert len(said) == 1 and said[0].startswith(f"{n} scans on '/scan' with non-increasing"), said


def test_a_laser_blackout_is_one_warning_with_its_count_and_length(tmp_path):
    res = _run(tmp_path, _log(tmp_path / "dark.bag", blackout=range(20, 40)))
    n = res.counters.counts["scans_unweighted"]
    assert n >= 15
    said = [w for w in res.counters.warnings if "no return" in w]
    assert len(said) == 1, res.counters.warnings
    assert said[0].startswith(f"{n} scans on '/scan' had no return within range"), said
    assert "longest stretch" in said[0] and "1.9 s" in said[0], said
    # one scan without a return: counted, said, but no stretch
    res = _run(tmp_path, _log(tmp_path / "one.bag", blackout=[30]))
    said = [w for w in res.counters.warnings if "no return" in w]
    assert len(said) == 1 and "longest stretch" not in said[0], said
    # none: no warning
    res = _run(tmp_path, _log(tmp_path / "ok.bag"))
    assert "scans_unweighted" not in res.counters.counts
    assert res.counters.warnings == []


def test_an_angle_max_that_disagrees_with_the_increment_is_one_warning(tmp_path):
    res = _run(tmp_path, _log(tmp_path / "odd_inc.bag", inc_scale=1.1))
    said = [w for w in res.counters.warnings if "angle_max" in w]
    assert len(said) == 1, res.counters.warnings
    inc = 2 * np.pi / 180
    for value in (-180.0, 179 * inc * 1.1 * 180 / np.pi - 180.0, 178.0):  # angle_min, min + (n-1) inc, angle_max
        assert f"{value:.1f} deg" in said[0], (value, said[0])
    assert "'/scan'" in said[0]
    # off by one increment (angle_max = angle_min + n * increment, as some drivers write): silent
    res = _run(tmp_path, _log(tmp_path / "off1.bag", angle_max_beams=180))
    assert not [w for w in res.counters.warnings if "angle_max" in w], res.counters.warnings
    # inspect says it too (a warning: replay still works)
    from typer.testing import CliRunner

    from tagloc_cli.cli.app import app

    res = CliRunner().invoke(app, ["inspect", str(tmp_path / "odd_inc.bag"), "--json"])
    assert res.exit_code == 0, res.output
    assert "angle_max says 178.0 deg" in res.stderr
    assert "angle_max_problem" not in res.stdout
    res = CliRunner().invoke(app, ["inspect", str(tmp_path / "off1.bag"), "--json"])
    assert "angle_max" not in res.stderr
