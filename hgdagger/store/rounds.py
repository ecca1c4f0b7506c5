"""One round on disk: a zarr v3 group of frame arrays plus segment and episode tables, and its commit record.

```
rounds/round_NNN/
  zarr.json
  data/<feature>            (N, ...) frame arrays; images uint8 (N, H, W, 3), chunked by IMAGE_CHUNK frames
  meta/segment_ends         (S,) int64  cumulative frame count after each gated segment
  meta/segments             (S, 5) int64  episode index, start step, length, episode seed, task index
  meta/episodes/<field>     (E,) one array per episode-table field (EPISODE_FIELDS)
  commit.json               {"frames": N, "segments": S, "episodes": E}: the commit point
```

Crash safety: zarr writes every chunk and metadata file atomically (temporary file, then rename). Frames,
segment rows and episode rows are written first; `commit.json` is replaced atomically last. Readers see
only the first N frames, S segments and E episodes it names, so a crash at any moment leaves every
committed segment intact and no partial frame visible; a writer that reopens truncates the arrays back to
the commit. An episode cut short keeps its committed segments; the next writer adds its row to the
episode table from them (steps up to its last committed segment, success False, complete False).
"""

from __future__ import annotations

import fcntl
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from hgdagger.errors import UsageError
from hgdagger.store.schema import Schema, read_json, write_json

IMAGE_CHUNK = 4  # frames per image chunk: random access decompresses this many frames
WRITE_BATCH = 8  # frames the recorder hands to append_frames at once (a multiple of IMAGE_CHUNK)
ROW_CHUNK = 2048
EPISODE_FIELDS: dict[str, str] = {
    "seed": "int64",
    "task_index": "int32",
    "steps": "int32",
    "human_steps": "int32",
    "takeovers": "int32",
    "first_takeover_step": "int32",  # -1: no takeover
    "success": "bool",
    "duration": "float32",  # s of simulated time
    "start_frame": "int64",  # first frame of the episode's gated steps in this round (or the frame count)
    "complete": "bool",  # False for an episode cut short by a crash: its row holds what was committed
}


@dataclass(frozen=True)
class Commit:
    frames: int
    segments: int
    episodes: int


def _compressor(image: bool) -> BloscCodec:
    # Images: lz4 writes and reads 2-3x faster than zstd (which compresses rendered frames 12x instead of 7x);
    # byte shuffling does nothing for uint8. Rows: zstd with bit shuffling for float columns.
    if image:
        return BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")
    return BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle")


def read_commit(path: Path) -> Commit:
    d = read_json(path / "commit.json", "commit record")
    try:
        return Commit(int(d["frames"]), int(d["segments"]), int(d["episodes"]))
    except (KeyError, TypeError, ValueError):
        raise UsageError(f"commit record {path / 'commit.json'} is malformed; restore it from a backup.") from None


def create_round(path: Path, schema: Schema) -> None:
    """Lay out an empty round at `path`."""
    group = zarr.open_group(path, mode="w-", zarr_format=3)
    for name, (shape, dtype) in schema.features.items():
        image = len(shape) == 3
        chunks = (IMAGE_CHUNK, *shape) if image else (ROW_CHUNK, *shape)
        group.create_array(f"data/{name}", shape=(0, *shape), chunks=chunks, dtype=dtype,
                           compressors=_compressor(image), fill_value=0)
    group.create_array("meta/segment_ends", shape=(0,), chunks=(ROW_CHUNK,), dtype="int64", fill_value=0)
    group.create_array("meta/segments", shape=(0, 5), chunks=(ROW_CHUNK, 5), dtype="int64", fill_value=0)
    for name, dtype in EPISODE_FIELDS.items():
        group.create_array(f"meta/episodes/{name}", shape=(0,), chunks=(ROW_CHUNK,), dtype=dtype, fill_value=0)
    write_json(path / "commit.json", {"frames": 0, "segments": 0, "episodes": 0})


class RoundReader:
    """The committed content of one round (read-only)."""

    def __init__(self, path: Path, schema: Schema) -> None:
        self.path, self.schema = path, schema
        self.commit = read_commit(path)
        try:
            self.group = zarr.open_group(path, mode="r", zarr_format=3)
            self.data = {name: self.group[f"data/{name}"] for name in schema.features}
            self.segment_ends_array = self.group["meta/segment_ends"]
            self.segments_array = self.group["meta/segments"]
            self.episode_arrays = {k: self.group[f"meta/episodes/{k}"] for k in EPISODE_FIELDS}
        except (KeyError, FileNotFoundError, ValueError) as e:
            raise UsageError(f"round at {path} is incomplete ({e}); run `hgdagger dataset verify`.") from None
        for name, arr in self.data.items():
            shape, _ = schema.features[name]
            if tuple(arr.shape[1:]) != shape:
                raise UsageError(f"schema mismatch in {path}: {name} frames are {arr.shape[1:]}, the dataset "
                                 f"says {shape}.")
            if arr.shape[0] < self.commit.frames:
                raise UsageError(f"round at {path} is truncated: {name} holds {arr.shape[0]} frames, "
                                 f"{self.commit.frames} were committed; restore it from a backup.")

    @property
    def frames(self) -> int:
        return self.commit.frames

    def segment_ends(self) -> np.ndarray:
        return np.asarray(self.segment_ends_array[: self.commit.segments], dtype=np.int64)

    def segments(self) -> np.ndarray:
        """(S, 5) episode index, start step, length, episode seed, task index."""
        return np.asarray(self.segments_array[: self.commit.segments], dtype=np.int64).reshape(-1, 5)

    def episodes(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(a[: self.commit.episodes]) for k, a in self.episode_arrays.items()}

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        stop = self.commit.frames if stop is None else min(stop, self.commit.frames)
        return np.asarray(self.data[name][start:stop])


