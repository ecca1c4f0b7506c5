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
  default. With `release_subtask`, the operator hands back once the sub-task it took over in is finished: a
  grasp once every arm at work carries its keypoint, a carry once both grippers are empty (a correction, not
  the rest of the episode). It does not wait for the policy to agree; its plans of the last window need only
  stay within the threshold itself (handed back beyond it, a policy was taken over again 0.2 s later), and the
  cloth within the failure rules' drift limit.
- With `early_release` > 0, the operator also reads the policy's plan (its executor's next `LOOK_AHEAD` s, the
  plan the UI draws) and takes over at once (reason "early release") when it opens a gripper that carries a
  corner further than `early_release` (in xy) from where the watching expert would lay it, while that expert
  would still hold it (its arm in "arc" or "settle"). A person sees the arm about to let go short; the
  discrepancy cannot show it in time, since the watching expert follows the real grippers and agrees with an
  opening gripper one tick after it opens (the grasp lets go at once). Measured on a round-0 state policy, 17 of
  its 21 failed folds let go that way, more than 2 cm short, and 7 of its 29 folds did (docs/dagger.md).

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

from collections import deque
from dataclasses import dataclass

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.experts.folding import CARRY_PHASES, FoldingExpert
from hgdagger.kinematics import PinchPoints
from hgdagger.operators.scripted import GatingConfig, ScriptedOperator
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.grasp import RELEASE_OPENING
from hgdagger.scene.observation import GRIPPER_INDEX
from hgdagger.scene.sim import FoldingScene, StepInfo, task_scenes

GATES = ("failure", "discrepancy")
LOOK_AHEAD = 0.1  # s of the policy's plan the early-release rule reads: over a tick, so it acts before the open
HOLDING = CARRY_PHASES[:2]  # the carry's phases in which the expert still holds its corner


@dataclass(frozen=True, kw_only=True)
class DiscrepancyConfig:
    """threshold in m (of pinch-point distance; calibrate_threshold sets it), times in s."""

    threshold: float = 0.05
    persist: float = 0.2
    release_ratio: float = 0.25
    gripper_scale: float = 0.1  # m of discrepancy per unit of gripper opening (fully open vs shut: 10 cm)
    quantile: float = 0.95
    release_holding: bool = False  # hand back once the policy agrees even with a gripper holding (LazyDAgger's rule)
    release_subtask: bool = False  # hand back once the sub-task taken over in (a grasp, a carry) is finished
    near: float = 0.0  # m; > 0: a pinch point's departure counts less the further the expert's is from its aim
    lag: float = 0.0  # s; > 0: a policy this far behind or ahead of the expert on the same path has not departed
    early_release: float = 0.0  # m; > 0: take over when the plan lets go of a corner this far from its place

    def __post_init__(self) -> None:
        if min(self.threshold, self.persist, self.gripper_scale) <= 0:
            raise UsageError("discrepancy gate: threshold, persist and gripper_scale must be positive.")
        if min(self.near, self.lag, self.early_release) < 0:
            raise UsageError("discrepancy gate: near and early_release (distances) and lag (a time) are 0 (off) "
                             "or more.")
        if not 0 < self.release_ratio < 1 or not 0 < self.quantile < 1:
            raise UsageError("discrepancy gate: release_ratio and quantile must be in (0, 1).")


def _arms(fk: PinchPoints, action: np.ndarray) -> np.ndarray:
    """Each arm's commanded pinch point and gripper opening (GRIPPER_INDEX's order), (2, 4)."""
    points = fk(action)
    return np.array([[*points[arm], action[i]] for arm, i in GRIPPER_INDEX.items()])


def _weights(b: np.ndarray, aims: dict[str, np.ndarray] | None, near: float) -> np.ndarray:
    if near <= 0:
        return np.ones(len(GRIPPER_INDEX))
    to_aim = np.linalg.norm(b[:, :3] - np.array([aims[arm] for arm in GRIPPER_INDEX]), axis=-1)
    return near / (near + to_aim)


