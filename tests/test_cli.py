"""The command line as a user runs it: real subprocesses, exit codes, one-line errors, JSON results."""

import json
import subprocess
import sys

import pytest


def hgdagger(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_eval_expert_reports_success_and_completion_time_as_json():
    r = hgdagger("eval", "--policy", "expert", "--task", "towel", "--episodes", "2", "--seed", "5000", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["episodes"] == 2 and len(out["results"]) == 2
    assert [e["seed"] for e in out["results"]] == [5000, 5001]
    # The expert folds both; the rate is the episodes' own count, each duration the simulated time of its steps.
    assert [e["success"] for e in out["results"]] == [True, True] and out["success_rate"] == 1.0
    for e in out["results"]:
        assert e["duration"] == pytest.approx(e["steps"] / 50) and 1.0 < e["duration"] < out["time_limit"]
    expected = sum(e["duration"] for e in out["results"]) / 2
    assert out["mean_completion_time"] == pytest.approx(expected)
    assert out["mean_progress"] == pytest.approx(sum(e["progress"] for e in out["results"]) / 2)


def test_eval_with_a_shorter_time_limit_ends_episodes_there_and_counts_failures_as_it():
    # The expert folds in about 4 s of simulated time; 1.5 s is too short for any fold.
    r = hgdagger("eval", "--policy", "expert", "--episodes", "1", "--seed", "5000", "--time-limit", "1.5", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["time_limit"] == 1.5 and out["success_rate"] == 0 and out["mean_completion_time"] == 1.5
    assert out["results"][0]["steps"] == 75  # 1.5 s at 50 Hz
    # In words, the success comes with its 95 % (Wilson) interval: one episode says little.
    r = hgdagger("eval", "--policy", "expert", "--episodes", "1", "--seed", "5000", "--time-limit", "1.5")
    assert "success 0% (0 of 1 episodes, 95 % interval 0%-79%), mean completion time 1.50 s" in r.stdout, r.stdout


@pytest.mark.parametrize(
    "args, needle",
    [
        (["eval", "--task", "shirtt"], "unknown task 'shirtt'"),
        (["eval", "--seed", "-1"], "seed -1 is negative"),
        (["eval", "--image-size", "8x8"], "image height 8 is out of range"),
        (["eval", "--image-size", "big"], "not HEIGHTxWIDTH"),
        (["eval", "--policy", "/no/such/ckpt"], "no checkpoint at"),
        (["eval", "--time-limit", "0"], "time limit 0 s is not positive"),
        (["bench", "physics"], "unknown benchmark 'physics'"),
        (["bench", "sim", "--task", "sock"], "unknown task 'sock'"),
        (["bench", "store", "--task", "shirt"], "--task applies to `bench sim` only"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, needle):
    r = hgdagger(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == ""


def test_bench_sim_reports_both_real_time_factors():
    r = hgdagger("bench", "sim", "--seconds", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # What was simulated: 2 s of expert control at 50 Hz, replayed with and without the views.
    assert out["sim_seconds"] == 2.0 and out["ticks"] == 100 and out["episodes"] == 1
    assert out["physics_rtf"] > out["physics_views_rtf"] > 0  # rendering three views costs time
    assert out["peak_memory_mb"] > 0 and out["image_size"] == [240, 320]


def test_bench_sim_measures_a_garment_beside_the_towel():
    r = hgdagger("bench", "sim", "--task", "shirt", "--seconds", "1", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["task"] == "shirt" and out["ticks"] == 50
    ratio = out["physics_views_rtf"] / out["towel_physics_views_rtf"]
    assert out["physics_views_rtf_over_towel"] == pytest.approx(ratio)


def test_bench_chain_projects_both_lanes_chains_from_their_measured_unit_costs():
    r = hgdagger("bench", "chain", "--seconds", "1", "--json", timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # What was measured: each lane's evaluation episode ran to the 1 s limit, the state lane without cameras.
    assert out["image_episode_steps"] == out["state_episode_steps"] == 50
    assert out["image_cameras"] == 3 and out["state_cameras"] == 0
    c = out["counts"]
    for lane in ("image", "state"):
        collected = c["rounds"] * c["episodes_per_round"]
        expected = ((c["demo_episodes"] + collected) * out[f"{lane}_demo_s"]
                    + (c["bc_steps"] + 2 * c["rounds"] * c["round_steps"]) * out[f"{lane}_train_step_s"]
                    + ((c["rounds"] + 2) * c["eval_episodes"] + collected) * out[f"{lane}_episode_s"])
        assert out[f"{lane}_chain_s"] == pytest.approx(expected)
    assert out["image_over_state_chain"] == pytest.approx(out["image_chain_s"] / out["state_chain_s"])
