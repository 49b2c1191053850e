"""Helpers shared by the command modules: error reporting, output paths, progress."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from tagloc_cli.errors import OutputError, TaglocError

# Data goes to stdout, diagnostics (progress, warnings, errors) to stderr.
out = Console()
err = Console(stderr=True)


def print_table(table: Any) -> None:
    """A rich table on stdout; written to a file or a pipe it keeps its natural width (never
    cut to 80 columns: a CI log or ``> file`` has no terminal width to fit)."""
    if out.is_terminal:
        out.print(table)
        return
    from rich.measure import Measurement

    width = Measurement.get(out, out.options.update_width(10_000), table).maximum
    Console(file=out.file, width=max(width, 1), color_system=None).print(table)


def progress_lines() -> bool:
    """Progress as one plain line per finished step: stderr is not a terminal (a CI log, a
    redirect), where a live bar shows nothing until it ends."""
    return not err.is_terminal


def print_error(message: str) -> None:
    """One line on stderr, no markup interpretation of user-supplied text."""
    sys.stderr.write(f"tagloc: error: {message}\n")
    sys.stderr.flush()


def print_warning(message: str) -> None:
    sys.stderr.write(f"tagloc: warning: {message}\n")
    sys.stderr.flush()


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`TaglocError` into one stderr line and exit code 2."""
    try:
        yield
    except TaglocError as exc:
        print_error(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        raise typer.Exit(code=2) from None


def check_output_path(path: Path, force: bool, what: str = "output", *, folder: bool = False,
                      inputs: Sequence[Path | str | None] = ()) -> None:
    """Refuse to overwrite an existing output unless ``--force``; refuse an unwritable one
    before any work (missing parent folders are created when the output is written).

    ``folder``: the output is a folder, and ``--force`` replaces a folder, never a file (with
    ``--out`` slipped onto the input log, ``replay LOG --out LOG --force`` would delete it).
    ``inputs``: the command's input paths, none of which the output may be or hold.
    ``--force`` replaces an existing folder only when it is a tagloc output (a run, a report, a
    rosbag2 folder of only its bag's files, an empty one...; io_utils.check_replaceable), and
    an output file never replaces a folder: ``--out myproject --force`` deleted the project.
    """
    from tagloc_cli.io_utils import check_replace, check_writable, holds

    # An output that is (or holds) one of the command's inputs: writing it, --force or not, would
    # delete the input (evaluate RUN --out RUN --force replaced the run with its report).
    for inp in inputs:
        if inp is not None and str(inp) and (rel := holds(path, inp)) is not None:
            raise OutputError(f"{what} {str(path)!r} {rel} the input {str(inp)!r}; expected an "
                              "output apart from the inputs")
    # --force or not, no output replaces a folder by a file or a file by a folder, nor a folder
    # that is no tagloc output; the wrong kind is said first ("exists; pass --force" would only
    # lead to that refusal)
    check_replace(path, directory=folder, what=what, force=force)
    check_writable(path)
