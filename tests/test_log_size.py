"""The log size run.json records and evaluate compares: one recording, one size, however it is
named and whatever is saved beside it afterwards."""

from __future__ import annotations

import json
import shutil

from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.evaluation import evaluate_runs
from tagloc_cli.log_files import log_size_bytes
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import simulate, write_world_maps

runner = CliRunner()


def test_a_rosbag2_log_is_its_metadata_and_storage_files(tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_bytes(b"m" * 10)
    (bag / "bag_0.mcap").write_bytes(b"x" * 100)
    (bag / "bag_1.mcap").write_bytes(b"x" * 50)
    assert log_size_bytes(bag) == 160
    assert log_size_bytes(bag / "bag_0.mcap") == 160  # the storage file names its folder's log
    (bag / "gt.tum").write_text("0 0 0 0 0 0 0 1\n")
    (bag / "run1").mkdir()
    (bag / "run1" / "run.mcap").write_bytes(b"r" * 1000)
    assert log_size_bytes(bag) == 160
    lone = tmp_path / "lone.mcap"  # no metadata.yaml beside it: a standalone MCAP
    lone.write_bytes(b"x" * 100)
    assert log_size_bytes(lone) == 100


def test_the_same_rosbag2_log_named_two_ways_or_added_to_is_no_other_log(tmp_path, monkeypatch):
    cfg = SimConfig(world="corridor", seed=3, format="ros2-mcap", duration_s=4.0)
    bag = tmp_path / "bag"
    simulate(cfg, bag)
    write_world_maps("corridor", tmp_path)
    run = bag / "run1"  # a run folder saved inside the bag folder
    res = runner.invoke(app, ["replay", str(bag), "--map", str(tmp_path / "corridor.yaml"), "--out",
                              str(run), "--quiet"])
    assert res.exit_code == 0, res.output
    storage = [f for f in bag.iterdir() if f.suffix == ".mcap"]
    assert len(storage) == 1
    recorded = json.loads((run / "run.json").read_text())["log"]["size_bytes"]
    assert recorded == log_size_bytes(bag) == sum(f.stat().st_size for f in (*storage, bag / "metadata.yaml"))
    shutil.copy(run / "trajectory.tum", bag / "gt.tum")  # a file added after the replay
    assert _other_log(evaluate_runs([run]).warnings) == []
    assert _other_log(evaluate_runs([run], log_path=storage[0]).warnings) == []
    assert _other_log(evaluate_runs([run], log_path=bag).warnings) == []
    # Several runs of one log: its size is measured once.
    from tagloc_cli.evaluation import ground_truth

    calls: list[str] = []
    monkeypatch.setattr(ground_truth, "log_size_bytes", lambda p: calls.append(str(p)) or log_size_bytes(p))
    assert _other_log(evaluate_runs([run, run], log_path=storage[0]).warnings) == []
    assert calls == [str(storage[0])]
    # A different recording is still said.
    other = tmp_path / "other"
    simulate(SimConfig(world="corridor", seed=4, format="ros2-mcap", duration_s=3.0), other)
    [w] = _other_log(evaluate_runs([run], log_path=other).warnings)
    assert str(other) in w


def _other_log(warnings: list[str]) -> list[str]:
    return [w for w in warnings if "is not the log this run was replayed from" in w]
