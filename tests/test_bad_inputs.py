"""The sweep of bad inputs: every command, every kind of bad input a new user hits.

Each case must end with exit code 2 and exactly one non-empty line on stderr, starting with
``tagloc: error:`` and naming what was wrong (the case's fragment); no traceback; nothing
written where the output would have gone, and the inputs untouched. The inputs are tiny and
shared at module scope (one short simulated log, its maps, one run folder), so the whole sweep
runs in seconds.

Placeholders in a case's arguments: ``{D}`` the shared input folder, ``{T}`` the case's own
(empty) output folder. A case's ``prep`` puts something in ``{T}`` first: ``file`` a regular
file ``{T}/file`` (an output "folder" that is a file), ``exists`` an existing output ``{T}/out``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app

# ----------------------------------------------------------------------------- shared inputs

GOOD_MAP = "image: corridor.pgm\nresolution: 0.05\norigin: [{ox}, {oy}, {yaw}]\nnegate: 0\n" \
           "occupied_thresh: 0.65\nfree_thresh: 0.196\n"


@pytest.fixture(scope="module")
def D(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One folder of inputs, good and bad, shared by every case."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps

    d = tmp_path_factory.mktemp("inputs")
    write_world_maps("corridor", d)
    cfg = SimConfig(world="corridor", seed=2, format="ros1", duration_s=4.0)
    cfg.camera.rate_hz = 1.0
    simulate(cfg, d / "log.bag")
    res = CliRunner().invoke(app, ["replay", str(d / "log.bag"), "--map", str(d / "corridor.yaml"),
                                   "--out", str(d / "run"), "--quiet", "--max-particles", "300",
                                   "--min-particles", "100"])
    assert res.exit_code == 0, res.output
    origin = (d / "corridor.yaml").read_text()

    def w(name: str, text: str | bytes) -> None:
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)  # type: ignore[operator]

    # logs that are not logs
    w("garbage.bag", np.random.default_rng(0).bytes(4096))
    w("empty.bag", b"")
    w("text.mcap", "hello, I am not an MCAP file\n")
    (d / "nometa").mkdir()
    w("badmeta/metadata.yaml", "rosbag2_bagfile_information: [1, 2\n")
    w("truncated.bag", (d / "log.bag").read_bytes()[:3000])
    # maps
    good = GOOD_MAP.format(ox=-1.0, oy=-1.0, yaw=0.0)
    assert "corridor.pgm" in origin
    w("map_nan_origin.yaml", GOOD_MAP.format(ox=-1.0, oy=".nan", yaw=0.0))
    # as a C++ map_saver writes a NaN yaw (YAML reads it as the text '-nan')
    w("map_nan_yaw.yaml", GOOD_MAP.format(ox=-1.0, oy=-1.0, yaw="-nan"))
    w("map_inf_origin.yaml", GOOD_MAP.format(ox=".inf", oy=-1.0, yaw=0.0))
    w("map_inf_res.yaml", good.replace("resolution: 0.05", "resolution: .inf"))
    w("map_nan_res.yaml", good.replace("resolution: 0.05", "resolution: .nan"))
    w("map_neg_res.yaml", good.replace("resolution: 0.05", "resolution: -0.05"))
    w("map_text_res.yaml", good.replace("resolution: 0.05", "resolution: fine"))
    w("map_no_res.yaml", good.replace("resolution: 0.05\n", ""))
    w("map_origin2.yaml", good.replace("origin: [-1.0, -1.0, 0.0]", "origin: [-1.0, -1.0]"))
    w("map_nan_thresh.yaml", good.replace("occupied_thresh: 0.65", "occupied_thresh: .nan"))
    w("map_big_thresh.yaml", good.replace("occupied_thresh: 0.65", "occupied_thresh: 1.5"))
    w("map_thresh_order.yaml", good.replace("free_thresh: 0.196", "free_thresh: 0.9"))
    w("map_mode.yaml", good + "mode: fancy\n")
    w("map_tiny_res.yaml", good.replace("resolution: 0.05", "resolution: 1e-300"))
    w("map_negate.yaml", good.replace("negate: 0", "negate: 2"))
    w("map_no_image.yaml", good.replace("corridor.pgm", "nothere.pgm"))
    w("map_image_dir.yaml", good.replace("corridor.pgm", "nometa"))
    w("corrupt.pgm", b"P5\n10 10\n255\nabc")
    w("map_corrupt_image.yaml", good.replace("corridor.pgm", "corrupt.pgm"))
    w("map_not_yaml.yaml", "image: [unclosed\n")
    w("map_list.yaml", "- 1\n- 2\n")
    # tag maps
    w("tags_list.yaml", "- 1\n")
    w("tags_not_yaml.yaml", "tags: [unclosed\n")
    w("tags_zero_q.yaml", "family: tag36h11\ndefault_size_m: 0.16\ntags:\n  - id: 0\n"
      "    position: [1.0, 0.0, 0.5]\n    orientation: [0, 0, 0, 0]\n")
    w("tags_dup.yaml", "family: tag36h11\ndefault_size_m: 0.16\ntags:\n"
      + "  - id: 3\n    position: [1.0, 0.0, 0.5]\n    orientation: [0.5, -0.5, -0.5, 0.5]\n" * 2)
    for name, tid in (("float", "1.5"), ("negative", "-3"), ("bool", "true"), ("beyond", "587"),
                      ("inf", ".inf")):
        w(f"tags_id_{name}.yaml", "family: tag36h11\ndefault_size_m: 0.16\ntags:\n"
          f"  - id: {tid}\n    position: [1.0, 0.0, 0.5]\n    orientation: [0.5, -0.5, -0.5, 0.5]\n")
    w("tags_neg_size.yaml", "family: tag36h11\ndefault_size_m: -0.16\ntags:\n  - id: 0\n"
      "    position: [1.0, 0.0, 0.5]\n    orientation: [0.5, -0.5, -0.5, 0.5]\n")
    # parameters files
    w("params_not_yaml.yaml", "alpha1: [0.2\n")
    w("params_neg.yaml", "max_particles: -5\n")
    w("params_huge.yaml", "max_particles: 100000000000\n")  # a few digits too many: 2 TiB
    w("params_cov_huge.yaml", "initial_cov_xx: 1.0e+300\n")
    w("params_nan.yaml", "alpha1: .nan\n")
    w("params_gate_neg.yaml", "tag_gate_chi2: -1.0\n")
    w("params_gate_type.yaml", "tag_max_age_s: soon\n")
    w("params_order.yaml", "min_particles: 900\nmax_particles: 100\n")
    w("params_type.yaml", "alpha1: lots\n")
    w("params_unknown.yaml", "alpha_1: 0.2\n")
    w("params_list.yaml", "- alpha1\n")
    w("params_latin1.yaml", "# r\xe9glages\nalpha1: 0.2\n".encode("latin-1"))  # not UTF-8
    w("tags_binary.yaml", b"\xff\xfe\x00family: tag36h11\n")
    # a key given twice: YAML parsers keep the last one without a word
    w("params_dup.yaml", "alpha1: 0.2\nz_hit: 0.5\nalpha1: 0.5\n")
    w("map_dup.yaml", good + "resolution: 0.1\n")
    w("tags_dup_key.yaml", "family: tag36h11\ndefault_size_m: 0.16\ntags:\n  - id: 3\n    id: 4\n"
      "    position: [1.0, 0.0, 0.5]\n    orientation: [0.5, -0.5, -0.5, 0.5]\n")
    w("manifest_dup.yaml", "logs:\n  - log: log.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl}\n  a: {mode: amcl, max_particles: 900}\nseeds: [0]\n")
    w("space_dup.yaml", "alpha1: {low: 0.05, high: 0.5}\nalpha1: {low: 0.1, high: 0.2}\n")
    w("sim_dup.yaml", "laser:\n  rate_hz: 5\n  rate_hz: 10\n")
    w("camera_dup.yaml", "image_width: 64\nimage_width: 128\n")
    # images, camera calibration
    w("corrupt.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    w("fake.jpg", "not a jpeg\n")
    w("camera_bad.yaml", "image_width: 64\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2]}\n")
    w("camera_not_yaml.yaml", "camera_matrix: [\n")
    # batch manifests, tuning spaces, simulator configurations
    w("manifest_not_yaml.yaml", "logs: [\n")
    w("manifest_no_logs.yaml", "params:\n  a: {mode: amcl}\nseeds: [0]\n")
    w("manifest_missing_log.yaml", "logs:\n  - log: nope.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl}\nseeds: [0]\n")
    w("manifest_bad_seeds.yaml", "logs:\n  - log: log.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl}\nseeds: -2\n")
    w("manifest_seeds_huge.yaml", "logs:\n  - log: log.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl}\nseeds: 100000000000\n")
    w("manifest_bad_param.yaml", "logs:\n  - log: log.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl, max_particle: 10}\nseeds: [0]\n")
    w("manifest_bad_map.yaml", "logs:\n  - log: log.bag\n    map: map_nan_origin.yaml\n"
      "params:\n  a: {mode: amcl}\nseeds: [0]\n")
    w("manifest.yaml", "logs:\n  - log: log.bag\n    map: corridor.yaml\n"
      "params:\n  a: {mode: amcl}\nseeds: [0]\n")
    w("space_bad.yaml", "max_particle: {low: 100, high: 200}\n")
    w("space_order.yaml", "alpha1: {low: 0.5, high: 0.1}\n")
    w("space.yaml", "alpha1: {low: 0.05, high: 0.5}\n")
    w("sim_not_yaml.yaml", "laser: [\n")
    w("sim_bad_key.yaml", "laser:\n  range_maxx_m: 5\n")
    # trajectories and run folders
    w("run_empty/run.json", "{}\n")
    w("run_badtum/trajectory.tum", "1.0 0 0 0 0 0 0 1\nnot a number row\n")
    w("gt_bad.tum", "0.0 1 2\n")
    # routes from the corridor's free start to far off it (a unit slip: mm for m, a 1e308)
    w("route_far.csv", "x,y,yaw\n6,0,0\n1e9,0,0\n")
    w("route_huge.csv", "x,y,yaw\n6,0,0\n1e308,0,0\n-1e308,0,0\n")
    w("gt.tum", (d / "run" / "trajectory.tum").read_text())
    return d


# ----------------------------------------------------------------------------- the cases

L, M, R = "{D}/log.bag", "{D}/corridor.yaml", "{D}/run"
REPLAY = ["replay", L, "--map", M, "--out", "{T}/out", "--quiet"]

# (id, arguments, fragment of the one error line, prep)
CASES: list[tuple[str, list[str], str, str | None]] = [
    # inspect: logs that are not logs
    ("inspect-missing", ["inspect", "{D}/nope.bag"], "does not exist", None),
    ("inspect-garbage", ["inspect", "{D}/garbage.bag"], "garbage.bag", None),
    ("inspect-empty", ["inspect", "{D}/empty.bag"], "empty.bag", None),
    ("inspect-text-mcap", ["inspect", "{D}/text.mcap"], "text.mcap", None),
    ("inspect-folder-no-metadata", ["inspect", "{D}/nometa"], "metadata.yaml", None),
    ("inspect-bad-metadata", ["inspect", "{D}/badmeta"], "metadata", None),
    ("inspect-truncated", ["inspect", "{D}/truncated.bag"], "truncated.bag", None),
    ("inspect-unknown-scan-topic", ["inspect", L, "--scan-topic", "/nope"], "/nope", None),
    ("inspect-unknown-option", ["inspect", L, "--colour"], "--colour", None),
    # replay: the log
    ("replay-missing-log", ["replay", "{D}/nope.bag", "--map", M, "--out", "{T}/out"],
     "nope.bag", None),
    ("replay-garbage-log", ["replay", "{D}/garbage.bag", "--map", M, "--out", "{T}/out"],
     "garbage.bag", None),
    ("replay-empty-log", ["replay", "{D}/empty.bag", "--map", M, "--out", "{T}/out"],
     "empty.bag", None),
    ("replay-folder-log", ["replay", "{D}/nometa", "--map", M, "--out", "{T}/out"],
     "nometa", None),
    ("replay-unknown-scan-topic", [*REPLAY, "--scan-topic", "/nope"], "/nope", None),
    ("replay-unknown-odom-topic", [*REPLAY, "--odom-topic", "/nope"], "/nope", None),
    ("replay-unknown-gt-topic", [*REPLAY, "--ground-truth-topic", "/nope"], "/nope", None),
    # replay: the map
    ("replay-map-missing", ["replay", L, "--map", "{D}/nope.yaml", "--out", "{T}/out"],
     "does not exist", None),
    ("replay-map-folder", ["replay", L, "--map", "{D}/nometa", "--out", "{T}/out"],
     "is a folder", None),
    ("replay-map-nan-origin", ["replay", L, "--map", "{D}/map_nan_origin.yaml", "--out", "{T}/out"],
     "origin must be three finite numbers", None),
    ("replay-map-nan-yaw", ["replay", L, "--map", "{D}/map_nan_yaw.yaml", "--out", "{T}/out"],
     "origin must be three finite numbers", None),
    ("replay-map-inf-origin", ["replay", L, "--map", "{D}/map_inf_origin.yaml", "--out", "{T}/out"],
     "origin must be three finite numbers", None),
    ("replay-map-inf-resolution", ["replay", L, "--map", "{D}/map_inf_res.yaml", "--out", "{T}/out"],
     "resolution", None),
    ("replay-map-nan-resolution", ["replay", L, "--map", "{D}/map_nan_res.yaml", "--out", "{T}/out"],
     "resolution", None),
    ("replay-map-negative-resolution",
     ["replay", L, "--map", "{D}/map_neg_res.yaml", "--out", "{T}/out"], "resolution", None),
    ("replay-map-text-resolution",
     ["replay", L, "--map", "{D}/map_text_res.yaml", "--out", "{T}/out"], "resolution", None),
    ("replay-map-no-resolution", ["replay", L, "--map", "{D}/map_no_res.yaml", "--out", "{T}/out"],
     "resolution", None),
    ("replay-map-origin-two", ["replay", L, "--map", "{D}/map_origin2.yaml", "--out", "{T}/out"],
     "origin", None),
    ("replay-map-nan-threshold",
     ["replay", L, "--map", "{D}/map_nan_thresh.yaml", "--out", "{T}/out"], "occupied_thresh", None),
    ("replay-map-threshold-range",
     ["replay", L, "--map", "{D}/map_big_thresh.yaml", "--out", "{T}/out"], "occupied_thresh", None),
    ("replay-map-threshold-order",
     ["replay", L, "--map", "{D}/map_thresh_order.yaml", "--out", "{T}/out"], "free_thresh", None),
    ("replay-map-mode", ["replay", L, "--map", "{D}/map_mode.yaml", "--out", "{T}/out"],
     "mode 'fancy'", None),
    ("replay-map-negate", ["replay", L, "--map", "{D}/map_negate.yaml", "--out", "{T}/out"],
     "negate", None),
    ("replay-map-image-missing", ["replay", L, "--map", "{D}/map_no_image.yaml", "--out", "{T}/out"],
     "nothere.pgm", None),
    ("replay-map-image-folder", ["replay", L, "--map", "{D}/map_image_dir.yaml", "--out", "{T}/out"],
     "is a folder", None),
    ("replay-map-image-corrupt",
     ["replay", L, "--map", "{D}/map_corrupt_image.yaml", "--out", "{T}/out"], "corrupt.pgm", None),
    ("replay-map-duplicate-key", ["replay", L, "--map", "{D}/map_dup.yaml", "--out", "{T}/out"],
     "map_dup.yaml' line 7: key 'resolution' given twice", None),
    ("replay-map-tiny-resolution",
     ["replay", L, "--map", "{D}/map_tiny_res.yaml", "--out", "{T}/out"], "outside the map", None),
    ("replay-map-not-yaml", ["replay", L, "--map", "{D}/map_not_yaml.yaml", "--out", "{T}/out"],
     "map_not_yaml.yaml", None),
    ("replay-map-list", ["replay", L, "--map", "{D}/map_list.yaml", "--out", "{T}/out"],
     "map_list.yaml", None),
    # replay: tag maps
    ("replay-fused-without-tags", [*REPLAY, "--mode", "fused"], "--tags", None),
    ("replay-tags-missing", [*REPLAY, "--mode", "fused", "--tags", "{D}/nope_tags.yaml"],
     "nope_tags.yaml", None),
    ("replay-tags-folder", [*REPLAY, "--mode", "fused", "--tags", "{D}/nometa"], "is a folder", None),
    ("replay-tags-list", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_list.yaml"],
     "tags_list.yaml", None),
    ("replay-tags-not-yaml", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_not_yaml.yaml"],
     "tags_not_yaml.yaml", None),
    ("replay-tags-zero-quaternion", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_zero_q.yaml"],
     "tags_zero_q.yaml", None),
    ("replay-tags-duplicate-id", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_dup.yaml"],
     "tags_dup.yaml", None),
    ("replay-tags-not-utf8", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_binary.yaml"],
     "tags_binary.yaml' is not UTF-8 text", None),
    ("replay-tags-duplicate-key", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_dup_key.yaml"],
     "tags_dup_key.yaml' line 5: key 'id' given twice", None),
    ("replay-tags-id-float", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_id_float.yaml"],
     "tags[0].id: expected an integer, got 1.5", None),
    ("replay-tags-id-bool", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_id_bool.yaml"],
     "tags[0].id: expected an integer, got True", None),
    ("replay-tags-id-inf", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_id_inf.yaml"],
     "tags[0].id: expected an integer, got inf", None),
    ("replay-tags-id-negative", [*REPLAY, "--mode", "fused", "--tags",
                                 "{D}/tags_id_negative.yaml"],
     "tags[0].id: -3 is not a tag36h11 id; expected 0 .. 586", None),
    ("replay-tags-id-beyond-family", [*REPLAY, "--mode", "fused", "--tags",
                                      "{D}/tags_id_beyond.yaml"],
     "tags[0].id: 587 is not a tag36h11 id; expected 0 .. 586", None),
    ("replay-tags-negative-size", [*REPLAY, "--mode", "fused", "--tags", "{D}/tags_neg_size.yaml"],
     "tags_neg_size.yaml", None),
    # replay: parameters
    ("replay-params-missing", [*REPLAY, "--params", "{D}/nope_params.yaml"], "does not exist", None),
    ("replay-params-folder", [*REPLAY, "--params", "{D}/nometa"], "is a folder", None),
    ("replay-params-not-yaml", [*REPLAY, "--params", "{D}/params_not_yaml.yaml"], "not valid YAML",
     None),
    ("replay-params-duplicate-key", [*REPLAY, "--params", "{D}/params_dup.yaml"],
     "line 3: key 'alpha1' given twice (also on line 1)", None),
    ("replay-params-negative", [*REPLAY, "--params", "{D}/params_neg.yaml"], "max_particles", None),
    ("replay-params-huge", [*REPLAY, "--params", "{D}/params_huge.yaml"],
     "'max_particles' = 100000000000; expected an integer <= 10000000", None),
    # a tag map or a map_server yaml given as --params: the file named, and what it looks like
    ("replay-params-is-a-tag-map", [*REPLAY, "--params", "{D}/tags_dup.yaml"],
     "tags_dup.yaml' looks like a tag map", None),
    ("replay-params-is-a-map-yaml", [*REPLAY, "--params", "{D}/corridor.yaml"],
     "corridor.yaml' looks like a map_server map", None),
    ("replay-params-unknown-names-the-file", [*REPLAY, "--params", "{D}/params_unknown.yaml"],
     "params_unknown.yaml': unknown parameter 'alpha_1'; did you mean 'alpha1'?", None),
    ("calibrate-params-is-a-tag-map", ["calibrate-odometry", L, "--params", "{D}/tags_dup.yaml", "-q"],
     "tags_dup.yaml' looks like a tag map", None),
    ("replay-params-nan-names-the-file", [*REPLAY, "--params", "{D}/params_nan.yaml"],
     "params_nan.yaml': parameter 'alpha1' = nan; expected a finite number", None),
    ("replay-option-names-the-option", [*REPLAY, "--params", "{D}/params_nan.yaml", "--alpha1", "-1"],
     "--alpha1: parameter 'alpha1' = -1.0; expected a number >= 0", None),
    ("replay-fusion-param-names-the-file", [*REPLAY, "--mode", "fused", "--tags", "{D}/corridor_tags.yaml",
      "--params", "{D}/params_gate_neg.yaml"],
     "params_gate_neg.yaml': tag_gate_chi2: expected a positive number, got -1.0", None),
    ("replay-fusion-type-names-the-file", [*REPLAY, "--mode", "fused", "--tags", "{D}/corridor_tags.yaml",
      "--params", "{D}/params_gate_type.yaml"],
     "params_gate_type.yaml': tag-fusion parameter tag_max_age_s: expected float", None),
    ("replay-fusion-option-names-the-option", [*REPLAY, "--mode", "fused", "--tags",
      "{D}/corridor_tags.yaml", "--params", "{D}/params_gate_neg.yaml", "--tag-gate-chi2", "0"],
     "--tag-gate-chi2: tag_gate_chi2: expected a positive number, got 0.0", None),
    ("replay-params-order", [*REPLAY, "--params", "{D}/params_order.yaml"], "particles", None),
    ("replay-params-type", [*REPLAY, "--params", "{D}/params_type.yaml"], "alpha1", None),
    ("replay-params-list", [*REPLAY, "--params", "{D}/params_list.yaml"], "params_list.yaml", None),
    ("replay-params-not-utf8", [*REPLAY, "--params", "{D}/params_latin1.yaml"],
     "params_latin1.yaml' is not UTF-8 text", None),
    # replay: option values
    ("replay-seed-negative", [*REPLAY, "--seed", "-1"], "--seed", None),
    ("replay-seed-text", [*REPLAY, "--seed", "x"], "--seed", None),
    ("replay-max-particles-text", [*REPLAY, "--max-particles", "abc"], "--max-particles", None),
    ("replay-max-particles-zero", [*REPLAY, "--max-particles", "0"], "max_particles", None),
    ("replay-max-particles-huge", [*REPLAY, "--min-particles", "1000000000000", "--max-particles",
                                   "1000000000000"], "expected an integer <= 10000000", None),
    ("replay-z-hit-text", [*REPLAY, "--z-hit", "lots"], "--z-hit", None),
    ("replay-mode", [*REPLAY, "--mode", "magic"], "--mode", None),
    ("replay-initial-pose-outside", [*REPLAY, "--initial-pose", "500,500,0"], "outside the map",
     None),
    ("replay-initial-pose-two", [*REPLAY, "--initial-pose", "1,2"], "--initial-pose", None),
    ("replay-initial-pose-nan", [*REPLAY, "--initial-pose", "nan,0,0"], "--initial-pose", None),
    ("replay-initial-cov", [*REPLAY, "--initial-cov", "1,-1,0"], "--initial-cov", None),
    ("replay-initial-cov-huge", [*REPLAY, "--initial-cov", "1e300,1e300,1e300"],
     "--initial-cov: expected 'var_x,var_y,var_yaw' (each in [0, 1e+12])", None),
    ("replay-params-initial-cov-huge", [*REPLAY, "--params", "{D}/params_cov_huge.yaml"],
     "'initial_cov_xx' = 1e+300; expected a number in [0, 1e+12]", None),
    ("replay-odom-max-gap-huge", [*REPLAY, "--odom-max-gap", "1e308"],
     "--odom-max-gap: expected a number of seconds in (0, 1e9]", None),
    ("replay-odom-max-gap", [*REPLAY, "--odom-max-gap", "0"], "--odom-max-gap", None),
    ("replay-unknown-option", [*REPLAY, "--partciles", "5"], "--partciles", None),
    ("replay-missing-map-option", ["replay", L, "--out", "{T}/out"], "--map", None),
    ("replay-missing-log-argument", ["replay"], "log", None),
    # replay: the output
    ("replay-out-exists", REPLAY, "exists; pass --force", "exists"),
    ("replay-out-is-file-force", [*REPLAY[:4], "--out", "{T}/file", "--force"],
     "file' is a file, not a folder; expected a folder name", "file"),
    ("replay-out-holds-the-log-force", ["replay", L, "--map", M, "--out", "{D}", "--force"],
     "holds the input", None),
    ("replay-out-parent-is-file", ["replay", L, "--map", M, "--out", "{T}/file/run"],
     "is a file, not a folder", "file"),
    # evaluate
    ("evaluate-missing-run", ["evaluate", "{D}/nope_run", "--out", "{T}/out"], "nope_run", None),
    ("evaluate-run-without-trajectory", ["evaluate", "{D}/run_empty", "--out", "{T}/out"],
     "run_empty", None),
    ("evaluate-bad-tum-row", ["evaluate", "{D}/run_badtum", "--out", "{T}/out",
                              "--ground-truth", "{D}/gt.tum"], "trajectory.tum", None),
    ("evaluate-align", ["evaluate", R, "--out", "{T}/out", "--align", "sideways"], "--align", None),
    ("evaluate-gt-missing", ["evaluate", R, "--out", "{T}/out", "--ground-truth", "{D}/nope.tum"],
     "nope.tum", None),
    ("evaluate-gt-folder", ["evaluate", R, "--out", "{T}/out", "--ground-truth", "{D}/nometa"],
     "nometa", None),
    ("evaluate-gt-bad-row", ["evaluate", R, "--out", "{T}/out", "--ground-truth", "{D}/gt_bad.tum"],
     "gt_bad.tum", None),
    ("evaluate-gt-unknown-topic", ["evaluate", R, "--out", "{T}/out", "--ground-truth",
                                   L + ":/nope"], "/nope", None),
    ("evaluate-delta-text", ["evaluate", R, "--out", "{T}/out", "--delta", "far"], "--delta", None),
    ("evaluate-out-exists", ["evaluate", R, "--out", "{T}/out"], "exists; pass --force", "exists"),
    ("evaluate-out-is-file-force", ["evaluate", R, "--out", "{T}/file", "--force"],
     "is a file, not a folder", "file"),
    ("evaluate-out-is-the-run-force", ["evaluate", R, "--out", R, "--force"],
     "run' is the input", None),
    ("evaluate-out-parent-is-file", ["evaluate", R, "--out", "{T}/file/rep"],
     "is a file, not a folder", "file"),
    # experiment
    ("experiment-seeds-zero", ["experiment", "--out", "{T}/out", "--seeds", "0"], "--seeds", None),
    ("experiment-no-sample-logs", ["experiment", "--out", "{T}/out", "--sample-logs", "{D}/nometa",
                                   "--maps", "{D}"], "does not exist", None),
    ("experiment-params-bad", ["experiment", "--out", "{T}/out", "--params",
                               "{D}/params_not_yaml.yaml"], "params_not_yaml.yaml", None),
    ("experiment-out-exists", ["experiment", "--out", "{T}/out"], "exists; pass --force", "exists"),
    ("experiment-out-is-file-force", ["experiment", "--out", "{T}/file", "--force"],
     "experiment folder", "file"),
    ("experiment-out-parent-is-file", ["experiment", "--out", "{T}/file/exp"],
     "is a file, not a folder", "file"),
    # detect
    ("detect-family", ["detect", L, "--family", "tag99"], "--family", None),
    ("detect-detector", ["detect", L, "--detector", "eyes"], "--detector", None),
    ("detect-tag-size", ["detect", L, "--tag-size", "-1"], "--tag-size", None),
    ("detect-camera-info-missing", ["detect", L, "--camera-info", "{D}/nope_cam.yaml"],
     "nope_cam.yaml", None),
    ("detect-camera-info-folder", ["detect", L, "--camera-info", "{D}/nometa"], "is a folder", None),
    ("detect-camera-info-bad", ["detect", L, "--camera-info", "{D}/camera_bad.yaml"],
     "camera_bad.yaml", None),
    ("detect-camera-info-not-yaml", ["detect", L, "--camera-info", "{D}/camera_not_yaml.yaml"],
     "camera_not_yaml.yaml", None),
    ("detect-camera-info-duplicate-key", ["detect", L, "--camera-info", "{D}/camera_dup.yaml"],
     "key 'image_width' given twice", None),
    ("detect-annotate-is-file", ["detect", L, "--annotate", "{T}/file"], "--annotate", "file"),
    # tag-survey
    ("survey-missing-log", ["tag-survey", "{D}/nope.bag", "--out", "{T}/tags.yaml"], "nope.bag",
     None),
    ("survey-missing-run", ["tag-survey", L, "--out", "{T}/tags.yaml", "--poses", "{D}/nope_run"],
     "nope_run", None),
    ("survey-family", ["tag-survey", L, "--out", "{T}/tags.yaml", "--family", "tag99"], "--family",
     None),
    ("survey-tag-sizes", ["tag-survey", L, "--out", "{T}/tags.yaml", "--tag-sizes", "3:0.2"],
     "--tag-sizes", None),
    ("survey-snap-without-map", ["tag-survey", L, "--out", "{T}/tags.yaml", "--snap-to-map"],
     "--snap-to-map", None),
    ("survey-bad-map", ["tag-survey", L, "--out", "{T}/tags.yaml", "--map",
                        "{D}/map_nan_origin.yaml", "--snap-to-map"], "origin", None),
    ("survey-out-is-folder", ["tag-survey", L, "--out", "{T}"], "is a folder", None),
    ("survey-out-is-the-log-force", ["tag-survey", L, "--out", L, "--force"],
     "log.bag' is the input", None),
    ("survey-out-parent-is-file", ["tag-survey", L, "--out", "{T}/file/tags.yaml"],
     "is a file, not a folder", "file"),
    # calibrate-odometry
    ("calibrate-missing-log", ["calibrate-odometry", "{D}/nope.bag", "-q"], "nope.bag", None),
    ("calibrate-garbage-log", ["calibrate-odometry", "{D}/garbage.bag", "-q"], "garbage.bag", None),
    ("calibrate-model", ["calibrate-odometry", L, "--robot-model-type", "ackermann", "-q"],
     "robot_model_type", None),
    ("calibrate-inflate", ["calibrate-odometry", L, "--inflate", "lots", "-q"], "--inflate", None),
    ("calibrate-odom-topic", ["calibrate-odometry", L, "--odom-topic", "/nope", "-q"], "/nope", None),
    ("calibrate-params-bad", ["calibrate-odometry", L, "--params", "{D}/params_not_yaml.yaml", "-q"],
     "params_not_yaml.yaml", None),
    ("calibrate-params-not-utf8", ["calibrate-odometry", L, "--params", "{D}/params_latin1.yaml",
                                   "-q"], "params_latin1.yaml", None),
    ("calibrate-out-is-folder", ["calibrate-odometry", L, "--out", "{T}", "-q"], "is a folder", None),
    ("calibrate-out-is-the-log-force", ["calibrate-odometry", L, "--out", L, "--force", "-q"],
     "log.bag' is the input", None),
    ("calibrate-out-parent-is-file", ["calibrate-odometry", L, "--out", "{T}/file/a.yaml", "-q"],
     "is a file, not a folder", "file"),
    # simulate
    ("simulate-world", ["simulate", "moon", "--out", "{T}/x.bag"], "moon", None),
    ("simulate-suffix", ["simulate", "corridor", "--out", "{T}/x.txt"], ".txt", None),
    ("simulate-suffix-vs-format", ["simulate", "corridor", "--out", "{T}/x.bag", "--format",
                                   "mcap"], "--format mcap", None),
    ("simulate-folder-vs-format", ["simulate", "corridor", "--out", "{T}/x.mcap", "--format",
                                   "ros2-sqlite3"], "--format ros2-sqlite3", None),
    ("simulate-duration", ["simulate", "corridor", "--out", "{T}/x.bag", "--duration", "-1"],
     "--duration", None),
    ("simulate-laser-step-tiny", ["simulate", "corridor", "--out", "{T}/x.bag", "--laser-step",
                                  "1e-9"], "gives 2.7e+11 beams over 270 deg; expected at most", None),
    ("simulate-seed", ["simulate", "corridor", "--out", "{T}/x.bag", "--seed", "-1"], "--seed", None),
    ("simulate-config-missing", ["simulate", "corridor", "--out", "{T}/x.bag", "--config",
                                 "{D}/nope_sim.yaml"], "nope_sim.yaml", None),
    ("simulate-config-folder", ["simulate", "corridor", "--out", "{T}/x.bag", "--config", "{D}/nometa"],
     "is a folder", None),
    ("simulate-config-not-yaml", ["simulate", "corridor", "--out", "{T}/x.bag", "--config",
                                  "{D}/sim_not_yaml.yaml"], "sim_not_yaml.yaml", None),
    ("simulate-config-bad-key", ["simulate", "corridor", "--out", "{T}/x.bag", "--config",
                                 "{D}/sim_bad_key.yaml"], "range_maxx_m", None),
    ("simulate-config-duplicate-key", ["simulate", "corridor", "--out", "{T}/x.bag", "--config",
                                       "{D}/sim_dup.yaml"], "key 'rate_hz' given twice", None),
    ("simulate-set", ["simulate", "corridor", "--out", "{T}/x.bag", "--set", "laser.nope=1"],
     "laser.nope", None),
    ("simulate-write-maps-is-file", ["simulate", "corridor", "--write-maps", "{T}/file"],
     "--write-maps", "file"),
    ("simulate-out-parent-is-file", ["simulate", "corridor", "--out", "{T}/file/x.bag"],
     "is a file, not a folder", "file"),
    # batch
    ("batch-manifest-missing", ["batch", "{D}/nope_manifest.yaml", "--out", "{T}/out"],
     "nope_manifest.yaml", None),
    ("batch-manifest-folder", ["batch", "{D}/nometa", "--out", "{T}/out"], "is a folder", None),
    ("batch-manifest-not-yaml", ["batch", "{D}/manifest_not_yaml.yaml", "--out", "{T}/out"],
     "manifest_not_yaml.yaml", None),
    ("batch-manifest-no-logs", ["batch", "{D}/manifest_no_logs.yaml", "--out", "{T}/out"],
     "logs", None),
    ("batch-manifest-missing-log", ["batch", "{D}/manifest_missing_log.yaml", "--out", "{T}/out"],
     "nope.bag", None),
    ("batch-manifest-duplicate-key", ["batch", "{D}/manifest_dup.yaml", "--out", "{T}/out"],
     "manifest_dup.yaml' line 6: key 'a' given twice", None),
    ("batch-manifest-seeds", ["batch", "{D}/manifest_bad_seeds.yaml", "--out", "{T}/out"], "seeds",
     None),
    ("batch-manifest-seeds-huge", ["batch", "{D}/manifest_seeds_huge.yaml", "--out", "{T}/out"],
     "seeds: 100000000000; expected a count of at most 100000", None),
    ("batch-manifest-param", ["batch", "{D}/manifest_bad_param.yaml", "--out", "{T}/out"],
     "max_particle", None),
    ("batch-manifest-bad-map", ["batch", "{D}/manifest_bad_map.yaml", "--out", "{T}/out"],
     "map_nan_origin.yaml", None),
    ("batch-jobs", ["batch", "{D}/manifest.yaml", "--out", "{T}/out", "--jobs", "0"], "--jobs", None),
    ("batch-engine", ["batch", "{D}/manifest.yaml", "--out", "{T}/out", "--engine", "cloud"],
     "--engine", None),
    ("batch-out-is-file", ["batch", "{D}/manifest.yaml", "--out", "{T}/file"], "--out", "file"),
    ("batch-out-parent-is-file", ["batch", "{D}/manifest.yaml", "--out", "{T}/file/res"],
     "is a file, not a folder", "file"),
    # tune
    ("tune-manifest-missing", ["tune", "{D}/nope_manifest.yaml", "--space", "{D}/space.yaml",
                               "--out", "{T}/out"], "nope_manifest.yaml", None),
    ("tune-space-missing", ["tune", "{D}/manifest.yaml", "--space", "{D}/nope_space.yaml",
                            "--out", "{T}/out"], "nope_space.yaml", None),
    ("tune-space-folder", ["tune", "{D}/manifest.yaml", "--space", "{D}/nometa", "--out", "{T}/out"],
     "is a folder", None),
    ("tune-space-unknown-parameter", ["tune", "{D}/manifest.yaml", "--space", "{D}/space_bad.yaml",
                                      "--out", "{T}/out"], "max_particle", None),
    ("tune-space-duplicate-key", ["tune", "{D}/manifest.yaml", "--space", "{D}/space_dup.yaml",
                                  "--out", "{T}/out"], "key 'alpha1' given twice", None),
    ("tune-space-order", ["tune", "{D}/manifest.yaml", "--space", "{D}/space_order.yaml",
                          "--out", "{T}/out"], "alpha1", None),
    ("tune-seed", ["tune", "{D}/manifest.yaml", "--space", "{D}/space.yaml", "--out", "{T}/out",
                   "--seed", "-1"], "--seed", None),
    ("tune-trials-text", ["tune", "{D}/manifest.yaml", "--space", "{D}/space.yaml", "--out",
                          "{T}/out", "--trials", "many"], "--trials", None),
    ("tune-out-exists", ["tune", "{D}/manifest.yaml", "--space", "{D}/space.yaml", "--out",
                         "{T}/out"], "exists; pass --force", "exists"),
    ("tune-out-is-file-force", ["tune", "{D}/manifest.yaml", "--space", "{D}/space.yaml", "--out",
                                "{T}/file", "--force"], "is a file, not a folder", "file"),
    ("tune-out-parent-is-file", ["tune", "{D}/manifest.yaml", "--space", "{D}/space.yaml", "--out",
                                 "{T}/file/t"], "is a file, not a folder", "file"),
    # plan-tags, simulate --route: routes far off the map
    ("plan-tags-route-far", ["plan-tags", M, "--route", "{D}/route_far.csv", "--out",
                             "{T}/tags.yaml"], "route_far.csv': crosses a wall", None),
    ("plan-tags-route-huge", ["plan-tags", M, "--route", "{D}/route_huge.csv", "--out",
                              "{T}/tags.yaml"], "route_huge.csv': crosses a wall", None),
    ("simulate-route-huge", ["simulate", "--map", M, "--route", "{D}/route_huge.csv", "--out",
                             "{T}/x.bag"], "route_huge.csv': crosses a wall", None),
    # usage
    ("unknown-command", ["localize"], "localize", None),
]


def _listing(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): (p.stat().st_size if p.is_file() else -1)
            for p in folder.rglob("*")}


def test_the_sweep_is_big_enough() -> None:
    assert len(CASES) >= 83
    assert len({c[0] for c in CASES}) == len(CASES)
    commands = {c[1][0] for c in CASES}
    assert {"inspect", "replay", "evaluate", "experiment", "detect", "tag-survey",
            "calibrate-odometry", "simulate", "batch", "tune"} <= commands


@pytest.mark.parametrize(("args", "fragment", "prep"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input(D: Path, tmp_path: Path, args: list[str], fragment: str,
                   prep: str | None) -> None:
    T = tmp_path / "t"
    T.mkdir()
    if prep == "file":
        (T / "file").write_text("I am a file\n")
    elif prep == "exists":
        (T / "out").mkdir()
        (T / "out" / "keep.txt").write_text("keep me\n")
    before_out, before_in = _listing(T), _listing(D)
    argv = [a.replace("{D}", str(D)).replace("{T}", str(T)) for a in args]
    res = CliRunner().invoke(app, argv)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr, res.exception)
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("tagloc: error: "), lines[0]
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    assert fragment in lines[0], (fragment, lines[0])
    assert _listing(T) == before_out, "something was written"
    assert _listing(D) == before_in, "an input was changed"
    assert not list(D.glob(".*.tmp")) and not list(T.glob(".*.tmp"))


# ----------------------------------------------------------------------------- beyond one line


def test_yaml_merge_keys_may_still_be_overridden(tmp_path: Path) -> None:
    """A key given twice is refused, but a merge key's value overridden is YAML, not a slip."""
    from tagloc_cli.params import load_params_file

    p = tmp_path / "p.yaml"
    p.write_text("base: &b {alpha1: 0.1, alpha2: 0.2}\namcl:\n  ros__parameters:\n"
                 "    <<: *b\n    alpha1: 0.3\n")
    assert load_params_file(p) == {"alpha1": 0.3, "alpha2": 0.2}


