import subprocess
import sys

from tagloc_cli import __version__


def test_version_via_module():
    res = subprocess.run(
        [sys.executable, "-m", "tagloc_cli", "--version"], capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"tagloc {__version__}"
