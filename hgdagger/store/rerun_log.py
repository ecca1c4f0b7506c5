"""Optional rerun recordings for review: one .rrd per episode with every step (gated or not).

Per step: the three camera views (JPEG), the joint state, the gate, the operator's and the policy's
actions (when there is a policy) and the cloth as a mesh. Open with `rerun path/to/episode.rrd`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class EpisodeRerun:
    """Writes one episode's .rrd file; `step(...)` per control step, `close()` at the end."""

    def __init__(self, path: Path, faces: np.ndarray, cameras: tuple[str, ...]) -> None:
        import rerun as rr

        self.rr, self.cameras = rr, cameras
        path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream("hgdagger", recording_id=path.stem)
        self.stream.save(str(path))
        self.faces = np.asarray(faces, dtype=np.uint32)

    def step(self, step: int, t: float, images: dict[str, np.ndarray], qpos: np.ndarray, cloth: np.ndarray,
             gate: bool, human: np.ndarray | None, policy: np.ndarray | None) -> None:
        rr, s = self.rr, self.stream
        s.set_time("step", sequence=step)
        s.set_time("sim_time", duration=t)
        for cam in self.cameras:
            s.log(f"cameras/{cam}", rr.Image(images[cam]).compress(jpeg_quality=80))
        s.log("state/qpos", rr.Scalars(np.asarray(qpos, dtype=np.float64)))
        s.log("gate", rr.Scalars(float(gate)))
        if human is not None:
            s.log("action/operator", rr.Scalars(np.asarray(human, dtype=np.float64)))
        if policy is not None:
            s.log("action/policy", rr.Scalars(np.asarray(policy, dtype=np.float64)))
        s.log("world/cloth", rr.Mesh3D(vertex_positions=cloth.astype(np.float32), triangle_indices=self.faces))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()
