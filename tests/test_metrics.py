"""The fold success metric on known folded and unfolded cloth states (plain arrays, no simulator)."""

import pytest

from hgdagger.scene import get_task
from hgdagger.scene.metrics import flat_layout, fold_outcome, folded_layout

TASK = get_task("towel")


@pytest.fixture
def flat():
    return flat_layout(TASK, scale=1.0, yaw=0.2, offset=(0.01, -0.02))


def corner(name):
    g = TASK.garment
    return g.keypoint(name)


def test_flat_cloth_is_not_folded(flat):
    out = fold_outcome(TASK, flat, flat, holding=False)
    assert not out.success
    assert out.progress == pytest.approx(0.0, abs=1e-9)
    assert min(out.errors) == pytest.approx(TASK.garment.size[1], rel=1e-6)


def test_ideal_fold_succeeds(flat):
    out = fold_outcome(TASK, folded_layout(TASK, flat), flat, holding=False)
    assert out.success
    assert out.progress == 1.0
    assert max(out.errors) < 1e-9 and out.drift < 1e-9 and out.width_ratio == pytest.approx(1.0)


def test_fold_still_held_is_not_done(flat):
    assert not fold_outcome(TASK, folded_layout(TASK, flat), flat, holding=True).success


def test_corner_off_target_fails_and_progress_is_partial(flat):
    state = folded_layout(TASK, flat)
    state[corner("front_left"), 1] -= 0.05  # laid 5 cm short of its target
    out = fold_outcome(TASK, state, flat, holding=False)
    assert not out.success
    assert 0.5 < out.progress < 1.0


def test_fold_that_dragged_the_far_edge_fails(flat):
    """Corners on their targets, but the whole back edge was dragged 6 cm towards the front."""
    state = folded_layout(TASK, flat)
    state[:, 1] -= 0.06
    out = fold_outcome(TASK, state, flat, holding=False)
    assert max(out.errors) < 1e-9
    assert out.drift == pytest.approx(0.06, abs=1e-6)
    assert not out.success


def test_fold_that_narrowed_the_cloth_fails(flat):
    """Both corners hit their (moved) targets but the folded piece lost 30% of its width."""
    state = folded_layout(TASK, flat)
    centre = state[:, 0].mean()
    state[:, 0] = centre + (state[:, 0] - centre) * 0.7
    out = fold_outcome(TASK, state, flat, holding=False)
    assert out.width_ratio < 0.75  # the cloth is turned by 0.2 rad, so not exactly 0.7
    assert not out.success


def test_lifted_corner_or_cloth_off_table_fails(flat):
    lifted = folded_layout(TASK, flat)
    lifted[corner("front_right"), 2] = 0.08
    assert not fold_outcome(TASK, lifted, flat, holding=False).success
    fallen = folded_layout(TASK, flat)
    fallen[0, 2] = -0.3
    out = fold_outcome(TASK, fallen, flat, holding=False)
    assert not out.on_table and not out.success
