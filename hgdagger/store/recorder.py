"""The Recorder the session uses: steps in, gated segments and the episode log out, never blocking control.

The control thread calls `begin_episode`, `add_step(observation, action, gate)` each tick and
`end_episode`. Only steps with gate = 1 become frames; contiguous gated steps form one segment, which is
committed when the gate drops or the episode ends. Every episode, gated or not, gets a row in the episode
table when it ends. An episode cut short by a crash leaves committed segments without a row; the next
writer of the round adds that row from its segments (with `complete = False`), see rounds.py.
Compression and writes run on a writer thread fed through a bounded queue: `add_step` only keeps
the references and enqueues, and blocks only if the writer falls `queue_size` frames behind
(measured by `hgdagger bench store`). The images and state handed in must not be changed afterwards
(`FoldingScene.observe()` returns new arrays every call).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hgdagger.store.dataset import Dataset
from hgdagger.store.rounds import WRITE_BATCH

_STOP = object()
STALL_WINDOW = 100_000  # control steps of stall timings kept (bounded: sessions run for hours)


@dataclass
class _Episode:
    index: int
    seed: int
    task_index: int
    start_frame: int
    steps: int = 0
    human_steps: int = 0
    takeovers: int = 0
    first_takeover_step: int = -1
    gate: bool = False
    segment_start: int = 0


@dataclass
class RecorderStats:
    """Per add_step wall times (s) the control thread spent in the recorder (the last STALL_WINDOW)."""

    stalls: deque[float] = field(default_factory=lambda: deque(maxlen=STALL_WINDOW))


class Recorder:
    """Writes one round of `dataset`. Use as a context manager, or call `close()` (flushes and commits)."""

    def __init__(self, dataset: Dataset, round_number: int, policy: str, queue_size: int = 256) -> None:
        self.dataset = dataset
        self.writer = dataset.writer(round_number, policy)
        self.cameras = dataset.schema.cameras
        self.keypoints = bool(dataset.schema.keypoint_names)
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.error: BaseException | None = None
        self.stats = RecorderStats()
        self._episode: _Episode | None = None
        self._next_episode = self.writer.n_episodes
        self._frames = self.writer.frames  # frames handed to the writer, committed or not
        self._thread = threading.Thread(target=self._run, name="hgdagger-recorder", daemon=True)
        self._thread.start()

    # -- control thread ------------------------------------------------------------------------------------
    def begin_episode(self, seed: int, instruction: str) -> int:
        if self._episode is not None:
            raise RuntimeError("end_episode() first")
        task_index = self.dataset.add_task(instruction)
        self._episode = _Episode(self._next_episode, int(seed), task_index, self._frames)
        self._next_episode += 1
        return self._episode.index

    def discard_episode(self) -> None:
        """Forget the episode begun last, which must have no step yet (nothing of it was written)."""
        if self._require().steps:
            raise RuntimeError("an episode with steps must be ended with end_episode()")
        self._episode = None
        self._next_episode -= 1

    def add_step(self, observation, action: np.ndarray, gate: bool) -> None:
        """Log one control step; a frame is stored only when `gate` (the human was in control)."""
        t0 = time.perf_counter()
        ep = self._require()
        if gate and not ep.gate:
            ep.takeovers += 1
            ep.segment_start = ep.steps
            if ep.first_takeover_step < 0:
                ep.first_takeover_step = ep.steps
        elif ep.gate and not gate:
            self._put(("segment", ep.index, ep.segment_start, ep.steps - ep.segment_start, ep.seed, ep.task_index))
        if gate:
            frame = {f"observation.images.{c}": observation.images[c] for c in self.cameras}
            frame["observation.state"] = np.asarray(observation.qpos, dtype=np.float32)
            if self.keypoints:
                if observation.keypoints is None:
                    raise ValueError("this dataset records the garment's keypoints, and the observation has none")
                frame["observation.keypoints"] = np.asarray(observation.keypoints, dtype=np.float32).ravel()
            frame["action"] = np.asarray(action, dtype=np.float32)
            frame["episode_index"] = ep.index
            frame["frame_index"] = ep.steps
            frame["timestamp"] = float(observation.t)
            self._put(("frame", frame))
            ep.human_steps += 1
            self._frames += 1
        ep.gate = bool(gate)
        ep.steps += 1
        self.stats.stalls.append(time.perf_counter() - t0)

    def end_episode(self, success: bool, duration: float) -> dict:
        """Close the episode (and its open segment); returns its row of the episode table."""
        ep = self._require()
        if ep.gate:
            self._put(("segment", ep.index, ep.segment_start, ep.steps - ep.segment_start, ep.seed, ep.task_index))
        row = self._row(ep, success=bool(success), duration=float(duration), complete=True)
        self._put(("end", row))
        self._episode = None
        return row

    @staticmethod
    def _row(ep: _Episode, success: bool = False, duration: float = 0.0, complete: bool = False) -> dict:
        return {"seed": ep.seed, "task_index": ep.task_index, "steps": ep.steps, "human_steps": ep.human_steps,
                "takeovers": ep.takeovers, "first_takeover_step": ep.first_takeover_step, "success": success,
                "duration": duration, "start_frame": ep.start_frame, "complete": complete}

    def flush(self) -> None:
        """Wait until everything handed over so far is written and committed."""
        self.queue.join()
        self._raise()

    def close(self) -> None:
        if self._episode is not None:
            raise RuntimeError("end_episode() before close(): an open episode would be lost")
        if self._thread.is_alive():
            self._put(_STOP)
            self._thread.join()
        self.writer.close()
        self._raise()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        if self._episode is not None and exc[0] is not None:
            self._episode = None  # an exception mid-episode: keep what was committed, drop the rest
        self.close()

    def _require(self) -> _Episode:
        if self._episode is None:
            raise RuntimeError("begin_episode() first")
        return self._episode

    def _put(self, item) -> None:
        self._raise()
        self.queue.put(item)

    def _raise(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"the recorder's writer failed: {self.error}") from self.error

    # -- writer thread -------------------------------------------------------------------------------------
    def _run(self) -> None:
        buffer: list[dict] = []
        while True:
            item = self.queue.get()
            try:
                if item is _STOP:
                    return
                kind = item[0]
                if kind == "frame":
                    buffer.append(item[1])
                    if len(buffer) >= WRITE_BATCH:
                        self._write(buffer)
                elif kind == "segment":
                    self._write(buffer)
                    self.writer.append_segment(*item[1:])
                    self.writer.commit()
                elif kind == "end":
                    self.writer.append_episode(item[1])
                    self.writer.commit()
            except BaseException as e:  # noqa: BLE001 - reported to the control thread on its next call
                self.error = e
            finally:
                self.queue.task_done()

    def _write(self, buffer: list[dict]) -> None:
        if not buffer:
            return
        batch = {name: np.stack([f[name] for f in buffer]) for name in buffer[0]}
        self.writer.append_frames(batch)
        buffer.clear()
