"""The batched tag path (tags.level_batch, tags.ippe, the pose-only model batched, fusion's frames
read ahead) against the one-tag-at-a-time reference it replaces."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from logbuild import count_read_ahead_batches, sim_corridor_config
from tagloc_cli import geometry as geo
from tagloc_cli.fusion.fixes import FrameFixes
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.sim.camera import T_base_optical, intrinsics
from tagloc_cli.sim.config import CameraConfig
from tagloc_cli.sim.run import simulate
from tagloc_cli.tagmap import wall_tag_orientation
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.ippe import ippe_square
from tagloc_cli.tags.level import level_tag_fixes
from tagloc_cli.tags.level_batch import LevelItem, observations
from tagloc_cli.tags.pose import estimate_tag_pose, tag_object_points
from tagloc_cli.tags.recorded import pose_only_estimate, pose_only_estimates, reference_camera


def _scene(rng: np.random.Generator, n: int, k1: float = 0.0):
    """n wall tags (0.2 m) 1 m to the left at 1.5-4 m ahead, seen from a base near the origin."""
    cc = CameraConfig()
    cam = CameraModel(intrinsics(cc), np.array([k1, 0.0, 0.0, 0.0, 0.0]), "plumb_bob", cc.width,
                      cc.height)
    T_bc = T_base_optical(cc)
    out = []
    for _ in range(n):
        T_mt = geo.se3_from_tq([rng.uniform(1.5, 4.0), rng.choice([-1.0, 1.0]), 0.8],
                               wall_tag_orientation(-math.pi / 2))
        if T_mt[1, 3] < 0:
            T_mt = geo.se3_from_tq([T_mt[0, 3], -1.0, 0.8], wall_tag_orientation(math.pi / 2))
        T_ct = geo.se3_inverse(T_bc) @ T_mt
        pc = tag_object_points(0.2) @ T_ct[:3, :3].T + T_ct[:3, 3]
        px = cam.project(pc) + 0.5 + rng.normal(0.0, 0.3, (4, 2))
        out.append((Detection(id=3, corners_px=px, center_px=quad_center(px)), T_mt, T_ct))
    return cam, T_bc, out


@pytest.mark.parametrize("k1, sigma_tilt", [(0.0, 0.03), (-0.25, 0.03), (0.0, 0.0)])
def test_batched_observations_are_the_reference_ones(k1, sigma_tilt):
    cam, T_bc, scene = _scene(np.random.default_rng(11), 12, k1)
    items, ref = [], []
    for i, (det, T_mt, _T) in enumerate(scene):
        est = estimate_tag_pose(det, cam, 0.2, covariance=False)
        items.append(LevelItem(est, det, cam, T_mt, T_bc, 100 + i))
        ref.append(level_tag_fixes(est, det, cam, T_mt, T_bc, 1.0, sigma_tilt, 9.0, 100 + i))
    got = observations(items, 1.0, sigma_tilt, 9.0)
    assert len(got) == len(ref)
    assert any(o.ambiguous for o in ref) or sigma_tilt  # the no-prior case has ambiguous tags
    for g, r in zip(got, ref, strict=True):
        assert g.tag_id == r.tag_id and g.ambiguous == r.ambiguous
        assert len(g.candidates) == len(r.candidates)
        if math.isfinite(r.cost_gap):
            assert g.cost_gap == pytest.approx(r.cost_gap, rel=1e-7, abs=1e-9)
        else:
            assert not math.isfinite(g.cost_gap)
        for fg, fr in zip(g.candidates, r.candidates, strict=True):
            np.testing.assert_allclose(fg.pose, fr.pose, rtol=0, atol=1e-9)
            np.testing.assert_allclose(fg.cov, fr.cov, rtol=1e-6, atol=1e-15)
            assert fg.stamp_ns == fr.stamp_ns and fg.tag_ids == fr.tag_ids
            assert fg.tilt_rad == pytest.approx(fr.tilt_rad, abs=1e-9)
            assert fg.distance_m == pytest.approx(fr.distance_m, abs=1e-12)


def test_ippe_gives_opencvs_two_solutions():
    rng = np.random.default_rng(5)
    K = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])
    pts, sizes, ref = [], [], []
    for _ in range(30):
        size = rng.uniform(0.1, 0.3)
        R = cv2.Rodrigues(rng.normal(0.0, 0.5, 3) + np.array([0.0, math.pi, 0.0]))[0]
        t = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(1, 5)])
        pc = tag_object_points(size) @ R.T + t
        uv = pc[:, :2] / pc[:, 2:] * [600.0, 610.0] + [319.5, 239.5] + rng.normal(0, 0.5, (4, 2))
        _n, rs, ts, _e = cv2.solvePnPGeneric(tag_object_points(size), uv.reshape(-1, 1, 2), K, None,
                                             flags=cv2.SOLVEPNP_IPPE_SQUARE)
        pts.append(uv)
        sizes.append(size)
        ref.append([(cv2.Rodrigues(r)[0], tt.ravel()) for r, tt in zip(rs, ts, strict=True)])
    Ra, ta, Rb, tb = ippe_square(np.array(pts), K, np.array(sizes))
    for i, sols in enumerate(ref):
        assert len(sols) == 2
        mine = [(Ra[i], ta[i]), (Rb[i], tb[i])]
        for R, t in sols:
            d = min(max(np.abs(R - Rm).max(), np.abs(t - tm).max()) for Rm, tm in mine)
            assert d < 1e-9


def test_batched_pose_only_model_is_the_reference_one():
    cam = reference_camera()
    rng = np.random.default_rng(2)
    tags = []
    for k in range(10):
        T = geo.se3_from_tq([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(1.0, 4.0)],
                            geo.quat_from_rpy(rng.uniform(-0.6, 0.6), math.pi + rng.uniform(-0.6, 0.6), 0.3))
        tags.append((k, T, 0.2, 50.0, 0))
    # behind the camera: the reference's path (OpenCV) for it
    tags.append((99, geo.se3_from_tq([0.0, 0.0, -2.0], [0.0, 0.0, 0.0, 1.0]), 0.2, 50.0, 0))
    got = pose_only_estimates(tags, cam, 1.0)
    for (tid, T, size, margin, hamming), g in zip(tags, got, strict=True):
        det, est = pose_only_estimate(tid, T, size, cam, 1.0, margin, hamming, covariance=False)
        assert g is not None
        gdet, gest = g
        np.testing.assert_allclose(gdet.corners_px, det.corners_px, rtol=0, atol=1e-9)
        np.testing.assert_allclose(gest.T_cam_tag, est.T_cam_tag, rtol=0, atol=1e-9)
        np.testing.assert_allclose(gest.alt_T_cam_tag, est.alt_T_cam_tag, rtol=0, atol=1e-7)
        assert gest.ambiguous == est.ambiguous
        assert gest.alt_reprojection_error_px == pytest.approx(est.alt_reprojection_error_px, rel=1e-6)
        assert np.isnan(gest.cov_cam_tag).all() and gest.tag_id == tid


@pytest.fixture(scope="module")
def det_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    cfg = sim_corridor_config(d, seed=3, duration_s=12.0)
    cfg.camera.detections = "apriltag_ros"
    cfg.camera.images = False
    simulate(cfg, d / "det.bag")
    cfg.format, cfg.camera.detections = "ros2-sqlite3", "apriltag_msgs"
    simulate(cfg, d / "msgs")
    return d


@pytest.mark.parametrize("tag_frames, chunk, forecast", [
    ("latest", 2048, "log"), ("latest", 2048, "none"), ("all", 2048, "log"), ("latest", 7, "none"),
    ("latest", 3, "log"), ("latest", 2048, "wrong")])
def test_frames_read_ahead_replay_exactly_as_frames_read_at_their_update(det_log, monkeypatch, tag_frames,
                                                                         chunk, forecast):
    """Read ahead a chunk at a time (no forecast), or only the frames of the updates foreseen
    (fusion.ahead; a forecast capped at a few frames, or wrong, misses frames: each is computed
    when asked for), the replay is the one reading each frame at its update."""
    import tagloc_cli.fusion.ahead as ahead_mod
    import tagloc_cli.fusion.fixes as fixes_mod

    monkeypatch.setattr(fixes_mod, "AHEAD_CHUNK", chunk)
    if forecast == "none":
        monkeypatch.setattr(ahead_mod, "update_forecast", lambda *a: None)
    elif forecast == "wrong":  # foresees an update 0.1 s after each: never the right ones
        monkeypatch.setattr(ahead_mod, "update_forecast",
                            lambda *a: lambda stamp, pose, limit: np.array([stamp + 100_000_000]))

    def run():
        cfg = ReplayConfig(det_log / "det.bag", det_log / "corridor.yaml", mode="fused",
                           tags_path=det_log / "corridor_tags.yaml", seed=1,
                           initial=InitialPose.parse(None), fusion={"tag_frames": tag_frames})
        return run_replay(cfg)

    built = count_read_ahead_batches(monkeypatch)
    ahead = run()
    frames = ahead.counters.counts["detection_frames"]
    if forecast == "log" and tag_frames == "latest":
        # the frames the updates use, not all of them
        assert (len(built) == 1 if chunk > 100 else len(built) > 3) and sum(built) < frames / 2
    elif forecast == "wrong":
        assert len(built) > 5
    else:  # every frame but those before the first update (read as at their update)
        assert (len(built) == 1 if chunk > 100 else len(built) > 3) and frames - 3 <= sum(built) <= frames
    monkeypatch.setattr(FrameFixes, "preload", lambda self, events, forecast=None: None)
    lazy = run()
    assert ahead.fusion_stats["fixes"] > 5
    np.testing.assert_array_equal(ahead.poses(), lazy.poses())
    assert ahead.counters.counts == lazy.counters.counts
    assert list(ahead.counters.counts) == list(lazy.counters.counts)  # the same order too
    assert ahead.counters.warnings == lazy.counters.warnings
    assert ahead.fusion_stats == lazy.fusion_stats


def _same_events(a, b) -> bool:
    if (a.stamp_ns, a.topic, a.frame_id, a.msgtype, len(a.tags)) != (b.stamp_ns, b.topic, b.frame_id,
                                                                      b.msgtype, len(b.tags)):
        return False
    for x, y in zip(a.tags, b.tags, strict=True):
        for f in ("id", "family", "hamming", "ids"):
            if getattr(x, f) != getattr(y, f) or type(getattr(x, f)) is not type(getattr(y, f)):
                return False
        for f in ("corners_px", "T_cam_tag", "cov"):
            u, v = getattr(x, f), getattr(y, f)
            if (u is None) != (v is None) or (u is not None and u.tobytes() != v.tobytes()):
                return False
        for f in ("decision_margin", "size_m"):
            if repr(getattr(x, f)) != repr(getattr(y, f)):
                return False
    return True


@pytest.mark.parametrize("name", ["det.bag", "msgs"])
def test_detections_read_from_bytes_are_rosbags_events(det_log, monkeypatch, name):
    import tagloc_cli.logs.reader as reader_mod
    from tagloc_cli.logs import open_log
    from tagloc_cli.logs.fastdet import detections_parser

    with open_log(det_log / name) as r:
        fast = list(r.events(roles={"detections"}))
        topic = r.roles["detections"]
        info = r.topics[topic]
        raws = [bytes(m) for _t, _ns, m in r._raw([topic], None, None)]
        monkeypatch.setattr(reader_mod, "detections_parser", lambda *a: None)
        slow = list(r.events(roles={"detections"}))
    assert len(fast) == len(slow) > 20 and any(e.tags for e in fast)
    assert all(_same_events(a, b) for a, b in zip(fast, slow, strict=True))
    parse = detections_parser(topic, info.msgtype, info.encoding)
    assert parse is not None
    raw = next(b for b, e in zip(raws, fast, strict=True) if e.tags)
    assert parse(raw) is not None
    assert parse(raw[:-9]) is None and parse(raw + bytes(8)) is None  # not the layout


def test_kept_detections_are_parsed_once_for_every_pass(det_log, monkeypatch):
    """A ROS1 bag's detections kept by the TF pass are parsed once per reader: every later pass
    (first event, read-ahead, the loop) gives the events a reader without kept messages gives."""
    import tagloc_cli.logs.reader as reader_mod
    from tagloc_cli.logs import open_log
    from tagloc_cli.logs.fastdet import detections_batch_parser, detections_parser

    calls, made = [], []

    def counting(*a):
        parse = detections_parser(*a)

        def counted(raw):
            calls.append(1)
            return parse(raw)

        return counted

    def counting_many(*a):  # a kept ROS1 topic is parsed by the batch parser
        made.append(a)
        parse_many = detections_batch_parser(*a)
        assert parse_many is not None

        def counted(raws):
            calls.extend([1] * len(raws))
            return parse_many(raws)

        return counted

    with open_log(det_log / "det.bag") as r:
        unkept = list(r.events(roles={"detections"}))
    monkeypatch.setattr(reader_mod, "detections_parser", counting)
    monkeypatch.setattr(reader_mod, "detections_batch_parser", counting_many)
    with open_log(det_log / "det.bag") as r:
        r.keep_for_events({"scan", "odom", "detections"})
        r.tf_buffer()
        first = next(iter(r.events(roles={"detections"})))
        passes = [list(r.events(roles={"detections"})), [e for e in r.events(roles={"scan", "detections"})
                                                          if type(e).__name__ == "DetectionsEvent"]]
    assert len(calls) == len(unkept) > 20 and any(e.tags for e in unkept)
    assert len(made) == 1  # the batch parser made once, by the pass that parsed: not by every pass
    assert _same_events(first, unkept[0])
    for got in passes:
        assert len(got) == len(unkept)
        assert all(_same_events(a, b) for a, b in zip(got, unkept, strict=True))
    # shared by the passes, so read-only: a pass writing into one would change the next pass's
    arrays = [a for e in passes[0] for t in e.tags for a in (t.corners_px, t.T_cam_tag, t.cov)
              if isinstance(a, np.ndarray)]
    assert arrays and not any(a.flags.writeable for a in arrays)
    assert all(a.flags.writeable for e in unkept for t in e.tags for a in (t.T_cam_tag,)
               if isinstance(a, np.ndarray))  # the unkept reader's own events stay the caller's


def test_a_frames_observations_do_not_depend_on_its_batch(det_log, monkeypatch):
    """What makes computing only the foreseen frames exact: the same frame's observations, to the
    bit, in one batch of all frames and in batches of three."""
    import pickle

    import tagloc_cli.fusion.ahead as ahead_mod
    import tagloc_cli.fusion.fixes as fixes_mod

    monkeypatch.setattr(ahead_mod, "update_forecast", lambda *a: None)
    real = FrameFixes._build

    def run(chunk: int) -> dict:
        monkeypatch.setattr(fixes_mod, "AHEAD_CHUNK", chunk)
        seen: dict = {}

        def keep(self, chunk_events):
            real(self, chunk_events)
            seen.update({k: pickle.dumps(v[2]) for k, v in self._ahead.items()})

        monkeypatch.setattr(FrameFixes, "_build", keep)
        cfg = ReplayConfig(det_log / "det.bag", det_log / "corridor.yaml", mode="fused",
                           tags_path=det_log / "corridor_tags.yaml", seed=1,
                           initial=InitialPose.parse(None), fusion={"tag_frames": "all"})
        run_replay(cfg)
        return seen

    whole, threes = run(2048), run(3)
    assert len(whole) > 40 and whole.keys() == threes.keys()
    assert all(whole[k] == threes[k] for k in whole)


def test_the_update_forecast_follows_the_gate_and_stops_at_its_bound(det_log):
    from tagloc_cli.fusion.ahead import update_forecast
    from tagloc_cli.logs import open_log
    from tagloc_cli.mcl.amcl import UpdateGate

    with open_log(det_log / "det.bag") as reader:
        reader.keep_for_events({"scan", "odom"})
        reader.tf_buffer()
        gate = UpdateGate(0.25, 0.2)
        forecast = update_forecast(reader, gate, 10**10)
        assert forecast is not None
        odom = [(e.stamp_ns, e.pose) for e in reader.events(["odom"])]
    start_ns, start_pose = odom[0]
    every = forecast(start_ns, start_pose, 10**6)
    assert len(every) >= 5 and (np.diff(every) > 0).all()
    # a bound keeps the first updates only: a forecast is a prefix of the longer one
    assert forecast(start_ns, start_pose, 3).tolist() == every[:3].tolist()
    # from a later update on, the same updates follow
    assert forecast(int(every[1]), _odom_at(odom, int(every[1])), 10**6).tolist()[:2] == \
        every[2:4].tolist()


def _odom_at(odom, stamp_ns):
    """The odometry pose at ``stamp_ns``, linear between the neighbouring messages."""
    ts = np.array([t for t, _ in odom], dtype=np.float64)
    poses = np.array([p for _, p in odom])
    return np.array([np.interp(stamp_ns, ts, poses[:, k]) for k in range(3)])


def test_used_frames_are_the_sorted_distinct_frames_of_the_updates():
    from tagloc_cli.fusion.ahead import used_frames

    rng = np.random.default_rng(4)
    for _ in range(200):
        frames = np.sort(rng.integers(0, 10_000, int(rng.integers(1, 40)))).astype(np.int64)
        ups = np.sort(rng.integers(0, 12_000, int(rng.integers(0, 30)))).astype(np.int64)
        stamp, age = int(rng.integers(-100, 500)), int(rng.integers(0, 3000))
        got = used_frames(frames, stamp, ups, age)
        if not len(ups):
            assert got == []
            continue
        prev = np.concatenate([[stamp], ups[:-1]])
        idx = np.searchsorted(frames, ups, side="right") - 1
        ok = (idx >= 0) & (frames[np.maximum(idx, 0)] > prev) & (ups - frames[np.maximum(idx, 0)] <= age)
        assert got == np.unique(idx[ok]).tolist() and all(type(i) is int for i in got)


def test_a_fused_replay_reads_only_the_first_camera_infos(det_log, monkeypatch):
    """The TF pass does not keep the CameraInfo topic (only its first message is used): a fused
    replay from detections reads a few CameraInfo messages, not the whole topic, and its camera
    is the first CameraInfo's."""
    from collections import Counter

    import rosbags.rosbag1 as rosbag1

    from tagloc_cli.fusion.source_detections import detections_camera
    from tagloc_cli.logs import open_log
    from tagloc_cli.tags.camera import CameraModel

    with open_log(det_log / "det.bag") as r:
        topic = r.roles["camera_info"]
        n_infos = r.topics[topic].count
        det_topic = r.roles["detections"]
        n_dets = r.topics[det_topic].count
        want = CameraModel.from_camera_info_event(next(iter(r.events(roles={"camera_info"}))), topic)
    read: Counter[str] = Counter()
    real = rosbag1.Reader.messages

    def counted(self, *a, **k):
        for item in real(self, *a, **k):
            read[item[0].topic] += 1
            yield item

    monkeypatch.setattr(rosbag1.Reader, "messages", counted)
    cameras = []
    real_camera = detections_camera

    def spy(*a, **k):
        cameras.append(real_camera(*a, **k))
        return cameras[-1]

    import tagloc_cli.fusion.source_detections as sd_mod

    monkeypatch.setattr(sd_mod, "detections_camera", spy)
    cfg = ReplayConfig(det_log / "det.bag", det_log / "corridor.yaml", mode="fused",
                       tags_path=det_log / "corridor_tags.yaml", seed=1, initial=InitialPose.parse(None))
    res = run_replay(cfg)
    assert res.fusion_stats["fixes"] > 5 and n_infos > 50
    assert 1 <= read[topic] <= 10 and read[det_topic] == n_dets
    assert len(cameras) == 1 and np.array_equal(cameras[0].K, want.K) and np.array_equal(cameras[0].D, want.D)
