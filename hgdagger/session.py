"""The gated control loop of HG-DAgger (paper Sec. 3.4): a_exec = g·a_H + (1 − g)·a_θ.

A `Session` owns the scene, the policy (its chunk executor inside), the operator and the recorder. Every
state change is a plain method — `take_over`, `release`, `reset`, `mark_failure`, `close_round` — and
`tick()` runs one control step, so the browser UI and the simulated operator drive the same code (from one
thread: the UI queues its callbacks for the loop).

Handover: on take-over the operator starts from the joint targets last sent, so the arm does not jump; on
release the policy's stale chunk (and any inference in flight) is dropped and the policy restarts from a
fresh observation, holding the pose until its first chunk arrives. Episodes end on success, time limit or
blow-up (or `mark_failure` / `reset`), are logged by the recorder, and the next starts with the next seed and
the policy in control. Only steps with g = 1 become frames; every episode gets a row.

`set_task` changes the garment from the next episode on: the session then builds the new task's scene (its
`scene` is another object from then on) and records its episodes under the new task's instruction (unless
reworded after the switch).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from hgdagger.scene.garments import get_task
from hgdagger.scene.observation import Observation
from hgdagger.scene.sim import FoldingScene, StepInfo
from hgdagger.store.recorder import Recorder


class Policy(Protocol):
    name: str

    def reset(self, scene: FoldingScene) -> None: ...

    def action(self, scene: FoldingScene, observe: Callable[[], Observation] | None = None) -> np.ndarray: ...


class Operator(Protocol):
    name: str

    def start_episode(self) -> None: ...

    def take_control(self, scene: FoldingScene) -> None: ...

    def action(self, scene: FoldingScene) -> np.ndarray: ...

    def release(self) -> None: ...


@dataclass(frozen=True)
class SessionStatus:
    """What the live panel shows. Round totals include the round's earlier episodes and the current one."""

    round: int | None
    policy: str
    operator: str
    task: str  # the garment being folded
    stage: str  # "stage k of n", the first not laid yet
    next_task: str  # the garment of the next episode
    episode: int
    seed: int
    t: float
    gate: bool
    takeovers: int
    round_episodes: int
    round_takeovers: int
    round_steps: int
    round_human_steps: int
    last_episode: str

    @property
    def intervention_rate(self) -> float:
        return self.round_human_steps / self.round_steps if self.round_steps else 0.0


