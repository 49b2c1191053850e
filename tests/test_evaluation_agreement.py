"""Map agreement, suspect segments and tag events: judging a run without ground truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from logbuild import room_ranges
from tagloc_cli.cli.app import app
from tagloc_cli.evaluation import evaluate_runs
from tagloc_cli.evaluation.agreement import ScanBatch, perturb_poses, scan_agreement, summary
from tagloc_cli.evaluation.suspects import find_suspects, suspect_rule
from tagloc_cli.evaluation.tag_events import tag_events
from tagloc_cli.logs import LogWriter, build
from tagloc_cli.maps import OccupancyMap, load_map, save_map
from tagloc_cli.trajectory.run_csv import read_run_csv

runner = CliRunner()
T0 = 1_700_000_000_000_000_000
N = 80  # 8 s at 10 Hz
ANGLES = -np.pi + (2 * np.pi / 240) * np.arange(240)


def _ranges(x: float, y: float, yaw: float, angles: np.ndarray) -> np.ndarray:
    """Ranges to the inner walls of a 4 m x 3 m room, 0.025 m in (its walls are 0.05 m thick)."""
    return room_ranges(x, y, yaw, angles, inset_m=0.025)


def _truth(i: np.ndarray) -> np.ndarray:
    i = np.asarray(i, dtype=np.float64)
    return np.column_stack([1.0 + 0.025 * i, 1.0 + 0.0 * i, 0.1 * np.sin(0.2 * i)])


def _room(tmp: Path) -> Path:
    g = np.zeros((60, 80), np.int8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = 100
    save_map(OccupancyMap(g, 0.05, np.array([0.0, 0.0, 0.0])), tmp / "room.yaml")
    return tmp / "room.yaml"


def _log(path: Path, *, upside_down: bool = False, localizer_dx_m: float | None = None) -> Path:
    """A robot driving along y = 1 m in the room, laser 0.1 m ahead (level or upside down); no
    ground truth. ``localizer_dx_m``: an onboard localizer's TF map -> odom, that far along x."""
    q = (1.0, 0.0, 0.0, 0.0) if upside_down else (0.0, 0.0, 0.0, 1.0)
    with LogWriter(path, "ros1") as w:
        s = w.store
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        if localizer_dx_m is not None:
            w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0.1, 0, 0.2), q)]))
        for i, (x, y, yaw) in enumerate(_truth(np.arange(N))):
            t = T0 + i * 100_000_000
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (x, y, yaw)))
            if localizer_dx_m is not None:  # dynamic (one message per step), not the identity
                w.write("/tf", t, build.tf_message(s, [(t, "map", "odom", (localizer_dx_m, 0, 0), (0, 0, 0, 1))]))
            lx, ly = x + 0.1 * np.cos(yaw), y + 0.1 * np.sin(yaw)
            r = _ranges(lx, ly, yaw, -ANGLES if upside_down else ANGLES)
            w.write("/scan", t, build.laser_scan(s, t, "laser", -np.pi, 2 * np.pi / 240, r, 0.05, 8.0))
    return path


def _run(folder: Path, log: Path, room: Path, poses: np.ndarray, *, fix_log=None,
         cov_xx: np.ndarray | None = None) -> Path:
    """A run folder as replay writes it, with the poses given (one per scan)."""
    folder.mkdir()
    k = poses.shape[0]
    cov_xx = np.full(k, 0.01) if cov_xx is None else cov_xx
    rows = ["stamp_ns,x_m,y_m,yaw_rad,cov_xx,cov_xy,cov_yy,cov_yawyaw,n_particles,n_eff,reason,"
            "n_tags,tag_ids,segment,w_fast_w_slow"]
    for i, (x, y, a) in enumerate(poses):
        rows.append(f"{T0 + i * 100_000_000},{x:.6f},{y:.6f},{a:.6f},{cov_xx[i]:.6g},0,0.01,0.001,"
                    f"500,500,gate,0,,,{1.0 - 0.01 * i:.6g}")
    (folder / "trajectory.csv").write_text("\n".join(rows) + "\n")
    odo = _truth(np.arange(k))
    (folder / "odometry.tum").write_text("".join(
        f"{(T0 + i * 100_000_000) / 1e9:.9f} {x:.9f} {y:.9f} 0 0 0 {np.sin(a / 2):.9f} {np.cos(a / 2):.9f}\n"
        for i, (x, y, a) in enumerate(odo)))
    rj = {"mode": "fused" if fix_log is not None else "amcl",
          "log": {"path": str(log), "abspath": str(log.resolve())}, "map": str(room.resolve()),
          "topics": {"scan": "/scan", "odom": "/odom"}, "params": {"laser_max_range": 100.0},
          "fusion": {"tag_update": "hybrid"} if fix_log is not None else None,
          "fusion_stats": {"fix_log": fix_log or []}}
    (folder / "run.json").write_text(json.dumps(rj))
    return folder


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("agree")
    return d, _room(d), _log(d / "room.bag")


