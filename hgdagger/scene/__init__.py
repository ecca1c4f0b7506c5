"""The MuJoCo folding scene: MJCF builder, garments and tasks, grasp model, cameras, success metric."""

import os

# Headless rendering: MuJoCo picks its OpenGL backend when first imported, so this must precede it.
os.environ.setdefault("MUJOCO_GL", "egl")

from hgdagger.scene.config import SceneConfig  # noqa: E402
from hgdagger.scene.garments import TASKS, Task, get_task  # noqa: E402
from hgdagger.scene.observation import STATE_DIM, STATE_NAMES, Observation  # noqa: E402
from hgdagger.scene.sim import FoldingScene, StepInfo  # noqa: E402

__all__ = ["TASKS", "STATE_DIM", "STATE_NAMES", "FoldingScene", "Observation", "SceneConfig", "StepInfo",
           "Task", "get_task"]
