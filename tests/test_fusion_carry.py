"""A fix carried by odometry on floats (fusion.fixes.carry) is geometry's SE(2) composition bit
for bit, at yaws on and around +-pi and at scales from millimetres to kilometres."""

from __future__ import annotations

import numpy as np

from tagloc_cli import geometry as geo
from tagloc_cli.fusion.fixes import carry


def test_carry_is_geometrys_composition() -> None:
    rng = np.random.default_rng(7)
    for k in range(3000):
        scale = 10.0 ** rng.uniform(-3, 3)
        a, b, p = (np.r_[rng.normal(size=2) * scale, rng.uniform(-12.0, 12.0)] for _ in range(3))
        if k % 5 == 0:
            a[2], b[2] = np.pi, -np.pi
        if k % 7 == 0:
            p[2] = np.nextafter(np.pi, 0.0)
        want = geo.se2_compose(p, geo.se2_between(a, b))
        got = carry(p, a, b)
        assert got.dtype == want.dtype and got.shape == want.shape == (3,)
        assert got.tobytes() == want.tobytes(), (a, b, p)
