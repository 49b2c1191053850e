"""The per-scan checks of the replay loop (usable readings, longest reading) against their
definitions written out (isfinite and all), on readings with NaN, +-inf, the limits themselves."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from tagloc_cli.diagnostics import Counters
from tagloc_cli.mcl import AmclParams
from tagloc_cli.mcl.laser import range_limits
from tagloc_cli.replay.scans import has_usable_readings, longest_reading


def _longest(scan: SimpleNamespace) -> float:
    r = scan.ranges_m
    ok = np.isfinite(r) & (r < scan.range_max_m) & (r > scan.range_min_m)
    return float(r[ok].max()) if ok.any() else -math.inf


def _usable(scan: SimpleNamespace, params: AmclParams) -> bool:
    _, range_max_m = range_limits(scan.range_min_m, scan.range_max_m, params)
    r = scan.ranges_m
    return bool(np.any(np.isposinf(r) | (np.isfinite(r) & (r < range_max_m))))


def test_scan_checks_are_their_definitions() -> None:
    rng = np.random.default_rng(0)
    params = [AmclParams.from_mapping({}), AmclParams.from_mapping({"laser_max_range": -1.0}),
              AmclParams.from_mapping({"laser_max_range": 3.0})]
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 5.0, 0.05, 3.0, 1e-30, -1.0])
    seen = set()
    for dtype in (np.float32, np.float64):
        for _ in range(400):
            r = rng.choice(np.r_[special, rng.uniform(-1, 8, 3)], size=int(rng.integers(0, 10))).astype(dtype)
            for lo, hi in [(0.05, 5.0), (0.0, math.inf), (0.1, 0.1), (0.1, math.nan), (0.0, 0.0),
                           (-2.0, 0.5), (math.nan, 5.0)]:
                scan = SimpleNamespace(ranges_m=r, range_max_m=hi, range_min_m=lo, topic="/scan")
                want, got = _longest(scan), longest_reading(scan)
                assert got == want and type(got) is float
                assert math.copysign(1.0, got) == math.copysign(1.0, want)  # a zero's sign too
                for p in params:
                    u = has_usable_readings(scan, p, Counters())
                    assert u == _usable(scan, p)
                    seen.add(u)
    assert seen == {True, False}
