"""Datasets through the command line: demos, info, verify, LeRobot export/import, and bad input (exit 2)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hgdagger.scene import Observation
from hgdagger.store import Dataset, Recorder


def hgdagger(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hgdagger.cli", *args], capture_output=True, text=True, timeout=600)


def snapshot(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file()}


def one_line_error(r: subprocess.CompletedProcess, needle: str) -> None:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "towel"
    r = hgdagger("demos", "--task", "towel", "--episodes", "2", "--dataset", str(path), "--seed", "5000",
                 "--image-size", "48x64", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["episodes"] == 2 and out["frames"] > 300
    # An intervention round, as the session will write it: some steps gated, most not.
    ds = Dataset.open(path)
    images = {c: np.zeros((48, 64, 3), np.uint8) for c in ds.schema.cameras}
    with Recorder(ds, 1, policy="test") as rec:
        for e, gates in enumerate([[0] * 5 + [1] * 7 + [0] * 3 + [1] * 4, [0] * 9]):
            rec.begin_episode(e, "fold the towel in half")
            for t, g in enumerate(gates):
                rec.add_step(Observation(images, np.zeros(14), "", t / 50, np.zeros((9, 3))), np.full(14, t), bool(g))
            rec.end_episode(False, 20.0)
    return path


def test_info_and_verify(demos):
    r = hgdagger("dataset", "info", str(demos), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert [x["number"] for x in info["rounds"]] == [0, 1]
    assert info["rounds"][1]["frames"] == 11 and info["rounds"][1]["segments"] == 2
    assert info["rounds"][1]["episodes"] == 2 and info["tasks"] == ["fold the towel in half"]
    r = hgdagger("dataset", "verify", str(demos), "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)  # both rounds checked, none with a problem
    assert report["ok"] is True and report["rounds"] == {"0": [], "1": []} and report["problems"] == []


def test_lerobot_export_reads_back_with_lerobot_and_imports(demos, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "lerobot"
    r = hgdagger("export", "lerobot", "--dataset", str(demos), "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    ds = Dataset.open(demos)
    frames = ds.info(0).frames + ds.info(1).frames
    segments = ds.info(0).segments + ds.info(1).segments
    lr = LeRobotDataset("local/towel", root=out, video_backend="pyav")
    assert lr.num_frames == frames and lr.num_episodes == segments
    flags = np.array([bool(x) for x in lr.hf_dataset["intervention"]])
    assert flags.sum() == ds.info(1).frames  # round-1 frames are interventions, demonstrations are not
    last = lr[lr.num_frames - 1]
    assert last["observation.images.top"].shape == (3, 48, 64)
    assert int(last["round"]) == 1 and int(last["source_step"]) == 18
    r = hgdagger("import", "lerobot", "--repo", str(out), "--dataset", str(tmp_path / "imported"), "--json")
    assert r.returncode == 0, r.stderr
    back = Dataset.open(tmp_path / "imported")
    assert back.info(0).frames == frames and back.info(0).episodes == segments
    assert np.allclose(back.reader(0).read("action")[-4:, 0], [15, 16, 17, 18])


def test_corrupt_chunk_is_reported_and_nothing_changes(demos, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(demos, copy)
    chunk = next(p for p in sorted((copy / "rounds/round_000/data/observation.images.top").rglob("*"))
                 if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"not a blosc frame" * 10)
    before = snapshot(copy)
    one_line_error(hgdagger("dataset", "verify", str(copy)), "unreadable")
    assert snapshot(copy) == before


def test_truncated_manifest_is_refused(demos, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(demos, copy)
    text = (copy / "manifest.json").read_text()
    (copy / "manifest.json").write_text(text[: len(text) // 2])
    before = snapshot(copy)
    for args in (["dataset", "info", str(copy)], ["demos", "--episodes", "1", "--dataset", str(copy)]):
        one_line_error(hgdagger(*args), "manifest")
    assert snapshot(copy) == before


def test_unknown_round_is_refused(demos, tmp_path):
    one_line_error(hgdagger("export", "lerobot", "--dataset", str(demos), "--out", str(tmp_path / "x"),
                            "--rounds", "5"), "round 5 does not exist")
    assert not (tmp_path / "x").exists()


def test_wrong_schema_is_refused(demos):
    before = snapshot(demos)
    one_line_error(hgdagger("demos", "--episodes", "1", "--dataset", str(demos), "--image-size", "96x128"),
                   "schema mismatch")
    assert snapshot(demos) == before


def test_sealed_round_refuses_more_demos(demos, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(demos, copy)
    Dataset.open(copy).seal(0)
    before = snapshot(copy)
    one_line_error(hgdagger("demos", "--episodes", "1", "--dataset", str(copy), "--image-size", "48x64"), "sealed")
    assert snapshot(copy) == before
    r = hgdagger("dataset", "verify", str(copy), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"]


def test_demos_write_one_rerun_recording_per_episode_with_every_step(tmp_path):
    import rerun.dataframe as rd

    # Cut at 2 s, before the expert can fold: the episode is kept, failed, at 100 steps of 50 Hz.
    r = hgdagger("demos", "--episodes", "1", "--dataset", str(tmp_path / "ds"), "--seed", "5001",
                 "--image-size", "48x64", "--time-limit", "2", "--rerun", str(tmp_path / "rrd"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frames"] == 100 and json.loads(r.stdout)["success_rate"] == 0
    assert Dataset.open(tmp_path / "ds").episode_table(0)["success"].tolist() == [False]
    files = sorted((tmp_path / "rrd").glob("*.rrd"))
    assert [f.name for f in files] == ["round_000_episode_00000.rrd"]
    recording = rd.load_recording(str(files[0]))
    steps = Dataset.open(tmp_path / "ds").info(0).frames  # demonstrations: every step is a frame
    for entity in ("/gate", "/action/operator", "/cameras/top", "/world/cloth"):
        table = recording.view(index="step", contents=entity).select().read_all()
        assert table.num_rows == steps, entity


def test_train_on_demos_then_evaluate_the_checkpoint(demos, tmp_path):
    ckpt = tmp_path / "ckpt"
    r = hgdagger("train", "--dataset", str(demos), "--rounds", "0", "--steps", "4", "--out", str(ckpt), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["steps"] == 4 and out["frames"] == Dataset.open(demos).info(0).frames
    lineage = json.loads((ckpt / "lineage.json").read_text())
    assert lineage["rounds"] == {"0": None} and len(lineage["loss_curve"]) == 4  # round 0 is still open
    r = hgdagger("eval", "--policy", str(ckpt), "--episodes", "1", "--seed", "5000", "--image-size", "48x64",
                 "--time-limit", "5", "--json")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)["results"][0]
    assert 0 < result["steps"] <= 250 and result["duration"] <= 5.0  # 5 s at 50 Hz
    one_line_error(hgdagger("train", "--dataset", str(demos), "--rounds", "4", "--steps", "1",
                            "--out", str(tmp_path / "x")), "round 4 does not exist")
    one_line_error(hgdagger("train", "--dataset", str(demos), "--rounds", "0,one", "--out", str(tmp_path / "x")),
                   "is not a comma-separated list")