def _apart(a: np.ndarray, b: np.ndarray, gripper_scale: float, weights: np.ndarray) -> np.ndarray:
    """Per arm, how far apart (..., 2, 4) arm commands are, m."""
    return weights * np.linalg.norm(a[..., :3] - b[..., :3], axis=-1) + gripper_scale * np.abs(a[..., 3] - b[..., 3])


def discrepancy(fk: PinchPoints, a: np.ndarray, b: np.ndarray, gripper_scale: float,
                aims: dict[str, np.ndarray] | None = None, near: float = 0.0) -> float:
    """How far apart two actions command the arms, m (see the module's docstring). With `near` > 0, `b` is
    the expert's action and `aims` where each of its arms is heading (FoldingExpert.aims): an arm's pinch-point
    distance is scaled by near / (near + the distance from b's pinch point to its aim)."""
    pb = _arms(fk, b)
    return float(_apart(_arms(fk, a), pb, gripper_scale, _weights(pb, aims, near)).max())


class DiscrepancyMeter:
    """The discrepancy of a stream of (policy, expert) action pairs, tick by tick. With the gate's `lag` > 0, an
    arm commanding where the other stream commanded within the last `lag` s counts as on the same path, behind
    or ahead of it, not departed from it: per arm the smaller of (a now against b's recent commands) and (b now
    against a's recent ones). With `lag` 0 it is `discrepancy` of each pair."""

    def __init__(self, fk: PinchPoints, gate: DiscrepancyConfig, control_hz: float) -> None:
        self.fk, self.gate = fk, gate
        self.window = int(round(gate.lag * control_hz)) + 1
        self.reset()

    def reset(self) -> None:
        """Forget the recent commands (the streams compared change: a takeover, a new episode)."""
        self._a: deque[np.ndarray] = deque(maxlen=self.window)
        self._b: deque[np.ndarray] = deque(maxlen=self.window)

    def __call__(self, a: np.ndarray, b: np.ndarray, aims: dict[str, np.ndarray] | None = None) -> float:
        pa, pb = _arms(self.fk, a), _arms(self.fk, b)
        self._a.append(pa)
        self._b.append(pb)
        weights, scale = _weights(pb, aims, self.gate.near), self.gate.gripper_scale
        behind = _apart(pa, np.asarray(self._b), scale, weights).min(axis=0)
        ahead = _apart(np.asarray(self._a), pb, scale, weights).min(axis=0)
        return float(np.minimum(behind, ahead).max())


