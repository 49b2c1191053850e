"""``tagloc inspect`` and ``logs.inspect.inspect_log``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from logbuild import ALL_FORMATS, FORMAT_IDS, N_SCANS, T0, write_log
from tagloc_cli.cli.app import app
from tagloc_cli.logs import LogWriter, build, typestore_for
from tagloc_cli.logs.inspect import inspect_log


def _run(*args: object) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, ["inspect", *map(str, args)])
    return res.exit_code, res.stdout, res.stderr


@pytest.mark.parametrize(("fmt", "kw", "name"), ALL_FORMATS, ids=FORMAT_IDS)
def test_inspect_json_roles_for_every_format(tmp_path: Path, fmt: str, kw: dict, name: str) -> None:
    path = write_log(tmp_path / name, fmt, **kw)
    code, out, err = _run(path, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == fmt
    assert d["roles"] == {
        "scan": "/scan",
        "odom": "/odom",
        "image": "/camera/image_raw",
        "camera_info": "/camera/camera_info",
        "tf": "/tf",
        "tf_static": "/tf_static",
        "ground_truth": "/ground_truth",
    }
    topics = {t["name"]: t for t in d["topics"]}
    assert topics["/scan"]["count"] == N_SCANS
    assert topics["/scan"]["rate_hz"] == pytest.approx(10.0)
    assert topics["/scan"]["frame_ids"] == ["laser"]
    assert topics["/camera/image_raw"]["frame_ids"] == ["camera_optical_frame"]
    assert d["scan"]["beams"] == 180 and d["scan"]["fov_deg"] == pytest.approx(180.0, abs=1e-4)
    assert d["scan"]["range_max_m"] == pytest.approx(10.0)
    assert (d["camera"]["width"], d["camera"]["height"], d["camera"]["encoding"]) == (64, 48, "mono8")
    assert d["camera_info"]["fx"] == 60.0
    edges = {(e["parent"], e["child"]): e["static"] for e in d["tf_edges"]}
    assert edges == {
        ("base_link", "laser"): True,
        ("base_link", "camera_link"): True,
        ("camera_link", "camera_optical_frame"): True,
        ("odom", "base_link"): False,
    }
    assert d["verdict"] == {"replay": True, "tag_fusion": True, "evaluation": True}
    assert d["start_ns"] == T0 and err == ""


def test_inspect_table_output(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log.mcap", "mcap", image="compressed")
    code, out, err = _run(path)
    assert code == 0, err
    assert "/camera/image_raw/compressed" in out and "sensor_msgs/msg/CompressedImage" in out
    assert "camera /camera/image_raw/compressed (camera_optical_frame): 64x48, png" in out
    assert "180 beams, field of view 180.0 deg" in out
    assert "replay: ok" in out and "tag fusion: ok" in out and "evaluation: ok" in out
    assert "camera_link" in out and "static" in out and "dynamic" in out


def _poor_log(path: Path) -> None:
    """Scans and TF only: no odometry, no camera, no ground truth."""
    s = typestore_for("ros1")
    with LogWriter(path, "ros1") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/front/image_raw", "sensor_msgs/msg/Image")
        w.add_topic("/rear/image_raw", "sensor_msgs/msg/Image")
        for i in range(3):
            t = T0 + i * 50_000_000
            w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 0.1, np.ones(10), 0.1, 5.0))
            for cam in ("/front/image_raw", "/rear/image_raw"):
                w.write(cam, t, build.image(s, t, "cam", np.zeros((4, 4), np.uint8), "mono8"))


def test_inspect_verdict_lists_what_is_missing(tmp_path: Path) -> None:
    path = tmp_path / "poor.bag"
    _poor_log(path)
    res = inspect_log(path)
    assert not res.replay_ok and not res.fusion_ok
    assert ("no odometry (nav_msgs/Odometry, nor a dynamic TF from 'odom' to one base frame): replay impossible"
            in res.replay_problems)
    assert "no camera_info: tag fusion unavailable" in res.fusion_problems
    assert any(
        "ambiguous between ['/front/image_raw', '/rear/image_raw']" in p and "--image-topic" in p
        for p in res.fusion_problems
    )
    # D5: without ground truth evaluate still judges a run by map agreement: ok, and what it lacks
    assert res.evaluation_ok and res.evaluation_problems == []
    (note,) = res.evaluation_notes
    assert note.startswith("no ground truth: evaluate judges a run by map agreement only")
    assert "--ground-truth" in note
    code, out, _err = _run(path, "--image-topic", "/rear/image_raw")
    assert code == 0
    assert "replay: NOT possible" in out and "no odometry" in out
    assert "evaluation: ok\n  note: no ground truth: evaluate judges a run by map agreement" in out
    assert "camera /rear/image_raw (cam): 4x4, mono8" in out
    d = inspect_log(path, {"image": "/front/image_raw"}).to_dict()
    assert d["roles"]["image"] == "/front/image_raw" and d["scan"]["beams"] == 10


def test_inspect_warns_on_stderr(tmp_path: Path) -> None:
    s = typestore_for("mcap")
    path = tmp_path / "late.mcap"
    with LogWriter(path, "mcap") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        for i in range(3):
            t = T0 + i * 100_000_000
            w.write("/scan", t, build.laser_scan(s, t - 2_000_000_000, "l", 0.0, 0.1, [1.0], 0.1, 5.0))
    code, out, err = _run(path, "--json")
    assert code == 0
    json.loads(out)  # stdout stays pure JSON
    assert "tagloc: warning: topic '/scan': 3 message(s) whose header stamps differ" in err


def test_latched_static_tf_recorded_late_is_no_stamp_warning(tmp_path: Path) -> None:
    # D17: /tf_static stamped at start-up, recorded 5 s later (the recorder subscribed then):
    # normal for a latched topic; the same lag on /scan is still warned of.
    s = typestore_for("ros1")
    path = tmp_path / "late_static.bag"
    with LogWriter(path, "ros1") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/odom", "nav_msgs/msg/Odometry")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0 + 5_000_000_000,
                build.tf_message(s, [(T0, "base_link", "laser", (0.1, 0, 0.2), (0, 0, 0, 1))]))
        for i in range(3):
            t = T0 + 5_000_000_000 + i * 100_000_000
            w.write("/odom", t, build.odometry(s, t, "odom", "base_link", (0.01 * i, 0.0, 0.0)))
            stamp = t - 2_000_000_000 if i == 2 else t
            w.write("/scan", t, build.laser_scan(s, stamp, "laser", 0.0, 0.1, np.ones(10), 0.1, 5.0))
    res = inspect_log(path)
    assert res.roles["tf_static"] == "/tf_static"
    assert not [w for w in res.warnings if "/tf_static" in w], res.warnings
    (line,) = [w for w in res.warnings if "record time" in w]
    assert "'/scan': 1 message(s)" in line


def _not_a_log(tmp_path: Path) -> Path:
    p = tmp_path / "notes.bag"
    p.write_text("not a bag at all")
    return p


def _truncated(tmp_path: Path) -> Path:
    p = write_log(tmp_path / "cut.bag", "ros1")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _no_definition(tmp_path: Path) -> Path:
    from logbuild import _custom_type_log

    p = tmp_path / "custom"
    _custom_type_log(p)
    return p


@pytest.mark.parametrize(
    ("make", "extra", "pattern"),
    [
        (lambda tmp: tmp / "missing.bag", [], "does not exist"),
        (_not_a_log, [], "is not a ROS log"),
        (_truncated, [], "truncated or corrupted"),
        (_no_definition, ["--scan-topic", "/custom"], "has no definition"),
        (
            lambda tmp: write_log(tmp / "log", "ros2-mcap"),
            ["--odom-topic", "/wheel_odom"],
            r"topic '/wheel_odom' \(odom\) not in .*available: \['/camera/camera_info'",
        ),
        (lambda tmp: write_log(tmp / "log", "ros2-mcap"), ["--scan-topic", "/odom"], "role 'scan' needs"),
    ],
    ids=["missing", "not-a-log", "truncated", "no-definition", "absent-topic", "wrong-type"],
)
def test_bad_input_exit_2_one_line(tmp_path: Path, make, extra, pattern) -> None:  # type: ignore[no-untyped-def]
    import re

    path = make(tmp_path)
    code, out, err = _run(path, *extra)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tagloc: error: "), err
    assert re.search(pattern, lines[0]), lines[0]
    assert "Traceback" not in err and out == ""


def test_console_script_bad_log_no_traceback(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "tagloc_cli", "inspect", str(_truncated(tmp_path))],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert "cut.bag" in res.stderr and "rosbag reindex" in res.stderr


def test_inspect_finds_odometry_on_tf(tmp_path: Path) -> None:
    """No Odometry topic, but odom -> base_link on /tf (what nav2's AMCL reads): replay is ok."""
    s = typestore_for("ros1")
    path = tmp_path / "tf_odom.bag"
    with LogWriter(path, "ros1") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_link", "laser", (0.1, 0, 0.2), (0, 0, 0, 1))]))
        for i in range(3):
            t = T0 + i * 50_000_000
            w.write("/tf", t, build.tf_message(s, [(t, "odom", "base_link", (0.01 * i, 0, 0), (0, 0, 0, 1))]))
            w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 0.1, np.ones(10), 0.1, 5.0))
    res = inspect_log(path)
    assert res.replay_ok, res.replay_problems
    assert res.odometry_from_tf == "TF odom -> base_link"
    code, out, _err = _run(path)
    assert code == 0 and "odometry from TF odom -> base_link" in out


