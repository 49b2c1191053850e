"""``tagloc detect``: images and logs in, text / JSON / annotated images out, one-line errors."""

import json

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from tagloc_cli import geometry as geo
from tagloc_cli.cli.app import app
from tagloc_cli.tags.camera import CameraModel
from tagloc_cli.tags.detect import detect_inputs, make_detector
from tagrender import TagSpec, default_K, look_at_tag, render

K = default_K(640, 480)
T7 = look_at_tag(1.5, yaw_rad=0.6, offset_xy_m=(-0.3, 0.0))
T2 = look_at_tag(1.2, yaw_rad=-0.7, pitch_rad=0.3, offset_xy_m=(0.35, 0.05))


@pytest.fixture(scope="module")
def scene():
    img, truth = render(640, 480, K, [TagSpec(7, 0.16, T7), TagSpec(2, 0.16, T2)])
    return img, truth


@pytest.fixture
def files(tmp_path, scene):
    img, _ = scene
    png = tmp_path / "frame.png"
    cv2.imwrite(str(png), img)
    cam = tmp_path / "cam.yaml"
    cam.write_text(yaml.safe_dump(CameraModel(K, np.zeros(5), "plumb_bob", 640, 480).to_dict()))
    return png, cam


def _run(args):
    res = CliRunner().invoke(app, ["detect", *map(str, args)])
    return res.exit_code, res.stdout, res.stderr


def test_text_output_lists_ids_corners_and_poses(files):
    png, cam = files
    code, out, err = _run([png, "--camera-info", cam, "--tag-size", "0.16"])
    assert code == 0, err
    assert f"{png}: 2 tag(s)" in out
    assert "id 2:" in out and "id 7:" in out
    assert out.count("pose t [") == 2
    # Without size no pose, still the detections.
    code, out, _ = _run([png])
    assert code == 0 and "id 7:" in out and "pose" not in out


def test_json_output_has_official_corners_and_pose(files, scene):
    _, truth = scene
    png, cam = files
    code, out, err = _run([png, "--json", "--camera-info", cam, "--tag-size", "0.16"])
    assert code == 0, err
    data = json.loads(out)
    assert len(data) == 1 and data[0]["image"] == str(png)
    dets = {d["id"]: d for d in data[0]["detections"]}
    assert sorted(dets) == [2, 7]
    for tid, T in ((7, T7), (2, T2)):
        d = dets[tid]
        np.testing.assert_allclose(d["corners"], truth[tid], atol=0.6)
        np.testing.assert_allclose(d["pose"]["t"], T[:3, 3], atol=0.03)
        q_true = geo.matrix_to_quat(T[:3, :3])
        assert abs(float(np.dot(d["pose"]["q"], q_true))) > np.cos(np.radians(2.5) / 2)
        assert np.asarray(d["cov"]).shape == (6, 6)
        # The default detector is the official library: it reports both.
        assert d["decision_margin"] > 20 and d["hamming"] == 0


@pytest.mark.parametrize("spelling", ["--detector", "--tag-detector"])
def test_opencv_backend_by_either_option_spelling(files, scene, spelling):
    _, truth = scene
    png, _ = files
    code, out, err = _run([png, "--json", spelling, "opencv"])
    assert code == 0, err
    dets = {d["id"]: d for d in json.loads(out)[0]["detections"]}
    assert sorted(dets) == [2, 7]
    for tid, d in dets.items():
        np.testing.assert_allclose(d["corners"], truth[tid], atol=0.6)
        assert d["decision_margin"] is None and d["hamming"] is None  # OpenCV gives neither


def test_official_library_options_on_the_command_line(files):
    png, _ = files
    opts = ["--quad-decimate", "1.5", "--no-refine-edges", "--decode-sharpening", "0.5",
            "--nthreads", "2"]
    code, out, err = _run([png, "--json", *opts])
    assert code == 0, err
    margins = sorted(d["decision_margin"] for d in json.loads(out)[0]["detections"])
    assert len(margins) == 2
    cut = (margins[0] + margins[1]) / 2  # between the two tags' margins
    code, out, err = _run([png, "--json", "--min-decision-margin", cut, *opts])
    assert code == 0, err
    kept = [d["decision_margin"] for d in json.loads(out)[0]["detections"]]
    assert len(kept) == 1 and kept[0] > cut
    assert "--tag-detector" not in CliRunner().invoke(app, ["detect", "--help"]).stdout


