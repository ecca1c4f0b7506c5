"""Garments as data: cut and tapered lattices compiled by MuJoCo, named keypoints, stacked-layer grasps."""

import mujoco
import numpy as np
import pytest

from hgdagger.errors import UsageError
from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene import FoldingScene, SceneConfig, get_task
from hgdagger.scene.garments import GARMENTS, TOWEL, Garment
from hgdagger.scene.metrics import flat_layout, fold_outcome, folded_layout, shape_iou, staged_layouts
from hgdagger.scene.mjcf import build_mjcf


def _flex(garment, scale=1.0):
    model = mujoco.MjModel.from_xml_string(build_mjcf(SceneConfig(), garment, scale))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    start = model.flex_elemdataadr[0]
    faces = model.flex_elem[start: start + 3 * model.flex_elemnum[0]].reshape(-1, 3)
    return data.flexvert_xpos.copy(), faces


def test_the_towel_numbering_and_triangles_are_the_grid_flexcomps():
    """An uncut lattice compiles as MuJoCo's grid; the lattice's own numbering and split must match it, since
    every cut garment is built from them."""
    verts, faces = _flex(TOWEL)
    assert np.array_equal(faces, TOWEL.triangles())
    assert np.allclose(verts[:, :2] - verts[:, :2].mean(axis=0), TOWEL.layout(), atol=1e-4)


@pytest.mark.parametrize("name", ["shirt", "pants", "skirt"])
def test_a_cut_garment_compiles_with_its_own_outline(name):
    garment = GARMENTS[name]
    verts, faces = _flex(garment, scale=1.1)
    nx, ny = garment.count
    assert len(verts) == len(garment.lattice) and np.array_equal(faces, garment.triangles())
    assert len(faces) < 2 * (nx - 1) * (ny - 1) or garment.taper < 1  # cells cut away, or a tapered outline
    rest = garment.layout() * 1.1
    assert np.allclose(verts[:, :2] - verts[:, :2].mean(axis=0), rest - rest.mean(axis=0), atol=1e-4)


def test_the_shirts_sleeves_and_the_pants_legs_are_where_the_keypoints_say():
    shirt = GARMENTS["shirt"].layout()
    s = GARMENTS["shirt"]
    # Sleeves stick out beyond the hem's width, above the hem.
    assert shirt[s.keypoint("left_sleeve"), 0] < shirt[s.keypoint("left_hem"), 0] - 0.05
    assert shirt[s.keypoint("left_sleeve"), 1] > shirt[s.keypoint("left_hem"), 1] + 0.1
    with pytest.raises(UsageError, match="cut away"):
        s.vertex((0, 0))  # under the left sleeve there is no cloth
    # The two grippers lay the sleeves onto the chest points at once: at 7 cm apart they collided.
    chest = np.linalg.norm(shirt[s.keypoint("left_chest")] - shirt[s.keypoint("right_chest")])
    assert chest * (1 - SceneConfig().size_jitter) >= 0.12
    p = GARMENTS["pants"]
    gap = np.linalg.norm(p.layout()[p.keypoint("front_inner_hem")] - p.layout()[p.keypoint("back_inner_hem")])
    assert gap == pytest.approx(0.035, abs=1e-3)  # the legs are apart by one cut cell
    skirt = GARMENTS["skirt"].layout()
    k = GARMENTS["skirt"].keypoint
    waist = skirt[k("back_waist"), 1] - skirt[k("front_waist"), 1]
    hem = skirt[k("back_hem"), 1] - skirt[k("front_hem"), 1]
    assert waist == pytest.approx(5 / 7 * hem)


def test_bad_garments_and_keypoints_are_refused_with_the_names():
    with pytest.raises(UsageError, match="not on the cloth"):
        Garment(name="bad", size=(0.2, 0.2), count=(5, 5), cut=((0, 0, 2, 2),), points=(("corner", (0, 0)),))
    with pytest.raises(UsageError, match="sleeve"):
        GARMENTS["shirt"].keypoint("sleeve")


