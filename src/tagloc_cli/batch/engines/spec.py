"""How to build an engine: :class:`EngineSpec` holds what the CLI options say (engine, jobs,
timeout, Ray address), checks it before anything is written, and builds that engine."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from tagloc_cli.batch.engines.base import Engine, check_timeout
from tagloc_cli.batch.engines.local_engine import LocalEngine
from tagloc_cli.batch.engines.ray_engine import RayEngine, check_address
from tagloc_cli.errors import BatchError


@dataclass
class EngineSpec:
    """How to build an engine (what the CLI options say)."""

    engine: str = "local"  # "local" | "ray"
    jobs: int | None = None
    timeout_s: float | None = None
    address: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        if self.engine not in ("local", "ray"):
            raise BatchError(f"--engine {self.engine!r}: expected 'local' or 'ray'")
        if self.address and self.engine != "ray":
            raise BatchError("--address is for --engine ray")
        if self.jobs is not None and self.jobs < 1:
            raise BatchError(f"--jobs {self.jobs}: expected an integer >= 1")
        check_timeout(self.timeout_s)
        if self.address:
            check_address(self.address)  # before anything is written

    def build(self) -> Engine:
        self.check()
        if self.engine == "ray":
            return RayEngine(self.jobs, self.timeout_s, self.address)
        return LocalEngine(self.jobs, self.timeout_s)
