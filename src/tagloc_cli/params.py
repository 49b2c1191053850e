"""Parameters from files and the command line: filter (nav2 names) and tag fusion (tagloc names).

A parameters file is YAML: either a plain mapping ``{alpha1: 0.1, tag_update: hybrid, ...}`` or a
nav2 parameters file (``amcl: ros__parameters: {...}``), read unchanged; a ``tagloc:`` section
beside ``amcl:`` may hold the fusion parameters.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tagloc_cli.errors import ParamError
from tagloc_cli.io_utils import check_input_file, read_yaml

if TYPE_CHECKING:
    from tagloc_cli.mcl import AmclParams


def load_params_file(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    check_input_file(path, "parameters file", ParamError)
    data = read_yaml(path, "parameters file", ParamError)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ParamError(f"parameters file {str(path)!r}: expected a mapping, got {type(data).__name__}")
    out: dict[str, Any] = {}
    nav2 = False
    for section in ("amcl", "tagloc"):
        block = data.get(section)
        if isinstance(block, dict):
            nav2 = True
            inner = block.get("ros__parameters", block)
            if not isinstance(inner, dict):
                raise ParamError(f"parameters file {str(path)!r}: {section}.ros__parameters must be a "
                                 "mapping")
            out.update(inner)
    if not nav2:
        _refuse_other_yaml(path, data)
        out = dict(data)
    source = f"parameters file {str(path)!r}"
    split_overrides(out, source=source)  # an unknown name is reported with the file's name
    return out


# The keys that tell a tag map and a map_server map yaml (both YAML, both easy to give --params by
# mistake) from a parameters file; no filter or fusion parameter has these names.
_OTHER_YAML = (("tag map", {"tags"}, "--tags"), ("map_server map", {"image", "resolution"}, "--map"))


def _refuse_other_yaml(path: Path, data: dict[str, Any]) -> None:
    for what, keys, option in _OTHER_YAML:
        if keys <= set(data):
            raise ParamError(
                f"parameters file {str(path)!r} looks like a {what} (keys {', '.join(sorted(keys))}); "
                f"expected AMCL / fusion parameters (e.g. alpha1: 0.2, or amcl: ros__parameters: ...); "
                f"a {what} goes to {option}")


def load_filter_params(path: Path | str) -> tuple[AmclParams, dict[str, Any]]:
    """A parameters file's filter parameters, checked as ``replay --params`` checks them, and the
    filter's part of the file as written (with the nav2 names tagloc ignores, e.g.
    ``base_frame_id``); the fusion names (``tag_*``) are allowed and left out."""
    from tagloc_cli.mcl import AmclParams

    given, _ = split_overrides(load_params_file(path))
    return AmclParams.from_mapping(given, source=f"parameters file {str(path)!r}"), given


def _fusion_names() -> set[str]:
    from tagloc_cli.fusion import FusionParams

    return {f.name for f in dataclasses.fields(FusionParams)}


def split_overrides(values: dict[str, Any], *, source: str | None = None,
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split one mapping into (filter parameters, fusion parameters); unknown names are errors
    (naming ``source``, e.g. the file, when given)."""
    from tagloc_cli.mcl import AmclParams
    from tagloc_cli.mcl.params import IGNORED_NAV2_KEYS

    fusion_names = _fusion_names()
    filter_names = {f.name for f in dataclasses.fields(AmclParams)}
    ignored = set(IGNORED_NAV2_KEYS)
    f_out: dict[str, Any] = {}
    t_out: dict[str, Any] = {}
    for key, value in values.items():
        if key in fusion_names:
            t_out[key] = value
        elif key in filter_names or key in ignored:
            f_out[key] = value
        else:
            close = difflib.get_close_matches(key, sorted(filter_names | fusion_names), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            where = f"{source}: " if source else ""
            raise ParamError(f"{where}unknown parameter {key!r}{hint}")
    return f_out, t_out


def _option_type(tp: Any) -> type:
    if tp in (bool, "bool"):
        return bool
    if tp in (int, "int"):
        return int
    if tp in (float, "float"):
        return float
    return str


def tunable_parameters() -> list[tuple[str, type, str]]:
    """(name, type, help) for every filter and fusion parameter, for the CLI."""
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.mcl import AmclParams

    out: list[tuple[str, type, str]] = []
    for cls, what in ((AmclParams, "nav2 amcl"), (FusionParams, "tag fusion")):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            # the initial pose has its own options (--initial-pose, --global, --initial-cov)
            if f.name.startswith("_") or f.name in ("set_initial_pose", "initial_pose"):
                continue
            default = f.default if f.default is not dataclasses.MISSING else None
            out.append((f.name, _option_type(hints.get(f.name, type(default))),
                        f"{what} parameter (default {default!r})"))
    return out
