"""replay's checks of what it is asked to start from: the start pose against the first scan, the
scan topic, the frames, the options that do not go together, and the scans' range limits."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.logs import LogWriter, build
from tagloc_cli.maps import OccupancyMap, save_map

runner = CliRunner()
T0 = 1_700_000_000_000_000_000
START = (1.0, 2.0, 0.0)  # the robot's true start in the room (map frame)


def _room(tmp_path):
    """A 4 m x 4 m room (walls on its edge cells) in the corner of a 15 m x 15 m free map: a
    start far from the room sees no wall anywhere near its scan's end points."""
    g = np.zeros((300, 300), np.int8)
    g[0, :80] = g[79, :80] = g[:80, 0] = g[:80, 79] = 100
    save_map(OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0])), tmp_path / "room.yaml")
    return tmp_path / "room.yaml"


def _ranges(x: float, y: float, angles: np.ndarray) -> np.ndarray:
    """Ranges to the room's walls (cell centres at 0.025 and 3.975 m) from (x, y), yaw 0."""
    c, s = np.cos(angles), np.sin(angles)
    lo, hi = 0.025, 3.975
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (hi - x) / c, np.where(c < 0, (lo - x) / c, np.inf))
        ty = np.where(s > 0, (hi - y) / s, np.where(s < 0, (lo - y) / s, np.inf))
    return np.minimum(tx, ty)


def _log(path, *, gt_offset=None, second_scan=False, range_max_m=8.0, n=40, odom_tf=None,
         scan_lag_ns=0):
    """The robot drives 0.4 m along +x from START; scans at 10 Hz (180 beams, 360 deg) on /scan
    (/front/scan and /rear/scan with ``second_scan``: no /scan to prefer), /odom, static TF base_link -> laser, and with
    ``gt_offset`` a /ground_truth (PoseStamped, frame 'map') that far off in x. With ``odom_tf``
    no odometry topic: the TF ``odom_tf -> base_link`` and a second dynamic child ``odom_tf ->
    cart`` (the base must be named). ``scan_lag_ns``: scans that long after each odometry pose."""
    angles = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    scan_topics = ["/front/scan", "/rear/scan"] if second_scan else ["/scan"]
    with LogWriter(path, "ros1") as w:
        s = w.store
        for topic in scan_topics:
            w.add_topic(topic, "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom" if odom_tf is None else "/tf",
                    "nav_msgs/msg/Odometry" if odom_tf is None else "tf2_msgs/msg/TFMessage")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0, 0, 0), (0, 0, 0, 1))]))
        if gt_offset is not None:
            w.add_topic("/ground_truth", "geometry_msgs/msg/PoseStamped")
        for i in range(n):
            t = T0 + i * 100_000_000
            x = START[0] + 0.01 * i
            _odom(w, t, x - START[0], odom_tf)
            if gt_offset is not None:
                w.write("/ground_truth", t, build.pose_stamped(s, t, "map", (x + gt_offset, START[1], 0.0)))
            if i >= 1:
                r = _ranges(x, START[1], angles)
                ts = t + scan_lag_ns
                for topic in scan_topics:
                    w.write(topic, ts, build.laser_scan(s, ts, "laser", -np.pi, 2 * np.pi / 180, r, 0.05, range_max_m))
        _odom(w, T0 + n * 100_000_000, 0.01 * n, odom_tf)
    return path


def _odom(w, t, x, odom_tf):
    if odom_tf is None:
        w.write("/odom", t, build.odometry(w.store, t, "odom", "base_link", (x, 0.0, 0.0)))
    else:
        w.write("/tf", t, build.tf_message(w.store, [(t, odom_tf, "base_link", (x, 0, 0), (0, 0, 0, 1)),
                                                     (t, odom_tf, "cart", (x + 1, 0, 0), (0, 0, 0, 1))]))


def _replay(tmp_path, log, *args, name="run"):
    out = tmp_path / name
    res = runner.invoke(app, ["replay", str(log), "--map", str(_room(tmp_path)), "--out", str(out),
                              "--update-min-d", "0.05", *args])
    info = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else None
    return res, info


def _one_line_error(res, *needles):
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in res.output, res.output
    for needle in needles:
        assert needle in err[0], err[0]


def _start_warnings(info):
    return [w for w in info["warnings"] if "fits the map badly" in w]


