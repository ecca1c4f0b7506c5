"""The async chunk executor with a real worker thread: no waiting, committed prefixes, bad chunks, reset."""

import threading
import time

import numpy as np

from hgdagger.executor import ChunkExecutor

H, A = 20, 14
LOW, HIGH = -np.ones(A), np.ones(A)


def run(ex, ticks, hz=200.0):
    out = []
    start = time.perf_counter()
    for k in range(ticks):
        out.append(ex.step(k))
        time.sleep(max(0.0, start + (k + 1) / hz - time.perf_counter()))
    return out


def test_async_step_never_waits_for_inference():
    def slow(obs, committed):
        time.sleep(0.15)
        return np.zeros((H, A))

    ex = ChunkExecutor(slow, "naive", H, LOW, HIGH, replan_every=5)
    t0 = time.perf_counter()
    assert ex.step(0) is None  # nothing to act on yet, and no waiting
    assert time.perf_counter() - t0 < 0.02
    waits = []
    for k in range(60):
        t0 = time.perf_counter()
        ex.step(k)
        waits.append(time.perf_counter() - t0)
        time.sleep(0.01)
    assert max(waits) < 0.02 and ex.stats.chunks >= 2


def test_rtc_switch_continues_the_committed_actions_exactly():
    counter = iter(range(1000))

    def infer(obs, committed):
        time.sleep(0.03)
        chunk = np.full((H, A), float(next(counter)) * 0.01)  # every chunk differs from the last
        if committed is not None:
            chunk[: len(committed)] = committed
        return chunk

    ex = ChunkExecutor(infer, "rtc", H, LOW, HIGH, replan_every=4, initial_delay=12)
    run(ex, 120)
    assert ex.stats.chunks >= 5 and not ex.stats.reasons
    # At every switch the new chunk continues with exactly the action the old one had committed.
    assert max(ex.stats.switch_jumps) == 0.0


def test_naive_switch_jumps_where_rtc_does_not():
    counter = iter(range(1000))

    def infer(obs, committed):
        time.sleep(0.03)
        return np.full((H, A), float(next(counter)) * 0.01)

    ex = ChunkExecutor(infer, "naive", H, LOW, HIGH, replan_every=4)
    run(ex, 80)
    assert max(ex.stats.switch_jumps) >= 0.01


def test_nan_chunks_are_rejected_and_out_of_range_clamped(caplog):
    calls = iter(["good", "nan", "wide", "good"] + ["good"] * 50)

    def infer(obs, committed):
        kind = next(calls)
        chunk = np.full((H, A), 0.5)
        if kind == "nan":
            chunk[3, 2] = np.nan
        if kind == "wide":
            chunk[:, 0] = 5.0
        return chunk

    ex = ChunkExecutor(infer, "naive", H, LOW, HIGH, replan_every=2)
    actions = [a for a in run(ex, 40, hz=400.0) if a is not None]
    assert all(np.all(np.isfinite(a)) and np.all(a <= HIGH) and np.all(a >= LOW) for a in actions)
    assert ex.stats.rejected == 1 and ex.stats.clamped >= 1
    assert any("NaN" in r for r in ex.stats.reasons) and any("clamped" in r for r in ex.stats.reasons)


def test_reset_drops_a_chunk_in_flight():
    release, calls = threading.Event(), iter(range(100))

    def infer(obs, committed):
        if next(calls) == 0:
            release.wait(2)
            return np.full((H, A), 0.9)  # stale: requested before the reset
        return np.full((H, A), -0.2)

    ex = ChunkExecutor(infer, "naive", H, LOW, HIGH)
    ex.step(0)
    ex.reset()
    release.set()
    time.sleep(0.05)
    actions = [a for a in run(ex, 10) if a is not None]
    assert actions and all(np.all(a == -0.2) for a in actions)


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
