"""The discrepancy gate on the real scene: it steps in when a policy drifts off the expert's path, before the
failure rules would, leaves the expert alone, and its threshold is calibrated from rollouts."""

import numpy as np
import pytest

from hgdagger.collect import drive, simulated_operator
from hgdagger.errors import UsageError
from hgdagger.executor import ChunkExecutor, simulated_policy
from hgdagger.experts import FoldingExpert
from hgdagger.experts.noisy import NoisyExpert
from hgdagger.kinematics import PinchPoints
from hgdagger.operators import GatingConfig
from hgdagger.operators.discrepancy import (
    DiscrepancyConfig,
    DiscrepancyMeter,
    calibrate_threshold,
    discrepancy,
    held_max,
)
from hgdagger.operators.scripted import CLOSED
from hgdagger.scene import FoldingScene, SceneConfig
from hgdagger.scene.grasp import RELEASE_OPENING
from hgdagger.scene.observation import GRIPPER_INDEX, HOME
from hgdagger.session import Session

CONFIG = SceneConfig(cameras=(), time_limit=12)  # the gates watch state; nothing to render


class Drifting:
    """The expert, with its left waist joint drifting off at 0.2 rad/s from 0.4 s on (until `until` s, if given,
    after which it is the expert again): the arm heads ever further from where the expert would take it."""

    name = "drifting"

    def __init__(self, until: float = np.inf) -> None:
        self.expert, self.until = FoldingExpert(scene_config=CONFIG), until

    def reset(self, scene: FoldingScene) -> None:
        self.expert.reset(scene)

    def action(self, scene: FoldingScene, observe=None) -> np.ndarray:
        action = self.expert.action(scene)
        if scene.t < self.until:
            action[0] += 0.2 * max(0.0, scene.t - 0.4)
        return action


@pytest.fixture(scope="module")
def scene():
    s = FoldingScene(CONFIG)
    yield s
    s.close()


class Detour(Drifting):
    """The expert, with its left waist turned 0.15 rad off from 0.3 s to 0.9 s: a detour of about 6 cm in the
    swing out from home, after which it heads for the corner as the expert does."""

    def action(self, scene: FoldingScene, observe=None) -> np.ndarray:
        action = self.expert.action(scene)
        action[0] += 0.15 if 0.3 <= scene.t < 0.9 else 0.0
        return action


def first_takeover(scene, policy, gate: str, threshold: float = 0.03, near: float = 0.0,
                   lag: float = 0.0, early_release: float = 0.0) -> tuple[float | None, str]:
    """When and why the gate first takes over (None: never, to the episode's end)."""
    operator = simulated_operator(gate, CONFIG, discrepancy=DiscrepancyConfig(threshold=threshold, near=near, lag=lag,
                                                                              early_release=early_release))
    session = Session(scene, policy, operator, seed=3)
    while not session.gate and not session.results:
        decision = operator.decide(scene, session.last_info, session.gate)
        if decision == "take_over":
            return scene.t, operator.reason
        operator.before_tick(scene, session.gate, session.policy)
        session.tick()
        operator.after_tick(session.last_action, session.gate)
    return None, ""


def test_the_discrepancy_gate_steps_in_on_a_drifting_policy_before_the_failure_rules(scene):
    early, reason = first_takeover(scene, Drifting(), "discrepancy")
    late, backstop = first_takeover(scene, Drifting(), "failure")
    assert reason == "discrepancy" and backstop != "discrepancy"
    # 3 cm of departure held for 0.2 s: within about a second of the drift's start, long before a failure shows.
    assert 0.4 < early < 1.6 and late > early + 1.0, (early, late, backstop)


def test_weighed_by_the_nearness_of_the_aim_a_detour_through_free_space_passes_and_a_drift_does_not(scene):
    # Unweighted, 6 cm off the expert's path in the swing out is a takeover; a person sees the arm still
    # heading for its corner. A drift that carries the arm ever further off is stepped in on either way.
    assert first_takeover(scene, Detour(), "discrepancy")[0] < 0.9
    assert first_takeover(scene, Detour(), "discrepancy", near=0.05) == (None, "")
    at, reason = first_takeover(scene, Drifting(), "discrepancy", near=0.05)
    assert reason == "discrepancy" and at < 3.0


class Lagging(Drifting):
    """The expert's own commands, each sent `delay` s late: the same path, behind it."""

    def __init__(self, delay: float) -> None:
        super().__init__()
        self.ticks = round(delay * CONFIG.control_hz)

    def reset(self, scene: FoldingScene) -> None:
        super().reset(scene)
        self.sent: list[np.ndarray] = []

    def action(self, scene: FoldingScene, observe=None) -> np.ndarray:
        self.sent.append(self.expert.action(scene))
        return self.sent[max(0, len(self.sent) - 1 - self.ticks)]


