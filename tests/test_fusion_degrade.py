"""Replay-time degradations (fusion.degrade): the wrong map, calibration, mount and detections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.diagnostics import Counters
from tagloc_cli.errors import ParamError
from tagloc_cli.fusion.degrade import (
    Degradation,
    DegradedSource,
    MountErrorTF,
    degradation_rngs,
    degrade_camera,
    degrade_tagmap,
    mount_error,
)
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.source import Sighting
from tagloc_cli.tagmap import TagMap, TagPose
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detection import Detection, quad_center
from tagloc_cli.tags.pose import estimate_tag_pose, tag_object_points

K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])
CAM = CameraModel(K, np.zeros(5), "plumb_bob", 640, 480)


def _tagmap(n: int = 4) -> TagMap:
    tags = {}
    for i in range(n):
        q = geo.matrix_to_quat(geo.quat_to_matrix(geo.quat_from_rpy(math.pi / 2, 0.0, 0.3 * i)))
        tags[i] = TagPose(i, 0.2 if i % 2 else 0.3, np.array([float(i), 2.0, 0.5]), q)
    return TagMap(tags=tags)


def test_checks_name_the_field_and_the_range() -> None:
    with pytest.raises(ParamError, match=r"unknown degradation 'tag_map'.*did you mean 'tag_map_m'"):
        Degradation.from_mapping({"tag_map": 0.1})
    with pytest.raises(ParamError, match=r"detection_dropout: 1\.5 is out of range; expected 0\.\.1"):
        Degradation.from_mapping({"detection_dropout": 1.5})
    with pytest.raises(ParamError, match=r"tag_map_m: -0\.1 is out of range"):
        Degradation.from_mapping({"tag_map_m": -0.1})
    with pytest.raises(ParamError, match="expected a number, got 'x'"):
        Degradation.from_mapping({"focal_pct": "x"})
    assert not Degradation().active and Degradation(false_id_rate=0.1).active


def test_tag_map_error_moves_each_tag_by_the_size_and_turns_it_by_the_angle() -> None:
    tm = _tagmap()
    d = Degradation(tag_map_m=0.05, tag_map_yaw_deg=2.0)
    out = degrade_tagmap(tm, d, np.random.default_rng(7))
    moved = []
    for tid, t in tm.tags.items():
        t2 = out.tags[tid]
        shift = t2.position_m - t.position_m
        assert shift[2] == 0.0 and math.hypot(shift[0], shift[1]) == pytest.approx(0.05, abs=1e-12)
        moved.append(math.atan2(shift[1], shift[0]))
        R = geo.quat_to_matrix(t2.orientation_xyzw) @ geo.quat_to_matrix(t.orientation_xyzw).T
        assert abs(geo.yaw_from_matrix(R)) == pytest.approx(math.radians(2.0), abs=1e-9)
        assert geo.rotation_angle(R) == pytest.approx(math.radians(2.0), abs=1e-9)  # about z only
        assert t2.size_m == t.size_m
    assert len({round(a, 6) for a in moved}) == len(moved)  # directions are random, per tag
    assert tm.tags[0].position_m[0] == 0.0  # the input map is untouched
    again = degrade_tagmap(tm, d, np.random.default_rng(7))
    assert all(np.array_equal(again.tags[i].position_m, out.tags[i].position_m) for i in tm.tags)


def test_camera_and_mount_errors() -> None:
    cam = degrade_camera(CAM, Degradation(focal_pct=2.0, principal_px=3.0), np.random.default_rng(1))
    assert abs(cam.fx / CAM.fx - 1) == pytest.approx(0.02) and cam.fy / cam.fx == pytest.approx(1.0)
    assert abs(cam.K[0, 2] - CAM.K[0, 2]) == pytest.approx(3.0)
    assert abs(cam.K[1, 2] - CAM.K[1, 2]) == pytest.approx(3.0)
    E = mount_error(Degradation(mount_yaw_deg=1.5, mount_m=0.02), np.random.default_rng(2))
    assert abs(geo.yaw_from_matrix(E[:3, :3])) == pytest.approx(math.radians(1.5))
    assert np.hypot(E[0, 3], E[1, 3]) == pytest.approx(0.02) and E[2, 3] == 0.0

    class FakeTF:
        def lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
            T = np.eye(4)
            T[:3, 3] = [0.15, 0.05, 0.45]
            return T

        def can_transform(self, a: str, b: str) -> bool:
            return True

    tf = MountErrorTF(FakeTF(), E)
    np.testing.assert_allclose(tf.lookup("base_link", "cam", 0), E @ FakeTF().lookup("", "", 0))
    assert tf.can_transform("base_link", "cam")


def _sighting(tag_id: int, size: float, t_cam: tuple[float, float, float]) -> Sighting:
    R = np.diag([1.0, -1.0, -1.0])  # facing the camera
    pts = tag_object_points(size) @ R.T + np.array(t_cam)
    corners = CAM.project(pts) + 0.5
    det = Detection(tag_id, corners, quad_center(corners))
    return Sighting(det, estimate_tag_pose(det, CAM, size))


class FakeSource:
    role, topic, family, frame_counter = "image", "/cam", "tag36h11", "images"

    def __init__(self, sightings: list[Sighting]) -> None:
        self.sightings = sightings
        self.n_frames = 0
        self.unknown_ids: dict[int, int] = {}

    def is_frame(self, ev: object) -> bool:
        return True

    def read(self, ev: object) -> list[Sighting]:
        self.n_frames += 1
        return list(self.sightings)


def _source(d: Degradation, seed: int = 0, sightings: list[Sighting] | None = None) -> DegradedSource:
    tm = _tagmap()
    inner = FakeSource(sightings if sightings is not None else [_sighting(1, 0.2, (0.1, 0.0, 2.0))])
    counters = Counters()
    return DegradedSource(inner, d, tm, CAM, FusionParams(), counters, degradation_rngs(d, seed)[2])


def test_dropout_and_wrong_ids_and_random_detections() -> None:
    src = _source(Degradation(detection_dropout=1.0))
    assert [list(src.read(None) or []) for _ in range(5)] == [[]] * 5
    assert src.counters.counts["degrade_dropped"] == 5 and src.n_frames == 5

    src = _source(Degradation(false_id_rate=1.0))
    for _ in range(10):
        (s,) = list(src.read(None) or [])
        assert s.det.id in (0, 2, 3) and s.est.tag_id == s.det.id
        # the pose is re-estimated with the wrong tag's size: a 0.3 m tag seen as big as a 0.2 m
        # one is farther away
        expected = 2.0 * 0.3 / 0.2 if s.det.id % 2 == 0 else 2.0
        assert s.est.T_cam_tag[2, 3] == pytest.approx(expected, rel=1e-3)

    src = _source(Degradation(false_random_rate=1.0), sightings=[])
    made = [list(src.read(None) or []) for _ in range(20)]
    assert all(len(m) <= 1 for m in made) and sum(len(m) for m in made) >= 15
    for m in made:
        for s in m:
            assert s.det.id in range(4)
            assert 0 <= s.det.center_px[0] <= 640 and 0 <= s.det.center_px[1] <= 480
            assert s.est.distance_m <= FusionParams().tag_max_distance_m

    src = _source(Degradation(detection_dropout=0.3, false_random_rate=0.3))
    a = [[(s.det.id, s.est.T_cam_tag.tobytes()) for s in src.read(None) or []] for _ in range(30)]
    src = _source(Degradation(detection_dropout=0.3, false_random_rate=0.3))
    b = [[(s.det.id, s.est.T_cam_tag.tobytes()) for s in src.read(None) or []] for _ in range(30)]
    assert a == b  # same seed, same detections bit for bit
    src = _source(Degradation(detection_dropout=0.3, false_random_rate=0.3), seed=1)
    c = [[(s.det.id, s.est.T_cam_tag.tobytes()) for s in src.read(None) or []] for _ in range(30)]
    assert c != a


def test_replay_degrade_option_is_checked(tmp_path) -> None:
    from typer.testing import CliRunner

    from tagloc_cli.cli.app import app

    log = tmp_path / "log.bag"
    log.write_bytes(b"")
    base = ["replay", str(log), "--map", str(tmp_path / "m.yaml"), "--out", str(tmp_path / "r")]
    runner = CliRunner()
    res = runner.invoke(app, [*base, "--mode", "fused", "--tags", str(tmp_path / "t.yaml"),
                              "--degrade", "tag_map=0.1"])
    assert res.exit_code == 2 and "--degrade: unknown degradation 'tag_map'" in res.stderr
    res = runner.invoke(app, [*base, "--mode", "fused", "--tags", str(tmp_path / "t.yaml"),
                              "--degrade", "false_id_rate=2"])
    assert res.exit_code == 2 and "false_id_rate: '2' is out of range; expected 0..1" in res.stderr
    res = runner.invoke(app, [*base, "--degrade", "tag_map_m=0.1"])
    assert res.exit_code == 2 and "needs --mode fused" in res.stderr
    assert not (tmp_path / "r").exists()