class RoundWriter:
    """Appends frames, segments and episodes to one open round; `commit()` makes them durable.

    Holds an exclusive lock on the round (released when the process ends, even by SIGKILL), so two
    writers can never interleave. Opening truncates whatever an earlier writer left uncommitted.
    """

    def __init__(self, path: Path, schema: Schema) -> None:
        self.path, self.schema = path, schema
        self._lock = open(path / ".lock", "w")  # noqa: SIM115 - held open for the writer's lifetime
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise UsageError(f"round {path.name} is being written by another process; stop it first.") from None
        self._lock.write(str(os.getpid()))
        self._lock.flush()
        reader = RoundReader(path, schema)
        self.group = zarr.open_group(path, mode="r+", zarr_format=3)
        self.commit_state = reader.commit
        self.data = {name: self.group[f"data/{name}"] for name in schema.features}
        self.segment_ends = self.group["meta/segment_ends"]
        self.segments = self.group["meta/segments"]
        self.episodes = {k: self.group[f"meta/episodes/{k}"] for k in EPISODE_FIELDS}
        self._pool = ThreadPoolExecutor(max_workers=len(self.data), thread_name_prefix="hgdagger-zarr")
        self._images = {name for name, (shape, _) in schema.features.items() if len(shape) == 3}
        self._rows: list[dict[str, np.ndarray]] = []
        self._truncate()
        self.frames = self.commit_state.frames
        self.n_segments = self.commit_state.segments
        self.n_episodes = self.commit_state.episodes
        self._log_interrupted(reader)

    def _log_interrupted(self, reader: RoundReader) -> None:
        """Give the episode cut short by a crash (committed segments, no row) its row, and commit it."""
        segs = reader.segments()
        orphans = segs[segs[:, 0] >= self.n_episodes]
        if not len(orphans):
            return
        ends = reader.segment_ends()
        for e in np.unique(orphans[:, 0]):
            mine = orphans[orphans[:, 0] == e]
            first = int(np.flatnonzero(segs[:, 0] == e)[0])
            steps = int(mine[-1, 1] + mine[-1, 2])
            self.append_episode({
                "seed": int(mine[0, 3]), "task_index": int(mine[0, 4]), "steps": steps,
                "human_steps": int(mine[:, 2].sum()), "takeovers": len(mine), "first_takeover_step": int(mine[0, 1]),
                "success": False, "duration": steps / self.schema.fps,
                "start_frame": int(ends[first] - mine[0, 2]), "complete": False,
            })
        self.commit()

    def _truncate(self) -> None:
        c = self.commit_state
        for arr in self.data.values():
            if arr.shape[0] != c.frames:
                arr.resize((c.frames, *arr.shape[1:]))
        for arr, n in ((self.segment_ends, c.segments), (self.segments, c.segments)):
            if arr.shape[0] != n:
                arr.resize((n, *arr.shape[1:]))
        for arr in self.episodes.values():
            if arr.shape[0] != c.episodes:
                arr.resize((c.episodes,))

    def append_frames(self, batch: dict[str, np.ndarray]) -> None:
        """Append a batch of frames (every feature, same length); not visible until commit().

        The arrays are appended in parallel threads: compression releases the GIL, so the cameras'
        images compress on both cores.
        """
        n = len(batch["action"])

        def append(name: str) -> None:
            arr = self.data[name]
            arr.append(np.asarray(batch[name], dtype=arr.dtype).reshape(n, *arr.shape[1:]), axis=0)

        # Images go out at once; the small per-frame columns wait (each append rewrites their tail chunk and
        # metadata, which costs more than the rows themselves) and are written before the next commit.
        list(self._pool.map(append, [k for k in self.data if k in self._images]))
        self._rows.append({k: v for k, v in batch.items() if k not in self._images})
        self.frames += n

    def _flush_rows(self) -> None:
        if not self._rows:
            return
        for name, arr in self.data.items():
            if name not in self._images:
                values = np.concatenate([np.asarray(r[name], dtype=arr.dtype).reshape(-1, *arr.shape[1:])
                                         for r in self._rows])
                arr.append(values, axis=0)
        self._rows.clear()

    def append_segment(self, episode: int, start_step: int, length: int, seed: int, task_index: int) -> None:
        self.segments.append(np.array([[episode, start_step, length, seed, task_index]], dtype=np.int64), axis=0)
        self.segment_ends.append(np.array([self.frames], dtype=np.int64), axis=0)
        self.n_segments += 1

    def append_episode(self, row: dict[str, float | int | bool]) -> None:
        for name, arr in self.episodes.items():
            arr.append(np.array([row[name]], dtype=arr.dtype), axis=0)
        self.n_episodes += 1

    def commit(self) -> Commit:
        """Make everything appended so far durable (the single atomic step)."""
        self._flush_rows()
        c = Commit(self.frames, self.n_segments, self.n_episodes)
        write_json(self.path / "commit.json", {"frames": c.frames, "segments": c.segments, "episodes": c.episodes})
        self.commit_state = c
        return c

    def close(self) -> None:
        self._pool.shutdown()
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()