# --------------------------------------------------------------------------- the math


def _batch(poses: np.ndarray) -> ScanBatch:
    k = poses.shape[0]
    r = np.stack([_ranges(x + 0.1 * np.cos(a), y + 0.1 * np.sin(a), a, ANGLES) for x, y, a in poses])
    r[:, :5] = np.nan  # invalid readings are not end points
    r[:, 5] = 9.0  # beyond range_max: not an end point either
    return ScanBatch(r, np.tile(ANGLES, (k, 1)), np.tile([0.1, 0.0, 0.0], (k, 1)),
                     np.full(k, 0.05), np.full(k, 8.0))


def test_agreement_is_high_at_the_true_pose_and_drops_when_perturbed(tmp_path):
    occ = load_map(_room(tmp_path))
    truth = _truth(np.arange(20))
    b = _batch(truth)
    good = scan_agreement(occ, truth, b)
    assert np.all(good.n_valid == 240 - 6)
    assert np.all(good.agreement > 0.97) and np.all(good.mean_dist_m < 0.05)
    bad = scan_agreement(occ, perturb_poses(truth, 0.3, np.radians(5), np.random.default_rng(1)), b)
    assert np.all(bad.agreement < good.agreement - 0.3)
    assert np.all(bad.mean_dist_m > good.mean_dist_m)
    # a stricter distance never gives more agreement; all beams invalid gives NaN, not 0
    strict = scan_agreement(occ, truth, b, agreement_dist_m=0.01)
    assert np.all(strict.agreement <= good.agreement)
    none = ScanBatch(np.full((1, 240), np.nan), b.angles_rad[:1], b.laser_in_base[:1],
                     b.range_min_m[:1], b.range_max_m[:1])
    nan = scan_agreement(occ, truth[:1], none)
    assert np.isnan(nan.agreement[0]) and nan.n_valid[0] == 0


def test_perturbation_is_seeded_and_has_the_asked_size():
    p = np.zeros((50, 3))
    a = perturb_poses(p, 0.3, 0.1, np.random.default_rng(3))
    assert np.array_equal(a, perturb_poses(p, 0.3, 0.1, np.random.default_rng(3)))
    assert np.allclose(np.hypot(a[:, 0], a[:, 1]), 0.3) and np.allclose(np.abs(a[:, 2]), 0.1)


def test_summary_share_below_is_time_weighted():
    s = summary(np.array([1.0, 0.2, np.nan, 1.0]), below=0.5, weights=np.array([1.0, 3.0, 5.0, 1.0]))
    assert s["n"] == 3 and s["share_below"] == pytest.approx(0.6) and s["min"] == 0.2


def test_suspects_find_a_dip_and_a_spread_blowup_against_the_runs_own_level():
    t = T0 + np.arange(300) * 100_000_000  # 30 s at 10 Hz
    rng = np.random.default_rng(0)
    a = 0.8 + 0.02 * rng.standard_normal(300)  # a cluttered building: typical 0.8, not 1
    a[100:150] = 0.4  # 5 s lost
    a[200:210] = 0.4  # 1 s: too short for --min-suspect-s 2
    spread = np.full(300, 0.1)
    spread[250:280] = 3.0  # 3 s of an exploded cloud
    found, rule = find_suspects(t, a, spread, min_suspect_s=2.0)
    assert rule.typical_agreement == pytest.approx(0.8, abs=0.02)
    assert [(round(s.start_s, 1), round(s.end_s, 1), s.signals) for s in found] == [
        (10.0, 15.0, ("agreement",)), (25.0, 28.0, ("spread",))]
    assert "0.40" in found[0].evidence(rule) and "3.00 m" in found[1].evidence(rule)
    # the same dip in a run whose level is 0.45 is no dip
    quiet, _ = find_suspects(t, np.full(300, 0.45) + 0.0 * a, np.full(300, 0.1))
    assert quiet == []


