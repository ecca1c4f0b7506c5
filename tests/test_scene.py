"""The folding scene on the real MuJoCo model: reset, observation, grasp model, blow-up, bad input."""

import mujoco
import numpy as np
import pytest

from hgdagger.errors import UsageError
from hgdagger.experts.folding import FoldingExpert
from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene import STATE_DIM, FoldingScene, SceneConfig
from hgdagger.scene.metrics import on_table, shape_iou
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


def _blows_up(task: str, seed: int, undamped: tuple[str, ...], restore_at: float, until: float) -> bool:
    """Whether the expert's episode blows up by `until` s, with the damping of the `undamped` joints removed
    (gym-aloha ships none) and put back at `restore_at` s (never if that is past `until`)."""
    scene = FoldingScene(SceneConfig(task=task, cameras=()))
    scene.reset(seed)
    m = scene.model
    dofs = [m.jnt_dofadr[m.joint(f"vx300s_{arm}/{j}").id] for arm in ARMS for j in undamped]
    damping = m.dof_damping[dofs].copy()
    assert np.all(damping > 0)
    m.dof_damping[dofs] = 0.0
    expert = FoldingExpert(scene_config=scene.config)
    expert.reset(scene)
    for t, restore in ((restore_at, True), (until, False)):
        while scene.t < min(t, until) - 1e-9 and not scene.blown_up:
            scene.step(expert.action(scene))
        if restore:
            m.dof_damping[dofs] = damping
    scene.close()
    return scene.blown_up


@pytest.mark.parametrize(("task", "seed", "joints", "at"), [
    # Undamped, pants seed 5008 blows up at 11.40 s (seed 5015 did at 12.86 s on the tiles laid edge to edge).
    ("pants", 5008, ("shoulder", "elbow", "wrist_rotate"), 10.8),
])
def test_the_damped_arms_ride_out_the_oscillation_that_blew_the_undamped_ones_up(task, seed, joints, at):
    """Undamped, the episode blows up within a second of `at`; the same state with the scene's damping
    restored there goes on for that second unharmed."""
    runs = {restore: _blows_up(task, seed, joints, at if restore else np.inf, at + 1.0) for restore in (False, True)}
    if not runs[False]:
        pytest.skip(f"this machine's arithmetic did not reach the undamped blow-up of {task} seed {seed}")
    assert runs == {False: True, True: False}


def _at_a_seam(depth: float = 0.0, press: float = 0.0, catch: bool = True) -> float:
    """A flat towel moved so that one vertex lies on the seam between two tiles, that vertex put `depth` (m)
    under the table's top (if any) and pressed down by `press` N for 0.5 s, then left alone for 0.5 s (without
    the catch plane if not `catch`): the vertex's height then."""
    scene = FoldingScene(SceneConfig(task="towel", cameras=()))
    scene.reset(0)
    m, d, c = scene.model, scene.data, scene._require()
    if not catch:
        plane = m.geom("table_catch").id
        m.geom_contype[plane] = m.geom_conaffinity[plane] = 0
    seam_y = (d.body("tile_5_3").xpos[1] + d.body("tile_5_4").xpos[1]) / 2
    v = scene.task.garment.vertex((3, 4))
    verts = scene.cloth()
    verts[:, :2] += np.array([d.body("tile_5_3").xpos[0], seam_y]) - verts[v, :2]
    if depth:
        verts[v, 2] = -depth
    d.qpos[c.vert_qadr[:, None] + np.arange(3)] = verts - c.vert_body_pos
    mujoco.mj_forward(m, d)
    body = m.flex_vertbodyid[m.flex_vertadr[0] + v]
    d.xfrc_applied[body, 2] = -press
    while scene.t < 0.5:
        scene.step(scene.command)
    d.xfrc_applied[body, 2] = 0.0
    while scene.t < 1.0:
        scene.step(scene.command)
    height = float(scene.cloth()[v, 2])
    scene.close()
    return height


def test_a_vertex_sunk_at_a_seam_between_tiles_comes_back_up_to_the_top():
    """2 mm under the top, the overlapping tiles push it back up. Tiles laid edge to edge pushed it sideways
    from both sides and held it there: a crumple drop left 1-11 vertices of every towel so."""
    assert _at_a_seam(depth=0.002) > CLOTH_RADIUS - 0.001


def test_a_vertex_pressed_down_between_tiles_is_brought_back_up_by_the_catch_plane():
    """Pressed 4 cm down (1 N for 0.5 s; a finger pressed skirt vertices between tiles in seeds 5152 and 5156),
    past the tiles' overlap, where both push it sideways: let go, it is back on the top, and without the catch
    plane it stays under."""
    assert _at_a_seam(press=1.0) > CLOTH_RADIUS - 0.001
    assert _at_a_seam(press=1.0, catch=False) < -CATCH_DEPTH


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


@pytest.mark.parametrize("task", ["towel", "skirt"])
def test_a_crumple_drop_leaves_the_cloth_folded_over_on_itself_on_the_table_top(task):
    """Over six drops the top-down area overlaps the flat shape under 0.88 at least once (the pleats fell over;
    the drop without pleats overlapped 0.92-0.98), and every vertex lies on the table's top, none sunk between
    its tiles."""
    scene = FoldingScene(SceneConfig(task=task, cameras=(), crumple=True))
    tris = scene.task.garment.triangles()
    overlaps = []
    for seed in range(6):
        scene.reset(seed)
        verts = scene.cloth()
        assert on_table(verts) and verts[:, 2].min() > CLOTH_RADIUS - 0.002, (seed, verts[:, 2].min())
        overlaps.append(shape_iou(tris, verts, scene.reference))
    assert min(overlaps) < 0.88 and max(overlaps) < 1.0, overlaps
    scene.close()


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