def test_missing_output_folders_are_created(D: Path, tmp_path: Path) -> None:
    """Item 1: the README's `--out runs/amcl` on a fresh clone (no `runs/`)."""
    run = tmp_path / "runs" / "deep" / "amcl"
    res = CliRunner().invoke(app, ["replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"),
                                   "--out", str(run), "--quiet", "--max-particles", "200",
                                   "--min-particles", "100"])
    assert res.exit_code == 0, res.output
    assert (run / "trajectory.tum").is_file()
    rep = tmp_path / "reports" / "r1"
    res = CliRunner().invoke(app, ["evaluate", str(run), "--out", str(rep)])
    assert res.exit_code == 0, res.output
    assert (rep / "metrics.json").is_file()
    cal = tmp_path / "cal" / "a.yaml"
    res = CliRunner().invoke(app, ["calibrate-odometry", str(D / "log.bag"), "--out", str(cal),
                                   "-q"])
    assert res.exit_code in (0, 2), res.output  # a 4 s log may be too short to fit: then nothing
    assert cal.is_file() or not (tmp_path / "cal").exists()
    log = tmp_path / "sim" / "x.bag"
    maps = tmp_path / "sim" / "maps"
    res = CliRunner().invoke(app, ["simulate", "corridor", "--out", str(log), "--duration", "1",
                                   "--camera-rate", "0", "--write-maps", str(maps)])
    assert res.exit_code == 0, res.output
    assert log.is_file() and (maps / "corridor.yaml").is_file()


