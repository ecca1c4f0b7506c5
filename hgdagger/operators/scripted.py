"""The simulated operator: the closed-loop scripted expert plus a gating rule that plays the human.

Every tick `decide(scene, info, gate)` looks at the state and says whether to take over or release. It takes
over when the policy is off track, for the first of these reasons:

- `stall`: the fold's progress has not risen by `stall_gain` for `stall_time` s;
- `missed grasp`: a gripper has been commanded shut on nothing for `empty_grip_time` s;
- `cloth dragged`: the corners the fold lays onto have moved more than `drift_limit` from their places
  (the scripted expert never drags them by more than 5 mm; success allows 30 mm);
- `cloth at the edge`: a cloth vertex is within `edge_margin` of the table's edge (about to leave it).

This is the failure gate (`--gate failure`); the discrepancy gate (discrepancy.py) steps in earlier, on the
policy's commanded motion, and keeps these rules as its backstop.

Its hands are the expert that has been watching: while the policy drives, the expert runs in the shadow every
tick (its action computed, not executed), and at a takeover that same expert takes the controls, with its
phases and its commanded pinch points as they are (`watching`), so its labels are the demonstrator's. An
expert started afresh at the takeover guesses its phase from the state and begins its commanded point at the
pose reached (in the swing out from home its commands trail the running expert's by up to 20 cm); its labels
did twice the harm to a round (docs/benchmarks.md). The watching expert starts from the episode's first
state and again from each handed-back pose (FoldingExpert.reset); `watching=False` starts one afresh at every
takeover instead. While it watches, its commands drive no arm, so they run ahead of (or away from) the
policy's: with `resync` > 0 it takes the controls from the joint targets last sent, and an arm whose own
command had run further than `resync` from them starts afresh (FoldingExpert.resync).

Once in control, it hands back
only at a rest point, with neither gripper holding the cloth (the policy is never handed a carry half done):
after at least `min_control` s as soon as progress has risen by `recover_gain` since the take-over and the
cloth is back within `drift_limit`, unless the fold is nearly done (progress at least `finish_at`: the
operator finishes it), and after `max_control` s in any case.

It gives up on an episode (`give_up`: the session marks it failed, as the UI's *Mark failure* does) once the
fold has been `lost` for `lost_time` s: nothing the expert can do would still make it succeed
(FoldingExpert.lost). Left running, such an episode would fill the rest of its time limit with frames of the
expert idling over a spoilt fold, labels that teach nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.experts.folding import FoldingExpert
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.mjcf import ARMS, TABLE_HALF, TABLE_Y
from hgdagger.scene.observation import GRIPPER_INDEX
from hgdagger.scene.sim import FoldingScene, StepInfo

CLOSED = 0.3  # a commanded opening below this is a closed gripper


@dataclass(frozen=True, kw_only=True)
class GatingConfig:
    """Times in s, distances in m, progress gains in [0, 1]."""

    stall_time: float = 3.0
    stall_gain: float = 0.05
    empty_grip_time: float = 1.0
    drift_limit: float = 0.02
    edge_margin: float = 0.03
    min_control: float = 1.0
    recover_gain: float = 0.1
    finish_at: float = 0.9
    max_control: float = 8.0
    lost_time: float = 1.0
    watching: bool = True  # the hands are the expert that watched (see the module's docstring)
    resync: float = 0.0  # m; > 0: the watching hands resynchronise to the arms at a takeover (0: as they are)

    def __post_init__(self) -> None:
        if self.resync < 0:
            raise UsageError("gating: resync is a distance, 0 (off) or more.")
        bad = [f.name for f in fields(self) if f.type != "bool" and f.name != "resync" and getattr(self, f.name) <= 0]
        if bad:
            raise UsageError(f"gating parameters must be positive: {', '.join(bad)}.")
        if self.max_control < self.min_control:
            raise UsageError("gating: max_control must be at least min_control.")
        if self.finish_at > 1 or self.recover_gain > 1 or self.stall_gain > 1:
            raise UsageError("gating: finish_at, recover_gain and stall_gain are shares of the fold, at most 1.")


class ScriptedOperator:
    name = "scripted"

    def __init__(self, config: GatingConfig | None = None, scene_config: SceneConfig | None = None) -> None:
        self.config = config or GatingConfig()
        self.expert = FoldingExpert(scene_config=scene_config)  # the hands
        self.shadow = FoldingExpert(scene_config=scene_config)  # the expert watching the policy
        self.reason = ""
        self.start_episode()

    def start_episode(self) -> None:
        self._best, self._best_at = 0.0, 0.0
        self._empty_since: dict[str, float | None] = dict.fromkeys(ARMS)
        self._control_since, self._progress_at_takeover = 0.0, 0.0
        self._lost_since: float | None = None
        self._watching = False  # whether the shadow has run since the policy took the controls
        self.shadow_action: np.ndarray | None = None  # the watching expert's latest action (not executed)

    # -- the human's hands -----------------------------------------------------------------------------------
    def take_control(self, scene: FoldingScene) -> None:
        if self.config.watching and self._watching:
            self.expert, self.shadow = self.shadow, self.expert  # the expert that watched takes the controls
            if self.config.resync:
                self.expert.resync(scene, self.config.resync)
        else:
            self.expert.reset(scene)
        self._control_since = scene.t
        self._progress_at_takeover = scene.outcome().progress

    def action(self, scene: FoldingScene) -> np.ndarray:
        return self.expert.action(scene)

    def release(self) -> None:
        self._watching = False  # the expert starts watching again from the handed-back pose

    # -- the human's judgement -------------------------------------------------------------------------------
    def decide(self, scene: FoldingScene, info: StepInfo | None, gate: bool) -> str | None:
        """'take_over', 'release', 'give_up' or None for the step about to be taken; `reason` says why."""
        cfg, t = self.config, scene.t
        progress = info.outcome.progress if info is not None else 0.0
        lost = info is not None and self.expert.lost(scene, info.outcome)
        self._lost_since = (t if self._lost_since is None else self._lost_since) if lost else None
        if lost and t - self._lost_since >= cfg.lost_time - 1e-9:
            self.reason = "fold lost"
            return "give_up"
        if progress >= self._best + cfg.stall_gain or gate:
            self._best, self._best_at = max(progress, self._best), t  # the clock runs while the policy drives
        reason = self._release_reason(scene, info) if gate else self._takeover_reason(scene, info)
        if reason is None:
            return None
        self.reason = reason
        if gate:
            self._empty_since = dict.fromkeys(ARMS)
            return "release"
        return "take_over"

    def _release_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        """Why to hand back now (at a rest point, after `min_control` s, once recovered), or None."""
        cfg, t = self.config, scene.t
        progress = info.outcome.progress if info is not None else 0.0
        drift = info.outcome.drift if info is not None else 0.0
        recovered = (progress >= self._progress_at_takeover + cfg.recover_gain and drift <= cfg.drift_limit
                     and progress < cfg.finish_at)
        in_control = t - self._control_since
        if self.hands_free(scene) and (in_control >= cfg.max_control - 1e-9
                                       or (in_control >= cfg.min_control - 1e-9 and recovered)):
            return "recovered" if recovered else "time in control"
        return None

    @staticmethod
    def hands_free(scene: FoldingScene) -> bool:
        """A rest point: neither gripper holds the cloth."""
        return all(scene.held(arm) is None for arm in ARMS)

    def _takeover_reason(self, scene: FoldingScene, info: StepInfo | None) -> str | None:
        """The failure rules' reason to take over now (the last that holds), or None."""
        cfg, t = self.config, scene.t
        reason = None
        for arm in ARMS:
            empty = scene.command[GRIPPER_INDEX[arm]] < CLOSED and scene.held(arm) is None
            since = self._empty_since[arm]
            self._empty_since[arm] = (t if since is None else since) if empty else None
            if empty and t - self._empty_since[arm] >= cfg.empty_grip_time - 1e-9:
                reason = "missed grasp"
        if t - self._best_at >= cfg.stall_time - 1e-9:
            reason = "stall"
        if info is not None and info.outcome.drift > cfg.drift_limit:
            reason = "cloth dragged"
        verts = scene.cloth()
        hx, hy = TABLE_HALF
        m = cfg.edge_margin
        if np.any(np.abs(verts[:, 0]) > hx - m) or np.any(np.abs(verts[:, 1] - TABLE_Y) > hy - m):
            reason = "cloth at the edge"
        return reason

    # -- watching --------------------------------------------------------------------------------------------
    def before_tick(self, scene: FoldingScene, gate: bool, policy) -> None:
        """Called with the state about to be stepped and who drives it: while the policy drives, the expert
        computes what it would do (`shadow_action`)."""
        if gate or not self._runs_shadow():
            return
        if not self._watching:
            self.shadow.reset(scene)
            self._watching = True
        self.shadow_action = self.shadow.action(scene)

    def _runs_shadow(self) -> bool:
        return self.config.watching

    def after_tick(self, executed: np.ndarray, gate: bool) -> None:
        """Called with the action that was executed; the failure rules need nothing."""
