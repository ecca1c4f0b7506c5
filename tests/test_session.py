"""The gated session without a browser: exact gated recording, smooth handover, stale chunks dropped,
the simulated operator and `hgdagger collect`."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hgdagger.demos import schema_for
from hgdagger.errors import UsageError
from hgdagger.experts.noisy import NoisyExpert
from hgdagger.operators import GatingConfig, ScriptedOperator, TeleopOperator
from hgdagger.policy_controller import PolicyController
from hgdagger.report import intervention_summary
from hgdagger.scene import FoldingScene, SceneConfig, get_task
from hgdagger.scene.observation import JOINT_INDEX
from hgdagger.session import Session
from hgdagger.store import Dataset, Recorder
from hgdagger.training import untrained_checkpoint

CONFIG = SceneConfig(image_height=48, image_width=64)


@pytest.fixture(scope="module")
def scene():
    s = FoldingScene(CONFIG)
    yield s
    s.close()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real tiny policy (random weights) whose actions stay near the home pose."""
    return untrained_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")


def test_only_gated_steps_are_recorded_exactly(scene, tmp_path):
    dataset = Dataset.create(tmp_path / "d", schema_for(CONFIG))
    operator = TeleopOperator(CONFIG)
    session = Session(scene, NoisyExpert(CONFIG), operator, Recorder(dataset, 1, "noisy-expert"), seed=3,
                      round_number=1)
    plan = [(5, "take_over"), (12, "release"), (20, "take_over"), (24, "reset"), (30, "take_over"),
            (33, "release"), (40, None)]  # (tick, what happens before it)
    actions, tick = [], 0
    for at, what in plan:
        while tick < at:
            gate = session.gate
            session.tick()
            if gate:
                actions.append(scene.command.copy())  # what was executed, i.e. the operator's action
            tick += 1
        if what is not None:
            getattr(session, what)()
    session.close()
    table = dataset.episode_table(1)
    assert list(table["steps"]) == [24, 16]  # the reset ended the first episode; close logged the second
    assert list(table["human_steps"]) == [11, 3] and list(table["takeovers"]) == [2, 1]
    assert list(table["first_takeover_step"]) == [5, 6]
    # Released at ticks 12 and 33; the takeover at 20 was still held when the reset ended its episode.
    assert list(table["handed_back"]) == [1, 1]
    assert intervention_summary(table)["handed_back"] == pytest.approx(2 / 3)
    reader = dataset.reader(1)
    segments = reader.segments()
    assert [tuple(s[:3]) for s in segments] == [(0, 5, 7), (0, 20, 4), (1, 6, 3)]
    assert reader.frames == len(actions) == 14
    np.testing.assert_allclose(reader.read("action"), np.array(actions, dtype=np.float32))
    assert session.status().round_human_steps == 14 and session.status().round_steps == 40


def test_a_task_switch_brings_the_new_garment_next_episode_and_records_it_under_its_task(tmp_path):
    config = SceneConfig(cameras=())
    dataset = Dataset.create(tmp_path / "d", schema_for(config))
    session = Session(FoldingScene(config), NoisyExpert(config), TeleopOperator(config),
                      Recorder(dataset, 1, "noisy-expert"), seed=3, round_number=1)
    with pytest.raises(UsageError, match="unknown task 'sock'"):
        session.set_task("sock")
    towel = session.scene
    session.set_task("pants")
    for _ in range(3):
        session.tick()
    assert session.scene is towel and session.status().next_task == "pants"  # the towel's episode runs on
    session.take_over()
    session.tick()
    session.reset()
    assert session.scene.task.name == "pants" and session.status().stage == "stage 1 of 2"
    assert session.instruction == session.scene.instruction == get_task("pants").instruction
    for k in range(4):
        if k == 1:
            session.take_over()
        session.tick()
    points = session.scene.keypoints().reshape(-1)
    session.close()
    towel.close()
    table, reader = dataset.episode_table(1), dataset.reader(1)
    assert [dataset.schema.tasks[k] for k in table["task_index"]] == [get_task("towel").instruction,
                                                                     get_task("pants").instruction]
    assert reader.segments()[:, 4].tolist() == table["task_index"].tolist()
    assert np.allclose(reader.read("observation.keypoints")[-1], points, atol=0.01)  # the pants' keypoints