def test_annotate_writes_images(files, tmp_path):
    png, _ = files
    out_dir = tmp_path / "ann"
    code, _, err = _run([png, png, "--annotate", out_dir])
    assert code == 0, err
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["frame_tags.png", "frame_tags_2.png"]
    img = cv2.imread(str(out_dir / "frame_tags.png"))
    assert img.shape == (480, 640, 3)
    # The outline is drawn in green: some pixels are now coloured.
    assert np.count_nonzero((img[:, :, 1] > 200) & (img[:, :, 0] < 100)) > 50


@pytest.mark.parametrize(
    ("make_args", "pattern"),
    [
        (lambda t, png, cam: [png, "--camera-info", t / "bad.yaml"], "camera_matrix"),
        (lambda t, png, cam: [png, "--camera-info", t / "nope.yaml"], "does not exist"),
        (lambda t, png, cam: [png, "--camera-info", t], "is a folder"),
        (lambda t, png, cam: [png, "--tag-size", "-0.1"], "--tag-size"),
        (lambda t, png, cam: [png, "--sigma-px", "0"], "--sigma-px"),
        (lambda t, png, cam: [png, "--family", "tag99"], "--family"),
        (lambda t, png, cam: [png, "--detector", "magic"], "--detector"),
        (lambda t, png, cam: [png, "--detector", "opencv", "--quad-decimate", "2"],
         "--quad-decimate: options of --detector apriltag"),
        (lambda t, png, cam: [png, "--quad-decimate", "0.5"], "quad_decimate"),
        (lambda t, png, cam: [png, "--nthreads", "0"], "nthreads"),
    ],
)
def test_bad_input_is_one_stderr_line_and_exit_2(tmp_path, files, make_args, pattern):
    png, cam = files
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    (tmp_path / "bad.yaml").write_text("image_width: 640\nimage_height: 480\ncamera_matrix: 3\n")
    (tmp_path / "notalog.bag").write_bytes(b"definitely not a bag")
    cv2.imwrite(str(tmp_path / "small.png"), np.full((60, 80), 128, np.uint8))
    code, out, err = _run(make_args(tmp_path, png, cam))
    assert code == 2
    assert pattern in err
    assert err.count("\n") == 1 and err.startswith("tagloc: error:")
    assert "Traceback" not in err and out == ""


@pytest.mark.parametrize("as_json", [True, False])
def test_unreadable_inputs_are_reported_and_the_others_processed(tmp_path, files, as_json):
    png, cam = files
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    cv2.imwrite(str(tmp_path / "small.png"), np.full((60, 80), 128, np.uint8))
    (tmp_path / "notalog.bag").write_bytes(b"definitely not a bag")
    bad = [tmp_path / "missing.png", tmp_path / "junk.png", tmp_path / "small.png",
           tmp_path / "notalog.bag"]
    args = [bad[0], png, bad[1], bad[2], bad[3], png, "--camera-info", cam, "--tag-size", "0.16"]
    code, out, err = _run([*args, "--json"] if as_json else args)
    assert code == 1
    lines = err.splitlines()
    assert len(lines) == 4 and all(ln.startswith("tagloc: warning:") for ln in lines)
    for path, why in zip(bad, ["does not exist", "cannot be decoded", "calibration is of 640x480 images",
                               "notalog.bag"], strict=True):
        assert any(str(path) in ln and why in ln for ln in lines), (path, lines)
    if not as_json:
        assert out.count(f"{png}: 2 tag(s)") == 2 and out.count("pose t [") == 4
        return
    data = json.loads(out)
    assert [r["image"] for r in data] == [str(bad[0]), str(png), str(bad[1]), str(bad[2]),
                                          str(bad[3]), str(png)]
    for i in (0, 2, 3, 4):
        assert set(data[i]) <= {"image", "log", "error"} and data[i]["error"]
    assert data[4]["log"] == str(bad[3])
    for i in (1, 5):
        assert "error" not in data[i] and sorted(d["id"] for d in data[i]["detections"]) == [2, 7]
        assert all("pose" in d for d in data[i]["detections"])


