"""The search space: a YAML file mapping parameter names (nav2 AMCL names, tagloc ``tag_*`` names)
to ``{low, high}`` (with ``log: true``, ``int: true``, ``step: S``) or ``{choices: [...]}``, read and
checked into one :class:`Dimension` (an Optuna distribution) per parameter."""

from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagloc_cli.batch.manifest import resolve_params
from tagloc_cli.errors import BatchError, ParamError
from tagloc_cli.io_utils import check_input_file, read_yaml

SPACE_KEYS = ("low", "high", "log", "int", "step", "choices")



@dataclass(frozen=True)
class Dimension:
    name: str
    kind: str  # "float" | "int" | "categorical"
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def distribution(self) -> Any:
        import optuna

        if self.kind == "categorical":
            return optuna.distributions.CategoricalDistribution(list(self.choices))
        assert self.low is not None and self.high is not None
        if self.kind == "int":
            step = int(self.step) if self.step is not None else 1
            return optuna.distributions.IntDistribution(int(self.low), int(self.high), log=self.log,
                                                        step=step)
        return optuna.distributions.FloatDistribution(float(self.low), float(self.high),
                                                      log=self.log, step=self.step)

    def describe(self) -> str:
        if self.kind == "categorical":
            return f"{self.name} in {list(self.choices)}"
        scale = ", log" if self.log else ""
        step = f", step {self.step:g}" if self.step is not None else ""
        return f"{self.name} in [{self.low:g}, {self.high:g}] ({self.kind}{scale}{step})"

    def to_dict(self) -> dict[str, Any]:
        """The dimension exactly as searched (what summary.json records)."""
        if self.kind == "categorical":
            return {"name": self.name, "kind": self.kind, "choices": list(self.choices)}
        return {"name": self.name, "kind": self.kind, "low": self.low, "high": self.high,
                "log": self.log, "step": self.step}

    def contains(self, value: Any) -> bool:
        if self.kind == "categorical":
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        assert self.low is not None and self.high is not None
        if not self.low <= value <= self.high:
            return False
        if self.step is not None:  # on the grid low + i * step (to a float's rounding)
            i = round((value - self.low) / self.step)
            return math.isclose(self.low + i * self.step, value, rel_tol=1e-9, abs_tol=1e-12)
        return True


def space_warnings(space: list[Dimension], filter_params: dict[str, Any],
                   fusion_params: dict[str, Any]) -> list[str]:
    """One line per dimension that excludes the base set's value: the baseline (the defaults) is
    then a point the search can never propose, so "better than the baseline" compares the space
    with a point outside it."""
    out = []
    for d in space:
        if d.step is not None and d.low is not None and d.high is not None:
            # Optuna silently lowers such a range's top to the last grid point below it
            top = d.low + math.floor((d.high - d.low) / d.step + 1e-9) * d.step
            if not math.isclose(top, d.high, rel_tol=1e-9, abs_tol=1e-12):
                out.append(f"{d.name}: [{d.low:g}, {d.high:g}] is not a whole number of steps of "
                           f"{d.step:g}; the search's highest value is {top:g}")
        values = {**fusion_params, **filter_params}
        if d.name not in values:
            continue
        v = values[d.name]
        if not d.contains(v):
            out.append(f"the baseline is outside the search space: {d.name} is {v!r} in the base set, "
                       f"the space has {d.describe().split(' in ', 1)[1]}")
    return out


def baseline_point(space: list[Dimension], filter_params: dict[str, Any], fusion_params: dict[str, Any]
                   ) -> tuple[dict[str, Any], list[str]]:
    """The base set's values as a point of the space (the search's trial 0) and one line per
    dimension whose base value had to be moved onto the space.

    A value outside ``[low, high]`` is clipped to the nearer bound; one off a stepped range's grid
    goes to the nearest grid point (``low + i * step`` inside the range); an integer dimension
    rounds; a value not among a categorical's choices becomes the first choice (the user's own
    first pick: there is no "nearest" string). A dimension the base set has no value for is left
    to the sampler. When no line comes back, trial 0 *is* the defaults.
    """
    values = {**fusion_params, **filter_params}
    point: dict[str, Any] = {}
    moved: list[str] = []
    for d in space:
        if d.name not in values:
            moved.append(f"{d.name} has no value in the base set (trial 0 samples it)")
            continue
        v = values[d.name]
        if d.contains(v) and not (d.kind == "int" and float(v) != int(v)):
            point[d.name] = int(v) if d.kind == "int" else float(v) if d.kind == "float" else v
            continue
        if d.kind == "categorical" or isinstance(v, bool) or not isinstance(v, int | float):
            p: Any = d.choices[0] if d.kind == "categorical" else d.low
        else:
            assert d.low is not None and d.high is not None
            p = min(max(float(v), d.low), d.high)
            if d.step is not None:  # nearest grid point that is still inside the range
                top = math.floor((d.high - d.low) / d.step + 1e-9)
                p = d.low + min(max(round((p - d.low) / d.step), 0), top) * d.step
        p = round(p) if d.kind == "int" else float(p) if d.kind == "float" else p
        point[d.name] = p
        moved.append(f"{d.name} {v!r} -> {p!r}")
    return point, moved


