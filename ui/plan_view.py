"""The policy's plan in the 3D view: for each arm, where its pinch point goes over the next second of the chunk
the policy is executing (forward kinematics of the planned joint targets), redrawn when a new chunk arrives,
so a bad plan shows before the arm runs it. Hidden while the human drives (the policy then has no plan) and
when the operator turns it off."""

from __future__ import annotations

import numpy as np
import viser

from hgdagger.kinematics import PinchPoints
from hgdagger.scene import SceneConfig
from hgdagger.scene.mjcf import ARMS

COLORS = {"left": (30, 136, 229), "right": (216, 27, 96)}


class PlanView:
    def __init__(self, server: viser.ViserServer, config: SceneConfig, seconds: float = 1.0) -> None:
        self.fk = PinchPoints(config)
        self.ticks = max(2, round(seconds * config.control_hz))
        self.handles = {arm: server.scene.add_line_segments(f"/plan/{arm}", np.zeros((1, 2, 3), np.float32),
                                                            COLORS[arm], thickness=0.005, visible=False)
                        for arm in ARMS}
        self.chunks = -1  # the executor's chunk count when last drawn
        self.redrawn = 0
        self.paths: dict[str, np.ndarray] = {}

    def update(self, policy, shown: bool) -> None:
        """Redraw from `policy`'s executor if a new chunk has arrived; show or hide the lines."""
        executor = getattr(policy, "executor", None)
        plan = executor.plan(self.ticks) if executor is not None and executor.stats.chunks != self.chunks else None
        if plan is not None and len(plan) > 1:
            self.chunks = executor.stats.chunks
            self.paths = self.fk.path(plan)
            for arm, handle in self.handles.items():
                p = self.paths[arm].astype(np.float32)
                handle.points = np.stack([p[:-1], p[1:]], axis=1)
            self.redrawn += 1
        visible = shown and bool(self.paths)
        for handle in self.handles.values():
            if handle.visible != visible:
                handle.visible = visible
