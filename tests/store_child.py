"""A recording process for the crash tests: writes deterministic episodes until killed.

Usage: python store_child.py DATASET ROUND FIRST_EPISODE_SEED
Frame content is a function of (seed, step), so a reader can check every committed frame exactly.
It prints "opened" once the round is open for writing (any repair of an earlier kill done), then after each
episode waits for the commit and prints "committed <frames> <segments> <episodes>".
"""

import sys

import numpy as np

from hgdagger.scene import STATE_NAMES, Observation
from hgdagger.store import Dataset, Recorder, Schema

SCHEMA = Schema(fps=50, cameras=("top", "left_wrist"), image_size=(24, 32), state_names=STATE_NAMES,
                action_names=STATE_NAMES)


def gates(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.integers(0, 2, size=12), rng.integers(1, 9, size=12)).astype(bool)


def frame_value(seed: int, step: int) -> int:
    return (seed * 31 + step * 7) % 251


def main() -> None:
    path, round_number, seed = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    ds = Dataset.open_or_create(path, SCHEMA)
    with Recorder(ds, round_number, policy="test", queue_size=16) as rec:
        print("opened", flush=True)
        while True:
            rec.begin_episode(seed, "fold")
            for step, g in enumerate(gates(seed)):
                v = frame_value(seed, step)
                images = {c: np.full((24, 32, 3), v, np.uint8) for c in SCHEMA.cameras}
                obs = Observation(images, np.full(14, v, np.float64), "fold", step / 50)
                rec.add_step(obs, np.full(14, seed, np.float64), bool(g))
            rec.end_episode(True, 1.0)
            rec.flush()
            c = rec.writer.commit_state
            print(f"committed {c.frames} {c.segments} {c.episodes}", flush=True)
            seed += 1


if __name__ == "__main__":
    main()
