"""run.mcap (--mcap-out): streamed while replaying, read back with the mcap library and rosbags'
deserializer: topics, counts, schemas, the TF chain, the paths and errors, tags and fixes, the
shipped Foxglove layout, and nothing left behind when a replay fails."""

from __future__ import annotations

import json
import math
import tomllib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from tagloc_cli import geometry as geo
from tagloc_cli.cli.app import app
from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
from tagloc_cli.logs import open_log
from tagloc_cli.logs.typestores import ros2_typestore
from tagloc_cli.maps import load_map
from tagloc_cli.replay import InitialPose, ReplayConfig, replay_to_folder, run_replay
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps
from tagloc_cli.tagmap import load_tagmap
from tagloc_cli.trajectory import read_tum

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
PER_UPDATE = ["/tf", "/tagloc/scan", "/tagloc/pose", "/tagloc/particles", "/tagloc/ground_truth/pose",
              "/tagloc/error/position_m", "/tagloc/error/yaw_rad"]
ONCE = ["/map", "/tf_static", "/tagloc/path", "/tagloc/ground_truth/path", "/tagloc/tags"]


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """20 s of the corridor world, the laser turned 10 degrees on its mount, and a fused replay
    of it with --mcap-out (the command's own output kept)."""
    d = tmp_path_factory.mktemp("corridor_mcap")
    cfg = SimConfig(world="corridor", seed=3, format="ros2-mcap", speed_mps=0.6, duration_s=20.0)
    cfg.laser.range_max_m = 5.0
    cfg.laser.mount_yaw_deg = 10.0
    cfg.camera.rate_hz = 5.0
    simulate(cfg, d / "log")
    write_world_maps("corridor", d)
    res = runner.invoke(app, ["replay", str(d / "log"), "--map", str(d / "corridor.yaml"), "--out",
                              str(d / "run"), "--mode", "fused", "--tags", str(d / "corridor_tags.yaml"),
                              "--mcap-out", "--seed", "2"])
    assert res.exit_code == 0, res.output
    (d / "output.txt").write_text(res.output)
    return d


def _read(path: Path):
    """(channels by topic, schemas by topic, [(topic, log_time, message)], chunk compressions)."""
    store = ros2_typestore()
    msgs = []
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        compressions = {c.compression for c in summary.chunk_indexes}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            msgs.append((channel.topic, message.log_time, store.deserialize_cdr(message.data, schema.name)))
    return channels, schemas, msgs, compressions


def _by_topic(msgs, topic):
    return [(t, m) for name, t, m in msgs if name == topic]


def _csv(run: Path) -> list[list[str]]:
    return [r.split(",") for r in (run / "trajectory.csv").read_text().splitlines()[1:]]