def test_the_typical_level_ignores_a_lost_start_with_a_wide_cloud():
    a = np.r_[np.full(40, 0.3), np.full(60, 0.95)]
    spread = np.r_[np.full(40, 5.0), np.full(60, 0.1)]
    rule = suspect_rule(a, spread)
    assert rule.typical_agreement == pytest.approx(0.95)
    assert rule.agreement_threshold == pytest.approx(0.95 * 2 / 3)


def test_tag_events_kind_and_innovation_against_the_prediction():
    st = T0 + np.arange(3) * 100_000_000
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    odom = np.array([[5.0, 5.0, 0.0], [5.5, 5.0, 0.0], [6.0, 5.0, 0.0]])
    log = [{"stamp_ns": int(st[1]), "tags": [3], "pose": [0.5, 0.3, 0.1], "accepted": True, "action": "accept"},
           {"stamp_ns": int(st[2]), "tags": [4], "pose": [3.0, 0.0, 0.0], "accepted": False, "action": "reject"},
           {"stamp_ns": int(st[2]), "tags": [5], "pose": [1.5, 0.0, 0.0], "accepted": True, "action": "lost"}]
    ev = tag_events(log, st, poses, odom)
    assert ev.kind == ["accepted", "rejected", "injected"]
    # predictions: update 0's pose + 0.5 m of odometry = (0.5, 0); update 1's + 0.5 m = (1.5, 0)
    assert np.allclose(ev.innovation_m, [0.3, 1.5, 0.0]) and np.allclose(ev.innovation_yaw_rad, [0.1, 0, 0])
    assert ev.counts() == {"accepted": 1, "rejected": 1, "injected": 1}


def test_older_run_csv_without_the_ratio_column_reads_nan(tmp_path):
    p = tmp_path / "trajectory.csv"
    p.write_text("stamp_ns,x_m,y_m,yaw_rad\n1,0,0,0\n2,1,0,0\n")
    assert np.all(np.isnan(read_run_csv(p).w_ratio))
    p.write_text("stamp_ns,x_m,y_m,yaw_rad,w_fast_w_slow\n1,0,0,0,\n2,1,0,0,0.5\n")
    r = read_run_csv(p).w_ratio
    assert np.isnan(r[0]) and r[1] == 0.5


# --------------------------------------------------------------------------- the command


def _evaluate(*args: str):
    return runner.invoke(app, ["evaluate", *args, "--quiet"])


def test_run_without_ground_truth_is_judged_and_its_lost_half_flagged(world, tmp_path):
    _, room, log = world
    poses = _truth(np.arange(N))
    poses[40:, 1] += 0.4  # lost sideways for the last 4 s
    fixes = [{"stamp_ns": T0 + 50 * 100_000_000, "tags": [1], "pose": [2.25, 1.0, 0.0],
              "accepted": False, "action": "reject"}]
    run = _run(tmp_path / "run", log, room, poses, fix_log=fixes)
    out = tmp_path / "report"
    res = _evaluate(str(run), "--out", str(out), "--min-suspect-s", "1")
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    ag = m["runs"][0]["agreement"]
    assert m["runs"][0]["metrics"] is None and ag["summary"]["agreement"]["p10"] < 0.5
    assert ag["summary"]["w_fast_w_slow"]["min"] == pytest.approx(0.21)
    [sus] = ag["suspects"]
    assert sus["signals"] == ["agreement"] and sus["start_s"] == pytest.approx(4.0)
    assert sus["end_s"] == pytest.approx(8.0)
    assert ag["tag_events"][0]["kind"] == "rejected"
    rows = (out / "errors.csv").read_text().splitlines()
    assert rows[0].split(",")[6] == "agreement" and len(rows) == N + 1
    first, last = rows[1].split(","), rows[-1].split(",")
    assert first[3] == "" and float(first[6]) > 0.95 and first[-1] == "0" and last[-1] == "1"
    assert (out / "timeline_run.png").stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "Suspect segments" in md and "Rank (agreement)" in md and "1 rejected" in md


