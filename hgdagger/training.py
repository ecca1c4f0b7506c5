"""Train the policy on rounds of a dataset: normalisation statistics, the sampler as a batch stream, lineage,
and how well the trained policy fits each round's frames (its `fit`, kept in the lineage).

`hgdagger train` calls this directly; `hgdagger aggregate` (DAgger rounds) calls it on rounds 0..N.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hgdagger.errors import UsageError
from hgdagger.store import Dataset
from hgdagger.store.sampler import Batch, ChunkSampler
from hgdagger.store.schema import read_json, write_json
from policy import PolicyConfig, PolicyConfigError, VLAPolicy, flow_loss, get_preset
from policy.checkpoint import load_checkpoint
from policy.train import TrainConfig, train


def normalisation(ds: Dataset, rounds: list[int], keypoints: bool = False) -> tuple[np.ndarray, ...]:
    """Mean and std of states and actions (and, with `keypoints`, of the keypoints) over the committed frames
    of `rounds`, in the order VLAPolicy.set_normalisation takes them."""
    names = ["observation.state", "action"] + (["observation.keypoints"] if keypoints else [])
    stats = []
    for name in names:
        values = np.concatenate([ds.reader(n).read(name) for n in rounds])
        stats += [values.mean(0), values.std(0)]
    return tuple(stats)


def check_lane(cfg: PolicyConfig, ds: Dataset, where: Path) -> None:
    """Refuse a dataset that lacks what the policy's lane observes (one line that says how to mend it)."""
    if cfg.lane == "state":
        if len(ds.schema.keypoint_names) != cfg.keypoints:
            raise UsageError(f"the state-lane policy needs {cfg.keypoints} garment keypoints per frame; {where} "
                             f"holds {len(ds.schema.keypoint_names)} (recorded before keypoints were); record a "
                             "new dataset, or train the image lane (--preset tiny).")
        return
    if not ds.schema.cameras:
        raise UsageError(f"{where} was recorded without cameras (a state-lane collection); the image policy "
                         "needs them: train it with --preset state, or record with the cameras on.")
    cameras = tuple(c for c in cfg.cameras if c in ds.schema.cameras)
    if cameras != cfg.cameras:
        raise UsageError(f"the policy needs cameras {cfg.cameras}; {where} has {ds.schema.cameras}.")


def as_training_batch(b: Batch, tasks: tuple[str, ...], cfg: PolicyConfig) -> dict:
    """A sampler's batch in the trainer's format, with the observation of the policy's lane."""
    instructions = [tasks[k] if k < len(tasks) else "" for k in b.task]
    observation = np.stack([b.images[c] for c in cfg.cameras], axis=1) if cfg.lane == "image" else \
        b.keypoints.astype(np.float32)
    return {"observation": torch.from_numpy(observation), "instructions": instructions,
            "state": torch.from_numpy(b.state.astype(np.float32)),
            "actions": torch.from_numpy(b.actions.astype(np.float32)), "valid": torch.from_numpy(b.mask)}


def batches(sampler: ChunkSampler, tasks: tuple[str, ...], batch_size: int, cfg: PolicyConfig) -> Iterator[dict]:
    """Endless training batches in the trainer's format."""
    while True:
        yield as_training_batch(sampler.sample(batch_size, images=cfg.lane == "image"), tasks, cfg)


FIT_SAMPLES = 256  # frames per round the fit is measured on: a steady mean in a second or two of forward passes


@torch.no_grad()
def fit_by_round(policy: VLAPolicy, sampler: ChunkSampler, tasks: tuple[str, ...],
                 samples: int = FIT_SAMPLES) -> dict[int, float]:
    """Per round, the policy's flow loss on `samples` of the frames it was trained on (spread evenly over the
    round's drawable frames), with noise, flow times (uniform) and RTC delays drawn from a fixed seed, so that
    rounds and checkpoints compare. A round whose frames the policy fits several times worse than the
    demonstrations' was trained too briefly for them (docs/dagger.md)."""
    cfg, generator, fits = policy.cfg, torch.Generator().manual_seed(0), {}
    policy.eval()
    for n in sampler.readers:
        drawn = sampler.index[(sampler.index[:, 0] == n) & (sampler.p > 0)]
        if not len(drawn):
            continue
        picked = drawn[np.linspace(0, len(drawn) - 1, min(samples, len(drawn))).astype(int)]
        total = 0.0
        for start in range(0, len(picked), 64):
            b = as_training_batch(sampler.get(picked[start:start + 64], images=cfg.lane == "image"), tasks, cfg)
            size = len(b["instructions"])
            noise = torch.randn(b["actions"].shape, generator=generator)
            t = torch.rand(size, generator=generator) * 0.999 + 0.001
            delay = torch.randint(0, cfg.rtc_max_delay + 1, (size,), generator=generator)
            loss, _ = flow_loss(policy, b["observation"], b["instructions"], b["state"], b["actions"], b["valid"],
                                delay, noise=noise, t=t)
            total += loss.item() * size
        fits[n] = total / len(picked)
    return fits


