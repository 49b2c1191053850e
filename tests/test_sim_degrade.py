"""Simulate-time degradations: heading drift, wheel slip, max-range beams, camera clock offset,
dropped frames, motion blur, exposure noise (issue 19)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli.errors import ParamError
from tagloc_cli.logs import open_log
from tagloc_cli.logs.events import CameraInfoEvent, ImageEvent
from tagloc_cli.sim.config import LaserConfig, OdomConfig, SimConfig, apply_overrides
from tagloc_cli.sim.laser import LaserSim
from tagloc_cli.sim.odometry import simulate_odometry
from tagloc_cli.sim.raycast import GridRaycaster
from tagloc_cli.sim.run import _exposure_poses, simulate
from tagloc_cli.sim.trajectory import Trajectory
from tagloc_cli.sim.worlds import get_world


def _straight(n: int = 101, step_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    kin = np.zeros((n, 3))
    kin[:, 0] = np.arange(n) * step_m
    return kin, np.arange(n, dtype=np.int64) * 50_000_000  # 20 Hz, 0.4 m/s


def test_heading_drift_grows_with_the_distance() -> None:
    kin, t = _straight()
    cfg = dataclasses.replace(OdomConfig().zero_noise(), heading_drift_rad_per_m=0.01)
    poses, _ = simulate_odometry(cfg, kin, t, np.random.default_rng(0))
    np.testing.assert_allclose(poses[:, 2], 0.01 * kin[:, 0], atol=1e-12)
    assert poses[-1, 1] > 0  # drifting left


def test_wheel_slip_turns_the_odometry_and_leaves_the_noise_alone() -> None:
    kin, t = _straight(401)
    noisy = OdomConfig()
    base, _ = simulate_odometry(noisy, kin, t, np.random.default_rng(5))
    # the slip's draws come after the noise's: no slip, same odometry bit for bit
    off = dataclasses.replace(noisy, slip_rate_hz=2.0, slip_fraction=0.0)
    same, _ = simulate_odometry(off, kin, t, np.random.default_rng(5))
    np.testing.assert_array_equal(same, base)
    clean = OdomConfig().zero_noise()
    slip = dataclasses.replace(clean, slip_rate_hz=2.0, slip_fraction=0.5, slip_duration_s=0.5)
    poses, _ = simulate_odometry(slip, kin, t, np.random.default_rng(5))
    # a slipping wheel reports more travel: the odometry goes farther and turns
    assert poses[-1, 0] > kin[-1, 0] + 0.05
    assert abs(poses[-1, 2]) > 0.05
    again, _ = simulate_odometry(slip, kin, t, np.random.default_rng(5))
    np.testing.assert_array_equal(again, poses)


def test_spurious_max_range_readings() -> None:
    world = get_world("corridor")
    rc = GridRaycaster(world.occupancy_map())
    pose = np.array(world.path.pose_at([1.0])[0])
    plain = LaserSim(LaserConfig(range_max_m=5.0), rc)
    ref = plain.scan(pose, np.random.default_rng(1))
    assert np.array_equal(plain.scan(pose, np.random.default_rng(1), np.random.default_rng(9)), ref)
    half = LaserSim(LaserConfig(range_max_m=5.0, max_range_prob=0.5), rc)
    r = half.scan(pose, np.random.default_rng(1), np.random.default_rng(9))
    hit = np.isfinite(ref)
    frac = np.mean(r[hit] == np.float32(5.0))
    assert 0.35 < frac < 0.65
    # the other beams are the plain scan's, noise and all
    keep = hit & (r != np.float32(5.0))
    np.testing.assert_array_equal(r[keep], ref[keep])
    with pytest.raises(ValueError, match="degrade_rng"):
        half.scan(pose, np.random.default_rng(1))


def test_mount_yaw_error_turns_the_beams_not_the_tf() -> None:
    world = get_world("corridor")
    rc = GridRaycaster(world.occupancy_map())
    pose = np.array(world.path.pose_at([1.0])[0])
    turned = LaserSim(LaserConfig(mount_yaw_error_deg=2.0), rc)
    np.testing.assert_allclose(turned.true_ranges(pose),
                               LaserSim(LaserConfig(mount_yaw_deg=2.0), rc).true_ranges(pose))
    assert not np.allclose(turned.true_ranges(pose), LaserSim(LaserConfig(), rc).true_ranges(pose))


def _camera_log(tmp_path: Path, name: str, **kw: object) -> tuple[list[np.ndarray], list[int], int]:
    cfg = SimConfig(world="corridor", format="ros1", duration_s=4.0, seed=3)
    cfg.camera.rate_hz = 5.0
    cfg.camera.image_format = "raw"
    cfg.camera.noise_std = 0.0
    cfg.camera.width, cfg.camera.height = 200, 150
    cfg.laser.step_deg = 2.0
    apply_overrides(cfg, [f"{k}={v}" for k, v in kw.items()])
    res = simulate(cfg, tmp_path / f"{name}.bag")
    images, stamps, infos = [], [], 0
    with open_log(tmp_path / f"{name}.bag") as r:
        for ev in r.events(roles={"image", "camera_info"}):
            if isinstance(ev, ImageEvent):
                images.append(ev.gray())
                stamps.append(ev.stamp_ns)
            elif isinstance(ev, CameraInfoEvent):
                infos += 1
    assert infos == len(images)  # a dropped frame loses its camera_info too
    return images, stamps, res.counts.get("camera_frames_dropped", 0)


def test_clock_offset_drops_and_blur(tmp_path: Path) -> None:
    base, t_base, _ = _camera_log(tmp_path, "base")
    # 200 ms ahead at 5 Hz: the frame stamped t_k shows what the camera saw at t_(k-1)
    late, t_late, _ = _camera_log(tmp_path, "late", **{"camera.clock_offset_ms": 200})
    assert t_late == t_base
    for k in range(1, len(base)):
        np.testing.assert_array_equal(late[k], base[k - 1])
    assert not np.array_equal(late[-1], base[-1])  # the robot moves: the offset shows
    dropped, t_drop, n_drop = _camera_log(tmp_path, "drop", **{"camera.frame_drop_prob": 0.5})
    assert 0 < n_drop < len(base) and len(dropped) + n_drop == len(base)
    for img, st in zip(dropped, t_drop, strict=True):  # the frames kept are the very same
        np.testing.assert_array_equal(img, base[t_base.index(st)])
    blur, _, _ = _camera_log(tmp_path, "blur", **{"camera.motion_blur_exposure_ms": 100})
    sharp_grad = np.mean([np.abs(np.diff(b.astype(float), axis=1)).mean() for b in base[-5:]])
    blur_grad = np.mean([np.abs(np.diff(b.astype(float), axis=1)).mean() for b in blur[-5:]])
    assert blur_grad < sharp_grad
    gain, _, _ = _camera_log(tmp_path, "gain", **{"camera.exposure_noise": 0.2})
    ratios = [g.mean() / b.mean() for g, b in zip(gain, base, strict=True)]
    assert np.std(ratios) > 0.05


def test_exposure_poses_are_centred_on_the_capture() -> None:
    world = get_world("corridor")
    traj = Trajectory(world.path, 0.5)
    t = np.array([2_000_000_000, 3_000_000_000], dtype=np.int64)
    poses = _exposure_poses(traj, t, 40.0)
    assert poses is not None and poses.shape == (2, 6, 3)
    centre = traj.truth(t)
    np.testing.assert_allclose(poses.mean(axis=1)[:, :2], centre[:, :2], atol=1e-4)  # accelerating
    assert _exposure_poses(traj, t, 0.0) is None


@pytest.mark.parametrize("setting, message", [
    ("camera.exposure_noise=-0.1", "camera.exposure_noise must be in"),
    ("camera.frame_drop_prob=1", r"camera.frame_drop_prob must be a probability in \[0, 1\)"),
    ("laser.max_range_prob=1.5", "laser.max_range_prob must be a probability"),
    ("odom.slip_rate_hz=-1", "odom.slip_rate_hz must be >= 0"),
    ("camera.motion_blur_exposure_ms=500", "must not exceed the frame period"),
    ("odom.heading_drift_rad_per_m=2", "within"),
])
def test_bad_settings_name_the_field(setting: str, message: str) -> None:
    cfg = apply_overrides(SimConfig(), [setting])
    with pytest.raises(ParamError, match=message):
        cfg.validate()
