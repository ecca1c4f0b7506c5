"""Train the policy on rounds of a dataset: normalisation statistics, the sampler as a batch stream, lineage.

`hgdagger train` calls this directly; `hgdagger aggregate` (DAgger rounds) will call it on rounds 0..N.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from hgdagger.errors import UsageError
from hgdagger.store import Dataset
from hgdagger.store.sampler import ChunkSampler
from policy import PolicyConfig, PolicyConfigError, VLAPolicy, get_preset
from policy.checkpoint import load_checkpoint
from policy.train import TrainConfig, train


def normalisation(ds: Dataset, rounds: list[int]) -> tuple[np.ndarray, ...]:
    """Mean and std of states and actions over the committed frames of `rounds`."""
    states = np.concatenate([ds.reader(n).read("observation.state") for n in rounds])
    actions = np.concatenate([ds.reader(n).read("action") for n in rounds])
    return states.mean(0), states.std(0), actions.mean(0), actions.std(0)


def batches(sampler: ChunkSampler, tasks: tuple[str, ...], batch_size: int, cameras: tuple[str, ...]) -> Iterator[dict]:
    """Endless training batches in the trainer's format."""
    tasks_of = {n: r.segments() for n, r in sampler.readers.items()}
    while True:
        b = sampler.sample(batch_size)
        instructions = []
        for n, t in zip(b.round, b.frame, strict=True):
            segs = tasks_of[int(n)]
            ends = sampler.readers[int(n)].segment_ends()
            task = int(segs[int(np.searchsorted(ends, t, side="right")), 4])
            instructions.append(tasks[task] if task < len(tasks) else "")
        yield {"images": torch.from_numpy(np.stack([b.images[c] for c in cameras], axis=1)),
               "instructions": instructions, "state": torch.from_numpy(b.state.astype(np.float32)),
               "actions": torch.from_numpy(b.actions.astype(np.float32)), "valid": torch.from_numpy(b.mask)}


def train_on_rounds(dataset: Path, rounds: list[int], out: Path, preset: str = "tiny", steps: int = 1000,
                    batch_size: int = 8, lr: float = 3e-4, parent: Path | None = None,
                    weights: dict[int, float] | None = None, failed_weight: float = 1.0, resume: bool = False,
                    draws: int = 1, progress: Callable[[int, float], None] | None = None) -> dict:
    """Train (from `parent` if given, else a fresh preset) on `rounds`; write a checkpoint with lineage.
    `weights` and `failed_weight` are the sampler's (ChunkSampler)."""
    ds = Dataset.open(dataset)
    for n in rounds:
        ds.info(n)  # an unknown round is refused here; empty ones add nothing (the sampler needs some frames)
    # A resumed run starts from its own averaged weights; the raw ones come back with the optimiser state.
    start = out if resume and (out / "train_state.json").exists() else parent
    try:
        if start is not None:
            if not (start / "model.safetensors").exists():
                raise UsageError(f"no checkpoint at {start} (model.safetensors is missing).")
            policy = load_checkpoint(start).train()
            cfg: PolicyConfig = policy.cfg
        else:
            cfg = get_preset(preset)
            torch.manual_seed(0)
            policy = VLAPolicy(cfg)
            policy.set_normalisation(*normalisation(ds, rounds))
    except PolicyConfigError as e:
        raise UsageError(str(e)) from None
    cameras = tuple(c for c in cfg.cameras if c in ds.schema.cameras)
    if cameras != cfg.cameras:
        raise UsageError(f"the policy needs cameras {cfg.cameras}; {dataset} has {ds.schema.cameras}.")
    # Under torchrun each rank draws its own samples (its shard of the stream).
    sampler = ChunkSampler(ds, rounds, cfg.horizon, weights=weights, seed=int(os.environ.get("RANK", "0")),
                           failed_weight=failed_weight)
    lineage = {"dataset": str(dataset), "rounds": {str(n): ds.info(n).hash for n in rounds},
               "parent": str(parent) if parent else None, "preset": cfg.name, "batch_size": batch_size,
               "frames": len(sampler), "weights": weights,
               "failed_weight": failed_weight, "started": time.time()}
    losses = train(policy, batches(sampler, ds.schema.tasks, batch_size, cameras),
                   TrainConfig(steps=steps, lr=lr, warmup=min(100, steps // 10), checkpoint_every=max(1, steps // 5),
                               draws=draws),
                   out=out, resume=resume, lineage=lineage, progress=progress)
    return {"checkpoint": str(out), "steps": len(losses), "first_loss": losses[0], "last_loss": losses[-1],
            "frames": len(sampler), "rounds": rounds}


def untrained_checkpoint(out: Path, preset: str = "tiny") -> Path:
    """A fresh policy with random weights saved as a checkpoint, its actions normalised around the home pose
    (grippers mostly open): the compute of a trained policy without training one (benchmarks, loop tests)."""
    from hgdagger.scene.observation import GRIPPER_INDEX, HOME
    from policy.checkpoint import save_checkpoint

    torch.manual_seed(0)
    policy = VLAPolicy(get_preset(preset))
    mean = HOME.copy()
    mean[list(GRIPPER_INDEX.values())] = 0.9
    policy.set_normalisation(mean, np.full(14, 0.05), mean, np.full(14, 0.05))
    save_checkpoint(policy, out)
    return out
