"""Spreading a garment that is not flat enough to fold: when to, and the path the two hands take.

A garment is spread by hanging it from the two keypoints of its back edge (`Garment.hang`, the left arm's and
the right arm's) and laying it down while drawing it out: the hands rise, until the garment hangs clear of
the table, and move over the place where its front edge lies when flat; then they go down a straight slope
to where the back edge lies, so that the cloth touches down front first and is drawn out flat behind them, at the flat
layout the success check judges against. Plain arrays in, plain values out.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hgdagger.scene.garments import Task
from hgdagger.scene.mjcf import ARMS


class HandPath(NamedTuple):
    """Where one hand goes while spreading: from `start` (3,), over the flat front edge at the hanging
    height, down a straight slope to `end` (3,), the hang keypoint's flat place."""

    start: np.ndarray
    end: np.ndarray


def fixed_keypoints(task: Task, layouts: list[np.ndarray]) -> list[int]:
    """The keypoints (vertex ids) that no stage moves: they lie at the same place in every ideal layout."""
    g = task.garment
    ids = np.array([g.keypoint(name) for name in g.keypoints()])
    moved = np.linalg.norm(np.stack(layouts)[:, ids, :2] - layouts[0][ids, :2], axis=-1).max(axis=0)
    return ids[moved < 1e-9].tolist()


def spoilt(task: Task, verts: np.ndarray, layouts: list[np.ndarray], limit: float) -> bool:
    """Whether the garment lies too far from flat to be folded: a keypoint that no stage moves lies more than
    `limit` (m, xy) from its place (in the ideal `layouts`: flat, then after each stage). Whatever the folds
    have done, those stay put, so a fold under way or laid short is not taken for a spoilt garment."""
    fixed = fixed_keypoints(task, layouts)
    return bool(np.max(np.linalg.norm(verts[fixed, :2] - layouts[0][fixed, :2], axis=1)) > limit)


def hand_paths(task: Task, flat: np.ndarray, clearance: float) -> dict[str, HandPath]:
    """Per arm, the spreading path over the `flat` layout (N, 3): the hands hang the garment `clearance` (m)
    above the table and lay it along the direction from its middle to its hang edge."""
    g = task.garment
    hang = {arm: g.keypoint(name) for arm, name in zip(ARMS, g.hang, strict=True)}
    p, q = (flat[v, :2] for v in hang.values())
    edge = (q - p) / max(float(np.linalg.norm(q - p)), 1e-9)
    back = np.array([-edge[1], edge[0]])
    if (p + q) / 2 @ back < flat[:, :2].mean(axis=0) @ back:
        back = -back
    length = float(np.max(((p + q) / 2 - flat[:, :2]) @ back))  # how far the garment hangs below the hands
    paths = {}
    for arm, v in hang.items():
        end = flat[v].copy()
        start = np.array([*(flat[v, :2] - back * length), length + clearance])
        paths[arm] = HandPath(start, end)
    return paths
