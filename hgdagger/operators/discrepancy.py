"""The discrepancy gate: a simulated operator that steps in when the policy's commanded motion departs from
what the expert would do, before any failure shows, as a person watching the arms would.

Discrepancy of two actions (14 joint targets each): over both arms, the largest distance between the pinch
points they command (forward kinematics) plus `gripper_scale` times the difference of their gripper openings.
With `near` > 0 the distance counts as a person watching would weigh it: in full where it decides the fold
(the expert's pinch point at the keypoint it grasps, where it lays it, where it lets go), less the further
the expert's arm still is from that aim (weight near / (near + that distance); a path through free space
that differs but heads for the same corner is no reason to step in). The gripper term is never scaled.

- While the policy drives, the scripted expert runs in the shadow every tick on the current state: its action
  is computed, not executed (it starts from the pose handed to the policy, and its phases follow the real
  grippers and cloth); at a takeover it takes the controls (ScriptedOperator). The operator takes over once
  the discrepancy between the policy's action and the shadow's has stayed above `threshold` for `persist` s
  (reason "discrepancy"). The failure rules of the failure gate (ScriptedOperator) stay as the backstop.
- In control, the policy keeps planning in the shadow, restarted from the current state every `persist` s,
  and the operator hands back at a rest point (no gripper holding) after `min_control` s once a whole such
  window of the policy's proposals stayed within `release_ratio` x threshold of the operator's own commands
  (hysteresis, as LazyDAgger hands back below a quarter of its takeover threshold); after `max_control` s at
  the next rest point in any case. With `release_holding`, a policy that agrees is handed back mid-grasp or
  mid-carry too (a one-stage fold has no rest point between the grasp and the end, so an operator who waits
  for one keeps nearly every takeover to the end). Measured, that doubled the hand-backs but left the
  intervention rate as it was, and no round folded significantly better (docs/benchmarks.md): it is off by
  default.

The threshold is calibrated per chain, not tuned per run (`calibrate_threshold`): the round-0 policy drives
alone from seeds it was never shown (`experiment` takes them beside the demonstrations'), and each episode's
largest discrepancy held for `persist` s (what the gate would have had to exceed to take over) is noted; the
threshold is the `quantile` of those over the episodes it folded (every episode if it folded none). So a
policy that behaves as it did in its own folds is taken over in about 1 - quantile of them (from a handful of
folds, the quantile is about their largest). A quantile of the per-tick discrepancy lay inside the range of
those held maxima, so the gate took over in most folds; calibrated on the demonstrations' own seeds (which
the round-0 policy folds more often, and closer to the expert), it took over in three quarters of the episodes
of round 1 (docs/benchmarks.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.experts.folding import FoldingExpert
from hgdagger.kinematics import PinchPoints
from hgdagger.operators.scripted import GatingConfig, ScriptedOperator
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.observation import GRIPPER_INDEX
from hgdagger.scene.sim import FoldingScene, StepInfo, task_scenes

GATES = ("failure", "discrepancy")


@dataclass(frozen=True, kw_only=True)
class DiscrepancyConfig:
    """threshold in m (of pinch-point distance; calibrate_threshold sets it), times in s."""

    threshold: float = 0.05
    persist: float = 0.2
    release_ratio: float = 0.25
    gripper_scale: float = 0.1  # m of discrepancy per unit of gripper opening (fully open vs shut: 10 cm)
    quantile: float = 0.95
    release_holding: bool = False  # hand back once the policy agrees even with a gripper holding (LazyDAgger's rule)
    near: float = 0.0  # m; > 0: a pinch point's departure counts less the further the expert's is from its aim

    def __post_init__(self) -> None:
        if min(self.threshold, self.persist, self.gripper_scale) <= 0:
            raise UsageError("discrepancy gate: threshold, persist and gripper_scale must be positive.")
        if self.near < 0:
            raise UsageError("discrepancy gate: near is a distance, 0 (off) or more.")
        if not 0 < self.release_ratio < 1 or not 0 < self.quantile < 1:
            raise UsageError("discrepancy gate: release_ratio and quantile must be in (0, 1).")


def discrepancy(fk: PinchPoints, a: np.ndarray, b: np.ndarray, gripper_scale: float,
                aims: dict[str, np.ndarray] | None = None, near: float = 0.0) -> float:
    """How far apart two actions command the arms, m (see the module's docstring). With `near` > 0, `b` is
    the expert's action and `aims` where each of its arms is heading (FoldingExpert.aims): an arm's pinch-point
    distance is scaled by near / (near + the distance from b's pinch point to its aim)."""
    pa, pb = fk(a), fk(b)

    def weight(arm: str) -> float:
        return 1.0 if near <= 0 else near / (near + float(np.linalg.norm(pb[arm] - aims[arm])))

    return max(weight(arm) * float(np.linalg.norm(pa[arm] - pb[arm])) + gripper_scale * abs(float(a[i] - b[i]))
               for arm, i in GRIPPER_INDEX.items())


class DiscrepancyOperator(ScriptedOperator):
    name = "scripted-discrepancy"

    def __init__(self, config: DiscrepancyConfig | None = None, gating: GatingConfig | None = None,
                 scene_config: SceneConfig | None = None) -> None:
        self.gate = config or DiscrepancyConfig()
        self.fk = PinchPoints(scene_config)
        super().__init__(gating, scene_config)

    def start_episode(self) -> None:
        super().start_episode()
        self._proposal: np.ndarray | None = None
        self._above_since: float | None = None
        self._window_start, self._window_max, self._agreed = 0.0, 0.0, False
        self.last = 0.0  # the latest tick's discrepancy
        self._t = 0.0

    def take_control(self, scene: FoldingScene) -> None:
        super().take_control(scene)
        self._window_start, self._window_max, self._agreed = scene.t, 0.0, False
        self._proposal, self._policy_restart = None, True

    def release(self) -> None:
        super().release()
        self._above_since = None

    # -- watching --------------------------------------------------------------------------------------------
    def before_tick(self, scene: FoldingScene, gate: bool, policy) -> None:
        self._t = scene.t
        if gate:
            if self._policy_restart:  # plan afresh from the state now: what the policy would do if handed back
                policy.reset(scene)
                self._policy_restart = False
            self._proposal = policy.action(scene)
            return
        super().before_tick(scene, gate, policy)

    def _runs_shadow(self) -> bool:
        return True  # the gate compares the policy with it, whoever's hands take over

    def after_tick(self, executed: np.ndarray, gate: bool) -> None:
        # The policy's action against the expert's: while the operator drives, its hands' are the ones executed.
        policy, expert, hands = (self._proposal, executed, self.expert) if gate else \
            (executed, self.shadow_action, self.shadow)
        if policy is None or expert is None:
            return
        self.last = d = discrepancy(self.fk, policy, expert, self.gate.gripper_scale, hands.aims, self.gate.near)
        if gate:
            self._window_max = max(self._window_max, d)
            if self._t - self._window_start >= self.gate.persist - 1e-9:  # a window of the policy's plan ends
                self._agreed = self._window_max < self.gate.release_ratio * self.gate.threshold
                self._window_start, self._window_max, self._policy_restart = self._t, 0.0, True
        elif d > self.gate.threshold:
            self._above_since = self._t if self._above_since is None else self._above_since
        else:
            self._above_since = None

    # -- judging ---------------------------------------------------------------------------------------------
    def _takeover_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        backstop = super()._takeover_reason(scene, info)
        if self._above_since is not None and scene.t - self._above_since >= self.gate.persist - 1e-9:
            return "discrepancy"
        return backstop

    def _release_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        cfg, in_control = self.config, scene.t - self._control_since
        at_rest = self.hands_free(scene)
        if in_control >= cfg.min_control - 1e-9 and self._agreed and (at_rest or self.gate.release_holding):
            return "policy agrees"
        return "time in control" if at_rest and in_control >= cfg.max_control - 1e-9 else None


CALIBRATION = "episode max held"  # the rule calibrate_threshold follows (a kept calibration names its rule)


def held_max(trace: list[float], ticks: int) -> float:
    """The largest value a discrepancy trace stayed above for `ticks` ticks in a row."""
    t = np.asarray(trace)
    if len(t) < ticks:
        return float(t.min()) if len(t) else 0.0
    return float(np.lib.stride_tricks.sliding_window_view(t, ticks).min(axis=1).max())


def calibrate_threshold(policy, config: SceneConfig, episodes: int, seed: int,
                        gate: DiscrepancyConfig | None = None, tasks: tuple[str, ...] = ()) -> dict:
    """Run `policy` alone for `episodes` episodes from `seed` with the expert in the shadow (several `tasks`
    taking turns); returns the threshold (the gate's quantile of each folded episode's largest discrepancy
    held for `persist` s, else of every episode's) and what it was computed from."""
    gate = gate or DiscrepancyConfig()
    scenes = task_scenes(config, tasks)
    shadow, fk = FoldingExpert(scene_config=config), PinchPoints(config)
    ticks = int(round(gate.persist * config.control_hz)) + 1  # the gate acts once the time above reaches persist
    folded, every, folds, count = [], [], 0, 0
    try:
        for k in range(episodes):
            scene = scenes[k % len(scenes)]
            scene.reset(seed + k)
            policy.reset(scene)
            shadow.reset(scene)
            trace = []
            while True:
                expected = shadow.action(scene)
                action = policy.action(scene)
                trace.append(discrepancy(fk, action, expected, gate.gripper_scale, shadow.aims, gate.near))
                info = scene.step(action)
                if info.done:
                    break
            peak = held_max(trace, ticks)
            every.append(peak)
            count += len(trace)
            if info.outcome.success and info.failure is None:
                folded.append(peak)
                folds += 1
    finally:
        for scene in scenes:
            scene.close()
    peaks = folded or every
    return {"threshold": float(np.quantile(peaks, gate.quantile)), "rule": CALIBRATION, "quantile": gate.quantile,
            "gripper_scale": gate.gripper_scale, "near": gate.near, "episodes": episodes, "folded": folds,
            "ticks": count, "held_max_folded": folded, "held_max_all": every, "seed": seed}
