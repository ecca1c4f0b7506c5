"""`hgdagger demos`: the scripted expert's episodes recorded as round 0 (every step is expert-controlled)."""

from __future__ import annotations

from collections.abc import Callable
from itertools import product
from pathlib import Path

from hgdagger.experts import FoldingExpert
from hgdagger.scene import STATE_NAMES, SceneConfig, task_scenes
from hgdagger.store import Dataset, Recorder, Schema
from hgdagger.store.rerun_log import EpisodeRerun


def schema_for(config: SceneConfig) -> Schema:
    """The schema of a dataset recorded with `config`. Its keypoints are slots: slot k of a frame holds the
    k-th keypoint of that episode's garment (Garment.keypoints), so one dataset holds every garment."""
    count = len(config.episode_task().garment.keypoints())
    return Schema(fps=config.control_hz, cameras=tuple(config.cameras),
                  image_size=(config.image_height, config.image_width), state_names=STATE_NAMES,
                  action_names=STATE_NAMES, keypoint_names=tuple(f"keypoint_{k}" for k in range(count)))


def record_demos(path: Path, config: SceneConfig, episodes: int, seed: int, round_number: int = 0,
                 progress: Callable[[dict], None] | None = None, rerun: Path | None = None,
                 tasks: tuple[str, ...] = ()) -> list[dict]:
    """Record `episodes` expert episodes (seeds seed, seed+1, ...) of each of `tasks` (default: the config's
    task) into round `round_number` of `path`, the tasks mixed seed by seed; with `rerun`, also one .rrd per
    episode in that folder."""
    scenes = task_scenes(config, tasks)
    dataset = Dataset.open_or_create(path, schema_for(config))
    expert = FoldingExpert(scene_config=config)
    rows = []
    try:
        with Recorder(dataset, round_number, policy="expert") as rec:
            for i, scene in product(range(episodes), scenes):
                scene.reset(seed + i)
                expert.reset(scene)
                index = rec.begin_episode(seed + i, scene.task.instruction)
                log = None
                if rerun is not None:
                    log = EpisodeRerun(rerun / f"round_{round_number:03d}_episode_{index:05d}.rrd",
                                       scene.cloth_faces(), config.cameras)
                while True:
                    obs = scene.observe()
                    action = expert.action(scene)
                    rec.add_step(obs, action, gate=True)
                    if log is not None:
                        log.step(scene.steps, obs.t, obs.images, obs.qpos, scene.cloth(), True, action, None)
                    info = scene.step(action)
                    if info.done:
                        break
                if log is not None:
                    log.close()
                success = info.outcome.success and info.failure is None
                rows.append(rec.end_episode(success, info.t if success else scene.task.time_limit))
                if progress is not None:
                    progress(rows[-1])
    finally:
        for scene in scenes:
            scene.close()
    return rows