def test_with_a_lag_a_policy_behind_on_the_expert_path_has_not_departed_and_a_drift_still_has(scene):
    # The expert's first 2 s from seed 3 (the swing out and the reach), and the same commands 0.3 s late.
    expert = FoldingExpert(scene_config=CONFIG)
    scene.reset(3)
    expert.reset(scene)
    path = []
    for _ in range(100):
        path.append(expert.action(scene))
        scene.step(path[-1])
    late = [path[max(0, t - 15)] for t in range(len(path))]
    fk = PinchPoints(CONFIG)

    def trace(a, b, lag: float) -> np.ndarray:
        meter = DiscrepancyMeter(fk, DiscrepancyConfig(lag=lag), CONFIG.control_hz)
        return np.array([meter(x, y) for x, y in zip(a, b, strict=True)])

    plain, tolerant = trace(late, path, 0.0), trace(late, path, 0.5)
    assert plain.tolist() == [discrepancy(fk, x, y, 0.1) for x, y in zip(late, path, strict=True)]
    assert plain.max() > 0.03 and tolerant.max() < 1e-9  # 0.3 s behind: centimetres apart, yet on the path
    assert trace(path, late, 0.5).max() < 1e-9  # ahead of it, likewise
    assert trace(late, path, 0.2).max() > 0.01  # more behind than the lag: a departure again
    # Off the path: the left waist turned 0.1 rad is as far from every recent command as from the current one.
    turned = [x + np.eye(len(x))[0] * 0.1 for x in path]
    off = trace(turned, path, 0.0)[50:]
    assert off.min() > 0.02 and trace(turned, path, 0.5)[50:].min() > 0.5 * off.min()
    # In the closed loop: the plain gate takes over a policy 0.3 s behind the expert for its discrepancy, the
    # lag-tolerant one leaves it to the failure rules; a drift it takes over as before.
    early, reason = first_takeover(scene, Lagging(0.3), "discrepancy")
    later, backstop = first_takeover(scene, Lagging(0.3), "discrepancy", lag=0.5)
    assert reason == "discrepancy" and backstop != "discrepancy" and later > early, (early, later, backstop)
    at, reason = first_takeover(scene, Drifting(), "discrepancy", lag=0.5)
    assert reason == "discrepancy" and at < 2.0


class LetsGoShort:
    """The expert's episode from seed 3, replayed through a real chunk executor (sync, 10 actions committed),
    except that from `cut` s before the expert let go it holds its joints and opens both grippers: a plan that
    lets go short, there to be read before it is executed."""

    name = "lets-go-short"

    def __init__(self, scene, cut: float) -> None:
        expert, hz = FoldingExpert(scene_config=CONFIG), CONFIG.control_hz
        scene.reset(3)
        expert.reset(scene)
        actions = []
        while not scene.step(a := expert.action(scene)).done:
            actions.append(a)
        grippers = list(GRIPPER_INDEX.values())
        shut = next(k for k, a in enumerate(actions) if a[grippers].max() < CLOSED)
        open_at = next(k for k in range(shut, len(actions)) if actions[k][grippers].max() > RELEASE_OPENING) / hz
        k = int(round((open_at - cut) * hz))
        self.lets_go_at = k / hz
        held = actions[k].copy()
        held[grippers] = 1.0
        self.actions = np.array(actions[:k] + [held])  # held to the end

    def reset(self, scene: FoldingScene) -> None:
        hz = scene.config.control_hz

        def replay(t: float) -> np.ndarray:
            return self.actions[min(int(round(t * hz)), len(self.actions) - 1)]

        follow = simulated_policy(replay, 30, hz, (0.0, 0.0), 0.0, seed=0)
        self.executor = ChunkExecutor(follow, "sync", 30, *scene.action_limits(), replan_every=5, hz=hz, commit=10)
        self.executor.reset()

    def action(self, scene: FoldingScene, observe=None) -> np.ndarray:
        return self.executor.step(lambda: scene.t)


