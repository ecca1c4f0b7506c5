"""Headless episodes of a controller on the folding scene, and their summary.

A controller is anything with `reset(scene)` and `action(scene) -> (14,) joint targets`; the scripted
expert reads privileged state through the scene, a policy reads `scene.observe()`. Episode i of a run
with seed S uses seed S + i, so runs are reproducible and seed ranges can be held out. A run over several
tasks runs each seed on every task in turn (so each task sees the seeds a run of it alone would).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from hgdagger.experts.random_motion import RandomMotion
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.sim import FoldingScene, task_scenes


class Controller(Protocol):
    def reset(self, scene: FoldingScene) -> None: ...

    def action(self, scene: FoldingScene) -> np.ndarray: ...


@dataclass(frozen=True)
class EpisodeResult:
    """One episode. `duration` is the completion time in s; a failed episode counts as the time limit."""

    seed: int
    success: bool
    duration: float
    steps: int
    progress: float
    failure: str | None
    wall_time: float
    task: str = "towel"


@dataclass(frozen=True)
class EvalSummary:
    """`mean_progress`: the fold's progress at the end of each episode (1.0 on success), averaged; finer
    grained than the success rate while a policy rarely finishes. `tasks`: the same figures per task (each
    with its own time limit), in the order the tasks were given."""

    episodes: int
    success_rate: float
    mean_completion_time: float
    mean_progress: float
    time_limit: float
    results: tuple[EpisodeResult, ...]
    tasks: dict[str, dict] = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["results"] = [asdict(r) for r in self.results]
        return d


def _figures(results: list[EpisodeResult], limit: float) -> dict:
    return {"episodes": len(results),
            "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
            "mean_completion_time": float(np.mean([r.duration for r in results])) if results else limit,
            "mean_progress": float(np.mean([r.progress for r in results])) if results else 0.0,
            "time_limit": limit}


def run_episode(scene: FoldingScene, controller: Controller, seed: int, perturb: float = 0.0) -> EpisodeResult:
    """Reset to `seed`, optionally disturb for `perturb` s with random motion, then let `controller` finish."""
    start = time.perf_counter()
    scene.reset(seed)
    steps, info = 0, None
    if perturb > 0:
        noise = RandomMotion(seed=seed + 1_000_003)
        noise.reset(scene)
        while scene.t < perturb - 1e-9:
            info = scene.step(noise.action(scene))
            steps += 1
            if info.done:
                break
    if info is None or not info.done:
        controller.reset(scene)
        while True:
            info = scene.step(controller.action(scene))
            steps += 1
            if info.done:
                break
    success = info.outcome.success and info.failure is None
    duration = info.t if success else scene.task.time_limit
    return EpisodeResult(seed, success, duration, steps, info.outcome.progress, info.failure,
                         time.perf_counter() - start, scene.task.name)


def evaluate(
    config: SceneConfig,
    make_controller: Callable[[], Controller],
    episodes: int,
    seed: int,
    perturb: float = 0.0,
    progress: Callable[[EpisodeResult], None] | None = None,
    tasks: tuple[str, ...] = (),
) -> EvalSummary:
    """Run `episodes` episodes with seeds seed, seed+1, ... on each of `tasks` (default: the config's task),
    seed by seed; `progress` is called after each episode."""
    scenes = {scene.task.name: scene for scene in task_scenes(config, tasks)}
    controller = make_controller()
    results = []
    try:
        for i in range(episodes):
            for scene in scenes.values():
                result = run_episode(scene, controller, seed + i, perturb)
                results.append(result)
                if progress is not None:
                    progress(result)
    finally:
        for scene in scenes.values():
            scene.close()
    limits = {t: scene.task.time_limit for t, scene in scenes.items()}
    per_task = {t: _figures([r for r in results if r.task == t], limit) for t, limit in limits.items()}
    return EvalSummary(**_figures(results, max(limits.values())), results=tuple(results), tasks=per_task)


def evaluation_record(policy: str, config: SceneConfig, seed: int, perturb: float, summary: EvalSummary,
                      commit: int | None = None) -> dict:
    """What `hgdagger eval` prints and a checkpoint keeps: the run's settings and its summary."""
    return {"policy": policy, "task": ",".join(summary.tasks) or config.task, "seed": seed,
            "crumple": config.crumple, "perturb": perturb, "image_size": [config.image_height, config.image_width],
            "commit": commit, **summary.to_dict()}


def evaluate_checkpoint(checkpoint, config: SceneConfig, episodes: int, seed: int, perturb: float = 0.0,
                        progress: Callable[[EpisodeResult], None] | None = None, commit: int | None = None,
                        tasks: tuple[str, ...] = ()) -> dict:
    """`evaluate` a checkpoint folder (chunks executed synchronously, `commit` planned actions kept at each
    replan; None: the policy's default) and keep the summary in its folder. `seeds_in_training` counts the
    episodes whose seed the checkpoint trained on (not held out), on any task."""
    from hgdagger.policy_controller import PolicyController
    from hgdagger.rounds import save_evaluation, training_seeds

    controller = PolicyController(checkpoint, commit=commit)  # a bad commit is refused before any episode
    if controller.policy.cfg.lane == "state":
        config = replace(config, cameras=())  # it sees no camera: render none
    summary = evaluate(config, lambda: controller, episodes, seed, perturb, progress=progress, tasks=tasks)
    result = evaluation_record(str(checkpoint), config, seed, perturb, summary, commit=controller.commit)
    trained = training_seeds(Path(checkpoint)) & set(range(seed, seed + episodes))
    result["seeds_in_training"] = len(trained) * len(summary.tasks)
    save_evaluation(checkpoint, result)
    return result
