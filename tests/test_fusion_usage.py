"""A fused run whose tags were in effect unused says so in one warning line (fusion.usage).

A tag map of another place, of another family than the printed tags, or without tags leaves a
fused replay laser-only; it used to end with exit 0 and nothing said. A run that used its tags
says nothing more than the summary's fix counts.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.fusion.usage import laser_only_warning


@pytest.fixture(scope="module")
def D(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s corridor log with recorded detections (fast) and one with images, their maps and
    tag maps: the world's own, one of other ids (another world), an empty one, another family."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps

    d = tmp_path_factory.mktemp("usage")
    write_world_maps("corridor", d)
    for name, kind in (("dets", "apriltag_ros"), ("images", "none"), ("msgs", "apriltag_msgs")):
        cfg = SimConfig(world="corridor", seed=3, format="ros1" if kind != "apriltag_msgs"
                        else "mcap", duration_s=4.0 if kind != "apriltag_msgs" else 2.0)
        cfg.camera.rate_hz = 4.0
        if kind != "none":
            cfg.camera.detections = kind
            cfg.camera.images = False
        simulate(cfg, d / _log_name(name))
    text = (d / "corridor_tags.yaml").read_text()
    assert "family: tag36h11\n" in text and "- id: 0\n" in text
    other = text
    for tid in range(30, -1, -1):  # the same places under ids the log never sees
        other = other.replace(f"- id: {tid}\n", f"- id: {tid + 100}\n")
    (d / "other.yaml").write_text(other)
    (d / "family.yaml").write_text(text.replace("family: tag36h11", "family: tag25h9"))
    (d / "empty.yaml").write_text("frame_id: map\nfamily: tag36h11\ntags: []\n")
    first = text.index("  position: [") + len("  position: [")
    (d / "far.yaml").write_text(text[:first] + "100.0, 200.0, 0.8]" + text[text.index("\n", first):])
    return d


def _log_name(name: str) -> str:
    return f"{name}.mcap" if name == "msgs" else f"{name}.bag"


def _replay(D: Path, out: Path, log: str, tags: str, *extra: str):
    res = CliRunner().invoke(app, [
        "replay", str(D / _log_name(log)), "--map", str(D / "corridor.yaml"), "--out", str(out),
        "--mode", "fused", "--tags", str(D / tags), "--max-particles", "300",
        "--min-particles", "100", "--tag-source", "images" if log == "images" else "detections",
        *extra])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return res, json.loads((out / "run.json").read_text())


def _warnings(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("tagloc: warning:")]


def test_a_run_that_used_its_tags_warns_nothing_and_gives_the_fix_counts(D, tmp_path):
    res, rj = _replay(D, tmp_path / "own", "dets", "corridor_tags.yaml")
    fs = rj["fusion_stats"]
    assert fs["fixes_accepted"] > 0 and _warnings(res.stderr) == [] and rj["warnings"] == []
    assert (f"tag fixes: {fs['fixes_accepted']} accepted of {fs['fixes']} "
            f"({rj['counts']['detections']} detections in {fs['frames_detected']} frames)"
            in res.stderr)


def test_a_tag_map_of_another_world_is_said_with_the_numbers(D, tmp_path):
    res, rj = _replay(D, tmp_path / "other", "dets", "other.yaml")
    fs, counts = rj["fusion_stats"], rj["counts"]
    ids = sorted(int(k) for k in fs["unknown_tag_ids"])
    assert fs["fixes_accepted"] == 0 and counts["detections"] == counts["detections_unknown_id"] > 0
    line = (f"fused run: 0 of {fs['fixes']} tag fixes accepted (laser-only in effect); "
            f"{counts['detections']} of {counts['detections']} detections were of {len(ids)} ids "
            f"not in {D / 'other.yaml'} (ids {', '.join(map(str, ids[:6]))}")
    assert [w.startswith(f"tagloc: warning: {line}") for w in _warnings(res.stderr)] == [True]
    assert [w for w in rj["warnings"] if w.startswith(line)] == rj["warnings"]
    assert rj["counts"]["warnings"] == 1


def test_an_empty_tag_map_is_said_at_load_once(D, tmp_path):
    res, rj = _replay(D, tmp_path / "empty", "dets", "empty.yaml")
    assert rj["warnings"] == [f"tag map {D / 'empty.yaml'} has no tags: every detection is of an "
                              "unknown id and the fused run is laser-only"]
    assert len(_warnings(res.stderr)) == 1


def test_a_tag_map_of_another_family_is_said(D, tmp_path):
    _res, rj = _replay(D, tmp_path / "family", "images", "family.yaml")
    frames = rj["fusion_stats"]["frames_detected"]
    assert frames > 0 and rj["counts"]["detections"] == 0
    assert rj["warnings"] == [
        f"fused run: 0 of 0 tag fixes accepted (laser-only in effect); no tag25h9 tag (the tag "
        f"map's family) was detected in {frames} frames of '/camera/image_raw/compressed'; are "
        "the printed tags of another family?"]


def test_recorded_detections_of_another_family_are_skipped_and_said(D, tmp_path):
    """apriltag_msgs name each tag's family: another family's id 3 is not the map's tag 3."""
    _res, rj = _replay(D, tmp_path / "own", "msgs", "corridor_tags.yaml")
    assert rj["fusion_stats"]["fixes"] > 0 and rj["warnings"] == []
    assert "detections_other_family" not in rj["counts"]
    _, rj = _replay(D, tmp_path / "fam", "msgs", "family.yaml")
    dets = rj["counts"]["detections"]
    assert rj["counts"]["detections_other_family"] == dets > 0 and rj["fusion_stats"]["fixes"] == 0
    assert rj["warnings"] == [f"fused run: 0 of 0 tag fixes accepted (laser-only in effect); "
                              f"{dets} of {dets} detections were of another family than the tag "
                              "map's 'tag25h9'; a tag map of the printed tags' family?"]


