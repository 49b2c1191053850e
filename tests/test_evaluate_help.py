"""evaluate's help says what its code does (the user reads --help, not the source)."""

from __future__ import annotations

import re

from typer.testing import CliRunner

from tagloc_cli.cli.app import app
from tagloc_cli.evaluation.onboard import FRAME_HINT_M


def test_reference_align_help_matches_the_default_it_takes() -> None:
    # before: "(default: --align's; se2 when its map frame is not the run's map's)", though
    # evaluate_runs always takes --align's value and only warns (test_onboard_reference's
    # test_reference_align_fits_a_localizer_in_another_map_frame)
    res = CliRunner().invoke(app, ["evaluate", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    text = re.sub(r"[\s│]+", " ", res.stdout)
    start = text.index("--reference-align")
    help_text = text[start:text.index("--base-frame", start)]
    assert "(default: --align's)" in help_text
    assert f"more than {FRAME_HINT_M:g} m off (median) is warned about" in help_text
    assert "se2 when" not in help_text
