"""The Ray engine on a local 2-CPU Ray instance (one per module): same behaviour, same results."""

from __future__ import annotations

import csv
import logging
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

import test_batch_support
from tagloc_cli.batch import EngineSpec, RayEngine, Task, load_manifest, run_batch, run_tasks
from tagloc_cli.batch.engines.ray_engine import check_address
from tagloc_cli.cli.app import app
from tagloc_cli.errors import BatchError
from test_batch_support import (
    failing,
    hard_exit,
    scripted_case,
    simulated_corridor,
    sleeper,
    square,
    write_map,
    write_script,
)

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_local() -> Iterator[None]:
    # Ray workers do not see the tests folder: ship the helpers' module by value.
    ray.cloudpickle.register_pickle_by_value(test_batch_support)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
             object_store_memory=100 * 1024 * 1024)
    # Start both workers now: a cold worker start on a loaded 2-core machine can take seconds, and
    # would count against the first timed task's timeout below.
    warm = ray.remote(num_cpus=1)(square)
    assert ray.get([warm.remote(2), warm.remote(3)]) == [4, 9]
    yield
    ray.shutdown()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_ray_engine_survives_raise_exit_and_timeout(ray_local: None) -> None:
    tasks = [Task("ok", square, 6), Task("raise", failing, 2), Task("exit", hard_exit, 3),
             Task("hang", sleeper, 60.0), Task("after", square, 4)]
    # 10 s, not less: after "exit" kills a worker, Ray starts a new one cold, which on a loaded
    # 2-core machine took over 4 s and timed out the healthy "after" task.
    with RayEngine(jobs=2, timeout_s=10.0) as eng:
        assert eng.slots == 2
        out = run_tasks(eng, tasks)
    assert out["ok"].ok and out["ok"].value == 36
    assert out["raise"].kind == "error" and out["raise"].error == "RuntimeError: no good: 2"
    assert out["exit"].kind == "crash" and not out["exit"].ok
    assert out["hang"].kind == "timeout" and "timed out after 10 s" in out["hang"].error
    assert out["after"].ok and out["after"].value == 16
    assert ray.is_initialized()  # an instance it did not start is left running


def _manifest(tmp_path: Path) -> Path:
    maps = write_map(tmp_path)
    write_script(tmp_path / "a.bag")
    write_script(tmp_path / "b.bag", offset=0.3)
    write_script(tmp_path / "c.bag", behaviour="raise")
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n" + "".join(f"  - log: {n}.bag\n    map: {maps.name}\n" for n in "abc")
                 + "params:\n  base: {mode: amcl}\n  high: {mode: amcl, alpha1: 0.7}\nseeds: [0, 1]\n")
    return m


def _rows(path: Path, drop: tuple[str, ...] = ("wall_s",)) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def test_batch_on_ray_matches_local(ray_local: None, tmp_path: Path) -> None:
    m = load_manifest(_manifest(tmp_path))
    rr = run_batch(m, tmp_path / "ray", EngineSpec(engine="ray"), case_fn=scripted_case)
    rl = run_batch(m, tmp_path / "local", EngineSpec(jobs=2), case_fn=scripted_case)
    assert len(rr.failed) == len(rl.failed) == 4
    assert _rows(tmp_path / "ray" / "results.csv") == _rows(tmp_path / "local" / "results.csv")
    assert len(_rows(tmp_path / "ray" / "results.csv")) == 12


def test_real_replay_identical_on_ray_and_local(ray_local: None, tmp_path: Path) -> None:
    simulated_corridor(tmp_path, duration_s=4.0)
    m = tmp_path / "m.yaml"
    m.write_text("logs:\n  - log: corridor.bag\n    map: maps/corridor.yaml\n"
                 "params:\n  small: {mode: amcl, min_particles: 100, max_particles: 300}\n"
                 "seeds: [0, 3]\n")
    for engine in ("ray", "local"):
        r = CliRunner().invoke(app, ["batch", str(m), "--out", str(tmp_path / engine), "--engine",
                                     engine, "--jobs", "2", "-q"])
        assert r.exit_code == 0, r.stderr
    rows = _rows(tmp_path / "ray" / "results.csv")
    assert rows == _rows(tmp_path / "local" / "results.csv")
    assert all(r["status"] == "ok" and float(r["pos_mean"]) < 0.5 for r in rows)
    for case in ("corridor__small__s0", "corridor__small__s3"):
        assert (tmp_path / "ray" / case / "run" / "trajectory.csv").read_bytes() == \
            (tmp_path / "local" / case / "run" / "trajectory.csv").read_bytes()


def test_unreachable_address_fails_fast(tmp_path: Path) -> None:
    port = _closed_port()
    with pytest.raises(BatchError, match="not reachable"):
        check_address(f"127.0.0.1:{port}")
    with pytest.raises(BatchError, match="expected HOST:PORT"):
        check_address("127.0.0.1:http")
    m = _manifest(tmp_path)
    r = CliRunner().invoke(app, ["batch", str(m), "--out", str(tmp_path / "o"), "--engine", "ray",
                                 "--address", f"127.0.0.1:{port}"])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Ray cluster at --address" in lines[0] and "not reachable" in lines[0]
    assert not (tmp_path / "o").exists()


def test_tune_on_ray_gives_the_local_trials(ray_local: None, tmp_path: Path) -> None:
    pytest.importorskip("optuna")
    from tagloc_cli.batch.tune.search import run_tune
    from tagloc_cli.batch.tune.space import load_space

    m = load_manifest(_manifest(tmp_path))
    space = tmp_path / "space.yaml"
    space.write_text("alpha1: {low: 0.0, high: 1.0}\n")
    dims = load_space(space)
    # log c fails every case: hold it out (its failure is then reported, not tuned on)
    runs = {engine: run_tune(m, dims, tmp_path / engine, trials=4, holdout=["c"], seed=5,
                             parallel_trials=2, engine=EngineSpec(engine=engine, jobs=2),
                             case_fn=scripted_case)
            for engine in ("ray", "local")}
    ray_r, loc_r = runs["ray"], runs["local"]
    assert [t.params for t in ray_r.trials] == [t.params for t in loc_r.trials]
    assert [t.evaluation.value for t in ray_r.trials] == [t.evaluation.value for t in loc_r.trials]
    assert all(t.state == "complete" for t in ray_r.trials)
    assert ray_r.holdout_best is not None and ray_r.holdout_best.value is None
    assert "scripted failure in c" in ray_r.holdout_best.error


def test_without_an_address_ray_starts_a_fresh_local_instance(monkeypatch: pytest.MonkeyPatch) -> None:
    # A stopped 'ray start' leaves a cluster file behind; ray.init() without an address would try
    # to join it and refuse num_cpus. address="local" always starts an instance of our own.
    seen: dict[str, object] = {}

    def fake_init(**kw: object) -> None:
        seen.update(kw)
        raise ValueError("When connecting to an existing cluster, num_cpus and num_gpus must not be provided")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", fake_init)
    with pytest.raises(BatchError, match="cannot start a local Ray instance: ValueError"):
        RayEngine(jobs=2)
    assert seen["address"] == "local" and seen["num_cpus"] == 2
