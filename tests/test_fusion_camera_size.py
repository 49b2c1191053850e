"""A camera calibration of another size than the images is refused before a fused replay.

Intrinsics scale with the resolution: a 320x240 calibration used on 640x480 images puts every
tag at twice its distance, and the run used to go on with wrong fixes, exit 0, nothing said.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from tagloc_cli.cli.app import app


@pytest.fixture(scope="module")
def D(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s corridor log with compressed images (640x480), its maps and tag map, and two
    calibrations of its camera: its own and one of half the size."""
    from tagloc_cli.logs import open_log
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps
    from tagloc_cli.tags.camera import log_camera

    d = tmp_path_factory.mktemp("camsize")
    write_world_maps("corridor", d)
    cfg = SimConfig(world="corridor", seed=3, format="ros1", duration_s=2.0)
    cfg.camera.rate_hz = 4.0
    simulate(cfg, d / "log.bag")
    with open_log(d / "log.bag") as reader:
        cam = log_camera(reader)
    assert cam is not None and (cam.width, cam.height) == (640, 480)
    own = cam.to_dict()
    (d / "cam640.yaml").write_text(yaml.safe_dump(own))
    half = cam.to_dict()
    half["image_width"], half["image_height"] = 320, 240
    k = half["camera_matrix"]["data"]
    for i in (0, 2, 4, 5):  # fx, cx, fy, cy: the same lens at half the resolution
        k[i] /= 2
    (d / "cam320.yaml").write_text(yaml.safe_dump(half))
    return d


def _replay(D: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, [
        "replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"), "--out", str(out),
        "--quiet", "--mode", "fused", "--tags", str(D / "corridor_tags.yaml"),
        "--max-particles", "200", "--min-particles", "100", *extra])


def test_a_calibration_of_another_size_is_refused_naming_both_sizes_and_the_file(D, tmp_path):
    res = _replay(D, tmp_path / "run", "--camera-info", str(D / "cam320.yaml"))
    assert res.exit_code == 2, (res.stdout, res.stderr, res.exception)
    assert res.stderr == (
        f"tagloc: error: camera calibration {str(D / 'cam320.yaml')!r} is of 320x240 images, but "
        "the images on '/camera/image_raw/compressed' are 640x480; expected the images' "
        "calibration (intrinsics scale with the resolution)\n")
    assert not (tmp_path / "run").exists()


def test_the_images_own_calibration_is_used_as_the_logs(D, tmp_path):
    ref = _replay(D, tmp_path / "log")
    res = _replay(D, tmp_path / "file", "--camera-info", str(D / "cam640.yaml"))
    assert ref.exit_code == 0 and res.exit_code == 0, (ref.stderr, res.stderr)
    assert ((tmp_path / "file" / "trajectory.tum").read_bytes()
            == (tmp_path / "log" / "trajectory.tum").read_bytes())


def test_the_logs_own_camera_info_of_another_size_is_refused(D, tmp_path, monkeypatch):
    from tagloc_cli.tags import camera as camera_mod

    real = camera_mod.log_camera

    def halved(reader):  # the log's CameraInfo as a driver in another mode would publish it
        cam = real(reader)
        return camera_mod.CameraModel(cam.K, cam.D, cam.distortion_model, 320, 240)

    monkeypatch.setattr(camera_mod, "log_camera", halved)
    res = _replay(D, tmp_path / "run")
    assert res.exit_code == 2
    assert res.stderr.startswith(f"tagloc: error: the CameraInfo on '/camera/camera_info' in "
                                 f"{str(D / 'log.bag')!r} is of 320x240 images, but the images on")
