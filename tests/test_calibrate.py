"""``tagloc calibrate-odometry`` and ``calibrate.calibrate_odometry`` on tiny logs built here."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from tagloc_cli.calibrate import calibrate_odometry
from tagloc_cli.cli.app import app
from tagloc_cli.errors import LogError, ParamError
from tagloc_cli.logs import LogWriter, build
from tagloc_cli.mcl.motion import DifferentialMotionModel
from tagloc_cli.mcl.params import AmclParams
from tagloc_cli.params import load_params_file, split_overrides
from tagloc_cli.trajectory import write_tum

runner = CliRunner()
T0 = 1_700_000_000_000_000_000
ALPHAS = (0.02, 0.002, 0.01, 0.005)


def _drive(n: int, rng: np.random.Generator, *, jump_at: int | None = None,
           noisier_from: int | None = None):
    """Odometry (nominal motion: 0.3 m with a turn, every 4th step an in-place turn) and the true
    path, whose every step is the motion model's sample of the odometry step (from step
    ``noisier_from`` on, with 4x the alphas)."""
    model = DifferentialMotionModel(*ALPHAS)
    noisier = DifferentialMotionModel(*(4 * a for a in ALPHAS))
    odom = np.zeros((n, 3))
    truth = np.zeros((n, 3))
    truth[0] = [2.0, 1.0, 0.3]
    for i in range(1, n):
        d = 0.0 if i % 4 == 0 else 0.3
        turn = 0.5 * np.sin(0.37 * i)
        odom[i] = odom[i - 1] + [d * np.cos(odom[i - 1, 2]), d * np.sin(odom[i - 1, 2]), turn]
        m = noisier if noisier_from is not None and i >= noisier_from else model
        truth[i] = m.sample(truth[i - 1:i], odom[i - 1], odom[i], rng)[0]
    if jump_at is not None:
        odom[jump_at:, 0] += 8.0  # an odometry reset: 8 m in one message
    return odom, truth


def _stamps(n: int):
    return T0 + np.arange(n, dtype=np.int64) * 100_000_000


def _write(path, odom, truth, *, with_gt=True, burst=False, odom_on_tf=False, odom_frame="odom",
           base="base_link", other_child=None):
    """A ROS1 log: odometry on /odom or on /tf (``odom_frame -> base``, plus a second dynamic
    child ``other_child`` of the odometry frame when given, as real TF trees have), ground truth
    on /ground_truth, one message each every 0.1 s."""
    with LogWriter(path, "ros1") as w:
        s = w.store
        if odom_on_tf:
            w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        else:
            w.add_topic("/odom", "nav_msgs/msg/Odometry")
        if with_gt:
            w.add_topic("/ground_truth", "nav_msgs/msg/Odometry")
        for i in range(odom.shape[0]):
            t = T0 + i * 100_000_000
            if odom_on_tf:
                q = (0.0, 0.0, float(np.sin(odom[i, 2] / 2)), float(np.cos(odom[i, 2] / 2)))
                edges = [(t, odom_frame, base, (odom[i, 0], odom[i, 1], 0.0), q)]
                if other_child is not None:  # something else the odometry frame carries, moving
                    edges.append((t, odom_frame, other_child, (0.01 * i, -0.02 * i, 0.0), (0.0, 0.0, 0.0, 1.0)))
                w.write("/tf", t, build.tf_message(s, edges))
                odom_topic_written = False
            else:
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", tuple(odom[i])))
                odom_topic_written = True
            if burst and odom_topic_written and i == 20:  # a repeated message with the same stamp
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", tuple(odom[i])))
            if burst and i in (40, 41):  # a NaN pose from a driver, and a motion-capture dropout
                bad = (np.nan, 0.0, 0.0)
                topic = "/odom" if i == 40 else "/ground_truth"
                w.write(topic, t + 1, build.odometry(s, t + 1, "odom" if i == 40 else "map", "base_link", bad))
            if with_gt:
                w.write("/ground_truth", t, build.odometry(s, t, "map", "base_link", tuple(truth[i])))
    return path


def test_calibration_recovers_the_noise_of_the_log(tmp_path):
    odom, truth = _drive(1200, np.random.default_rng(4), jump_at=600)
    log = _write(tmp_path / "drive.bag", odom, truth, burst=True)
    cal = calibrate_odometry(log)
    assert cal.odom_topic == "/odom" and cal.ground_truth_topic == "/ground_truth"
    assert cal.n_left_out_jumps == 1
    assert any("'/odom': 1 poses with NaN/inf" in w for w in cal.warnings)
    assert any("'/ground_truth': 1 poses with NaN/inf" in w for w in cal.warnings)
    assert cal.fit.n_increments >= 1000
    np.testing.assert_allclose(cal.fit.alphas[:4], ALPHAS, rtol=0.25)
    p = cal.params()
    assert p["robot_model_type"] == "nav2_amcl::DifferentialMotionModel"
    assert (p["update_min_d"], p["update_min_a"]) == (0.25, 0.2)
    assert "alpha5" not in p
    with pytest.raises(ParamError, match="inflate"):
        calibrate_odometry(log, inflate=0.0)
    # inflate="auto" (the default): the written alphas are the fitted ones x the drift check's factor
    assert cal.drift is not None and cal.inflate == cal.drift.covering_factor >= 1.0
    assert p["alpha1"] == pytest.approx(cal.fit.alphas[0] * cal.inflate, rel=1e-5)
    assert calibrate_odometry(log, inflate=1.0).params()["alpha1"] == pytest.approx(cal.fit.alphas[0], rel=1e-5)


def test_cli_writes_a_params_file_replay_reads(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(1))
    log = _write(tmp_path / "drive.bag", odom, truth)
    out = tmp_path / "alphas.yaml"
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--out", str(out), "--inflate", "2", "--quiet"])
    assert res.exit_code == 0, res.output
    data = yaml.safe_load(out.read_text())
    fitted = data["amcl"]["ros__parameters"]
    filt, fusion = split_overrides(load_params_file(out))
    params = AmclParams.from_mapping(filt)
    assert fusion == {}
    assert params.alpha1 == fitted["alpha1"] and params.alpha3 == fitted["alpha3"]
    # --inflate doubles the fitted variances
    plain = calibrate_odometry(log)
    assert params.alpha2 == pytest.approx(2 * plain.fit.alphas[1], rel=1e-5)
    # an existing output is refused, nothing changed
    before = out.read_bytes()
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--out", str(out), "--quiet"])
    assert res.exit_code == 2
    assert "exists" in res.output and "--force" in res.output
    assert out.read_bytes() == before
    # without --out: the parameters file on stdout; --json: the whole result
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--quiet"])
    assert res.exit_code == 0
    assert yaml.safe_load(res.stdout)["amcl"]["ros__parameters"]["alpha1"] == pytest.approx(
        plain.fit.alphas[0] * plain.inflate, rel=1e-5)
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--json", "--quiet"])
    info = json.loads(res.stdout)
    assert info["increments"] == plain.fit.n_increments
    assert set(info["mean_error"]) == {"rot1_rad", "trans_m", "rot2_rad"}


def test_gate_and_model_come_from_a_nav2_params_file(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(2))
    log = _write(tmp_path / "drive.bag", odom, truth)
    nav2 = tmp_path / "nav2.yaml"
    nav2.write_text(yaml.safe_dump({"amcl": {"ros__parameters": {
        "robot_model_type": "nav2_amcl::OmniMotionModel", "update_min_d": 0.5, "update_min_a": 0.6,
        "base_frame_id": "base_link"}}}))
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--params", str(nav2), "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    p = json.loads(res.stdout)["params"]
    assert p["robot_model_type"] == "nav2_amcl::OmniMotionModel"
    assert (p["update_min_d"], p["update_min_a"]) == (0.5, 0.6)
    assert "alpha5" in p
    # an option overrides the file
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--params", str(nav2), "--update-min-d", "0.3",
                              "--json", "--quiet"])
    assert json.loads(res.stdout)["params"]["update_min_d"] == 0.3


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(3))
    no_gt = _write(tmp_path / "no_gt.bag", odom, truth, with_gt=False)
    res = runner.invoke(app, ["calibrate-odometry", str(no_gt), "--quiet"])
    assert res.exit_code == 2
    assert "ground truth" in res.output and "no_gt.bag" in res.output
    assert len(res.output.strip().splitlines()) == 1
    short = _write(tmp_path / "short.bag", odom[:6], truth[:6])
    res = runner.invoke(app, ["calibrate-odometry", str(short), "--quiet"])
    assert res.exit_code == 2 and "expected at least 10" in res.output
    # long enough to fit, too short for the drift check: written as fitted, with a warning
    few = calibrate_odometry(_write(tmp_path / "few.bag", odom[:30], truth[:30]))
    assert few.drift is None and few.inflate == 1.0
    assert any("drift check" in w for w in few.warnings)
    log = _write(tmp_path / "ok.bag", odom, truth)
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--robot-model-type", "ackermann", "--quiet"])
    assert res.exit_code == 2 and "robot_model_type" in res.output
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--inflate", "lots", "--quiet"])
    assert res.exit_code == 2 and "--inflate 'lots'" in res.output
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--update-min-d", "-1", "--quiet"])
    assert res.exit_code == 2 and "update_min_d" in res.output
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--odom-topic", "/nope", "--quiet"])
    assert res.exit_code == 2 and "/nope" in res.output
    # a missing output folder is created (as the README's `--out cal/a.yaml` expects)
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--out", str(tmp_path / "missing" / "a.yaml"),
                              "--quiet"])
    assert res.exit_code == 0 and (tmp_path / "missing" / "a.yaml").is_file()
    with pytest.raises(LogError):
        calibrate_odometry(tmp_path / "nothing.bag")


def test_odometry_from_tf_when_the_log_has_no_odom_topic(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(6))
    topic = calibrate_odometry(_write(tmp_path / "topic.bag", odom, truth))
    tf = calibrate_odometry(_write(tmp_path / "tf.bag", odom, truth, odom_on_tf=True))
    assert tf.odom_topic == "TF odom -> base_link"
    assert tf.fit.n_increments == topic.fit.n_increments
    np.testing.assert_allclose(tf.fit.alphas[:4], topic.fit.alphas[:4], rtol=1e-6)


def test_a_tum_ground_truth_gives_the_fit_of_the_same_topic(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(7))
    topic = calibrate_odometry(_write(tmp_path / "topic.bag", odom, truth))
    no_gt = _write(tmp_path / "no_gt.bag", odom, truth, with_gt=False)
    tum = tmp_path / "gt.tum"
    write_tum(tum, _stamps(truth.shape[0]), truth)
    cal = calibrate_odometry(no_gt, ground_truth=tum)
    assert cal.ground_truth_topic == str(tum) and cal.ground_truth_kind == "tum"
    assert cal.fit.n_increments == topic.fit.n_increments
    np.testing.assert_allclose(cal.fit.alphas[:4], topic.fit.alphas[:4], rtol=1e-6)
    # the file is used, not the log's own ground-truth topic (here another drive's truth)
    _, other_truth = _drive(300, np.random.default_rng(70))
    both = calibrate_odometry(_write(tmp_path / "both.bag", odom, other_truth), ground_truth=tum)
    np.testing.assert_allclose(both.fit.alphas[:4], topic.fit.alphas[:4], rtol=1e-6)
    assert calibrate_odometry(tmp_path / "both.bag").fit.alphas[0] != pytest.approx(topic.fit.alphas[0], rel=1e-3)
    # in another frame (the increments are compared in the robot's), on a clock 0.35 s ahead
    c, s_ = np.cos(0.03), np.sin(0.03)
    moved = np.column_stack([c * truth[:, 0] - s_ * truth[:, 1] + 14.5, s_ * truth[:, 0] + c * truth[:, 1] - 3.8,
                             truth[:, 2] + 0.03])
    late = tmp_path / "late.tum"
    write_tum(late, _stamps(truth.shape[0]) + 350_000_000, moved)
    shifted = calibrate_odometry(no_gt, ground_truth=late, time_offset_s=-0.35)
    assert shifted.fit.n_increments == topic.fit.n_increments
    np.testing.assert_allclose(shifted.fit.alphas[:4], topic.fit.alphas[:4], rtol=1e-5)
    assert shifted.to_dict()["time_offset_s"] == -0.35
    assert "shifted by -0.35 s" in shifted.to_yaml()
    # unshifted, every increment is compared with the wrong stretch of the truth
    assert calibrate_odometry(no_gt, ground_truth=late).fit.alphas[2] > 3 * topic.fit.alphas[2]
    # the same through the command line
    res = runner.invoke(app, ["calibrate-odometry", str(no_gt), "--ground-truth", str(late), "--time-offset",
                              "-0.35", "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["ground_truth_file"] == str(late) and info["ground_truth_topic"] is None
    assert info["alphas_fitted"]["alpha3"] == pytest.approx(topic.fit.alphas[2], rel=1e-5)


def test_base_frame_picks_the_robot_among_the_odometry_frames_dynamic_children(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(8))
    topic = calibrate_odometry(_write(tmp_path / "topic.bag", odom, truth))
    log = _write(tmp_path / "tf.bag", odom, truth, odom_on_tf=True, base="base_footprint",
                 other_child="map_contours_nav")
    with pytest.raises(LogError, match="--base-frame"):
        calibrate_odometry(log)
    cal = calibrate_odometry(log, base_frame="base_footprint")
    assert cal.odom_topic == "TF odom -> base_footprint"
    assert cal.fit.n_increments == topic.fit.n_increments
    np.testing.assert_allclose(cal.fit.alphas[:4], topic.fit.alphas[:4], rtol=1e-6)
    # another odometry frame's name, through the command line
    other = _write(tmp_path / "wheel.bag", odom, truth, odom_on_tf=True, odom_frame="wheel_odom",
                   base="base_footprint", other_child="caster")
    res = runner.invoke(app, ["calibrate-odometry", str(other), "--odom-frame", "wheel_odom", "--base-frame",
                              "base_footprint", "--json", "--quiet"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["odom_topic"] == "TF wheel_odom -> base_footprint"
    assert info["alphas_fitted"]["alpha1"] == pytest.approx(topic.fit.alphas[0], rel=1e-6)


def test_start_and_end_fit_only_the_increments_inside(tmp_path):
    # 120 s of log: the nominal noise for the first 60 s, 4x the alphas after
    odom, truth = _drive(1200, np.random.default_rng(9), noisier_from=600)
    log = _write(tmp_path / "drive.bag", odom, truth)
    whole = calibrate_odometry(log, inflate=1.0)
    first = calibrate_odometry(log, end_s=60.0, inflate=1.0)
    second = calibrate_odometry(log, start_s=60.0, inflate=1.0)
    np.testing.assert_allclose(first.fit.alphas[:4], ALPHAS, rtol=0.4)
    np.testing.assert_allclose(second.fit.alphas[:4], [4 * a for a in ALPHAS], rtol=0.4)
    assert np.all(second.fit.alphas[:4] > 2 * first.fit.alphas[:4])
    # each half's increments are the whole log's on that side, less the one across the middle
    total = whole.fit.n_increments + whole.fit.n_outliers
    halves = first.fit.n_increments + first.fit.n_outliers + second.fit.n_increments + second.fit.n_outliers
    assert total - 2 <= halves <= total
    assert first.n_odometry == 601 and second.n_odometry == 600
    # a window inside: only its increments, the window said in the file and the JSON
    mid = calibrate_odometry(log, start_s=30.0, end_s=90.0, inflate=1.0)
    assert mid.n_odometry == 601 and "fitted on 30 s to 90 s of the log" in mid.to_yaml()
    assert mid.to_dict()["window_s"] == {"start": 30.0, "end": 90.0}
    assert abs(mid.fit.n_increments - whole.fit.n_increments / 2) < 0.1 * whole.fit.n_increments
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--end", "60", "--inflate", "1", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["window_s"] == {"start": None, "end": 60.0}
    assert info["alphas_fitted"]["alpha1"] == pytest.approx(first.fit.alphas[0], rel=1e-6)
    assert "increments in 0 s to 60 s" in res.stderr


def _one_error_line(args):
    res = runner.invoke(app, ["calibrate-odometry", *args, "--quiet"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1, res.output
    return lines[0]


def test_bad_ground_truth_frame_and_window_options(tmp_path):
    odom, truth = _drive(300, np.random.default_rng(10))
    log = str(_write(tmp_path / "ok.bag", odom, truth))
    tum = tmp_path / "gt.tum"
    write_tum(tum, _stamps(truth.shape[0]), truth)
    line = _one_error_line([log, "--ground-truth", str(tum), "--ground-truth-topic", "/ground_truth"])
    assert "--ground-truth" in line and "gt.tum" in line and "'/ground_truth'" in line and "one of them" in line
    line = _one_error_line([log, "--ground-truth", str(tmp_path / "missing.tum")])
    assert "--ground-truth" in line and "missing.tum" in line
    broken = tmp_path / "broken.tum"
    broken.write_text("1700000000.0 1 2 3\n")
    line = _one_error_line([log, "--ground-truth", str(broken)])
    assert line.startswith("tagloc: error: --ground-truth:") and "broken.tum" in line and "line 1" in line
    lone = tmp_path / "lone.tum"
    write_tum(lone, _stamps(1), truth[:1])
    line = _one_error_line([log, "--ground-truth", str(lone)])
    assert "lone.tum" in line and "1 poses" in line
    elsewhere = tmp_path / "elsewhere.tum"  # another log's ground truth, an hour later
    write_tum(elsewhere, _stamps(truth.shape[0]) + 3600 * 10**9, truth)
    line = _one_error_line([log, "--ground-truth", str(elsewhere)])
    assert "elsewhere.tum" in line and "overlap" in line and "--time-offset" in line
    line = _one_error_line([log, "--ground-truth", str(tum), "--time-offset", "-3600"])
    assert "shifted by -3600 s" in line
    line = _one_error_line([log, "--time-offset", "nan"])
    assert "--time-offset nan" in line
    line = _one_error_line([log, "--start", "-1"])
    assert "--start -1.0" in line
    line = _one_error_line([log, "--start", "inf"])
    assert "--start inf" in line
    line = _one_error_line([log, "--start", "10", "--end", "5"])
    assert "--end 5.0" in line and "--start 10" in line
    line = _one_error_line([log, "--end", "0"])
    assert "--end 0.0" in line
    line = _one_error_line([log, "--start", "100"])  # the log's odometry lasts 29.9 s
    assert "--start 100" in line and "29.900 s" in line
    line = _one_error_line([log, "--start", "10", "--end", "10.5"])
    assert "between 10 s and 10.5 s" in line and "expected at least 10" in line
    tf_log = str(_write(tmp_path / "tf.bag", odom, truth, odom_on_tf=True, base="base_footprint",
                        other_child="caster"))
    line = _one_error_line([tf_log])
    assert "['base_footprint', 'caster']" in line and "--base-frame" in line
    line = _one_error_line([tf_log, "--base-frame", "base_link"])
    assert "'base_link'" in line
    line = _one_error_line([tf_log, "--odom-frame", "odom_combined", "--base-frame", "base_footprint"])
    assert "'odom_combined'" in line
    with pytest.raises(ParamError, match="one of them"):
        calibrate_odometry(log, ground_truth=tum, ground_truth_topic="/ground_truth")
    with pytest.raises(ParamError, match="--time-offset"):
        calibrate_odometry(log, time_offset_s=float("inf"))


@pytest.mark.parametrize("alias, plugin", [
    ("omni", "nav2_amcl::OmniMotionModel"), ("omnidirectional", "nav2_amcl::OmniMotionModel"),
    ("diff", "nav2_amcl::DifferentialMotionModel"), ("differential", "nav2_amcl::DifferentialMotionModel")])
def test_an_alias_of_the_motion_model_is_written_as_the_nav2_plugin_name(tmp_path, alias, plugin):
    # nav2 Humble+ loads robot_model_type as a plugin: 'omni' in the file breaks nav2
    odom, truth = _drive(300, np.random.default_rng(2))
    log = _write(tmp_path / "drive.bag", odom, truth)
    assert calibrate_odometry(log, robot_model_type=alias).params()["robot_model_type"] == plugin
    out = tmp_path / "alphas.yaml"
    res = runner.invoke(app, ["calibrate-odometry", str(log), "--robot-model-type", alias, "--out", str(out),
                              "--quiet"])
    assert res.exit_code == 0, res.output
    assert yaml.safe_load(out.read_text())["amcl"]["ros__parameters"]["robot_model_type"] == plugin


def test_increments_in_ground_truth_gaps_are_told_apart_from_those_outside_it(tmp_path):
    # ground truth half a period after the odometry: with --max-gap below its period, every
    # increment falls in a gap of the ground truth, none outside its time range but the last
    odom, truth = _drive(100, np.random.default_rng(3))
    log = _write(tmp_path / "drive.bag", odom, truth)
    with pytest.raises(LogError) as info:
        calibrate_odometry(log, time_offset_s=0.05, max_gap_s=0.01)
    msg = str(info.value)
    assert "in gaps of the ground truth longer than --max-gap 0.01 s" in msg, msg
    n_in_gaps = int(msg.split(" in gaps of the ground truth")[0].rsplit(" ", 1)[1])
    n_outside = int(msg.split(" outside the ground truth's time range")[0].rsplit(" ", 1)[1])
    assert n_in_gaps > 10 and n_outside == 1, msg
