"""The async chunk executor with a real worker thread: no waiting, committed prefixes, bad chunks, reset.

Time is driven by ticks, not the clock: each inference takes exactly `latency` control ticks (the loop
releases it then and waits for its chunk), so a busy machine changes how long a test takes, never its result.
"""

import threading

import numpy as np

from hgdagger.executor import ChunkExecutor

H, A = 20, 14
LOW, HIGH = -np.ones(A), np.ones(A)


class TickedInference:
    """An inference that answers `latency` ticks after its request with `plan(n, committed)` for the n-th
    request. The executor calls the lazy observation on the control thread when it requests a chunk, which is
    where the request's tick and order are noted; `committed` keeps, by request tick, the prefix it carried."""

    def __init__(self, latency: int, plan) -> None:
        self.latency, self.plan = latency, plan
        self.released: dict[int, threading.Event] = {}
        self.requests: list[int] = []  # the tick of each request, in order
        self.committed: dict[int, np.ndarray | None] = {}
        self.closed = False

    def observe(self, tick: int):
        def observation() -> int:
            self.released[tick] = threading.Event()
            self.requests.append(tick)
            return tick
        return observation

    def __call__(self, tick, committed):
        self.released[tick].wait(60)
        if self.closed:  # let go when its test ended: answered, but not part of what the test saw
            return np.zeros((H, A))
        self.committed[tick] = committed
        return self.plan(self.requests.index(tick), committed)

    def prefixes(self) -> list[np.ndarray | None]:
        """The committed prefixes of the requests answered, in order."""
        return [self.committed[t] for t in self.requests if t in self.committed]


def run(ex: ChunkExecutor, inference: TickedInference, ticks: range) -> list:
    actions = []
    try:
        for k in ticks:
            actions.append(ex.step(inference.observe(k)))
            due = inference.released.get(k + 1 - inference.latency)
            if due is not None and not due.is_set():
                due.set()
                assert ex.wait_for_chunk(60), "a released inference's chunk did not arrive"
    finally:
        inference.closed = True
        for held in inference.released.values():  # no worker outlives the test waiting
            held.set()
    return actions


def test_async_step_never_waits_for_inference():
    # Each inference is held for 30 ticks: a step that waited for it could never return before its release.
    inference = TickedInference(30, lambda n, committed: np.full((H, A), 0.1 * n))
    ex = ChunkExecutor(inference, "naive", H, LOW, HIGH, replan_every=5)
    actions = run(ex, inference, range(100))
    assert actions[:30] == [None] * 30  # nothing to act on yet, and no waiting
    # 5 ticks into the first chunk; after that as soon as a chunk arrives (naive: it starts at its index 30,
    # clamped to its last, 19, already past the replanning point).
    assert inference.requests == [0, 35, 65, 95]
    # While a chunk is inferred, execution goes on through the one before (holding its last action).
    assert all(np.all(a == 0.0) for a in actions[30:65]) and all(np.all(a == 0.1) for a in actions[65:95])
    assert all(np.all(a == 0.2) for a in actions[95:]) and ex.stats.delays == [30, 30, 30]


def test_rtc_switch_continues_the_committed_actions_exactly():
    def plan(n, committed):
        chunk = np.full((H, A), n * 0.01)  # every chunk differs from the last
        if committed is not None:
            chunk[: len(committed)] = committed
        return chunk

    inference = TickedInference(6, plan)
    ex = ChunkExecutor(inference, "rtc", H, LOW, HIGH, replan_every=4, initial_delay=12)
    run(ex, inference, range(120))
    assert ex.stats.chunks >= 5 and not ex.stats.reasons and set(ex.stats.delays) == {6}
    # At every switch the new chunk continues with exactly the action the old one had committed.
    assert max(ex.stats.switch_jumps) == 0.0
    # The committed prefix follows the measured latency: 6 ticks and a margin of 2.
    assert [len(c) for c in inference.prefixes()[2:]] == [8] * (len(inference.prefixes()) - 2)


def test_rtc_inference_slower_than_the_committed_prefix_is_logged_and_the_prefix_grows():
    inference = TickedInference(15, lambda n, committed: np.full((H, A), n * 0.01))
    ex = ChunkExecutor(inference, "rtc", H, LOW, HIGH, replan_every=4, initial_delay=12)
    run(ex, inference, range(80))
    assert list(ex.stats.reasons) == ["inference took 15 ticks, more than the committed 12"]
    assert ex.delay == 17 and len(inference.prefixes()[-1]) == 17


