"""Success and progress of a fold, computed from cloth vertex positions alone (plain arrays in, values out).

A fold succeeds when, with both grippers released and the whole cloth on the table:
- every grasped corner lies within `task.tolerance` (xy) of the corner it was laid onto, and low (on it);
- the corners laid onto lie within `task.drift` of their place in the reference layout;
- the folded edge kept `task.width_kept` of its reference width (a fold that drags and narrows fails).
The last two catch folds that "hit the targets" by dragging the far edge along. The reference layout is
the cloth lying flat where the episode's seed put it (the scene keeps it; with a crumple drop it is the
flat layout above which the cloth was dropped), so the judgement does not depend on who moved the cloth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgdagger.scene.garments import Task
from hgdagger.scene.mjcf import CLOTH_CENTER, TABLE_HALF, TABLE_Y

LAID_HEIGHT = 0.03  # m; a laid corner is at most this high above the table (two layers plus slack)


@dataclass(frozen=True)
class FoldOutcome:
    """success: bool; progress in [0, 1]; errors: per move, xy distance (m) of the corner to its target."""

    success: bool
    progress: float
    errors: tuple[float, ...]
    drift: float
    width_ratio: float
    on_table: bool


def on_table(verts: np.ndarray) -> bool:
    """Whether all vertices (N, 3) are above the table top's footprint and not below it."""
    hx, hy = TABLE_HALF
    x, y, z = verts[:, 0], verts[:, 1], verts[:, 2]
    return bool(np.all((np.abs(x) <= hx) & (np.abs(y - TABLE_Y) <= hy) & (z > -0.02)))


def fold_outcome(task: Task, verts: np.ndarray, reference: np.ndarray, holding: bool) -> FoldOutcome:
    """Judge the cloth state `verts` (N, 3) against the flat `reference` layout (N, 3)."""
    g = task.garment
    errors, closeness, drift = [], [], 0.0
    laid = True
    for move in task.moves:
        a, b = g.vertex(g.corner(move.grasp)), g.vertex(g.corner(move.onto))
        err = float(np.linalg.norm(verts[a, :2] - verts[b, :2]))
        err0 = max(float(np.linalg.norm(reference[a, :2] - reference[b, :2])), 1e-6)
        errors.append(err)
        closeness.append(float(np.clip(1.0 - err / err0, 0.0, 1.0)))
        laid &= bool(verts[a, 2] < LAID_HEIGHT)
        drift = max(drift, float(np.linalg.norm(verts[b, :2] - reference[b, :2])))
    targets = sorted({g.vertex(g.corner(m.onto)) for m in task.moves})
    width_ratio = 1.0
    if len(targets) >= 2:
        now = np.linalg.norm(verts[targets[0], :2] - verts[targets[-1], :2])
        before = max(float(np.linalg.norm(reference[targets[0], :2] - reference[targets[-1], :2])), 1e-6)
        width_ratio = float(now / before)
    table = on_table(verts)
    success = (
        not holding
        and table
        and laid
        and max(errors) <= task.tolerance
        and drift <= task.drift
        and width_ratio >= task.width_kept
    )
    progress = 1.0 if success else min(float(np.mean(closeness)), 0.99)
    return FoldOutcome(success, progress, tuple(errors), drift, width_ratio, table)


def flat_grid(task: Task, scale: float = 1.0, yaw: float = 0.0, offset: tuple[float, float] = (0.0, 0.0),
              height: float = 0.006) -> np.ndarray:
    """Vertex positions (N, 3) of the garment lying flat: scaled, turned by `yaw` and shifted by `offset`."""
    g = task.garment
    nx, ny = g.count
    xs = (np.arange(nx) / (nx - 1) - 0.5) * g.size[0] * scale
    ys = (np.arange(ny) / (ny - 1) - 0.5) * g.size[1] * scale
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * gx - s * gy + CLOTH_CENTER[0] + offset[0]
    y = s * gx + c * gy + CLOTH_CENTER[1] + offset[1]
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, height)], axis=1)


def folded_grid(task: Task, flat: np.ndarray, layer: float = 0.01) -> np.ndarray:
    """The ideal result of the task's moves on a flat grid: each grasped edge row laid onto its target row.

    For a two-move fold in half along y (the towel), mirrors the front half of the grid over the middle.
    """
    g = task.garment
    nx, ny = g.count
    grid = flat.reshape(nx, ny, 3).copy()
    for j in range(ny // 2):
        grid[:, j, :2] = grid[:, ny - 1 - j, :2]
        grid[:, j, 2] += layer
    return grid.reshape(-1, 3)