def _se3(tr) -> np.ndarray:
    t = tr.transform.translation
    q = tr.transform.rotation
    return geo.se3_from_tq([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


def test_topics_schemas_counts_and_compression(corridor):
    channels, schemas, msgs, compressions = _read(corridor / "run" / "run.mcap")
    assert set(channels) == set(PER_UPDATE) | set(ONCE) | {"/tagloc/tag_fixes"}
    expected = {"/map": "nav_msgs/msg/OccupancyGrid", "/tf": "tf2_msgs/msg/TFMessage",
                "/tf_static": "tf2_msgs/msg/TFMessage", "/tagloc/scan": "sensor_msgs/msg/LaserScan",
                "/tagloc/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
                "/tagloc/particles": "geometry_msgs/msg/PoseArray", "/tagloc/path": "nav_msgs/msg/Path",
                "/tagloc/ground_truth/path": "nav_msgs/msg/Path",
                "/tagloc/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
                "/tagloc/error/position_m": "std_msgs/msg/Float64", "/tagloc/error/yaw_rad": "std_msgs/msg/Float64",
                "/tagloc/tags": "visualization_msgs/msg/MarkerArray",
                "/tagloc/tag_fixes": "visualization_msgs/msg/MarkerArray"}
    for topic, name in expected.items():
        assert schemas[topic].name == name and schemas[topic].encoding == "ros2msg", topic
        assert channels[topic].message_encoding == "cdr"
    for topic in ("/map", "/tf_static", "/tagloc/tags", "/tagloc/path"):
        assert "durability: 1" in channels[topic].metadata["offered_qos_profiles"], topic  # latched
    assert compressions == {"zstd"}
    rows = _csv(corridor / "run")
    counts = Counter(name for name, _, _ in msgs)
    for topic in PER_UPDATE:
        assert counts[topic] == len(rows), topic  # the ground truth covers every update of this log
    for topic in ONCE:
        assert counts[topic] == 1, topic
    # every update's messages carry its stamp, the latched ones the first update's
    stamps = [int(r[0]) for r in rows]
    for topic in PER_UPDATE:
        assert [t for t, _ in _by_topic(msgs, topic)] == stamps, topic
    for topic in ONCE:
        assert _by_topic(msgs, topic)[0][0] == stamps[0], topic


def test_map_is_the_occupancy_grid(corridor):
    _, _, msgs, _ = _read(corridor / "run" / "run.mcap")
    (_, grid), = _by_topic(msgs, "/map")
    m = load_map(corridor / "corridor.yaml")
    assert (grid.info.width, grid.info.height) == (m.cols, m.rows)
    assert grid.info.resolution == pytest.approx(m.resolution_m)
    assert grid.info.origin.position.x == pytest.approx(m.origin[0])
    assert grid.info.origin.position.y == pytest.approx(m.origin[1])
    assert grid.header.frame_id == "map"
    # row 0 of OccupancyGrid is the bottom row (y = origin), as the grid holds it
    assert np.array_equal(np.asarray(grid.data).reshape(m.rows, m.cols), m.grid)


def test_tf_chain_places_the_scan_where_the_filter_did(corridor):
    _, _, msgs, _ = _read(corridor / "run" / "run.mcap")
    (_, static), = _by_topic(msgs, "/tf_static")
    mounts = {(tr.header.frame_id, tr.child_frame_id): _se3(tr) for tr in static.transforms}
    with open_log(corridor / "log") as reader:
        tf = reader.tf_buffer()
        scans = {int(ev.stamp_ns): ev for ev in reader.events(roles={"scan"})}
        base_laser = tf.lookup("base_link", "laser", None)
    # the laser's mount and the log's other static edges (the camera's)
    assert set(mounts) == {(p, c) for p, c, s in tf.edges() if s} and ("base_link", "laser") in mounts
    assert np.allclose(mounts[("base_link", "laser")], base_laser, atol=1e-9)
    assert math.degrees(geo.se3_to_se2(base_laser)[2]) == pytest.approx(10.0)
    rows = _csv(corridor / "run")
    tfs = _by_topic(msgs, "/tf")
    scan_msgs = _by_topic(msgs, "/tagloc/scan")
    for row, (t, tfm), (_, scan) in list(zip(rows, tfs, scan_msgs, strict=True))[::7]:
        edges = {(tr.header.frame_id, tr.child_frame_id): _se3(tr) for tr in tfm.transforms}
        assert set(edges) == {("map", "odom"), ("odom", "base_link")}
        assert all(tr.header.stamp.sec * 10**9 + tr.header.stamp.nanosec == t for tr in tfm.transforms)
        map_base = edges[("map", "odom")] @ edges[("odom", "base_link")]
        est = np.array([float(row[1]), float(row[2]), float(row[3])])
        assert np.allclose(geo.se3_to_se2(map_base)[:2], est[:2], atol=2e-6)
        assert abs(geo.wrap_angle(geo.se3_to_se2(map_base)[2] - est[2])) < 2e-6
        # the scan in the laser frame is the log's scan at that stamp, placed by base -> laser
        assert scan.header.frame_id == "laser"
        log_scan = scans[t]
        assert np.array_equal(np.asarray(scan.ranges), log_scan.ranges_m.astype(np.float32), equal_nan=True)
        assert scan.angle_min == pytest.approx(log_scan.angle_min_rad, abs=1e-6)
        assert scan.angle_increment == pytest.approx(log_scan.angle_increment_rad, abs=1e-7)
        assert scan.range_max == pytest.approx(log_scan.range_max_m)


def test_pose_particles_paths_and_errors(corridor):
    _, _, msgs, _ = _read(corridor / "run" / "run.mcap")
    run = corridor / "run"
    rows = _csv(run)
    traj = read_tum(run / "trajectory.tum")
    for row, (_, pose), (_, cloud) in zip(rows, _by_topic(msgs, "/tagloc/pose"),
                                          _by_topic(msgs, "/tagloc/particles"), strict=True):
        assert pose.pose.pose.position.x == pytest.approx(float(row[1]), abs=1e-6)
        assert pose.pose.covariance[0] == pytest.approx(float(row[4]), rel=1e-5)
        assert pose.pose.covariance[35] == pytest.approx(float(row[7]), rel=1e-5)
        assert len(cloud.poses) == int(row[8])  # n_particles
        q = cloud.poses[0].orientation
        assert q.x == q.y == 0.0 and q.z**2 + q.w**2 == pytest.approx(1.0)
    (_, path), = _by_topic(msgs, "/tagloc/path")
    assert [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in path.poses] == list(traj.stamps_ns)
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
    assert np.allclose(xy, traj.poses[:, :2], atol=1e-6)
    # the ground truth, from the log, by the evaluation's own reader
    gt = read_log_ground_truth(corridor / "log")
    (_, gt_path), = _by_topic(msgs, "/tagloc/ground_truth/path")
    gt_stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in gt_path.poses]
    assert set(gt_stamps) <= set(gt.stamps_ns.tolist()) and gt_stamps[0] == gt.stamps_ns[0]
    assert len(gt_path.poses) > len(gt) // 4  # thinned only where the robot stood still
    gx = np.interp(traj.stamps_ns, gt.stamps_ns, gt.poses[:, 0])
    gy = np.interp(traj.stamps_ns, gt.stamps_ns, gt.poses[:, 1])
    gyaw = np.interp(traj.stamps_ns, gt.stamps_ns, np.unwrap(gt.poses[:, 2]))
    pos_err = np.array([m.data for _, m in _by_topic(msgs, "/tagloc/error/position_m")])
    yaw_err = np.array([m.data for _, m in _by_topic(msgs, "/tagloc/error/yaw_rad")])
    assert np.allclose(pos_err, np.hypot(traj.poses[:, 0] - gx, traj.poses[:, 1] - gy), atol=1e-6)
    assert np.allclose(yaw_err, np.abs(geo.wrap_angle(traj.poses[:, 2] - gyaw)), atol=1e-6)
    assert pos_err.max() > 0


def test_tags_and_fix_outcomes(corridor):
    _, _, msgs, _ = _read(corridor / "run" / "run.mcap")
    (_, tags), = _by_topic(msgs, "/tagloc/tags")
    tagmap = load_tagmap(corridor / "corridor_tags.yaml")
    labels = {m.id: m.text for m in tags.markers if m.type == 9}
    assert labels == {i: f"tag {i}" for i in tagmap.ids()}
    squares = {m.id: m for m in tags.markers if m.type == 1}
    for i in tagmap.ids():
        assert squares[i].pose.position.x == pytest.approx(tagmap.tags[i].position_m[0])
        assert squares[i].scale.x == pytest.approx(tagmap.size_of(i))
    info = json.loads((corridor / "run" / "run.json").read_text())
    fix_log = info["fusion_stats"]["fix_log"]
    assert fix_log, "the corridor's tags give fixes"
    arrows = [(t, m) for t, arr in _by_topic(msgs, "/tagloc/tag_fixes") for m in arr.markers if m.type == 0]
    assert len(arrows) == len(fix_log)
    want = {"accept": "accepted", "reject": "rejected", "inject": "injected", "lost": "injected"}  # hybrid
    assert info["fusion"].get("tag_update", "hybrid") == "hybrid"
    for (t, m), f in zip(arrows, fix_log, strict=True):
        assert t == f["stamp_ns"]
        assert m.ns == want[f["action"]]
        assert (m.pose.position.x, m.pose.position.y) == pytest.approx(tuple(f["pose"][:2]), abs=1e-9)
    texts = [m.text for _, arr in _by_topic(msgs, "/tagloc/tag_fixes") for m in arr.markers if m.type == 9]
    assert texts[0] == f"tag {','.join(str(i) for i in fix_log[0]['tags'])}: {want[fix_log[0]['action']]}"


def test_closing_line_and_layout(corridor):
    from tagloc_cli.replay.mcap_out import layout_path

    out = (corridor / "output.txt").read_text()
    size_mb = (corridor / "run" / "run.mcap").stat().st_size / 1e6
    assert f"run.mcap {size_mb:.1f} MB written in" in out
    assert "Foxglove" in out and str(layout_path()) in out
    layout = json.loads(layout_path().read_text())
    panels = layout["configById"]
    scene = next(v for k, v in panels.items() if k.startswith("3D!"))
    visible = {t for t, cfg in scene["topics"].items() if cfg.get("visible")}
    assert {"/map", "/tagloc/particles", "/tagloc/scan", "/tagloc/path", "/tagloc/ground_truth/path"} <= visible
    plotted = {p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]}
    assert "/tagloc/error/position_m.data" in plotted
    channels, _, _, _ = _read(corridor / "run" / "run.mcap")
    assert visible <= set(channels)
    assert {p.split(".")[0] for p in plotted} <= set(channels)
    # shipped with the package
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert layout_path().name in pyproject["tool"]["setuptools"]["package-data"]["tagloc_cli"]


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []

    def roles(self, available):
        return {"ground_truth"} & set(available)

    def start(self, occ_map, tf, roles):
        self.calls.append(("start", 0))

    def ground_truth(self, ev):
        self.calls.append(("gt", int(ev.stamp_ns)))

    def update(self, rec, scan, amcl, fusion, base_frame):
        assert scan.stamp_ns == rec.stamp_ns and base_frame == "base_link"
        self.calls.append(("update", len(amcl.filter.poses)))


