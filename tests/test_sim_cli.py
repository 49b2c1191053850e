"""``tagloc simulate`` on the command line: success paths and every kind of bad input."""

from __future__ import annotations

import errno
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.logs import open_log
from tagloc_cli.logs.writer import LogWriter
from tagloc_cli.maps import load_map
from tagloc_cli.sim.worlds import get_world
from tagloc_cli.tagmap import load_tagmap


def run(*args: object) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, ["simulate", *map(str, args)])
    return res.exit_code, res.stdout, res.stderr


QUICK = ("--duration", "3", "--camera-rate", "1")


def one_error_line(code: int, stderr: str) -> str:
    assert code == 2, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tagloc: error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


def test_simulate_writes_a_log_and_the_maps(tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    out = tmp_path / "run.mcap"
    code, stdout, stderr = run("office", "--out", out, *QUICK, "--seed", 5, "--laser-range", 8,
                               "--set", "laser.fov_deg=360", "--set", "laser.step_deg=1",
                               "--write-maps", maps)
    assert code == 0, stderr
    assert "mcap, world office, 3.0 s of log" in stdout and "/scan 31" in stdout
    with open_log(out) as log:
        assert log.format == "mcap"
        scan = next(iter(log.events(["scan"])))
        assert scan.range_max_m == pytest.approx(8.0) and scan.ranges_m.size == 360
    m = load_map(maps / "office.yaml")
    assert (m.grid == get_world("office").occupancy_map().grid).all()
    tm = load_tagmap(maps / "office_tags.yaml")
    assert tm.ids() == [0, 1, 2, 3, 4, 5]
    # --write-maps refuses to overwrite without --force, and works with it
    code, _, stderr = run("office", "--write-maps", maps)
    assert "exists; pass --force" in one_error_line(code, stderr)
    code, stdout, stderr = run("office", "--write-maps", maps, "--force")
    assert code == 0 and "office_tags.yaml" in stdout, stderr


def test_config_file_and_format_option(tmp_path: Path) -> None:
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("laser:\n  rate_hz: 5\ncamera:\n  rate_hz: 0\n", encoding="utf-8")
    out = tmp_path / "folder"
    code, stdout, stderr = run("corridor", "--out", out, "--duration", "2", "--config", cfg,
                               "--format", "ros2-sqlite3")
    assert code == 0, stderr
    assert "ros2-sqlite3" in stdout and "/scan 11" in stdout and "image" not in stdout
    assert (out / "metadata.yaml").is_file() and (out / "folder.db3").is_file()


def test_list() -> None:
    code, stdout, _ = run("--list")
    assert code == 0
    for word in ("world corridor", "world office", "world symmetric", "sample corridor_low",
                 "sample symmetric_kidnap"):
        assert word in stdout


@pytest.mark.parametrize(
    "args, pattern",
    [
        (("atlantis", "--out", "{tmp}/x.bag"),
         "unknown world 'atlantis'; known worlds: ['corridor', 'office', 'symmetric']"),
        (("corridor", "--out", "{tmp}/x.bag", "--laser-range", "-5"),
         "--laser-range must be > 0, got -5"),
        (("corridor", "--out", "{tmp}/x.bag", "--camera-rate", "-1"),
         "--camera-rate must be >= 0, got -1"),
        (("corridor", "--out", "{tmp}/x.bag", "--laser-rate", "0"),
         "--laser-rate must be > 0, got 0"),
        (("corridor", "--out", "{tmp}/x.bag", "--odom-rate", "-30"),
         "--odom-rate must be > 0, got -30"),
        (("corridor", "--out", "{tmp}/x.bag", "--set", "laser.range_min_m=-1"),
         "laser.range_min_m must be >= 0, got -1.0"),
        (("corridor", "--out", "{tmp}/x.bag", "--set", "camera.fov=3"),
         "unknown setting 'camera.fov'"),
        (("corridor", "--out", "{tmp}/x.bag", "--kidnap", "10"),
         "world 'corridor' has no kidnap target"),
        (("symmetric", "--out", "{tmp}/x.bag", "--kidnap", "500", "--duration", "20"),
         "--kidnap 500.0 s is not before the end of the run (20.0 s)"),
        (("corridor", "--out", "{tmp}/x.bag", "--format", "hdf5"),
         "format must be one of"),
        (("corridor", "--out", "{tmp}/x.txt"), "suffix '.txt' names no log format"),
        (("corridor", "--out", "{tmp}/x.bag", "--format", "ros2-mcap"),
         "--format ros2-mcap writes a rosbag2 folder, not a .bag file"),
        (("corridor",), "missing --out PATH"),
        (("--out", "{tmp}/x.bag"), "missing WORLD; known worlds"),
        (("--sample", "nope", "--out", "{tmp}/x.bag"), "unknown sample 'nope'; known samples"),
        (("corridor", "--out", "{tmp}/x.bag", "--distortion", "1,2"),
         "--distortion must be 5 numbers"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, args: tuple[str, ...],
                                          pattern: str) -> None:
    code, _, stderr = run(*(a.replace("{tmp}", str(tmp_path)) for a in args))
    assert pattern.replace("{tmp}", str(tmp_path)) in one_error_line(code, stderr)
    assert not (tmp_path / "x.bag").exists()


def test_existing_output_refused_unless_force(tmp_path: Path) -> None:
    out = tmp_path / "x.bag"
    out.write_bytes(b"keep me")
    code, _, stderr = run("corridor", "--out", out, *QUICK)
    assert f"output '{out}' exists; pass --force to overwrite it" in one_error_line(code, stderr)
    assert out.read_bytes() == b"keep me"
    code, _, stderr = run("corridor", "--out", out, *QUICK, "--force")
    assert code == 0, stderr
    assert out.read_bytes().startswith(b"#ROSBAG V2.0")


@pytest.mark.parametrize("fmt, name", [("ros1", "x.bag"), ("ros2-mcap", "x"), ("mcap", "x.mcap")])
def test_failed_write_leaves_nothing_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            fmt: str, name: str) -> None:
    calls = {"n": 0}
    real_write = LogWriter.write

    def failing_write(self: LogWriter, topic: str, stamp_ns: int, msg: object) -> None:
        calls["n"] += 1
        if calls["n"] > 200:  # well into the run: the log is half-written
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(self, topic, stamp_ns, msg)

    monkeypatch.setattr(LogWriter, "write", failing_write)
    out = tmp_path / name
    code, _, stderr = run("corridor", "--out", out, *QUICK, "--format", fmt)
    line = one_error_line(code, stderr)
    assert f"cannot write log '{out}': No space left on device" in line
    assert calls["n"] > 200
    assert list(tmp_path.iterdir()) == []  # no log, no temporary leftovers


def test_unwritable_folder_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tagloc_cli.io_utils as io_utils

    def no_permission(*_a: object, **_k: object) -> str:
        raise PermissionError(errno.EACCES, "Permission denied")

    # Root ignores chmod, so the refusal is simulated where the temporary output is made.
    monkeypatch.setattr(io_utils.tempfile, "mkdtemp", no_permission)
    code, _, stderr = run("corridor", "--out", tmp_path / "x.bag", *QUICK)
    assert "cannot write log" in one_error_line(code, stderr)
    assert "Permission denied" in stderr
    assert list(tmp_path.iterdir()) == []
