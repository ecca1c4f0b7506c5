"""A trained checkpoint as a controller: action chunks from the cameras (or, in the state lane, the joint state
and garment keypoints), run through the ChunkExecutor.

Headless evaluation is not real time, so it runs in the executor's `sync` mode: a new chunk every
`replan_every` (5) ticks from the current observation, rendered only when a chunk is requested, whose first
`commit` actions are the ones the current chunk had planned (by default the policy's longest trained RTC
delay, 20 ticks). Each action is then drawn once and kept, rather than redrawn every few ticks: a policy
without memory that redraws its plan at every replan closes its grippers too early and lets go too short
(docs/policy.md measures it). The live session runs the same controller in `rtc` mode (inference on its
own thread, the committed prefix covering at least the measured latency). Joint
targets move at most `joint_speed` rad/s (as the expert's IK does): a chunk may start far from the current
pose, and a jump of a radian in one tick would slam the arm (and blow up the simulation).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from hgdagger.errors import UsageError
from hgdagger.executor import ChunkExecutor
from hgdagger.scene.observation import JOINT_INDEX, Observation
from hgdagger.scene.sim import FoldingScene
from policy import sample_actions
from policy.checkpoint import load_checkpoint, read_config


def default_commit(checkpoint: Path) -> int:
    """How many planned actions a replan keeps unless told: the longest RTC delay the policy was trained on."""
    return read_config(Path(checkpoint)).rtc_max_delay


def limit_rate(target: np.ndarray, last: np.ndarray, max_step: float) -> np.ndarray:
    """`target` with each arm joint moved at most `max_step` from `last` (grippers may open or close at once)."""
    action = np.array(target, dtype=np.float64)
    j = JOINT_INDEX
    action[j] = np.clip(action[j], last[j] - max_step, last[j] + max_step)
    return action


class PolicyController:
    def __init__(self, checkpoint: Path, mode: str = "sync", replan_every: int = 5, joint_speed: float = 3.0,
                 commit: int | None = None) -> None:
        checkpoint = Path(checkpoint)
        if not (checkpoint / "model.safetensors").exists():
            raise UsageError(f"no checkpoint at {checkpoint} (model.safetensors is missing); train one with "
                             "`hgdagger train` or `hgdagger aggregate`.")
        self.checkpoint = checkpoint
        self.policy = load_checkpoint(checkpoint)
        horizon = self.policy.cfg.horizon
        self.commit = self.policy.cfg.rtc_max_delay if commit is None else commit
        if not 0 <= self.commit < horizon:
            raise UsageError(f"commit {self.commit} must be in 0..{horizon - 1} (the policy's horizon is {horizon}).")
        self.mode, self.replan_every, self.joint_speed = mode, replan_every, joint_speed
        self.executor: ChunkExecutor | None = None
        self.last: np.ndarray | None = None
        self.generator = torch.Generator().manual_seed(0)
        # Extra noise draws per chunk, beside the one executed, to show how sure the plan is (the UI sets it while
        # the plan is drawn); their noise has its own stream, so the executed chunks stay those drawn without.
        self.spread_draws = 0
        self._spread_generator = torch.Generator().manual_seed(1)
        self._seeded_for: int | None = None
        self.chunk_times: deque[float] = deque(maxlen=1000)  # observation time (s) of each chunk requested
        self._infer_lock = threading.Lock()  # a dropped request may still run while a fresh one starts

    @property
    def name(self) -> str:
        return str(self.checkpoint)

    def _infer(self, obs: Observation, committed: np.ndarray | None) -> np.ndarray:
        cfg = self.policy.cfg
        observation = torch.from_numpy(np.stack([obs.images[c] for c in cfg.cameras])[None] if cfg.lane == "image"
                                       else obs.keypoints.astype(np.float32).reshape(1, -1))
        state = torch.from_numpy(obs.qpos.astype(np.float32))[None]
        prefix = None if committed is None else torch.from_numpy(committed.astype(np.float32))[None]
        self.chunk_times.append(float(obs.t))
        extra = self.spread_draws
        with self._infer_lock, torch.no_grad():
            noise = torch.randn(1, cfg.horizon, cfg.action_dim, generator=self.generator)
            if extra:
                noise = torch.cat([noise, torch.randn(extra, cfg.horizon, cfg.action_dim,
                                                      generator=self._spread_generator)])
            chunk = sample_actions(self.policy, observation, [obs.instruction], state, committed=prefix, noise=noise,
                                   draws=1 + extra)
        return (chunk if extra else chunk[0]).numpy().astype(np.float64)

    def reset(self, scene: FoldingScene) -> None:
        """Start (or restart, after a human correction) from the scene's state: any chunk in flight is dropped."""
        if self.executor is None:
            low, high = scene.action_limits()
            self.executor = ChunkExecutor(self._infer, self.mode, self.policy.cfg.horizon, low, high,
                                          replan_every=self.replan_every, hz=scene.config.control_hz,
                                          commit=self.commit)
        self.executor.reset()
        self.last = scene.command.copy()
        if scene.steps == 0 or scene.seed != self._seeded_for:
            # The flow's noise is drawn from the episode's seed, so an evaluation is reproducible.
            with self._infer_lock:
                self.generator = torch.Generator().manual_seed(int(scene.seed or 0))
            self._seeded_for = scene.seed

    def action(self, scene: FoldingScene, observe: Callable[[], Observation] | None = None) -> np.ndarray:
        if self.executor is None or self.last is None:
            self.reset(scene)
        target = self.executor.step(observe or scene.observe)
        if target is None:  # the first chunk is still being computed: hold
            return self.last.copy()
        self.last = limit_rate(target, self.last, self.joint_speed / scene.config.control_hz)
        return self.last.copy()


def load_policy(spec: str, scene_config, mode: str = "sync"):
    """'expert', 'noisy-expert' (the expert with drifting joint errors) or a checkpoint folder."""
    from hgdagger.experts.noisy import NAME, NoisyExpert

    if spec == "expert":
        return NoisyExpert(scene_config, sigma=0.0)
    if spec == NAME:
        return NoisyExpert(scene_config)
    # Threaded (live) execution replans every 10 ticks: the committed prefix covers the latency, and the
    # inference thread leaves the control loop and the browser their share of a small machine.
    return PolicyController(Path(spec), mode=mode, replan_every=5 if mode == "sync" else 10)