def test_a_multi_stage_fold_counts_its_stages_and_needs_the_ideal_shape():
    task = get_task("shirt")
    flat = flat_layout(task, yaw=0.1, offset=(0.01, 0.0))
    after_sleeves, done = staged_layouts(task, flat)[1], folded_layout(task, flat)
    assert fold_outcome(task, done, flat, holding=False).success
    half = fold_outcome(task, after_sleeves, flat, holding=False)
    assert not half.success and half.progress == pytest.approx(0.5, abs=0.01)
    # Every keypoint on target, but the hem's middle left hanging out: the top-down shape gives it away.
    torn = done.copy()
    g = task.garment
    middle = [g.vertex((i, j)) for i in range(3, 8) for j in range(0, 3)]
    torn[middle, 1] -= 0.12
    out = fold_outcome(task, torn, flat, holding=False)
    assert max(out.errors) < 1e-9 and out.shape_iou < task.shape_iou and not out.success


@pytest.mark.parametrize("name", ["skirt", "pants", "towel"])
def test_a_fold_lying_whole_a_little_off_its_place_is_judged_by_its_shape(name):
    """The targets may lie task.drift off their ideal places; the overlap then compares the shape, not the
    place: a small folded piece moved 2 cm overlaps its ideal place by less than the 0.8 asked."""
    task = get_task(name)
    flat = flat_layout(task, yaw=0.1)
    done = folded_layout(task, flat)
    moved = done + [0.0, 0.02, 0.0]
    out = fold_outcome(task, moved, flat, holding=False)
    assert out.success and out.shape_iou > 0.95
    assert shape_iou(task.garment.triangles(), moved, done) < task.shape_iou
    beyond = fold_outcome(task, done + [0.0, 0.05, 0.0], flat, holding=False)
    assert not beyond.success


def test_a_pinch_on_a_folded_stack_holds_every_layer():
    scene = FoldingScene(SceneConfig(task="pants", cameras=()))
    scene.reset(0)
    task, c = scene.task, scene._require()
    folded = scene.layouts[1]  # the front leg laid on the back one
    scene.data.qpos[c.vert_qadr[:, None] + np.arange(3)] = folded - c.vert_body_pos
    for _ in range(25):  # let the top layer settle
        scene.step(scene.command)
    ik = BimanualIK()
    ik.set_joints(scene.qpos())
    g = task.garment
    corner = scene.cloth()[g.keypoint("front_hem")]
    for pos, opening, ticks in ((corner + [0, 0, 0.06], 1.0, 60), (corner + [0, 0, 0.01], 1.0, 40),
                                (corner + [0, 0, 0.01], 0.0, 25), (corner + [0, 0, 0.08], 0.0, 40)):
        for _ in range(ticks):
            scene.step(ik.solve({"right": PinchTarget(pos, top_down("right", pos), opening)}))
    # Both layers lie at the table (the cloth does not collide with itself), so either may be the one caught.
    assert set(scene.layers("right")[:2]) == {g.keypoint("front_hem"), g.keypoint("back_hem")}
    lifted = scene.cloth()
    assert lifted[g.keypoint("front_hem"), 2] > 0.04 and lifted[g.keypoint("back_hem"), 2] > 0.04
    scene.close()


# Each seed folds only since 2026-12-21: shirt 5001 since its sleeves are grasped at their top corners, skirt
# 5001 since its one-armed second fold grasps the stack one vertex in from its corner (at the corner it ended at
# IoU 0.75). Pants 5001 folds on the overlapping tiles (2026-12-22; pants 5003 did on tiles edge to edge).
@pytest.mark.parametrize("name, seed", [("shirt", 5001), ("pants", 5001), ("skirt", 5001)])
def test_the_expert_folds_a_garment_stage_by_stage(name, seed):
    """A seed each that the expert folds (docs/scene.md has its rates): the first stage is laid before the
    second begins, and the fold ends judged a success with the ideal shape."""
    from hgdagger.experts import FoldingExpert

    scene = FoldingScene(SceneConfig(task=name, cameras=()))
    scene.reset(seed)
    expert = FoldingExpert(scene_config=scene.config)
    expert.reset(scene)
    first = len(scene.task.stages[0])
    stages_seen = []
    while True:
        info = scene.step(expert.action(scene))
        stages_seen.append(max(expert.arms[a].stage for a in expert.arms))
        if stages_seen[-1] == 1 and stages_seen.count(1) == 1:  # the second stage just began
            assert max(info.outcome.errors[:first]) <= scene.task.tolerance
        if info.done:
            break
    assert info.outcome.success and info.outcome.shape_iou >= scene.task.shape_iou
    assert 1 in stages_seen
    scene.close()