def test_the_loop_streams_to_its_sink_and_keeps_no_particles(corridor):
    cfg = ReplayConfig(corridor / "log", corridor / "corridor.yaml", seed=1, initial=InitialPose.parse("gt"))
    plain = run_replay(cfg)
    rec = _Recorder()
    streamed = run_replay(cfg, sink=rec)
    assert streamed.poses().tobytes() == plain.poses().tobytes()  # reading the ground truth too changes nothing
    assert (streamed.log_start_ns, streamed.log_end_ns) == (plain.log_start_ns, plain.log_end_ns)
    assert streamed.counters.counts == plain.counters.counts
    ups = [n for kind, n in rec.calls if kind == "update"]
    assert rec.calls[0] == ("start", 0)
    assert ups == [r.n_particles for r in streamed.records]
    gt = read_log_ground_truth(corridor / "log")
    assert [t for kind, t in rec.calls if kind == "gt"] == gt.stamps_ns.tolist()
    assert not hasattr(streamed.records[0], "particles")


def test_a_failed_replay_leaves_nothing(corridor, tmp_path, monkeypatch):
    from tagloc_cli.replay import mcap_out

    calls = []

    def boom(self, rec, *args):
        calls.append(rec.stamp_ns)
        if len(calls) == 5:
            raise RuntimeError("disk full")

    monkeypatch.setattr(mcap_out.RunMcap, "update", boom)
    cfg = ReplayConfig(corridor / "log", corridor / "corridor.yaml", initial=InitialPose.parse("gt"), mcap_out=True)
    with pytest.raises(RuntimeError, match="disk full"):
        replay_to_folder(cfg, tmp_path / "run", {})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("frame", ["m", "ma", "map", "mapx", "world_frame"])