def test_a_start_pose_in_another_frame_is_warned_about_once(tmp_path):
    """D2: the first scan's end points at the start pose against the map: a right start (or one
    a few decimetres off) is silent; a start far off, given or from a ground-truth topic of
    another frame, gets one warning naming the pose, the share and --initial-pose."""
    log = _log(tmp_path / "log.bag")
    res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", name="right")
    assert res.exit_code == 0, res.output
    assert _start_warnings(info) == [] and "start_fits_badly" not in info["counts"]
    res, info = _replay(tmp_path, log, "--initial-pose", "1.3,1.8,0.2", name="near")
    assert res.exit_code == 0, res.output
    assert _start_warnings(info) == []
    res, info = _replay(tmp_path, log, "--initial-pose", "9,9,0", name="far")
    assert res.exit_code == 0, res.output
    (msg,) = _start_warnings(info)
    assert "(9.000, 9.000, 0.000)" in msg and "0 % of its" in msg and "--initial-pose" in msg
    assert info["counts"]["start_fits_badly"] == 1
    assert "fits the map badly" in res.stderr  # through the CLI's warning channel
    # the ground truth topic of another frame (jarvis' /pose_ground_truth), taken by default
    gt_log = _log(tmp_path / "gt.bag", gt_offset=8.0)
    res, info = _replay(tmp_path, gt_log, name="gt")
    assert res.exit_code == 0, res.output
    assert info["initial_pose"]["kind"] == "gt"
    (msg,) = _start_warnings(info)
    assert "(9.010, 2.000, 0.000)" in msg
    # a global start has no start pose to check
    res, info = _replay(tmp_path, gt_log, "--initial-pose", "global", name="global")
    assert res.exit_code == 0, res.output
    assert _start_warnings(info) == []


def test_two_scan_topics_without_scan_topic_are_called_ambiguous(tmp_path):
    """D1: a log with two LaserScan topics and no --scan-topic: not 'has no scan topic' but
    which topics are the candidates and the option to choose one."""
    log = _log(tmp_path / "two.bag", second_scan=True)
    res, _ = _replay(tmp_path, log, "--initial-pose", "1,2,0")
    _one_line_error(res, "role 'scan' is ambiguous", "'/front/scan'", "'/rear/scan'", "--scan-topic")
    assert "no scan topic" not in res.stderr
    res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", "--scan-topic", "/rear/scan", name="chosen")
    assert res.exit_code == 0, res.output
    assert info["topics"]["scan"] == "/rear/scan"


@pytest.mark.parametrize("frame", ["map", "/map", "odom"])
def test_the_map_or_odometry_frame_as_base_is_refused_and_inspect_agrees(tmp_path, frame):
    """D4: --base-frame map (jarvis' inverted localizer edge odom -> map made it 'odometry') ran
    to a 1-update run; now one line, exit 2, and inspect lists it as a replay problem."""
    from tagloc_cli.logs.inspect import inspect_log

    log = _log(tmp_path / "log.bag")
    res, _ = _replay(tmp_path, log, "--initial-pose", "1,2,0", "--base-frame", frame)
    _one_line_error(res, f"--base-frame {frame!r}", "cannot be the robot's base")
    assert not (tmp_path / "run").exists()
    problems = inspect_log(log, base_frame=frame).replay_problems
    assert any("cannot be the robot's base" in p for p in problems), problems
    assert not any("robot's base" in p for p in inspect_log(log, base_frame="base_link").replay_problems)


def _params(tmp_path, **keys):
    p = tmp_path / "nav2.yaml"
    p.write_text(yaml.safe_dump({"amcl": {"ros__parameters": {"update_min_d": 0.05, **keys}}}))
    return str(p)


