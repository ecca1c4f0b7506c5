"""Mirror of the MuJoCo scene in viser: one mesh per robot link, the cloth as one mesh, the camera feeds.

The camera feeds are one picture (`mosaic`): the first camera (top) at full size, the others side by side
below it, so that all three fit at the top of the panel on a 1280x720 window without scrolling.

Without a GPU the browser renders WebGL in software on the same CPU the simulation needs, and the cost of a
frame is in its pixels: standard (PBR) materials, shadows and image-based lighting each multiply it, and
a slow frame also delays the camera feeds. So the links use cheap toon materials, there are no shadows and
no environment map, and each frame only moves the link nodes (their meshes are sent once). Every cloth size
of the scene is its own compiled model, but they share the robot's bodies and the cloth's vertex layout, so
one view built for the first model mirrors them all; another garment (a new scene) is sent anew.
"""

from __future__ import annotations

from collections import defaultdict

import mujoco
import numpy as np
import viser
from mjviser.conversions import merge_geoms

from hgdagger.scene import FoldingScene

VISIBLE_GROUPS = 2  # geom groups 0..2 are visual; the collision copies sit in group 3


def mosaic(images: dict[str, np.ndarray]) -> np.ndarray:
    """The camera views (equal sizes, H x W x 3) as one picture: the first at full size, the others below it
    side by side, each shrunk to 1/(n - 1) of its width and height."""
    first, *rest = images.values()
    if not rest:
        return first
    h, w, _ = first.shape
    k = len(rest)
    if h % k == 0 and w % k == 0:  # an average of k x k pixels
        small = [im.reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3)).astype(np.uint8) for im in rest]
    else:
        rows, cols = np.arange(h // k) * k, np.arange(w // k) * k
        small = [im[rows][:, cols] for im in rest]
    row = np.concatenate(small, axis=1)
    row = np.pad(row, ((0, 0), (0, w - row.shape[1]), (0, 0)))
    return np.concatenate([first, row], axis=0)


def _rgb(model: mujoco.MjModel, geom: int) -> tuple[int, int, int]:
    mat = model.geom_matid[geom]
    rgba = model.mat_rgba[mat] if 0 <= mat < model.nmat else model.geom_rgba[geom]
    return tuple(int(c) for c in np.clip(rgba[:3], 0, 1) * 255)


class SceneView:
    """Builds the 3D scene and the camera images; `update(scene, images)` refreshes them (for every client)."""

    def __init__(self, server: viser.ViserServer, scene: FoldingScene) -> None:
        self.server = server
        server.scene.configure_default_lights(cast_shadow=False)
        server.scene.configure_environment_map(None)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.0, -0.45, 0.85)
        server.initial_camera.look_at = (0.0, 0.55, 0.05)
        self.sent: list[viser.MeshHandle] = []  # every mesh of the scene shown
        self.show(scene)
        obs = scene.observe()
        self.cameras = tuple(obs.images)
        first, *rest = self.cameras
        label = f"{first}; below: {', '.join(rest)}" if rest else first
        self.feed = server.gui.add_image(mosaic(obs.images), label=label, format="jpeg", jpeg_quality=80, order=0.5)

    def show(self, scene: FoldingScene) -> None:
        """Send the robot's links and the cloth of `scene` (again after a change of garment: its model differs)."""
        for handle in self.sent:
            handle.remove()
        self.scene, server = scene, self.server
        m = scene.model
        geoms = defaultdict(list)
        for g in range(m.ngeom):
            if m.geom_group[g] <= VISIBLE_GROUPS:
                geoms[int(m.geom_bodyid[g])].append(g)
        self.links: dict[int, viser.MeshHandle] = {}
        handles = []
        for body, ids in geoms.items():
            mesh = merge_geoms(m, ids)
            handle = server.scene.add_mesh_simple(
                f"/robot/{body}", mesh.vertices.astype(np.float32),
                mesh.faces.astype(np.uint32), color=_rgb(m, ids[0]), material="toon3",
                position=scene.data.xpos[body], wxyz=scene.data.xquat[body],
            )
            handles.append(handle)
            # One level under /robot, not the kinematic tree: viser poses a child in its parent's frame.
            if m.body_weldid[body] != 0:  # links that move; welded to the world ones stay as sent
                self.links[body] = handle
        faces = scene.cloth_faces()
        rgba = (np.asarray(m.flex_rgba[0][:3]) * 255).astype(np.uint8)
        self.cloth = server.scene.add_mesh_simple(
            "/cloth", scene.data.flexvert_xpos.astype(np.float32), faces.astype(np.uint32),
            color=tuple(int(c) for c in rgba), material="toon3", side="double",
        )
        self.sent = [*handles, self.cloth]

    def update(self, scene: FoldingScene, images: dict[str, np.ndarray] | None, mirror: bool = True) -> None:
        if scene is not self.scene:  # another garment: another model
            self.show(scene)
        d = scene.data
        with self.server.atomic():
            if mirror:
                for body, handle in self.links.items():
                    handle.position, handle.wxyz = d.xpos[body], d.xquat[body]
                self.cloth.vertices = d.flexvert_xpos.astype(np.float32)
            if images is not None:
                self.feed.image = mosaic(images)
        self.server.flush()