def test_a_start_on_an_occupied_cell_warns(D: Path, tmp_path: Path) -> None:
    """Item 5: inside the map but on a wall: a warning, not an error."""
    from tagloc_cli.maps import OCCUPIED, load_map

    m = load_map(D / "corridor.yaml")
    rows, cols = np.nonzero(m.grid == OCCUPIED)
    x, y = m.cell_to_world(np.array([cols[0], rows[0]]))
    res = CliRunner().invoke(app, ["replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"),
                                   "--out", str(tmp_path / "run"), "--quiet", "--max-particles",
                                   "200", "--min-particles", "100", "--initial-pose", f"{x},{y},0"])
    assert res.exit_code == 0, res.output
    assert "tagloc: warning: --initial-pose" in res.stderr and "occupied cell" in res.stderr


def test_simulate_infers_the_format_from_the_suffix(tmp_path: Path) -> None:
    """Item 9: .mcap is an MCAP file, no suffix a rosbag2 folder."""
    quick = ["--duration", "1", "--camera-rate", "0"]
    r1 = CliRunner().invoke(app, ["simulate", "corridor", "--out", str(tmp_path / "a.mcap"), *quick])
    r2 = CliRunner().invoke(app, ["simulate", "corridor", "--out", str(tmp_path / "b"), *quick])
    assert r1.exit_code == 0 and r2.exit_code == 0, (r1.output, r2.output)
    assert (tmp_path / "a.mcap").read_bytes().startswith(b"\x89MCAP0\r\n")
    assert (tmp_path / "b" / "metadata.yaml").is_file()