def test_nav2_params_frames_and_scan_topic_are_the_defaults_the_options_override(tmp_path):
    """D11: a nav2 file's base_frame_id / odom_frame_id / scan_topic were ignored; now they are
    used when the option is not given (the option wins), and one the log does not have is warned
    about and left to detection (nav2's stock file names base_footprint and scan)."""
    tf_log = _log(tmp_path / "tf.bag", odom_tf="odom_combined")
    start = ["--initial-pose", "1,2,0"]
    # odometry from TF: two dynamic children of odom_combined, the file names the base and the frame
    res, _ = _replay(tmp_path, tf_log, *start, name="none")
    _one_line_error(res, "'odom'")
    res, info = _replay(tmp_path, tf_log, *start, "--params", _params(
        tmp_path, base_frame_id="base_link", odom_frame_id="odom_combined"), name="file")
    assert res.exit_code == 0, res.output
    assert info["topics"]["odom_from_tf"].startswith("TF odom_combined -> base_link")
    assert not [w for w in info["warnings"] if "parameters'" in w]
    # the option wins over the file
    res, info = _replay(tmp_path, tf_log, *start, "--base-frame", "cart", "--params", _params(
        tmp_path, base_frame_id="base_link", odom_frame_id="odom_combined"), name="option")
    assert res.exit_code == 0, res.output
    assert info["topics"]["odom_from_tf"].startswith("TF odom_combined -> cart")
    # a file's base frame that cannot be a base is refused as --base-frame is
    res, _ = _replay(tmp_path, tf_log, *start, "--params", _params(
        tmp_path, base_frame_id="map", odom_frame_id="odom_combined"), name="map")
    _one_line_error(res, "the parameters' base_frame_id 'map'", "cannot be the robot's base")
    # --base-frame is checked against the odom frame the file's odom_frame_id makes it (it was
    # checked against --odom-frame's default 'odom' before the file replaced it)
    res, _ = _replay(tmp_path, tf_log, *start, "--base-frame", "odom_combined", "--params", _params(
        tmp_path, odom_frame_id="odom_combined"), name="odom_base")
    _one_line_error(res, "--base-frame 'odom_combined' is the odometry frame", "cannot be the robot's base")
    # scan_topic picks one of two laser topics; one the log lacks is warned about, then detected
    two = _log(tmp_path / "two.bag", second_scan=True)
    res, info = _replay(tmp_path, two, *start, "--params", _params(tmp_path, scan_topic="rear/scan"),
                        name="scan")
    assert res.exit_code == 0, res.output
    assert info["topics"]["scan"] == "/rear/scan"
    one = _log(tmp_path / "one.bag")
    res, info = _replay(tmp_path, one, *start, "--params", _params(
        tmp_path, scan_topic="scan_filtered", base_frame_id="base_footprint", odom_frame_id="odom"),
        name="stock")
    assert res.exit_code == 0, res.output
    assert info["topics"]["scan"] == "/scan"
    warned = [w for w in info["warnings"] if "parameters'" in w]
    assert len(warned) == 2, warned
    assert any("scan_topic 'scan_filtered'" in w and "--scan-topic" in w for w in warned)
    assert any("base_frame_id 'base_footprint'" in w and "--base-frame" in w for w in warned)


@pytest.mark.parametrize("extra", [["--initial-pose", "1,2,3"], ["--initial-pose", "gt"],
                                   ["--initial-cov", "0.1,0.1,0.1"]])
def test_global_with_a_start_pose_or_covariance_is_refused(tmp_path, extra):
    """D12: --initial-pose 1,2,3 --global ran global and dropped the pose silently."""
    log = _log(tmp_path / "log.bag")
    res, _ = _replay(tmp_path, log, "--global", *extra)
    _one_line_error(res, "--global", extra[0])
    assert not (tmp_path / "run").exists()
    # the option given is named (not --global when --initial-pose global was given)
    res, _ = _replay(tmp_path, log, "--initial-pose", "global", "--initial-cov", "1,1,1", name="cov")
    _one_line_error(res, "a global start (--initial-pose) takes no covariance", "--initial-cov gave 1,1,1")
    assert "--global" not in res.stderr
    res, info = _replay(tmp_path, log, "--global", "--initial-pose", "global", name="same")
    assert res.exit_code == 0, res.output
    assert info["initial_pose"]["kind"] == "global"


def test_range_limits_that_leave_no_reading_are_said_as_what_they_are(tmp_path):
    """D24: --laser-min-range above every reading ran silently (every beam a max-range one);
    --laser-max-range below every reading said 'all invalid (NaN)' for readings that were not."""
    log = _log(tmp_path / "log.bag")
    start = ["--initial-pose", "1,2,0"]
    res, info = _replay(tmp_path, log, *start, name="right")
    assert not [w for w in info["warnings"] if "laser_min_range" in w or "usable" in w]
    res, info = _replay(tmp_path, log, *start, "--laser-min-range", "100", name="min")
    assert res.exit_code == 0, res.output
    (msg,) = [w for w in info["warnings"] if "laser_min_range" in w]
    assert "'/scan'" in msg and "at or below laser_min_range 100 m" in msg and "max-range" in msg
    assert info["counts"]["scan_below_min_range"] == info["counts"]["scans"]
    # a minimum below some readings is fine
    res, info = _replay(tmp_path, log, *start, "--laser-min-range", "2.5", name="some")
    assert "scan_below_min_range" not in info["counts"]
    # readings none of which is usable: the warning says what they were, not 'NaN'
    from types import SimpleNamespace

    from tagloc_cli.diagnostics import Counters
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.replay.scans import has_usable_readings

    r = np.full(180, 3.0)
    r[:10] = np.nan
    scan = SimpleNamespace(topic="/scan", ranges_m=r, range_min_m=0.05, range_max_m=8.0)
    counters = Counters()
    assert not has_usable_readings(scan, AmclParams(laser_max_range=0.01), counters)
    (msg,) = counters.warnings
    assert "'/scan' with no usable reading" in msg and "(NaN)" not in msg
    assert "180 readings: 10 NaN, 170 at or beyond the maximum range 0.01 m, laser_max_range" in msg
    counters = Counters()
    assert not has_usable_readings(SimpleNamespace(topic="/scan", ranges_m=np.full(4, np.nan), range_min_m=0.05,
                                                   range_max_m=8.0), AmclParams(), counters)
    assert "4 readings: 4 NaN, 0 at or beyond the maximum range 8 m, the scan's range_max" in counters.warnings[0]


