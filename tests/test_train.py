"""The trainer on the real tiny policy: loss falls, checkpoints, resume, and torchrun (gloo) equivalence."""

import itertools
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from policy import PolicyConfig, VLAPolicy
from policy.checkpoint import load_checkpoint
from policy.train import TrainConfig, train

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from ddp_child import global_batch  # noqa: E402


def small_policy() -> VLAPolicy:
    torch.manual_seed(0)
    return VLAPolicy(replace(PolicyConfig(), horizon=8, rtc_max_delay=3))


def test_training_lowers_the_loss_and_writes_a_checkpoint(tmp_path):
    losses = train(small_policy(), itertools.repeat(global_batch()), TrainConfig(steps=40, lr=2e-3, warmup=5),
                   out=tmp_path / "ckpt", lineage={"rounds": {"0": "abc"}})
    assert len(losses) == 40 and losses[-1] < losses[0] / 3
    lineage = json.loads((tmp_path / "ckpt" / "lineage.json").read_text())
    assert lineage["rounds"] == {"0": "abc"} and lineage["steps"] == 40 and len(lineage["loss_curve"]) == 40
    assert load_checkpoint(tmp_path / "ckpt").cfg.horizon == 8


class Interrupted(Exception):
    pass


def batches_then_crash(n: int):
    for _ in range(n):
        yield global_batch()
    raise Interrupted


def test_resume_after_an_interruption_matches_an_uninterrupted_run(tmp_path):
    out, cfg = tmp_path / "ckpt", TrainConfig(steps=10, lr=1e-3, warmup=2, checkpoint_every=3)
    with pytest.raises(Interrupted):
        train(small_policy(), batches_then_crash(7), cfg, out=out)  # dies during step 8; last checkpoint: 6
    assert json.loads((out / "lineage.json").read_text())["steps"] == 6
    resumed = train(load_checkpoint(out).train(), itertools.repeat(global_batch()), cfg, out=out, resume=True)
    straight = train(small_policy(), itertools.repeat(global_batch()), cfg)
    assert len(resumed) == 10
    assert resumed == pytest.approx(straight, rel=1e-4)  # weights, optimiser state and schedule all came back


@pytest.mark.skipif(shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists(),
                    reason="torchrun not installed")
def test_torchrun_two_processes_match_one(tmp_path):
    torchrun = str(Path(sys.executable).parent / "torchrun")
    env = {**os.environ, "PYTHONPATH": f"{HERE.parent}:{HERE}", "OMP_NUM_THREADS": "1"}
    one = subprocess.run([sys.executable, str(HERE / "ddp_child.py"), str(tmp_path / "one.json")], env=env,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([torchrun, "--nproc-per-node", "2", "--master-port", "29517", str(HERE / "ddp_child.py"),
                          str(tmp_path / "two.json")], env=env, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = json.loads((tmp_path / "one.json").read_text()), json.loads((tmp_path / "two.json").read_text())
    assert len(a) == len(b) == 4
    assert b == pytest.approx(a, rel=1e-3)


def test_the_checkpoint_holds_the_weight_average_and_the_raw_weights_resume(tmp_path):
    from safetensors.torch import load_file

    def weights(out: Path) -> tuple[dict, dict]:
        raw = load_file(str(out / "optimizer.safetensors"))
        return load_file(str(out / "model.safetensors")), {k[len("weights."):]: v for k, v in raw.items()
                                                           if k.startswith("weights.")}

    policy = small_policy()
    start = {k: v.clone() for k, v in policy.state_dict().items()}
    cfg = TrainConfig(steps=30, lr=1e-3, warmup=2, ema=0.9, checkpoint_every=10)
    with pytest.raises(Interrupted):  # dies during step 21; the checkpoint of step 20 stays
        train(policy, batches_then_crash(20), cfg, out=tmp_path / "ckpt")
    saved, raw = weights(tmp_path / "ckpt")
    name = "expert.action_out.weight"
    # The average lies between the start and the latest weights, closer to the latest than the start is.
    assert not torch.equal(saved[name], raw[name])
    assert (saved[name] - raw[name]).norm() < (start[name] - raw[name]).norm()
    # Resumed, the run goes on from the raw weights and the average kept in the checkpoint: both end as in
    # one uninterrupted run (an average started afresh, or raw weights replaced by the average, would not).
    resumed = load_checkpoint(tmp_path / "ckpt").train()
    train(resumed, itertools.repeat(global_batch()), cfg, out=tmp_path / "ckpt", resume=True)
    train(small_policy(), itertools.repeat(global_batch()), cfg, out=tmp_path / "straight")
    (resumed_avg, resumed_raw), (straight_avg, straight_raw) = weights(tmp_path / "ckpt"), weights(
        tmp_path / "straight")
    for key in (name, "expert.action_in.weight"):
        torch.testing.assert_close(resumed_raw[key], straight_raw[key], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(resumed_avg[key], straight_avg[key], rtol=1e-4, atol=1e-6)
    assert torch.equal(resumed.state_dict()[name], resumed_avg[name])  # the caller holds what the checkpoint holds
    plain = small_policy()
    train(plain, itertools.repeat(global_batch()), TrainConfig(steps=20, lr=1e-3, warmup=2, ema=0.0),
          out=tmp_path / "plain")
    plain_saved, plain_raw = weights(tmp_path / "plain")
    assert torch.equal(plain_saved[name], plain_raw[name])  # ema=0: the average is the latest


def test_a_round_the_policy_was_not_trained_on_shows_in_its_fit_and_training_on_it_lowers_it(tmp_path):
    # Towel demonstrations as round 0, shirt ones (other motions, other keypoints) as round 1: a state-lane
    # policy trained on round 0 alone fits round 1's frames far worse than its own, by fixed draws that give
    # the same figure again; trained on both, it fits round 1 better.
    from hgdagger.demos import record_demos
    from hgdagger.report import fitted
    from hgdagger.scene import SceneConfig
    from hgdagger.store import Dataset
    from hgdagger.store.sampler import ChunkSampler
    from hgdagger.training import fit_by_round, train_on_rounds

    data = tmp_path / "ds"
    record_demos(data, SceneConfig(cameras=(), time_limit=2.0), 2, 0)
    record_demos(data, SceneConfig(task="shirt", cameras=(), time_limit=2.0), 1, 0, round_number=1)
    towel = train_on_rounds(data, [0], tmp_path / "towel", preset="state", steps=80, batch_size=16, lr=2e-3)
    assert set(towel["fit"]) == {"0"}
    assert json.loads((tmp_path / "towel" / "lineage.json").read_text())["fit"] == towel["fit"]
    ds = Dataset.open(data)
    policy = load_checkpoint(tmp_path / "towel")
    fit = fit_by_round(policy, ChunkSampler(ds, [0, 1], policy.cfg.horizon), ds.schema.tasks)
    assert fit[0] == pytest.approx(towel["fit"]["0"], rel=1e-6)  # the draws are fixed
    assert fit[1] > 3 * fit[0], fit
    both = train_on_rounds(data, [0, 1], tmp_path / "both", steps=80, batch_size=16, lr=2e-3, parent=tmp_path / "towel")
    assert both["fit"]["1"] < fit[1] / 2, (both["fit"], fit)
    assert fitted(both["fit"], 1) == (f"flow loss on the demonstrations {both['fit']['0']:.3f}, on round 1's frames "
                                      f"{both['fit']['1']:.3f} (fixed draws)")