class DiscrepancyOperator(ScriptedOperator):
    name = "scripted-discrepancy"

    def __init__(self, config: DiscrepancyConfig | None = None, gating: GatingConfig | None = None,
                 scene_config: SceneConfig | None = None) -> None:
        self.gate = config or DiscrepancyConfig()
        self.fk = PinchPoints(scene_config)
        self.meter = DiscrepancyMeter(self.fk, self.gate, (scene_config or SceneConfig()).control_hz)
        super().__init__(gating, scene_config)

    def start_episode(self) -> None:
        super().start_episode()
        self._proposal: np.ndarray | None = None
        self._above_since: float | None = None
        self._window_start, self._window_max, self._plan_gap = 0.0, 0.0, np.inf
        self.last = 0.0  # the latest tick's discrepancy
        self.meter.reset()
        self._t, self._short = 0.0, False

    def take_control(self, scene: FoldingScene) -> None:
        super().take_control(scene)
        # _plan_gap: the largest discrepancy of the policy's plans over the last whole window (inf before one)
        self._window_start, self._window_max, self._plan_gap = scene.t, 0.0, np.inf
        self._carry_taken = self._carrying(scene)  # the sub-task taken over in: a carry, else a grasp
        self._proposal, self._policy_restart = None, True
        self.meter.reset()

    def release(self) -> None:
        super().release()
        self._above_since = None
        # The meter keeps its history: the expert's commands go on from the hands' to the fresh shadow's, the
        # policy's from its plans to its actions, so a policy handed back a little behind is not taken over at once.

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
        self._short = self._lets_go_short(scene, policy)

    def _lets_go_short(self, scene: FoldingScene, policy) -> bool:
        """Whether the policy's plan opens, within LOOK_AHEAD s, a gripper carrying a corner further than
        `early_release` from where the watching expert would lay it, while that expert would still hold it."""
        executor = getattr(policy, "executor", None)  # a chunk policy's, whose plan the UI draws
        if self.gate.early_release <= 0 or executor is None:
            return False
        plan = executor.plan(int(round(LOOK_AHEAD * scene.config.control_hz)) + 1)
        if plan is None:
            return False
        for arm, i in GRIPPER_INDEX.items():
            held = scene.held(arm)
            if held is None or self.shadow.arms[arm].phase not in HOLDING or plan[:, i].max() <= RELEASE_OPENING:
                continue
            if np.linalg.norm(scene.cloth()[held, :2] - self.shadow.aims[arm][:2]) > self.gate.early_release:
                return True
        return False

    def _runs_shadow(self) -> bool:
        return True  # the gate compares the policy with it, whoever's hands take over

    def after_tick(self, executed: np.ndarray, gate: bool) -> None:
        # The policy's action against the expert's: while the operator drives, its hands' are the ones executed.
        policy, expert, hands = (self._proposal, executed, self.expert) if gate else \
            (executed, self.shadow_action, self.shadow)
        if policy is None or expert is None:
            return
        self.last = d = self.meter(policy, expert, hands.aims)
        if gate:
            self._window_max = max(self._window_max, d)
            if self._t - self._window_start >= self.gate.persist - 1e-9:  # a window of the policy's plan ends
                self._plan_gap = self._window_max
                self._window_start, self._window_max, self._policy_restart = self._t, 0.0, True
        elif d > self.gate.threshold:
            self._above_since = self._t if self._above_since is None else self._above_since
        else:
            self._above_since = None

    # -- judging ---------------------------------------------------------------------------------------------
    def _takeover_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        backstop = super()._takeover_reason(scene, info)
        if self._short:
            return "early release"
        if self._above_since is not None and scene.t - self._above_since >= self.gate.persist - 1e-9:
            return "discrepancy"
        return backstop

    def _release_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        cfg, in_control = self.config, scene.t - self._control_since
        at_rest = self.hands_free(scene)
        if in_control < cfg.min_control - 1e-9:
            return None
        if self._plan_gap < self.gate.release_ratio * self.gate.threshold and (at_rest or self.gate.release_holding):
            return "policy agrees"
        # At a sub-task's end, a policy whose plans would not be taken over at once, on a cloth the failure rules
        # would leave alone.
        drift = info.outcome.drift if info is not None else 0.0
        if self.gate.release_subtask and (at_rest if self._carry_taken else self._carrying(scene)) and \
                self._plan_gap < self.gate.threshold and drift <= cfg.drift_limit:
            return "sub-task done"
        return "time in control" if at_rest and in_control >= cfg.max_control - 1e-9 else None

    def _carrying(self, scene: FoldingScene) -> bool:
        """Whether every arm the hands work with (a fold or a restore) carries what it grasped, and one does."""
        working = [a for a, st in self.expert.arms.items() if st.job in ("fold", "restore")]
        return bool(working) and all(self.expert.arms[a].phase in CARRY_PHASES and scene.held(a) is not None
                                     for a in working)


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
    shadow, meter = FoldingExpert(scene_config=config), DiscrepancyMeter(PinchPoints(config), gate, config.control_hz)
    ticks = int(round(gate.persist * config.control_hz)) + 1  # the gate acts once the time above reaches persist
    folded, every, folds, count = [], [], 0, 0
    try:
        for k in range(episodes):
            scene = scenes[k % len(scenes)]
            scene.reset(seed + k)
            policy.reset(scene)
            shadow.reset(scene)
            meter.reset()
            trace = []
            while True:
                expected = shadow.action(scene)
                action = policy.action(scene)
                trace.append(meter(action, expected, shadow.aims))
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
            "gripper_scale": gate.gripper_scale, "near": gate.near, "lag": gate.lag, "episodes": episodes,
            "folded": folds, "ticks": count, "held_max_folded": folded, "held_max_all": every, "seed": seed}
