"""A fused replay from images with its frames read ahead (fusion.fusion._preload_images): the
foreseen frames detected and their tags refined in one batch, against each frame read, detected
and refined at its update (the reference). Frames are detected in the replay's thread here
(``tag_detect_ahead: off``); test_fusion_detect_ahead.py tests the worker thread's path."""

from __future__ import annotations

import numpy as np
import pytest

from logbuild import count_read_ahead_batches, sim_corridor_config, spoil_images_ahead
from tagloc_cli.errors import LogError
from tagloc_cli.fusion.fixes import FrameFixes
from tagloc_cli.fusion.source import ImageSource
from tagloc_cli.replay import InitialPose, ReplayConfig, run_replay
from tagloc_cli.sim.run import simulate


@pytest.fixture(scope="module")
def img_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgahead")
    simulate(sim_corridor_config(d, seed=5, duration_s=7.0), d / "img.bag")
    return d


def _count_detections(monkeypatch) -> list[int]:
    """A list that grows by one at each image's detection (ImageSource._detect_gray)."""
    detected: list[int] = []
    real_detect = ImageSource._detect_gray

    def counted_detect(self, gray):
        detected.append(1)
        return real_detect(self, gray)

    monkeypatch.setattr(ImageSource, "_detect_gray", counted_detect)
    return detected


def _run(d, tag_frames: str):
    cfg = ReplayConfig(d / "img.bag", d / "corridor.yaml", mode="fused",
                       tags_path=d / "corridor_tags.yaml", seed=1, initial=InitialPose.parse(None),
                       fusion={"tag_frames": tag_frames, "tag_detect_ahead": "off"})
    return run_replay(cfg)


@pytest.mark.parametrize("tag_frames, forecast, corrupt", [
    ("latest", "log", False), ("latest", "log", True), ("all", "log", True), ("latest", "wrong", False)])
def test_images_read_ahead_replay_exactly_as_images_read_at_their_update(img_log, monkeypatch, tag_frames,
                                                                         forecast, corrupt):
    """The same poses, counters (and their order), warnings and fusion stats; with the log's
    forecast, one batch of the frames the updates use, each detected once, no more than the
    reference detects. A forecast that is wrong (an update 0.1 s after each) misses every frame:
    each is computed when asked for. Corrupt frames: counted as not read, warned once."""
    spoil_images_ahead(monkeypatch, forecast, corrupt)
    built = count_read_ahead_batches(monkeypatch)
    detected = _count_detections(monkeypatch)
    ahead = _run(img_log, tag_frames)
    n_ahead = len(detected)
    frames = ahead.counters.counts["images"]
    if forecast == "wrong":
        assert len(built) > 5
    elif tag_frames == "latest":
        assert len(built) == 1 and sum(built) < frames
    else:  # every frame but those before the first update (read as at their update)
        assert len(built) == 1 and frames - 3 <= sum(built) < frames
    monkeypatch.setattr(FrameFixes, "preload", lambda self, events, forecast=None: None)
    detected.clear()
    built.clear()
    lazy = _run(img_log, tag_frames)
    assert not built
    assert ahead.fusion_stats["fixes"] > 5
    if forecast == "log":
        assert n_ahead == len(detected)
    np.testing.assert_array_equal(ahead.poses(), lazy.poses())
    assert ahead.counters.counts == lazy.counters.counts
    assert list(ahead.counters.counts) == list(lazy.counters.counts)  # the same order too
    assert ahead.counters.warnings == lazy.counters.warnings
    assert ahead.fusion_stats == lazy.fusion_stats
    if corrupt:
        assert any("corrupt" in w for w in ahead.counters.warnings)
        assert ahead.fusion_stats["frames_detected"] < frames


def test_no_images_are_read_ahead_when_the_updates_cannot_be_foreseen(img_log, monkeypatch):
    """``tag_frames latest`` without a forecast would detect frames no update uses: per frame."""
    import tagloc_cli.fusion.ahead as ahead_mod

    monkeypatch.setattr(ahead_mod, "update_forecast", lambda *a: None)
    preloaded: list[int] = []
    monkeypatch.setattr(FrameFixes, "preload",
                        lambda self, events, forecast=None: preloaded.append(len(events)))
    res = _run(img_log, "latest")
    assert not preloaded and res.fusion_stats["fixes"] > 5


def test_frames_before_the_first_update_do_not_waste_the_read_ahead(tmp_path, monkeypatch):
    """``tag_frames all`` on a log whose base frame is not base_link: the frames before the first
    update (when the replay has not bound its base frame yet) are read as at their update, and
    the batch made after it is used: each frame detected once, as by the reference."""
    cfg = sim_corridor_config(tmp_path, seed=6, duration_s=4.0)
    cfg.base_frame = "base_footprint"
    simulate(cfg, tmp_path / "img.bag")
    detected = _count_detections(monkeypatch)
    ahead = _run(tmp_path, "all")
    n_ahead = len(detected)
    monkeypatch.setattr(FrameFixes, "preload", lambda self, events, forecast=None: None)
    detected.clear()
    lazy = _run(tmp_path, "all")
    assert ahead.fusion_stats["fixes"] > 2
    assert n_ahead == len(detected) > 10
    np.testing.assert_array_equal(ahead.poses(), lazy.poses())
    assert ahead.fusion_stats == lazy.fusion_stats


def test_a_corrupt_frame_without_tf_is_counted_as_at_its_update(img_log, monkeypatch):
    """A frame both corrupt and without the camera's TF: the read-ahead counts and warns what the
    frame read at its update does (its decoding first: corrupt, not read; it used to count it
    read and warn only "no TF")."""
    from tagloc_cli.logs.events import ImageEvent
    from tagloc_cli.logs.tf import TfBuffer, TfError

    real_gray, real_lookup = ImageEvent.gray, TfBuffer.lookup

    def gray(self):
        if (self.stamp_ns // 1_000_000) % 3 == 0:
            raise LogError(f"image at {self.stamp_ns}: corrupt (test)")
        return real_gray(self)

    first: list[int] = []

    def lookup(self, target, source, stamp_ns, tolerance_ns=None):
        # the camera's (static) mount not yet known in the log's first 2.5 s of images
        if "camera" in source and stamp_ns is not None:
            first.append(first[0] if first else stamp_ns)
            if stamp_ns - first[0] < 2_500_000_000:
                raise TfError(f"no TF at {stamp_ns} (test)")
        return real_lookup(self, target, source, stamp_ns, tolerance_ns)

    monkeypatch.setattr(ImageEvent, "gray", gray)
    monkeypatch.setattr(TfBuffer, "lookup", lookup)
    built = count_read_ahead_batches(monkeypatch)
    ahead = _run(img_log, "latest")
    assert len(built) == 1
    monkeypatch.setattr(FrameFixes, "preload", lambda self, events, forecast=None: None)
    first.clear()
    lazy = _run(img_log, "latest")
    np.testing.assert_array_equal(ahead.poses(), lazy.poses())
    assert ahead.counters.counts == lazy.counters.counts
    assert list(ahead.counters.counts) == list(lazy.counters.counts)
    assert ahead.counters.warnings == lazy.counters.warnings
    assert ahead.fusion_stats == lazy.fusion_stats
    assert any("corrupt" in w for w in ahead.counters.warnings)
    assert any("no TF" in w for w in ahead.counters.warnings)
