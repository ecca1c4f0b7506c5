"""Benchmarks: each measures a speed and its baseline in the same run and reports their ratio.

`sim`: real-time factor of the folding scene at 50 Hz, physics alone and physics plus three camera views,
replaying one recorded expert fold (so both runs simulate the same contacts).
"""

from __future__ import annotations

import platform
import resource
import time
from collections.abc import Callable

import numpy as np

from hgdagger.errors import unknown_name
from hgdagger.experts import FoldingExpert
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.sim import FoldingScene


def machine() -> dict:
    import os

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version()}


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _record(scene: FoldingScene, seed: int, seconds: float) -> list[np.ndarray]:
    expert = FoldingExpert(scene_config=scene.config)
    scene.reset(seed)
    expert.reset(scene)
    actions = []
    while scene.t < seconds - 1e-9:
        a = expert.action(scene)
        actions.append(a)
        if scene.step(a).done:
            scene.reset(seed + len(actions))
            expert.reset(scene)
    return actions


def _replay(scene: FoldingScene, seed: int, actions: list[np.ndarray], render: bool) -> float:
    scene.reset(seed)
    if render:
        scene.observe()  # build the renderer outside the timed loop
    start = time.perf_counter()
    for a in actions:
        if scene.step(a).done:
            scene.reset(seed)
        if render:
            scene.observe()
    return time.perf_counter() - start


def bench_sim(seconds: float = 10.0, seed: int = 0, config: SceneConfig | None = None) -> dict:
    """Real-time factors of physics alone and physics + three views over `seconds` of simulated time."""
    config = config or SceneConfig()
    scene = FoldingScene(config)
    try:
        actions = _record(scene, seed, seconds)
        sim_time = len(actions) / config.control_hz
        physics = _replay(scene, seed, actions, render=False)
        full = _replay(scene, seed, actions, render=True)
    finally:
        scene.close()
    return {
        "benchmark": "sim",
        "sim_seconds": sim_time,
        "control_hz": config.control_hz,
        "views": list(config.cameras),
        "image_size": [config.image_height, config.image_width],
        "physics_rtf": sim_time / physics,
        "physics_views_rtf": sim_time / full,
        "views_cost_ratio": full / physics,
        "tick_ms_physics": 1000 * physics / len(actions),
        "tick_ms_physics_views": 1000 * full / len(actions),
        "goal_physics_views_rtf": 2.0,
        "peak_memory_mb": peak_memory_mb(),
        "machine": machine(),
    }


BENCHMARKS: dict[str, Callable[..., dict]] = {"sim": bench_sim}


def run_benchmark(name: str, seconds: float | None = None) -> dict:
    """Run benchmark `name`; `seconds` shortens or lengthens the simulated time where it applies."""
    if name not in BENCHMARKS:
        raise unknown_name("benchmark", name, BENCHMARKS)
    return BENCHMARKS[name]() if seconds is None else BENCHMARKS[name](seconds=seconds)
