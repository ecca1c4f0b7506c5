"""Training samples: (observation at t, action chunk a[t:t+H], padding mask), never crossing a segment end.

States, keypoints, actions, the segment end and the task of every committed frame of the chosen rounds are held
in memory (a few dozen floats each); images are read from zarr on demand (IMAGE_CHUNK frames per
decompression, in threads). Per-round weights scale how often a round's frames are drawn (e.g. to up-weight
intervention rounds), and `failed_weight` how often those of episodes that did not fold are (0 leaves them
out; an episode cut short by a crash counts as not folded). With `balance_tasks`, every task's frames together
are drawn as often as any other task's, whatever their counts (after the weights above).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.store.dataset import Dataset
from hgdagger.store.rounds import RoundReader


@dataclass(frozen=True)
class Batch:
    """images: camera -> (B, H, W, 3) uint8; state (B, 14); keypoints (B, 3K) or None (a dataset without
    them); actions (B, horizon, 14); mask (B, horizon) bool (False where the chunk ran past its segment's end
    and was padded with the segment's last action); task (B,) is each sample's task index (Schema.tasks);
    round (B,) and frame (B,) say where each sample came from."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    keypoints: np.ndarray | None
    actions: np.ndarray
    mask: np.ndarray
    task: np.ndarray
    round: np.ndarray
    frame: np.ndarray


def folded_frames(reader: RoundReader) -> np.ndarray:
    """(frames,) bool: whether the episode each committed frame of a round belongs to folded in the end."""
    segments, success = reader.segments(), reader.episodes()["success"]
    episode = segments[:, 0]
    folded = np.zeros(len(episode), dtype=bool)
    known = episode < len(success)  # an episode cut short has segments but no row yet
    folded[known] = success[episode[known]]
    return np.repeat(folded, np.diff(np.concatenate([[0], reader.segment_ends()])))


class ChunkSampler:
    def __init__(self, dataset: Dataset, rounds: list[int], horizon: int,
                 weights: dict[int, float] | None = None, seed: int = 0, failed_weight: float = 1.0,
                 balance_tasks: bool = False) -> None:
        if horizon < 1:
            raise UsageError("the action horizon must be at least 1.")
        if failed_weight < 0:
            raise UsageError(f"the weight of failed episodes' frames {failed_weight} is negative; use 0 to leave "
                             "them out, 1 to draw them like any other.")
        self.horizon, self.rng = horizon, np.random.default_rng(seed)
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="hgdagger-sampler")
        self.readers = {n: dataset.reader(n) for n in rounds}
        self.cameras = dataset.schema.cameras
        self.state, self.keypoints, self.action, self.seg_end, self.task = {}, {}, {}, {}, {}
        has_keypoints = bool(dataset.schema.keypoint_names)
        probs, index = [], []
        for n, r in self.readers.items():
            if r.frames == 0:
                continue
            self.state[n] = r.read("observation.state")
            if has_keypoints:
                self.keypoints[n] = r.read("observation.keypoints")
            self.action[n] = r.read("action")
            ends = r.segment_ends()
            lengths = np.diff(np.concatenate([[0], ends]))
            # For every frame, the end (exclusive) of the segment it belongs to, and that segment's task.
            self.seg_end[n] = np.repeat(ends, lengths)
            self.task[n] = np.repeat(r.segments()[:, 4], lengths)
            w = 1.0 if weights is None else float(weights.get(n, 1.0))
            if w < 0:
                raise UsageError(f"round weight {w} for round {n} is negative.")
            index.append(np.stack([np.full(r.frames, n), np.arange(r.frames)], axis=1))
            probs.append(w * np.where(folded_frames(r), 1.0, failed_weight))
        if not index:
            raise UsageError(f"rounds {rounds} hold no frames to train on; record demonstrations first.")
        self.index = np.concatenate(index)
        p = np.concatenate(probs)
        if balance_tasks:
            task = np.concatenate([self.task[n] for n in self.task])
            mass = np.bincount(task, weights=p)
            p = p / np.maximum(mass[task], 1e-12)  # a task of no weight stays at none
        if p.sum() <= 0:
            raise UsageError("every frame has weight zero (round weights, or only failed episodes with a failed "
                             "weight of 0); give some frames a positive weight.")
        self.p = p / p.sum()

    def __len__(self) -> int:
        return len(self.index)

    def chunk(self, n: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(horizon, 14) actions from frame t of round n and their mask, padded at the segment's end."""
        end = int(self.seg_end[n][t])
        steps = np.arange(t, t + self.horizon)
        mask = steps < end
        return self.action[n][np.minimum(steps, end - 1)], mask

    def get(self, pairs: np.ndarray, images: bool = True) -> Batch:
        """The samples at (round, frame) `pairs` (B, 2)."""
        chunks = [self.chunk(int(n), int(t)) for n, t in pairs]
        imgs: dict[str, np.ndarray] = {}
        if images:
            # One read per (camera, sample), in parallel: decompression releases the GIL.
            jobs = [(cam, int(n), int(t)) for cam in self.cameras for n, t in pairs]
            frames = list(self._pool.map(lambda j: self.readers[j[1]].data[f"observation.images.{j[0]}"][j[2]], jobs))
            for k, cam in enumerate(self.cameras):
                imgs[cam] = np.stack(frames[k * len(pairs):(k + 1) * len(pairs)])
        return Batch(
            images=imgs,
            state=np.stack([self.state[int(n)][int(t)] for n, t in pairs]),
            keypoints=np.stack([self.keypoints[int(n)][int(t)] for n, t in pairs]) if self.keypoints else None,
            actions=np.stack([c[0] for c in chunks]),
            mask=np.stack([c[1] for c in chunks]),
            task=np.array([self.task[int(n)][int(t)] for n, t in pairs], dtype=np.int64),
            round=pairs[:, 0].copy(),
            frame=pairs[:, 1].copy(),
        )

    def sample(self, batch_size: int, images: bool = True) -> Batch:
        picks = self.rng.choice(len(self.index), size=batch_size, p=self.p)
        return self.get(self.index[picks], images=images)
