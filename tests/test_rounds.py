"""DAgger rounds through the command line: a small headless experiment, its report and lineage, and
aggregate's refusals (exit 2, nothing written)."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.numpy import load_file, save_file

from hgdagger.report import COLUMNS, cell, table_rows
from hgdagger.store import Dataset


def hgdagger(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True,
                          timeout=900, cwd=cwd, env=None if env is None else {**os.environ, **env})


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's header."""
    header = path.read_bytes()[16:24]
    return int.from_bytes(header[:4], "big"), int.from_bytes(header[4:], "big")


def refused(r: subprocess.CompletedProcess, needle: str) -> None:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


# A failure counts as the time limit; at 5 s (instead of the towel's 20) an untrained policy's episodes end sooner,
# still after the simulated operator's 3 s stall rule has taken over.
EXPERIMENT = ("experiment", "--rounds", "2", "--demo-episodes", "2", "--episodes-per-round", "1", "--bc-steps", "4",
              "--round-steps", "2", "--eval-episodes", "1", "--image-size", "48x64", "--time-limit", "5",
              "--failed-weight", "0.5")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory) -> tuple[Path, dict]:
    cwd = tmp_path_factory.mktemp("experiment")
    r = hgdagger(*EXPERIMENT, "--dataset", "./exp", "--json", cwd=cwd)
    assert r.returncode == 0, r.stderr
    return cwd, json.loads(r.stdout)


