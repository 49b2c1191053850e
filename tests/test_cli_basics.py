import subprocess
import sys

from tagloc_cli import __version__


def test_version_via_module():
    res = subprocess.run(
        [sys.executable, "-m", "tagloc_cli", "--version"], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"tagloc {__version__}"


# ------------------------------------------------------------------ start-up (issue 15)

HEAVY = ("numpy", "cv2", "matplotlib", "rosbags", "mcap", "scipy", "yaml", "pupil_apriltags",
         "optuna", "ray")


def _modules_after(code: str, *argv: str) -> tuple[subprocess.CompletedProcess[str], set[str]]:
    """Run ``code`` in a fresh interpreter (``sys.argv`` = argv); the top-level modules that
    were imported by its end, as printed at exit on the last stderr line."""
    prog = ("import atexit, sys\n"
            "atexit.register(lambda: print(' '.join(sorted({m.split('.')[0] for m in "
            "sys.modules})), file=sys.stderr))\n"
            f"sys.argv = {['tagloc', *argv]!r}\n" + code)
    res = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True,
                         check=False)
    lines = res.stderr.splitlines()
    return res, set(lines[-1].split()) if lines else set()


def test_importing_the_app_imports_nothing_heavy():
    res, mods = _modules_after("import tagloc_cli.cli.app")
    assert res.returncode == 0, res.stderr
    assert "typer" in mods and not mods & set(HEAVY), sorted(mods & set(HEAVY))


def test_root_help_lists_every_command_without_heavy_imports():
    from tagloc_cli.cli.commands import COMMANDS

    res, mods = _modules_after("from tagloc_cli.cli.app import main\nmain()", "--help")
    assert res.returncode == 0, res.stderr
    listed = [line.split()[1] for line in res.stdout.splitlines()
              if len(line.split()) > 1 and line.split()[1] in COMMANDS]
    assert listed == list(COMMANDS) and len(listed) == 11
    assert not mods & set(HEAVY), sorted(mods & set(HEAVY))


def test_detect_on_an_image_imports_no_log_or_plot_library(tmp_path):
    import cv2
    import numpy as np

    img = tmp_path / "grey.png"
    cv2.imwrite(str(img), np.full((48, 64), 128, np.uint8))
    res, mods = _modules_after("from tagloc_cli.cli.app import main\nmain()",
                               "detect", str(img), "--json")
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith('[{"image": ')
    assert not mods & {"matplotlib", "rosbags", "mcap", "scipy", "optuna", "ray"}, mods


def test_a_command_is_built_with_all_its_options():
    import typer
    from typer.main import get_command
    from typer.testing import CliRunner

    from tagloc_cli.cli.app import app
    from tagloc_cli.cli.commands import register_all

    # the lazy root builds replay with the options generated from the parameter tables
    res = CliRunner().invoke(app, ["replay", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "--z-hit" in res.stdout and "--tag-update" in res.stdout
    # and register_all registers complete commands on any app
    other = typer.Typer()
    register_all(other)
    group = get_command(other)
    replay = group.commands["replay"]  # type: ignore[attr-defined]
    names = {o for p in replay.params for o in p.opts}
    assert {"--z-hit", "--z_hit", "--tag-update", "--map"} <= names


def test_survey_default_poses_name_is_the_survey_s():
    from tagloc_cli.cli.survey_cmd import GROUND_TRUTH as CLI_GROUND_TRUTH
    from tagloc_cli.tags.survey.poses import GROUND_TRUTH

    assert CLI_GROUND_TRUTH == GROUND_TRUTH


def test_replay_without_mcap_out_imports_no_mcap_writer(tmp_path):
    """The run.mcap writer (mcap, its compressors) is imported only by a replay that writes run.mcap."""
    import numpy as np

    from logbuild import write_log
    from tagloc_cli.maps import OccupancyMap, save_map

    log = write_log(tmp_path / "log.bag", "ros1")
    grid = np.zeros((120, 120), np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 100
    save_map(OccupancyMap(grid, 0.05, np.array([-3.0, -3.0, 0.0])), tmp_path / "room.yaml")
    args = ["replay", str(log), "--map", str(tmp_path / "room.yaml"), "--initial-pose", "0,0,0", "-q"]
    code = "from tagloc_cli.cli.app import main\nmain()"
    res, mods = _modules_after(code, *args, "--out", str(tmp_path / "plain"))
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "plain" / "run.json").is_file() and "rosbags" in mods
    assert "mcap" not in mods, sorted(mods)
    res, mods = _modules_after(code, *args, "--out", str(tmp_path / "with"), "--mcap-out")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "with" / "run.mcap").is_file() and "mcap" in mods
