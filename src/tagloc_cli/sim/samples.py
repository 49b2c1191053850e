"""The exact configurations of the shipped sample logs (``sample_logs/``) and maps (``maps/``).

Regenerate everything with one command (from the repository root)::

    tagloc simulate --sample all --out sample_logs --write-maps maps --force

or one file with ``tagloc simulate --sample corridor_low --out sample_logs/corridor_low.bag``.
The same table and seeds give the same bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tagloc_cli.errors import SimError
from tagloc_cli.sim.config import SimConfig
from tagloc_cli.sim.run import Progress, SimResult, simulate


@dataclass(frozen=True)
class Sample:
    name: str
    file_name: str  # inside sample_logs/
    description: str
    make_config: Callable[[], SimConfig]

    def config(self) -> SimConfig:
        return self.make_config()


def _corridor(range_m: float) -> SimConfig:
    cfg = SimConfig(world="corridor", seed=1, format="ros1", ros1_compression="lz4",
                    speed_mps=0.5)
    cfg.laser.range_max_m = range_m
    cfg.camera.rate_hz = 5.0
    cfg.camera.jpeg_quality = 60
    return cfg


def _office() -> SimConfig:
    cfg = SimConfig(world="office", seed=3, format="ros2-mcap", speed_mps=0.5)
    cfg.laser.fov_deg = 360.0
    cfg.laser.step_deg = 1.0
    cfg.laser.range_max_m = 12.0
    cfg.odom.rate_hz = 20.0
    cfg.ground_truth.rate_hz = 30.0
    cfg.camera.rate_hz = 4.0
    cfg.camera.jpeg_quality = 60
    return cfg


def _symmetric_kidnap() -> SimConfig:
    cfg = SimConfig(world="symmetric", seed=4, format="mcap", speed_mps=0.5, duration_s=100.0,
                    kidnap_s=50.0)
    cfg.laser.fov_deg = 360.0
    cfg.laser.step_deg = 1.0
    cfg.laser.range_max_m = 10.0
    cfg.laser.no_return = "max"
    cfg.odom.rate_hz = 20.0
    cfg.ground_truth.rate_hz = 30.0
    cfg.camera.rate_hz = 4.0
    cfg.camera.jpeg_quality = 60
    return cfg


SAMPLES: dict[str, Sample] = {
    s.name: s
    for s in (
        Sample("corridor_low", "corridor_low.bag",
               "paper case, 5 m laser (ROS1 bag, lz4 chunks)", lambda: _corridor(5.0)),
        Sample("corridor_high", "corridor_high.bag",
               "paper case, 20 m laser, else identical to corridor_low (ROS1 bag, lz4 chunks)",
               lambda: _corridor(20.0)),
        Sample("office", "office",
               "office control case, 360 deg 12 m laser (rosbag2 MCAP folder)", _office),
        Sample("symmetric_kidnap", "symmetric_kidnap.mcap",
               "symmetric loop, robot turned 180 deg about the centre at 50 s, 10 m laser, "
               "no-return beams as range_max (standalone ROS2 MCAP)", _symmetric_kidnap),
    )
}


def get_sample(name: str) -> Sample:
    if name not in SAMPLES:
        raise SimError(f"unknown sample {name!r}; known samples: {sorted(SAMPLES)} (or 'all')")
    return SAMPLES[name]


def regenerate(
    name: str, out_dir: Path | str, *, force: bool = False, progress: Progress | None = None
) -> SimResult:
    """Write sample ``name`` as ``out_dir/<file_name>``."""
    sample = get_sample(name)
    return simulate(sample.config(), Path(out_dir) / sample.file_name, progress, force=force)
