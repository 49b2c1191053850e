"""TfBuffer: chains in both directions, interpolation, tolerance, errors."""

from __future__ import annotations

import numpy as np
import pytest

from tagloc_cli import geometry
from tagloc_cli.logs import TfBuffer, TfError

OPT_Q = (-0.5, 0.5, -0.5, 0.5)


def _buffer() -> TfBuffer:
    tf = TfBuffer(tolerance_ns=10)
    tf.add("base_link", "camera_link", 0, geometry.se3_from_tq((0.1, 0.0, 0.5), (0, 0, 0, 1)), True)
    tf.add("camera_link", "camera_optical_frame", 0, geometry.se3_from_tq((0, 0, 0), OPT_Q), True)
    tf.add("/base_link", "/laser", 0, geometry.se3_from_se2((0.2, 0.0, np.pi / 2)), True)
    # odom -> base_link moves from (0,0,0) at t=100 to (2,0,pi/2) at t=200
    tf.add("odom", "base_link", 100, geometry.se3_from_se2((0.0, 0.0, 0.0)), False)
    tf.add("odom", "base_link", 200, geometry.se3_from_se2((2.0, 0.0, np.pi / 2)), False)
    tf.add("map", "odom", 0, geometry.se3_from_se2((1.0, 1.0, 0.0)), True)
    return tf


def test_chain_down_and_inverse() -> None:
    tf = _buffer()
    T = tf.lookup("base_link", "camera_optical_frame", None)
    # a point 1 m in front of the camera (optical +z) is 1 m ahead of base_link (+x)
    p = T @ np.array([0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(p[:3], [1.1, 0.0, 0.5], atol=1e-12)
    # a point to the camera's right (optical +x) is to the robot's right (-y)
    np.testing.assert_allclose((T @ np.array([1.0, 0, 0, 1]))[:3], [0.1, -1.0, 0.5], atol=1e-12)
    Tinv = tf.lookup("camera_optical_frame", "base_link", None)
    np.testing.assert_allclose(Tinv @ T, np.eye(4), atol=1e-12)
    # through a common ancestor: laser seen from the camera
    T_cam_laser = tf.lookup("camera_optical_frame", "laser", 150)
    expect = np.linalg.inv(T) @ tf.lookup("base_link", "laser", 150)
    np.testing.assert_allclose(T_cam_laser, expect, atol=1e-12)
    assert tf.is_static_chain("camera_optical_frame", "laser")
    assert not tf.is_static_chain("odom", "laser")
    assert not tf.is_static_chain("map", "nowhere")


def test_interpolation_linear_and_slerp() -> None:
    tf = _buffer()
    T = tf.lookup("odom", "base_link", 150)
    np.testing.assert_allclose(T[:3, 3], [1.0, 0.0, 0.0], atol=1e-12)
    assert geometry.yaw_from_matrix(T[:3, :3]) == pytest.approx(np.pi / 4)
    T = tf.lookup("odom", "base_link", 175)
    assert geometry.yaw_from_matrix(T[:3, :3]) == pytest.approx(3 * np.pi / 8)
    # full chain map -> laser at t=200
    T = tf.lookup("map", "laser", 200)
    np.testing.assert_allclose(geometry.se3_to_se2(T), [3.0, 1.2, np.pi], atol=1e-9)
    # exact samples are returned as given
    np.testing.assert_allclose(tf.lookup("base_link", "odom", 100), np.eye(4), atol=1e-12)


def test_tolerance_and_extrapolation_error() -> None:
    tf = _buffer()
    np.testing.assert_allclose(tf.lookup("odom", "base_link", 205)[0, 3], 2.0)  # within 10 ns
    with pytest.raises(TfError, match=r"'odom' -> 'base_link' at stamp 250 ns .* after the last"):
        tf.lookup("odom", "base_link", 250)
    with pytest.raises(TfError, match="before the first"):
        tf.lookup("map", "laser", 50)
    np.testing.assert_allclose(tf.lookup("odom", "base_link", 250, tolerance_ns=100)[0, 3], 2.0)


def test_no_path_and_unknown_frames() -> None:
    tf = _buffer()
    tf.add("world", "tag_0", 0, np.eye(4), True)
    with pytest.raises(TfError, match=r"no TF path from 'tag_0' to 'laser'.*edges: \["):
        tf.lookup("laser", "tag_0", 0)
    with pytest.raises(TfError, match=r"TF frame 'lidar' unknown; frames: \['base_link'"):
        tf.lookup("base_link", "lidar", 0)
    assert tf.frames() == sorted(
        ["base_link", "camera_link", "camera_optical_frame", "laser", "map", "odom", "tag_0", "world"]
    )
    assert ("odom", "base_link", False) in tf.edges() and ("base_link", "laser", True) in tf.edges()
    assert tf.samples("odom", "base_link") == 2 and tf.time_range("odom", "base_link") == (100, 200)
    assert tf.can_transform("map", "camera_optical_frame") and not tf.can_transform("map", "tag_0")


def test_out_of_order_samples_are_sorted() -> None:
    tf = TfBuffer()
    for t in (300, 100, 200):
        tf.add("a", "b", t, geometry.se3_from_se2((t / 100.0, 0.0, 0.0)), False)
    assert tf.lookup("a", "b", 150)[0, 3] == pytest.approx(1.5)
    assert tf.lookup("a", "b", 250)[0, 3] == pytest.approx(2.5)
    with pytest.raises(TfError, match="to itself"):
        tf.add("a", "a", 0, np.eye(4), True)
