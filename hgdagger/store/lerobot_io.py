"""LeRobot v3 interchange, through LeRobot's own API.

Export: one LeRobot episode per gated segment, task = the episode's instruction, with the `intervention`
flag (bool, shape (1,), as LeRobot's DAgger recorder names it; 1 for intervention rounds, 0 for round-0
demonstrations) and the segment's origin kept as `round`, `source_episode` and `source_step`.
The garment keypoints go along as `observation.keypoints` (float32, three numbers a keypoint, named
`<keypoint>.x|y|z`); a dataset recorded without cameras exports without videos.
Import: every episode of a LeRobot ALOHA dataset (14-dim state and action) becomes one fully gated
demonstration episode of round 0, with its keypoints where it has them in that form.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.scene.observation import Observation
from hgdagger.store.dataset import Dataset
from hgdagger.store.recorder import Recorder
from hgdagger.store.schema import Schema

AXES = ("x", "y", "z")
CAMERA_ALIASES = {"top": ("top", "cam_high", "high"), "left_wrist": ("left_wrist", "cam_left_wrist"),
                  "right_wrist": ("right_wrist", "cam_right_wrist")}


def _features(schema: Schema) -> dict:
    h, w = schema.image_size
    feats: dict = {
        "observation.state": {"dtype": "float32", "shape": (len(schema.state_names),),
                              "names": list(schema.state_names)},
        "action": {"dtype": "float32", "shape": (len(schema.action_names),), "names": list(schema.action_names)},
        "intervention": {"dtype": "bool", "shape": (1,), "names": None},
        "round": {"dtype": "int64", "shape": (1,), "names": None},
        "source_episode": {"dtype": "int64", "shape": (1,), "names": None},
        "source_step": {"dtype": "int64", "shape": (1,), "names": None},
    }
    if schema.keypoint_names:
        feats["observation.keypoints"] = {"dtype": "float32", "shape": (3 * len(schema.keypoint_names),),
                                          "names": [f"{k}.{axis}" for k in schema.keypoint_names for axis in AXES]}
    for cam in schema.cameras:
        feats[f"observation.images.{cam}"] = {"dtype": "video", "shape": (h, w, 3),
                                              "names": ["height", "width", "channels"]}
    return feats


def _keypoint_names(features: dict) -> tuple[str, ...]:
    """The keypoint names of a LeRobot `observation.keypoints` feature in our form, else ()."""
    names = (features.get("observation.keypoints") or {}).get("names") or []
    points = tuple(dict.fromkeys(n.rsplit(".", 1)[0] for n in names))
    return points if list(names) == [f"{k}.{axis}" for k in points for axis in AXES] else ()


def export_lerobot(ds: Dataset, out: Path, rounds: list[int] | None = None,
                   progress: Callable[[int], None] | None = None) -> dict:
    """Write `ds` (all rounds by default) as a LeRobotDataset v3 at `out`; returns counts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if out.exists():
        raise UsageError(f"{out} already exists; pass a new --out folder.")
    rounds = ds.rounds() if rounds is None else rounds
    schema = ds.schema
    lr = LeRobotDataset.create(repo_id=f"local/{ds.path.name}", fps=int(round(schema.fps)), root=out,
                               features=_features(schema), robot_type="aloha", use_videos=True)
    episodes = frames = 0
    for n in rounds:
        r = ds.reader(n)
        seg_rows = r.segments()
        ends = r.segment_ends()
        starts = np.concatenate([[0], ends[:-1]]).astype(int)
        for (episode, step, length, _seed, task_index), start in zip(seg_rows, starts, strict=True):
            data = {name: r.read(name, int(start), int(start + length)) for name in r.data}
            task = schema.tasks[int(task_index)] if int(task_index) < len(schema.tasks) else ""
            for i in range(int(length)):
                frame = {
                    "observation.state": data["observation.state"][i],
                    "action": data["action"][i],
                    "intervention": np.array([n > 0]),
                    "round": np.array([n], dtype=np.int64),
                    "source_episode": np.array([episode], dtype=np.int64),
                    "source_step": np.array([step + i], dtype=np.int64),
                    "task": task,
                }
                if schema.keypoint_names:
                    frame["observation.keypoints"] = data["observation.keypoints"][i]
                for cam in schema.cameras:
                    frame[f"observation.images.{cam}"] = data[f"observation.images.{cam}"][i]
                lr.add_frame(frame)
            lr.save_episode()
            episodes += 1
            frames += int(length)
            if progress is not None:
                progress(int(length))
    lr.finalize()
    return {"out": str(out), "episodes": episodes, "frames": frames, "rounds": rounds}


