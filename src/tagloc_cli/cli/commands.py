"""The list of command modules. Each module has ``register(app)``."""

from __future__ import annotations

import importlib

import typer

# Add a command: write ``cli/<name>.py`` with ``register(app)`` and list it here.
COMMAND_MODULES: list[str] = [
    "experiment_cmd",
    "replay_cmd",
    "evaluate_cmd",
    "detect_cmd",
    "simulate_cmd",
    "inspect_cmd",
    "survey_cmd",
    "batch_cmd",
    "tune_cmd",
    "calibrate_cmd",
]


def register_all(app: typer.Typer) -> None:
    for name in COMMAND_MODULES:
        importlib.import_module(f"tagloc_cli.cli.{name}").register(app)
