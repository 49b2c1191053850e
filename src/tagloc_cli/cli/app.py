"""The ``tagloc`` typer application."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from tagloc_cli import __version__

app = typer.Typer(
    name="tagloc",
    help="Offline Monte Carlo Localization with AprilTag fusion for recorded ROS logs.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tagloc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """tagloc: replay robot logs through AMCL, with or without AprilTag fusion."""


def _register() -> None:
    # Each command lives in its own module and registers itself on the app.
    from tagloc_cli.cli import commands

    commands.register_all(app)


_register()


def main() -> None:
    """Console-script entry point: unexpected failures exit 1 with one line (no traceback)."""
    try:
        app()
    except SystemExit:
        raise
    except KeyboardInterrupt:
        sys.stderr.write("tagloc: interrupted\n")
        sys.exit(130)
    except Exception as exc:  # an internal failure, not a user error
        if "--debug" in sys.argv or __import__("os").environ.get("TAGLOC_DEBUG"):
            raise
        sys.stderr.write(
            f"tagloc: internal error: {type(exc).__name__}: {exc} "
            "(set TAGLOC_DEBUG=1 for a traceback)\n"
        )
        sys.exit(1)
