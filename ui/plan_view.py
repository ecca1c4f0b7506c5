"""The policy's plan in the 3D view: for each arm, where its pinch point goes over the next second of the chunk
the policy is executing (forward kinematics of the planned joint targets), redrawn when a new chunk arrives,
so a bad plan shows before the arm runs it. Beside it, thin lines of the same colour show a few more noise
draws of the same chunk, and the panel says how far they spread: draws that agree mean a policy sure of its
plan, a fan of them one that is guessing. Hidden while the human drives (the policy then has no plan) and
when the operator turns it off (the extra draws then stop too)."""

from __future__ import annotations

import numpy as np
import viser

from hgdagger.kinematics import PinchPoints
from hgdagger.scene import SceneConfig
from hgdagger.scene.mjcf import ARMS

COLORS = {"left": (30, 136, 229), "right": (216, 27, 96)}
FADED = {arm: tuple(int(0.45 * c + 0.55 * 255) for c in rgb) for arm, rgb in COLORS.items()}


def segments(path: np.ndarray) -> np.ndarray:
    """(T, 3) points -> (T - 1, 2, 3) line segments."""
    p = path.astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def spread(main: dict[str, np.ndarray], others: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """arm -> the largest, over the planned ticks, mean distance (m) of the other draws' pinch points from the
    plan's (paths as PinchPoints.path gives them)."""
    return {arm: float(np.max(np.mean([np.linalg.norm(p[arm] - main[arm], axis=1) for p in others], axis=0)))
            for arm in ARMS}


class PlanView:
    def __init__(self, server: viser.ViserServer, config: SceneConfig, seconds: float = 1.0, draws: int = 4,
                 order: float = 9.0) -> None:
        self.fk = PinchPoints(config)
        self.ticks = max(2, round(seconds * config.control_hz))
        self.draws = draws  # extra noise draws per chunk while the plan is shown
        self.handles = {arm: server.scene.add_line_segments(f"/plan/{arm}", np.zeros((1, 2, 3), np.float32),
                                                            COLORS[arm], thickness=0.005, visible=False)
                        for arm in ARMS}
        self.spread_handles = {arm: server.scene.add_line_segments(f"/plan/{arm}_draws",
                                                                   np.zeros((1, 2, 3), np.float32), FADED[arm],
                                                                   thickness=0.002, visible=False)
                               for arm in ARMS}
        self.readout = server.gui.add_markdown("", order=order + 0.5)
        self.chunks = -1  # the executor's chunk count when last drawn
        self.redrawn = 0
        self.paths: dict[str, np.ndarray] = {}
        self.spread: dict[str, float] | None = None  # m, of the latest chunk drawn with its other draws

    def update(self, policy, shown: bool) -> None:
        """Redraw from `policy`'s executor if a new chunk has arrived; show or hide the lines."""
        if hasattr(policy, "spread_draws"):
            policy.spread_draws = self.draws if shown else 0
        executor = getattr(policy, "executor", None)
        plan = executor.plan(self.ticks) if executor is not None and executor.stats.chunks != self.chunks else None
        if plan is not None and len(plan) > 1:
            self.chunks = executor.stats.chunks
            self.paths = self.fk.path(plan)
            for arm, handle in self.handles.items():
                handle.points = segments(self.paths[arm])
            others = executor.alternatives(self.ticks)
            paths = [] if others is None else [self.fk.path(o) for o in others]  # forward kinematics once a draw
            self.spread = spread(self.paths, paths) if paths else None
            if self.spread is not None:
                for arm, handle in self.spread_handles.items():
                    handle.points = np.concatenate([segments(p[arm]) for p in paths])
                self.readout.content = ("Plan spread, next second: " +
                                        ", ".join(f"{arm} {100 * d:.1f} cm" for arm, d in self.spread.items()))
            self.redrawn += 1
        visible = shown and bool(self.paths)
        draws_visible = visible and self.spread is not None
        for arm, handle in self.handles.items():
            if handle.visible != visible:
                handle.visible = visible
            if self.spread_handles[arm].visible != draws_visible:
                self.spread_handles[arm].visible = draws_visible
        # Hidden, not emptied: an emptied markdown was seen to stay on the page with its last text.
        if self.readout.visible != draws_visible:
            self.readout.visible = draws_visible