def test_a_small_experiment_reports_every_metric_per_round_with_lineage(experiment):
    cwd, result = experiment
    rows = result["rounds"]
    assert [row["round"] for row in rows] == [0, 1, 2]
    for row in rows:
        for key in ("intervention_rate", "autonomous_success", "autonomous_progress", "completion_time_s",
                    "train_steps"):
            assert row[key] is not None, (row["round"], key)
    # Demonstrations: every step is the expert's, and no takeover of a policy happened.
    assert rows[0]["intervention_rate"] == 1.0 and rows[0]["demonstrations"] == rows[0]["episodes"] == 2
    assert rows[0]["takeovers_per_episode"] is None and rows[0]["mean_time_to_first_takeover_s"] is None
    for row in rows[1:]:
        assert 0 < row["intervention_rate"] < 1 and row["demonstrations"] == 0
        assert row["takeovers_per_episode"] >= 1 and row["episodes_with_takeover"] > 0
        table = Dataset.open(cwd / "exp").episode_table(row["round"])  # rescued: takeover episodes that folded
        assert row["rescued"] == pytest.approx(table["success"][table["takeovers"] > 0].mean())
        human = table["human_steps"]  # of the intervention frames, those of episodes that folded in the end
        assert row["folded_share"] == pytest.approx(human[table["success"]].sum() / human.sum())
        assert row["mean_time_to_first_takeover_s"] is not None
        assert row["completion_time_s"] == 5.0 or row["autonomous_success"] > 0  # failures count as the limit
        assert row["eval_time_limit"] == 5
        assert row["autonomous_folded"] == round(row["autonomous_success"] * row["eval_episodes"])
        low, high = row["autonomous_ci"]  # one evaluation episode: the interval is wide
        assert 0 <= low <= row["autonomous_success"] <= high <= 1 and high - low > 0.5
    manifest = json.loads((cwd / "exp" / "manifest.json").read_text())
    hashes = {str(n): manifest["rounds"][str(n)]["hash"] for n in range(3)}
    lineage = json.loads((cwd / "checkpoints" / "exp" / "round_002" / "lineage.json").read_text())
    assert lineage["rounds"] == hashes and all(hashes.values())
    assert lineage["parent"].endswith("round_001") and lineage["steps"] == 2 and len(lineage["loss_curve"]) == 2
    assert lineage["failed_weight"] == 0.5
    # How well each checkpoint fits the demonstrations and its own round's frames, kept in its lineage.
    assert set(lineage["fit"]) == {"0", "1", "2"} and all(v > 0 for v in lineage["fit"].values())
    assert (rows[2]["fit_demos"], rows[2]["fit_new"]) == (lineage["fit"]["0"], lineage["fit"]["2"])
    assert rows[0]["fit_demos"] > 0 and rows[0]["fit_new"] is None
    page = (cwd / result["files"]["html"]).read_text()
    assert page.count("data:image/png;base64,") == 3 and "intervention rate" in page
    assert (cwd / result["files"]["intervention"]).stat().st_size > 1000
    sizes = {png_size(cwd / result["files"][k]) for k in ("intervention", "takeovers", "success")}
    assert len(sizes) == 1, sizes  # every plot of the page at one size
    bc = result["bc_baseline"]
    assert bc["frames"] >= sum(row["frames"] for row in rows) and bc["steps"] == 2 * 2
    bc_lineage = json.loads((cwd / "checkpoints" / "exp-bc" / "round_000" / "lineage.json").read_text())
    assert bc_lineage["parent"].endswith("exp/round_000")  # the same start as the DAgger chain
    assert bc_lineage["failed_weight"] == 0.5  # and the same weighting
    bc_round0 = json.loads((cwd / "exp-bc" / "manifest.json").read_text())["rounds"]["0"]
    assert bc_round0["copied_from"] == "exp" and bc_round0["episodes"] > manifest["rounds"]["0"]["episodes"]
    # The report shows the baseline beside the rounds, evaluated on the same seeds: a row and a line in the plot.
    assert bc["eval_seed"] == rows[-1]["eval_seed"] == 5000 and bc["eval_episodes"] == rows[-1]["eval_episodes"]
    assert "<td>BC</td>" in page
    report = hgdagger("report", "--dataset", "./exp", "--json", cwd=cwd)
    assert report.returncode == 0
    assert json.loads(report.stdout)["rounds"] == rows and json.loads(report.stdout)["bc_baseline"] == bc
    # In an 80-column terminal the table's titles wrap, but every figure is printed whole.
    narrow = hgdagger("report", "--dataset", "./exp", cwd=cwd, env={"COLUMNS": "80"})
    assert narrow.returncode == 0 and max(len(line) for line in narrow.stdout.splitlines()) <= 80
    printed = [line.split() for line in narrow.stdout.splitlines()]
    for row in rows:
        lead = [str(row["round"]), str(row["episodes"]), str(row["frames"]), f"{row['intervention_rate']:.1%}"]
        assert lead in [cells[:4] for cells in printed], (lead, narrow.stdout)
        alone = f"({row['autonomous_folded']}/{row['eval_episodes']})"  # success alone: of how many episodes
        assert alone in next(cells for cells in printed if cells[:4] == lead), narrow.stdout
    assert ["BC", str(bc["episodes"]), str(bc["frames"]), "–"] in [cells[:4] for cells in printed], narrow.stdout
    for row in table_rows(rows, bc):  # and every figure of each row, whole and in order, to the last column
        assert " ".join(cell(row, k, f) for k, _, f in COLUMNS).split() in printed, (row["round"], narrow.stdout)
    # Every later round and the baseline paired with round 0 on the same held-out seed, printed and on the page.
    def held_out(checkpoint) -> list[dict]:  # the experiment's evaluation (later tests add others)
        kept = json.loads((cwd / checkpoint / "evaluations.json").read_text())
        return next(e for e in kept if e["seed"] == 5000)["results"]

    start = held_out(rows[0]["checkpoint"])
    for who, row in [*((f"round {r['round']}", r) for r in rows[1:]), ("BC baseline", bc)]:
        alone = held_out(row["checkpoint"])
        gained = sum(b["success"] and not a["success"] for a, b in zip(start, alone, strict=True))
        lost = sum(a["success"] and not b["success"] for a, b in zip(start, alone, strict=True))
        assert (row["vs_round_0"]["gained"], row["vs_round_0"]["lost"]) == (gained, lost), who
        line = f"{who}: {gained} seeds gained, {lost} lost (sign test p {row['vs_round_0']['p']:.2g})"
        assert line in narrow.stdout and line in page
    assert rows[0]["vs_round_0"] is None

    # Each round's phases were timed, and what the simulated operator did is kept beside them.
    phases = json.loads((cwd / "reports" / "exp" / "phases.json").read_text())
    assert phases == result["phases"]
    for r in ("0", "1", "2", "bc"):
        assert all(phases[r][k] > 0 for k in ("collect_s", "eval_s", "train_s")), phases[r]
    for r in (1, 2):
        table = Dataset.open(cwd / "exp").episode_table(r)
        assert sum(phases[str(r)]["takeover_reasons"].values()) == table["takeovers"].sum()
        assert 0 <= phases[str(r)]["given_up"] <= len(table["steps"])
        episodes = phases[str(r)]["per_episode"]  # and episode by episode, in the table's order
        assert [(e["seed"], len(e["takeovers"]), e["success"]) for e in episodes] == list(
            zip(table["seed"].tolist(), table["takeovers"].tolist(), table["success"].tolist(), strict=True))
        assert sum(e["given_up"] for e in episodes) == phases[str(r)]["given_up"]

    # Round r collects from seed 10,000 r, clear of the held-out seeds (5000-9999) and the demonstrations.
    seeds = {n: Dataset.open(cwd / "exp").episode_table(n)["seed"].tolist() for n in range(3)}
    assert seeds == {0: [0, 1], 1: [10_000], 2: [20_000]}


