"""The closed-loop scripted expert on the real scene: it folds, and it recovers from disturbed states."""

import mujoco
import numpy as np
import pytest

from hgdagger.evaluate import evaluate, run_episode
from hgdagger.experts import FoldingExpert
from hgdagger.experts.folding import ExpertConfig
from hgdagger.experts.random_motion import RandomMotion
from hgdagger.experts.spreading import hand_paths, spoilt
from hgdagger.scene import FoldingScene, SceneConfig
from hgdagger.scene.mjcf import ARMS


def test_expert_folds_the_towel(scene):
    expert = FoldingExpert()
    results = [run_episode(scene, expert, seed) for seed in (900, 901, 902)]
    assert all(r.success for r in results), results
    assert all(r.duration < scene.task.time_limit / 2 for r in results)


def test_expert_closes_its_grippers_only_at_rest(scene):
    """What a learner can time: before every close the commanded pinch point has rested over its corner for
    0.15 s: it moved less than half of the 2.25 cm the descent covers in that time (it follows the corner,
    which the fingertips pressing the cloth lift and let down by a few mm)."""
    expert = FoldingExpert()
    scene.reset(900)
    expert.reset(scene)
    pinch, opening = {a: [] for a in ARMS}, {a: [] for a in ARMS}
    while not (info := scene.step(expert.action(scene))).done:
        for a in ARMS:
            pinch[a].append(expert.arms[a].pinch.copy())
            opening[a].append(expert.arms[a].opening)
    assert info.outcome.success
    before = round(0.15 * scene.config.control_hz)
    closes = 0
    for a in ARMS:
        p, o = np.array(pinch[a]), np.array(opening[a])
        for k in np.flatnonzero(np.diff(o) < 0) + 1:
            assert np.linalg.norm(p[k] - p[k - before]) < 0.01, (a, k, p[k] - p[k - before])
            closes += 1
    assert closes >= 2  # each arm closed on its corner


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


def test_an_expert_started_mid_grasp_or_mid_carry_commands_what_the_running_one_does(scene):
    """The operator at a takeover is an expert started at that moment; its labels must agree with the
    demonstrations in the same states. Started while an arm goes down over its corner, rests, closes, carries
    or lets go, it carries on in the same phase (it does not go back up to start the grasp over) and commands
    the same pinch points within 3.5 cm over the next half second."""
    from hgdagger.kinematics import PinchPoints

    fk = PinchPoints(scene.config)
    grasping, carrying = {"descend", "dwell", "close"}, {"arc", "settle", "release"}
    running = FoldingExpert()
    scene.reset(900)
    running.reset(scene)
    started, checked = {}, 0
    while True:
        action = running.action(scene)
        phases = {a: running.arms[a].phase for a in ARMS}
        if scene.steps % 10 == 5 and any(p in grasping | carrying for p in phases.values()):
            late = FoldingExpert()
            late.reset(scene)
            started[scene.steps] = (late, phases, [])
        for late, phases, gaps in started.values():
            if len(gaps) < 25:
                ours, theirs = fk(action), fk(late.action(scene))
                if not gaps:  # the phase it starts in, read from the state alone
                    for a in ARMS:
                        family = grasping if phases[a] in grasping else carrying if phases[a] in carrying else None
                        assert family is None or late.arms[a].phase in family, (scene.steps, a, phases[a],
                                                                                late.arms[a].phase)
                gaps.append(max(float(np.linalg.norm(ours[a] - theirs[a])) for a in ARMS))
        if scene.step(action).done:
            break
    for step, (_, phases, gaps) in started.items():
        assert max(gaps) < 0.035, (step / 50, phases, max(gaps))
        checked += 1
    assert checked >= 8


def test_an_expert_reset_for_an_episode_acts_as_a_fresh_one_whatever_it_ran_before():
    # One expert serves every episode of an evaluation: what an earlier episode left in its solver (the
    # fingers' joints) must not change its commands in the next.
    config = SceneConfig(task="skirt", cameras=())
    scene = FoldingScene(config)

    def commands(expert: FoldingExpert) -> np.ndarray:
        scene.reset(5186)
        expert.reset(scene)
        sent = []
        for _ in range(150):
            sent.append(expert.action(scene))
            scene.step(sent[-1])
        return np.array(sent)

    used = FoldingExpert(scene_config=config)
    scene.reset(5185)
    used.reset(scene)
    for _ in range(300):
        scene.step(used.action(scene))
    assert np.array_equal(commands(used), commands(FoldingExpert(scene_config=config)))
    scene.close()


# Seeds that fold after the spread (docs/scene.md: of seeds 5000-5009, towel 7, pants 4, shirt 5).
@pytest.mark.parametrize("name, seed", [("towel", 5001), ("pants", 5003), ("shirt", 5002)])
def test_a_garment_laid_askew_is_spread_flat_at_its_place_then_folded(name, seed):
    """Turned 0.5 rad and shifted 5 cm off its place, the garment is too far from flat to fold: the expert hangs
    it from its hang edge (the towel's back corners, say), lays it down drawn out at its place (those keypoints
    within 1 cm), then folds it, and never judges the fold lost while spreading. Lying flat, it is not spoilt."""
    scene = FoldingScene(SceneConfig(task=name, cameras=()))
    scene.reset(seed)
    task, c, flat = scene.task, scene._require(), scene.layouts[0]
    assert not spoilt(task, scene.cloth(), scene.layouts, ExpertConfig().spread_at)
    middle = flat[:, :2].mean(axis=0)
    turn = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]])
    askew = flat.copy()
    askew[:, :2] = (flat[:, :2] - middle) @ turn.T + middle + [0.05, 0.0]
    scene.data.qpos[c.vert_qadr[:, None] + np.arange(3)] = askew - c.vert_body_pos
    mujoco.mj_forward(scene.model, scene.data)
    assert spoilt(task, askew, scene.layouts, ExpertConfig().spread_at)

    hang = [task.garment.keypoint(name) for name in task.garment.hang]
    paths = hand_paths(task, flat, clearance=0.04)
    assert all(np.allclose(paths[arm].end, flat[v]) for arm, v in zip(ARMS, hang, strict=True))
    expert = FoldingExpert()
    expert.reset(scene)
    laid = None
    while not (info := scene.step(expert.action(scene))).done:
        if any(expert.arms[a].job == "spread" for a in ARMS):  # spreading is a way back: the operator waits
            assert not expert.lost(scene, info.outcome)
        if laid is None and all(expert.arms[a].job == "spread" and expert.arms[a].phase == "release" for a in ARMS):
            laid = scene.cloth()[hang]
    assert laid is not None, "the garment was never spread"
    assert np.linalg.norm(laid[:, :2] - flat[hang, :2], axis=1).max() < 0.01
    assert info.outcome.success
    scene.close()
