"""A tag map whose frame_id is not the run's global frame: one warning line, the same run.

tagloc has no transform between frames, so such a map's poses are used as map poses, as they
always were (a map written by another tool may call the map frame 'world' and be right); the
run says so once, through its warnings, and otherwise does exactly what it did.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.tagmap import load_tagmap

BODY = "family: tag36h11\ntags:\n  - id: 0\n    position: [1, 0, 0.5]\n    orientation: [0, 0, 0, 1]\n"


def _tagmap(tmp_path: Path, head: str, name: str = "tags.yaml") -> Path:
    path = tmp_path / name
    path.write_text(head + BODY)
    return path


def test_the_warning_names_the_file_both_frames_and_what_is_done(tmp_path):
    from tagloc_cli.tagmap import frame_id_warning

    path = _tagmap(tmp_path, "frame_id: world\n")
    tm = load_tagmap(path)  # the loader stays pure: read, not refused, nothing said
    assert tm.frame_id == "world" and tm.ids() == [0]
    assert frame_id_warning(tm, str(path)) == (
        f"tag map {path}: frame_id 'world' is not the run's map frame 'map'; its poses are used "
        "as 'map' poses")
    # ROS 1's '/map' is the map frame (tf2 strips the slash); no frame_id (or a null one) is the map's
    for head in ("frame_id: map\n", "frame_id: /map\n", "", "frame_id:\n"):
        tm = load_tagmap(_tagmap(tmp_path, head))
        assert tm.frame_id.lstrip("/") == "map"
        assert frame_id_warning(tm, "tags.yaml") is None, head
    # a missing frame_id is the map's: the loaded map says 'map', as one written so
    assert load_tagmap(_tagmap(tmp_path, "")).to_dict() == load_tagmap(_tagmap(tmp_path, "frame_id: map\n")).to_dict()


def test_global_frame_id_is_read_from_the_filter_parameters():
    from tagloc_cli.replay.frames import global_frame_id

    assert global_frame_id({}) == "map"
    assert global_frame_id({"global_frame_id": "/world"}) == "world"
    assert global_frame_id({"global_frame_id": "map", "alpha1": 0.1}) == "map"


# --------------------------------------------------------------------------- the commands


@pytest.fixture(scope="module")
def D(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s corridor log with recorded detections (no images: fast), its maps and one tag map
    per frame_id, the same tags in each."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps

    d = tmp_path_factory.mktemp("frame")
    write_world_maps("corridor", d)
    cfg = SimConfig(world="corridor", seed=3, format="ros1", duration_s=4.0)
    cfg.camera.rate_hz = 4.0
    cfg.camera.detections = "apriltag_ros"
    cfg.camera.images = False
    simulate(cfg, d / "log.bag")
    text = (d / "corridor_tags.yaml").read_text()
    assert "frame_id: map\n" in text
    for name, line in (("map", "frame_id: map\n"), ("world", "frame_id: world\n"),
                       ("slash", "frame_id: /map\n"), ("none", "")):
        (d / f"tags_{name}.yaml").write_text(text.replace("frame_id: map\n", line))
    (d / "route.csv").write_text("x,y,yaw\n6,0,0\n7,0,0\n")
    (d / "amcl.yaml").write_text("amcl:\n  ros__parameters:\n    global_frame_id: world\n")
    return d


def _replay(D: Path, out: Path, tags: str, *extra: str):
    res = CliRunner().invoke(app, [
        "replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"), "--out", str(out),
        "--quiet", "--mode", "fused", "--tags", str(D / f"tags_{tags}.yaml"), "--max-particles",
        "300", "--min-particles", "100", *extra])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return res


def _frame_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if "frame_id" in ln]


@pytest.mark.parametrize("update", ["hybrid", "resample"])
def test_replay_warns_once_and_replays_bit_for_bit(D, tmp_path, update):
    ref = _replay(D, tmp_path / "map", "map", "--tag-update", update)
    assert _frame_lines(ref.stderr) == []
    rj = json.loads((tmp_path / "map" / "run.json").read_text())
    assert rj["fusion_stats"]["fixes_accepted"] > 0  # the tag map's poses were used
    res = _replay(D, tmp_path / "world", "world", "--tag-update", update)
    assert _frame_lines(res.stderr) == [
        f"tagloc: warning: tag map {D / 'tags_world.yaml'}: frame_id 'world' is not the run's map "
        "frame 'map'; its poses are used as 'map' poses"]
    for f in ("trajectory.tum", "trajectory.csv", "odometry.tum"):
        assert (tmp_path / "world" / f).read_bytes() == (tmp_path / "map" / f).read_bytes(), f


def test_replay_says_nothing_for_ros1s_map_frame_or_no_frame_id(D, tmp_path):
    for tags in ("slash", "none"):
        assert _frame_lines(_replay(D, tmp_path / tags, tags).stderr) == [], tags
    assert len(_frame_lines(_replay(D, tmp_path / "world", "world").stderr)) == 1


def test_replay_compares_with_map_whatever_global_frame_id_says(D, tmp_path):
    """A nav2 file's global_frame_id does not rename the run's map frame (run.json, the
    trajectories and evaluate --tags call it 'map'): replay judges the tag map as evaluate does."""
    params = ("--params", str(D / "amcl.yaml"))
    lines = _frame_lines(_replay(D, tmp_path / "w", "world", *params).stderr)
    assert len(lines) == 1 and "frame_id 'world' is not the run's map frame 'map'" in lines[0]
    assert _frame_lines(_replay(D, tmp_path / "m", "map", *params).stderr) == []


def test_simulate_warns_once_and_writes_the_same_log(D, tmp_path):
    def sim(tags: str) -> tuple[str, bytes]:
        out = tmp_path / f"{tags}.bag"
        res = CliRunner().invoke(app, ["simulate", "--out", str(out), "--map", str(D / "corridor.yaml"),
                                       "--route", str(D / "route.csv"), "--tags",
                                       str(D / f"tags_{tags}.yaml"), "--camera-rate", "2",
                                       "--images", "--detections", "apriltag_ros"])
        assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
        return res.stderr, out.read_bytes()

    err_map, log_map = sim("map")
    err_world, log_world = sim("world")
    assert _frame_lines(err_map) == []
    assert _frame_lines(err_world) == [
        f"tagloc: warning: tag map {D / 'tags_world.yaml'}: frame_id 'world' is not the simulated "
        "map's frame 'map'; its poses are used as 'map' poses"]
    assert log_world == log_map


def test_a_batch_case_carries_the_warning_in_its_warnings(D, tmp_path):
    """batch (and tune, whose trials are batch cases): the case's replay says it once, into the
    case's warnings (metrics.json)."""
    from tagloc_cli.batch.cases import DigestCache, expand_cases, run_case
    from tagloc_cli.batch.manifest import load_manifest

    found = {}
    for tags in ("map", "world"):
        m = tmp_path / f"{tags}.yaml"
        m.write_text(f"logs:\n  - log: {D / 'log.bag'}\n    map: {D / 'corridor.yaml'}\n    tags: "
                     f"{D / f'tags_{tags}.yaml'}\nparams:\n  f: {{mode: fused, max_particles: 300, "
                     "min_particles: 100}\n")
        (case,) = expand_cases(load_manifest(m), DigestCache(None))
        found[tags] = [w for w in run_case(case)["warnings"] if "frame_id" in w]
    assert found["map"] == []
    assert found["world"] == [
        f"tag map {D / 'tags_world.yaml'}: frame_id 'world' is not the run's map frame 'map'; its "
        "poses are used as 'map' poses"]


