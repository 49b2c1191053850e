"""Simulated ROS logs of the paper's experiment: worlds, sensors, trajectory, log writing.

Library entry points::

    from tagloc_cli.sim import SimConfig, simulate
    res = simulate(SimConfig(world="corridor", format="ros1"), "run.bag")  # -> SimResult

- ``SimConfig`` (``sim.config``): every parameter, one dataclass per sensor; ``apply_overrides``
  sets any field by dotted name (``"laser.noise_std_m=0.02"``).
- ``simulate(config, out_path, progress=None, *, force=False) -> SimResult``: writes one log
  atomically; ``SimResult`` has duration, wall time, bytes, message counts per topic and the
  share of camera frames with a tag in view per stage of the path.
- ``write_world_maps(world, folder)``: the world's map_server map and tag map.
- ``WORLDS`` / ``get_world(name)`` (``sim.worlds``); ``SAMPLES`` / ``regenerate(name, folder)``
  (``sim.samples``): the exact configurations of the shipped sample logs.
"""

from tagloc_cli.sim.config import SimConfig, apply_overrides, config_from_dict
from tagloc_cli.sim.run import SimResult, simulate, write_world_maps
from tagloc_cli.sim.samples import SAMPLES, regenerate
from tagloc_cli.sim.worlds import WORLDS, get_world

__all__ = [
    "SAMPLES",
    "WORLDS",
    "SimConfig",
    "SimResult",
    "apply_overrides",
    "config_from_dict",
    "get_world",
    "regenerate",
    "simulate",
    "write_world_maps",
]
