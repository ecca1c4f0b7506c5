"""The scripted expert with a slowly drifting error on its joint targets: a stand-in policy that goes wrong
now and then, so that a session on a fresh machine (no trained policy yet) has something to correct.

The error is an Ornstein-Uhlenbeck process per arm joint (`sigma` rad, correlation time `tau` s), drawn
from the episode's seed; at sigma = 0.04 rad the pinch point wanders by a centimetre or two, enough to miss
a corner or stall a fold in about two episodes of three.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hgdagger.experts.folding import FoldingExpert
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.observation import JOINT_INDEX
from hgdagger.scene.sim import FoldingScene

NAME = "noisy-expert"


class NoisyExpert:
    """A policy (reset(scene), action(scene, observe)) on privileged state; sigma = 0 is the plain expert."""

    def __init__(self, scene_config: SceneConfig | None = None, sigma: float = 0.04, tau: float = 1.0) -> None:
        self.name = NAME if sigma > 0 else "expert"
        self.expert = FoldingExpert(scene_config=scene_config)
        self.sigma, self.tau = sigma, tau
        self.offset = np.zeros(len(JOINT_INDEX))
        self.rng = np.random.default_rng(0)

    def reset(self, scene: FoldingScene) -> None:
        self.expert.reset(scene)
        if scene.steps == 0:
            self.rng = np.random.default_rng(int(scene.seed or 0) + 7_919)
            self.offset[:] = 0.0

    def action(self, scene: FoldingScene, observe: Callable | None = None) -> np.ndarray:
        dt = 1.0 / scene.config.control_hz
        kick = self.rng.normal(size=self.offset.shape) * self.sigma * np.sqrt(2 * dt / self.tau)
        self.offset += -self.offset * dt / self.tau + kick
        action = self.expert.action(scene)
        action[JOINT_INDEX] += self.offset
        return action