def reads_instruction(cfg: PolicyConfig, ds: Dataset) -> PolicyConfig:
    """A fresh state-lane policy reads its instruction (one token) where the dataset holds several tasks. One
    task's instruction tells it nothing, and with the token on, one task's DAgger rounds fell below round 0
    where without it they rose (docs/benchmarks.md). The image lane always reads it, through its backbone."""
    if cfg.lane != "state":
        return cfg
    return replace(cfg, instruction_token=len(ds.schema.tasks) > 1)


def train_on_rounds(dataset: Path, rounds: list[int], out: Path, preset: str = "tiny", steps: int = 1000,
                    batch_size: int = 8, lr: float = 3e-4, parent: Path | None = None,
                    weights: dict[int, float] | None = None, failed_weight: float = 1.0, resume: bool = False,
                    draws: int = 1, seed: int = 0, progress: Callable[[int, float], None] | None = None,
                    balance_tasks: bool = False) -> dict:
    """Train (from `parent` if given, else a fresh preset) on `rounds`; write a checkpoint with lineage.
    `weights`, `failed_weight` and `balance_tasks` are the sampler's (ChunkSampler); `seed` draws the initial
    weights, the samples and the flow noise (0 as before it was settable)."""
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
            cfg = reads_instruction(get_preset(preset), ds)
            check_lane(cfg, ds, dataset)  # before its statistics are read from what the dataset may lack
            torch.manual_seed(seed)
            policy = VLAPolicy(cfg)
            policy.set_normalisation(*normalisation(ds, rounds, keypoints=cfg.lane == "state"))
    except PolicyConfigError as e:
        raise UsageError(str(e)) from None
    check_lane(cfg, ds, dataset)
    # Under torchrun each rank draws its own samples (its shard of the stream).
    sampler = ChunkSampler(ds, rounds, cfg.horizon, weights=weights,
                           seed=1000 * seed + int(os.environ.get("RANK", "0")), failed_weight=failed_weight,
                           balance_tasks=balance_tasks)
    lineage = {"dataset": str(dataset), "rounds": {str(n): ds.info(n).hash for n in rounds},
               "parent": str(parent) if parent else None, "preset": cfg.name, "batch_size": batch_size,
               "frames": len(sampler), "weights": weights,
               "failed_weight": failed_weight, "balance_tasks": balance_tasks, "seed": seed, "started": time.time()}
    losses = train(policy, batches(sampler, ds.schema.tasks, batch_size, cfg),
                   TrainConfig(steps=steps, lr=lr, warmup=min(100, steps // 10), checkpoint_every=max(1, steps // 5),
                               draws=draws, seed=seed),
                   out=out, resume=resume, lineage=lineage, progress=progress)
    fit = {}
    if os.environ.get("RANK", "0") == "0":  # under torchrun, the process that wrote the checkpoint
        fit = {str(n): v for n, v in fit_by_round(policy, sampler, ds.schema.tasks).items()}
        write_json(out / "lineage.json", {**read_json(out / "lineage.json", "checkpoint lineage"), "fit": fit})
    return {"checkpoint": str(out), "steps": len(losses), "first_loss": losses[0], "last_loss": losses[-1],
            "frames": len(sampler), "rounds": rounds, "fit": fit}


def untrained_checkpoint(out: Path, preset: str = "tiny") -> Path:
    """A fresh policy with random weights saved as a checkpoint, its actions normalised around the home pose
    (grippers mostly open): the compute of a trained policy without training one (benchmarks, loop tests)."""
    from hgdagger.scene.observation import GRIPPER_INDEX, HOME
    from policy.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = get_preset(preset)
    policy = VLAPolicy(cfg)
    mean = HOME.copy()
    mean[list(GRIPPER_INDEX.values())] = 0.9
    points = 3 * cfg.keypoints
    policy.set_normalisation(mean, np.full(14, 0.05), mean, np.full(14, 0.05), np.zeros(points), np.full(points, 0.1))
    save_checkpoint(policy, out)
    return out
