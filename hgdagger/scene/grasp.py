"""The grasp model: a gripper that closes on the cloth binds the nearest vertex until it opens again.

A physical pinch of a flat cloth corner is unreliable in MuJoCo (the corner slips during the carry unless
friction is raised, and fails with the CG solver), so grasping is modelled: each gripper owns one `connect`
equality, compiled inactive. When the fingers close through `BIND_OPENING` and a cloth vertex lies within
`BIND_RADIUS` of the pinch point (midway between the fingertips), the equality is pointed at that vertex's
body, anchored where the vertex is now (so nothing jumps), and switched on. When the gripper is commanded
open past `RELEASE_OPENING`, it is switched off. A `weld` would be wrong: vertex bodies cannot rotate, so it
would lock the gripper's orientation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

BIND_OPENING = 0.6  # the closing fingers bind the cloth when the opening falls through this
RELEASE_OPENING = 0.5  # a command to open past this releases the cloth
BIND_RADIUS = 0.025  # m, how far from the pinch point a vertex may be and still be caught


@dataclass
class GraspState:
    """Mutable per-arm bookkeeping: which vertex is held and the last measured opening."""

    vertex: int | None = None
    last_opening: float = 1.0


@dataclass
class GraspAssist:
    """Binds and releases cloth vertices for both grippers of one model/data pair."""

    model: mujoco.MjModel
    arms: tuple[str, ...] = ("left", "right")
    state: dict[str, GraspState] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.eq = {a: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{a}") for a in self.arms}
        self.site = {a: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"{a}_pinch") for a in self.arms}
        self.body = {a: self.model.eq_obj1id[self.eq[a]] for a in self.arms}
        self.vert_body = self.model.flex_vertbodyid.copy()
        self.reset()

    def reset(self, data: mujoco.MjData | None = None) -> None:
        self.state = {a: GraspState() for a in self.arms}
        if data is not None:
            for a in self.arms:
                data.eq_active[self.eq[a]] = 0

    def held(self, arm: str) -> int | None:
        """The vertex `arm` holds, or None."""
        return self.state[arm].vertex

    def update(self, data: mujoco.MjData, opening: dict[str, float], command: dict[str, float]) -> None:
        """Bind or release after a physics step; opening/command are normalised gripper values per arm."""
        for arm in self.arms:
            st = self.state[arm]
            if st.vertex is not None and command[arm] > RELEASE_OPENING:
                data.eq_active[self.eq[arm]] = 0
                st.vertex = None
            else:
                closing = st.last_opening >= BIND_OPENING > opening[arm] and command[arm] < RELEASE_OPENING
                if st.vertex is None and closing:
                    self._bind(data, arm)
            st.last_opening = opening[arm]

    def _bind(self, data: mujoco.MjData, arm: str) -> None:
        pinch = data.site_xpos[self.site[arm]]
        verts = data.flexvert_xpos
        dist = np.linalg.norm(verts - pinch, axis=1)
        other = [self.state[a].vertex for a in self.arms if a != arm]
        dist[[v for v in other if v is not None]] = np.inf
        v = int(np.argmin(dist))
        if dist[v] > BIND_RADIUS:
            return
        eq, body = self.eq[arm], self.body[arm]
        rot = data.xmat[body].reshape(3, 3)
        self.model.eq_obj2id[eq] = self.vert_body[v]
        self.model.eq_data[eq, 0:3] = rot.T @ (verts[v] - data.xpos[body])
        self.model.eq_data[eq, 3:6] = 0.0
        data.eq_active[eq] = 1
        self.state[arm].vertex = v
