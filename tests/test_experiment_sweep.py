"""tagloc experiment --sweep: names and values checked, the cases planned, the crossing, a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.errors import ParamError
from tagloc_cli.experiment_sweep import (
    _crossing,
    check_sweep,
    load_sweep_file,
    parse_sweep,
    plan_cases,
    run_sweep,
)

runner = CliRunner()


def test_names_and_values_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ParamError, match=r"'tag_map' is not a degradation \(did you mean "
                       r"'tag_map_m'\?\); known: .*clock_offset.*false_random_rate"):
        parse_sweep("tag_map=0,0.1")
    with pytest.raises(ParamError, match=r"laser_noise: '-0.01' is out of range; expected 0\.\.1 m"):
        parse_sweep("laser_noise=0,-0.01")
    with pytest.raises(ParamError, match=r"detection_dropout: '1.2' is out of range"):
        parse_sweep("detection_dropout=0.5,1.2")
    with pytest.raises(ParamError, match="expected NAME=V1,V2"):
        parse_sweep("tag_map_m")
    with pytest.raises(ParamError, match="repeated values"):
        parse_sweep("tag_map_m=0.1,0.10")
    with pytest.raises(ParamError, match="not apart in 6 significant digits"):
        parse_sweep("tag_map_m=0.1000001,0.1000002")
    with pytest.raises(ParamError, match="at least one value"):
        parse_sweep("tag_map_m=")
    assert parse_sweep("clock_offset=0, 50,100").values == (0.0, 50.0, 100.0)
    f = tmp_path / "s.yaml"
    f.write_text("sweeps:\n  tag_map_m: [0, 0.05]\n  frame_drop: [0.1]\n")
    assert [(s.name, s.kind, s.values) for s in load_sweep_file(f)] == [
        ("tag_map_m", "replay", (0.0, 0.05)), ("frame_drop", "sim", (0.1,))]
    f.write_text("tag_map_m: 0.05\n")
    with pytest.raises(ParamError, match="expected a list of values"):
        load_sweep_file(f)


def test_cases_planned_and_the_case_limit(tmp_path: Path) -> None:
    replay = check_sweep("tag_map_m", [0, 0.1])
    # AMCL uses no tags: once per seed and range for a replay-time sweep
    assert len(plan_cases([replay], 2)) == 2 * 2 + 2 * 2 * 2 * 2
    sim = check_sweep("laser_noise", [0, 0.1])
    assert len(plan_cases([sim], 2)) == 2 * 3 * 2 * 2
    keys = [c.key for c in plan_cases([replay, sim], 2)]
    assert len(set(keys)) == len(keys)
    res = runner.invoke(app, ["experiment", "--sweep", "tag_map_m=0,0.1,0.2", "--seeds", "10",
                              "--max-cases", "50", "--out", str(tmp_path / "s")])
    assert res.exit_code == 2
    assert "would run 140 cases, more than --max-cases 50; pass --force" in res.stderr
    assert not (tmp_path / "s").exists()
    res = runner.invoke(app, ["experiment", "--sweep", "nope=1", "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "is not a degradation" in res.stderr and "tag_map_m" in res.stderr
    res = runner.invoke(app, ["experiment", "--list-sweeps"])
    assert res.exit_code == 0 and "false_id_rate" in res.stdout and "camera.clock_offset_ms" in res.stdout


def test_crossing_is_interpolated_between_the_values_around_it() -> None:
    rows = [{"value": v, "ratio_to_amcl": r} for v, r in ((0, 0.2), (0.1, 0.6), (0.2, 1.4))]
    assert _crossing(rows) == pytest.approx(0.15)
    assert _crossing(rows[:2]) is None
    assert _crossing([{"value": 0.0, "ratio_to_amcl": 1.2}]) == 0.0


def test_a_tiny_sweep_end_to_end(tmp_path: Path) -> None:
    from tagloc_cli.sim.run import simulate, write_world_maps
    from tagloc_cli.sim.samples import get_sample

    logs, maps = tmp_path / "logs", tmp_path / "maps"
    for laser in ("low", "high"):
        cfg = get_sample(f"corridor_{laser}").config()
        # short, and recorded detections instead of images: the fused replays need no detector
        cfg.duration_s, cfg.camera.rate_hz = 6.0, 2.0
        cfg.camera.detections, cfg.camera.images = "apriltag_ros", False
        simulate(cfg, logs / f"corridor_{laser}.bag")
    write_world_maps("corridor", maps)
    sweep = check_sweep("tag_map_m", [0.0, 1.5])
    res = run_sweep([sweep], logs, maps, tmp_path / "out", seeds=1, jobs=1)
    assert len(res.cases) == 2 + 8
    for laser in ("low", "high"):
        for mode in ("fused", "hybrid"):
            ok, bad = (float(res.errors(sweep, mode, laser, v)[0]) for v in sweep.values)
            assert bad > ok, (laser, mode, ok, bad)
            # a tag moved 1.5 m moves the fix it gives by as much (same frame, same detection)
            fixes = [json.loads((tmp_path / "out" / "runs" / f"tag_map_m={v:g}" / f"{mode}_{laser}_s0"
                                 / "run.json").read_text())["fusion_stats"]["fix_log"][0]
                     for v in sweep.values]
            assert fixes[0]["stamp_ns"] == fixes[1]["stamp_ns"] and fixes[0]["tags"] == fixes[1]["tags"]
            shift = np.hypot(*(np.array(fixes[1]["pose"][:2]) - fixes[0]["pose"][:2]))
            assert shift == pytest.approx(1.5, abs=0.01)
        assert res.errors(sweep, "amcl", laser, 0.0).size == 1
    data = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert {r["mode"] for r in data["table"]} == {"amcl", "fused", "hybrid"}
    ratios = [r["ratio_to_amcl"] for r in data["table"] if r["mode"] == "amcl"]
    assert ratios == [1.0] * 4
    assert (tmp_path / "out" / "figures" / "tag_map_m.png").read_bytes()[:4] == b"\x89PNG"
    md = (tmp_path / "out" / "sweep.md").read_text()
    assert "| 1.5 | Low (5 m) |" in md and "Proposed (paper) / AMCL" in md
    assert np.isfinite([r["pos_mean_m"] for r in data["table"]]).all()