def test_upside_down_laser_is_placed_as_replay_places_it(world, tmp_path):
    _, room, _ = world
    log = _log(tmp_path / "flipped.bag", upside_down=True)
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    j = evaluate_runs([run]).runs[0].judgement
    assert np.nanmin(j.agreement) > 0.95 and j.suspects == []


def test_ranking_by_agreement(world, tmp_path):
    _, room, log = world
    good = _run(tmp_path / "good", log, room, _truth(np.arange(N)))
    off = _truth(np.arange(N))
    off[:, 0] += 0.2
    bad = _run(tmp_path / "bad", log, room, off)
    comp = {r["run"]: r for r in evaluate_runs([bad, good]).comparison()}
    assert comp["good"]["rank_agreement"] == 1 and comp["bad"]["rank_agreement"] == 2
    assert comp["good"]["rank_error"] is None  # no ground truth: no error rank


def test_moved_log_says_where_it_was_and_log_points_at_it(world, tmp_path):
    _, room, log = world
    moved = tmp_path / "was.bag"
    shutil.copy(log, moved)
    run = _run(tmp_path / "run", moved, room, _truth(np.arange(N)))
    moved.unlink()
    res = _evaluate(str(run), "--out", str(tmp_path / "r1"))
    assert res.exit_code == 2 and str(moved.resolve()) in res.output and "--log" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert evaluate_runs([run], log_path=log).runs[0].judgement.log_path == str(log)


def test_another_log_than_the_runs_is_warned_of_naming_both(world, tmp_path):
    # D7: --log (or --ground-truth) of another recording scored the run against it in silence.
    from tagloc_cli.evaluation.ground_truth import GroundTruthSource, other_logs
    from tagloc_cli.evaluation.run_folder import load_run

    _, room, log = world
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    rj = json.loads((run / "run.json").read_text())
    rj["log"]["size_bytes"] = log.stat().st_size  # as replay records it
    (run / "run.json").write_text(json.dumps(rj))
    other = _log(tmp_path / "other.bag", localizer_dx_m=0.5)  # another recording, same clock
    res = _evaluate(str(run), "--log", str(other), "--out", str(tmp_path / "r"))
    assert res.exit_code == 0, res.output
    [w] = [ln for ln in res.stderr.splitlines() if "warning" in ln]
    assert "--log" in w and str(other) in w and str(log.resolve()) in w
    assert f"({other.stat().st_size} bytes)" in w and f"({log.stat().st_size} bytes" in w
    # The same recording under another name (moved, copied) is no other log.
    copy = tmp_path / "copy.bag"
    shutil.copy(log, copy)
    assert evaluate_runs([run], log_path=copy).warnings == []
    # A ground-truth log that is not the run's is said too, once even when also given as --log.
    data = load_run(run)
    [w] = other_logs(data, GroundTruthSource("log", path=str(other)), other, reads_log=True)
    assert w.startswith(f"--ground-truth log {str(other)!r}")
    assert other_logs(data, GroundTruthSource("log", path=str(log)), None, reads_log=True) == []


def test_another_map_is_warned_about_with_both_checksums(world, tmp_path):
    _, room, log = world
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    other = tmp_path / "other"
    other.mkdir()
    g = load_map(room).grid.copy()
    g[30, 10:30] = 100  # a wall the run's map does not have
    save_map(OccupancyMap(g, 0.05, np.zeros(3)), other / "room.yaml")
    [w] = evaluate_runs([run], map_path=other / "room.yaml").warnings
    assert "is not the map the run used" in w and w.count("sha256") == 2 and str(room.resolve()) in w
    same = tmp_path / "copy"
    shutil.copytree(room.parent, same, ignore=shutil.ignore_patterns("*.bag", "r", "run*", "other", "copy"))
    assert evaluate_runs([run], map_path=same / "room.yaml").warnings == []