def test_packed_messages_equal_rosbags_serialization(frame):
    """The messages packed by hand are byte for byte what rosbags serializes, whatever the frame
    name's length does to the alignment."""
    from types import SimpleNamespace

    from tagloc_cli.logs import build
    from tagloc_cli.replay import mcap_messages as msgs

    s = ros2_typestore()
    t = 1_700_000_123_456_789_012
    poses = np.array([[1.0, -2.0, 0.3], [0.5, 0.25, -3.0], [7.0, 8.0, 3.1]])

    def ser(msg, name):
        return bytes(s.serialize_cdr(msg, name))

    stamped = [build.pose_stamped(s, t + i, frame, tuple(p)) for i, p in enumerate(poses)]
    pa = s.types["geometry_msgs/msg/PoseArray"](header=build.header(s, t, frame), poses=[m.pose for m in stamped])
    assert msgs.pose_array_cdr(t, frame, poses) == ser(pa, "geometry_msgs/msg/PoseArray")
    path = s.types["nav_msgs/msg/Path"](header=build.header(s, t, frame), poses=stamped)
    packed = msgs.path_cdr(t, frame, [(t + i, *map(float, p)) for i, p in enumerate(poses)])
    assert packed == ser(path, "nav_msgs/msg/Path")
    assert msgs.pose_stamped_cdr(t, frame, poses[2]) == ser(build.pose_stamped(s, t, frame, tuple(poses[2])),
                                                            "geometry_msgs/msg/PoseStamped")
    assert msgs.float64_cdr(0.125) == ser(s.types["std_msgs/msg/Float64"](data=0.125), "std_msgs/msg/Float64")
    cov = np.array([[0.1, 0.02, 0.003], [0.02, 0.2, 0.004], [0.003, 0.004, 0.05]])
    cov6 = np.zeros((6, 6))
    cov6[np.ix_([0, 1, 5], [0, 1, 5])] = cov
    ref = build.pose_with_covariance_stamped(s, t, frame, tuple(poses[1]), cov6)
    assert msgs.pose_cov_cdr(t, frame, poses[1], cov) == ser(ref, "geometry_msgs/msg/PoseWithCovarianceStamped")
    scan = SimpleNamespace(stamp_ns=t, frame_id=frame, angle_min_rad=-1.0, angle_increment_rad=0.5,
                           ranges_m=np.array([1.0, np.inf, np.nan, 2.5, 4.0]), range_min_m=0.1, range_max_m=5.0,
                           time_increment_s=0.0078125, scan_time_s=0.125)
    ref = build.laser_scan(s, t, frame, -1.0, 0.5, scan.ranges_m, 0.1, 5.0, scan_time_s=0.125,
                           time_increment_s=0.0078125)
    assert msgs.scan_cdr(scan) == ser(ref, "sensor_msgs/msg/LaserScan")
    mount = geo.se3_from_tq([0.2, 0.0, 0.3], geo.quat_from_rpy(0.0, 0.1, 0.2))
    planar = (1.0, 2.0, 0.5)
    tfm = build.tf_message(s, [(t, "map", frame, (1.0, 2.0, 0.0), geo.quat_from_yaw(0.5)),
                               (t, frame, "laser", *geo.se3_to_tq(mount))])
    got = s.deserialize_cdr(msgs.tf_cdr(t, [("map", frame, planar), (frame, "laser", mount)]), "tf2_msgs/msg/TFMessage")
    for a, b in zip(got.transforms, tfm.transforms, strict=True):
        assert (a.header.frame_id, a.child_frame_id, a.header.stamp) == (b.header.frame_id, b.child_frame_id,
                                                                          b.header.stamp)
        assert np.allclose(_se3(a), _se3(b), atol=1e-12)


