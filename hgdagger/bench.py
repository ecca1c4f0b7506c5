"""Benchmarks: each measures a speed and its baseline in the same run and reports their ratio.

`sim`: real-time factor of the folding scene at 50 Hz, physics alone and physics plus three camera views,
replaying recorded expert folds (so every run simulates the same contacts), and the same with the
shipped, undecimated visual meshes.
"""

from __future__ import annotations

import platform
import resource
import time
from collections.abc import Callable
from dataclasses import replace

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


def _record(scene: FoldingScene, seed: int, seconds: float) -> list[tuple[int, list[np.ndarray]]]:
    """Expert episodes (seed, actions) until `seconds` of control are recorded."""
    expert = FoldingExpert(scene_config=scene.config)
    episodes: list[tuple[int, list[np.ndarray]]] = []
    total = 0
    while total < seconds * scene.config.control_hz:
        scene.reset(seed + len(episodes))
        expert.reset(scene)
        actions: list[np.ndarray] = []
        while total < seconds * scene.config.control_hz:
            actions.append(expert.action(scene))
            total += 1
            if scene.step(actions[-1]).done:
                break
        episodes.append((seed + len(episodes), actions))
    return episodes


def _replay(scene: FoldingScene, episodes: list[tuple[int, list[np.ndarray]]], render: bool) -> float:
    """Wall time of stepping (and, with `render`, observing) the recorded episodes again."""
    elapsed = 0.0
    for seed, actions in episodes:
        scene.reset(seed)
        if render:
            scene.observe()  # build the renderer outside the timed loop
        start = time.perf_counter()
        for a in actions:
            scene.step(a)
            if render:
                scene.observe()
        elapsed += time.perf_counter() - start
    return elapsed


def bench_sim(seconds: float = 10.0, seed: int = 0, config: SceneConfig | None = None) -> dict:
    """Real-time factors of physics alone and physics + three views over `seconds` of simulated time."""
    config = config or SceneConfig()
    scene = FoldingScene(config)
    try:
        episodes = _record(scene, seed, seconds)
        ticks = sum(len(actions) for _, actions in episodes)
        sim_time = ticks / config.control_hz
        physics = _replay(scene, episodes, render=False)
        full = _replay(scene, episodes, render=True)
    finally:
        scene.close()
    # The same replay with the shipped (undecimated) visual meshes: what decimation buys.
    shipped = FoldingScene(replace(config, visual_keep=1.0))
    try:
        full_shipped = _replay(shipped, episodes, render=True)
    finally:
        shipped.close()
    return {
        "benchmark": "sim",
        "sim_seconds": sim_time,
        "control_hz": config.control_hz,
        "views": list(config.cameras),
        "image_size": [config.image_height, config.image_width],
        "physics_rtf": sim_time / physics,
        "physics_views_rtf": sim_time / full,
        "views_cost_ratio": full / physics,
        "physics_views_rtf_shipped_meshes": sim_time / full_shipped,
        "decimation_speedup": full_shipped / full,
        "tick_ms_physics": 1000 * physics / ticks,
        "tick_ms_physics_views": 1000 * full / ticks,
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
