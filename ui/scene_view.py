"""Mirror of the MuJoCo scene in viser: robot links through mjviser, the cloth as one mesh, camera feeds.

Every cloth size of the scene is its own compiled model, but they share the robot's bodies and the cloth's
vertex layout, so one view built for the first model mirrors them all.
"""

from __future__ import annotations

import mujoco
import numpy as np
import viser
from mjviser import ViserMujocoScene

from hgdagger.scene import FoldingScene


class SceneView:
    """Builds the 3D scene and the camera images; `update(scene, images)` refreshes them (for every client)."""

    def __init__(self, server: viser.ViserServer, scene: FoldingScene) -> None:
        self.server = server
        self.mirror = ViserMujocoScene(server, scene.model, num_envs=1)
        self.mirror.camera_tracking_enabled = False
        faces = scene.cloth_faces()
        rgba = (np.asarray(scene.model.flex_rgba[0][:3]) * 255).astype(np.uint8)
        self.cloth = server.scene.add_mesh_simple(
            "/cloth", scene.data.flexvert_xpos.astype(np.float32), faces.astype(np.uint32),
            color=tuple(int(c) for c in rgba), side="double", flat_shading=False,
        )
        obs = scene.observe()
        server.initial_camera.position = (0.0, -0.45, 0.85)
        server.initial_camera.look_at = (0.0, 0.55, 0.05)
        with server.gui.add_folder("Cameras", order=10):
            self.images = {
                name: server.gui.add_image(image, label=name, format="jpeg", jpeg_quality=80)
                for name, image in obs.images.items()
            }

    def update(self, scene: FoldingScene, images: dict[str, np.ndarray] | None) -> None:
        with self.server.atomic():
            mujoco.mj_kinematics(scene.model, scene.data)
            self.mirror.update_from_mjdata(scene.data)
            self.cloth.vertices = scene.data.flexvert_xpos.astype(np.float32)
            if images is not None:
                for name, image in images.items():
                    self.images[name].image = image
        self.server.flush()