def test_with_early_release_the_gate_takes_over_a_plan_that_lets_go_short_before_it_opens(scene):
    # The expert's corners, 0.6 s before it lets go, are still on their way (centimetres short): the policy's
    # plan opens there. The discrepancy alone sees it only once the grippers have opened (the watching expert
    # follows them), too late; reading the plan, the gate takes over before the open, and its hands fold.
    policy = LetsGoShort(scene, cut=0.6)
    at, reason = first_takeover(scene, policy, "discrepancy", threshold=1.0, early_release=0.02)
    # Decided at `lets_go_at` at the latest: before that tick's action, the first that opens. (The executor's plan
    # ramps the opening up over its next 0.1 s; where it crosses the release level depends on the replan phase.)
    assert reason == "early release" and policy.lets_go_at - 0.1 < at <= policy.lets_go_at, (at, policy.lets_go_at)
    late, backstop = first_takeover(scene, policy, "discrepancy", threshold=1.0)
    assert backstop != "early release" and (late is None or late > policy.lets_go_at)
    operator = simulated_operator("discrepancy", CONFIG, discrepancy=DiscrepancyConfig(threshold=1.0,
                                                                                         early_release=0.02))
    rescued = drive(Session(scene, policy, operator, seed=3), operator, 1)[0]
    assert rescued["takeovers"][0] == "early release" and rescued["success"], rescued
    # Left alone (no gate), the same plan does not fold.
    scene.reset(3)
    policy.reset(scene)
    while not (info := scene.step(policy.action(scene))).done:
        pass
    assert not info.outcome.success
    # Within the tolerance the corner is near enough its place: with 10 cm, the same plan is no early release.
    assert first_takeover(scene, policy, "discrepancy", threshold=1.0, early_release=0.1)[1] != "early release"
    with pytest.raises(UsageError, match="early_release"):
        DiscrepancyConfig(early_release=-0.01)


def test_the_discrepancy_gate_leaves_the_expert_alone_and_hands_back_at_a_rest_point(scene):
    operator = simulated_operator("discrepancy", CONFIG, discrepancy=DiscrepancyConfig(threshold=0.01))
    session = Session(scene, NoisyExpert(CONFIG, sigma=0.0), operator, seed=4)
    driven = drive(session, operator, 1)
    assert driven[0]["takeovers"] == [] and driven[0]["success"]  # the expert's own path: no discrepancy
    assert operator.last == 0.0
    # A policy that drifts for a second, then plans as the expert does: taken over, and handed back once its
    # plans agree with the operator's, with both grippers empty.
    releases, folded = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03))
    assert releases and all(held == [None, None] for _, _, held in releases)
    assert releases[0][0] == "policy agrees" and folded


def releases_of_a_recovering_policy(scene, gate: DiscrepancyConfig, policy=None) -> tuple[list, bool]:
    """A policy (by default one that drifts for a second, then plans as the expert does) under the discrepancy
    gate: each hand-back's reason, time and what the grippers held then, and whether the episode folded."""
    operator = simulated_operator("discrepancy", CONFIG, discrepancy=gate)
    session = Session(scene, policy or Drifting(until=1.4), operator, seed=3)
    releases = []
    while not session.results:
        decision = operator.decide(scene, session.last_info, session.gate)
        if decision == "take_over":
            session.take_over()
        elif decision == "release":
            releases.append((operator.reason, scene.t, [scene.held(a) for a in ("left", "right")]))
            session.release()
        operator.before_tick(scene, session.gate, session.policy)
        session.tick()
        operator.after_tick(session.last_action, session.gate)
    return releases, session.results[0]["success"]


def test_with_release_holding_an_agreeing_policy_is_handed_back_mid_fold(scene):
    at_rest, _ = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03))
    anywhere, folded = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03, release_holding=True))
    assert anywhere[0][0] == "policy agrees" and anywhere[0][1] < at_rest[0][1]
    assert anywhere[0][2] != [None, None] and folded


def test_with_release_subtask_a_grasp_taken_over_is_handed_back_once_both_arms_carry(scene):
    at_rest, _ = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03))
    subtask, folded = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03, release_subtask=True))
    reason, t, held = subtask[0]
    assert reason == "sub-task done" and None not in held and t < at_rest[0][1] and folded
    # A policy whose plans would be taken over at once is not handed the carry: the takeover runs to the end.
    never, _ = releases_of_a_recovering_policy(scene, DiscrepancyConfig(threshold=0.03, release_subtask=True),
                                               Drifting())
    assert never == []


