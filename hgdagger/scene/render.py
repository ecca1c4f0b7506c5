"""Headless camera rendering (EGL by default, no shadows) of the scene's three views."""

from __future__ import annotations

import mujoco
import numpy as np


class Cameras:
    """Renders named cameras of one model into (H, W, 3) uint8 arrays."""

    def __init__(self, model: mujoco.MjModel, names: tuple[str, ...], height: int, width: int) -> None:
        self.names = names
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        self.option = mujoco.MjvOption()
        self.option.flags[mujoco.mjtVisFlag.mjVIS_CONTACTPOINT] = 0

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        images = {}
        for name in self.names:
            self.renderer.update_scene(data, camera=name, scene_option=self.option)
            images[name] = self.renderer.render()
        return images

    def close(self) -> None:
        self.renderer.close()
