"""The browser operator's arms: per-arm pinch-point targets (dragged gizmos) and grippers, solved by IK.

`take_control(scene)` starts the targets at the robot's commanded pose, so the first joint targets equal the
last ones sent (no jump). Targets below the table are lifted by the IK (`kinematics.MIN_HEIGHT`), joint
limits hold through mink's configuration limit, and joints move at most the IK's `joint_speed`.
Methods are called from the control thread only (the UI queues them).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hgdagger.kinematics import BimanualIK, PinchTarget
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.mjcf import ARMS
from hgdagger.scene.observation import GRIPPER_INDEX
from hgdagger.scene.sim import FoldingScene


class TeleopOperator:
    name = "browser"

    def __init__(self, scene_config: SceneConfig | None = None) -> None:
        self.ik = BimanualIK(scene_config)
        self.targets: dict[str, PinchTarget] = {}

    def start_episode(self) -> None:
        self.targets = {}

    def take_control(self, scene: FoldingScene) -> None:
        self.ik.set_joints(scene.command)
        self.ik.posture.set_target(self.ik.q)  # hold the current posture, do not drift home
        self.targets = {arm: PinchTarget(*self.ik.pinch_pose(arm), float(scene.command[GRIPPER_INDEX[arm]]))
                        for arm in ARMS}

    def move(self, arm: str, position: np.ndarray, rotation: np.ndarray) -> None:
        """Aim `arm`'s pinch point at `position` (3,) m with gripper `rotation` (3, 3)."""
        if arm in self.targets:
            self.targets[arm] = replace(self.targets[arm], position=np.asarray(position, float),
                                        rotation=np.asarray(rotation, float))

    def grip(self, arm: str, opening: float) -> None:
        """Set `arm`'s gripper opening in [0, 1] (0 closed)."""
        if arm in self.targets:
            self.targets[arm] = replace(self.targets[arm], opening=float(np.clip(opening, 0.0, 1.0)))

    def action(self, scene: FoldingScene) -> np.ndarray:
        if not self.targets:
            self.take_control(scene)
        return self.ik.solve(self.targets, dt=1.0 / scene.config.control_hz)

    def poses(self, scene: FoldingScene) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per arm, (position, rotation) where a gizmo should sit: the target while in control, else the robot's."""
        if self.targets:
            return {arm: (t.position, t.rotation) for arm, t in self.targets.items()}
        self.ik.set_joints(scene.command)
        return {arm: self.ik.pinch_pose(arm) for arm in ARMS}

    def release(self) -> None:
        self.targets = {}
