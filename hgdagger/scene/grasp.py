"""The grasp model: a gripper that closes on the cloth binds the nearest vertex (and the layers stacked under
it) until it opens again.

A physical pinch of a flat cloth corner is unreliable in MuJoCo (the corner slips during the carry unless
friction is raised, and fails with the CG solver), so grasping is modelled: each gripper owns `LAYERS`
`connect` equalities, compiled inactive. When the fingers close through `BIND_OPENING` and a cloth vertex
lies within `BIND_RADIUS` of the pinch point (midway between the fingertips), the first equality is pointed
at that vertex's body, anchored where the vertex is now (so nothing jumps), and switched on; the others
catch the vertices stacked with it (within `STACK_RADIUS` in xy and `STACK_DEPTH` in height), as fingers
pinch every layer of a folded garment. When the gripper is commanded open past `RELEASE_OPENING`, all are
switched off. A `weld` would be wrong: vertex bodies cannot rotate, so it would lock the gripper's
orientation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

BIND_OPENING = 0.6  # the closing fingers bind the cloth when the opening falls through this
RELEASE_OPENING = 0.5  # a command to open past this releases the cloth
BIND_RADIUS = 0.025  # m, how far from the pinch point a vertex may be and still be caught
LAYERS = 3  # vertices one pinch can hold: the caught one and up to two stacked with it
STACK_RADIUS = 0.015  # m, xy distance from the caught vertex within which another vertex is a layer
STACK_DEPTH = 0.035  # m, height difference within which it is


@dataclass
class GraspState:
    """Mutable per-arm bookkeeping: which vertex is held (the caught one, then the layers stacked with it)
    and the last measured opening."""

    vertices: tuple[int, ...] = ()
    last_opening: float = 1.0

    @property
    def vertex(self) -> int | None:
        return self.vertices[0] if self.vertices else None


@dataclass
class GraspAssist:
    """Binds and releases cloth vertices for both grippers of one model/data pair."""

    model: mujoco.MjModel
    arms: tuple[str, ...] = ("left", "right")
    state: dict[str, GraspState] = field(default_factory=dict)

    def __post_init__(self) -> None:
        name = mujoco.mjtObj.mjOBJ_EQUALITY
        self.eq = {a: [mujoco.mj_name2id(self.model, name, grasp_name(a, k)) for k in range(LAYERS)] for a in self.arms}
        self.site = {a: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, f"{a}_pinch") for a in self.arms}
        self.body = {a: self.model.eq_obj1id[self.eq[a][0]] for a in self.arms}
        self.vert_body = self.model.flex_vertbodyid.copy()
        self.reset()

    def reset(self, data: mujoco.MjData | None = None) -> None:
        self.state = {a: GraspState() for a in self.arms}
        if data is not None:
            for a in self.arms:
                data.eq_active[self.eq[a]] = 0

    def held(self, arm: str) -> int | None:
        """The vertex `arm` caught, or None."""
        return self.state[arm].vertex

    def layers(self, arm: str) -> tuple[int, ...]:
        """Every vertex `arm` holds: the caught one first, then the layers stacked with it."""
        return self.state[arm].vertices

    def update(self, data: mujoco.MjData, opening: dict[str, float], command: dict[str, float]) -> None:
        """Bind or release after a physics step; opening/command are normalised gripper values per arm."""
        for arm in self.arms:
            st = self.state[arm]
            if st.vertices and command[arm] > RELEASE_OPENING:
                data.eq_active[self.eq[arm]] = 0
                st.vertices = ()
            else:
                closing = st.last_opening >= BIND_OPENING > opening[arm] and command[arm] < RELEASE_OPENING
                if st.vertex is None and closing:
                    self._bind(data, arm)
            st.last_opening = opening[arm]

    def _bind(self, data: mujoco.MjData, arm: str) -> None:
        pinch = data.site_xpos[self.site[arm]]
        verts = data.flexvert_xpos
        dist = np.linalg.norm(verts - pinch, axis=1)
        taken = [v for a in self.arms if a != arm for v in self.state[a].vertices]
        dist[taken] = np.inf
        v = int(np.argmin(dist))
        if dist[v] > BIND_RADIUS:
            return
        # The cloth does not collide with itself, so a folded layer may lie level with or even under the
        # one it was laid on: a layer is any vertex close in xy and height, nearest first.
        near = np.linalg.norm(verts[:, :2] - verts[v, :2], axis=1)
        stacked = (near < STACK_RADIUS) & (np.abs(verts[:, 2] - verts[v, 2]) < STACK_DEPTH) & np.isfinite(dist)
        stacked[v] = False
        order = np.flatnonzero(stacked)[np.argsort(near[stacked])]
        layers = [v, *[int(u) for u in order[: LAYERS - 1]]]
        body = self.body[arm]
        rot, origin = data.xmat[body].reshape(3, 3), data.xpos[body]
        for eq, u in zip(self.eq[arm], layers, strict=False):
            self.model.eq_obj2id[eq] = self.vert_body[u]
            self.model.eq_data[eq, 0:3] = rot.T @ (verts[u] - origin)
            self.model.eq_data[eq, 3:6] = 0.0
            data.eq_active[eq] = 1
        self.state[arm].vertices = tuple(layers)


def grasp_name(arm: str, layer: int) -> str:
    """The name of `arm`'s connect equality for its `layer`-th held vertex (0: the caught one)."""
    return f"grasp_{arm}" if layer == 0 else f"grasp_{arm}_{layer}"
