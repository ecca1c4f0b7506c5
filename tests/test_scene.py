"""The folding scene on the real MuJoCo model: reset, observation, grasp model, blow-up, bad input."""

import numpy as np
import pytest

from hgdagger.errors import UsageError
from hgdagger.experts.folding import FoldingExpert
from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene import STATE_DIM, FoldingScene, SceneConfig
from hgdagger.scene.metrics import on_table
from hgdagger.scene.mjcf import ARMS, CATCH_DEPTH, CLOTH_RADIUS


def test_reset_is_deterministic_per_seed(scene):
    scene.reset(11)
    a = scene.cloth()
    scene.reset(12)
    b = scene.cloth()
    scene.reset(11)
    assert np.array_equal(a, scene.cloth())
    assert not np.allclose(a, b)
    assert on_table(a) and np.ptp(a[:, 2]) < 1e-3  # flat on the table


def test_observation_has_three_views_and_aloha_state(scene):
    scene.reset(3)
    obs = scene.observe()
    assert set(obs.images) == {"top", "left_wrist", "right_wrist"}
    for image in obs.images.values():
        assert image.shape == (240, 320, 3) and image.dtype == np.uint8
        assert image.std() > 5  # a real picture, not a blank frame
    assert obs.qpos.shape == (STATE_DIM,)
    assert obs.instruction == "fold the towel in half"
    assert obs.qpos[6] == pytest.approx(1.0, abs=0.01)  # grippers start open


def test_views_change_when_the_arm_moves(scene):
    scene.reset(3)
    before = scene.observe().images["left_wrist"].astype(int)
    target = scene.qpos()
    target[0] += 0.5  # left waist
    for _ in range(25):
        scene.step(target)
    after = scene.observe().images["left_wrist"].astype(int)
    assert np.abs(after - before).mean() > 3


def test_control_tick_is_50_hz(scene):
    scene.reset(0)
    start = scene.data.time
    for _ in range(10):
        info = scene.step(scene.qpos())
    assert scene.data.time - start == pytest.approx(0.2)  # the physics advanced 20 ms a tick
    assert info.t == pytest.approx(0.2) and not info.done


def _drive(scene, ik, arm, pos, opening, ticks):
    for _ in range(ticks):
        q = ik.solve({arm: PinchTarget(pos, top_down(arm, pos), opening)})
        scene.step(q)


def test_grasp_binds_the_corner_and_releases_on_open(scene):
    scene.reset(5)
    ik = BimanualIK()
    ik.set_joints(scene.qpos())
    corner = scene.cloth()[0]
    _drive(scene, ik, "left", corner + [0, 0, 0.06], 1.0, 60)
    _drive(scene, ik, "left", corner + [0, 0, 0.01], 1.0, 40)
    _drive(scene, ik, "left", corner + [0, 0, 0.01], 0.0, 25)
    assert scene.held("left") == 0
    _drive(scene, ik, "left", corner + [0, 0, 0.10], 0.0, 40)
    assert scene.cloth()[0, 2] > 0.06  # the corner came up with the gripper
    _drive(scene, ik, "left", corner + [0, 0, 0.10], 1.0, 10)
    assert scene.held("left") is None
    _drive(scene, ik, "left", corner + [-0.1, 0, 0.15], 1.0, 60)
    assert scene.cloth()[0, 2] < 0.04  # and fell back once released (it may land on a small ridge)


def test_closing_away_from_the_cloth_grasps_nothing(scene):
    scene.reset(5)
    ik = BimanualIK()
    ik.set_joints(scene.qpos())
    _drive(scene, ik, "right", np.array([0.3, 0.3, 0.1]), 0.0, 40)
    assert scene.held("right") is None


def test_blow_up_ends_the_episode_as_failed_without_raising(scene):
    scene.reset(2)
    scene.data.qvel[-3:] = 1e9  # a cloth vertex shot off at absurd speed
    info = scene.step(scene.qpos())
    assert info.done and info.failure == "simulation became unstable"
    assert not info.outcome.success