def test_no_scan_at_the_runs_stamps_is_a_clear_error(world, tmp_path):
    _, room, log = world
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    csv = run / "trajectory.csv"
    lines = csv.read_text().splitlines()
    # every stamp 1 ms late: this log is not the one the run was replayed from
    csv.write_text("\n".join([lines[0]] + [str(int(r.split(",", 1)[0]) + 1_000_000) + "," + r.split(",", 1)[1]
                                           for r in lines[1:]]) + "\n")
    res = _evaluate(str(run), "--out", str(tmp_path / "r"))
    assert res.exit_code == 2 and "has no scan on '/scan'" in res.output and "--log" in res.output
    res = _evaluate(str(run), "--out", str(tmp_path / "r3"), "--agreement-dist", "0")
    assert res.exit_code == 2 and "--agreement-dist" in res.output


def test_replay_records_the_ratio_and_evaluate_uses_the_runs_map(world, tmp_path):
    _, room, log = world
    out = tmp_path / "run"
    res = runner.invoke(app, ["replay", str(log), "--map", str(room), "--out", str(out), "--quiet",
                              "--initial-pose", "1.0,1.0,0.0", "--update-min-d", "0.05", "--max-particles",
                              "300", "--min-particles", "100", "--recovery-alpha-slow", "0.001",
                              "--recovery-alpha-fast", "0.1"])
    assert res.exit_code == 0, res.output
    t = read_run_csv(out / "trajectory.csv")
    assert t.columns[-1] == "w_fast_w_slow" and np.isfinite(t.w_ratio).all() and np.ptp(t.w_ratio) > 0
    j = evaluate_runs([out]).runs[0].judgement
    assert j.map_path == str(room.resolve()) and np.nanmean(j.agreement) > 0.9


def test_tf_odometry_base_frame_is_read_from_run_json():
    from tagloc_cli.evaluation.scan_source import tf_odometry_base

    assert tf_odometry_base("TF odom -> base_footprint") == "base_footprint"
    assert tf_odometry_base("TF odom -> a (+ static a -> base_link)") == "base_link"
    assert tf_odometry_base(None) is None and tf_odometry_base("/odom") is None


def test_what_the_tags_last_said_holds_and_becomes_a_suspect_signal():
    from tagloc_cli.evaluation.tag_check import TagCheck

    st = T0 + np.arange(100) * 100_000_000  # 10 s
    fixes = T0 + np.array([5, 40, 75]) * 100_000_000
    tc = TagCheck(fixes, np.array([0.01, 18.0, 0.02]), np.zeros(3), np.array([False, True, False]), "t.yaml")
    held = tc.held(st)
    # held from the last agreeing fix (0.5 s) through the contradiction (4.0 s) to the next agreeing one
    assert not held[:6].any() and held[6:75].all() and not held[75:].any()
    found, _ = find_suspects(st, np.full(100, 0.99), np.full(100, 0.1), tags_disagree=held)
    assert [(s.start_s, round(s.end_s, 6), s.signals) for s in found] == [(0.6, 7.5, ("tags",))]
    # a disagreeing first fix counts back to the start; no fix after the last one: nothing after
    first = TagCheck(fixes, np.array([18.0, 0.01, 0.02]), np.zeros(3), np.array([True, False, False]), "t.yaml")
    assert first.held(st)[:40].all() and not first.held(st)[40:].any()


def test_tags_on_a_log_without_images_is_a_clear_error(world, tmp_path):
    _, room, log = world
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    tags = tmp_path / "tags.yaml"
    tags.write_text("family: tag36h11\ndefault_size_m: 0.2\ntags:\n- id: 0\n  position: [1.0, 0.0, 0.5]\n"
                    "  orientation: [0.0, 0.0, 0.0, 1.0]\n")
    res = _evaluate(str(run), "--out", str(tmp_path / "r"), "--tags", str(tags))
    assert res.exit_code == 2 and "--tags" in res.output and "no image topic" in res.output


