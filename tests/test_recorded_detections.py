"""Recorded detections as a tag source: types, the simulator's topic, fused replays, bad input."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli import geometry as geo
from tagloc_cli.cli.app import app
from tagloc_cli.errors import LogError, ParamError, SimError
from tagloc_cli.evaluation.association import interpolate_poses
from tagloc_cli.evaluation.ground_truth import read_log_ground_truth
from tagloc_cli.logs import LogWriter, open_log
from tagloc_cli.logs.typestores import DETECTION_ARRAY_TYPES
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps
from tagloc_cli.tagmap import load_tagmap
from tagloc_cli.tags.detect import make_detector
from tagloc_cli.tags.recorded import pose_only_estimate, reference_camera
from tagloc_cli.tags.survey import GROUND_TRUTH, survey_tags


def _sim(d: Path, name: str, fmt: str, detections: str, images: bool = True, seed: int = 7) -> Path:
    cfg = SimConfig(world="corridor", seed=seed, format=fmt, speed_mps=0.6, duration_s=20.0)
    cfg.laser.range_max_m = 5.0
    cfg.camera.detections = detections
    cfg.camera.images = images
    simulate(cfg, d / name)
    return d / name


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("recorded")
    write_world_maps("corridor", d)
    return {
        "dir": d,
        "both": _sim(d, "both", "ros2-sqlite3", "apriltag_msgs"),
        "corners": _sim(d, "corners", "ros2-sqlite3", "apriltag_msgs", images=False),
        "ros1": _sim(d, "ros1.bag", "ros1", "apriltag_ros", images=False),
        "isaac": _sim(d, "isaac.mcap", "ros2-mcap", "isaac_ros", images=False),
    }


def _config(d: Path, log: Path, **kw) -> ReplayConfig:
    fusion = kw.pop("fusion", {})
    return ReplayConfig(log, d / "corridor.yaml", mode="fused",
                        tags_path=kw.pop("tags", d / "corridor_tags.yaml"), seed=1,
                        initial=InitialPose.parse(None), fusion=fusion, **kw)


def _mean_error(res, log: Path) -> float:
    """Mean position error of a replay's estimates against the log's ground truth, metres."""
    idx, gt = interpolate_poses(read_log_ground_truth(log), res.stamps_ns(), max_gap_ns=10**8)
    assert len(idx) > 10
    d = res.poses()[idx, :2] - gt[:, :2]
    return float(np.mean(np.hypot(d[:, 0], d[:, 1])))


# --------------------------------------------------------------------------- types and the topic


@pytest.mark.parametrize("key, msgtype", [("corners", DETECTION_ARRAY_TYPES[1]),
                                          ("ros1", DETECTION_ARRAY_TYPES[0]),
                                          ("isaac", DETECTION_ARRAY_TYPES[2])])
def test_each_type_is_written_read_back_and_plays_the_detections_role(logs, key, msgtype):
    with open_log(logs[key]) as r:
        assert r.roles["detections"] == "/camera/detections"
        assert "image" not in r.roles
        evs = list(r.events(roles={"detections"}))
    assert evs and all(e.msgtype == msgtype and e.frame_id == "camera_optical_frame" for e in evs)
    tags = [t for e in evs for t in e.tags]
    assert len(tags) > 10
    if key == "ros1":
        assert all(t.corners_px is None and t.T_cam_tag is not None and t.size_m > 0 for t in tags)
    else:
        assert all(t.corners_px is not None and t.corners_px.shape == (4, 2) for t in tags)


def test_simulated_corners_follow_the_detectors_order_and_pixel_convention(logs):
    """The recorded corners agree with a detector run on the same log's images, corner by corner."""
    det = make_detector("tag36h11", "opencv")
    with open_log(logs["both"]) as r:
        frames = {}
        for ev in r.events(roles={"image", "detections"}):
            frames.setdefault(ev.stamp_ns, {})[type(ev).__name__] = ev
    diffs = []
    for f in frames.values():
        found = {d.id: d for d in det.detect(f["ImageEvent"].gray())}
        for t in f["DetectionsEvent"].tags:
            if t.id in found:
                diffs.append(found[t.id].corners_px - t.corners_px)
    d = np.array(diffs)
    assert len(d) > 10
    assert np.max(np.abs(d.mean(axis=(0, 1)))) < 0.2  # no half-pixel or corner-order offset
    assert np.median(np.abs(d)) < 0.6


