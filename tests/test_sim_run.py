"""Whole runs: every format read back by tagloc's reader, determinism, shared noise streams."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.errors import OutputError, ParamError, SimError
from tagloc_cli.logs import open_log
from tagloc_cli.logs.events import CameraInfoEvent, GroundTruthEvent, ImageEvent, OdomEvent, ScanEvent
from tagloc_cli.sim.camera import intrinsics
from tagloc_cli.sim.config import SimConfig, apply_overrides, config_from_dict
from tagloc_cli.sim.run import infer_format, path_size, simulate
from tagloc_cli.sim.samples import SAMPLES

ALL_ROLES = {"scan", "odom", "image", "camera_info", "tf", "tf_static", "ground_truth"}


def short(world: str = "corridor", fmt: str = "ros1", **kw: object) -> SimConfig:
    cfg = SimConfig(world=world, format=fmt, duration_s=4.0, seed=3)
    cfg.camera.rate_hz = 2.0
    for k, v in kw.items():
        apply_overrides(cfg, [f"{k}={v}"])
    return cfg


def target(tmp_path: Path, fmt: str, name: str = "log") -> Path:
    return tmp_path / (name + {"ros1": ".bag", "mcap": ".mcap", "mcap-ros1": ".mcap"}.get(fmt, ""))


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "ros2-sqlite3", "mcap"])
def test_every_format_reads_back_with_every_role(tmp_path: Path, fmt: str) -> None:
    cfg = short(fmt=fmt)
    out = target(tmp_path, fmt)
    res = simulate(cfg, out)
    assert res.bytes == path_size(out) > 0
    assert res.counts["/scan"] == 41 and res.counts["/odom"] == 121
    assert res.counts["/ground_truth"] == 201 and res.counts["/camera/camera_info"] == 9
    with open_log(out) as log:
        assert set(log.roles) >= ALL_ROLES
        assert log.roles["image"] == "/camera/image_raw/compressed"
        tf = log.tf_buffer()
        T_bl = tf.lookup("base_link", "laser", None)
        np.testing.assert_allclose(T_bl[:3, 3], [0.20, 0.0, 0.20], atol=1e-12)
        T_bo = tf.lookup("base_link", "camera_optical_frame", None)
        # optical z (forward) is camera_link x turned 30 deg left and 5 deg up
        z = T_bo[:3, 2]
        assert np.rad2deg(np.arctan2(z[1], z[0])) == pytest.approx(30.0)
        assert np.rad2deg(np.arcsin(z[2])) == pytest.approx(5.0)
        np.testing.assert_allclose(T_bo[:3, 3], [0.15, 0.05, 0.45], atol=1e-12)
        n = {"scan": 0, "image": 0}
        for ev in log.events():
            if isinstance(ev, ScanEvent):
                n["scan"] += 1
                assert ev.frame_id == "laser" and ev.range_max_m == pytest.approx(20.0)
                assert ev.ranges_m.size == 541
            elif isinstance(ev, ImageEvent):
                n["image"] += 1
                assert ev.gray().shape == (480, 640)
                assert ev.frame_id == "camera_optical_frame"
            elif isinstance(ev, CameraInfoEvent):
                np.testing.assert_allclose(ev.K, intrinsics(cfg.camera))
                assert (ev.width, ev.height) == (640, 480)
            elif isinstance(ev, GroundTruthEvent):
                assert (ev.frame_id, ev.child_frame_id) == ("map", "base_link")
            elif isinstance(ev, OdomEvent):
                assert (ev.frame_id, ev.child_frame_id) == ("odom", "base_link")
        assert n == {"scan": 41, "image": 9}


def test_zero_noise_log_odometry_equals_ground_truth(tmp_path: Path) -> None:
    cfg = short(duration_s=12.0)
    cfg.odom = cfg.odom.zero_noise()
    cfg.camera.rate_hz = 0.0
    out = tmp_path / "exact.bag"
    simulate(cfg, out)
    with open_log(out) as log:
        assert "image" not in log.roles
        odom = {e.stamp_ns: e.pose for e in log.events(["odom"])}
        gt = {e.stamp_ns: e.pose for e in log.events(["ground_truth"])}
        tf = log.tf_buffer()
    common = sorted(set(odom) & set(gt))
    assert len(common) >= 100
    gt0 = gt[common[0]]
    for t in common:
        back = geo.se2_compose(gt0, odom[t])
        np.testing.assert_allclose(back[:2], gt[t][:2], atol=1e-6)  # float32-free: float64 msgs
        T = tf.lookup("odom", "base_link", t)
        np.testing.assert_allclose(T[:2, 3], odom[t][:2], atol=1e-9)
    assert odom[common[-1]][0] > 3.0  # it did drive


def test_scans_in_the_log_match_the_map(tmp_path: Path) -> None:
    from tagloc_cli.sim.laser import LaserSim
    from tagloc_cli.sim.raycast import GridRaycaster
    from tagloc_cli.sim.worlds import get_world

    cfg = short(world="office", fmt="mcap", **{"laser.noise_std_m": 0.0,
                                               "laser.dropout_prob": 0.0})
    out = tmp_path / "o.mcap"
    simulate(cfg, out)
    w = get_world("office")
    laser = LaserSim(cfg.laser, GridRaycaster(w.occupancy_map()))
    with open_log(out) as log:
        gt = {e.stamp_ns: e.pose for e in log.events(["ground_truth"])}
        scans = list(log.events(["scan"]))
    assert len(scans) == 41
    for sc in scans[::5]:
        expect = laser.true_ranges(gt[sc.stamp_ns])
        got = np.asarray(sc.ranges_m, dtype=np.float64)
        fin = np.isfinite(expect)
        assert np.array_equal(np.isfinite(got), fin)
        np.testing.assert_allclose(got[fin], expect[fin], atol=1e-5)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
                if p.is_file()}

    for fmt in ("ros1", "mcap", "ros2-sqlite3"):
        runs = {}
        for name, seed in (("a", 3), ("b", 3), ("c", 4)):
            folder = tmp_path / fmt / name
            folder.mkdir(parents=True)
            simulate(short(fmt=fmt, seed=seed), target(folder, fmt))
            runs[name] = files(folder)
        assert runs["a"] == runs["b"], fmt
        assert runs["a"].keys() == runs["c"].keys()
        assert runs["a"] != runs["c"], fmt


def test_low_and_high_range_share_odometry_and_images(tmp_path: Path) -> None:
    low, high = tmp_path / "low.bag", tmp_path / "high.bag"
    simulate(short(**{"laser.range_max_m": 5.0}), low)
    simulate(short(**{"laser.range_max_m": 20.0}), high)

    def payloads(path: Path, role: str) -> list[bytes]:
        with open_log(path) as log:
            if role == "scan":
                return [e.ranges_m.tobytes() for e in log.events(["scan"])]
            if role == "image":
                return [bytes(e.data) for e in log.events(["image"])]
            return [e.pose.tobytes() for e in log.events([role])]

    for role in ("odom", "ground_truth", "image"):
        assert payloads(low, role) == payloads(high, role), role
    assert payloads(low, "scan") != payloads(high, "scan")


def test_kidnap_in_a_log(tmp_path: Path) -> None:
    cfg = short(world="symmetric", fmt="mcap", duration_s=8.0, kidnap_s=5.0)
    out = tmp_path / "k.mcap"
    simulate(cfg, out)
    with open_log(out) as log:
        gt = [(e.stamp_ns, e.pose) for e in log.events(["ground_truth"])]
        odom = [e.pose for e in log.events(["odom"])]
    t0 = gt[0][0]
    steps = [np.hypot(*(b[1][:2] - a[1][:2])) for a, b in itertools.pairwise(gt)]
    i = int(np.argmax(steps))
    assert steps[i] > 5.0 and (gt[i + 1][0] - t0) == 5_000_000_000
    assert max(np.hypot(*(b[:2] - a[:2])) for a, b in itertools.pairwise(odom)) < 0.1


def test_raw_images_and_distortion(tmp_path: Path) -> None:
    cfg = short(fmt="ros2-mcap", **{"camera.image_format": "raw",
                                    "camera.distortion": "-0.2,0.05,0,0,0"})
    out = tmp_path / "raw"
    simulate(cfg, out)
    with open_log(out) as log:
        assert log.roles["image"] == "/camera/image_raw"
        im = next(iter(log.events(["image"])))
        info = next(iter(log.events(["camera_info"])))
    assert not im.compressed and im.gray().shape == (480, 640)
    np.testing.assert_allclose(info.D, [-0.2, 0.05, 0, 0, 0])
    assert info.distortion_model == "plumb_bob"


def test_config_errors_name_the_field(tmp_path: Path) -> None:
    cfg = SimConfig()
    with pytest.raises(ParamError, match=r"laser.range_max_m must be a positive number, got -5"):
        apply_overrides(cfg, ["laser.range_max_m=-5"])
        cfg.validate()
    with pytest.raises(ParamError, match=r"unknown setting 'laser.nois'.*known:"):
        apply_overrides(SimConfig(), ["laser.nois=1"])
    with pytest.raises(ParamError, match=r"camera.rate_hz: expected float, got 'fast'"):
        apply_overrides(SimConfig(), ["camera.rate_hz=fast"])
    with pytest.raises(ParamError, match=r"odom.rate_hz must be a positive number, got 0"):
        c = config_from_dict({"odom": {"rate_hz": 0}})
        c.validate()
    with pytest.raises(SimError, match=r"unknown world 'moon'; known worlds: \['corridor'"):
        simulate(SimConfig(world="moon"), tmp_path / "x.bag")
    with pytest.raises(SimError, match="has no kidnap target"):
        simulate(short(kidnap_s=1.0), tmp_path / "never-written.bag")
    with pytest.raises(SimError, match=r"drop the \.db3"):
        infer_format("x.db3")


def test_existing_output_is_refused_and_kept(tmp_path: Path) -> None:
    out = tmp_path / "x.bag"
    out.write_bytes(b"precious")
    with pytest.raises(OutputError, match="exists; pass --force"):
        simulate(short(), out)
    assert out.read_bytes() == b"precious"
    simulate(short(), out, force=True)
    assert out.read_bytes()[:13] == b"#ROSBAG V2.0\n"


def test_samples_table_is_consistent() -> None:
    formats = {s.config().format for s in SAMPLES.values()}
    assert len(formats) >= 3
    low, high = SAMPLES["corridor_low"].config(), SAMPLES["corridor_high"].config()
    assert (low.laser.range_max_m, high.laser.range_max_m) == (5.0, 20.0)
    high.laser.range_max_m = 5.0
    assert low == high  # same trajectory, seed and sensors apart from the range
    k = SAMPLES["symmetric_kidnap"].config()
    assert k.kidnap_s is not None and k.world == "symmetric"
    for s in SAMPLES.values():
        s.config().validate()
        assert infer_format(s.file_name) == s.config().format or s.config().format == "ros2-mcap"