def test_tags_and_scans_share_one_reader_and_one_tf_pass(world, tmp_path, monkeypatch):
    """With --tags the scans and the tags' images are read through one open log: its TF is read
    once (a compressed bag's chunks decompressed once), not once for each."""
    from logbuild import N_SCANS, odom_pose, write_log
    from tagloc_cli.evaluation.judge import judge_run
    from tagloc_cli.evaluation.run_folder import load_run
    from tagloc_cli.logs import tf_pass

    _, room, _ = world
    log = write_log(tmp_path / "camera.bag", "ros1")  # scans, odometry, TF, images, camera_info
    run = _run(tmp_path / "run", log, room, np.array([odom_pose(i) for i in range(N_SCANS)]))
    tags = tmp_path / "tags.yaml"
    tags.write_text("family: tag36h11\ndefault_size_m: 0.2\ntags:\n- id: 0\n  position: [9.0, 0.0, 0.5]\n"
                    "  orientation: [0.0, 0.0, 0.0, 1.0]\n")
    passes = []
    real = tf_pass.read_tf
    monkeypatch.setattr(tf_pass, "read_tf", lambda reader, keep: passes.append(reader) or real(reader, keep))
    j = judge_run(load_run(run), log, room, tags_path=tags)
    assert j.tag_check is not None and np.isfinite(j.agreement).all()
    assert len(passes) == 1
    assert any("no tag of" in w for w in j.warnings)  # the images were read: no tag in them
    assert j.summary() is j.summary()  # computed once, however many parts of the report ask


def test_a_tag_map_in_another_frame_is_warned_of_once_and_checked_as_map_poses(world, tmp_path):
    """evaluate --tags takes the tag map's poses as the run's map poses whatever frame it names
    (no transform between frames): one warning naming the file and both frames, not a refusal;
    none for 'map' (or ROS 1's '/map')."""
    from logbuild import N_SCANS, odom_pose, write_log
    from tagloc_cli.evaluation.judge import judge_run
    from tagloc_cli.evaluation.run_folder import load_run

    _, room, _ = world
    log = write_log(tmp_path / "camera.bag", "ros1")
    run = load_run(_run(tmp_path / "run", log, room, np.array([odom_pose(i) for i in range(N_SCANS)])))
    body = ("family: tag36h11\ndefault_size_m: 0.2\ntags:\n- id: 0\n  position: [9.0, 0.0, 0.5]\n"
            "  orientation: [0.0, 0.0, 0.0, 1.0]\n")
    judged = {}
    for name, file in (("map", "tags_map.yaml"), ("/map", "tags_slash.yaml"), ("world", "tags_world.yaml")):
        tags = tmp_path / file
        tags.write_text(f"frame_id: {name}\n" + body)
        judged[name] = (tags, judge_run(run, log, room, tags_path=tags))
    for name in ("map", "/map"):
        assert not [w for w in judged[name][1].warnings if "frame_id" in w], name
    tags, j = judged["world"]
    assert [w for w in j.warnings if "frame_id" in w] == [
        f"tag map {tags}: frame_id 'world' is not the run's map frame 'map'; its poses are used "
        "as 'map' poses"]
    assert j.tag_check is not None


def test_a_run_without_ground_truth_or_map_says_what_to_pass(world, tmp_path):
    from tagloc_cli.errors import EvaluationError

    _, room, log = world
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    rj = json.loads((run / "run.json").read_text())
    rj.pop("map")
    (run / "run.json").write_text(json.dumps(rj))
    with pytest.raises(EvaluationError, match=r"run\.json names no map; pass --map"):
        evaluate_runs([run])
    assert evaluate_runs([run], map_path=room).runs[0].judgement is not None


def test_no_ground_truth_with_the_onboard_localizer_as_reference(world, tmp_path):
    """A log without ground truth but with the robot's own localizer: judged by the map, and
    compared with the localizer (agreement with it, reported apart)."""
    _, room, _ = world
    log = _log(tmp_path / "loc.bag", localizer_dx_m=0.05)
    run = _run(tmp_path / "run", log, room, _truth(np.arange(N)))
    out = tmp_path / "report"
    res = _evaluate(str(run), "--out", str(out), "--reference", "log", "--reference-align", "none")
    assert res.exit_code == 0, res.output
    r = json.loads((out / "metrics.json").read_text())["runs"][0]
    assert r["metrics"] is None and r["agreement"]["summary"]["agreement"]["mean"] > 0.95
    diff = r["onboard_agreement"]["position_difference_m"]
    assert diff["mean"] == pytest.approx(0.05, abs=1e-6)
