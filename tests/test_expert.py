"""The closed-loop scripted expert on the real scene: it folds, and it recovers from disturbed states."""

import numpy as np

from hgdagger.evaluate import evaluate, run_episode
from hgdagger.experts import FoldingExpert
from hgdagger.experts.random_motion import RandomMotion
from hgdagger.scene import SceneConfig


def test_expert_folds_the_towel(scene):
    expert = FoldingExpert()
    results = [run_episode(scene, expert, seed) for seed in (900, 901, 902)]
    assert all(r.success for r in results), results
    assert all(r.duration < scene.task.time_limit / 2 for r in results)


def test_expert_takes_over_after_random_motion():
    """What a mid-episode take-over needs: 3 s of random arm motion, then the expert must still finish."""
    summary = evaluate(SceneConfig(), FoldingExpert, episodes=4, seed=700, perturb=3.0)
    assert summary.success_rate >= 0.75, summary.results
    assert all(r.duration > 3.0 for r in summary.results)


def test_random_motion_can_drag_the_cloth(scene):
    """The disturbance is not only arm waving: on some seeds it grabs or pushes the cloth."""
    moved = []
    for seed in range(110, 120):
        scene.reset(seed)
        noise = RandomMotion(seed=seed + 1_000_003)
        noise.reset(scene)
        start = scene.cloth()
        while scene.t < 3.0:
            scene.step(noise.action(scene))
        moved.append(float(np.abs(scene.cloth() - start).max()))
    assert max(moved) > 0.02, moved


def test_expert_regrasps_a_corner_dropped_mid_carry(scene):
    """Hand the expert a state where the left corner was lifted and dropped off its path."""
    scene.reset(903)
    expert = FoldingExpert()
    expert.reset(scene)
    while scene.held("left") is None or scene.pinch("left")[2] < 0.05:
        assert not scene.step(expert.action(scene)).done
    drop = scene.qpos()
    drop[6] = 1.0  # open the left gripper in mid-air: the corner falls
    for _ in range(15):
        scene.step(drop)
    assert scene.held("left") is None
    expert.reset(scene)  # a take-over from this state
    while not (info := scene.step(expert.action(scene))).done:
        pass
    assert info.outcome.success