def test_discrepancy_is_the_pinch_point_distance_plus_the_gripper_term():
    fk = PinchPoints(CONFIG)
    assert discrepancy(fk, HOME, HOME, 0.1) == 0.0
    moved = HOME.copy()
    moved[0] += 0.1  # the left waist turns: its pinch point swings by about r * 0.1 rad
    radius = np.linalg.norm(fk(HOME)["left"][:2] - np.array([-0.469, 0.5]))
    assert discrepancy(fk, HOME, moved, 0.1) == pytest.approx(2 * radius * np.sin(0.05), rel=1e-3)
    # Weighed by nearness: in full with each arm's aim where the expert's pinch point is, a quarter of it with
    # the aim 15 cm off at near = 5 cm; the gripper term is not weighed.
    at = fk(HOME)
    off = {arm: p + [0.15, 0.0, 0.0] for arm, p in at.items()}
    assert discrepancy(fk, moved, HOME, 0.1, at, 0.05) == pytest.approx(discrepancy(fk, moved, HOME, 0.1))
    assert discrepancy(fk, moved, HOME, 0.1, off, 0.05) == pytest.approx(0.25 * discrepancy(fk, moved, HOME, 0.1))
    shut = HOME.copy()
    shut[GRIPPER_INDEX["right"]] = 0.0  # open (1) against shut (0): 0.1 m at a scale of 0.1 m per opening
    assert discrepancy(fk, HOME, shut, 0.1) == pytest.approx(0.1)
    with pytest.raises(UsageError, match="release_ratio"):
        DiscrepancyConfig(release_ratio=1.5)
    with pytest.raises(UsageError, match="near"):
        DiscrepancyConfig(near=-0.01)
    with pytest.raises(UsageError, match="lag"):
        DiscrepancyConfig(lag=-0.1)
    with pytest.raises(UsageError, match="unknown gate"):
        simulated_operator("eager", CONFIG)


def test_the_threshold_is_the_quantile_of_each_rollouts_largest_discrepancy_held_for_the_persist_time():
    # What the gate would have had to exceed: the largest value a trace stays above for `ticks` ticks in a row.
    assert held_max([0.0, 0.05, 0.05, 0.05, 0.01], 3) == 0.05 and held_max([0.0, 0.05, 0.05, 0.05, 0.01], 4) == 0.01
    drifting = calibrate_threshold(Drifting(), SceneConfig(cameras=(), time_limit=3), 2, seed=3,
                                   gate=DiscrepancyConfig(quantile=0.5))
    expert = calibrate_threshold(NoisyExpert(CONFIG, sigma=0.0), SceneConfig(cameras=(), time_limit=3), 1, seed=3)
    assert expert["threshold"] == 0.0 and expert["ticks"] == 150  # 3 s of no departure at all (nothing folded)
    # The drifting arm departs ever further after 0.4 s: each episode's held maximum is near its last value.
    assert drifting["ticks"] == 300 and drifting["folded"] == 0 and len(drifting["held_max_all"]) == 2
    assert drifting["threshold"] == pytest.approx(np.median(drifting["held_max_all"])) and drifting["threshold"] > 0.05


@pytest.mark.parametrize("gate", ["failure", "discrepancy"])
def test_at_a_takeover_the_expert_that_watched_takes_the_controls_at_the_demonstrators_pace(scene, gate):
    # The policy here is the expert itself (driving from the start), so the operator's first commands after a
    # takeover mid-approach must be the ones that expert goes on to command. An expert started at the
    # takeover instead begins its commanded point at the pose reached: it lags them by centimetres.
    def takeover_gap(watching: bool) -> float:
        operator = simulated_operator(gate, CONFIG, gating=GatingConfig(watching=watching))
        policy = Drifting(until=0.0)  # the expert throughout
        session = Session(scene, policy, operator, seed=3)
        while scene.t < 0.3 - 1e-9:  # the arms swing out from home, the commanded points running ahead
            operator.before_tick(scene, session.gate, session.policy)
            session.tick()
            operator.after_tick(session.last_action, session.gate)
        session.take_over()
        fk, gap = PinchPoints(CONFIG), 0.0
        for _ in range(10):
            expected = policy.expert.action(scene)
            session.tick()
            gap = max(gap, max(np.linalg.norm(fk(session.last_action)[a] - fk(expected)[a]) for a in GRIPPER_INDEX))
        return gap

    assert takeover_gap(watching=True) < 1e-6
    assert takeover_gap(watching=False) > 0.01


def test_resynchronised_hands_take_over_from_the_commands_last_sent_without_a_jump(scene):
    # While the drifting policy drives, the watching expert's own commands stay on its path, centimetres from
    # the arm: as they are, the hands' first command jumps there; resynchronised, it starts at the arm's.
    def first_jump(resync: float) -> float:
        operator = simulated_operator("discrepancy", CONFIG, gating=GatingConfig(resync=resync),
                                      discrepancy=DiscrepancyConfig(threshold=0.03))
        session = Session(scene, Drifting(), operator, seed=3)
        while operator.decide(scene, session.last_info, session.gate) != "take_over":
            operator.before_tick(scene, session.gate, session.policy)
            session.tick()
            operator.after_tick(session.last_action, session.gate)
        sent = operator.fk(scene.command)
        session.take_over()
        session.tick()
        return max(np.linalg.norm(operator.fk(session.last_action)[a] - sent[a]) for a in GRIPPER_INDEX)

    assert first_jump(resync=0.0) > 0.03
    assert first_jump(resync=0.02) < 0.01
    with pytest.raises(UsageError, match="resync"):
        GatingConfig(resync=-0.01)
