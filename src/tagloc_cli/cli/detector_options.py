"""The detector options ``detect`` and ``tag-survey`` share (``replay`` has them as fusion
parameters, under the same option names: ``cli.replay_cmd``).

``--detector`` picks the backend (``apriltag``, the official library, by default); the spelling
``--tag-detector`` is accepted as a hidden alias. The official library's options default to
None here, meaning "the library's tagloc default" (``tags.apriltag_lib.APRILTAG_DEFAULTS``), so
that giving one with ``--detector opencv`` is refused instead of silently ignored.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

import typer

from tagloc_cli.errors import ParamError

if TYPE_CHECKING:
    from tagloc_cli.tags.detect import TagDetector

PANEL = "Detector"
BACKEND_NAMES = ("apriltag", "opencv")  # tags.detect.BACKENDS, without importing OpenCV

DetectorOpt = Annotated[str, typer.Option(
    "--detector", help="Detector: apriltag (the official AprilTag 3 library, as apriltag_ros "
    "uses) or opencv (OpenCV's ArUco module).", rich_help_panel=PANEL)]
DetectorAliasOpt = Annotated[str | None, typer.Option("--tag-detector", hidden=True)]
QuadDecimateOpt = Annotated[float | None, typer.Option(
    "--quad-decimate", help="apriltag: detect quads on an image decimated by this factor; "
    "faster, but small tags are lost. [default: 1]", show_default=False, rich_help_panel=PANEL)]
RefineEdgesOpt = Annotated[bool | None, typer.Option(
    "--refine-edges/--no-refine-edges", help="apriltag: snap the quads' edges to the image "
    "gradient. [default: on]", show_default=False, rich_help_panel=PANEL)]
DecodeSharpeningOpt = Annotated[float | None, typer.Option(
    "--decode-sharpening", help="apriltag: sharpening of the decoded bits (helps blurred or "
    "small tags). [default: 0.25]", show_default=False, rich_help_panel=PANEL)]
NthreadsOpt = Annotated[int | None, typer.Option(
    "--nthreads", help="apriltag: detector threads. [default: 1]", show_default=False,
    rich_help_panel=PANEL)]
MinMarginOpt = Annotated[float | None, typer.Option(
    "--min-decision-margin", help="apriltag: drop detections whose decision margin (the "
    "library's confidence) is below this. [default: 0]", show_default=False,
    rich_help_panel=PANEL)]


def detector_settings(
    backend: str,
    alias: str | None,
    quad_decimate: float | None,
    refine_edges: bool | None,
    decode_sharpening: float | None,
    nthreads: int | None,
    min_decision_margin: float | None,
) -> tuple[str, dict[str, object]]:
    """(backend, options for ``make_detector``) from the options, checked."""
    if alias is not None:
        backend = alias
    if backend not in BACKEND_NAMES:
        raise ParamError(f"--detector {backend!r} unknown; expected one of {list(BACKEND_NAMES)}")
    given: dict[str, object] = {"quad_decimate": quad_decimate, "refine_edges": refine_edges,
             "decode_sharpening": decode_sharpening, "nthreads": nthreads,
             "min_decision_margin": min_decision_margin}
    options: dict[str, object] = {k: v for k, v in given.items() if v is not None}
    if backend != "apriltag" and options:
        names = ", ".join("--" + k.replace("_", "-") for k in options)
        raise ParamError(f"{names}: options of --detector apriltag, not of --detector {backend}")
    return backend, options


def build_detector(family: str, backend: str, options: dict[str, object]) -> TagDetector:
    from tagloc_cli.tags.detect import make_detector

    return make_detector(family, backend, **options)
