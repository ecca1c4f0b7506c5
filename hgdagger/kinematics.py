"""Kinematics for both arms on an arms-only model: inverse (pinch-point targets -> 14 joint targets, mink) and
forward (14 joint values -> the two pinch points).

IK is used by the scripted expert and by the browser operator's gizmos; FK by the discrepancy gate and the
UI's drawing of the policy's plan. The model is the scene's MJCF without
the cloth, so the solve costs well under a millisecond per tick. Targets below the table are lifted to
`MIN_HEIGHT`, and joint limits are enforced by mink's configuration limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from hgdagger.scene.config import SceneConfig
from hgdagger.scene.mjcf import ARM_JOINTS, ARMS, build_mjcf
from hgdagger.scene.observation import HOME

MIN_HEIGHT = 0.012  # m, lowest pinch-point height: fingertips stay 4 mm above the table top
ARM_BASE = {"left": np.array([-0.469, 0.5, 0.0]), "right": np.array([0.469, 0.5, 0.0])}


def top_down(arm: str, position: np.ndarray, tilt: float = 0.0) -> np.ndarray:
    """(3, 3) gripper rotation pointing the fingers down, their closing axis across the arm's reach.

    `tilt` (rad) leans the fingers back towards the arm's base, which eases far reaches.
    """
    radial = position[:2] - ARM_BASE[arm][:2]
    r = np.array([*radial / max(np.linalg.norm(radial), 1e-6), 0.0])
    x = np.array([0.0, 0.0, -1.0]) * np.cos(tilt) + r * np.sin(tilt)
    z = r * np.cos(tilt) - np.array([0.0, 0.0, -1.0]) * np.sin(tilt)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class PinchTarget:
    """Where one gripper's pinch point should be: position (3,) m, rotation (3, 3), opening in [0, 1]."""

    position: np.ndarray
    rotation: np.ndarray
    opening: float


class BimanualIK:
    """Differential IK for both arms at once; keeps its own solution between calls (warm start)."""

    def __init__(self, config: SceneConfig | None = None, iterations: int = 3, joint_speed: float = 3.0) -> None:
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(config or SceneConfig(), None))
        self.configuration = mink.Configuration(self.model)
        self.iterations = iterations
        self.joint_speed = joint_speed  # rad/s; a large re-orientation is spread over several ticks
        self.tasks = {
            arm: mink.FrameTask(f"{arm}_pinch", "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-3)
            for arm in ARMS
        }
        self.posture = mink.PostureTask(self.model, cost=1e-3)
        self.limits = [mink.ConfigurationLimit(self.model)]
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[m.joint(f"vx300s_{s}/{j}").id] for s in ARMS for j in ARM_JOINTS])
        self._rest = self.configuration.q.copy()
        self.set_joints(HOME)
        self.posture.set_target(self.q)

    def set_joints(self, q14: np.ndarray) -> None:
        """Restart the solve from the 14-number joint state `q14` (e.g. the robot's measured pose). The other
        joints (the fingers, which the solve moves a little) start from rest too: what an earlier solve left
        there must not steer this one (it made one skirt episode blow up or not by the episode before it)."""
        self.q = self._rest.copy()
        self.q[self.qadr] = np.concatenate([q14[0:6], q14[7:13]])
        self.configuration.update(self.q)

    def pinch_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation (3, 3)) of `arm`'s pinch point in the current solution."""
        t = self.configuration.get_transform_frame_to_world(f"{arm}_pinch", "site")
        return t.translation().copy(), t.rotation().as_matrix().copy()

    def solve(self, targets: dict[str, PinchTarget], dt: float = 0.02) -> np.ndarray:
        """14 joint targets reaching `targets` (arms not named keep their pose), gripper openings included."""
        tasks: list[mink.Task] = [self.posture]
        openings = {}
        for arm in ARMS:
            if arm in targets:
                tgt = targets[arm]
                pos = np.array(tgt.position, dtype=np.float64)
                pos[2] = max(pos[2], MIN_HEIGHT)
                self.tasks[arm].set_target(
                    mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(tgt.rotation), pos)
                )
                tasks.append(self.tasks[arm])
                openings[arm] = tgt.opening
        for _ in range(self.iterations):
            vel = mink.solve_ik(self.configuration, tasks, dt, solver="daqp", damping=1e-4, limits=self.limits)
            self.configuration.integrate_inplace(vel, dt)
        step = self.joint_speed * dt
        q_all = np.clip(self.configuration.q, self.q - step, self.q + step)
        self.configuration.update(q_all)
        self.q = q_all
        q = q_all[self.qadr]
        return np.concatenate(
            [q[:6], [openings.get("left", 1.0)], q[6:], [openings.get("right", 1.0)]]
        )


class PinchPoints:
    """Forward kinematics: where each gripper's pinch point is for 14 joint values (e.g. a commanded action)."""

    def __init__(self, config: SceneConfig | None = None) -> None:
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(config or SceneConfig(), None))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[m.joint(f"vx300s_{s}/{j}").id] for s in ARMS for j in ARM_JOINTS])
        self.site = {arm: m.site(f"{arm}_pinch").id for arm in ARMS}

    def __call__(self, q14: np.ndarray) -> dict[str, np.ndarray]:
        """arm -> (3,) world position of its pinch point for the joint values `q14` (grippers ignored)."""
        q14 = np.asarray(q14, dtype=np.float64)
        self.data.qpos[self.qadr] = np.concatenate([q14[0:6], q14[7:13]])
        mujoco.mj_kinematics(self.model, self.data)
        return {arm: self.data.site_xpos[i].copy() for arm, i in self.site.items()}

    def path(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """arm -> (T, 3) pinch points along a chunk of actions (T, 14)."""
        points = [self(a) for a in actions]
        return {arm: np.stack([p[arm] for p in points]) for arm in ARMS}
