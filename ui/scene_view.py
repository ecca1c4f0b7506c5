"""Mirror of the MuJoCo scene in viser: robot links through mjviser, the cloth as one mesh, camera feeds."""

from __future__ import annotations

import mujoco
import numpy as np
import viser
from mjviser import ViserMujocoScene

from hgdagger.scene import FoldingScene


class SceneView:
    """Builds the 3D scene and the camera images for one model; `update(scene)` refreshes them."""

    def __init__(self, server: viser.ViserServer, scene: FoldingScene) -> None:
        self.server = server
        self.model = scene.model
        self.mirror = ViserMujocoScene(server, scene.model, num_envs=1)
        self.mirror.camera_tracking_enabled = False
        faces = scene.cloth_faces()
        rgba = (np.asarray(scene.model.flex_rgba[0][:3]) * 255).astype(np.uint8)
        self.cloth = server.scene.add_mesh_simple(
            "/cloth", scene.data.flexvert_xpos.astype(np.float32), faces.astype(np.uint32),
            color=tuple(int(c) for c in rgba), side="double", flat_shading=False,
        )
        obs = scene.observe()
        with server.gui.add_folder("Cameras"):
            self.images = {
                name: server.gui.add_image(image, label=name, format="jpeg", jpeg_quality=80)
                for name, image in obs.images.items()
            }

    def matches(self, scene: FoldingScene) -> bool:
        """Whether this view was built for the scene's current model (each cloth size is its own model)."""
        return scene.model is self.model

    def update(self, scene: FoldingScene, images: dict[str, np.ndarray] | None) -> None:
        with self.server.atomic():
            mujoco.mj_kinematics(scene.model, scene.data)
            self.mirror.update_from_mjdata(scene.data)
            self.cloth.vertices = scene.data.flexvert_xpos.astype(np.float32)
            if images is not None:
                for name, image in images.items():
                    self.images[name].image = image
        self.server.flush()

    def remove(self) -> None:
        self.cloth.remove()
        for handle in self.images.values():
            handle.remove()
