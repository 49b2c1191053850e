"""The local engine and the batch driver: fault tolerance, timeouts, resume, keys, results."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from tagloc_cli.batch import EngineSpec, LocalEngine, Task, load_manifest, run_batch, run_tasks
from tagloc_cli.batch.cases import DigestCache, expand_cases
from tagloc_cli.batch.run import BatchProgress
from tagloc_cli.errors import BatchError
from test_batch_support import (
    big,
    failing,
    hard_exit,
    scripted_case,
    sleeper,
    square,
    write_map,
    write_script,
)


def test_local_engine_survives_raise_exit_and_timeout() -> None:
    tasks = [Task("ok", square, 7), Task("raise", failing, 3), Task("exit", hard_exit, 5),
             Task("hang", sleeper, 60.0), Task("after", square, 9), Task("big", big, 3_000_000)]
    # Timeouts well above a process start on a loaded 2-core machine: only the hang may hit them.
    with LocalEngine(jobs=2, timeout_s=3.0) as eng:
        out = run_tasks(eng, tasks)
    assert out["ok"].ok and out["ok"].value == 49
    assert not out["raise"].ok and out["raise"].kind == "error"
    assert out["raise"].error == "RuntimeError: no good: 3"
    assert "Traceback" in out["raise"].detail
    assert not out["exit"].ok and out["exit"].kind == "crash" and "code 5" in out["exit"].error
    assert not out["hang"].ok and out["hang"].kind == "timeout"
    assert 3.0 <= out["hang"].wall_s < 30
    assert out["after"].ok and out["after"].value == 81
    assert out["big"].ok and len(out["big"].value) == 3_000_000


def test_local_engine_reports_a_signal() -> None:
    import signal

    with LocalEngine(jobs=1) as eng:
        out = run_tasks(eng, [Task("abort", hard_exit, -1), Task("sig", _kill_self, signal.SIGKILL)])
    assert "code 255" in out["abort"].error
    assert out["sig"].kind == "crash" and "SIGKILL" in out["sig"].error


def _kill_self(sig: int) -> None:
    import os

    os.kill(os.getpid(), sig)


def test_engine_options_are_checked() -> None:
    with pytest.raises(BatchError, match="--jobs 0"):
        LocalEngine(jobs=0)
    with pytest.raises(BatchError, match="--case-timeout"):
        EngineSpec(timeout_s=-1).check()
    with pytest.raises(BatchError, match="--engine 'spark'"):
        EngineSpec(engine="spark").check()
    with pytest.raises(BatchError, match="--address is for --engine ray"):
        EngineSpec(address="localhost:6379").check()
    with pytest.raises(ValueError, match="unique"):
        run_tasks(LocalEngine(jobs=1), [Task("a", square, 1), Task("a", square, 2)])


def _manifest(tmp_path: Path, logs: dict[str, dict], sets: str = "", seeds: str = "[0, 1]") -> Path:
    maps = write_map(tmp_path)
    for name, script in logs.items():
        write_script(tmp_path / name, **script)
    entries = "".join(f"  - log: {name}\n    map: {maps.name}\n" for name in logs)
    sets = sets or "  base: {mode: amcl}\n  high: {mode: amcl, alpha1: 0.9}\n"
    m = tmp_path / "manifest.yaml"
    m.write_text(f"logs:\n{entries}params:\n{sets}seeds: {seeds}\n")
    return m


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_batch_records_failures_and_goes_on(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"good.bag": {}, "bad.bag": {"behaviour": "raise"},
                             "dies.bag": {"behaviour": "exit"}, "hangs.bag": {"behaviour": "hang"}},
                  sets="  base: {mode: amcl}\n", seeds="[0]")
    out = tmp_path / "out"
    res = run_batch(load_manifest(m), out, EngineSpec(jobs=2, timeout_s=2.0), case_fn=scripted_case)
    rows = {r["log"]: r for r in _rows(out)}
    assert [r["case"] for r in _rows(out)] == ["good__base__s0", "bad__base__s0", "dies__base__s0",
                                               "hangs__base__s0"]
    assert rows["good"]["status"] == "ok" and float(rows["good"]["pos_mean"]) == pytest.approx(0.11)
    assert rows["bad"]["status"] == "failed" and "scripted failure in bad" in rows["bad"]["error"]
    assert rows["dies"]["status"] == "failed" and "code 7" in rows["dies"]["error"]
    assert rows["hangs"]["status"] == "failed" and "timed out after 2 s" in rows["hangs"]["error"]
    assert rows["bad"]["pos_mean"] == ""
    assert {r["case"] for r in res.failed} == {"bad__base__s0", "dies__base__s0", "hangs__base__s0"}
    rec = json.loads((out / "bad__base__s0" / "metrics.json").read_text())
    assert rec["status"] == "failed" and "ValueError" in rec["detail"]
    good = json.loads((out / "good__base__s0" / "metrics.json").read_text())
    assert good["status"] == "ok" and good["metrics"]["pos_mean"] == pytest.approx(0.11)
    assert (out / "good__base__s0" / "run" / "trajectory.tum").read_text().startswith("# good")


def test_batch_runs_cases_in_parallel(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"a.bag": {"behaviour": "rendezvous", "dir": str(tmp_path), "n": 2},
                             "b.bag": {"behaviour": "rendezvous", "dir": str(tmp_path), "n": 2}},
                  sets="  base: {mode: amcl}\n", seeds="[0]")
    res = run_batch(load_manifest(m), tmp_path / "out", EngineSpec(jobs=2, timeout_s=30),
                    case_fn=scripted_case)
    assert res.ok and len(res.rows) == 2


def test_resume_skips_finished_cases_and_reruns_failed(tmp_path: Path) -> None:
    calls = tmp_path / "calls.txt"
    m = _manifest(tmp_path, {"a.bag": {"calls": calls}, "b.bag": {"calls": calls,
                                                                    "behaviour": "raise"}})
    out = tmp_path / "out"
    first = run_batch(load_manifest(m), out, EngineSpec(jobs=2), case_fn=scripted_case)
    assert len(first.rows) == 8 and len(first.failed) == 4
    assert len(calls.read_text().split()) == 8
    before = _rows(out)

    calls.write_text("")
    seen: list[BatchProgress] = []
    second = run_batch(load_manifest(m), out, EngineSpec(jobs=2), case_fn=scripted_case,
                       progress=seen.append)
    assert second.skipped == 4 and second.ran == 4
    assert sorted(calls.read_text().split()) == sorted(r["case"] for r in before if r["status"] != "ok")
    assert seen[-1].done == 4 and seen[-1].skipped == 4 and seen[-1].failed == 4
    assert [r for r in _rows(out) if r["status"] == "ok"] == [r for r in before if r["status"] == "ok"]

    # the failing log is fixed: only its cases run
    write_script(tmp_path / "b.bag", calls=calls, offset=1.0)
    calls.write_text("")
    third = run_batch(load_manifest(m), out, EngineSpec(jobs=2), case_fn=scripted_case)
    assert third.ok and third.skipped == 4
    assert sorted(calls.read_text().split()) == sorted(f"b__{s}__s{k}" for s in ("base", "high")
                                                       for k in (0, 1))
    # --force: every case again
    calls.write_text("")
    run_batch(load_manifest(m), out, EngineSpec(jobs=2), case_fn=scripted_case, force=True)
    assert len(calls.read_text().split()) == 8


def test_changed_parameters_rerun_only_their_set(tmp_path: Path) -> None:
    calls = tmp_path / "calls.txt"
    m = _manifest(tmp_path, {"a.bag": {"calls": calls}})
    out = tmp_path / "out"
    run_batch(load_manifest(m), out, EngineSpec(jobs=1), case_fn=scripted_case)
    text = m.read_text().replace("alpha1: 0.9", "alpha1: 0.8")
    m.write_text(text)
    calls.write_text("")
    res = run_batch(load_manifest(m), out, EngineSpec(jobs=1), case_fn=scripted_case)
    assert sorted(calls.read_text().split()) == ["a__high__s0", "a__high__s1"]
    assert res.skipped == 2
    high = [r for r in _rows(out) if r["params"] == "high"]
    assert float(high[0]["pos_mean"]) == pytest.approx(0.1 + 0.5 ** 2)


def test_case_keys(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"a.bag": {}, "b.bag": {"note": "b"}, "same_as_a.bag": {}})
    man = load_manifest(m)
    cases = expand_cases(man, DigestCache(None))
    keys = {c.name: c.key for c in cases}
    # the key is the content, not the name: a copy of a log has a's keys
    assert all(keys[f"same_as_a__{s}__s{k}"] == keys[f"a__{s}__s{k}"] for s in ("base", "high")
               for k in (0, 1))
    del keys["same_as_a__base__s0"], keys["same_as_a__base__s1"]
    del keys["same_as_a__high__s0"], keys["same_as_a__high__s1"]
    assert len(set(keys.values())) == len(keys) == 8
    # the same content under the same parameters: the same key, whatever the folder
    other = tmp_path / "moved"
    other.mkdir()
    _manifest(other, {"a.bag": {}, "b.bag": {"note": "b"}})
    moved = {c.name: c.key for c in expand_cases(load_manifest(other / "manifest.yaml"),
                                                 DigestCache(None))}
    assert moved == keys
    # a log's bytes enter its key; an identical rewrite (new mtime) does not change it
    write_script(tmp_path / "a.bag", offset=0.5)
    changed = {c.name: c.key for c in expand_cases(load_manifest(m), DigestCache(None))}
    assert changed["a__base__s0"] != keys["a__base__s0"]
    assert changed["b__base__s0"] == keys["b__base__s0"]
    # the tagloc version enters the key
    import tagloc_cli.batch.cases as cases_mod

    old = cases_mod.__version__
    try:
        cases_mod.__version__ = "999"
        bumped = {c.name: c.key for c in expand_cases(load_manifest(m), DigestCache(None))}
    finally:
        cases_mod.__version__ = old
    assert bumped["b__base__s0"] != keys["b__base__s0"]


def test_digest_cache_reuses_digests_by_size_and_mtime(tmp_path: Path) -> None:
    f = tmp_path / "log.bin"
    f.write_bytes(b"abc")
    cache_path = tmp_path / "digests.json"
    c = DigestCache(cache_path)
    d = c.file(f)
    assert d == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    c.save()
    # plant a different digest under the same (size, mtime): a hit returns it without rehashing
    data = json.loads(cache_path.read_text())
    data["files"][str(f.resolve())][2] = "planted"
    cache_path.write_text(json.dumps(data))
    assert DigestCache(cache_path).file(f) == "planted"
    f.write_bytes(b"abd")  # new size or mtime: hashed again
    import os

    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))
    assert DigestCache(cache_path).file(f) not in ("planted", d)
    # a folder (rosbag2) digests every file with its name
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("x")
    (bag / "bag_0.mcap").write_bytes(b"1")
    d1 = c.tree(bag)
    (bag / "bag_0.mcap").rename(bag / "bag_1.mcap")
    assert c.tree(bag) != d1


def test_summary_ranks_sets_by_mean_position_error(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"a.bag": {}, "b.bag": {"offset": 0.2}})
    res = run_batch(load_manifest(m), tmp_path / "out", EngineSpec(jobs=2), case_fn=scripted_case)
    by = {s["params"]: s for s in res.summary}
    # base: alpha1 0.2 -> 0.11 (+ 0.2 on b), high: alpha1 0.9 -> 0.46 (+ 0.2 on b); seeds add 0.001
    assert by["base"]["rank"] == 1 and by["high"]["rank"] == 2
    vals = [0.11, 0.111, 0.31, 0.311]
    mean = sum(vals) / 4
    std = (sum((v - mean) ** 2 for v in vals) / 3) ** 0.5
    assert by["base"]["pos_mean_mean"] == pytest.approx(mean)
    assert by["base"]["pos_mean_std"] == pytest.approx(std)
    with open(tmp_path / "out" / "summary.csv", newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert [s["params"] for s in summary] == ["base", "high"] and summary[0]["rank"] == "1"


def test_batch_records_and_lists_cases_scored_on_few_estimates(tmp_path: Path) -> None:
    m = _manifest(tmp_path, {"dense.bag": {}, "sparse.bag": {"matched": 0.3}},
                  sets="  base: {mode: amcl}\n", seeds="[0]")
    out = tmp_path / "out"
    res = run_batch(load_manifest(m), out, EngineSpec(jobs=2), case_fn=scripted_case)
    rows = {r["log"]: r for r in _rows(out)}
    assert float(rows["sparse"]["matched_fraction"]) == pytest.approx(0.3)
    assert float(rows["dense"]["matched_fraction"]) == 1.0
    assert res.low_match == ["sparse__base__s0 (30 % matched)"]
    assert json.loads((out / "batch.json").read_text())["low_match_cases"] == res.low_match


def test_case_key_leaves_out_speed_only_fusion_parameters() -> None:
    from types import SimpleNamespace

    from tagloc_cli.batch.cases import case_key
    from tagloc_cli.batch.manifest import InitialSpec

    class Digests:  # content digests stand-in: the key's other parts are under test elsewhere
        def tree(self, p: Any) -> str:
            return f"tree:{p}"

        def map(self, p: Any) -> str:
            return f"map:{p}"

        def file(self, p: Any) -> str:
            return f"file:{p}"

    entry = SimpleNamespace(log=Path("/logs/a.bag"), map_path=Path("/maps/m.yaml"),
                            tags_path=Path("/maps/t.yaml"), ground_truth=None,
                            ground_truth_file=None, topics={}, base_frame=None)
    initial = InitialSpec()

    def key(fusion: dict[str, Any], mode: str = "fused") -> str:
        return case_key(entry, mode, {"alpha1": 0.2}, fusion, 0, initial, {},  # type: ignore[arg-type]
                        Digests())  # type: ignore[arg-type]

    base = key({"tag_update": "resample"})
    # detecting ahead on a thread changes no output: results keyed without it stay valid
    assert key({"tag_update": "resample", "tag_detect_ahead": "on"}) == base
    assert key({"tag_update": "resample", "tag_detect_ahead": "off"}) == base
    # a fusion parameter that does change the outputs changes the key
    assert key({"tag_update": "weight", "tag_detect_ahead": "on"}) != base