def test_laser_only_run_same_seed_same_bytes(corridor, tmp_path):
    """Without tags there is no tag map or fix topic, and the same seed writes the same file."""
    cfg = ReplayConfig(corridor / "log", corridor / "corridor.yaml", seed=4, initial=InitialPose.parse("gt"),
                       mcap_out=True)
    a = replay_to_folder(cfg, tmp_path / "a", {})
    replay_to_folder(cfg, tmp_path / "b", {})
    assert a.mcap is not None and a.mcap.write_s > 0 and a.mcap.messages > len(a.records)
    assert a.mcap.size_bytes == (tmp_path / "a" / "run.mcap").stat().st_size
    assert (tmp_path / "a" / "run.mcap").read_bytes() == (tmp_path / "b" / "run.mcap").read_bytes()
    channels, _, _, _ = _read(tmp_path / "a" / "run.mcap")
    assert set(channels) == (set(PER_UPDATE) | set(ONCE)) - {"/tagloc/tags"}


@pytest.mark.parametrize(("action", "update", "outcome"), [
    ("accept", "hybrid", "accepted"), ("reject", "weight", "rejected"), ("inject", "resample", "injected"),
    ("lost", "hybrid", "injected"), ("lost", "weight", "reinitialized")])
def test_fix_outcome_names_what_the_policy_did(action, update, outcome):
    from tagloc_cli.replay.mcap_out import fix_outcome

    # hybrid relocalises by injecting particles around the fix; weight mode restarts the filter at it
    assert fix_outcome(action, update) == outcome
