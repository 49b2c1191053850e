"""--force replaces only a tagloc output, and never the current folder.

Before: ``--force`` replaced whatever folder --out named (the README's ``tagloc simulate --sample
office --out sample_logs --force`` deleted every other sample; ``replay ... --out myproject
--force`` deleted the project), and ``--out . --force`` was an internal error (exit 1).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.errors import OutputError
from tagloc_cli.io_utils import atomic_path, check_replaceable, foreign_content


@pytest.fixture(scope="module")
def D(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2 s corridor log, its maps and a run of it."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps

    d = tmp_path_factory.mktemp("inputs")
    write_world_maps("corridor", d)
    cfg = SimConfig(world="corridor", seed=2, format="ros1", duration_s=2.0)
    cfg.camera.rate_hz = 1.0
    simulate(cfg, d / "log.bag")
    code, _, err = invoke(["replay", d / "log.bag", "--map", d / "corridor.yaml", "--out",
                           d / "run", "--quiet", "--max-particles", "200", "--min-particles", "100"])
    assert code == 0, err
    return d


def invoke(args: list[object]) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, res.stdout, res.stderr


def project(root: Path, name: str = "myproject") -> Path:
    """A user's folder that is no tagloc output."""
    p = root / name
    (p / "src").mkdir(parents=True)
    (p / "src" / "code.py").write_text("print('keep me')\n")
    return p


def one_line(code: int, stderr: str) -> str:
    assert code == 2, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tagloc: error: "), stderr
    return lines[0]


# every command with --force, its output a folder (F) or a file
COMMANDS = {
    "replay": (["replay", "{D}/log.bag", "--map", "{D}/corridor.yaml", "--out", "{OUT}", "-q"], "F"),
    "evaluate": (["evaluate", "{D}/run", "--out", "{OUT}"], "F"),
    "experiment": (["experiment", "--sample-logs", "{D}", "--maps", "{D}", "--out", "{OUT}"], "F"),
    "experiment-sweep": (["experiment", "--sweep", "tag_map_m=0,0.1", "--sample-logs", "{D}",
                          "--maps", "{D}", "--out", "{OUT}"], "F"),
    "tune": (["tune", "{D}/corridor.yaml", "--space", "{D}/corridor.yaml", "--out", "{OUT}"], "F"),
    "simulate-rosbag2": (["simulate", "corridor", "--out", "{OUT}", "--duration", "1"], "F"),
    "simulate-file": (["simulate", "corridor", "--out", "{OUT}"], "file"),
    "tag-survey": (["tag-survey", "{D}/log.bag", "--out", "{OUT}"], "file"),
    "calibrate": (["calibrate-odometry", "{D}/log.bag", "--out", "{OUT}", "-q"], "file"),
    "plan-tags": (["plan-tags", "{D}/corridor.yaml", "--route", "{D}/run", "--out", "{OUT}"], "file"),
}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_force_never_replaces_a_users_folder(D: Path, tmp_path: Path, name: str) -> None:
    args, kind = COMMANDS[name]
    out = project(tmp_path, "myproject.bag" if name == "simulate-file" else "myproject")
    code, _, err = invoke([a.replace("{D}", str(D)).replace("{OUT}", str(out)) for a in args]
                          + ["--force"])
    line = one_line(code, err)
    assert f"'{out}'" in line
    if kind == "F":
        assert "holds 1 file(s) that are not a tagloc output's, e.g. 'src/code.py'" in line
        assert "choose another --out" in line
    else:
        assert "is a folder; expected a" in line and "file name" in line
    assert (out / "src" / "code.py").read_text() == "print('keep me')\n"