def test_tag_size_without_calibration_warns_once_no_pose(files):
    png, _ = files
    code, out, err = _run([png, png, "--tag-size", "0.16", "--json"])
    assert code == 0
    assert err.count("\n") == 1 and "--tag-size" in err and "no pose can be computed" in err
    assert all("pose" not in d for r in json.loads(out) for d in r["detections"])
    code, _, err = _run([png, "--json"])  # no size asked: nothing to warn about
    assert code == 0 and err == ""


def _write_log(path, scene_img):
    from tagloc_cli.logs import build
    from tagloc_cli.logs.writer import LogWriter

    with LogWriter(path, "mcap") as w:
        w.add_topic("/cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        w.add_topic("/cam/camera_info", "sensor_msgs/msg/CameraInfo")
        for i in range(2):
            stamp = 1_000_000_000 + i * 100_000_000
            w.write("/cam/camera_info", stamp, build.camera_info(
                w.store, stamp, "cam_optical", 640, 480, K, np.zeros(5)))
            data = build.encode_image(scene_img, "png")
            w.write("/cam/image_raw/compressed", stamp + 1,
                    build.compressed_image(w.store, stamp + 1, "cam_optical", data, "png"))


def test_log_input_uses_its_camera_info(tmp_path, scene):
    img, _ = scene
    log = tmp_path / "run.mcap"
    _write_log(log, img)
    frames = list(detect_inputs([log], make_detector(), tag_size_m=0.16))
    assert [f.stamp_ns for f in frames] == [1_000_000_001, 1_100_000_001]
    for f in frames:
        assert f.topic == "/cam/image_raw/compressed" and f.frame_id == "cam_optical"
        assert [d.id for d in f.detections] == [2, 7]
        assert all(p is not None for p in f.poses)
        np.testing.assert_allclose(f.poses[1].T_cam_tag[:3, 3], T7[:3, 3], atol=0.03)
    code, out, err = _run([log, "--json", "--tag-size", "0.16"])
    assert code == 0, err
    data = json.loads(out)
    assert [r["stamp_ns"] for r in data] == [1_000_000_001, 1_100_000_001]
    assert all("pose" in d for r in data for d in r["detections"])
    code, out, err = _run([log, "--image-topic", "/nope"])
    # a log without images on the topic asked, alone: nothing produced, one error line, exit 2
    assert code == 2 and "/nope" in err and err.startswith("tagloc: error:") and out == ""
    assert err.count("\n") == 1
    code, out, err = _run([log, log, "--image-topic", "/nope"])  # every input: the same
    assert code == 2 and out == "" and err.count("\n") == 1
    assert err.endswith("(and 1 more could not be read); nothing detected\n")


@pytest.mark.parametrize("as_json", [True, False])
def test_inputs_none_of_which_can_be_read_are_one_error_line_exit_2(tmp_path, as_json):
    """Nothing was produced: a user error (exit 2, one line, nothing on stdout), not the exit 1
    of a run that processed its other inputs."""
    (tmp_path / "map.yaml").write_text("image: map.pgm\nresolution: 0.05\n")
    for args, why in (([tmp_path / "missing.png"], "image '{}' does not exist".format(
                          tmp_path / "missing.png")),
                      ([tmp_path / "map.yaml"], "is not a ROS log")):
        code, out, err = _run([*args, "--json"] if as_json else args)
        assert code == 2 and out == "", (code, out, err)
        assert err.startswith("tagloc: error:") and why in err and err.count("\n") == 1, err
        assert err.endswith("; nothing detected\n")
