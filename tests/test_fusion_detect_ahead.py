"""Images detected ahead on a worker thread (``tag_detect_ahead``, fusion.detect_ahead): the same
replay as with every frame detected in the replay's thread, errors raised in the caller, and the
worker joined on every way out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from logbuild import sim_corridor_config, spoil_images_ahead
from tagloc_cli.cli.app import app
from tagloc_cli.errors import CameraError, ParamError
from tagloc_cli.fusion import detect_ahead as da
from tagloc_cli.fusion.fixes import FrameFixes
from tagloc_cli.fusion.params import FusionParams
from tagloc_cli.fusion.source import ImageSource
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.sim.run import simulate


@pytest.fixture(scope="module")
def img_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("detahead")
    simulate(sim_corridor_config(d, seed=7, duration_s=7.0), d / "img.bag")
    return d


def _config(d, mode: str) -> ReplayConfig:
    return ReplayConfig(d / "img.bag", d / "corridor.yaml", mode="fused",
                        tags_path=d / "corridor_tags.yaml", seed=3, initial=InitialPose.parse(None),
                        fusion={"tag_detect_ahead": mode})


def _workers_alive() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "tagloc-detect-ahead" and t.is_alive()]


def _detections_by_thread(monkeypatch) -> list[str]:
    """The name of the thread of each image's detection (ImageSource._detect_gray)."""
    names: list[str] = []
    real = ImageSource._detect_gray

    def detect(self, gray):
        names.append(threading.current_thread().name)
        return real(self, gray)

    monkeypatch.setattr(ImageSource, "_detect_gray", detect)
    return names


@pytest.mark.parametrize("forecast, corrupt, chunk", [("log", False, 32), ("log", True, 2), ("wrong", False, 32)])
def test_frames_detected_ahead_replay_exactly_as_in_the_replay_thread(img_log, monkeypatch, forecast,
                                                                      corrupt, chunk):
    """Poses, counters (and their order), warnings and fusion stats equal to the replay detecting
    in its own thread and to the frame-by-frame path; the detections ran on the worker, no more
    of them than the replay thread runs, and the worker is gone at the end. A wrong forecast
    (an update 0.1 s after each) stops the worker and starts one again at every miss."""
    monkeypatch.setattr(da, "MAX_CHUNK", chunk)
    monkeypatch.setattr(da, "AHEAD_FRAMES", max(chunk, 3))
    spoil_images_ahead(monkeypatch, forecast, corrupt)
    names = _detections_by_thread(monkeypatch)
    on = run_replay(_config(img_log, "on"))
    on_names = list(names)
    assert not _workers_alive()
    names.clear()
    off = run_replay(_config(img_log, "off"))
    assert set(names) == {"MainThread"}
    if forecast == "log":
        assert on_names.count("tagloc-detect-ahead") == len(on_names) == len(names) > 5
    else:
        assert on_names.count("tagloc-detect-ahead") > 5
    monkeypatch.setattr(FrameFixes, "preload", lambda self, events, forecast=None: None)
    lazy = run_replay(_config(img_log, "on"))
    assert on.fusion_stats["fixes"] > 5
    for ref in (off, lazy):
        np.testing.assert_array_equal(on.poses(), ref.poses())
        assert on.counters.counts == ref.counters.counts
        assert list(on.counters.counts) == list(ref.counters.counts)  # the same order too
        assert on.counters.warnings == ref.counters.warnings
        assert on.fusion_stats["fix_log"] == ref.fusion_stats["fix_log"]
        assert {k: v for k, v in on.fusion_stats.items() if k != "params"} == \
            {k: v for k, v in ref.fusion_stats.items() if k != "params"}
    if corrupt:
        assert any("corrupt" in w for w in on.counters.warnings)


def _failing_detector(monkeypatch, at: int) -> list[int]:
    """The ``at``-th detection (counted over every thread) raises a CameraError."""
    calls: list[int] = []
    real = ImageSource._detect_gray

    def detect(self, gray):
        calls.append(1)
        if len(calls) == at:
            raise CameraError("camera 'test': the detector failed on this frame (test)")
        return real(self, gray)

    monkeypatch.setattr(ImageSource, "_detect_gray", detect)
    return calls