def test_other_draws_are_kept_beside_the_executed_chunk_and_never_run():
    def plan(n, committed):  # row 0 runs; rows 1-2 are other draws, ramps offset by 0.5 and 0.9
        ramp = np.linspace(0, 0.2, H)[:, None] * np.ones(A) + 0.01 * n
        return np.stack([ramp, ramp + 0.5, np.clip(ramp + 0.9, -1, 2)])

    inference = TickedInference(6, plan)
    ex = ChunkExecutor(inference, "rtc", H, LOW, HIGH, replan_every=4, initial_delay=12)
    actions = run(ex, inference, range(40))
    assert max(np.max(a) for a in actions if a is not None) < 0.5  # only row 0 was ever executed
    ahead, others = ex.plan(5), ex.alternatives(5)
    assert others.shape == (2, 5, A)
    assert np.allclose(others[0], ahead + 0.5) and np.allclose(others[1], np.minimum(ahead + 0.9, 1.0))  # clamped
    ex.reset()
    assert ex.plan(5) is None and ex.alternatives(5) is None


def test_naive_switch_jumps_where_rtc_does_not():
    inference = TickedInference(6, lambda n, committed: np.full((H, A), n * 0.01))
    ex = ChunkExecutor(inference, "naive", H, LOW, HIGH, replan_every=4)
    run(ex, inference, range(80))
    assert set(map(type, inference.prefixes())) == {type(None)}  # naive commits nothing
    assert max(ex.stats.switch_jumps) >= 0.01


def test_nan_chunks_are_rejected_and_out_of_range_clamped(caplog):
    kinds = ["good", "nan", "wide", "good"] + ["good"] * 50

    def plan(n, committed):
        chunk = np.full((H, A), 0.5)
        if kinds[n] == "nan":
            chunk[3, 2] = np.nan
        if kinds[n] == "wide":
            chunk[:, 0] = 5.0
        return chunk

    inference = TickedInference(1, plan)
    ex = ChunkExecutor(inference, "naive", H, LOW, HIGH, replan_every=2)
    actions = [a for a in run(ex, inference, range(40)) if a is not None]
    assert all(np.all(np.isfinite(a)) and np.all(a <= HIGH) and np.all(a >= LOW) for a in actions)
    assert ex.stats.rejected == 1 and ex.stats.clamped == 1
    assert any("NaN" in r for r in ex.stats.reasons) and any("clamped" in r for r in ex.stats.reasons)


def test_reset_drops_a_chunk_in_flight():
    inference = TickedInference(1, lambda n, committed: np.full((H, A), 0.9 if n == 0 else -0.2))
    ex = ChunkExecutor(inference, "naive", H, LOW, HIGH)
    assert ex.step(inference.observe(0)) is None  # requests chunk 0
    ex.reset()
    inference.released[0].set()  # stale: requested before the reset
    assert not ex.wait_for_chunk(1.0)  # it is dropped, not handed to the next step
    actions = [a for a in run(ex, inference, range(1, 12)) if a is not None]
    assert inference.requests == [0, 1] and len(actions) == 10 and all(np.all(a == -0.2) for a in actions)


def test_sync_commit_runs_every_action_as_it_was_first_planned():
    counter, seen = iter(range(1000)), []

    def infer(obs, committed):
        seen.append(committed)
        chunk = np.full((H, A), float(next(counter)))  # chunk k plans the value k everywhere
        if committed is not None:
            chunk[: len(committed)] = committed
        return chunk

    ex = ChunkExecutor(infer, "sync", H, LOW * 100, HIGH * 100, replan_every=4, commit=6)
    actions = [float(ex.step(k)[0]) for k in range(40)]
    assert seen[0] is None and all(c.shape == (6, A) for c in seen[1:])
    assert max(ex.stats.switch_jumps) == 0.0
    # Chunk k is requested at tick 4k; its own plan starts after the 6 committed actions, at tick 4k + 6.
    assert [actions.index(float(k)) for k in range(1, 8)] == [4 * k + 6 for k in range(1, 8)]

    redraw = ChunkExecutor(infer, "sync", H, LOW * 100, HIGH * 100, replan_every=4)
    seen.clear()
    [redraw.step(k) for k in range(12)]
    assert seen == [None, None, None]
