"""A per-process cache of what a replay builds from files alone: the map (with its distance
fields) and the beam models' ray caster, so that a batch or tune worker running many cases on the
same map builds them once instead of once per case.

The key of a map is its YAML's and its image's resolved path, size and modification time (ns)
and the pixel rule asked for: editing either file gives a fresh load. Whatever hangs off a map
(``OccupancyMap.memo``: the ray caster, one distance field per cap) is keyed by the
parameters it depends on and dropped with the map. The cache is bounded: once its maps and their
tables hold more than ``TAGLOC_CACHE_MB`` (default 1024; ``0`` turns the cache off), the least
recently used maps are dropped.

Safety: a cached object is shared by every later case of the process, so a case must never
write into one. The arrays are made read-only (``flags.writeable = False``): a write fails
loudly with ``ValueError: assignment destination is read-only`` instead of silently changing
the next case. Scratch buffers that only live during one call (the ray caster's workspace) stay
writable: nothing read from them survives the call.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

from tagloc_cli.errors import ParamError
from tagloc_cli.maps import OccupancyMap, load_map

ENV_BUDGET = "TAGLOC_CACHE_MB"
DEFAULT_BUDGET_MB = 1024.0

_maps: OrderedDict[tuple[Any, ...], OccupancyMap] = OrderedDict()
#: hits and misses of this process (benchmarks and tests read them)
stats = {"map_hits": 0, "map_misses": 0}


def budget_bytes() -> int:
    raw = os.environ.get(ENV_BUDGET, "").strip()
    if not raw:
        return int(DEFAULT_BUDGET_MB * 2**20)
    try:
        mb = float(raw)
    except ValueError:
        mb = math.nan
    if not (math.isfinite(mb) and mb >= 0):
        raise ParamError(f"environment variable {ENV_BUDGET}={raw!r}: expected a number of "
                         "megabytes >= 0 (0 turns the map cache off)")
    return int(mb * 2**20)


def _file_key(p: Path) -> tuple[str, int, int]:
    st = p.stat()
    return str(p.resolve()), st.st_size, st.st_mtime_ns


def _map_key(path: Path, pixel_rule: str | None) -> tuple[Any, ...] | None:
    """The cache key of a map YAML and its image; None when either cannot be read (load_map then
    says what is wrong)."""
    import yaml

    try:
        yaml_key = _file_key(path)
        meta = yaml.safe_load(path.read_text(encoding="utf-8"))
        image = Path(str(meta["image"]))
        if not image.is_absolute():
            image = path.parent / image
        return (yaml_key, _file_key(image), pixel_rule)
    except (OSError, ValueError, TypeError, KeyError, yaml.YAMLError):
        return None


def _freeze(m: OccupancyMap) -> OccupancyMap:
    m.grid.setflags(write=False)
    m.origin.setflags(write=False)
    return m


def map_nbytes(m: OccupancyMap) -> int:
    """The bytes a cached map holds: its grid and memoised tables (distance fields, caster)."""
    n = m.grid.nbytes
    for obj in m._memo.values():
        size = getattr(obj, "nbytes", 0)
        n += int(size) if isinstance(size, int) else 0
    return int(n)


def _trim(budget: int) -> None:
    # the maps' tables grow after insertion (a distance field, a caster): measured now
    while _maps and sum(map_nbytes(m) for m in _maps.values()) > budget:
        _maps.popitem(last=False)


def cached_map(path: Path | str, pixel_rule: str | None = None) -> OccupancyMap:
    """``load_map(path, pixel_rule)``, from this process's cache when the files are unchanged.

    The map returned is shared: its arrays are read-only."""
    path = Path(path)
    budget = budget_bytes()
    key = _map_key(path, pixel_rule) if budget > 0 else None
    if key is None:
        return load_map(path, pixel_rule)
    hit = _maps.get(key)
    if hit is not None:
        _maps.move_to_end(key)
        stats["map_hits"] += 1
        _trim(budget)
        return hit
    m = _freeze(load_map(path, pixel_rule))
    stats["map_misses"] += 1
    _maps[key] = m
    _trim(budget)
    return m


def range_caster(occ_map: OccupancyMap) -> Any:
    """The beam models' ray caster of ``occ_map`` (it depends on the map alone), built once per
    map object."""
    from tagloc_cli.mcl.raycast import RangeCaster

    return occ_map.memo(("range_caster",), lambda: RangeCaster(occ_map))


def clear() -> None:
    """Forget every cached map (tests; a long-lived process that wants its memory back)."""
    _maps.clear()
    stats["map_hits"] = stats["map_misses"] = 0


__all__ = ["DEFAULT_BUDGET_MB", "ENV_BUDGET", "budget_bytes", "cached_map", "clear", "map_nbytes",
           "range_caster", "stats"]