def test_the_images_are_the_same_with_or_without_the_detections(logs, tmp_path):
    plain = _sim(tmp_path, "plain", "ros2-sqlite3", "none")
    with open_log(plain) as a, open_log(logs["both"]) as b:
        ia = [e.data.tobytes() for e in a.events(roles={"image"})]
        ib = [e.data.tobytes() for e in b.events(roles={"image"})]
    assert ia == ib


def test_simulate_refuses_a_detection_type_of_the_other_ros_version(tmp_path):
    cfg = SimConfig(world="corridor", format="ros1", duration_s=2.0)
    cfg.camera.detections = "apriltag_msgs"
    with pytest.raises(SimError, match="apriltag_ros"):
        cfg.validate()
    cfg = SimConfig(world="corridor", format="ros2-sqlite3", duration_s=2.0)
    cfg.camera.detections = "nonsense"
    with pytest.raises(SimError, match="apriltag_msgs"):
        cfg.validate()


# --------------------------------------------------------------------------- fused replays


def test_fused_replay_from_corners_matches_fusing_the_images(logs):
    d = logs["dir"]
    img = run_replay(_config(d, logs["both"], fusion={"tag_source": "images"}))
    det = run_replay(_config(d, logs["both"], fusion={"tag_source": "detections"}))
    assert img.fusion_stats["tag_source"] == "images"
    assert det.fusion_stats["tag_source"] == "detections"
    assert det.fusion_stats["fixes_accepted"] >= 10
    e_img, e_det = _mean_error(img, logs["both"]), _mean_error(det, logs["both"])
    assert e_det < 0.15 and e_det < 1.5 * e_img + 0.02


@pytest.mark.parametrize("key", ["corners", "ros1", "isaac"])
def test_detections_only_logs_fuse(logs, key):
    r = run_replay(_config(logs["dir"], logs[key]))
    assert r.fusion_stats["tag_source"] == "detections"
    assert r.fusion_stats["fixes_accepted"] >= 10
    assert any("tag source: detections" in w and "no images" in w for w in r.counters.warnings)
    assert _mean_error(r, logs[key]) < 0.15
    # the ROS1 poses carry no covariance: the model gives one
    assert (r.counters.counts.get("detections_model_covariance", 0) > 0) == (key == "ros1")


def test_auto_prefers_the_images_and_says_so(logs):
    r = run_replay(_config(logs["dir"], logs["both"]))
    assert r.fusion_stats["tag_source"] == "images"
    assert any("tag source: images" in w and "both" in w for w in r.counters.warnings)


def _copy_ros1(src: Path, dst: Path, edit) -> None:
    with open_log(src) as r:
        infos = dict(r.topics)
        with LogWriter(dst, "ros1") as w:
            added: set[str] = set()
            for topic, t_ns, msg in r.messages():
                out = edit(topic, msg)
                if out is None:
                    continue
                if topic not in added:
                    w.add_topic(topic, infos[topic].msgtype, latching=topic == "/tf_static")
                    added.add(topic)
                w.write(topic, t_ns, out)


def _edit_dets(msg, fn):
    return dataclasses.replace(msg, detections=[fn(dt) for dt in msg.detections])


def test_a_covariance_in_the_message_is_used_as_is(logs, tmp_path):
    cov = np.diag([1e-4, 1e-4, 4e-4, 1e-3, 1e-3, 1e-4]).ravel()

    def edit(topic, msg):
        if topic != "/camera/detections":
            return msg
        return _edit_dets(msg, lambda dt: dataclasses.replace(
            dt, pose=dataclasses.replace(dt.pose, pose=dataclasses.replace(dt.pose.pose,
                                                                           covariance=cov))))

    _copy_ros1(logs["ros1"], tmp_path / "cov.bag", edit)
    r = run_replay(_config(logs["dir"], tmp_path / "cov.bag"))
    assert r.fusion_stats["fixes_accepted"] >= 10
    assert r.counters.counts.get("detections_model_covariance", 0) == 0


