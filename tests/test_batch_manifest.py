"""The batch manifest: expansion, precedence of parameters, and every problem listed at once."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.batch.cases import DigestCache, expand_cases
from tagloc_cli.batch.manifest import load_manifest
from tagloc_cli.cli.app import app
from tagloc_cli.errors import BatchError
from test_batch_support import write_map


def _tree(tmp_path: Path) -> Path:
    write_map(tmp_path)
    (tmp_path / "tags.yaml").write_text(
        "family: tag36h11\ndefault_size_m: 0.16\ntags:\n  - id: 0\n    position: [1.0, 0.02, 0.5]\n"
        "    orientation: [0.5, -0.5, -0.5, 0.5]\n")
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("b_run.bag", "a_run.bag", "c.mcap"):
        (logs / name).write_bytes(name.encode())
    (logs / "folder_bag").mkdir()
    (logs / "folder_bag" / "metadata.yaml").write_text("x")
    return tmp_path


def test_expansion_globs_seeds_and_labels(tmp_path: Path) -> None:
    _tree(tmp_path)
    (tmp_path / "gt.tum").write_text("0.0 0 0 0 0 0 0 1\n")
    m = tmp_path / "m.yaml"
    m.write_text(
        "logs:\n"
        "  - log: logs/*_run.bag\n    map: room.yaml\n    ground_truth: /truth\n"
        "  - log: logs/folder_bag\n    map: room.yaml\n    name: office\n    ground_truth: gt.tum\n"
        "    initial_pose: [1.0, 2.0, 0.5]\n    topics: {scan: /base_scan}\n"
        "params:\n  amcl: {mode: amcl}\n  lost: {mode: amcl, initial: global}\n"
        "seeds: 3\n")
    man = load_manifest(m)
    assert [e.label for e in man.logs] == ["a_run", "b_run", "office"]
    assert man.seeds == [0, 1, 2]
    assert man.logs[0].ground_truth == f"{(tmp_path / 'logs' / 'a_run.bag').resolve()}:/truth"
    assert man.logs[2].ground_truth == str((tmp_path / "gt.tum").resolve())
    assert man.logs[2].initial.kind == "pose" and man.logs[2].initial.pose == (1.0, 2.0, 0.5)
    assert man.logs[2].topics == {"scan": "/base_scan"}
    cases = expand_cases(man, DigestCache(None))
    assert len(cases) == 3 * 2 * 3
    assert cases[0].name == "a_run__amcl__s0" and cases[-1].name == "office__lost__s2"
    by = {c.name: c for c in cases}
    assert by["office__lost__s1"].initial.kind == "global"  # the set's start wins
    assert by["office__amcl__s1"].initial.kind == "pose"
    assert by["a_run__amcl__s0"].initial.kind == "gt"
    # every filter parameter is resolved (nav2 defaults filled in)
    assert by["a_run__amcl__s0"].filter_params["alpha1"] == 0.2
    assert by["a_run__amcl__s0"].filter_params["max_particles"] == 2000
    assert by["a_run__amcl__s0"].fusion_params == {}


def test_parameter_precedence(tmp_path: Path) -> None:
    _tree(tmp_path)
    (tmp_path / "d.yaml").write_text("alpha3: 0.33\nalpha1: 0.11\n")
    (tmp_path / "nav2.yaml").write_text(
        "amcl:\n  ros__parameters:\n    alpha1: 0.6\n    alpha2: 0.3\n    base_frame_id: base\n"
        "tagloc:\n  ros__parameters:\n    tag_update: weight\n")
    m = tmp_path / "m.yaml"
    m.write_text(
        "logs:\n  - log: logs/c.mcap\n    map: room.yaml\n    tags: tags.yaml\n"
        "defaults: {mode: fused, params: d.yaml, alpha1: 0.5, tag_max_distance_m: 4.0}\n"
        "params:\n"
        "  plain: {}\n"
        "  tuned: {params: nav2.yaml, overrides: {alpha2: 0.4}}\n"
        "  laser: {mode: amcl, max_particles: 900}\n")
    man = load_manifest(m)
    plain, tuned, laser = man.sets["plain"], man.sets["tuned"], man.sets["laser"]
    assert plain.mode == tuned.mode == "fused" and laser.mode == "amcl"
    assert plain.filter_params["alpha1"] == 0.5  # defaults inline over the defaults file
    assert plain.filter_params["alpha3"] == 0.33
    assert tuned.filter_params["alpha1"] == 0.6  # the set's file over the defaults
    assert tuned.filter_params["alpha2"] == 0.4  # the set's inline over its file
    assert tuned.fusion_params["tag_update"] == "weight"
    assert tuned.fusion_params["tag_max_distance_m"] == 4.0
    assert plain.fusion_params["tag_update"] == "hybrid"  # the fusion default
    assert laser.filter_params["max_particles"] == 900 and laser.fusion_params == {}
    # the nav2 keys replay reads (D11) reach the case; a set not naming them has none
    assert tuned.filter_params["base_frame_id"] == "base"
    assert "base_frame_id" not in plain.filter_params


def test_a_global_start_with_a_covariance_is_refused(tmp_path: Path) -> None:
    """D12 in a manifest: initial_pose global with an initial_cov ran global, the covariance dropped."""
    _tree(tmp_path)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: logs/c.mcap\n    map: room.yaml\n    initial_pose: global\n"
                 "    initial_cov: [1, 1, 1]\n")
    with pytest.raises(BatchError, match=r"logs\[0\]: initial_pose global takes no initial_cov"):
        load_manifest(m)
    # and a replay given one anyway (a case built by other code) refuses it, naming both
    import numpy as np

    from tagloc_cli.errors import ParamError
    from tagloc_cli.replay import InitialPose

    init = InitialPose("global", np.zeros(3), (1.0, 1.0, 1.0), source="manifest initial_pose",
                       cov_source="manifest initial_cov")
    with pytest.raises(ParamError, match=r"a global start \(manifest initial_pose\) takes no "
                                         r"covariance, but manifest initial_cov gave 1,1,1"):
        init.check()


def test_nav2_frame_keys_of_a_set_reach_the_replay(tmp_path: Path) -> None:
    """A set's base_frame_id / scan_topic were dropped by the manifest (replay --params read
    them): batch and tune ran with the detected ones silently."""
    from logbuild import write_log
    from tagloc_cli.batch.cases import run_case
    from tagloc_cli.errors import ParamError

    _tree(tmp_path)
    write_log(tmp_path / "logs" / "real.bag", "ros1")
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: logs/real.bag\n    map: room.yaml\n"
                 "params:\n  odom: {base_frame_id: /odom, scan_topic: scan}\n")
    (case,) = expand_cases(load_manifest(m), DigestCache(None))
    assert case.filter_params["base_frame_id"] == "/odom"
    assert case.filter_params["scan_topic"] == "scan"
    with pytest.raises(ParamError, match=r"the parameters' base_frame_id 'odom' is the odometry frame"):
        run_case(case)


def test_every_problem_is_listed_at_once(tmp_path: Path) -> None:
    _tree(tmp_path)
    m = tmp_path / "m.yaml"
    m.write_text(
        "logs:\n"
        "  - log: logs/missing.bag\n    map: room.yaml\n"
        "  - log: logs/*.nothing\n    map: room.yaml\n"
        "  - log: logs/c.mcap\n    map: nowhere.yaml\n    colour: red\n"
        "  - log: logs/a_run.bag\n    map: room.yaml\n"
        "params:\n"
        "  typo: {alpah1: 0.3}\n"
        "  tagtypo: {mode: fused, tag_updat: weight}\n"
        "  fused: {mode: fused}\n"
        "  bad_value: {max_particles: 10, min_particles: 100}\n"
        "  nofile: {params: absent.yaml}\n"
        "  mode: {mode: fancy}\n"
        "seeds: [0, -1]\n"
        "sedes: 3\n")
    with pytest.raises(BatchError) as info:
        load_manifest(m)
    msg = str(info.value)
    assert "\n" not in msg
    for part in ("logs[0].log: 'logs/missing.bag' does not exist",
                 "logs[1].log: 'logs/*.nothing' matches no log",
                 "logs[2].map: map 'nowhere.yaml' does not exist",
                 "logs[2]: unknown key 'colour'",
                 "params.typo", "'alpah1'", "did you mean 'alpha1'",
                 "params.tagtypo", "'tag_updat'", "did you mean 'tag_update'",
                 "params.fused: mode fused needs a tag map",
                 "params.bad_value", "max_particles",
                 "params.nofile.params: parameters file 'absent.yaml' does not exist",
                 "params.mode.mode: expected one of ['amcl', 'fused'], got 'fancy'",
                 "seeds: [0, -1]",
                 "unknown key 'sedes'; did you mean 'seeds'?"):
        assert part in msg, part


def test_cli_bad_manifest_is_one_line_exit_2_and_writes_nothing(tmp_path: Path) -> None:
    _tree(tmp_path)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: logs/missing.bag\n    map: gone.yaml\nparams:\n  a: {z_hitt: 1}\n")
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(out)])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tagloc: error: manifest")
    assert "missing.bag" in lines[0] and "gone.yaml" in lines[0] and "did you mean 'z_hit'" in lines[0]
    assert not out.exists()
    r = CliRunner().invoke(app, ["batch", str(tmp_path / "nope.yaml"), "--out", str(out)])
    assert r.exit_code == 2 and "does not exist" in r.stderr


def test_cli_bad_engine_options_exit_2(tmp_path: Path) -> None:
    _tree(tmp_path)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: logs/c.mcap\n    map: room.yaml\n")
    for args, text in ((["--jobs", "0"], "--jobs 0"), (["--engine", "dask"], "--engine 'dask'"),
                       (["--case-timeout", "0"], "--case-timeout"),
                       (["--address", "h:1"], "--address is for --engine ray")):
        r = CliRunner().invoke(app, ["batch", str(m), "--out", str(tmp_path / "o"), *args])
        assert r.exit_code == 2 and text in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1


def test_base_frame_key_reaches_the_replay(tmp_path: Path) -> None:
    """A log entry's base_frame is checked, kept in the case (and its key) and given to replay."""
    from logbuild import write_log
    from tagloc_cli.batch.cases import run_case
    from tagloc_cli.errors import TaglocError

    _tree(tmp_path)
    write_log(tmp_path / "logs" / "real.bag", "ros1")
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: logs/real.bag\n    map: room.yaml\n    base_frame: /base\n")
    with pytest.raises(BatchError, match=r"base_frame: expected a TF frame name .* got '/base'"):
        load_manifest(m)
    for frame, what in (("map", "the map frame"), ("odom", "the odometry frame")):
        m.write_text(f"logs:\n  - log: logs/real.bag\n    map: room.yaml\n    base_frame: {frame}\n")
        with pytest.raises(BatchError, match=rf"logs\[0\].base_frame '{frame}' is {what}.*cannot be the robot's base"):
            load_manifest(m)
    keys = {}
    for frame in ("base_link", "nope"):
        m.write_text(f"logs:\n  - log: logs/real.bag\n    map: room.yaml\n    base_frame: {frame}\n")
        (case,) = expand_cases(load_manifest(m), DigestCache(None))
        assert case.base_frame == frame
        keys[frame] = case.key
    assert keys["base_link"] != keys["nope"]
    with pytest.raises(TaglocError, match=r"without TF from the base frame 'nope' to the laser frame"):
        run_case(case)
