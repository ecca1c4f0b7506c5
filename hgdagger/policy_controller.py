"""The trained policy as a controller for headless episodes: chunks from the cameras, executed in order.

Headless evaluation is not real time, so it runs synchronously: a fresh chunk every `replan_every` (5)
ticks from the current observation (the executor's `sync` mode, without a thread). Observations are
rendered only when a chunk is requested. Joint targets move at most `joint_speed` rad/s (as the expert's
IK does): a policy's chunk may start far from the current pose, and a jump of a radian in one tick would
slam the arm (and blow up the simulation).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hgdagger.errors import UsageError
from hgdagger.scene.sim import FoldingScene
from policy import sample_actions
from policy.checkpoint import load_checkpoint


class PolicyController:
    def __init__(self, checkpoint: Path, replan_every: int = 5, joint_speed: float = 3.0) -> None:
        if not (checkpoint / "model.safetensors").exists():
            raise UsageError(f"no checkpoint at {checkpoint} (model.safetensors is missing); train one with "
                             "`hgdagger train`.")
        torch.set_grad_enabled(False)
        self.policy = load_checkpoint(checkpoint)
        self.replan_every, self.joint_speed = replan_every, joint_speed
        self.last: np.ndarray | None = None
        self.chunk: np.ndarray | None = None
        self.index = 0
        self.rejected = 0
        self.generator = torch.Generator().manual_seed(0)

    def reset(self, scene: FoldingScene) -> None:
        self.chunk, self.index, self.last = None, 0, scene.qpos()
        # The flow's noise is drawn from the episode's seed, so an evaluation is reproducible.
        self.generator = torch.Generator().manual_seed(int(scene.seed or 0))

    def action(self, scene: FoldingScene) -> np.ndarray:
        if self.chunk is None or self.index >= self.replan_every:
            obs = scene.observe()
            images = torch.from_numpy(np.stack([obs.images[c] for c in self.policy.cfg.cameras])[None])
            state = torch.from_numpy(obs.qpos.astype(np.float32))[None]
            cfg = self.policy.cfg
            noise = torch.randn(1, cfg.horizon, cfg.action_dim, generator=self.generator)
            chunk = sample_actions(self.policy, images, [obs.instruction], state, noise=noise)[0]
            chunk = chunk.numpy().astype(np.float64)
            if np.all(np.isfinite(chunk)):
                self.chunk, self.index = chunk, 0
            else:
                self.rejected += 1  # keep executing the previous chunk (or hold) rather than send NaN
                if self.chunk is None:
                    return scene.qpos()
        target = self.chunk[min(self.index, len(self.chunk) - 1)]
        self.index += 1
        step = self.joint_speed / scene.config.control_hz
        joints = np.r_[0:6, 7:13]  # grippers may open or close at once
        action = target.copy()
        action[joints] = np.clip(target[joints], self.last[joints] - step, self.last[joints] + step)
        self.last = action
        return action