def _camera_keys(features: dict, cameras: tuple[str, ...]) -> dict[str, str]:
    keys = [k for k in features if k.startswith("observation.images.")]
    mapping = {}
    for cam in cameras:
        hits = [k for k in keys if k.removeprefix("observation.images.") in CAMERA_ALIASES.get(cam, (cam,))]
        if not hits:
            raise UsageError(f"the LeRobot dataset has no camera for {cam!r} (it has: "
                             f"{', '.join(k.removeprefix('observation.images.') for k in keys) or 'none'}).")
        mapping[cam] = hits[0]
    return mapping


def import_lerobot(repo: Path, ds_path: Path, progress: Callable[[int], None] | None = None) -> dict:
    """Make the LeRobot dataset at `repo` the round-0 demonstrations of the dataset at `ds_path`."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not (repo / "meta" / "info.json").exists():
        raise UsageError(f"no LeRobot dataset at {repo} (meta/info.json is missing).")
    lr = LeRobotDataset(repo_id=f"local/{repo.name}", root=repo, video_backend="pyav")
    feats = lr.meta.features
    for key in ("observation.state", "action"):
        if key not in feats or tuple(feats[key]["shape"]) != (14,):
            raise UsageError(f"{repo}: {key} must be the 14-number ALOHA layout, found "
                             f"{feats.get(key, {}).get('shape')}.")
    from hgdagger.scene import STATE_NAMES

    some = [k for k in feats if k.startswith("observation.images.")]
    points = _keypoint_names(feats)
    if not some and not points:
        raise UsageError(f"{repo} has no camera images and no observation.keypoints; there is nothing to observe.")
    h, w = (feats[some[0]]["shape"][:2] if feats[some[0]]["names"][0] == "height" else feats[some[0]]["shape"][1:]) \
        if some else (240, 320)
    cams = tuple(c for c in ("top", "left_wrist", "right_wrist")
                 if any(k.removeprefix("observation.images.") in CAMERA_ALIASES[c] for k in some))
    schema = Schema(fps=float(lr.fps), cameras=cams or (("top",) if some else ()), image_size=(int(h), int(w)),
                    state_names=STATE_NAMES, action_names=STATE_NAMES, keypoint_names=points)
    keys = _camera_keys(feats, schema.cameras)
    ds = Dataset.open_or_create(ds_path, schema)
    if 0 in ds.rounds() and ds.info(0).frames > 0:
        raise UsageError(f"round 0 of {ds_path} already holds demonstrations; import into a new --dataset.")
    ep_index = np.asarray(lr.hf_dataset["episode_index"])
    frames = 0
    with Recorder(ds, 0, policy=f"lerobot:{repo.name}") as rec:
        for e in np.unique(ep_index):
            rows = np.flatnonzero(ep_index == e)
            first = lr[int(rows[0])]
            rec.begin_episode(int(e), str(first.get("task", "")))
            for i, idx in enumerate(rows):
                item = first if i == 0 else lr[int(idx)]
                images = {}
                for cam, key in keys.items():
                    img = item[key]
                    if isinstance(img, torch.Tensor):
                        img = img.numpy()
                    if img.shape[0] == 3:  # LeRobot hands out (C, H, W) floats in [0, 1]
                        img = np.transpose(img, (1, 2, 0))
                    images[cam] = (np.clip(img, 0, 1) * 255).round().astype(np.uint8) if img.dtype != np.uint8 else img
                state = np.asarray(item["observation.state"], dtype=np.float32)
                keypoints = np.asarray(item["observation.keypoints"], np.float32).reshape(-1, 3) if points else None
                rec.add_step(Observation(images, state, "", float(item["timestamp"]), keypoints),
                             np.asarray(item["action"], dtype=np.float32), gate=True)
            rec.end_episode(True, len(rows) / lr.fps)
            frames += len(rows)
            if progress is not None:
                progress(len(rows))
    return {"dataset": str(ds_path), "episodes": int(len(np.unique(ep_index))), "frames": frames}