def test_the_rule():
    def w(fixes: int, acc: int, dets: int, unknown: dict[str, int], frames: int = 10) -> str | None:
        stats = {"fixes": fixes, "fixes_accepted": acc, "frames_detected": frames,
                 "unknown_tag_ids": unknown, "tag_topic": "/img"}
        return laser_only_warning(stats, {"detections": dets}, "t.yaml", "tag36h11", 4)

    assert w(50, 48, 60, {}) is None  # the sample logs' own runs
    assert w(50, 5, 60, {}) is None  # one in ten accepted: used
    assert w(50, 4, 60, {}) == ("fused run: 4 of 50 tag fixes accepted (laser-only in effect); "
                                "46 fixes disagreed with the filter and were rejected; check the "
                                "tag map's poses, the camera's TF and calibration")
    assert w(50, 40, 60, {"7": 20}) is None  # a partial tag map: a minority unknown
    assert w(10, 10, 60, {"7": 30, "8": 20}) == (
        "fused run: 10 of 10 tag fixes accepted; 50 of 60 detections were of 2 ids not in t.yaml "
        "(ids 7, 8); a tag map of another map, or one missing tags?")
    many = {str(i): 1 for i in range(9)}
    assert "(ids 0, 1, 2, 3, 4, 5, and 3 more)" in str(w(0, 0, 9, many))
    assert w(0, 0, 0, {}, frames=0) == ("fused run: 0 of 0 tag fixes accepted (laser-only in "
                                        "effect); no frame of '/img' reached an update")
    stats = {"fixes": 0, "fixes_accepted": 0, "frames_detected": 5, "unknown_tag_ids": {"1": 5}}
    assert laser_only_warning(stats, {"detections": 5}, "t.yaml", "tag36h11", 0) is None


# --------------------------------------------------------------------------- fusion inputs, amcl mode


def _amcl(D: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, [
        "replay", str(D / "dets.bag"), "--map", str(D / "corridor.yaml"), "--out", str(out),
        "--quiet", "--max-particles", "300", "--min-particles", "100", *extra])


@pytest.mark.parametrize(("option", "value", "named"), [
    ("--tag-update", "bogus", "--tag-update: tag_update: expected one of"),
    ("--detector", "foo", "--detector: tag_detector: expected one of"),
    ("--tags", "missing.yaml", "tag map 'missing.yaml' does not exist")])
