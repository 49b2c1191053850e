"""Camera model: ROS calibration YAML, CameraInfo events, undistortion."""

from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from tagloc_cli.errors import CameraError
from tagloc_cli.tags.camera import CameraModel, load_camera_yaml

K = np.array([[520.0, 0.0, 318.5], [0.0, 515.0, 241.2], [0.0, 0.0, 1.0]])


def _calib(**over):
    data = {
        "image_width": 640,
        "image_height": 480,
        "camera_name": "cam",
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.ravel().tolist()},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [-0.28, 0.07, 1e-3, -5e-4, 0.0]},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": [0.0] * 12},
    }
    data.update(over)
    return data


def _write(tmp_path, data, name="cam.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def test_load_ros_calibration_yaml(tmp_path):
    cam = load_camera_yaml(_write(tmp_path, _calib()))
    np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(cam.D, [-0.28, 0.07, 1e-3, -5e-4, 0.0])
    assert (cam.width, cam.height, cam.distortion_model) == (640, 480, "plumb_bob")
    assert cam.has_distortion
    # to_dict writes the same format back.
    again = load_camera_yaml(_write(tmp_path, cam.to_dict(), "again.yaml"))
    np.testing.assert_array_equal(again.K, cam.K)
    np.testing.assert_array_equal(again.D, cam.D)


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ("camera_matrix: [1, 2", "not valid YAML"),
        ("- 1\n- 2\n", "expected a mapping"),
        ({k: v for k, v in _calib().items() if k != "camera_matrix"}, "missing key 'camera_matrix'"),
        (_calib(camera_matrix={"rows": 3, "cols": 3, "data": [1, 2, 3]}), "3x3 but has 3"),
        (_calib(camera_matrix={"rows": 3, "cols": 3, "data": [0] * 9}), "all zeros"),
        (_calib(camera_matrix={"rows": 3, "cols": 3, "data": ["a"] * 9}), "list of numbers"),
        (_calib(distortion_model="kannala"), "distortion_model 'kannala' unknown"),
        (_calib(distortion_model="equidistant"), "takes 4 coefficients, got 5"),
        (_calib(image_width="wide"), "must be integers"),
        (_calib(image_width=0), "image size 0x480"),
    ],
)
def test_bad_calibration_files_give_one_line_errors(tmp_path, data, pattern):
    p = _write(tmp_path, data)
    with pytest.raises(CameraError, match=pattern) as info:
        load_camera_yaml(p)
    assert "\n" not in str(info.value)
    assert str(p) in str(info.value)


def test_missing_calibration_file(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        load_camera_yaml(tmp_path / "nope.yaml")


def test_from_camera_info_event_duck_typed():
    ev = SimpleNamespace(K=K, D=np.array([0.1, -0.02, 0.0, 0.0]), distortion_model="equidistant",
                         width=640, height=480)
    cam = CameraModel.from_camera_info_event(ev)
    assert cam.distortion_model == "equidistant"
    np.testing.assert_array_equal(cam.K, K)
    # Uncalibrated drivers: empty model and no coefficients is a distortion-free camera...
    ev2 = SimpleNamespace(K=K.ravel().tolist(), D=[], distortion_model="", width=640, height=480)
    assert not CameraModel.from_camera_info_event(ev2).has_distortion
    # ...but a K of zeros cannot be used.
    ev3 = SimpleNamespace(K=[0.0] * 9, D=[], distortion_model="", width=640, height=480)
    with pytest.raises(CameraError, match="all zeros"):
        CameraModel.from_camera_info_event(ev3, "/cam/camera_info")


@pytest.mark.parametrize(
    ("model", "D"),
    [
        ("plumb_bob", [-0.3, 0.12, 1e-3, -2e-3, -0.02]),
        ("rational_polynomial", [0.5, -0.2, 1e-3, 1e-3, 0.01, 0.8, -0.1, 0.02]),
        ("equidistant", [0.05, -0.02, 0.01, -0.003]),
    ],
)
def test_undistort_inverts_project(model, D):
    cam = CameraModel(K, np.array(D), model, 640, 480)
    rng = np.random.default_rng(4)
    # Points spread over the whole image, out to its corners.
    pts = np.column_stack([rng.uniform(-0.55, 0.55, 200), rng.uniform(-0.42, 0.42, 200),
                           np.ones(200)]) * rng.uniform(0.5, 5.0, (200, 1))
    distorted = cam.project(pts)
    ideal = pts[:, :2] / pts[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.abs(distorted - ideal).max() > 5.0  # the distortion is strong enough to matter
    np.testing.assert_allclose(cam.undistort_points(distorted), ideal, atol=1e-3)


def test_no_distortion_is_identity():
    cam = CameraModel(K, np.zeros(5), "plumb_bob", 640, 480)
    px = np.array([[1.0, 2.0], [600.0, 400.0]])
    np.testing.assert_array_equal(cam.undistort_points(px), px)
    assert cam.undistort_points(np.zeros((0, 2))).shape == (0, 2)
