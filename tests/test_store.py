"""The store on a real zarr dataset on disk: gating, segments, sealing, schema checks, sampler, crashes."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hgdagger.errors import UsageError
from hgdagger.scene import STATE_NAMES, Observation
from hgdagger.store import Dataset, Recorder, Schema
from hgdagger.store.sampler import ChunkSampler, folded_frames
from hgdagger.store.verify import verify

SCHEMA = Schema(fps=50, cameras=("top", "left_wrist"), image_size=(24, 32), state_names=STATE_NAMES,
                action_names=STATE_NAMES)
HERE = Path(__file__).parent


def obs(step: int, value: float = 0.0) -> Observation:
    images = {c: np.full((24, 32, 3), int(value) % 256, np.uint8) for c in SCHEMA.cameras}
    return Observation(images, np.full(14, value), "fold", step / 50)


def record(ds: Dataset, round_number: int, episodes: list[list[int]], instructions: list[str] | None = None) -> None:
    """Each episode is a list of gates; frame values encode (episode, step)."""
    with Recorder(ds, round_number, policy="test") as rec:
        for e, gs in enumerate(episodes):
            rec.begin_episode(100 + e, instructions[e] if instructions else "fold")
            for t, g in enumerate(gs):
                rec.add_step(obs(t, 1000 * e + t), np.full(14, 1000 * e + t), bool(g))
            rec.end_episode(e % 2 == 0, len(gs) / 50)


@pytest.fixture
def ds(tmp_path):
    return Dataset.create(tmp_path / "ds", SCHEMA)


def test_only_gated_steps_become_frames_and_segments_split_at_release(ds):
    gates = [0, 0, 1, 1, 1, 0, 1, 1, 0, 0, 1]
    record(ds, 1, [gates, [0, 0, 0], [1, 1]])
    r = ds.reader(1)
    assert r.frames == sum(gates) + 2
    # Segments: (episode, start step, length); a release always ends one, even when re-taken next step.
    assert r.segments()[:, :3].tolist() == [[0, 2, 3], [0, 6, 2], [0, 10, 1], [2, 0, 2]]
    assert r.segment_ends().tolist() == [3, 5, 6, 8]
    expected_steps = [t for t, g in enumerate(gates) if g] + [0, 1]
    assert r.read("frame_index").tolist() == expected_steps
    assert r.read("action")[:, 0].tolist() == [t for t in expected_steps[:6]] + [2000, 2001]
    eps = r.episodes()
    assert eps["steps"].tolist() == [11, 3, 2]
    assert eps["human_steps"].tolist() == [6, 0, 2]
    assert eps["takeovers"].tolist() == [3, 0, 1]
    assert eps["first_takeover_step"].tolist() == [2, -1, 0]
    assert eps["success"].tolist() == [True, False, True]
    assert verify(ds)["ok"]


def test_reopen_appends_and_counts_stay_exact(ds):
    record(ds, 1, [[1, 1, 0]])
    record(ds, 1, [[0, 1]])
    r = Dataset.open(ds.path).reader(1)
    assert r.frames == 3 and r.commit.episodes == 2
    assert r.read("episode_index").tolist() == [0, 0, 1]


def test_sealed_round_refuses_writes_and_keeps_its_hash(ds):
    record(ds, 0, [[1, 1, 1]])
    digest = ds.seal(0)
    assert ds.seal(0) == digest  # idempotent
    manifest = json.loads((ds.path / "manifest.json").read_text())
    assert manifest["rounds"]["0"] == {**manifest["rounds"]["0"], "status": "sealed", "hash": digest, "frames": 3}
    with pytest.raises(UsageError, match="sealed"):
        Recorder(Dataset.open(ds.path), 0, policy="test")
    assert verify(Dataset.open(ds.path))["ok"]


def test_schema_mismatch_is_refused(ds):
    other = Schema(fps=30, cameras=SCHEMA.cameras, image_size=SCHEMA.image_size, state_names=STATE_NAMES,
                   action_names=STATE_NAMES)
    with pytest.raises(UsageError, match="fps is 50.0 there but 30"):
        Dataset.open(ds.path, expect=other)
    smaller = Schema(fps=50, cameras=SCHEMA.cameras, image_size=(12, 16), state_names=STATE_NAMES,
                     action_names=STATE_NAMES)
    with pytest.raises(UsageError, match="image_size"):
        Dataset.open_or_create(ds.path, smaller)


def test_two_writers_on_one_round_are_refused(ds):
    first = ds.writer(1, "a")
    with pytest.raises(UsageError, match="another process"):
        Dataset.open(ds.path).writer(1, "b")
    first.close()


def test_unknown_round_and_missing_dataset(ds, tmp_path):
    with pytest.raises(UsageError, match="round 7 does not exist"):
        ds.reader(7)
    with pytest.raises(UsageError, match="no dataset at"):
        Dataset.open(tmp_path / "nothing")


def test_sampler_chunks_never_cross_a_segment_end(ds):
    record(ds, 0, [[1] * 30])
    record(ds, 1, [[0, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1, 0], [1] * 4])
    sampler = ChunkSampler(ds, [0, 1], horizon=5, seed=1)
    r1 = ds.reader(1)
    ends = r1.segment_ends()
    for n, t in sampler.index:
        actions, mask = sampler.chunk(int(n), int(t))
        reader_ends = ds.reader(int(n)).segment_ends()
        end = int(reader_ends[np.searchsorted(reader_ends, t, side="right")])
        valid = min(5, end - t)
        assert mask.tolist() == [True] * valid + [False] * (5 - valid)
        truth = sampler.action[int(n)]
        assert np.array_equal(actions[:valid], truth[t:t + valid])
        assert np.all(actions[valid:] == truth[end - 1])  # padded with the segment's last action
    assert ends.tolist() == [3, 10, 14]
    batch = sampler.sample(16)
    assert batch.images["top"].shape == (16, 24, 32, 3) and batch.actions.shape == (16, 5, 14)
    for i in range(16):  # images and states are the frame's own
        assert batch.images["top"][i, 0, 0, 0] == int(batch.state[i, 0]) % 256


def test_each_sample_carries_the_task_of_its_own_segment(ds):
    record(ds, 0, [[1] * 6, [1, 1, 0, 1, 1, 1], [1] * 4], instructions=["fold", "fold it twice", "fold"])
    sampler = ChunkSampler(ds, [0], horizon=3, seed=0)
    batch = sampler.sample(200, images=False)
    episode = batch.state[:, 0] // 1000  # obs() encodes (episode, step) in the state
    tasks = [ds.schema.tasks[k] for k in batch.task]
    assert set(episode) == {0, 1, 2}
    assert all(t == ("fold it twice" if e == 1 else "fold") for e, t in zip(episode, tasks, strict=True))


def test_sampler_round_weights(ds):
    record(ds, 0, [[1] * 50])
    record(ds, 1, [[1] * 50])
    sampler = ChunkSampler(ds, [0, 1], horizon=3, weights={0: 1.0, 1: 3.0}, seed=0)
    share = (sampler.sample(4000, images=False).round == 1).mean()
    assert 0.72 < share < 0.78


def test_sampler_draws_the_frames_of_episodes_that_did_not_fold_by_their_weight(ds):
    # record(): even episodes fold. Episode 1 (10 frames in 5 segments) does not; 0 and 2 (20 frames each) do.
    record(ds, 1, [[1] * 20, [0, 1, 1, 0] * 5, [1] * 20])
    episode_of = ds.reader(1).read("observation.state")[:, 0] // 1000
    assert folded_frames(ds.reader(1)).tolist() == (episode_of != 1).tolist()
    left_out = ChunkSampler(ds, [1], horizon=3, seed=0, failed_weight=0.0)
    assert len(left_out) == 50 and set(left_out.sample(500, images=False).state[:, 0] // 1000) == {0, 2}
    tripled = ChunkSampler(ds, [1], horizon=3, seed=0, failed_weight=3.0)
    share = (tripled.sample(4000, images=False).state[:, 0] // 1000 == 1).mean()
    assert 0.40 < share < 0.46  # 30 / (40 + 30)
    with pytest.raises(UsageError, match="negative"):
        ChunkSampler(ds, [1], horizon=3, failed_weight=-1.0)


def test_sampler_balances_tasks_whatever_their_frame_counts(ds):
    # Three towel episodes of 30 frames in round 0, one shirt episode of 10 in round 1: 90 against 10 frames.
    record(ds, 0, [[1] * 30] * 3, instructions=["towel"] * 3)
    record(ds, 1, [[1] * 10], instructions=["shirt"])
    shirt = ds.schema.tasks.index("shirt")
    plain = ChunkSampler(ds, [0, 1], horizon=3, seed=0)
    assert 0.07 < (plain.sample(4000, images=False).task == shirt).mean() < 0.13
    balanced = ChunkSampler(ds, [0, 1], horizon=3, seed=0, balance_tasks=True)
    assert 0.46 < (balanced.sample(4000, images=False).task == shirt).mean() < 0.54
    # With the failed episodes left out (record(): episodes 1 of round 0 did not fold), still half each.
    both = ChunkSampler(ds, [0, 1], horizon=3, seed=0, balance_tasks=True, failed_weight=0.0)
    assert 0.46 < (both.sample(4000, images=False).task == shirt).mean() < 0.54


def test_recording_does_not_stall_the_control_loop(ds):
    # Frames that take the writer long to compress (three 480x640 views of noise) handed over as fast as the
    # control thread can: it must be done long before the writer is. A recorder that wrote on the control
    # thread, even one batch at a time, would have written all but the last partial batch by then. (How short
    # each call is, is the benchmark's question: `hgdagger bench store`.)
    big = Schema(fps=50, cameras=("top", "left_wrist", "right_wrist"), image_size=(480, 640),
                 state_names=STATE_NAMES, action_names=STATE_NAMES)
    d = Dataset.create(ds.path.parent / "big", big)
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 255, (480, 640, 3), np.uint8) for c in big.cameras}
    with Recorder(d, 1, policy="test") as rec:
        rec.begin_episode(0, "fold")
        for t in range(100):
            rec.add_step(Observation(images, np.zeros(14), "fold", t / 50), np.zeros(14), True)
        written_when_handed = rec.writer.frames
        rec.end_episode(True, 2.0)
    assert written_when_handed <= 50, written_when_handed
    assert len(rec.stats.stalls) == 100 and d.reader(1).frames == 100


def _check_frames(ds: Dataset, n: int) -> None:
    """Every committed frame holds exactly what the child wrote for its (seed, step)."""
    from store_child import frame_value

    r = ds.reader(n)
    segs = r.segments()
    seed = np.repeat(segs[:, 3], segs[:, 2])  # per frame, from its segment (rows may not exist yet)
    step = r.read("frame_index")
    values = np.array([frame_value(int(e), int(s)) for e, s in zip(seed, step, strict=True)])
    assert np.array_equal(r.read("observation.state")[:, 0], values)
    assert np.array_equal(r.read("observation.images.top")[:, 5, 5, 0], values)
    assert np.array_equal(r.read("action")[:, 0], seed)


def test_sigkill_at_random_moments_loses_nothing_committed(tmp_path):
    """HGDAGGER_KILLS=50 runs the long version reported in docs/benchmarks.md."""
    path = tmp_path / "crash"
    rng = np.random.default_rng(42)
    env = {**os.environ, "PYTHONPATH": f"{HERE}:{os.environ.get('PYTHONPATH', '')}"}
    seed, last = 0, (0, 0, 0)
    kills = int(os.environ.get("HGDAGGER_KILLS", "12"))
    for kill in range(kills):
        child = subprocess.Popen([sys.executable, str(HERE / "store_child.py"), str(path), "1", str(seed)],
                                 stdout=subprocess.PIPE, text=True, env=env)
        # Most kills land while the child writes (timed from its "opened"); every fourth anywhere from its start,
        # start-up and the repair of the last kill included. The first one waits: the dataset must exist.
        if kill % 4 == 3:
            time.sleep(float(rng.uniform(0.0, 2.0)))
        else:
            assert child.stdout.readline() == "opened\n", "the recording child failed to start"
            time.sleep(float(rng.uniform(0.0, 1.0)))
        child.send_signal(signal.SIGKILL)
        out, _ = child.communicate()
        reported = [tuple(map(int, line.split()[1:])) for line in out.splitlines() if line.startswith("committed")]
        if reported:
            last = reported[-1]
        ds = Dataset.open(path)
        r = ds.reader(1)
        assert r.frames >= last[0] and r.commit.segments >= last[1] and r.commit.episodes >= last[2], kill
        assert verify(ds)["ok"], verify(ds)["problems"]
        _check_frames(ds, 1)
        seed = int(r.segments()[:, 3].max()) + 1 if r.commit.segments else seed + 1000
    assert last[2] > 0  # the child did commit episodes between kills
    eps = Dataset.open(path).reader(1).episodes()
    assert not eps["complete"].all()  # some kills cut an episode short: their rows were added on reopen
    print(f"{kills} kills: {r.frames} frames, {r.commit.segments} segments, {len(eps['seed'])} episodes "
          f"({int((~eps['complete']).sum())} cut short) all verified")


def test_a_sealed_round_copies_into_a_new_dataset_checked_and_open_for_more(ds, tmp_path):
    record(ds, 0, [[1, 1, 1], [1, 1]])
    with pytest.raises(UsageError, match="still open"):
        Dataset.create(tmp_path / "early", SCHEMA).copy_round(ds, 0)
    digest = ds.seal(0)
    copy = Dataset.create(tmp_path / "copy", ds.schema)
    copy.copy_round(ds, 0)
    assert copy.info(0).status == "open" and copy.content_hash(0) == digest
    record(copy, 0, [[1, 1, 1, 1]])
    r = Dataset.open(copy.path).reader(0)
    assert r.frames == 9 and r.commit.episodes == 3
    assert r.read("action")[:5, 0].tolist() == ds.reader(0).read("action")[:, 0].tolist()
    assert ds.content_hash(0) == digest and verify(Dataset.open(copy.path))["ok"]  # the source is untouched
    with pytest.raises(UsageError, match="already exists"):
        copy.copy_round(ds, 0)
    # A source changed after sealing is refused and leaves nothing behind.
    chunk = next(p for p in sorted((ds.round_path(0) / "data/action").rglob("*"))
                 if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"not a blosc frame" * 10)
    target = Dataset.create(tmp_path / "second", ds.schema)
    with pytest.raises(UsageError, match="no longer matches its recorded hash"):
        target.copy_round(ds, 0)
    assert Dataset.open(target.path).rounds() == [] and list((target.path / "rounds").iterdir()) == []
