"""The per-process cache of maps and their tables, and the local engine's long-lived workers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from tagloc_cli import worker_cache
from tagloc_cli.batch import LocalEngine, Task, load_manifest, run_tasks
from tagloc_cli.batch.cases import DigestCache, expand_cases, run_case
from tagloc_cli.errors import ParamError
from tagloc_cli.mcl import AmclParams
from tagloc_cli.mcl.laser_models import make_laser_model
from test_batch_support import hard_exit, pid_of, simulated_corridor, write_map


@pytest.fixture(autouse=True)
def _fresh_cache() -> None:
    worker_cache.clear()


def test_a_map_is_loaded_once_while_its_files_are_unchanged(tmp_path: Path) -> None:
    y = write_map(tmp_path)
    a = worker_cache.cached_map(y)
    assert worker_cache.cached_map(str(y)) is a
    assert worker_cache.stats == {"map_hits": 1, "map_misses": 1}
    # shared arrays are read-only: a case writing into them fails instead of changing the next
    with pytest.raises(ValueError, match="read-only"):
        a.grid[0, 0] = 0
    with pytest.raises(ValueError, match="read-only"):
        a.distance_field_m(2.0)[0, 0] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        a.free_cells_world()[0, 0] = 0.0
    # a rewritten image (a new mtime) is a new map; so is another pixel rule
    pgm = tmp_path / "room.pgm"
    st = pgm.stat()
    os.utime(pgm, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = worker_cache.cached_map(y)
    assert b is not a and np.array_equal(a.grid, b.grid)
    assert worker_cache.cached_map(y, "ros1") is not b


def test_the_budget_bounds_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    y1, y2 = write_map(tmp_path, "one"), write_map(tmp_path, "two")
    monkeypatch.setenv(worker_cache.ENV_BUDGET, "0")  # off: every call loads
    assert worker_cache.cached_map(y1) is not worker_cache.cached_map(y1)
    # room for one 80 x 80 map (6400 bytes) only: the least recently used one goes
    monkeypatch.setenv(worker_cache.ENV_BUDGET, str(8000 / 2**20))
    a = worker_cache.cached_map(y1)
    worker_cache.cached_map(y2)
    assert worker_cache.cached_map(y1) is not a
    assert worker_cache.map_nbytes(a) == 80 * 80
    # the free cells a sampler asks for are memoised with the map and counted in its bytes
    free = a.free_cells_world()
    assert free.nbytes > 0 and worker_cache.map_nbytes(a) == 80 * 80 + free.nbytes
    monkeypatch.setenv(worker_cache.ENV_BUDGET, "lots")
    with pytest.raises(ParamError, match="TAGLOC_CACHE_MB='lots': expected a number of megabytes"):
        worker_cache.cached_map(y1)


def test_the_ray_caster_is_built_once_per_map_and_read_only(tmp_path: Path) -> None:
    m = worker_cache.cached_map(write_map(tmp_path))
    beam = make_laser_model(AmclParams.from_mapping({"laser_model_type": "beam"}), m)
    tempered = make_laser_model(AmclParams.from_mapping({"laser_model_type": "beam_tempered"}), m)
    assert beam.caster is tempered.caster is worker_cache.range_caster(m)  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="read-only"):
        beam.caster._table[0] = 1  # type: ignore[union-attr]
    assert worker_cache.map_nbytes(m) > 80 * 80 + beam.caster.nbytes - 1  # type: ignore[union-attr]


def test_a_case_run_cold_then_warm_gives_the_same_bytes(tmp_path: Path) -> None:
    log, map_yaml, _ = simulated_corridor(tmp_path, duration_s=3.0)
    m = tmp_path / "m.yaml"
    m.write_text(f"logs:\n  - log: {log}\n    map: {map_yaml}\n"
                 "defaults: {min_particles: 100, max_particles: 300}\n"
                 "params:\n  beam: {mode: amcl, laser_model_type: beam}\n"
                 "  field: {mode: amcl, laser_model_type: likelihood_field}\nseeds: [0]\n")
    cases = expand_cases(load_manifest(m), DigestCache())
    cold = [run_case(c) for c in cases]
    assert worker_cache.stats["map_misses"] == 1 and worker_cache.stats["map_hits"] == 1
    warm = [run_case(c) for c in cases]
    assert worker_cache.stats["map_misses"] == 1 and worker_cache.stats["map_hits"] == 3
    for c, w in zip(cold, warm, strict=True):
        assert c["metrics"] == w["metrics"] and c["metrics"]["n_updates"] > 0
        run_c, run_w = (json.loads(r["files"].pop("run.json")) for r in (c, w))
        assert c["files"] and c["files"] == w["files"]  # trajectory, odometry: byte for byte
        for timing in ("wall_s", "realtime_factor"):  # the only fields that may differ
            run_c.pop(timing), run_w.pop(timing)
        assert run_c == run_w
    assert cold[0]["files"]["trajectory.csv"] != cold[1]["files"]["trajectory.csv"]


def test_the_local_engine_reuses_its_workers_and_replaces_a_crashed_one() -> None:
    tasks = [Task(f"t{i}", pid_of, i) for i in range(4)]
    tasks.insert(2, Task("exit", hard_exit, 3))
    with LocalEngine(jobs=1) as eng:
        out = run_tasks(eng, tasks)
        started = eng.workers_started
    assert out["exit"].kind == "crash"
    pids = [out[f"t{i}"].value[0] for i in range(4)]
    # one worker for the tasks before the crash, a fresh one after it
    assert pids[0] == pids[1] != pids[2] == pids[3]
    assert started == 2
    assert [out[f"t{i}"].value[1] for i in range(4)] == [0, 1, 2, 3]


def test_a_worker_killed_while_idle_is_replaced_without_failing_the_next_task() -> None:
    with LocalEngine(jobs=1) as eng:
        first = run_tasks(eng, [Task("a", pid_of, 1)])["a"]
        eng._idle[0].proc.kill()
        eng._idle[0].proc.join()
        second = run_tasks(eng, [Task("b", pid_of, 2)])["b"]
    assert first.ok and second.ok and second.value[1] == 2
    assert first.value[0] != second.value[0]