@pytest.mark.parametrize("mode", ["on", "off"])
def test_a_detector_error_on_the_worker_reaches_the_caller(img_log, monkeypatch, mode):
    """The same CameraError, raised by run_replay (not lost in the thread, no hang), and the
    worker joined."""
    _failing_detector(monkeypatch, at=4)
    with pytest.raises(CameraError, match="the detector failed on this frame"):
        run_replay(_config(img_log, mode))
    assert not _workers_alive()


def test_a_detector_error_on_the_worker_is_one_line_and_exit_2(img_log, monkeypatch, tmp_path):
    _failing_detector(monkeypatch, at=3)
    d = img_log
    res = CliRunner().invoke(app, ["replay", str(d / "img.bag"), "--map", str(d / "corridor.yaml"),
                                   "--tags", str(d / "corridor_tags.yaml"), "--mode", "fused",
                                   "--out", str(tmp_path / "run"), "--detect-ahead", "on", "--quiet"])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in res.output, res.output
    assert "the detector failed on this frame" in err[0]
    assert not (tmp_path / "run").exists()
    assert not _workers_alive()


def test_the_replay_stopping_early_joins_the_worker(img_log, monkeypatch):
    """An error of the replay's own (here the second fix applied) while the worker has frames to
    go: raised as it is, the worker stopped and joined, and it never ran more than its bound
    ahead of what the replay took."""
    from tagloc_cli.fusion.policy import UpdatePolicy

    monkeypatch.setattr(da, "AHEAD_FRAMES", 2)
    monkeypatch.setattr(da, "MAX_CHUNK", 2)
    names = _detections_by_thread(monkeypatch)
    applied: list[int] = []
    real_apply = UpdatePolicy.apply

    def apply(self, *a, **k):
        applied.append(1)
        if len(applied) == 2:
            raise ParamError("stopped by the test")
        return real_apply(self, *a, **k)

    monkeypatch.setattr(UpdatePolicy, "apply", apply)
    with pytest.raises(ParamError, match="stopped by the test"):
        run_replay(_config(img_log, "on"))
    assert not _workers_alive()
    monkeypatch.setattr(UpdatePolicy, "apply", real_apply)
    detected_early = names.count("tagloc-detect-ahead")
    names.clear()
    run_replay(_config(img_log, "on"))
    assert 0 < detected_early < names.count("tagloc-detect-ahead") - 4


# ---------------------------------------------------------------------- the worker itself


def test_detect_ahead_hands_results_over_in_order_within_its_bound():
    started: list[int] = []
    lead: list[int] = []
    pipes: list[da.DetectAhead] = []

    def work(x: int) -> int:
        started.append(x)
        if pipes:
            lead.append(len(started) - pipes[0].taken)
        return x * x

    pipe = da.DetectAhead(work, range(40), ahead=3)
    pipes.append(pipe)
    out = []
    for n in (1, 2, 4, 8, 8, 17):
        out += pipe.take(n)
        time.sleep(0.002)
    pipe.close()
    assert out == [x * x for x in range(40)]
    # the results waiting, the one being computed, and one popped but not yet counted
    assert max(lead) <= 3 + 2
    with pytest.raises(ValueError):
        pipe.take(1)


def test_detect_ahead_raises_the_workers_error_at_its_frame_and_stops():
    def work(x: int) -> int:
        if x == 5:
            raise CameraError("frame 5 (test)")
        return x

    pipe = da.DetectAhead(work, range(20), ahead=4)
    assert pipe.take(5) == [0, 1, 2, 3, 4]
    with pytest.raises(CameraError, match="frame 5"):
        pipe.take(1)
    assert not pipe.alive


def test_detect_ahead_closed_early_stops_after_its_current_frame():
    started: list[int] = []

    def work(x: int) -> int:
        started.append(x)
        time.sleep(0.01)
        return x

    pipe = da.DetectAhead(work, range(1000), ahead=2)
    assert pipe.take(1) == [0]
    t0 = time.perf_counter()
    pipe.close()
    assert not pipe.alive and time.perf_counter() - t0 < 0.5
    assert len(started) <= 1 + 2 + 1


