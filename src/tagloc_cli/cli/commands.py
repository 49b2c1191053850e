"""The list of command modules. Each module has ``register(app)``.

The root command builds a command when it is used (``cli/app.py``): ``tagloc --help`` only
imports the modules for their help lines, ``tagloc detect ...`` builds ``detect`` alone.
"""

from __future__ import annotations

import importlib
from typing import Any

import typer

# Add a command: write ``cli/<name>.py`` with ``register(app)`` and list it here, under the
# command's name (the order is the order of ``tagloc --help``).
COMMANDS: dict[str, str] = {
    "experiment": "experiment_cmd",
    "replay": "replay_cmd",
    "evaluate": "evaluate_cmd",
    "detect": "detect_cmd",
    "simulate": "simulate_cmd",
    "inspect": "inspect_cmd",
    "tag-survey": "survey_cmd",
    "plan-tags": "plan_tags_cmd",
    "batch": "batch_cmd",
    "tune": "tune_cmd",
    "calibrate-odometry": "calibrate_cmd",
}
COMMAND_MODULES: list[str] = list(dict.fromkeys(COMMANDS.values()))


def register_module(app: typer.Typer, module: str) -> None:
    importlib.import_module(f"tagloc_cli.cli.{module}").register(app)


def complete_options(module: str, callback: Any) -> None:
    """A module's optional ``complete_options(callback)``: the options that cost imports, added
    to the registered function only when the command is built (not for a help line)."""
    hook = getattr(importlib.import_module(f"tagloc_cli.cli.{module}"), "complete_options", None)
    if hook is not None:
        hook(callback)


def register_all(app: typer.Typer) -> None:
    """Every command on ``app``, complete (what the lazy root of cli/app.py does on demand)."""
    for name in COMMAND_MODULES:
        register_module(app, name)
    for info in app.registered_commands:
        if info.name in COMMANDS:
            complete_options(COMMANDS[info.name], info.callback)
