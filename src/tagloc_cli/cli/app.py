"""The ``tagloc`` typer application."""

from __future__ import annotations

import inspect
import os
import sys
from collections.abc import Sequence
from typing import Annotated, Any

import typer
import typer.main
from typer._click import exceptions as click  # typer's own copy of click: its exceptions
from typer.core import TyperCommand, TyperGroup

from tagloc_cli import __version__
from tagloc_cli.cli.commands import COMMANDS, complete_options, register_module


def _quiet_opencv() -> None:
    """OpenCV logs its own "[ERROR:0@...] imread_" line before tagloc's: silence it, so an
    unreadable image is one line. The variable is read when cv2 is first imported."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:  # already imported (a library user, a test session)
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


_quiet_opencv()


# typer's long wording for a value of the wrong type -> what a user reads at a glance
_EXPECTED = (("Input should be a valid integer", "expected an integer"),
             ("Input should be a valid number", "expected a number"),
             ("Input should be a valid boolean", "expected true or false"))


def usage_error_line(exc: click.UsageError) -> str:
    """One line for a usage error: the option, what was wrong, where the help is."""
    if isinstance(exc, click.BadParameter) and not isinstance(exc, click.MissingParameter):
        hint = exc.param_hint if isinstance(exc.param_hint, str) else None
        if hint is None and exc.param is not None:
            opts = getattr(exc.param, "opts", None) or [exc.param.name or "?"]
            hint = opts[0]  # the option's main spelling (--max-particles, not --max_particles)
        msg = exc.message.rstrip(".")
        for typer_says, expected in _EXPECTED:
            if msg.startswith(typer_says):
                msg = expected
        if msg.startswith("Input should be "):  # "... greater than or equal to 0"
            msg = "expected " + msg[len("Input should be "):]
        msg = f"{hint.strip(chr(39))}: {msg}" if hint else msg
    else:
        msg = exc.format_message().rstrip(".")
    msg = " ".join(msg.split())  # click's messages may span lines
    path = exc.ctx.command_path if exc.ctx is not None else "tagloc"
    return f"tagloc: error: {msg} (see '{path} --help')"


# The commands are registered here, one module at a time when first needed, not on ``app``:
# typer would build every command (every option of replay's parameter table) for any call.
_commands = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
_registered: set[str] = set()
_built: dict[tuple[str, bool], click.Command] = {}


def _command(name: str, help_line_only: bool) -> click.Command | None:
    """The command ``name``: the whole command, or for the root's help a command that has only
    its help (its module imported, its options not built)."""
    key = (name, help_line_only)
    if key in _built:
        return _built[key]
    module = COMMANDS.get(name)
    if module is None:
        return None
    if module not in _registered:
        _registered.add(module)
        register_module(_commands, module)
    info = next(i for i in _commands.registered_commands if i.name == name)
    if help_line_only:
        assert info.callback is not None
        text = info.help
        cmd: click.Command = TyperCommand(
            name=name, help=inspect.getdoc(info.callback) if text is None else inspect.cleandoc(text),
            short_help=info.short_help, hidden=info.hidden, deprecated=info.deprecated,
            rich_markup_mode=app.rich_markup_mode, rich_help_panel=info.rich_help_panel)
    else:
        complete_options(module, info.callback)
        cmd = typer.main.get_command_from_info(
            info, pretty_exceptions_short=app.pretty_exceptions_short,
            rich_markup_mode=app.rich_markup_mode)
    _built[key] = cmd
    return cmd


class _OneLineUsageErrors(TyperGroup):
    """Usage errors (a bad option value, a missing option) as one stderr line, exit 2,
    instead of typer's boxed panel: the same shape as every other tagloc error.

    Its commands are built when used (:func:`_command`): its own help lists them from their
    help lines alone, a command's call or help builds that command only."""

    _help_lines_only = False

    def list_commands(self, ctx: Any) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: Any, cmd_name: str) -> click.Command | None:
        cmd = _command(cmd_name, self._help_lines_only)
        if cmd is None and not self.commands:  # a typo: "Did you mean ...?" reads the names
            self.commands.update({n: c for n in COMMANDS if (c := _command(n, True))})
        return cmd

    def invoke(self, ctx: Any) -> Any:
        # Ctrl-C: typer turns a KeyboardInterrupt into a silent exit 130 before main() sees it;
        # the user gets one line saying so (outputs are atomic: nothing half-written is left).
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            sys.stderr.write("tagloc: interrupted\n")
            sys.stderr.flush()
            raise typer.Exit(code=130) from None

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self._help_lines_only = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._help_lines_only = False

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode,
                                windows_expand_args, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, False, windows_expand_args, **extra)
        except click.NoArgsIsHelpError as exc:
            exc.show()  # the help itself, as typer shows it
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            sys.stderr.write(usage_error_line(exc) + "\n")
            sys.stderr.flush()
            sys.exit(2)
        except click.ClickException as exc:
            sys.stderr.write(f"tagloc: error: {' '.join(exc.format_message().split())}\n")
            sys.exit(exc.exit_code)
        except typer.Abort:
            sys.stderr.write("tagloc: interrupted\n")
            sys.exit(130)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=_OneLineUsageErrors,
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


def main() -> None:
    """Console-script entry point: unexpected failures exit 1 with one line (no traceback)."""
    try:
        app(prog_name="tagloc")  # also as `python -m tagloc_cli`: errors name `tagloc CMD --help`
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