def _run_the_expert(task: str, seed: int, undamped: tuple[str, ...], restore_at: float, until: float,
                    catch: bool = True) -> tuple[bool, float]:
    """The expert's episode with the damping of the `undamped` joints removed (gym-aloha ships none) and put
    back at `restore_at` s (never if that is past `until`), without the catch plane if not `catch`, run to
    `until` s: whether it blew up, and the lowest any cloth vertex went."""
    scene = FoldingScene(SceneConfig(task=task, cameras=()))
    scene.reset(seed)
    m = scene.model
    dofs = [m.jnt_dofadr[m.joint(f"vx300s_{arm}/{j}").id] for arm in ARMS for j in undamped]
    damping = m.dof_damping[dofs].copy()
    assert np.all(damping > 0)
    m.dof_damping[dofs] = 0.0
    if not catch:
        plane = m.geom("table_catch").id
        m.geom_contype[plane] = m.geom_conaffinity[plane] = 0
    expert = FoldingExpert(scene_config=scene.config)
    expert.reset(scene)
    lowest = 0.0
    for t, restore in ((restore_at, True), (until, False)):
        while scene.t < min(t, until) - 1e-9 and not scene.blown_up:
            scene.step(expert.action(scene))
            lowest = min(lowest, float(scene.cloth()[:, 2].min()))
        if restore:
            m.dof_damping[dofs] = damping
    scene.close()
    return scene.blown_up, lowest


@pytest.mark.parametrize(("task", "seed", "joints", "at"), [
    # Undamped, pants seed 5015 blows up at 12.86 s.
    ("pants", 5015, ("shoulder", "elbow", "wrist_rotate"), 12.2),
])
def test_the_damped_arms_ride_out_the_oscillation_that_blew_the_undamped_ones_up(task, seed, joints, at):
    """Undamped, the episode blows up within a second of `at`; the same state with the scene's damping
    restored there goes on for that second unharmed."""
    runs = {restore: _run_the_expert(task, seed, joints, at if restore else np.inf, at + 1.0)[0]
            for restore in (False, True)}
    if not runs[False]:
        pytest.skip(f"this machine's arithmetic did not reach the undamped blow-up of {task} seed {seed}")
    assert runs == {False: True, True: False}


def test_a_vertex_pressed_between_two_tiles_is_caught_below_the_table_top():
    """Skirt seed 5152 (its wrists undamped): at 13.9 s a vertex goes 2.7 cm down between the tiles without the
    catch plane (with the skirt's earlier fold, seed 5156 at 15.1 s: once it fell on until the scene counted a
    blow-up); with the plane it stays within the plane's depth."""
    lowest = {catch: _run_the_expert("skirt", 5152, ("wrist_rotate",), np.inf, 14.1, catch=catch)[1]
              for catch in (False, True)}
    if lowest[False] > -0.02:
        pytest.skip("this machine's arithmetic did not press skirt seed 5152's vertex between the tiles")
    # Pressed by a finger, a vertex may sink into the soft plane (1 cm down) by up to its own radius, no further.
    assert lowest[False] < -0.02 and lowest[True] > -(CATCH_DEPTH + CLOTH_RADIUS), lowest


def test_nan_action_is_refused(scene):
    scene.reset(2)
    action = scene.qpos()
    action[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        scene.step(action)


def test_time_limit_ends_an_idle_episode():
    s = FoldingScene(SceneConfig(image_height=32, image_width=32))
    s.reset(1)
    hold = s.qpos()
    steps = 0
    while not (info := s.step(hold)).done:
        steps += 1
    assert info.failure == "time limit" and info.t == pytest.approx(s.task.time_limit)
    s.close()


def test_crumple_drops_the_cloth_into_a_non_flat_state():
    s = FoldingScene(SceneConfig(crumple=True))
    s.reset(4)
    verts = s.cloth()
    assert on_table(verts)
    assert np.ptp(verts[:, 2]) > 0.005 or s.outcome().width_ratio < 0.97
    s.close()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"image_height": 8}, "image height"),
        ({"cameras": ("front",)}, "unknown camera"),
        ({"cameras": ("top", "top")}, "name one twice"),
        ({"timestep": 0.003}, "whole number"),
        ({"solver": "PGS"}, "unknown solver"),
    ],
)
def test_bad_config_is_a_usage_error(kwargs, message):
    with pytest.raises(UsageError, match=message):
        SceneConfig(**kwargs)


def test_unknown_task_and_bad_seed_are_usage_errors(scene):
    with pytest.raises(UsageError, match="Did you mean 'towel'"):
        FoldingScene(SceneConfig(task="towl"))
    with pytest.raises(UsageError, match="non-negative"):
        scene.reset(-1)