def test_batch_says_it_once_for_all_its_cases(D, tmp_path):
    """The batch's console: one line for the manifest's tag map, however many cases replay it."""
    from tagloc_cli.batch.cases import tag_map_warnings
    from tagloc_cli.batch.manifest import load_manifest

    m = tmp_path / "m.yaml"
    text = (f"logs:\n  - log: {D / 'log.bag'}\n    map: {D / 'corridor.yaml'}\n    tags: "
            f"{D / 'tags_world.yaml'}\nparams:\n  a: {{mode: amcl}}\n  f: {{mode: fused}}\n"
            "  g: {mode: fused, alpha1: 0.3}\ndefaults: {max_particles: 300, min_particles: 100}\n"
            "seeds: 2\n")
    m.write_text(text)
    man = load_manifest(m)
    assert tag_map_warnings(man.logs, [man.sets["a"]]) == []  # amcl mode uses no tag map
    m.write_text(text.replace("tags_world", "tags_map"))
    assert tag_map_warnings(load_manifest(m).logs, list(load_manifest(m).sets.values())) == []
    m.write_text(text.replace("  f: {mode: fused}\n  g: {mode: fused, alpha1: 0.3}\n", "  f: {mode: fused}\n"))
    res = CliRunner().invoke(app, ["batch", str(m), "--out", str(tmp_path / "out"), "--jobs", "1",
                                   "--quiet"])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    assert _frame_lines(res.stderr) == [
        f"tagloc: warning: tag map {D / 'tags_world.yaml'}: frame_id 'world' is not the run's map "
        "frame 'map'; its poses are used as 'map' poses"]
    assert tag_map_warnings(man.logs, list(man.sets.values())) == [_frame_lines(res.stderr)[0][17:]]


def test_tune_says_it_once_before_its_trials(D, tmp_path):
    pytest.importorskip("optuna")
    m = tmp_path / "m.yaml"
    m.write_text(f"logs:\n  - log: {D / 'log.bag'}\n    map: {D / 'corridor.yaml'}\n    tags: "
                 f"{D / 'tags_world.yaml'}\nparams:\n  f: {{mode: fused, min_particles: 100, "
                 "max_particles: 300}\nseeds: [0]\n")
    space = tmp_path / "space.yaml"
    space.write_text("alpha1: {low: 0.01, high: 1.0, log: true}\n")
    res = CliRunner().invoke(app, ["tune", str(m), "--space", str(space), "--trials", "2",
                                   "--out", str(tmp_path / "tuned"), "--jobs", "1"])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    assert _frame_lines(res.stderr) == [
        f"tagloc: warning: tag map {D / 'tags_world.yaml'}: frame_id 'world' is not the run's map "
        "frame 'map'; its poses are used as 'map' poses"]