def test_take_over_starts_from_the_commanded_pose_without_a_jump(scene, checkpoint):
    for operator in (TeleopOperator(CONFIG), ScriptedOperator(scene_config=CONFIG)):
        session = Session(scene, PolicyController(checkpoint), operator, seed=11)
        for _ in range(30):
            session.tick()
        last = scene.command.copy()
        session.take_over()
        session.tick()
        jump = np.max(np.abs(scene.command[JOINT_INDEX] - last[JOINT_INDEX]))
        # At most one tick of the joints' rate limit (3 rad/s at 50 Hz).
        assert jump <= 3.0 / 50 + 1e-9, (operator.name, jump)
        if operator.name == "browser":
            assert jump < 0.01, jump  # the gizmo targets sit where the arm was commanded: the IK holds it
        assert session.gate


def test_release_discards_the_stale_chunk_and_infers_from_a_fresh_observation(scene, checkpoint):
    policy = PolicyController(checkpoint, mode="rtc", replan_every=5)
    session = Session(scene, policy, TeleopOperator(CONFIG), seed=12)
    for _ in range(25):
        session.tick()
        time.sleep(0.005)
    session.take_over()
    for _ in range(10):
        session.tick()
    held = scene.command.copy()
    released_at = scene.t
    chunks = policy.executor.stats.chunks
    session.release()
    session.tick()
    np.testing.assert_array_equal(scene.command, held)  # holds: no action of the stale chunk runs
    while True:  # ticks until the fresh chunk arrives (drives time by it, not by the clock)
        session.tick()
        if policy.executor.stats.chunks > chunks or not policy.executor.wait_for_chunk(120):
            break
    # The chunk now running was inferred from the observation at the release, not before it.
    assert policy.executor.stats.chunks == chunks + 1
    assert policy.chunk_times[-1] == pytest.approx(released_at)


def hgdagger(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)


def test_the_simulated_operator_leaves_the_expert_alone(scene):
    operator = ScriptedOperator(GatingConfig(), scene_config=CONFIG)
    session = Session(scene, NoisyExpert(CONFIG, sigma=0.0), operator, seed=21)
    while not session.results:
        assert operator.decide(scene, session.last_info, session.gate) is None
        session.tick()
    assert session.results[0]["success"] and session.results[0]["human_steps"] == 0


def test_collect_writes_a_round_whose_episode_log_gives_the_intervention_rate(tmp_path):
    path = tmp_path / "towel"
    r = hgdagger("collect", "--operator", "scripted", "--policy", "noisy-expert", "--round", "1", "--episodes", "2",
                 "--dataset", str(path), "--seed", "5", "--image-size", "48x64", "--time-limit", "6", "--json",
                 cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    table = Dataset.open(path).episode_table(1)
    totals = out["round_totals"]
    assert totals["episodes"] == 2 and sum(out["takeover_reasons"].values()) == int(table["takeovers"].sum()) > 0
    assert [(e["seed"], len(e["takeovers"])) for e in out["per_episode"]] == list(
        zip(table["seed"].tolist(), table["takeovers"].tolist(), strict=True))  # a reason for each takeover
    assert totals["intervention_rate"] == pytest.approx(table["human_steps"].sum() / table["steps"].sum())
    assert Dataset.open(path).info(1).frames == totals["human_steps"] > 0
    # Without --seed, round n's seeds start at 10,000 n and go on after the episodes the round holds.
    more = hgdagger("collect", "--policy", "noisy-expert", "--round", "1", "--episodes", "1", "--dataset", str(path),
                    "--image-size", "48x64", "--time-limit", "6", "--json", cwd=tmp_path)
    assert more.returncode == 0, more.stderr
    assert Dataset.open(path).episode_table(1)["seed"].tolist() == [5, 6, 10_002]
    for args, needle in [(("--round", "0"), "round 0 holds the demonstrations"),
                         (("--round", "3"), "would leave a gap"),
                         (("--operator", "human"), "unknown operator"),
                         (("--policy", str(tmp_path / "nothing")), "no checkpoint at")]:
        bad = hgdagger("collect", "--episodes", "1", "--dataset", str(path), *args, cwd=tmp_path)
        assert bad.returncode == 2 and needle in bad.stderr.strip().splitlines()[-1], bad.stderr
