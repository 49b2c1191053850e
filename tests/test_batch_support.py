"""Helpers of the batch / tune tests: worker functions the engines run, tiny inputs.

The worker functions must live in an importable module (the engines pickle them by reference,
like the real ``run_case``). A "log" for :func:`scripted_case` is a small JSON file saying what
the case does (return metrics, raise, kill its process, hang), so the engine's fault tolerance
and resume are tested through the real batch driver without a replay.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from tagloc_cli.batch.cases import CaseSpec


def write_map(folder: Path, name: str = "room") -> Path:
    """A 4 m x 4 m room (0.05 m cells) as map_server YAML + PGM."""
    n = 80
    img = np.full((n, n), 254, dtype=np.uint8)
    img[:2, :] = img[-2:, :] = img[:, :2] = img[:, -2:] = 0
    pgm = folder / f"{name}.pgm"
    pgm.write_bytes(f"P5\n{n} {n}\n255\n".encode() + img.tobytes())
    y = folder / f"{name}.yaml"
    y.write_text(f"image: {name}.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return y


def write_script(path: Path, behaviour: str = "ok", calls: Path | None = None, **kw: Any) -> Path:
    path.write_text(json.dumps({"behaviour": behaviour, "calls": str(calls) if calls else None,
                                **kw}))
    return path


def scripted_case(spec: CaseSpec) -> dict[str, Any]:
    """A case function whose behaviour the log file scripts; metrics depend on params + seed."""
    script = json.loads(Path(spec.log).read_text())
    if script.get("calls"):
        with open(script["calls"], "a") as fh:
            fh.write(f"{spec.name}\n")
    b = script["behaviour"]
    if b == "raise":
        raise ValueError(f"scripted failure in {spec.log_label}")
    if b == "exit":
        os._exit(7)
    if b == "abort":
        os.abort()
    if b == "hang":
        time.sleep(60)
    if b == "rendezvous":
        # Both cases of a pair must be alive at once: proves the engine runs them in parallel.
        me = Path(script["dir"]) / f"{spec.name}.here"
        me.write_text("x")
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if len(list(Path(script["dir"]).glob("*.here"))) >= script["n"]:
                break
            time.sleep(0.02)
        else:
            raise TimeoutError("the other case never ran alongside this one")
    a1 = float(spec.filter_params["alpha1"])
    pos = 0.1 + (a1 - 0.3) ** 2 + 0.001 * spec.seed + float(script.get("offset", 0.0))
    if script.get("diverge_above") is not None and a1 > script["diverge_above"] \
            and spec.seed in script.get("diverge_seeds", [spec.seed]):
        pos = 5.0  # lost: metres off
    metrics = {"pos_mean": pos, "pos_rmse": pos * 1.2, "pos_max": pos * 2, "yaw_mean": 0.01 * a1,
               "yaw_rmse": 0.02, "converge_time_s": 0.0, "lost_fraction": 0.0, "n_updates": 5,
               "matched_fraction": script.get("matched", 1.0)}
    files = {} if not spec.keep_run else {"trajectory.tum": f"# {spec.name} {pos!r}\n".encode()}
    return {"metrics": metrics, "files": files, "wall_s": 0.01, "evaluation": {}, "warnings": []}


def square(x: int) -> int:
    return x * x


def failing(x: int) -> int:
    raise RuntimeError(f"no good: {x}")


def hard_exit(code: int) -> int:
    os._exit(code)


def sleeper(s: float) -> float:
    time.sleep(s)
    return s


def big(n: int) -> bytes:
    return b"x" * n


def pid_of(x: int) -> tuple[int, int]:
    """The worker's process id (the local engine reuses its workers)."""
    return os.getpid(), x


def test_scripted_case_metrics_follow_alpha1(tmp_path: Path) -> None:
    from tagloc_cli.batch.manifest import InitialSpec

    log = write_script(tmp_path / "a.json")

    def spec(a1: float) -> CaseSpec:
        return CaseSpec("c", "k", str(log), "a", "set", "amcl", 0, "m", None, {"alpha1": a1}, {},
                        InitialSpec(), {}, None)

    assert scripted_case(spec(0.3))["metrics"]["pos_mean"] < scripted_case(spec(0.9))["metrics"]["pos_mean"]


def simulated_corridor(folder: Path, *, duration_s: float = 5.0, camera_hz: float = 0.0,
                       seed: int = 1, name: str = "corridor.bag") -> tuple[Path, Path, Path]:
    """A few seconds of the simulator's corridor (ROS1 bag) with its map and tag map."""
    from tagloc_cli.sim.config import SimConfig
    from tagloc_cli.sim.run import simulate, write_world_maps

    maps = folder / "maps"
    maps.mkdir(exist_ok=True)
    if not (maps / "corridor.yaml").exists():
        write_world_maps("corridor", maps)
    cfg = SimConfig(world="corridor", seed=seed, duration_s=duration_s)
    cfg.camera.rate_hz = camera_hz
    cfg.camera.jpeg_quality = 60
    log = folder / name
    simulate(cfg, log)
    return log, maps / "corridor.yaml", maps / "corridor_tags.yaml"
