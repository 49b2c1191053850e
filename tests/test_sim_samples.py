"""The shipped sample logs and maps: readable by tagloc, and regenerated exactly by the table."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from tagloc_cli.logs import open_log
from tagloc_cli.sim.run import simulate, write_world_maps
from tagloc_cli.sim.samples import SAMPLES, regenerate
from tagloc_cli.sim.worlds import WORLDS

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DIR = REPO / "sample_logs"
MAP_DIR = REPO / "maps"
ALL_ROLES = {"scan", "odom", "image", "camera_info", "tf", "tf_static", "ground_truth"}


def messages(path: Path, until_ns: int) -> list[tuple[str, int, bytes]]:
    """(topic, record time, serialized bytes) of every message recorded up to ``until_ns``."""
    out = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        for conn, t, raw in r.messages():
            if t <= until_ns:
                out.append((conn.topic, t, bytes(raw)))
    return sorted(out)


@pytest.mark.parametrize("name", list(SAMPLES))
def test_sample_log_reads_back_with_every_role(name: str) -> None:
    path = SAMPLE_DIR / SAMPLES[name].file_name
    assert path.exists(), f"regenerate with: tagloc simulate --sample {name} --out {path}"
    with open_log(path) as log:
        assert set(log.roles) >= ALL_ROLES, log.roles
        assert log.format == SAMPLES[name].config().format


def test_sample_folder_fits_the_budget_and_mixes_formats() -> None:
    total = sum(p.stat().st_size for p in SAMPLE_DIR.rglob("*") if p.is_file())
    assert total <= 30_000_000
    assert len({s.config().format for s in SAMPLES.values()}) >= 3


@pytest.mark.parametrize("name", list(SAMPLES))
def test_sample_regenerates_the_same_messages(tmp_path: Path, name: str) -> None:
    """A shortened regeneration equals the shipped log's first seconds, message for message."""
    sample = SAMPLES[name]
    cfg = sample.config()
    # The first 3 s are identical whatever the duration (every sensor draws a fixed amount of
    # randomness per message); a kidnapping later than that changes nothing before it.
    cfg = dataclasses.replace(cfg, duration_s=3.0, kidnap_s=None)
    short = tmp_path / sample.file_name
    simulate(cfg, short)
    until = round((cfg.start_time_s + 3.0) * 1e9)
    fresh = messages(short, until)
    shipped = messages(SAMPLE_DIR / sample.file_name, until)
    assert len(fresh) > 200
    assert fresh == shipped


def test_full_corridor_low_regenerates_byte_for_byte(tmp_path: Path) -> None:
    res = regenerate("corridor_low", tmp_path)
    shipped = SAMPLE_DIR / SAMPLES["corridor_low"].file_name
    assert res.out_path.read_bytes() == shipped.read_bytes()


@pytest.mark.parametrize("world", sorted(WORLDS))
def test_shipped_maps_are_the_worlds(tmp_path: Path, world: str) -> None:
    written = write_world_maps(world, tmp_path)
    for p in written:
        assert p.read_bytes() == (MAP_DIR / p.name).read_bytes(), p.name