class Session:
    def __init__(self, scene: FoldingScene, policy: Policy, operator: Operator, recorder: Recorder | None = None,
                 seed: int = 0, round_number: int | None = None) -> None:
        self.scene, self.policy, self.operator, self.recorder = scene, policy, operator, recorder
        self.round = round_number
        self.gate = False
        self.next_seed = seed
        self.frame: Observation | None = None  # the last rendered observation (camera feeds)
        self.last_action: np.ndarray | None = None  # the action the last tick executed
        self.last_info: StepInfo | None = None
        self.last_episode = ""
        self.results: list[dict] = []
        self.instruction = scene.instruction  # applied from the next episode on (see set_instruction)
        self.task = scene.task.name  # likewise (see set_task)
        self._episode = -1
        self._takeovers = self._steps = self._human_steps = 0
        self._round = self._round_totals()
        self.start_episode()

    def _round_totals(self) -> dict[str, int]:
        if self.recorder is None or self.round is None:
            return {"episodes": 0, "takeovers": 0, "steps": 0, "human_steps": 0}
        table = self.recorder.dataset.episode_table(self.round)
        return {"episodes": len(table["steps"]), "takeovers": int(np.sum(table["takeovers"])),
                "steps": int(np.sum(table["steps"])), "human_steps": int(np.sum(table["human_steps"]))}

    # -- state changes -------------------------------------------------------------------------------------
    def start_episode(self, seed: int | None = None) -> None:
        seed = self.next_seed if seed is None else seed
        self.next_seed = seed + 1
        if self.task != self.scene.task.name:
            config = replace(self.scene.config, task=self.task)
            self.scene.close()
            self.scene = FoldingScene(config)
        self.scene.reset(seed)
        self.scene.instruction = self.instruction
        self.gate, self.last_info = False, None
        self._takeovers = self._steps = self._human_steps = 0
        self.policy.reset(self.scene)
        self.operator.start_episode()
        self._episode = self.recorder.begin_episode(seed, self.instruction) if self.recorder else \
            self._episode + 1

    def take_over(self) -> None:
        if not self.gate:
            self.operator.take_control(self.scene)
            self.gate = True
            self._takeovers += 1

    def release(self) -> None:
        if self.gate:
            self.gate = False
            self.operator.release()
            self.policy.reset(self.scene)  # drop the stale chunk; infer afresh from the corrected state

    def set_instruction(self, text: str) -> None:
        """Reword the instruction the policy gets and the episodes are recorded with, from the next episode."""
        self.instruction = " ".join(text.split()) or self.scene.task.instruction

    def set_task(self, name: str) -> None:
        """Fold task `name` from the next episode on, told its own instruction (an unknown name: UsageError)."""
        task = get_task(name)
        self.task, self.instruction = task.name, task.instruction

    def mark_failure(self) -> None:
        """End the episode as failed (the operator judged it lost) and start the next."""
        self._abandon("marked failed")

    def reset(self) -> None:
        """Abandon the episode (logged, not folded) and start the next seed."""
        self._abandon("reset")

    def _abandon(self, note: str) -> None:
        if self._steps:
            self._end(success=False, note=note)
        elif self.recorder is not None:
            self.recorder.discard_episode()  # not a single step yet: it leaves no row
        self.start_episode()

    def close_round(self) -> int | None:
        """End the running episode (logged, not folded), commit and stop recording; returns the round closed."""
        closed = self.round
        if self.recorder is not None:
            self._stop_recording("round closed")
            self.round = None
            self.start_episode()
        return closed

    def switch(self, policy: Policy, recorder: Recorder | None, round_number: int | None,
               seed: int | None = None) -> None:
        """Go on with `policy`, recording into `round_number` (e.g. after the round was closed and trained on),
        from a fresh episode (with `seed`, else the next)."""
        if self.recorder is not None:
            self._stop_recording("policy switched")
        self.policy, self.recorder, self.round = policy, recorder, round_number
        self._round = self._round_totals()
        self.start_episode(seed)

    # -- the loop ------------------------------------------------------------------------------------------
    def tick(self, render: bool = False) -> StepInfo:
        """One control step; `render` also renders the cameras (for the feeds) if nothing else needed them."""
        scene, obs = self.scene, None

        def observe() -> Observation:
            nonlocal obs
            if obs is None:
                obs = scene.observe()
            return obs

        if self.gate:
            action = self.operator.action(scene)
            observe()
        else:
            action = self.policy.action(scene, observe)
        if render:
            observe()
        if self.recorder is not None:
            self.recorder.add_step(obs if self.gate else None, action, self.gate)
        self.last_action = action
        self._steps += 1
        self._human_steps += int(self.gate)
        if obs is not None:
            self.frame = obs
        info = self.last_info = scene.step(action)
        if info.done:
            success = info.outcome.success and info.failure is None
            self._end(success, note=f"folded at {info.t:.1f} s" if success else (info.failure or "failed"))
            self.start_episode()
        return info

    def _end(self, success: bool, note: str) -> None:
        duration = self.scene.t if success else self.scene.task.time_limit
        row = {"seed": self.scene.seed, "steps": self._steps, "human_steps": self._human_steps,
               "takeovers": self._takeovers, "success": success, "duration": duration}
        if self.recorder is not None:
            row = self.recorder.end_episode(success, duration)
        self.results.append(row)
        self.last_episode = f"episode {self._episode} (seed {self.scene.seed}): {note}"
        r = self._round
        r["episodes"] += 1
        r["steps"], r["human_steps"] = r["steps"] + self._steps, r["human_steps"] + self._human_steps
        r["takeovers"] += self._takeovers
        self._takeovers = self._steps = self._human_steps = 0
        if self.gate:
            self.gate = False
            self.operator.release()

    def status(self) -> SessionStatus:
        r = self._round
        stages = len(self.scene.task.stages)
        stage = (self.last_info.outcome.stage if self.last_info is not None else 0) + 1
        return SessionStatus(
            round=self.round, policy=self.policy.name, operator=self.operator.name, task=self.scene.task.name,
            stage=f"stage {stage} of {stages}", next_task=self.task, episode=self._episode,
            seed=int(self.scene.seed or 0), t=self.scene.t, gate=self.gate, takeovers=self._takeovers,
            round_episodes=r["episodes"], round_takeovers=r["takeovers"] + self._takeovers,
            round_steps=r["steps"] + self._steps, round_human_steps=r["human_steps"] + self._human_steps,
            last_episode=self.last_episode,
        )

    def _stop_recording(self, note: str) -> None:
        if self._steps:
            self._end(success=False, note=note)
        else:
            self.recorder.discard_episode()  # begun, not a single step: it leaves no row
        self.recorder.close()
        self.recorder = None

    def close(self) -> None:
        """Log the running episode if it has steps, then commit what was recorded."""
        if self.recorder is not None:
            self._stop_recording("session closed")
