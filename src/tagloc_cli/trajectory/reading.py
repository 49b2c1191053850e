"""What both trajectory file readers (TUM, run CSV) share: the file's text and the stamp order rule.

Every reader **rejects** a stamp that does not increase (equal or smaller than the row before)
with an :class:`~tagloc_cli.errors.EvaluationError` naming the file and both line numbers (see
the package docstring for why it does not sort).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tagloc_cli.errors import EvaluationError
from tagloc_cli.io_utils import check_input_file
from tagloc_cli.trajectory.stamps import format_stamp_s

I64 = NDArray[np.int64]


def check_increasing(path: Path | str, stamps_ns: I64, linenos: Sequence[int]) -> None:
    """Raise naming the first stamp that is not after the one before (``linenos``: each stamp's line)."""
    if stamps_ns.shape[0] < 2:
        return
    bad = np.flatnonzero(np.diff(stamps_ns) <= 0)
    if bad.size:
        i = int(bad[0])
        raise EvaluationError(
            f"{str(path)!r} line {linenos[i + 1]}: stamp {format_stamp_s(int(stamps_ns[i + 1]))} s "
            f"is not after {format_stamp_s(int(stamps_ns[i]))} s on line {linenos[i]}; "
            "expected strictly increasing stamps"
        )


def read_text(path: Path | str) -> str:
    """A trajectory file's text; a missing or unreadable file is an EvaluationError naming it."""
    p = Path(path)
    check_input_file(p, "trajectory file", EvaluationError)
    try:
        return p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise EvaluationError(f"cannot read trajectory file {str(path)!r}: {exc}") from None