def _jarvis_like(path: Path, *, inverted_localizer: bool = False) -> Path:
    """As the real lab robot's log: no Odometry topic, odom with two dynamic children in TF
    (the base, and a map-contours frame another node publishes), the laser mounted on /tf, and
    the robot's own localization as TF map -> odom (or odom -> map, inverted)."""
    s = typestore_for("ros1")
    with LogWriter(path, "ros1") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i in range(4):
            t = T0 + i * 50_000_000
            loc = ("odom", "map") if inverted_localizer else ("map", "odom")
            w.write("/tf", t, build.tf_message(s, [
                (t, "odom", "base_footprint", (0.01 * i, 0, 0), (0, 0, 0, 1)),
                (t, "base_footprint", "laser", (0.1, 0, 0.2), (0, 0, 0, 1)),
                (t, "odom", "map_contours", (0, 0, 0), (0, 0, 0, 1)),
                (t, *loc, (14.5, 1.0, 0), (0, 0, 0, 1)),
            ]))
            w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 0.1, np.ones(10), 0.1, 5.0))
    return path


def test_inspect_several_odom_children_names_them_and_the_base(tmp_path: Path) -> None:
    path = _jarvis_like(tmp_path / "jarvis.bag")
    res = inspect_log(path)
    assert not res.replay_ok
    (line,) = [p for p in res.replay_problems if "odom" in p]
    assert "['base_footprint', 'map_contours']" in line
    assert "--base-frame base_footprint" in line and "'laser' hangs below 'base_footprint'" in line
    # The robot's own localization is reported, not used.
    assert res.localizer_tf == ["TF map -> odom (4 samples)"]
    ok = inspect_log(path, base_frame="base_footprint")
    assert ok.replay_ok, ok.replay_problems
    assert ok.odometry_from_tf == "TF odom -> base_footprint"
    code, out, _err = _run(path, "--base-frame", "base_footprint")
    assert code == 0 and "replay: ok" in out and "another localizer's output" in out
    # D22: with replay NOT possible, the localizer's edge is a note apart from the blockers
    code, out, _err = _run(path)
    assert code == 0
    block = out[out.index("replay: NOT possible"):out.index("tag fusion:")].splitlines()
    problems = [ln for ln in block if ln.startswith("  - ")]
    notes = [ln for ln in block if ln.startswith("  note: ")]
    assert len(problems) == 1 and "--base-frame base_footprint" in problems[0]
    assert notes == ["  note: TF map -> odom (4 samples): another localizer's output (what the robot "
                     "believed); replay ignores it and estimates map -> odom itself"]
    wrong = inspect_log(path, base_frame="base_link")
    assert any("--base-frame 'base_link'" in p for p in wrong.replay_problems)


