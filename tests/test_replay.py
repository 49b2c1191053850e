"""tagloc replay: end to end on short simulated logs, determinism, bad input, messy data."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from logbuild import room_ranges
from tagloc_cli.cli.app import app
from tagloc_cli.errors import LogError
from tagloc_cli.logs import LogWriter, build
from tagloc_cli.maps import OccupancyMap, save_map
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.replay.odometry import OdomHistory
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps
from tagloc_cli.trajectory import read_tum

runner = CliRunner()


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """35 s of the corridor world (camera at 5 Hz), its map and its tag map."""
    d = tmp_path_factory.mktemp("corridor")
    cfg = SimConfig(world="corridor", seed=7, format="ros2-mcap", speed_mps=0.6, duration_s=35.0)
    cfg.laser.range_max_m = 5.0
    cfg.camera.rate_hz = 5.0
    simulate(cfg, d / "log")
    write_world_maps("corridor", d)
    return d


def _gt_error(run_dir: Path, log: Path) -> float:
    from tagloc_cli.evaluation import evaluate_runs

    res = evaluate_runs([run_dir])
    return float(res.runs[0].metrics.position_m.mean)


def _replay(args, expect=0):
    res = runner.invoke(app, ["replay", *args, "--quiet"])
    assert res.exit_code == expect, (res.exit_code, res.output)
    return res


def test_replay_amcl_writes_the_run_folder(corridor, tmp_path):
    out = tmp_path / "run"
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out", str(out)])
    for name in ("trajectory.tum", "trajectory.csv", "odometry.tum", "run.json"):
        assert (out / name).is_file(), name
    traj = read_tum(out / "trajectory.tum")
    info = json.loads((out / "run.json").read_text())
    assert info["mode"] == "amcl" and info["seed"] == 0
    assert info["counts"]["updates"] == len(traj.stamps_ns) > 10
    assert info["counts"]["scans"] >= 300
    assert info["topics"]["scan"] == "/scan" and info["laser_range_m"] == 5.0
    assert info["params"]["max_particles"] == 2000  # nav2 default recorded
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert rows[0].startswith("stamp_ns,x_m,y_m,yaw_rad,cov_xx")
    assert len(rows) == len(traj.stamps_ns) + 1
    assert np.all(np.diff(traj.stamps_ns) > 0)
    # tracking from the first ground-truth pose keeps the error bounded on this short run
    assert _gt_error(out, corridor / "log") < 1.0
    # The start actually used (the corridor's path starts at x = 6 m), and where it came from.
    start = info["initial_pose"]
    truth = _first_truth(corridor / "log")
    assert start["kind"] == "gt" and start["source"].startswith("default")
    assert np.abs(np.array(start["pose"]) - truth).max() < 0.05 and start["pose"][0] > 5.0
    assert "'/ground_truth'" in start["pose_from"] and "first scan" in start["pose_from"]
    assert start["cov_diag"] == [0.25, 0.25, (np.pi / 12) ** 2]
    assert "initial_cov_xx" in start["cov_from"]


def _first_truth(log: Path) -> np.ndarray:
    """The log's first ground-truth pose, read here with the evaluation's reader."""
    from tagloc_cli.evaluation.ground_truth import read_log_ground_truth

    return read_log_ground_truth(log).poses[0]


def test_given_initial_pose_and_cov_are_recorded(corridor, tmp_path):
    out = tmp_path / "run"
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out", str(out),
             "--initial-pose", "6.1,0.05,0.02", "--initial-cov", "0.04,0.09,0.01"])
    start = json.loads((out / "run.json").read_text())["initial_pose"]
    assert (start["kind"], start["source"], start["pose"]) == ("pose", "--initial-pose",
                                                               [6.1, 0.05, 0.02])
    assert (start["cov_diag"], start["cov_from"]) == ([0.04, 0.09, 0.01], "--initial-cov")
    p = tmp_path / "nav2.yaml"
    p.write_text("amcl:\n  ros__parameters:\n    set_initial_pose: true\n"
                 "    initial_pose: {x: 6.2, y: -0.1, z: 0.0, yaw: 0.03}\n"
                 "    initial_cov_xx: 0.5\n")
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out",
             str(tmp_path / "file"), "--params", str(p)])
    start = json.loads((tmp_path / "file" / "run.json").read_text())["initial_pose"]
    assert start["pose"] == [6.2, -0.1, 0.03] and "--params" in start["source"]
    assert start["cov_diag"][:2] == [0.5, 0.25] and "initial_cov_xx" in start["cov_from"]


def test_same_seed_same_trajectory_bit_for_bit(corridor):
    def run(seed):
        cfg = ReplayConfig(corridor / "log", corridor / "corridor.yaml", seed=seed,
                           initial=InitialPose.parse("gt"))
        r = run_replay(cfg)
        return r.poses(), np.array([x.n_particles for x in r.records])

    a, na = run(3)
    b, nb = run(3)
    c, _ = run(4)
    assert a.tobytes() == b.tobytes() and np.array_equal(na, nb)
    assert a.shape != c.shape or a.tobytes() != c.tobytes()


def test_fused_beats_amcl_in_the_corridor(corridor, tmp_path):
    log = str(corridor / "log")
    m = str(corridor / "corridor.yaml")
    _replay([log, "--map", m, "--out", str(tmp_path / "a"), "--seed", "1"])
    _replay([log, "--map", m, "--out", str(tmp_path / "f"), "--seed", "1", "--mode", "fused",
             "--tags", str(corridor / "corridor_tags.yaml"), "--mcap-out"])
    info = json.loads((tmp_path / "f" / "run.json").read_text())
    assert info["fusion_stats"]["fixes_accepted"] > 0
    # Every fusion parameter the run used is recorded (the default update is hybrid), with the
    # tag map's family for the empty tag_family, and evaluate labels the run by that update.
    from tagloc_cli.evaluation import evaluate_runs
    from tagloc_cli.fusion import FusionParams

    fusion = info["fusion"]
    assert set(fusion) == {f.name for f in fields(FusionParams)}
    assert fusion["tag_update"] == "hybrid" and fusion["tag_family"] == "tag36h11"
    assert fusion["tag_gate_chi2"] == FusionParams().tag_gate_chi2
    assert evaluate_runs([tmp_path / "f"]).runs[0].technique == "Fused (hybrid)"
    csv = (tmp_path / "f" / "trajectory.csv").read_text().splitlines()[1:]
    assert any(r.split(",")[11] != "0" for r in csv)  # n_tags column used
    assert (tmp_path / "f" / "run.mcap").stat().st_size > 0
    e_amcl = _gt_error(tmp_path / "a", corridor / "log")
    e_fused = _gt_error(tmp_path / "f", corridor / "log")
    assert e_fused < e_amcl


@pytest.mark.parametrize("update", ["weight", "hybrid"])
def test_gated_tag_updates_run(corridor, tmp_path, update):
    out = tmp_path / update
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out", str(out),
             "--mode", "fused", "--tags", str(corridor / "corridor_tags.yaml"), "--tag-update", update])
    info = json.loads((out / "run.json").read_text())
    assert info["fusion"]["tag_update"] == update
    assert info["counts"].get("fixes_weighted", 0) > 0


def test_detector_options_share_detect_names_and_old_spelling_is_a_hidden_alias(corridor, tmp_path):
    help_text = runner.invoke(app, ["replay", "--help"], terminal_width=200).stdout
    assert "--detector" in help_text and "--quad-decimate" in help_text
    assert "--tag-detector" not in help_text and "--tag-quad-decimate" not in help_text
    out = tmp_path / "cv"
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out", str(out),
             "--mode", "fused", "--tags", str(corridor / "corridor_tags.yaml"),
             "--tag-detector", "opencv", "--quad-decimate", "1.5", "--no-refine-edges", "--nthreads", "2"])
    fusion = json.loads((out / "run.json").read_text())["fusion"]
    assert fusion["tag_detector"] == "opencv"
    assert (fusion["tag_quad_decimate"], fusion["tag_refine_edges"], fusion["tag_nthreads"]) == (1.5, False, 2)


def test_nav2_params_file_read_unchanged(corridor, tmp_path):
    p = tmp_path / "nav2.yaml"
    p.write_text("amcl:\n  ros__parameters:\n    use_sim_time: true\n    base_frame_id: base_link\n"
                 "    max_particles: 900\n    min_particles: 300\n    alpha1: 0.1\n")
    out = tmp_path / "run"
    _replay([str(corridor / "log"), "--map", str(corridor / "corridor.yaml"), "--out", str(out),
             "--params", str(p), "--alpha2", "0.05"])
    params = json.loads((out / "run.json").read_text())["params"]
    assert params["max_particles"] == 900 and params["alpha1"] == 0.1 and params["alpha2"] == 0.05


def _one_line_error(res, *needles):
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in res.output, res.output
    for n in needles:
        assert n in err[0], err[0]


def test_bad_input(corridor, tmp_path):
    log, m = str(corridor / "log"), str(corridor / "corridor.yaml")
    r = runner.invoke(app, ["replay", str(tmp_path / "nope.bag"), "--map", m, "--out", str(tmp_path / "o")])
    _one_line_error(r, "nope.bag", "does not exist")
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "o"), "--mode", "fused"])
    _one_line_error(r, "--tags")
    bad = tmp_path / "tags.yaml"
    bad.write_text("tags: [\n")
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "o"), "--mode", "fused",
                            "--tags", str(bad)])
    _one_line_error(r, "tags.yaml", "YAML")
    p = tmp_path / "p.yaml"
    p.write_text("alpha_1: 0.3\n")
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "o"), "--params", str(p)])
    _one_line_error(r, "alpha_1", "alpha1")
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "o"), "--initial-pose", "1,2"])
    _one_line_error(r, "--initial-pose")
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "o"), "--scan-topic", "/nope"])
    _one_line_error(r, "/nope")
    (tmp_path / "exists").mkdir()
    r = runner.invoke(app, ["replay", log, "--map", m, "--out", str(tmp_path / "exists")])
    _one_line_error(r, "exists", "--force")
    assert not (tmp_path / "o").exists()


def _room_map(tmp_path):
    g = np.zeros((80, 80), np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    save_map(OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0])), tmp_path / "room.yaml")
    return tmp_path / "room.yaml"


def _messy_log(path, *, with_odom=True, with_tf=True):
    """A robot in a 4 m room: scans with NaN/inf beams, an all-NaN scan, an odometry jump, a NaN
    odometry pose, a burst of scans with equal stamps, odometry starting after the first scans."""
    t0 = 1_700_000_000_000_000_000
    with LogWriter(path, "ros1") as w:
        s = w.store
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        if with_odom:
            w.add_topic("/odom", "nav_msgs/msg/Odometry")
        if with_tf:
            w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
            w.write("/tf_static", t0, build.tf_message(s, [(t0, "base_link", "laser", (0.1, 0, 0.2),
                                                             (0, 0, 0, 1))]))
        angles = np.linspace(-np.pi, np.pi, 180, endpoint=False)
        for i in range(120):
            t = t0 + i * 50_000_000
            x = 1.0 + 0.01 * i
            if with_odom and i >= 4:
                ox = x + (5.0 if i >= 80 else 0.0)  # a 5 m odometry jump at i = 80
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (ox, 2.0, 0.0)))
                if i == 30:  # a driver's NaN pose between two good ones
                    w.write("/odom", t + 1, build.odometry(s, t + 1, "odom", "base_link", (np.nan, 2.0, 0.0)))
            if i % 2 == 0:
                lx = x + 0.1
                # distance to the walls of the square room along each beam
                c, sn = np.cos(angles), np.sin(angles)
                with np.errstate(divide="ignore"):
                    tx = np.where(c > 0, (3.95 - lx) / c, np.where(c < 0, (0.05 - lx) / c, np.inf))
                    ty = np.where(sn > 0, (3.95 - 2.0) / sn, np.where(sn < 0, (0.05 - 2.0) / sn, np.inf))
                r = np.minimum(tx, ty)
                r[::7] = np.nan
                r[::11] = np.inf
                if i == 40:
                    r[:] = np.nan
                stamp = t if i != 62 else t - 100_000_000  # equal to the previous scan's stamp
                w.write("/scan", t, build.laser_scan(s, stamp, "laser", -np.pi, 2 * np.pi / 180, r, 0.05, 8.0))


def test_messy_log_is_handled_not_crashed(tmp_path):
    m = _room_map(tmp_path)
    _messy_log(tmp_path / "messy.bag")
    out = tmp_path / "run"
    res = runner.invoke(app, ["replay", str(tmp_path / "messy.bag"), "--map", str(m), "--out", str(out),
                              "--initial-pose", "1.0,2.0,0.0", "--update-min-d", "0.02", "--quiet"])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "run.json").read_text())
    counts = info["counts"]
    assert counts["scan_all_invalid"] == 1
    assert counts["odom_jump"] == 1
    assert counts["odom_not_finite"] == 1
    assert counts["scan_backwards"] >= 1
    assert counts["updates"] > 5
    assert any("jumped" in w for w in info["warnings"])
    est = read_tum(out / "trajectory.tum")
    # the jump was a reset, not motion: the estimate stays in the room
    assert np.all(est.poses[:, 0] < 4.0)


def test_missing_odometry_or_tf_is_a_clear_error(tmp_path):
    m = _room_map(tmp_path)
    _messy_log(tmp_path / "no_odom.bag", with_odom=False)
    r = runner.invoke(app, ["replay", str(tmp_path / "no_odom.bag"), "--map", str(m), "--out",
                            str(tmp_path / "o"), "--initial-pose", "1,2,0"])
    _one_line_error(r, "odom")
    _messy_log(tmp_path / "no_tf.bag", with_tf=False)
    r = runner.invoke(app, ["replay", str(tmp_path / "no_tf.bag"), "--map", str(m), "--out",
                            str(tmp_path / "o"), "--initial-pose", "1,2,0"])
    _one_line_error(r, "laser")


def test_odom_history_interpolates_and_refuses_gaps():
    h = OdomHistory()
    h.push(0, np.array([0.0, 0.0, 3.0]))
    h.push(100, np.array([1.0, 2.0, -3.0]))
    h.push(100, np.array([1.0, 2.0, -3.0]))  # burst with an equal stamp: kept once
    mid = h.at(50, 1000)
    assert mid is not None
    np.testing.assert_allclose(mid[:2], [0.5, 1.0])
    assert abs(abs(mid[2]) - np.pi) < 1e-9  # shortest arc across ±pi
    assert h.at(150, 1000) is None
    assert h.at(50, 10) is None  # a gap longer than allowed




def _mount_log(path, *, upside_down: bool, clockwise: bool = False, range_max_m: float = 8.0,
               odom: str = "topic"):
    """A robot driving along y = 1 m in an off-centre line of a 4 m x 3 m room; the laser is level
    or rolled by pi (mounted upside down), and scans counter-clockwise or clockwise (a negative
    angle_increment, as some drivers publish). The ranges are what each mounting measures.
    ``odom``: "topic" (/odom), "tf" (odom -> base_link on /tf only), "tf_late" (the same, recorded
    in bursts 2 s after its stamps) or "tf_footprint" (odom -> base_footprint on /tf,
    base_footprint -> base_link static)."""
    t0 = 1_700_000_000_000_000_000
    laser_xy = np.array([0.1, 0.0])
    q = (1.0, 0.0, 0.0, 0.0) if upside_down else (0.0, 0.0, 0.0, 1.0)  # xyzw: roll pi / identity
    step = 2 * np.pi / 240
    angle_min, inc = (np.pi - step, -step) if clockwise else (-np.pi, step)
    angles = angle_min + inc * np.arange(240)
    with LogWriter(path, "ros1") as w:
        s = w.store
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        if odom == "topic":
            w.add_topic("/odom", "nav_msgs/msg/Odometry")
        else:
            w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        static = [(t0, "base_link", "laser", (0.1, 0, 0.2), q)]
        if odom == "tf_footprint":
            static.append((t0, "base_footprint", "base_link", (0.0, 0.0, 0.05), (0, 0, 0, 1)))
        w.write("/tf_static", t0, build.tf_message(s, static))
        for i in range(60):
            t = t0 + i * 100_000_000
            x, y, yaw = 1.0 + 0.025 * i, 1.0, 0.1 * np.sin(0.2 * i)
            if odom == "topic":
                w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (x, y, yaw)))
            else:
                child = "base_footprint" if odom == "tf_footprint" else "base_link"
                qz = (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))
                z = -0.05 if odom == "tf_footprint" else 0.0
                # "tf_late": recorded in bursts, each 2 s after its stamps (as real logs have it)
                rec = t0 + (i // 20 + 1) * 2_000_000_000 if odom == "tf_late" else t
                w.write("/tf", rec, build.tf_message(s, [(t, "odom", child, (x, y, z), qz)]))
            lx = x + np.cos(yaw) * laser_xy[0]
            ly = y + np.sin(yaw) * laser_xy[0]
            # upside down, the beam at laser angle a looks along base angle -a
            r = room_ranges(lx, ly, yaw, -angles if upside_down else angles)
            w.write("/scan", t, build.laser_scan(s, t, "laser", angle_min, inc, r, 0.05, range_max_m))


def _rect_map(tmp_path):
    g = np.zeros((60, 80), np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    save_map(OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0])), tmp_path / "rect.yaml")
    return tmp_path / "rect.yaml"


def test_upside_down_or_clockwise_laser_is_placed_by_its_tf(tmp_path):
    _rect_map(tmp_path)
    finals = []
    for flipped, clockwise in ((False, False), (True, False), (False, True), (True, True)):
        log = tmp_path / f"mount_{flipped}_{clockwise}.bag"
        _mount_log(log, upside_down=flipped, clockwise=clockwise)
        out = tmp_path / f"run_{flipped}_{clockwise}"
        # started 0.3 m off in y: the laser has to pull the estimate back to y = 1 m (a mirrored
        # scan would pull it towards y = 2 m)
        res = runner.invoke(app, ["replay", str(log), "--map", str(tmp_path / "rect.yaml"), "--out", str(out),
                                  "--initial-pose", "1.0,1.3,0.0", "--update-min-d", "0.05", "--quiet",
                                  "--seed", "1"])
        assert res.exit_code == 0, res.output
        est = read_tum(out / "trajectory.tum")
        i = (est.stamps_ns - 1_700_000_000_000_000_000) / 100_000_000
        truth = np.column_stack([1.0 + 0.025 * i, np.ones_like(i), 0.1 * np.sin(0.2 * i)])
        finals.append(np.abs(est.poses - truth)[len(i) // 2:].mean(axis=0))
    for err_x, err_y, err_yaw in finals:
        assert err_x < 0.05 and err_y < 0.05 and err_yaw < 0.05


def test_a_scan_range_max_of_zero_is_warned_about_and_worked_around(tmp_path):
    """A driver publishing range_max 0: the readings are kept, laser_max_range (nav2's 100 m by
    default) is taken as the maximum, the run says so once, and the laser still localizes."""
    m = _rect_map(tmp_path)
    log = tmp_path / "rmax0.bag"
    _mount_log(log, upside_down=False, range_max_m=0.0)
    res = runner.invoke(app, ["replay", str(log), "--map", str(m), "--initial-pose", "1.0,1.3,0.0",
                              "--update-min-d", "0.05", "--quiet", "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["counts"]["scan_bad_range_max"] == info["counts"]["scans"] - info["counts"].get(
        "scans_after_last_odom", 0)
    assert "scans_unweighted" not in info["counts"]
    assert any("range_max 0.0 m" in w and "laser_max_range (100 m)" in w for w in info["warnings"])
    est = read_tum(tmp_path / "run" / "trajectory.tum")
    assert abs(est.poses[-1, 1] - 1.0) < 0.05  # the laser pulled the 0.3 m initial offset back


def test_odometry_comes_from_tf_when_the_log_has_no_odom_topic(tmp_path):
    """As nav2's AMCL: odom -> base on /tf is the odometry (directly, or through a static
    base_footprint -> base_link); the run equals the one from an Odometry topic."""
    m = _rect_map(tmp_path)
    base = ["--map", str(m), "--initial-pose", "1.0,1.3,0.0", "--update-min-d", "0.05", "--quiet", "--seed", "3"]
    runs = {}
    for kind in ("topic", "tf", "tf_footprint", "tf_late"):
        log = tmp_path / f"{kind}.bag"
        _mount_log(log, upside_down=False, odom=kind)
        out = tmp_path / f"run_{kind}"
        extra = ["--base-frame", "base_link"] if kind == "tf_footprint" else []
        res = runner.invoke(app, ["replay", str(log), *base, *extra, "--out", str(out)])
        assert res.exit_code == 0, res.output
        runs[kind] = (read_tum(out / "trajectory.tum"), json.loads((out / "run.json").read_text()))
    ref, _ = runs["topic"]
    for kind in ("tf", "tf_footprint", "tf_late"):
        est, info = runs[kind]
        np.testing.assert_array_equal(est.stamps_ns, ref.stamps_ns)
        np.testing.assert_allclose(est.poses, ref.poses, atol=1e-9)
        assert info["topics"]["odom"] == "/tf" and info["topics"]["odom_from_tf"].startswith("TF odom -> ")
    # odom -> base_footprint, and the scans' base_link hangs below it: found without --base-frame
    res = runner.invoke(app, ["replay", str(tmp_path / "tf_footprint.bag"), *base, "--out", str(tmp_path / "fp")])
    assert res.exit_code == 0, res.output
    # a wrong odom frame: one line naming what was looked for and what the log has
    res = runner.invoke(app, ["replay", str(tmp_path / "tf.bag"), *base, "--odom-frame", "world",
                              "--out", str(tmp_path / "bad")])
    _one_line_error(res, "no dynamic TF from 'world'")
    assert not (tmp_path / "bad").exists()


def test_a_replay_collects_young_objects_less_often_and_restores_the_collector(tmp_path, monkeypatch):
    """While a replay runs, the collector's young threshold is GC_YOUNG_THRESHOLD; the thresholds
    are restored after it (and after a failure), nested scopes restore at the end of the
    outermost, and a collector switched off (threshold 0) stays off."""
    import gc

    from tagloc_cli.replay import loop

    old = gc.get_threshold()
    try:
        gc.set_threshold(700, 11, 12)
        seen = []
        real = loop._first_stamp

        def spy(reader, role):
            seen.append(gc.get_threshold())
            return real(reader, role)

        monkeypatch.setattr(loop, "_first_stamp", spy)
        m = _room_map(tmp_path)
        _messy_log(tmp_path / "messy.bag")
        cfg = ReplayConfig(tmp_path / "messy.bag", m, initial=InitialPose.parse("1.0,2.0,0.0"),
                           params={"update_min_d": 0.02})
        assert len(run_replay(cfg).records) > 5
        assert seen == [(loop.GC_YOUNG_THRESHOLD, 11, 12)] and gc.get_threshold() == (700, 11, 12)
        missing = ReplayConfig(tmp_path / "nope.bag", m)
        with pytest.raises(LogError):
            run_replay(missing)
        assert gc.get_threshold() == (700, 11, 12)
        with loop.fewer_collections():
            with loop.fewer_collections():
                assert gc.get_threshold() == (loop.GC_YOUNG_THRESHOLD, 11, 12)
            assert gc.get_threshold() == (loop.GC_YOUNG_THRESHOLD, 11, 12)
        assert gc.get_threshold() == (700, 11, 12)
        gc.set_threshold(0, 11, 12)
        with loop.fewer_collections():
            assert gc.get_threshold() == (0, 11, 12)
        assert gc.get_threshold() == (0, 11, 12)
    finally:
        gc.set_threshold(*old)
