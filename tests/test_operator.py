"""The simulated operator's judgement on the real scene: it hands control back only at a rest point, and it
gives up an episode whose fold can no longer succeed."""

import numpy as np

from hgdagger.collect import drive
from hgdagger.experts import FoldingExpert
from hgdagger.experts.noisy import NoisyExpert
from hgdagger.kinematics import PinchTarget, top_down
from hgdagger.operators import GatingConfig, ScriptedOperator
from hgdagger.scene import FoldingScene, SceneConfig
from hgdagger.scene.mjcf import ARMS
from hgdagger.session import Session

CONFIG = SceneConfig()  # that of conftest's `scene`


class Overshoot:
    """A policy that folds like the expert until both corners are held, then carries them on past their
    targets: the top layer drags the corners it should have been laid onto."""

    name = "overshoot"

    def __init__(self) -> None:
        self.expert = FoldingExpert(scene_config=CONFIG)
        self.pulling: dict[str, np.ndarray] | None = None

    def reset(self, scene: FoldingScene) -> None:
        self.expert.reset(scene)
        self.pulling = None

    def action(self, scene: FoldingScene, observe=None) -> np.ndarray:
        if self.pulling is None and all(scene.held(a) is not None for a in ARMS):
            self.pulling = {a: scene.pinch(a) for a in ARMS}
        if self.pulling is None:
            return self.expert.action(scene)
        dt, g = 1.0 / scene.config.control_hz, scene.task.garment
        targets = {}
        for move in scene.task.moves:
            start, end = (scene.reference[g.keypoint(c)] for c in (move.grasp, move.onto))
            way = (end - start) / np.linalg.norm(end - start)
            self.pulling[move.arm] = self.pulling[move.arm] + 0.2 * dt * way
            targets[move.arm] = PinchTarget(self.pulling[move.arm], top_down(move.arm, self.pulling[move.arm]), 0.0)
        return self.expert.ik.solve(targets, dt=dt)


def test_the_operator_gives_up_a_fold_dragged_past_saving(scene):
    # Only a lost fold may end its watch here: no take-over for drift, stalls, empty grips or the edge.
    gating = GatingConfig(drift_limit=1.0, stall_time=100.0, empty_grip_time=100.0, edge_margin=1e-6)
    operator = ScriptedOperator(gating, scene_config=CONFIG)
    session = Session(scene, Overshoot(), operator, seed=904)
    driven = drive(session, operator, episodes=1)
    row = session.results[0]
    assert driven == [{"seed": 904, "task": "towel", "success": False, "takeovers": [], "given_up": True}]
    assert row["human_steps"] == 0
    assert "marked failed" in session.last_episode and operator.reason == "fold lost"
    # Given up well before the time limit, after the anchors had lain past the task's drift limit lost_time s.
    assert row["steps"] < 0.75 * scene.task.time_limit * CONFIG.control_hz


def test_a_clean_fold_is_never_judged_lost(scene):
    expert = FoldingExpert(scene_config=CONFIG)
    scene.reset(905)
    expert.reset(scene)
    while not (info := scene.step(expert.action(scene))).done:
        assert not expert.lost(scene, info.outcome)
    assert info.outcome.success


def test_a_clean_two_stage_fold_is_never_judged_lost():
    """The pants' second fold carries the first stage's anchors (the hem pair) across the piece by design:
    judged against the first stage's layout, a clean fold was 'lost' for 2.3 s, and the operator gave up."""
    scene = FoldingScene(SceneConfig(task="pants", cameras=()))
    expert = FoldingExpert(scene_config=scene.config)
    scene.reset(5001)  # a seed the expert folds (5003 did on the tiles laid edge to edge)
    expert.reset(scene)
    while not (info := scene.step(expert.action(scene))).done:
        assert not expert.lost(scene, info.outcome), scene.t
    assert info.outcome.success
    scene.close()


def test_the_operator_hands_back_only_with_both_hands_free(scene):
    """Taken over mid-carry with a control time already spent, it finishes the carry before handing back."""
    gating = GatingConfig(min_control=0.02, max_control=0.02)
    operator = ScriptedOperator(gating, scene_config=CONFIG)
    session = Session(scene, NoisyExpert(CONFIG, sigma=0.0), operator, seed=906)
    while not all(scene.held(a) is not None for a in ARMS):
        session.tick()
    session.take_over()
    held_steps = 0
    while (decision := operator.decide(scene, session.last_info, session.gate)) != "release":
        assert decision is None and not session.results
        held_steps += any(scene.held(a) is not None for a in ARMS)
        session.tick()
    assert all(scene.held(a) is None for a in ARMS) and held_steps > 0.5 * CONFIG.control_hz
    session.release()
    while not session.results:
        session.tick()
    assert session.results[0]["success"]