def test_an_error_while_taking_stops_the_worker_there(img_log, monkeypatch):
    """An exception in FrameFixes._pull_pipe (here the second chunk's batch) stops and joins the
    worker at once, before the replay's own close (made a no-op here)."""
    monkeypatch.setattr(FrameFixes, "close", lambda self: None)
    calls: list[int] = []
    real_batch = ImageSource.frames_batch

    def frames_batch(self, events, detected=None):
        calls.append(1)
        if len(calls) == 2 and detected is not None:
            raise ParamError("batch failed (test)")
        return real_batch(self, events, detected)

    monkeypatch.setattr(ImageSource, "frames_batch", frames_batch)
    with pytest.raises(ParamError, match="batch failed"):
        run_replay(_config(img_log, "on"))
    assert len(calls) == 2 and not _workers_alive()


def _take_in_thread(pipe: da.DetectAhead, n: int) -> BaseException | None:
    """``pipe.take(n)``'s exception, run on a thread given 5 s (the test fails if it hangs)."""
    raised: list[BaseException] = []

    def run() -> None:
        try:
            pipe.take(n)
        except BaseException as exc:
            raised.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(5.0)
    assert not t.is_alive(), "take hung"
    return raised[0] if raised else None


def test_detect_ahead_take_after_close_or_the_workers_error_raises_instead_of_hanging():
    pipe = da.DetectAhead(lambda x: x, range(50), ahead=2)
    assert pipe.take(1) == [0]
    pipe.close()
    exc = _take_in_thread(pipe, 1)
    assert isinstance(exc, RuntimeError) and "closed" in str(exc)

    def work(x: int) -> int:
        if x == 2:
            raise CameraError("frame 2 (test)")
        return x

    pipe = da.DetectAhead(work, range(10), ahead=4)
    assert pipe.take(2) == [0, 1]
    assert isinstance(_take_in_thread(pipe, 1), CameraError)
    exc = _take_in_thread(pipe, 1)  # 7 events not handed over, and none will come
    assert isinstance(exc, RuntimeError) and "closed" in str(exc)


def test_auto_is_on_with_two_cores_to_use_and_one_to_spare(monkeypatch):
    """Off in a one-core worker and on a machine whose load leaves no core spare; on otherwise."""
    import os

    from tagloc_cli.batch.engines.base import worker_setup

    monkeypatch.setattr(da, "_task_cores", None)
    monkeypatch.setattr(os, "getloadavg", lambda: (0.2, 0.2, 0.2))
    worker_setup(1)
    assert da.task_cores() == 1 and not da.wanted("auto") and da.wanted("on")
    worker_setup(2)
    assert da.wanted("auto") and not da.wanted("off")
    monkeypatch.setattr(os, "getloadavg", lambda: (1.6, 0.5, 0.5))  # 2 cores, 1.6 busy
    assert not da.wanted("auto") and da.wanted("on")
    worker_setup(4)
    assert da.wanted("auto")
    da.set_task_cores(None)
    assert da.task_cores() >= 1


def test_tag_detect_ahead_is_checked():
    assert FusionParams.from_mapping({"tag_detect_ahead": "off"}).tag_detect_ahead == "off"
    assert FusionParams().tag_detect_ahead == "auto"
    # a params file's bare on / off, which YAML reads as booleans
    assert FusionParams.from_mapping({"tag_detect_ahead": True}).tag_detect_ahead == "on"
    assert FusionParams.from_mapping({"tag_detect_ahead": False}).tag_detect_ahead == "off"
    with pytest.raises(ParamError, match=r"tag_detect_ahead: expected one of \['auto', 'on', 'off'\], got 'yes'"):
        FusionParams.from_mapping({"tag_detect_ahead": "yes"})


def test_batch_workers_with_one_core_each_turn_auto_off():
    """A local engine with as many jobs as cores: its workers' replays detect in their own thread
    (auto), the second thread would take the next task's core."""
    from tagloc_cli.batch import LocalEngine, Task, run_tasks
    from tagloc_cli.batch.engines.base import default_jobs

    with LocalEngine(jobs=default_jobs()) as eng:
        out = run_tasks(eng, [Task("auto", da.wanted, "auto"), Task("on", da.wanted, "on")])
    assert out["auto"].ok and out["auto"].value is False
    assert out["on"].ok and out["on"].value is True
