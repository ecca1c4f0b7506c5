"""Random motion of both arms: a seeded disturbance that can bump, grab and drag the cloth.

Used to start the expert from states off its own path (`hgdagger eval --perturb 3`): each arm picks a
random waypoint over its half of the cloth area (heights down to the table) every `hold` seconds, with a
random gripper command, and moves there through IK.
"""

from __future__ import annotations

import numpy as np

from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene.mjcf import ARMS, CLOTH_CENTER
from hgdagger.scene.sim import FoldingScene

REACH = {"left": (-0.32, 0.02), "right": (-0.02, 0.32)}  # x range per arm, m
DEPTH = (-0.18, 0.18)  # y range about the cloth centre, m
HEIGHT = (0.01, 0.15)  # m


class RandomMotion:
    """Seeded random arm motion; `reset(scene)` then `action(scene)` each tick, like an expert."""

    def __init__(self, seed: int, hold: tuple[float, float] = (0.4, 1.0), speed: float = 0.4) -> None:
        self.rng = np.random.default_rng(seed)
        self.hold, self.speed = hold, speed
        self.ik = BimanualIK()
        self.pinch: dict[str, np.ndarray] = {}
        self.goal: dict[str, tuple[np.ndarray, float, float]] = {}

    def reset(self, scene: FoldingScene) -> None:
        self.ik.set_joints(scene.qpos())
        self.pinch = {a: scene.pinch(a) for a in ARMS}
        self.goal = {}

    def _waypoint(self, arm: str, t: float) -> tuple[np.ndarray, float, float]:
        x = self.rng.uniform(*REACH[arm])
        y = CLOTH_CENTER[1] + self.rng.uniform(*DEPTH)
        z = self.rng.uniform(*HEIGHT)
        opening = float(self.rng.choice([0.0, 1.0]))
        return np.array([x, y, z]), opening, t + self.rng.uniform(*self.hold)

    def action(self, scene: FoldingScene) -> np.ndarray:
        if not self.pinch:
            self.reset(scene)
        dt = 1.0 / scene.config.control_hz
        targets = {}
        for arm in ARMS:
            if arm not in self.goal or scene.t >= self.goal[arm][2]:
                self.goal[arm] = self._waypoint(arm, scene.t)
            goal, opening, _ = self.goal[arm]
            step = goal - self.pinch[arm]
            dist = np.linalg.norm(step)
            limit = self.speed * dt
            self.pinch[arm] = goal.copy() if dist <= limit else self.pinch[arm] + step * (limit / dist)
            targets[arm] = PinchTarget(self.pinch[arm], top_down(arm, self.pinch[arm]), opening)
        return self.ik.solve(targets, dt=dt)