def test_a_success_rate_comes_with_its_wilson_interval():
    from hgdagger.stats import wilson_interval

    # 8 of 20: 21.9-61.3 % (the Wilson score interval's textbook value); never outside [0, 1], never empty.
    assert wilson_interval(8, 20) == pytest.approx((0.2188, 0.6134), abs=1e-4)
    assert wilson_interval(0, 20) == (0.0, pytest.approx(0.1611, abs=1e-4))
    assert wilson_interval(20, 20) == (pytest.approx(0.8389, abs=1e-4), 1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no episode: nothing is known


def test_a_report_shows_its_rows_under_the_conditions_most_checkpoints_were_evaluated_under(tmp_path):
    from hgdagger.report import shared_conditions
    from hgdagger.rounds import save_evaluation

    def evaluate(ckpt, seed, time_limit=20.0, in_training=0):
        save_evaluation(ckpt, {"seed": seed, "episodes": 20, "task": "towel", "time_limit": time_limit,
                               "crumple": False, "perturb": False, "seeds_in_training": in_training})

    a, b, c = (tmp_path / n for n in "abc")
    for ckpt in (a, b, c):
        ckpt.mkdir()
        evaluate(ckpt, 5000)
    evaluate(c, 6000)  # newer, but only one checkpoint has it
    evaluate(a, 10_000, in_training=3)  # on seeds a trained on: never a report's figure
    evaluate(b, 10_000, in_training=3)
    assert shared_conditions([a, b, c]) == {"seed": 5000, "episodes": 20, "task": "towel", "time_limit": 20.0}
    evaluate(a, 6000, time_limit=20.0)  # 6000 now ties 5000 on two checkpoints (a and c) and is newer
    assert shared_conditions([a, c])["seed"] == 6000 and shared_conditions([b])["seed"] == 5000
    assert shared_conditions([tmp_path / "none"]) == {}


def test_a_sign_test_weighs_the_seeds_one_evaluation_folds_and_the_other_does_not():
    from hgdagger.report import paired
    from hgdagger.stats import sign_test

    def run(folded, seeds=range(6000, 6020)):
        return {"results": [{"seed": s, "success": s in folded} for s in seeds]}

    # Binomial(n, 1/2), two-sided: 5 gained and 1 lost is as uneven as 1 and 5, 2 (1 + 6) / 64.
    assert paired(run({6000, 6001}), run({6001, 6002, 6003, 6004, 6005, 6006})) == \
        {"gained": 5, "lost": 1, "p": 14 / 64}
    assert sign_test(5, 0) == sign_test(0, 5) == 2 / 32 and sign_test(0, 0) == sign_test(4, 4) == 1.0
    assert paired(run({6000}), run({6000}, seeds=range(6000, 6010))) is None  # not the same seeds
    assert paired({"success_rate": 0.3}, run({6000})) is None  # an evaluation without its episodes


def test_an_experiment_refuses_held_out_seeds_it_trains_on_and_writes_nothing(experiment):
    cwd, _ = experiment
    before = sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*"))
    refused(hgdagger(*EXPERIMENT, "--dataset", "./exp", "--eval-seed", "20000", cwd=cwd),
            "the held-out seeds 20000-20000 overlap round 2's collection")
    # Seed 2 is outside every planned range, but the baseline recorded an extra expert episode with it.
    bc_seeds = Dataset.open(cwd / "exp-bc").episode_table(0)["seed"].tolist()
    assert bc_seeds[:3] == [0, 1, 2]
    refused(hgdagger(*EXPERIMENT, "--dataset", "./exp", "--eval-seed", "2", cwd=cwd),
            "round 0 of exp-bc holds episodes of the held-out seeds")
    assert sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*")) == before


def test_a_finished_experiment_run_again_redoes_nothing_and_prints_its_phases(experiment):
    cwd, result = experiment
    kept = sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*") if "reports" not in p.parts)
    again = hgdagger(*EXPERIMENT, "--dataset", "./exp", cwd=cwd)
    assert again.returncode == 0, again.stderr
    assert sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*") if "reports" not in p.parts) == kept
    assert json.loads((cwd / "reports" / "exp" / "phases.json").read_text()) == result["phases"]
    minutes, one = result["phases"]["1"], result["rounds"][1]
    assert (f"round 1: intervention rate {one['intervention_rate']:.1%}, autonomous success "
            f"{one['autonomous_success']:.0%} ({one['autonomous_folded']}/{one['eval_episodes']}) "
            f"(minutes: collect {minutes['collect_s'] / 60:.1f}, "
            f"train {minutes['train_s'] / 60:.1f}, eval {minutes['eval_s'] / 60:.1f})") in again.stdout


def test_an_experiment_run_again_with_other_training_options_says_which_checkpoints_it_keeps(experiment):
    cwd, _ = experiment
    kept = sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*") if "reports" not in p.parts)
    args = [a for a in EXPERIMENT if a not in ("--failed-weight", "0.5")]
    args[args.index("--round-steps") + 1] = "3"
    again = hgdagger(*args, "--dataset", "./exp", cwd=cwd)
    assert again.returncode == 0, again.stderr
    assert sorted((p, p.stat().st_mtime_ns) for p in cwd.rglob("*") if "reports" not in p.parts) == kept
    said = [line for line in again.stdout.splitlines() if line.startswith("keeping")]
    assert said == [
        "keeping checkpoints/exp/round_000, trained with failed weight 0.5; this run asks failed weight 1. "
        "Delete it to train it again.",
        *(f"keeping checkpoints/exp/round_00{r}, trained with steps 2, failed weight 0.5; this run asks steps 3, "
          "failed weight 1. Delete it to train it again." for r in (1, 2)),
        "keeping checkpoints/exp-bc/round_000, trained with steps 4, failed weight 0.5; this run asks steps 6, "
        "failed weight 1. Delete it to train it again.",
    ]


def test_aggregate_refuses_bad_rounds_and_writes_nothing(experiment, tmp_path):
    cwd, _ = experiment
    refused(hgdagger("aggregate", "--round", "3", "--dataset", "./exp", cwd=cwd), "round 3 of exp does not exist")
    refused(hgdagger("aggregate", "--round", "2", "--dataset", "./exp", cwd=cwd), "already holds a checkpoint")
    refused(hgdagger("aggregate", "--round", "2", "--dataset", "./exp", "--failed-weight", "-1", "--overwrite",
                     cwd=cwd), "--failed-weight must be 0 or more")
    # An empty round: opened by a recorder with no takeover.
    work = tmp_path / "work"
    shutil.copytree(cwd / "exp", work / "exp")
    ds = Dataset.open(work / "exp")
    ds.writer(3, "test").close()
    refused(hgdagger("aggregate", "--round", "3", "--dataset", "./exp", cwd=work), "holds no frames")
    # A missing parent checkpoint (this working folder has no checkpoints/).
    refused(hgdagger("aggregate", "--round", "2", "--dataset", "./exp", cwd=work), "no checkpoint of round 1")
    # A sealed round whose content changed.
    chunk = next(p for p in sorted((work / "exp" / "rounds" / "round_001").rglob("*")) if p.is_file()
                 and "action" in str(p) and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[::-1])
    before = sorted(p.name for p in work.rglob("*"))
    refused(hgdagger("aggregate", "--round", "2", "--dataset", "./exp", "--from-scratch", cwd=work),
            "changed after it was sealed")
    assert sorted(p.name for p in work.rglob("*")) == before


def test_an_aggregate_cut_short_resumes_where_it_stopped(experiment, tmp_path):
    cwd, _ = experiment
    work = tmp_path / "work"
    shutil.copytree(cwd / "exp", work / "exp")
    shutil.copytree(cwd / "checkpoints", work / "checkpoints")
    shutil.rmtree(work / "checkpoints" / "exp" / "round_002")
    lineage = work / "checkpoints" / "exp" / "round_002" / "lineage.json"
    args = [sys.executable, "-m", "hgdagger.cli", "aggregate", "--round", "2", "--dataset", "./exp", "--steps", "12",
            "--json"]
    run = subprocess.Popen(args, cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:  # killed (no chance to clean up) once the first periodic checkpoint is in place
        deadline = time.monotonic() + 600
        while not lineage.exists() and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        run.kill()
        run.wait()
    cut = json.loads(lineage.read_text())
    assert 0 < cut["steps"] < 12, cut["steps"]  # a checkpoint of the unfinished run (one every 12 // 5 = 2 steps)
    # Mark the kept run: its raw weights of one layer moved by +1. A run that recomputed the first steps would
    # start again from round 1's weights and lose the mark; one that goes on from the kept state carries it.
    state = lineage.parent / "optimizer.safetensors"
    tensors, name = load_file(str(state)), "weights.expert.action_out.weight"
    kept = tensors[name].copy()
    save_file({**tensors, name: kept + 1.0}, str(state))
    # Not refused as "already holds a checkpoint": the run goes on from its step and keeps its losses.
    r = hgdagger("aggregate", "--round", "2", "--dataset", "./exp", "--steps", "12", "--json", cwd=work)
    assert r.returncode == 0, r.stderr
    done = json.loads(lineage.read_text())
    assert done["steps"] == 12 and done["loss_curve"][:cut["steps"]] == cut["loss_curve"]
    moved = load_file(str(state))[name] - kept  # the remaining steps move each weight by about lr a step
    assert abs(float(moved.mean()) - 1.0) < 0.05, float(moved.mean())
    refused(hgdagger("aggregate", "--round", "2", "--dataset", "./exp", cwd=work), "already holds a checkpoint")


def test_eval_warns_of_training_seeds_and_the_report_shows_only_held_out_comparable_evaluations(experiment):
    cwd, result = experiment
    # The experiment's own evaluations ran on held-out seeds.
    kept = json.loads((cwd / "checkpoints" / "exp" / "round_002" / "evaluations.json").read_text())
    assert [e["seeds_in_training"] for e in kept] == [0]
    assert [r["seed"] for r in kept[0]["results"]] == [5000]  # episode by episode, for paired comparisons
    # Round 1 collected seed 10,000; round 2's checkpoint trained on it (and its parents on round 0's 0 and 1).
    r = hgdagger("eval", "--policy", "checkpoints/exp/round_002", "--episodes", "1", "--seed", "10000",
                 "--image-size", "48x64", "--time-limit", "5", "--json", cwd=cwd)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["seeds_in_training"] == 1 and json.loads(r.stdout)["time_limit"] == 5
    assert "1 of these 1 seeds are those of episodes checkpoints/exp/round_002 trained on" in r.stderr
    # Round 2 evaluated again on the held-out seeds, but with a shorter time limit: held out, yet not under the
    # conditions the other rounds and the baseline share. The report keeps showing the experiment's own.
    r = hgdagger("eval", "--policy", "checkpoints/exp/round_002", "--episodes", "1", "--seed", "5000",
                 "--image-size", "48x64", "--time-limit", "4", cwd=cwd)
    assert r.returncode == 0, r.stderr
    report = json.loads(hgdagger("report", "--dataset", "./exp", "--json", cwd=cwd).stdout)
    assert report["rounds"] == result["rounds"] and report["rounds"][2]["eval_time_limit"] == 5
    assert report["bc_baseline"] == result["bc_baseline"] and report["bc_baseline"]["eval_time_limit"] == 5
