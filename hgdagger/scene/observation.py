"""What the policy and the operators see, and the 14-number ALOHA layout of states and actions.

Layout (as in ACT / gym-aloha): per arm six joint positions (rad) then one normalised gripper opening in
[0, 1] (0 closed, 1 open); left arm first. Actions are joint-position targets in the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgdagger.scene.mjcf import ARM_JOINTS, ARMS, FINGER_RANGE

STATE_DIM = 14
STATE_NAMES: tuple[str, ...] = tuple(
    f"{side}_{joint}" for side in ARMS for joint in (*ARM_JOINTS, "gripper")
)
GRIPPER_INDEX = {"left": 6, "right": 13}
JOINT_INDEX = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12])  # the twelve arm joints, grippers left out
# Reset pose of each arm (rad), gym-aloha's home keyframe, gripper open.
HOME = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 1.0] * 2)


def finger_to_opening(finger: np.ndarray | float) -> np.ndarray:
    """Left-finger slide position (m) -> normalised opening in [0, 1]."""
    lo, hi = FINGER_RANGE
    return np.clip((np.asarray(finger) - lo) / (hi - lo), 0.0, 1.0)


def opening_to_finger(opening: np.ndarray | float) -> np.ndarray:
    """Normalised opening in [0, 1] -> left-finger slide target (m)."""
    lo, hi = FINGER_RANGE
    return lo + np.clip(np.asarray(opening), 0.0, 1.0) * (hi - lo)


@dataclass(frozen=True)
class Observation:
    """One control step's observation.

    images: camera name -> (H, W, 3) uint8 (none for a scene without cameras); qpos: (14,) float64 in the
    ALOHA layout; t: seconds since reset; keypoints: (K, 3) float64 positions (m) of the garment's named
    keypoints (privileged simulator state, for the low-dimensional lane), or None where not observed.
    """

    images: dict[str, np.ndarray]
    qpos: np.ndarray
    instruction: str
    t: float
    keypoints: np.ndarray | None = None
