"""Mirror of the MuJoCo scene in viser: one mesh per robot link, the cloth as one mesh, the camera feeds.

Without a GPU the browser renders WebGL in software on the same CPU the simulation needs, and the cost of a
frame is in its pixels: standard (PBR) materials, shadows and image-based lighting each multiply it, and
a slow frame also delays the camera feeds. So the links use cheap toon materials, there are no shadows and
no environment map, and each frame only moves the link nodes (their meshes are sent once). Every cloth size
of the scene is its own compiled model, but they share the robot's bodies and the cloth's vertex layout, so
one view built for the first model mirrors them all.
"""

from __future__ import annotations

from collections import defaultdict

import mujoco
import numpy as np
import viser
from mjviser.conversions import merge_geoms

from hgdagger.scene import FoldingScene

VISIBLE_GROUPS = 2  # geom groups 0..2 are visual; the collision copies sit in group 3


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
        m = scene.model
        geoms = defaultdict(list)
        for g in range(m.ngeom):
            if m.geom_group[g] <= VISIBLE_GROUPS:
                geoms[int(m.geom_bodyid[g])].append(g)
        self.links: dict[int, viser.MeshHandle] = {}
        for body, ids in geoms.items():
            mesh = merge_geoms(m, ids)
            handle = server.scene.add_mesh_simple(
                f"/robot/{body}", mesh.vertices.astype(np.float32),
                mesh.faces.astype(np.uint32), color=_rgb(m, ids[0]), material="toon3",
                position=scene.data.xpos[body], wxyz=scene.data.xquat[body],
            )
            # One level under /robot, not the kinematic tree: viser poses a child in its parent's frame.
            if m.body_weldid[body] != 0:  # links that move; welded to the world ones stay as sent
                self.links[body] = handle
        faces = scene.cloth_faces()
        rgba = (np.asarray(m.flex_rgba[0][:3]) * 255).astype(np.uint8)
        self.cloth = server.scene.add_mesh_simple(
            "/cloth", scene.data.flexvert_xpos.astype(np.float32), faces.astype(np.uint32),
            color=tuple(int(c) for c in rgba), material="toon3", side="double",
        )
        obs = scene.observe()
        self.cameras = tuple(obs.images)
        with server.gui.add_folder("Cameras", order=10):
            self.images = {name: server.gui.add_image(image, label=name, format="jpeg", jpeg_quality=80)
                           for name, image in obs.images.items()}

    def update(self, scene: FoldingScene, images: dict[str, np.ndarray] | None, mirror: bool = True) -> None:
        d = scene.data
        with self.server.atomic():
            if mirror:
                for body, handle in self.links.items():
                    handle.position, handle.wxyz = d.xpos[body], d.xquat[body]
                self.cloth.vertices = d.flexvert_xpos.astype(np.float32)
            if images is not None:
                for name, image in images.items():
                    self.images[name].image = image
        self.server.flush()