def test_inspect_reports_an_inverted_localizer_edge(tmp_path: Path) -> None:
    res = inspect_log(_jarvis_like(tmp_path / "circ.bag", inverted_localizer=True), base_frame="base_footprint")
    assert res.replay_ok, res.replay_problems
    assert res.localizer_tf == ["TF odom -> map (4 samples) (inverted: map below odom)"]


def _interleaved_tf(path: Path, *, edge_goes_back: bool = False) -> Path:
    """/tf from two publishers, as on the real lab robot: odometry (odom -> base_footprint,
    25 Hz, fresh stamps) and a localizer (map -> odom, 8 Hz, stamped 0.3 s in the past when it is
    recorded). Each edge is in order; the topic's stamps jump back at every localizer message."""
    s = typestore_for("ros1")
    with LogWriter(path, "ros1") as w:
        w.add_topic("/scan", "sensor_msgs/msg/LaserScan")
        w.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        w.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latching=True)
        w.write("/tf_static", T0, build.tf_message(s, [(T0, "base_footprint", "laser", (0.1, 0, 0.2), (0, 0, 0, 1))]))
        for i in range(100):
            t = T0 + i * 40_000_000
            w.write("/tf", t, build.tf_message(s, [(t, "odom", "base_footprint", (0.01 * i, 0, 0), (0, 0, 0, 1))]))
            if i % 3 == 0 and i > 10:
                st = t - 300_000_000
                if edge_goes_back and i == 60:
                    st -= 2_000_000_000
                w.write("/tf", t, build.tf_message(s, [(st, "map", "odom", (1.0, 0, 0), (0, 0, 0, 1))]))
            if i % 4 == 0:
                w.write("/scan", t, build.laser_scan(s, t, "laser", 0.0, 0.1, np.ones(10), 0.1, 5.0))
    return path


def test_interleaved_tf_publishers_are_not_stamps_going_backwards(tmp_path: Path) -> None:
    res = inspect_log(_interleaved_tf(tmp_path / "tf.bag"))
    assert not [w for w in res.warnings if "backwards" in w], res.warnings
    assert res.replay_ok, res.replay_problems
    bad = inspect_log(_interleaved_tf(tmp_path / "bad.bag", edge_goes_back=True))
    (line,) = [w for w in bad.warnings if "backwards" in w]
    assert "'/tf'" in line and "1 message(s)" in line, line
