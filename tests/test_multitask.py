"""Several tasks in one run: the state lane told the task by its instruction, demonstrations of two garments
mixed seed by seed in one round, and an evaluation with figures per task."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hgdagger.scene import get_task
from hgdagger.store import Dataset
from policy.checkpoint import read_config
from policy.config import get_preset
from policy.model import VLAPolicy


def hgdagger(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True,
                          timeout=900, cwd=cwd, env=os.environ)


def test_the_state_lane_reads_its_instruction_only_with_the_instruction_token():
    torch.manual_seed(0)
    told, blind = VLAPolicy(replace(get_preset("state"), instruction_token=True)), VLAPolicy(get_preset("state"))
    keypoints, state = torch.randn(1, 27), torch.randn(1, 14)
    towel, shirt = get_task("towel").instruction, get_task("shirt").instruction
    with torch.no_grad():
        a, b = (told.encode(keypoints, [text], state) for text in (towel, shirt))
        c, d = (blind.encode(keypoints, [text], state) for text in (towel, shirt))
    assert a.mask.shape[1] == d.mask.shape[1] + 1 == 9 + 2  # the instruction, nine keypoints, the state
    assert not torch.allclose(a.keys[0], b.keys[0])  # told apart
    assert torch.equal(c.keys[0], d.keys[0])  # without the token the instruction changes nothing


def test_two_tasks_mix_seed_by_seed_in_demos_and_come_per_task_in_eval(tmp_path):
    r = hgdagger("demos", "--task", "towel,shirt", "--episodes", "2", "--seed", "40", "--dataset", "./mt",
                 "--no-cameras", "--time-limit", "3", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["episodes"] == 4
    ds = Dataset.open(tmp_path / "mt")
    segments = ds.reader(0).segments()
    instructions = [ds.schema.tasks[k] for k in segments[:, 4]]
    towel, shirt = get_task("towel").instruction, get_task("shirt").instruction
    assert instructions == [towel, shirt, towel, shirt] and list(segments[:, 3]) == [40, 40, 41, 41]

    r = hgdagger("train", "--dataset", "./mt", "--preset", "state", "--steps", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert read_config(tmp_path / "checkpoints" / "mt" / "train").instruction_token  # two tasks: it is told which
    r = hgdagger("eval", "--policy", "checkpoints/mt/train", "--task", "shirt,towel", "--episodes", "2",
                 "--seed", "5000", "--time-limit", "1", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads(r.stdout)
    assert result["task"] == "shirt,towel" and result["episodes"] == 4
    assert [(e["task"], e["seed"]) for e in result["results"]] == [
        ("shirt", 5000), ("towel", 5000), ("shirt", 5001), ("towel", 5001)]
    assert list(result["tasks"]) == ["shirt", "towel"]
    for name, figures in result["tasks"].items():
        mine = [e for e in result["results"] if e["task"] == name]
        assert figures["episodes"] == 2
        assert figures["mean_progress"] == np.mean([e["progress"] for e in mine])
    assert result["mean_progress"] == np.mean([e["progress"] for e in result["results"]])

    bad = hgdagger("eval", "--task", "towel,towel", cwd=tmp_path)
    assert bad.returncode == 2 and "twice" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = hgdagger("demos", "--task", "towel,shrit", "--dataset", "./other", cwd=tmp_path)
    assert bad.returncode == 2 and "shirt" in bad.stderr and not (tmp_path / "other").exists()


def test_a_two_task_experiment_reports_every_figure_per_task(tmp_path):
    r = hgdagger("experiment", "--preset", "state", "--gate", "discrepancy", "--task", "towel,shirt",
                 "--chains", "2", "--rounds", "1", "--demo-episodes", "1", "--episodes-per-round", "1",
                 "--bc-steps", "4", "--round-steps", "2", "--eval-episodes", "1", "--time-limit", "4",
                 "--calibration-episodes", "2", "--dataset", "./mt", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(r.stdout)
    for chain in result["chains"]:
        for row in chain["rounds"]:
            tasks = row["tasks"]
            assert list(tasks) == ["towel", "shirt"]
            assert sum(t["episodes"] for t in tasks.values()) == row["episodes"] == 2  # one of each a round
            for key in ("steps", "human_steps"):
                assert sum(t[key] for t in tasks.values()) == row[key]
            assert all(t["eval_episodes"] == 1 for t in tasks.values()) and row["eval_episodes"] == 2
            assert row["autonomous_progress"] == np.mean([t["autonomous_progress"] for t in tasks.values()])
            assert all(0 <= t["intervention_rate"] <= 1 for t in tasks.values())
        assert list(chain["bc_baseline"]["tasks"]) == ["towel", "shirt"]
    for row in result["rounds"]:  # across chains, task by task
        for name in ("towel", "shirt"):
            per_chain = [next(r for r in c["rounds"] if r["round"] == row["round"])["tasks"][name]
                         for c in result["chains"]]
            success = row["tasks"][name]["autonomous_success"]
            assert success["chains"] == [t["autonomous_success"] for t in per_chain]
    ds = Dataset.open(tmp_path / "mt-chain1")
    shown = [ds.schema.tasks[k] for k in ds.episode_table(1)["task_index"]]
    assert shown == [get_task("towel").instruction, get_task("shirt").instruction]
    page = (tmp_path / "reports" / "mt-chain0" / "report.html").read_text()
    for label in ("0 towel", "1 shirt", "BC towel"):
        assert f"<td>{label}</td>" in page
    again = json.loads(hgdagger("report", "--dataset", "./mt-chain0", "--json", cwd=tmp_path).stdout)
    assert again["rounds"] == result["chains"][0]["rounds"]