def test_invalid_fusion_values_are_refused_in_amcl_mode_too(D, tmp_path, option, value, named):
    res = _amcl(D, tmp_path / "run", option, value)
    assert res.exit_code == 2, (res.stdout, res.stderr)
    assert res.stderr.count("\n") == 1 and res.stderr.startswith(f"tagloc: error: {named}")
    assert not (tmp_path / "run").exists()


def test_fusion_inputs_in_amcl_mode_get_one_warning_and_the_same_run(D, tmp_path):
    ref = _amcl(D, tmp_path / "ref")
    assert ref.exit_code == 0 and _warnings(ref.stderr) == []
    res = _amcl(D, tmp_path / "run", "--tags", str(D / "corridor_tags.yaml"), "--tag-update",
                "weight", "--detector", "opencv")
    assert res.exit_code == 0, (res.stdout, res.stderr)
    assert _warnings(res.stderr) == ["tagloc: warning: --tags, --tag-update, --detector are used "
                                     "only with --mode fused; this run is laser-only"]
    assert ((tmp_path / "run" / "trajectory.tum").read_bytes()
            == (tmp_path / "ref" / "trajectory.tum").read_bytes())
    # a flag pair is named as it was given
    for flag in ("--no-refine-edges", "--refine-edges"):
        res = _amcl(D, tmp_path / flag, flag)
        assert _warnings(res.stderr) == [f"tagloc: warning: {flag} is used only with --mode fused; "
                                         "this run is laser-only"]
    # a parameters file's tag_* keys serve the robot's fused runs: not warned of
    (tmp_path / "p.yaml").write_text("tag_update: weight\nmax_particles: 300\n")
    quiet = _amcl(D, tmp_path / "file", "--params", str(tmp_path / "p.yaml"))
    assert quiet.exit_code == 0 and _warnings(quiet.stderr) == []


# --------------------------------------------------------------------------- a tag outside the map


def test_a_tag_far_outside_the_map_is_named_with_the_map(D, tmp_path):
    from tagloc_cli.tagmap import load_tagmap

    far = load_tagmap(D / "far.yaml")
    moved = [t.id for t in far.tags.values() if t.position_m[0] == 100.0]
    assert len(moved) == 1
    res, rj = _replay(D, tmp_path / "far", "dets", "far.yaml")
    line = (f"tag map {D / 'far.yaml'}: tag {moved[0]} at (100.00, 200.00) is outside map "
            f"{str(D / 'corridor.yaml')!r} (x ")
    said = [w for w in rj["warnings"] if w.startswith(line)]
    assert len(said) == 1 and said[0].endswith(" m) by more than 1 m; a tag map of another map?")
    assert sum(w.startswith(f"tagloc: warning: {line}") for w in _warnings(res.stderr)) == 1
    # (the 4 s log sees only that tag: its fixes, all rejected, are the run's other warning)
    assert [w.startswith("fused run: 0 of ") for w in rj["warnings"] if w not in said] == [True]


def test_outside_the_map_by_the_margin():
    from tagloc_cli.tagmap import outside_map_warning, tagmap_from_dict

    def tm(*xy: tuple[float, float]):
        return tagmap_from_dict({"tags": [{"id": i, "position": [x, y, 0.5],
                                           "orientation": [0, 0, 0, 1]} for i, (x, y) in enumerate(xy)]})

    extent = (0.0, 10.0, 0.0, 5.0)
    assert outside_map_warning(tm((0.0, 0.0), (10.9, -0.9), (5, 5)), "t", extent, "m") is None
    assert outside_map_warning(tm((1, 1), (11.5, 2), (3, -7)), "t", extent, "'m.yaml'") == (
        "tag map t: tags 1 at (11.50, 2.00), 2 at (3.00, -7.00) are outside map 'm.yaml' "
        "(x 0.00..10.00, y 0.00..5.00 m) by more than 1 m; a tag map of another map?")
    many = outside_map_warning(tm(*[(50.0 + i, 0.0) for i in range(6)]), "t", extent, "m")
    assert many is not None and "3 at (53.00, 0.00) and 2 more are outside" in many
