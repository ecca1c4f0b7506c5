"""Success and progress of a fold, computed from cloth vertex positions alone (plain arrays in, values out).

A fold succeeds when, with both grippers released and the whole cloth on the table:
- every move's grasped keypoint lies within `task.tolerance` (xy) of the keypoint it was laid onto, and low
  (on it: a layer more of slack for each stage);
- the last stage's targets lie within `task.drift` of their places in the ideal folded layout, and keep
  `task.width_kept` of their spacing there (a fold that drags or narrows the piece fails);
- the piece's top-down area overlaps the ideal folded shape's by at least `task.shape_iou` (intersection
  over union), the ideal shape first moved onto the cloth by up to `task.drift` (the place is judged above).
The ideal layouts start from the flat reference layout (where the episode's seed put the garment; with a
crumple drop, the flat layout above which it was dropped) and fold it stage by stage: each move mirrors the
vertices on its grasp side across the perpendicular bisector of its grasp and target keypoints. So the
judgement does not depend on who moved the cloth. Progress counts stages: each stage adds the mean closeness
of its pairs, divided by the number of stages.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgdagger.scene.garments import Task
from hgdagger.scene.mjcf import CLOTH_CENTER, TABLE_HALF, TABLE_Y

LAID_HEIGHT = 0.03  # m; a keypoint laid in the first stage is at most this high (two layers plus slack)
LAYER = 0.015  # m; the slack each later stage adds (it lays onto more layers)
IOU_CELL = 0.004  # m; the raster cell of the top-down shape comparison


@dataclass(frozen=True)
class FoldOutcome:
    """success: bool; progress in [0, 1]; errors: per move, xy distance (m) of the keypoint to its target;
    drift, width_ratio: of the targets of the stage being folded (the last once all are laid); shape_iou:
    against the ideal folded shape, computed only once every other condition holds (else None); stage: the
    stage being folded (0: the first; the last once all are laid)."""

    success: bool
    progress: float
    errors: tuple[float, ...]
    drift: float
    width_ratio: float
    on_table: bool
    shape_iou: float | None = None
    stage: int = 0


def on_table(verts: np.ndarray) -> bool:
    """Whether all vertices (N, 3) are above the table top's footprint and not below it."""
    hx, hy = TABLE_HALF
    x, y, z = verts[:, 0], verts[:, 1], verts[:, 2]
    return bool(np.all((np.abs(x) <= hx) & (np.abs(y - TABLE_Y) <= hy) & (z > -0.02)))


def laid_height(stage: int) -> float:
    """How high (m) a keypoint laid in `stage` (0: the first) may lie: a layer more of slack for each stage."""
    return LAID_HEIGHT + LAYER * stage


def staged_layouts(task: Task, flat: np.ndarray, layer: float = 0.01) -> list[np.ndarray]:
    """The ideal layouts (N, 3) before each stage and after the last: `flat`, then each stage's moves applied."""
    g = task.garment
    layouts = [flat]
    for stage in task.stages:
        state = layouts[-1].copy()
        for move in stage:
            p, q = state[g.keypoint(move.grasp), :2], state[g.keypoint(move.onto), :2]
            n = (q - p) / max(float(np.linalg.norm(q - p)), 1e-9)
            side = (state[:, :2] - (p + q) / 2) @ n
            over = side < 0
            state[over, :2] -= 2 * side[over, None] * n
            state[over, 2] += layer
        layouts.append(state)
    return layouts


def fold_outcome(task: Task, verts: np.ndarray, reference: np.ndarray, holding: bool,
                 layouts: list[np.ndarray] | None = None) -> FoldOutcome:
    """Judge the cloth state `verts` (N, 3) against the flat `reference` layout (N, 3); `layouts` are its
    `staged_layouts` where the caller keeps them (the scene computes them once an episode).

    `drift` and `width_ratio` are those of the stage being folded (the first whose pairs are not all laid; the
    last once all are), against that stage's ideal layout: what the failure gate watches mid-fold."""
    g = task.garment
    layouts = staged_layouts(task, reference) if layouts is None else layouts
    errors, stage_closeness, current = [], [], None
    for k, stage in enumerate(task.stages):
        closeness, laid = [], True
        for move in stage:
            a, b = g.keypoint(move.grasp), g.keypoint(move.onto)
            err = float(np.linalg.norm(verts[a, :2] - verts[b, :2]))
            err0 = max(float(np.linalg.norm(layouts[k][a, :2] - layouts[k][b, :2])), 1e-6)
            errors.append(err)
            closeness.append(float(np.clip(1.0 - err / err0, 0.0, 1.0)))
            laid &= err <= task.tolerance and bool(verts[a, 2] < laid_height(k))
        stage_closeness.append(float(np.mean(closeness)))
        if not laid and current is None:
            current = k
    k = len(task.stages) - 1 if current is None else current
    targets = sorted({g.keypoint(m.onto) for m in task.stages[k]})
    drift = max(float(np.linalg.norm(verts[b, :2] - layouts[k][b, :2])) for b in targets)
    width_ratio = 1.0
    if len(targets) >= 2:
        now = np.linalg.norm(verts[targets[0], :2] - verts[targets[-1], :2])
        before = max(float(np.linalg.norm(layouts[k][targets[0], :2] - layouts[k][targets[-1], :2])), 1e-6)
        width_ratio = float(now / before)
    table = on_table(verts)
    success = not holding and table and current is None and drift <= task.drift and width_ratio >= task.width_kept
    iou = None
    if success:
        # Where the folded piece lies is judged above (its targets within task.drift of their ideal places):
        # the overlap judges its shape, so the ideal shape is first moved as far onto the cloth.
        iou = shape_iou(g.triangles(), verts, layouts[-1], align=task.drift)
        success = iou >= task.shape_iou
    progress = 1.0 if success else min(float(np.mean(stage_closeness)), 0.99)
    return FoldOutcome(success, progress, tuple(errors), drift, width_ratio, table, iou, k)


