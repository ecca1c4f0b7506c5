"""Asynchronous action-chunk execution with a committed prefix (real-time chunking, paper Sec. 3.3).

The control loop calls `step(observation)` every tick and always gets an action at once; inference runs on
a worker thread. A new chunk is requested `replan_every` ticks into the current one. Modes:

- `sync`: the control loop waits for the new chunk (the baseline that stalls). With `commit` > 0 the request
  carries the next `commit` actions of the current chunk, as `rtc` does: nothing runs during inference, but
  the new chunk continues the current plan instead of drawing a fresh one (headless evaluation and
  collection use this: a policy without memory that redraws its plan every few ticks keeps moving the
  moment it closes or lets go, and closes early or lets go short);
- `naive`: the request runs in the background; when the chunk arrives d ticks later, execution jumps to
  its index d, whatever the new chunk's early actions were;
- `rtc`: the request carries the committed prefix, the next `delay` actions of the current chunk that will
  run during inference (at least `commit`); the policy returns them unchanged as its first actions, so
  switching at index d continues the same trajectory (no jump) while d <= delay. `delay` follows the
  measured latency.

Every chunk is checked on arrival: a NaN or infinite action rejects the whole chunk (execution continues on
the old one, or holds the last action), out-of-range actions are clamped to the joint limits; both are
counted and their reasons logged. An inference may also return (K, H, A): row 0 is the chunk to execute,
the other rows are further noise draws for the same observation, kept beside it (`alternatives`) to show
how sure the policy is; only row 0 is ever executed. `reset()` drops the current chunk and any pending result (after a
take-over the stale chunk must not run), so the next step requests a fresh one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)
MODES = ("sync", "naive", "rtc")
DELAY_MARGIN = 2  # ticks committed beyond the slowest of the last 20 inference delays

# infer(observation, committed (d, A) or None) -> chunk (H, A), or (K, H, A) with K - 1 alternative draws
Infer = Callable[[object, np.ndarray | None], np.ndarray]


@dataclass
class ExecutorStats:
    chunks: int = 0
    rejected: int = 0
    clamped: int = 0
    reasons: deque[str] = field(default_factory=lambda: deque(maxlen=1000))  # the latest
    delays: list[int] = field(default_factory=list)  # ticks between a request and its chunk's arrival
    switch_jumps: list[float] = field(default_factory=list)  # max |a_t - a_{t-1}| at each chunk switch


class ChunkExecutor:
    def __init__(self, infer: Infer, mode: str, horizon: int, low: np.ndarray, high: np.ndarray,
                 replan_every: int = 10, initial_delay: int = 10, hz: float = 50.0, commit: int = 0) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown executor mode {mode!r}; valid: {', '.join(MODES)}")
        if not 0 <= commit < horizon:
            raise ValueError(f"commit {commit} must be in [0, horizon {horizon}).")
        self.infer, self.mode, self.horizon = infer, mode, horizon
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        self.replan_every, self.delay, self.hz, self.commit = replan_every, initial_delay, hz, commit
        self.stats = ExecutorStats()
        self._lock = threading.Lock()
        self._chunk: np.ndarray | None = None
        self._alternatives: np.ndarray | None = None  # (K - 1, H, A) other draws of the current chunk
        self._index = 0
        self._last: np.ndarray | None = None
        self._pending: tuple[int, int] | None = None  # (generation, tick requested)
        self._ready: tuple[int, np.ndarray, int] | None = None  # (generation, chunk, tick requested)
        self._generation = 0
        self._tick = 0
        self._arrived = threading.Event()  # set while a chunk waits to be taken by the next step

    def reset(self) -> None:
        """Forget the current chunk, any inference in flight and the last action (`step` returns None until a
        fresh chunk arrives: the caller holds its pose)."""
        with self._lock:
            self._generation += 1
            self._chunk, self._pending, self._ready, self._index, self._last = None, None, None, 0, None
            self._alternatives = None
            self._arrived.clear()

    def plan(self, ticks: int) -> np.ndarray | None:
        """The next `ticks` actions as the current chunk plans them (fewer near its end; None without one)."""
        chunk, i = self._chunk, self._index
        return None if chunk is None else chunk[min(i, len(chunk) - 1): i + ticks].copy()

    def alternatives(self, ticks: int) -> np.ndarray | None:
        """(K - 1, n, A): the same stretch as `plan(ticks)` in the current chunk's other draws (None without)."""
        chunk, others, i = self._chunk, self._alternatives, self._index
        if chunk is None or others is None:
            return None
        return others[:, min(i, len(chunk) - 1): i + ticks].copy()

    def wait_for_chunk(self, timeout: float) -> bool:
        """Block until a requested chunk has arrived (the next `step` takes it); False after `timeout` s.
        For callers that drive time by chunk arrivals rather than by the clock."""
        return self._arrived.wait(timeout)

    def _check(self, chunk: np.ndarray) -> np.ndarray | None:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim not in (2, 3) or not np.all(np.isfinite(chunk)):
            self.stats.rejected += 1
            self._note("rejected a chunk with NaN/inf actions or a wrong shape")
            return None
        clipped = np.clip(chunk, self.low, self.high)
        if not np.array_equal(clipped, chunk):
            self.stats.clamped += 1
            self._note(f"clamped {int((clipped != chunk).sum())} out-of-range action values to the joint limits",
                       logging.INFO)
        return clipped

    def _note(self, reason: str, level: int = logging.WARNING) -> None:
        self.stats.reasons.append(reason)
        log.log(level, "executor: %s", reason)

    def _prefix_size(self) -> int:
        """How many actions of the current chunk a request commits."""
        return {"rtc": max(self.delay, self.commit), "sync": self.commit}.get(self.mode, 0)

    def _request(self, obs) -> None:
        if callable(obs):  # rendered only now, on the control thread, when a chunk is really requested
            obs = obs()
        committed = None
        size = self._prefix_size()
        if size and self._chunk is not None:
            start = self._index
            committed = self._chunk[start: start + size]
            if len(committed) < size:  # the current chunk ends within the prefix: hold its last action
                committed = np.concatenate([committed, np.repeat(self._chunk[-1:], size - len(committed), 0)])
        generation, tick = self._generation, self._tick
        self._pending = (generation, tick)

        def work() -> None:
            chunk = self.infer(obs, committed)
            with self._lock:
                if generation == self._generation:
                    self._ready = (generation, chunk, tick)
                    self._arrived.set()

        if self.mode == "sync":
            work()
        else:
            threading.Thread(target=work, name="hgdagger-inference", daemon=True).start()

    def step(self, obs) -> np.ndarray | None:
        """The action for this tick (None only before the very first chunk has arrived).

        `obs` may be a function returning the observation; it is called only if a chunk is requested.
        """
        with self._lock:
            ready, self._ready = self._ready, None
            self._arrived.clear()
        if ready is not None:
            self._pending = None
            chunk = self._check(ready[1])
            if chunk is not None:
                waited = self._tick - ready[2]
                self.stats.delays.append(waited)
                self.stats.chunks += 1
                if self.mode == "rtc" and waited > self._prefix_size():
                    self._note(f"inference took {waited} ticks, more than the committed {self._prefix_size()}")
                # Next time, commit as many actions as the slowest recent request needed, plus a margin.
                self.delay = min(self.horizon - 1, max(self.stats.delays[-20:]) + DELAY_MARGIN)
                draws = chunk if chunk.ndim == 3 else chunk[None]
                start = min(waited, draws.shape[1] - 1) if self._chunk is not None else 0
                self._chunk, self._alternatives, self._index = draws[0], draws[1:] if len(draws) > 1 else None, start
        if self._pending is None and (self._chunk is None or self._index >= self.replan_every):
            self._request(obs)
            if self.mode == "sync":
                return self.step(obs)
        if self._chunk is None:
            self._tick += 1
            return None if self._last is None else self._last.copy()
        i = min(self._index, len(self._chunk) - 1)
        action = self._chunk[i]
        if ready is not None and self._last is not None:
            self.stats.switch_jumps.append(float(np.max(np.abs(action - self._last))))
        self._index += 1
        self._tick += 1
        self._last = action.copy()
        return action.copy()


def simulated_policy(trajectory: Callable[[float], np.ndarray], horizon: int, hz: float,
                     latency: tuple[float, float], error: float, seed: int) -> Infer:
    """A stand-in for a trained chunk policy (for `bench executor`): each chunk follows `trajectory` from the
    requesting time with its own smooth error (as two samples of a multimodal policy differ), sleeps a random
    latency, and, given a committed prefix, returns it unchanged and blends from its end into its own plan.
    Its observation is the time (s) at which the chunk was requested.
    """
    rng = np.random.default_rng(seed)
    lock = threading.Lock()

    def infer(obs, committed):
        t0 = float(obs)
        with lock:
            offset = rng.normal(0, error, size=trajectory(0.0).shape)
            wait = rng.uniform(*latency)
        time.sleep(wait)
        steps = np.arange(horizon) / hz
        plan = np.stack([trajectory(t0 + s) for s in steps]) + offset
        if committed is not None and len(committed):
            d = len(committed)
            plan[:d] = committed
            blend = np.clip((np.arange(horizon) - d + 1) / 10.0, 0, 1)[:, None]  # 10 ticks of blending
            plan[d:] = (1 - blend[d:]) * committed[-1] + blend[d:] * plan[d:]
        return plan

    return infer