def _param_types() -> dict[str, str]:
    """name -> "float" | "int" | "bool" | "str" | "other" for every filter and fusion parameter."""
    from tagloc_cli.fusion import FusionParams
    from tagloc_cli.mcl import AmclParams

    out: dict[str, str] = {}
    for cls in (AmclParams, FusionParams):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints.get(f.name)
            names = {float: "float", int: "int", bool: "bool", str: "str"}
            out[f.name] = names.get(tp, "other") if isinstance(tp, type) else "other"
    return out


def load_space(path: Path | str, base: dict[str, Any] | None = None, mode: str = "amcl") -> list[Dimension]:
    """Read and check a search space; every problem is listed in one :class:`BatchError`."""
    path = Path(path)
    check_input_file(path, "search space", BatchError)
    doc = read_yaml(path, "search space", BatchError)
    if not isinstance(doc, dict) or not doc:
        raise BatchError(f"search space {str(path)!r}: expected a mapping of parameter names to "
                         "{low, high} or {choices}")
    types = _param_types()
    problems: list[str] = []
    dims: list[Dimension] = []
    for name, spec in doc.items():
        name = str(name)
        if name not in types:
            close = difflib.get_close_matches(name, sorted(types), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            problems.append(f"unknown parameter {name!r}{hint}")
            continue
        try:
            dims.append(_dimension(name, spec, types[name]))
        except BatchError as exc:
            problems.append(str(exc))
            continue
        # Every choice and both bounds must be values the filter accepts. A refusal that names
        # another parameter (min_particles above max_particles) depends on the other values
        # drawn, so it only fails those trials.
        d = dims[-1]
        for v in (d.choices if d.kind == "categorical" else (d.low, d.high)):
            try:
                resolve_params({**(base or {}), name: v}, mode, name)
            except ParamError as exc:
                if f"'{name}'" in str(exc).split(":", 1)[-1] or d.kind == "categorical":
                    problems.append(f"{exc}")
                    break
    if problems:
        n = len(problems)
        raise BatchError(f"search space {str(path)!r}: {n} problem{'s' if n > 1 else ''}: "
                         + "; ".join(problems))
    return dims


def _dimension(name: str, spec: Any, ptype: str) -> Dimension:
    if not isinstance(spec, dict):
        raise BatchError(f"{name}: expected {{low, high}} or {{choices: [...]}}, got {spec!r}")
    for k in spec:
        if k not in SPACE_KEYS:
            close = difflib.get_close_matches(str(k), SPACE_KEYS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise BatchError(f"{name}: unknown key {k!r}{hint}")
    if "choices" in spec:
        if set(spec) - {"choices"}:
            raise BatchError(f"{name}: choices cannot be combined with {sorted(set(spec) - {'choices'})}")
        ch = spec["choices"]
        if not isinstance(ch, list) or not ch or not all(
                v is None or isinstance(v, str | int | float | bool) for v in ch):
            raise BatchError(f"{name}.choices: expected a non-empty list of values, got {ch!r}")
        return Dimension(name, "categorical", choices=tuple(ch))
    if ptype not in ("float", "int"):
        raise BatchError(f"{name}: a {ptype} parameter takes {{choices: [...]}}, not a range")
    low, high = spec.get("low"), spec.get("high")
    for k, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise BatchError(f"{name}.{k}: expected a number, got {v!r}")
    assert isinstance(low, int | float) and isinstance(high, int | float)
    if not low < high:
        raise BatchError(f"{name}: low {low!r} must be below high {high!r}")
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise BatchError(f"{name}.log: expected true or false, got {log!r}")
    if log and low <= 0:
        raise BatchError(f"{name}: log: true needs low > 0, got {low!r}")
    is_int = spec.get("int", ptype == "int")
    if not isinstance(is_int, bool):
        raise BatchError(f"{name}.int: expected true or false, got {is_int!r}")
    if ptype == "int" and not is_int:
        raise BatchError(f"{name} is an integer parameter; drop int: false")
    step = spec.get("step")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, int | float) or not step > 0:
            raise BatchError(f"{name}.step: expected a number > 0, got {step!r}")
        if log:
            raise BatchError(f"{name}: step and log: true cannot be combined")
    if is_int:
        if float(low) != int(low) or float(high) != int(high):
            raise BatchError(f"{name}: an integer range needs integer low and high, got "
                             f"{low!r}, {high!r}")
        return Dimension(name, "int", int(low), int(high), log, int(step) if step else None)
    return Dimension(name, "float", float(low), float(high), log,
                     float(step) if step is not None else None)
