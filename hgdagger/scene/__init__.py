"""The MuJoCo folding scene: MJCF builder, garments and tasks, grasp model, cameras, success metric."""

from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import TASKS, Task, get_task, parse_tasks
from hgdagger.scene.observation import STATE_DIM, STATE_NAMES, Observation
from hgdagger.scene.sim import FoldingScene, StepInfo, task_scenes

__all__ = ["TASKS", "STATE_DIM", "STATE_NAMES", "FoldingScene", "Observation", "SceneConfig", "StepInfo",
           "Task", "get_task", "parse_tasks", "task_scenes"]