def test_a_pose_only_size_that_differs_from_the_tag_map_is_warned_and_scaled(logs, tmp_path):
    def edit(topic, msg):
        if topic != "/camera/detections":
            return msg

        def wrong(dt):  # apriltag_ros configured with 2x the size: the pose is 2x as far
            p = dt.pose.pose.pose
            pos = dataclasses.replace(p.position, x=2 * p.position.x, y=2 * p.position.y,
                                      z=2 * p.position.z)
            return dataclasses.replace(dt, size=dt.size * 2, pose=dataclasses.replace(
                dt.pose, pose=dataclasses.replace(dt.pose.pose, pose=dataclasses.replace(
                    p, position=pos))))
        return _edit_dets(msg, wrong)

    _copy_ros1(logs["ros1"], tmp_path / "size.bag", edit)
    r = run_replay(_config(logs["dir"], tmp_path / "size.bag"))
    warns = [w for w in r.counters.warnings if "size" in w]
    assert len(warns) == 1 and "scaled by 0.5" in warns[0]
    assert r.counters.counts["detections_size_mismatch"] > 1
    assert _mean_error(r, tmp_path / "size.bag") < 0.15


def test_the_pose_only_model_keeps_the_pose_and_grows_with_distance_and_viewing_angle():
    def pose(dist, view_deg):
        R = geo.quat_to_matrix(geo.quat_from_rpy(0.0, math.radians(view_deg), 0.0))
        return geo.se3_from_rt(R, [0.1, 0.0, dist])

    cam = reference_camera()
    covs = {}
    for key, (dist, view) in {"near": (1.0, 0.0), "far": (4.0, 0.0), "oblique": (4.0, 60.0)}.items():
        T = pose(dist, view)
        _det, est = pose_only_estimate(3, T, 0.2, cam, 1.0)
        assert np.allclose(est.T_cam_tag, T, atol=1e-6)  # the recorded pose, as it was
        covs[key] = est.cov_cam_tag
    near, far, oblique = covs["near"], covs["far"], covs["oblique"]
    assert 100 < far[2, 2] / near[2, 2] < 400  # depth: sigma ~ d^2
    assert 8 < far[0, 0] / near[0, 0] < 40  # across the line of sight: sigma ~ d
    assert not np.allclose(oblique[3:, 3:], far[3:, 3:], rtol=0.2)  # the viewing angle counts
    assert np.all(np.linalg.eigvalsh(oblique) > 0)


def test_a_pose_only_log_without_camera_info_fuses_with_the_reference_camera(logs, tmp_path):
    _copy_ros1(logs["ros1"], tmp_path / "noinfo.bag",
               lambda topic, msg: None if topic.endswith("camera_info") else msg)
    r = run_replay(_config(logs["dir"], tmp_path / "noinfo.bag"))
    assert r.fusion_stats["fixes_accepted"] >= 10
    assert _mean_error(r, tmp_path / "noinfo.bag") < 0.15


# --------------------------------------------------------------------------- bad input


def test_asking_for_detections_in_a_log_without_them_names_the_supported_types(logs, tmp_path):
    plain = _sim(tmp_path, "plain.bag", "ros1", "none")
    with pytest.raises(LogError) as exc:
        run_replay(_config(logs["dir"], plain, fusion={"tag_source": "detections"}))
    msg = str(exc.value)
    assert all(t in msg for t in DETECTION_ARRAY_TYPES) and "plain.bag" in msg


def test_asking_for_images_in_a_detections_only_log_points_to_the_detections(logs):
    with pytest.raises(LogError, match="--tag-source detections"):
        run_replay(_config(logs["dir"], logs["ros1"], fusion={"tag_source": "images"}))


def test_detections_whose_frame_has_no_tf_name_the_frame_and_the_link(logs, tmp_path):
    def edit(topic, msg):
        if topic == "/camera/detections":
            return dataclasses.replace(msg, header=dataclasses.replace(msg.header,
                                                                       frame_id="tag_cam"))
        return msg

    _copy_ros1(logs["ros1"], tmp_path / "frame.bag", edit)
    with pytest.raises(LogError) as exc:
        run_replay(_config(logs["dir"], tmp_path / "frame.bag"))
    msg = str(exc.value)
    assert "'tag_cam'" in msg and "'base_link' -> 'tag_cam'" in msg and "/camera/detections" in msg


