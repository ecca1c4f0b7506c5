"""`hgdagger bench chain`: what one experiment chain costs in each lane, measured in one run on this machine.

Per lane, the unit costs an `experiment` chain is made of: one expert demonstration recorded (the state lane
without cameras), one training step at the batch each lane's chains use (image 8, state 32), and one
evaluation episode of an untrained policy, which folds nothing and so runs to the time limit (`seconds`).
They are put together for a chain of the state lane's measured counts (docs/benchmarks.md): demonstrations
and the BC baseline's extra expert episodes, every training step of round 0, the rounds and the baseline,
and every evaluation and collection episode (a collection episode costs at most what an evaluation episode
does: the operator's frames render as the policy's would). Every episode is counted at the full limit, so
each projection is an upper bound; the ratio of the two is the figure (`image_over_state_chain`).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from hgdagger.bench import machine, peak_memory_mb


@dataclass(frozen=True)
class ChainCounts:
    """The chain the projection is for (the state lane's measured chain, docs/benchmarks.md)."""

    demo_episodes: int = 20
    rounds: int = 4
    episodes_per_round: int = 20
    bc_steps: int = 8000
    round_steps: int = 1500
    eval_episodes: int = 50

    def seconds(self, units: dict[str, float]) -> float:
        """Upper bound of one chain's wall time from a lane's unit costs."""
        collected = self.rounds * self.episodes_per_round
        demos = self.demo_episodes + collected  # the baseline's extra expert episodes: at most one per collected
        steps = self.bc_steps + 2 * self.rounds * self.round_steps  # round 0, the rounds, the baseline
        episodes = (self.rounds + 2) * self.eval_episodes + collected  # rounds 0..R and BC evaluated, collection
        return demos * units["demo_s"] + steps * units["train_step_s"] + episodes * units["episode_s"]


def _lane_units(preset: str, batch_size: int, seconds: float, root: Path, steps: int) -> dict[str, float]:
    from hgdagger.demos import record_demos
    from hgdagger.evaluate import evaluate
    from hgdagger.experiment import ExperimentConfig, scene_for
    from hgdagger.policy_controller import PolicyController
    from hgdagger.store import Dataset
    from hgdagger.training import train_on_rounds, untrained_checkpoint

    scene = scene_for(ExperimentConfig(dataset=root / preset, preset=preset, time_limit=seconds))
    t0 = time.perf_counter()
    record_demos(root / preset, scene, 2, 0)
    demo_s = (time.perf_counter() - t0) / 2
    Dataset.open(root / preset).seal(0)
    t0 = time.perf_counter()
    train_on_rounds(root / preset, [0], root / f"{preset}-trained", preset=preset, steps=steps, batch_size=batch_size)
    train_step_s = (time.perf_counter() - t0) / steps
    checkpoint = untrained_checkpoint(root / f"{preset}-untrained", preset=preset)
    t0 = time.perf_counter()
    episode = evaluate(scene, lambda: PolicyController(checkpoint), 1, 5000).results[0]
    return {"demo_s": demo_s, "train_step_s": train_step_s, "episode_s": time.perf_counter() - t0,
            "episode_steps": episode.steps, "cameras": len(scene.cameras)}


def bench_chain(seconds: float = 15.0, steps: int = 30) -> dict:
    counts = ChainCounts()
    root = Path(tempfile.mkdtemp(prefix="hgdagger-bench-chain-"))
    try:
        image = _lane_units("tiny", 8, seconds, root, steps)
        state = _lane_units("state", 32, seconds, root, steps)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    image_chain, state_chain = counts.seconds(image), counts.seconds(state)
    return {"machine": machine(), "episode_seconds": seconds, "counts": asdict(counts),
            **{f"image_{k}": v for k, v in image.items()}, **{f"state_{k}": v for k, v in state.items()},
            "image_chain_s": image_chain, "state_chain_s": state_chain,
            "image_over_state_chain": image_chain / state_chain, "peak_memory_mb": peak_memory_mb()}