def test_seed_is_checked_by_the_library() -> None:
    """Item 4 below the CLI: numpy's ValueError becomes a ParamError naming the seed."""
    from tagloc_cli.errors import ParamError
    from tagloc_cli.replay import ReplayConfig

    with pytest.raises(ParamError, match="seed must be a non-negative integer, got -1"):
        ReplayConfig(Path("log.bag"), Path("map.yaml"), seed=-1)


def test_map_with_nan_origin_is_refused_at_load(D: Path) -> None:
    from tagloc_cli.errors import MapError
    from tagloc_cli.maps import load_map

    for name in ("map_nan_origin", "map_nan_yaw", "map_inf_origin"):
        with pytest.raises(MapError, match="origin must be three finite numbers"):
            load_map(D / f"{name}.yaml")
    with pytest.raises(MapError, match="resolution must be a positive finite number"):
        load_map(D / "map_inf_res.yaml")


def test_batch_interrupted_says_so_and_records_it(tmp_path: Path, monkeypatch) -> None:
    """Item 10: Ctrl-C after the first case: one line with N of M, `interrupted: true`."""
    from tagloc_cli.batch import run as batch_run
    from test_batch_support import scripted_case, write_map, write_script

    write_map(tmp_path)
    for name in ("a.bag", "b.bag", "c.bag"):
        write_script(tmp_path / name)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n" + "".join(f"  - log: {n}\n    map: room.yaml\n"
                                     for n in ("a.bag", "b.bag", "c.bag"))
                 + "params:\n  base: {mode: amcl}\nseeds: [0]\n")
    original = batch_run.run_batch

    def interrupted_after_one(*args, **kwargs):
        def progress(p):
            if p.done >= 1:
                raise KeyboardInterrupt

        kwargs.update(progress=progress, case_fn=scripted_case)
        return original(*args, **kwargs)

    monkeypatch.setattr(batch_run, "run_batch", interrupted_after_one)
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["batch", str(m), "--out", str(out), "--jobs", "1"])
    assert res.exit_code == 130, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines[-1] == ("tagloc: interrupted: 1 of 3 cases done; run the same command to resume")
    rec = json.loads((out / "batch.json").read_text())
    assert rec["interrupted"] is True and rec["done"] == 1 and rec["cases"] == 3
    # the same command resumes: one case skipped, the other two run, no longer interrupted
    monkeypatch.setattr(batch_run, "run_batch", original)
    again = original(batch_run_manifest(m), out, case_fn=scripted_case)
    assert again.skipped == 1 and again.ran == 2
    assert json.loads((out / "batch.json").read_text())["interrupted"] is False