def _covered(tris: np.ndarray, verts: np.ndarray, lo: np.ndarray, cell: float, shape: tuple[int, int]) -> np.ndarray:
    """Which cells of a grid (`shape` cells of `cell` m from `lo`, tested at their centres) lie inside at least
    one triangle `tris` (F, 3) of `verts` seen from above; each triangle is tested over its bounding box."""
    corners = verts[tris, :2]  # (F, 3, 2)
    first = np.floor((corners.min(axis=1) - lo) / cell - 0.5).astype(int)
    span = int(np.max(np.ceil((corners.max(axis=1) - lo) / cell - 0.5).astype(int) + 1 - first, initial=0))
    steps = np.arange(span)
    i = first[:, 0, None, None] + steps[None, :, None]  # (F, span, 1): cell rows of each box
    j = first[:, 1, None, None] + steps[None, None, :]  # (F, 1, span)
    pa, pb, pc = (corners[:, k, :, None, None] for k in range(3))  # (F, 2, 1, 1)
    x, y = lo[0] + (i + 0.5) * cell - pa[:, 0], lo[1] + (j + 0.5) * cell - pa[:, 1]
    d = (pb[:, 0] - pa[:, 0]) * (pc[:, 1] - pa[:, 1]) - (pb[:, 1] - pa[:, 1]) * (pc[:, 0] - pa[:, 0])
    d = np.where(np.abs(d) < 1e-12, np.nan, d)  # a degenerate triangle covers nothing
    u = (x * (pc[:, 1] - pa[:, 1]) - y * (pc[:, 0] - pa[:, 0])) / d
    v = (y * (pb[:, 0] - pa[:, 0]) - x * (pb[:, 1] - pa[:, 1])) / d
    hit = (u >= 0) & (v >= 0) & (u + v <= 1) & (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
    inside = np.zeros(shape, dtype=bool)
    inside[np.broadcast_to(i, hit.shape)[hit], np.broadcast_to(j, hit.shape)[hit]] = True
    return inside


def shape_iou(tris: np.ndarray, verts: np.ndarray, ideal: np.ndarray, cell: float = IOU_CELL,
              align: float = 0.0) -> float:
    """Intersection over union of the top-down areas of the cloth in two states (same triangles).

    With `align` > 0 (m) the ideal area is first moved, by up to that far, so that its centroid lies on the
    cloth's: the shape alone is compared, not where it lies."""
    both = np.concatenate([verts[:, :2], ideal[:, :2]])
    lo, hi = both.min(axis=0) - align, both.max(axis=0) + align
    shape = tuple(len(np.arange(lo[k] + cell / 2, hi[k], cell)) for k in range(2))
    now, want = _covered(tris, verts, lo, cell, shape), _covered(tris, ideal, lo, cell, shape)
    if align > 0 and now.any() and want.any():
        shift = (np.argwhere(now).mean(axis=0) - np.argwhere(want).mean(axis=0)) * cell
        shift *= min(1.0, align / max(float(np.linalg.norm(shift)), 1e-12))
        want = _covered(tris, ideal + [*shift, 0.0], lo, cell, shape)
    union = int(np.sum(now | want))
    return float(np.sum(now & want)) / union if union else 0.0


def flat_layout(task: Task, scale: float = 1.0, yaw: float = 0.0, offset: tuple[float, float] = (0.0, 0.0),
                height: float = 0.006) -> np.ndarray:
    """Vertex positions (N, 3) of the garment lying flat at its place: scaled, turned by `yaw` and shifted by
    `offset`."""
    rest, (px, py) = task.garment.layout() * scale, task.garment.place
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * rest[:, 0] - s * rest[:, 1] + CLOTH_CENTER[0] + px + offset[0]
    y = s * rest[:, 0] + c * rest[:, 1] + CLOTH_CENTER[1] + py + offset[1]
    return np.stack([x, y, np.full(len(rest), height)], axis=1)


def folded_layout(task: Task, flat: np.ndarray, layer: float = 0.01) -> np.ndarray:
    """The ideal result of all the task's stages on the flat layout `flat` (N, 3)."""
    return staged_layouts(task, flat, layer)[-1]
