"""The low-dimensional lane end to end: a two-chain state-lane experiment with the discrepancy gate, its joint
report (per round the spread across chains, the pooled comparison with BC), camera-less datasets with
keypoints, the image lane's refusal of them, and the keypoints through LeRobot and back."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hgdagger.scene import STATE_NAMES, Observation
from hgdagger.store import Dataset, Recorder, Schema
from policy.checkpoint import read_config


def hgdagger(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True,
                          timeout=900, cwd=cwd, env=os.environ)


EXPERIMENT = ("experiment", "--preset", "state", "--gate", "discrepancy", "--chains", "2", "--rounds", "2",
              "--demo-episodes", "2", "--episodes-per-round", "1", "--bc-steps", "4", "--round-steps", "2",
              "--eval-episodes", "2", "--time-limit", "5", "--calibration-episodes", "1")


@pytest.fixture(scope="module")
def chains(tmp_path_factory) -> tuple[Path, dict]:
    cwd = tmp_path_factory.mktemp("chains")
    r = hgdagger(*EXPERIMENT, "--dataset", "./exp", "--json", cwd=cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    return cwd, json.loads(r.stdout)


def test_two_chains_report_every_round_with_its_spread_and_the_pooled_comparison_with_bc(chains):
    cwd, result = chains
    assert [c["dataset"] for c in result["chains"]] == ["exp-chain0", "exp-chain1"]
    assert [r["round"] for r in result["rounds"]] == [0, 1, 2]
    for row in result["rounds"]:
        per_chain = [next(r for r in c["rounds"] if r["round"] == row["round"]) for c in result["chains"]]
        success = row["autonomous_success"]
        assert success["chains"] == [r["autonomous_success"] for r in per_chain]
        assert success["mean"] == pytest.approx(np.mean(success["chains"]))
        assert success["min"] <= success["mean"] <= success["max"]
        if row["round"] >= 1:
            rates = [r["intervention_rate"] for r in per_chain]
            assert row["intervention_rate"]["chains"] == rates and all(0 < x < 1 for x in rates)
            assert row["intervention_rate"]["sd"] == pytest.approx(np.std(rates, ddof=1))
    bc = result["bc_baseline"]["autonomous_success"]
    assert bc["chains"] == [c["bc_baseline"]["autonomous_success"] for c in result["chains"]]
    pooled = result["last_vs_bc"]
    assert pooled["chains"] == 2 and len(pooled["per_chain"]) == 2
    assert pooled["gained"] == sum(p["gained"] for p in pooled["per_chain"]) and 0 <= pooled["p"] <= 1
    assert pooled["gained"] + pooled["lost"] <= 4  # two held-out seeds in each of two chains
    assert result["chain_seconds"]["mean"] > 0
    page = (cwd / result["files"]["html"]).read_text()
    assert page.count("data:image/png;base64,") == 2 and "2 chains" in page
    again = json.loads(hgdagger("report", "--dataset", "./exp", "--json", cwd=cwd).stdout)  # read back from disk
    assert again["rounds"] == result["rounds"] and again["last_vs_bc"] == result["last_vs_bc"]


def test_each_chain_has_its_own_seeds_a_calibrated_gate_and_camera_less_frames_with_keypoints(chains):
    cwd, result = chains
    for k in (0, 1):
        ds = Dataset.open(cwd / f"exp-chain{k}")
        assert ds.schema.cameras == () and len(ds.schema.keypoint_names) == 9
        assert ds.episode_table(0)["seed"].tolist() == [1000 * k, 1000 * k + 1]
        assert ds.episode_table(1)["seed"].tolist() == [10_000 + 1000 * k]
        keypoints = ds.reader(0).read("observation.keypoints")
        assert keypoints.shape == (ds.info(0).frames, 27) and np.ptp(keypoints[:, 2::3]) > 0.02  # corners lifted
        gate = json.loads((cwd / "checkpoints" / f"exp-chain{k}" / "round_000" / "gate.json").read_text())
        # Calibrated on a seed the chain's round-0 policy never saw, not on its demonstrations'.
        assert gate["threshold"] > 0 and gate["episodes"] == 1 and gate["seed"] == 1000 * k + 500
        lineage = json.loads((cwd / "checkpoints" / f"exp-chain{k}" / "round_002" / "lineage.json").read_text())
        assert lineage["seed"] == k and lineage["preset"] == "state"
        kept = json.loads((cwd / "checkpoints" / f"exp-chain{k}" / "round_002" / "evaluations.json").read_text())
        assert [e["seed"] for e in kept[0]["results"]] == [5000, 5001]  # the same held-out seeds in every chain
    # The round-1 episodes of both chains were gated by the calibrated threshold.
    phases = json.loads((cwd / "reports" / "exp-chain0" / "phases.json").read_text())
    assert phases["0"]["calibrate_s"] > 0
    refused = hgdagger(*EXPERIMENT, "--dataset", "./wide", "--demo-episodes", "501", cwd=cwd)
    assert refused.returncode == 2 and "at most 500 demonstrations and 500 calibration episodes" in \
        refused.stderr.strip().splitlines()[-1], refused.stderr
    assert not (cwd / "wide-chain0").exists()


def test_the_failure_gate_starts_from_the_same_round_0_and_a_chain_of_its_own_is_not_overwritten(chains):
    cwd, _ = chains
    args = [a for a in EXPERIMENT if a != "discrepancy"]
    args[args.index("--gate") + 1:args.index("--gate") + 1] = ["failure"]
    args[args.index("--rounds") + 1] = "1"
    del args[args.index("--chains"):args.index("--chains") + 2]  # one chain at a time here
    r = hgdagger(*args, "--chain", "1", "--dataset", "./fail", "--round0-from", "./exp", "--json", cwd=cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "copied from exp-chain1" in r.stderr
    source, copy = Dataset.open(cwd / "exp-chain1"), Dataset.open(cwd / "fail-chain1")
    assert copy.info(0).status == "sealed" and copy.info(0).hash == source.info(0).hash
    assert copy.episode_table(0)["seed"].tolist() == [1000, 1001]  # chain 1's demonstrations
    assert copy.episode_table(1)["seed"].tolist() == [11_000]
    ckpt = cwd / "checkpoints"
    for name in ("model.safetensors", "evaluations.json", "gate.json"):
        assert (ckpt / "fail-chain1" / "round_000" / name).read_bytes() == \
            (ckpt / "exp-chain1" / "round_000" / name).read_bytes()
    phases = [json.loads((cwd / "reports" / d / "phases.json").read_text())["0"] for d in ("exp-chain1", "fail-chain1")]
    assert {k: v for k, v in phases[0].items() if k.endswith("_s")} == phases[1]  # what round 0 cost, paid once
    # A dataset with a round 0 of its own is refused, and nothing in it changes.
    before = Dataset.open(cwd / "exp-chain0").info(0).hash
    r = hgdagger(*args, "--dataset", "./exp-chain0", "--round0-from", "./fail-chain1", cwd=cwd)
    assert r.returncode == 2 and "holds a round 0 of its own" in r.stderr.strip().splitlines()[-1], r.stderr
    assert Dataset.open(cwd / "exp-chain0").info(0).hash == before
    r = hgdagger(*args, "--dataset", "./new", "--round0-from", "./missing", cwd=cwd)
    assert r.returncode == 2 and "has no finished round 0" in r.stderr.strip().splitlines()[-1], r.stderr
    assert not (cwd / "new").exists()


def test_a_looser_gate_quantile_recalibrates_a_copied_round_0(chains):
    """The same round 0 with `--gate-quantile 0.99`: the copied calibration (0.95) is not reused; the new
    threshold is the higher quantile of the same rollouts' discrepancy."""
    cwd, _ = chains
    args = list(EXPERIMENT)
    args[args.index("--rounds") + 1] = "1"
    del args[args.index("--chains"):args.index("--chains") + 2]
    r = hgdagger(*args, "--chain", "0", "--dataset", "./loose", "--round0-from", "./exp", "--gate-quantile", "0.99",
                 cwd=cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(quantile 0.99)" in r.stdout + r.stderr
    kept = (cwd / "checkpoints" / d / "round_000" / "gate.json" for d in ("exp-chain0", "loose-chain0"))
    tight, loose = (json.loads(path.read_text()) for path in kept)
    assert (tight["quantile"], loose["quantile"]) == (0.95, 0.99)
    assert loose["threshold"] >= tight["threshold"] and loose["episodes"] == tight["episodes"]
    r = hgdagger(*args, "--dataset", "./bad", "--gate-quantile", "1.5", cwd=cwd)
    assert r.returncode == 2 and "--gate-quantile 1.5 is outside (0, 1)" in r.stderr.strip().splitlines()[-1]
    assert not (cwd / "bad").exists()


def test_rounds_from_scratch_train_each_round_and_bc_afresh_on_all_their_data(chains):
    cwd, _ = chains
    args = list(EXPERIMENT)
    args[args.index("--rounds") + 1] = "1"
    args[args.index("--bc-steps") + 1] = "3"
    del args[args.index("--chains"):args.index("--chains") + 2]
    r = hgdagger(*args, "--chain", "0", "--dataset", "./fresh", "--round0-from", "./exp", "--rounds-from-scratch",
                 cwd=cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    ckpt = cwd / "checkpoints"
    for name in ("fresh-chain0/round_001", "fresh-chain0-bc/round_000"):
        lineage = json.loads((ckpt / name / "lineage.json").read_text())
        assert lineage["parent"] is None and lineage["train"]["steps"] == 3, (name, lineage)
    assert json.loads((ckpt / "fresh-chain0/round_001/lineage.json").read_text())["rounds"].keys() == {"0", "1"}
    continued = json.loads((ckpt / "exp-chain0/round_001/lineage.json").read_text())
    assert continued["parent"].endswith("exp-chain0/round_000") and continued["train"]["steps"] == 2


def test_the_image_lane_refuses_a_camera_less_dataset_and_the_state_lane_an_old_one(chains, tmp_path):
    cwd, _ = chains
    r = hgdagger("train", "--dataset", "./exp-chain0", "--preset", "tiny", "--steps", "1", "--out", str(tmp_path / "x"),
                 cwd=cwd)
    assert r.returncode == 2 and "recorded without cameras" in r.stderr.strip().splitlines()[-1], r.stderr
    assert not (tmp_path / "x").exists()
    # A dataset recorded before keypoints were (its schema names none): the state lane has nothing to see.
    old = Dataset.create(tmp_path / "old", Schema(fps=50, cameras=("top",), image_size=(24, 32),
                                                  state_names=STATE_NAMES, action_names=STATE_NAMES))
    with Recorder(old, 0, policy="test") as rec:
        rec.begin_episode(0, "fold")
        for t in range(60):
            rec.add_step(Observation({"top": np.zeros((24, 32, 3), np.uint8)}, np.zeros(14), "fold", t / 50),
                         np.zeros(14), True)
        rec.end_episode(True, 1.2)
    r = hgdagger("train", "--dataset", str(tmp_path / "old"), "--preset", "state", "--steps", "1", "--out",
                 str(tmp_path / "y"), cwd=cwd)
    assert r.returncode == 2 and "needs 9 garment keypoints" in r.stderr.strip().splitlines()[-1], r.stderr
    assert not (tmp_path / "y").exists()


def test_the_wide_state_preset_trains_on_the_same_dataset_at_twice_the_width_without_an_instruction(chains, tmp_path):
    cwd, _ = chains
    for preset in ("state", "state-wide"):
        r = hgdagger("train", "--dataset", "./exp-chain0", "--preset", preset, "--steps", "2", "--out",
                     str(tmp_path / preset), cwd=cwd)
        assert r.returncode == 0, r.stderr
    configs = {p: read_config(tmp_path / p) for p in ("state", "state-wide")}
    assert {p: c.backbone.hidden_size for p, c in configs.items()} == {"state": 64, "state-wide": 128}
    assert not any(c.instruction_token for c in configs.values())  # one task: no instruction to read


def test_keypoints_travel_through_lerobot_and_back(chains, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cwd, _ = chains
    out = tmp_path / "lerobot"
    r = hgdagger("export", "lerobot", "--dataset", "./exp-chain0", "--out", str(out), "--rounds", "0", cwd=cwd)
    assert r.returncode == 0, r.stderr
    stored = Dataset.open(cwd / "exp-chain0").reader(0).read("observation.keypoints")
    lr = LeRobotDataset(repo_id="local/lerobot", root=out)
    feature = lr.meta.features["observation.keypoints"]
    assert feature["shape"] == [27] or tuple(feature["shape"]) == (27,)
    assert feature["names"][:3] == ["keypoint_0.x", "keypoint_0.y", "keypoint_0.z"]
    np.testing.assert_allclose(np.asarray(lr[0]["observation.keypoints"]), stored[0], rtol=1e-6)
    r = hgdagger("import", "lerobot", "--repo", str(out), "--dataset", str(tmp_path / "back"), cwd=cwd)
    assert r.returncode == 0, r.stderr
    back = Dataset.open(tmp_path / "back")
    assert back.schema.cameras == () and back.schema.keypoint_names[0] == "keypoint_0"
    np.testing.assert_allclose(back.reader(0).read("observation.keypoints"), stored, rtol=1e-6)