def test_a_scan_of_no_returns_is_not_said_to_be_below_laser_min_range():
    """A scan whose readings are all +inf (nothing in reach) warned 'every reading is at or below
    laser_min_range ... (their longest return: -inf m)' when laser_min_range was above the scan's
    range_min: it has no return for the minimum to be above."""
    from types import SimpleNamespace

    from tagloc_cli.diagnostics import Counters
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.replay.scans import has_usable_readings

    params = AmclParams(laser_min_range=1.0)
    for r in (np.full(8, np.inf), np.array([np.inf, 0.0, 0.01, np.nan])):  # (0.0: the driver's invalid)
        counters = Counters()
        scan = SimpleNamespace(topic="/scan", ranges_m=r, range_min_m=0.05, range_max_m=8.0)
        assert has_usable_readings(scan, params, counters)
        assert counters.warnings == [] and "scan_below_min_range" not in counters.counts
    # a real return below the minimum still warns, naming it
    counters = Counters()
    scan = SimpleNamespace(topic="/scan", ranges_m=np.array([np.inf, 0.5, 0.7]), range_min_m=0.05,
                           range_max_m=8.0)
    assert has_usable_readings(scan, params, counters)
    (msg,) = counters.warnings
    assert "longest return: 0.7 m" in msg


def test_no_scan_used_names_the_option_that_skipped_them(tmp_path):
    """D26: '--odom-max-gap 0.01' skipped every scan; the error said 'scan_odom_gap 204' and to
    check the odometry topic and TF, not the option. Now each cause names what governs it."""
    log = _log(tmp_path / "log.bag", scan_lag_ns=50_000_000)  # odometry 10 Hz, scans between
    start = ["--initial-pose", "1,2,0"]
    res, _ = _replay(tmp_path, log, *start, "--odom-max-gap", "0.01", name="gap")
    _one_line_error(res, "could be used", "in odometry gaps longer than --odom-max-gap 0.01 s", "raise it")
    res, _ = _replay(tmp_path, log, *start, "--laser-max-range", "0.01", name="max")
    _one_line_error(res, "39 with no usable reading", "laser_max_range 0.01 m")
    assert "--odom-max-gap" not in res.stderr


def test_ground_truth_topic_equal_to_the_odometry_topic_is_warned_about(tmp_path):
    """D14: --ground-truth-topic /odom (the odometry topic) was taken silently; the start and any
    later evaluation then compare the filter with its own odometry."""
    log = _log(tmp_path / "log.bag")
    res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", name="ok")
    assert not [w for w in info["warnings"] if "ground-truth" in w]
    res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", "--ground-truth-topic", "/odom", name="same")
    assert res.exit_code == 0, res.output
    (msg,) = [w for w in info["warnings"] if "ground-truth" in w]
    assert "'/odom'" in msg and "odometry" in msg and "--ground-truth-topic" in msg
    assert info["counts"]["ground_truth_is_odom"] == 1


def test_a_base_frame_other_than_the_odometry_topics_child_is_warned_about(tmp_path):
    """D21: /odom moves base_link; --base-frame laser (a frame of the TF tree, so the run goes)
    localizes the laser moved as base_link moves: one warning naming both frames. No warning
    with the odometry's own child, given or detected."""
    log = _log(tmp_path / "log.bag")
    res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", "--base-frame", "laser",
                        name="laser")
    assert res.exit_code == 0, res.output
    (msg,) = [w for w in info["warnings"] if "gives the motion of" in w]
    assert "'/odom'" in msg and "'base_link', not of the base frame 'laser'" in msg
    assert "--base-frame 'base_link'" in msg and info["counts"]["odom_child_not_base"] == 41  # every /odom message
    for name, extra in (("given", ["--base-frame", "base_link"]), ("detected", [])):
        res, info = _replay(tmp_path, log, "--initial-pose", "1,2,0", *extra, name=name)
        assert res.exit_code == 0, res.output
        assert not [w for w in info["warnings"] if "gives the motion of" in w], name