@pytest.mark.parametrize("out", [".", ".."])
@pytest.mark.parametrize("command", ["replay", "evaluate", "simulate-rosbag2", "tune"])
def test_the_current_folder_or_above_is_refused(D: Path, tmp_path: Path, out: str, command: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    # before: "internal error: FileExistsError ... '..cq3146ea.tmp'", exit 1
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    args, _ = COMMANDS[command]
    code, _, err = invoke([a.replace("{D}", str(D)).replace("{OUT}", out) for a in args]
                          + ["--force"])
    rel = "is the current folder" if out == "." else "holds the current folder"
    assert f"'{out}' {rel}; expected a new folder's name" in one_line(code, err)
    assert work.is_dir()


def test_force_replaces_a_run_and_a_report(D: Path, tmp_path: Path) -> None:
    run, rep, empty = tmp_path / "run", tmp_path / "rep", tmp_path / "empty"
    empty.mkdir()

    def replay(out: Path, *extra: str) -> None:
        code, _, err = invoke(["replay", D / "log.bag", "--map", D / "corridor.yaml", "--out", out,
                               "-q", "--max-particles", "200", "--min-particles", "100", *extra])
        assert code == 0, err

    for extra in ([], ["--force"]):
        replay(run, *extra)
        code, _, err = invoke(["evaluate", run, "--out", rep, *extra])
        assert code == 0, err
    assert (run / "run.json").is_file() and (rep / "report.md").is_file()
    replay(empty, "--force")
    assert (empty / "run.json").is_file()


def test_simulate_force_replaces_its_own_rosbag2_folder_only(tmp_path: Path) -> None:
    out = tmp_path / "bag"
    quick = ["--duration", "1", "--camera-rate", "0"]
    for extra in ([], ["--force"]):
        code, _, err = invoke(["simulate", "corridor", "--out", out, *quick, *extra])
        assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["bag.mcap", "metadata.yaml"]
    (out / "notes.txt").write_text("mine")
    code, _, err = invoke(["simulate", "corridor", "--out", out, *quick, "--force"])
    assert ("is a rosbag2 folder that also holds 1 other file(s), e.g. 'notes.txt'"
            in one_line(code, err))
    assert (out / "notes.txt").read_text() == "mine"


def test_the_readme_sample_pattern_keeps_the_other_samples(tmp_path: Path) -> None:
    # README: tagloc simulate --sample corridor_low --out sample_logs --force   # one file
    # before: with office, sample_logs/ was replaced by office's rosbag2 folder (the other samples
    # deleted); with corridor_low: "--format ros1 writes a .bag file" though no --format was given
    logs = tmp_path / "sample_logs"
    (logs / "office").mkdir(parents=True)
    (logs / "corridor_high.bag").write_bytes(b"other sample")
    quick = ["--duration", "1", "--camera-rate", "0", "--force"]
    for sample, name in (("office", "office"), ("corridor_low", "corridor_low.bag")):
        code, stdout, err = invoke(["simulate", "--sample", sample, "--out", logs, *quick])
        assert code == 0, err
        assert stdout.startswith(f"{logs / name}: ")
    assert (logs / "corridor_high.bag").read_bytes() == b"other sample"
    assert (logs / "corridor_low.bag").read_bytes().startswith(b"#ROSBAG V2.0")
    assert (logs / "office" / "metadata.yaml").is_file()
    # the log itself: its own name, a log suffix, or a path with --format
    code, _, err = invoke(["simulate", "--sample", "corridor_low", "--out", tmp_path / "c.bag",
                           *quick])
    assert code == 0 and (tmp_path / "c.bag").is_file(), err
    code, _, err = invoke(["simulate", "--sample", "corridor_low", "--out", tmp_path / "c2",
                           "--format", "ros2-sqlite3", *quick])
    assert code == 0 and (tmp_path / "c2" / "metadata.yaml").is_file(), err


def test_a_sample_of_another_kind_names_no_option_not_given(tmp_path: Path) -> None:
    code, _, err = invoke(["simulate", "--sample", "corridor_low", "--out", tmp_path / "c.mcap"])
    line = one_line(code, err)
    assert "--format" not in line
    assert "sample corridor_low is a .bag file ('corridor_low.bag', ros1)" in line


def _touch(folder: Path, *names: str) -> Path:
    for n in names:
        (folder / n).parent.mkdir(parents=True, exist_ok=True)
        (folder / n).write_text("x")
    return folder


@pytest.mark.parametrize("names", [
    (), ("run.json", "trajectory.tum", "notes.txt"), ("metrics.json", "report.md"),
    ("experiment.json", "table1.md", "runs/a/run.json"), ("sweep.json", "sweep.md"),
    ("summary.json", "trials.csv", "best_params.yaml"), ("batch.json", "results.csv"),
])
def test_tagloc_outputs_are_recognised(tmp_path: Path, names: tuple[str, ...]) -> None:
    assert foreign_content(_touch(tmp_path / "o", *names) if names else _mk(tmp_path / "o")) is None


def test_one_generic_name_alone_is_no_tagloc_output(tmp_path: Path) -> None:
    for name in ("run.json", "metrics.json", "summary.json", "experiment.json"):
        assert foreign_content(_touch(tmp_path / name.split(".")[0], name)) == (
            f"holds 1 file(s) that are not a tagloc output's, e.g. {name!r}")
    case = _mk(tmp_path / "case")  # a failed batch case: its record alone
    (case / "metrics.json").write_text('{"tagloc_version": "1", "case": "a", "key": "k"}')
    assert foreign_content(case) is None


def _mk(p: Path) -> Path:
    p.mkdir()
    return p


def test_a_rosbag2_folder_is_replaceable_only_with_just_its_files(tmp_path: Path) -> None:
    bag = _touch(tmp_path / "bag", "bag_0.mcap")
    meta = "rosbag2_bagfile_information:\n  relative_file_paths:\n  - bag_0.mcap\n"
    (bag / "metadata.yaml").write_text(meta + "  ros_distro: rosbags\n")
    assert foreign_content(bag) is None
    _touch(bag, "bag_1.mcap")
    assert foreign_content(bag) == ("is a rosbag2 folder that also holds 1 other file(s), e.g. "
                                    "'bag_1.mcap'")
    ros_pkg = _touch(tmp_path / "pkg", "metadata.yaml", "package.xml")  # not a bag's metadata
    assert foreign_content(ros_pkg) == ("holds 2 file(s) that are not a tagloc output's, e.g. "
                                        "'metadata.yaml'")
    with pytest.raises(OutputError, match="choose another --out"):
        check_replaceable(ros_pkg)
    robot = _touch(tmp_path / "robot", "bag_0.mcap")  # a recording: never replaced
    (robot / "metadata.yaml").write_text(meta + "  ros_distro: humble\n")
    assert foreign_content(robot) == ("is a rosbag2 recording (ros_distro 'humble'), not a log "
                                      "tagloc simulated")


def test_atomic_path_is_the_last_guard(tmp_path: Path) -> None:
    proj = project(tmp_path)
    with pytest.raises(OutputError, match="is a folder; expected a file name"), \
            atomic_path(proj) as tmp:
        tmp.write_text("x")
    with pytest.raises(OutputError, match="not a tagloc output's"), \
            atomic_path(proj, directory=True) as tmp:
        tmp.mkdir()
    assert (proj / "src" / "code.py").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["myproject"]  # no temporary left


def test_simulate_library_force_keeps_a_users_folder(tmp_path: Path) -> None:
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate

    proj = project(tmp_path)
    with pytest.raises(OutputError, match=r"'src/code\.py'"):
        simulate(SimConfig(world="corridor", format="ros2-mcap", duration_s=1.0), proj, force=True)
    assert (proj / "src" / "code.py").is_file()


@pytest.mark.parametrize(("name", "text"), [
    ("metadata.yaml", "rosbag2_bagfile_information:\n  starting_time: 2024-13-01\n"
                      "  relative_file_paths: [a.mcap]\n"),  # PyYAML: ValueError, no YAMLError
    ("metadata.yaml", "[" * 5000 + "]" * 5000),  # nesting deeper than the recursion limit
    ("metrics.json", "[" * 200_000 + "]" * 200_000),  # json: RecursionError, no ValueError
])
def test_a_marker_file_that_does_not_parse_is_no_tagloc_output(tmp_path: Path, name: str,
                                                               text: str) -> None:
    # before: "internal error: ValueError: month must be in 1..12", exit 1
    out = _mk(tmp_path / "o")
    (out / name).write_text(text)
    code, _, err = invoke(["simulate", "corridor", "--out", out, "--duration", "1", "--force"])
    assert (f"'{out}' holds 1 file(s) that are not a tagloc output's, e.g. {name!r}"
            in one_line(code, err))
    assert (out / name).read_text() == text


FILE_OUTPUTS = ["simulate-file", "tag-survey", "calibrate", "plan-tags"]


@pytest.mark.parametrize("name", FILE_OUTPUTS)
def test_a_file_output_over_a_folder_is_refused_as_a_folder_first(
        D: Path, tmp_path: Path, name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # before: without --force "exists; pass --force to overwrite it", then with --force "is a
    # folder; expected a file name"; --out . "expected a new folder's name"; a symlink to a
    # folder was replaced by the file (simulate, plan-tags)
    args, _ = COMMANDS[name]
    real = project(tmp_path, "myproject.bag" if name == "simulate-file" else "myproject")
    link = tmp_path / ("link.bag" if name == "simulate-file" else "link")
    link.symlink_to(real, target_is_directory=True)
    work = tmp_path / "work.bag"  # for simulate: a name of a file log, the current folder
    work.mkdir()
    monkeypatch.chdir(work)
    outs = [(real, []), (link, ["--force"])]
    # simulate --out . names a rosbag2 folder (no suffix); plan-tags derived its side files'
    # names from --out before any check (--out . was an internal error, exit 1)
    if name != "simulate-file":
        outs.append((Path("."), ["--force"]))
    for out, extra in outs:
        line = one_line(*invoke([a.replace("{D}", str(D)).replace("{OUT}", str(out))
                                 for a in args] + ["--duration", "1"] * (name == "simulate-file")
                                + extra)[::2])
        assert f"'{out}' is a folder; expected a file name" in line, (out, line)
    assert link.is_symlink() and (real / "src" / "code.py").is_file()
    assert list(work.iterdir()) == []


def test_sample_out_a_file_that_names_no_log_is_refused(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for sample, expected in (
            ("all", f"--sample all: --out '{notes}' is a file; expected a folder (created if "
                    "missing)"),
            ("corridor_low", f"--sample: --out '{notes}' is a file; expected a folder to write "
                             "'corridor_low.bag' into, or a log name")):
        assert one_line(*invoke(["simulate", "--sample", sample, "--out", notes,
                                 "--force"])[::2]) == f"tagloc: error: {expected}"
    assert notes.read_text() == "mine"