def batch_run_manifest(path: Path):
    from tagloc_cli.batch.manifest import load_manifest

    return load_manifest(path)


# ----------------------------------------------------------------------------- in a real process


def _tagloc(args: list[str], *, cwd: Path | None = None,
            as_user: bool = False) -> subprocess.CompletedProcess[str]:
    """``python -m tagloc_cli ARGS`` in a fresh process: what a user's shell sees on fd 2
    (OpenCV's C++ logging writes there directly, past CliRunner's capture). ``as_user``: run
    it with a normal user's file rights (see :func:`_drop_file_override`)."""
    import tagloc_cli

    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(tagloc_cli.__file__).parents[1])
    env.pop("TAGLOC_DEBUG", None)
    env.pop("OPENCV_LOG_LEVEL", None)
    return subprocess.run([sys.executable, "-m", "tagloc_cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=300,
                          preexec_fn=_drop_file_override if as_user else None)


def _drop_file_override() -> None:
    """In the child, before exec: drop CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from the
    capability bounding set, so the program exec'd next obeys file modes as a normal user does,
    even as root (a CI container's user). Switching to another user instead would lose access
    to root's interpreter and to pytest's private tmp folders."""
    if os.geteuid() != 0:
        return  # a normal user already obeys the modes
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    pr_capbset_drop, cap_dac_override, cap_dac_read_search = 24, 1, 2
    for cap in (cap_dac_override, cap_dac_read_search):
        if libc.prctl(pr_capbset_drop, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


@pytest.mark.parametrize(("args", "name"), [
    (["replay", "{D}/log.bag", "--map", "{D}/map_corrupt_image.yaml", "--out", "{T}/run"],
     "corrupt.pgm"),
], ids=["map-image"])
def test_opencv_says_nothing_of_its_own(D: Path, tmp_path: Path, args: list[str],
                                        name: str) -> None:
    """Item 6: no "[ERROR:0@...] imread_" line before tagloc's own."""
    res = _tagloc([a.replace("{D}", str(D)).replace("{T}", str(tmp_path)) for a in args])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("tagloc: error: ") and name in lines[0]


@pytest.mark.parametrize(("args", "name"), [
    (["{D}/nope.png"], "nope.png"), (["{D}/corrupt.png"], "corrupt.png"),
    (["{D}/fake.jpg"], "fake.jpg"), (["{D}/log.bag", "--image-topic", "/nope"], "/nope"),
])
def test_detect_input_that_fails_is_one_error_line_and_exit_2(D: Path, args: list[str],
                                                               name: str) -> None:
    """Issue 15: an input detect cannot read is reported (OpenCV says nothing of its own); alone
    (nothing produced) it is a user error: one error line, exit 2. After another input that was
    read, it is a warning and the command exits 1."""
    res = _tagloc(["detect", *(a.replace("{D}", str(D)) for a in args)])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1 and res.stdout == "", res.stderr
    assert lines[0].startswith("tagloc: error: ") and name in lines[0]
    res = _tagloc(["detect", str(D / "corrupt.png"), *(a.replace("{D}", str(D)) for a in args),
                   str(D / "corridor.pgm")])  # the map image: read, no tag
    assert res.returncode == 1 and res.stdout.endswith(" 0 tag(s)\n"), res.stderr
    warned = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert all(ln.startswith("tagloc: warning: ") for ln in warned) and name in res.stderr


def test_usage_errors_are_one_line_in_a_real_shell(D: Path) -> None:
    """Item 8: typer's boxed panel becomes one line naming the option and the help."""
    res = _tagloc(["replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"), "--out",
                   str(D / "never"), "--max-particles", "abc"])
    assert res.returncode == 2
    assert res.stderr == ("tagloc: error: --max-particles: expected an integer "
                          "(see 'tagloc replay --help')\n")
    assert not (D / "never").exists()


@pytest.fixture(scope="module")
def shared_ro(D: Path) -> Iterator[Path]:
    """The inputs beside a mode-555 folder ``RO``; skipped only where file modes cannot be made
    to bind this process's children (root without the means to drop its override)."""
    ro = D / "RO"
    ro.mkdir()
    ro.chmod(0o555)
    probe = ("import tempfile, sys\n"
             "try:\n    tempfile.mkstemp(dir=sys.argv[1])\nexcept PermissionError:\n    sys.exit(3)\n")
    try:
        code = subprocess.run([sys.executable, "-c", probe, str(ro)], timeout=60,
                              preexec_fn=_drop_file_override).returncode
    except (OSError, subprocess.SubprocessError) as exc:
        code = -1
        reason = f"cannot drop root's file override here ({exc})"
    else:
        reason = "a mode-555 folder is writable to this test's child process (root without a way "\
                 "to drop CAP_DAC_OVERRIDE)"
    if code != 3:
        ro.chmod(0o755)
        for p in ro.iterdir():
            p.unlink()
        ro.rmdir()
        pytest.skip(reason)
    yield D
    ro.chmod(0o755)
    ro.rmdir()


@pytest.mark.parametrize(("command", "out"), [
    (["replay", "log.bag", "--map", "corridor.yaml", "--out"], "RO/run"),
    (["evaluate", "run", "--out"], "RO/report"),
    (["tag-survey", "log.bag", "--out"], "RO/tags.yaml"),
    (["batch", "manifest.yaml", "--out"], "RO/results"),
    (["replay", "log.bag", "--map", "corridor.yaml", "--out"], "RO/deeper/run"),
], ids=["replay", "evaluate", "tag-survey", "batch", "replay-missing-parent"])
def test_an_unwritable_output_is_refused_before_any_work(shared_ro: Path, command: list[str],
                                                         out: str) -> None:
    """Item 2: a mode-555 folder, with a normal user's rights: one line, exit 2, before any
    work (formerly: the whole replay, then "internal error: PermissionError", exit 1)."""
    res = _tagloc([*command, out], cwd=shared_ro, as_user=True)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert res.stderr == f"tagloc: error: cannot write {out!r}: permission denied\n"
    assert sorted(p.name for p in (shared_ro / "RO").iterdir()) == []


def test_ctrl_c_is_one_line_and_exit_130_leaving_nothing(D: Path, tmp_path: Path,
                                                          monkeypatch) -> None:
    """Ctrl-C mid-replay: 'tagloc: interrupted' (typer alone exits 130 silently), no run folder."""
    from tagloc_cli.cli import replay_cmd

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(replay_cmd, "_run_replay", interrupted)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["replay", str(D / "log.bag"), "--map", str(D / "corridor.yaml"),
                                   "--out", str(out), "--quiet"])
    assert res.exit_code == 130, (res.output, res.exception)
    assert [ln for ln in res.stderr.splitlines() if ln.strip()] == ["tagloc: interrupted"]
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_mid_detect_removes_the_annotations_it_wrote(D: Path, tmp_path: Path,
                                                            monkeypatch) -> None:
    """detect --annotate writes an image per frame as it goes; interrupted after two frames,
    those two are removed (and the folder it made), images already there are kept."""
    from tagloc_cli.tags import recorded

    original = recorded.frames_of_inputs

    def two_then_ctrl_c(*args, **kwargs):
        for i, fr in enumerate(original(*args, **kwargs)):
            if i == 2:
                raise KeyboardInterrupt
            yield fr

    monkeypatch.setattr(recorded, "frames_of_inputs", two_then_ctrl_c)
    made = tmp_path / "new" / "ann"
    res = CliRunner().invoke(app, ["detect", str(D / "log.bag"), "--annotate", str(made)])
    assert res.exit_code == 130, (res.output, res.exception)
    assert res.stderr.strip().splitlines()[-1] == "tagloc: interrupted"
    assert not made.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "mine.png").write_bytes(b"keep me")
    res = CliRunner().invoke(app, ["detect", str(D / "log.bag"), "--annotate", str(kept)])
    assert res.exit_code == 130, (res.output, res.exception)
    assert [p.name for p in kept.iterdir()] == ["mine.png"]
    # and uninterrupted, the frames are written (the test interrupts real work)
    monkeypatch.setattr(recorded, "frames_of_inputs", original)
    res = CliRunner().invoke(app, ["detect", str(D / "log.bag"), "--annotate", str(made)])
    assert res.exit_code == 0, (res.output, res.exception)
    assert len(list(made.glob("*.png"))) >= 3