def test_a_detections_topic_and_no_tag_map_is_refused(logs):
    cfg = _config(logs["dir"], logs["ros1"])
    cfg = dataclasses.replace(cfg, tags_path=None)
    with pytest.raises(ParamError, match="--tags"):
        run_replay(cfg)


# --------------------------------------------------------------------------- detect and survey


def test_detect_prints_a_logs_recorded_detections_in_the_image_json(logs):
    runner = CliRunner()
    rec = runner.invoke(app, ["detect", str(logs["both"]), "--json", "--tag-size", "0.2",
                              "--tag-source", "detections"])
    img = runner.invoke(app, ["detect", str(logs["both"]), "--json", "--tag-size", "0.2"])
    assert rec.exit_code == 0 and img.exit_code == 0, rec.output + img.output
    r, i = json.loads(rec.stdout), json.loads(img.stdout)
    assert all(f["topic"] == "/camera/detections" for f in r)
    assert all(f["topic"] == "/camera/image_raw/compressed" for f in i)
    rd = [d for f in r for d in f["detections"]]
    idt = [d for f in i for d in f["detections"]]
    assert rd and set(rd[0]) == set(idt[0]) and set(r[0]) == set(i[0])
    by_stamp = {f["stamp_ns"]: {d["id"]: d for d in f["detections"]} for f in i}
    for f in r:
        for d in f["detections"]:
            other = by_stamp[f["stamp_ns"]].get(d["id"])
            if other is not None:
                assert np.allclose(d["pose"]["t"], other["pose"]["t"], atol=0.1)
    # a detections-only log: auto reads its detections (pose-only: the recorded poses)
    only = runner.invoke(app, ["detect", str(logs["ros1"]), "--json"])
    assert only.exit_code == 0, only.output
    frames = json.loads(only.stdout)
    assert any(f["detections"] and f["detections"][0]["pose"] for f in frames)


def test_survey_from_recorded_detections_finds_the_tags(logs):
    truth = load_tagmap(logs["dir"] / "corridor_tags.yaml")
    for key in ("corners", "ros1"):
        res = survey_tags(logs[key], GROUND_TRUTH, min_sightings=3, tag_source="detections")
        assert res.tagmap.tags, key
        for tid, t in res.tagmap.tags.items():
            err = np.linalg.norm(t.T_map_tag[:3, 3] - truth.tags[tid].T_map_tag[:3, 3])
            assert err < 0.05, (key, tid, err)


def test_bad_tag_source_options_exit_2_with_one_line(logs, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "corridor", "--out", str(tmp_path / "x.bag"),
                              "--detections", "apriltag_msgs"])
    assert res.exit_code == 2 and "apriltag_ros" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["tag-survey", str(logs["ros1"]), "--out", str(tmp_path / "t.yaml"),
                              "--tag-source", "images"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    res = runner.invoke(app, ["replay", str(logs["ros1"]), "--map",
                              str(logs["dir"] / "corridor.yaml"), "--mode", "fused", "--tags",
                              str(logs["dir"] / "corridor_tags.yaml"),
                              "--out", str(tmp_path / "run"), "--tag-source", "everything"])
    assert res.exit_code == 2 and "tag_source" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "run").exists()


def test_a_ros2_bag_without_definitions_reads_the_types_tagloc_registers(logs, tmp_path):
    import shutil
    import sqlite3

    bare = tmp_path / "bare"
    shutil.copytree(logs["corners"], bare)
    for db in bare.glob("*.db3"):
        con = sqlite3.connect(db)
        con.execute("DELETE FROM message_definitions")
        con.commit()
        con.close()
    with open_log(bare) as r:
        assert r.roles["detections"] == "/camera/detections"
        tags = [t for e in r.events(roles={"detections"}) for t in e.tags]
    with open_log(logs["corners"]) as r:
        want = [t for e in r.events(roles={"detections"}) for t in e.tags]
    assert len(tags) == len(want) > 10
    assert all(np.array_equal(a.corners_px, b.corners_px) for a, b in zip(tags, want, strict=True))
