"""The trainer: AdamW, warm-up + cosine, gradient clipping, bf16 autocast on CUDA, gradient accumulation,
an exponential moving average of the weights, periodic checkpoints and resume; DistributedDataParallel when
started under `torchrun`.

A checkpoint's `model.safetensors` holds the averaged weights (what inference and the next round start
from); the raw weights being optimised travel with the optimiser state, so a resumed run continues exactly.

It takes batches as plain dicts of tensors (`observation`: the lane's input, see VLAPolicy; `instructions`
list[str], `state` (B, S), `actions` (B, H, A), `valid` (B, H) bool), so it knows nothing of where data
comes from.
Under torchrun every rank gets its own batches (its shard) and gradients are averaged, so N ranks with
batch B/N each train like one process with batch B.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file

from policy.checkpoint import save_checkpoint
from policy.config import PolicyConfigError
from policy.flow import flow_loss, sample_delay
from policy.model import VLAPolicy


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    steps: int = 1000
    lr: float = 3e-4
    weight_decay: float = 1e-2
    warmup: int = 50
    grad_clip: float = 1.0
    accumulate: int = 1
    checkpoint_every: int = 0  # 0: only at the end
    amp: str = "auto"  # auto: bf16 autocast on CUDA when supported, none on CPU; "bf16" | "off"
    ema: float = 0.999  # weight average decay (0: off); it ramps up as (1 + step) / (10 + step) early on
    draws: int = 1  # flow noise/time draws per example and backbone pass
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.accumulate < 1 or self.draws < 1 or self.lr <= 0:
            raise PolicyConfigError("steps, accumulate and draws must be >= 1 and lr > 0.")
        if self.amp not in ("auto", "bf16", "off"):
            raise PolicyConfigError(f"amp must be auto, bf16 or off, not {self.amp!r}.")
        if not 0.0 <= self.ema < 1.0:
            raise PolicyConfigError(f"ema must be in [0, 1), not {self.ema}.")

    def lr_at(self, step: int) -> float:
        """Linear warm-up, then cosine decay to 10% of the peak."""
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        progress = (step - self.warmup) / max(1, self.steps - self.warmup)
        return self.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def distributed() -> tuple[int, int]:
    """(rank, world size); initialises the process group when started by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _float_state(policy: VLAPolicy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items() if v.dtype.is_floating_point}


def _save_state(path: Path, opt: torch.optim.Optimizer, step: int, losses: list[float],
                weights: dict[str, torch.Tensor]) -> None:
    tensors = {f"weights.{k}": v.contiguous().cpu() for k, v in weights.items()}
    meta = {"step": step, "losses": losses, "param_groups": [], "state": {}}
    sd = opt.state_dict()
    meta["param_groups"] = sd["param_groups"]
    for idx, state in sd["state"].items():
        meta["state"][str(idx)] = {}
        for key, value in state.items():
            if torch.is_tensor(value):
                tensors[f"{idx}.{key}"] = value.detach().contiguous().cpu()
            else:
                meta["state"][str(idx)][key] = value
    save_file(tensors, str(path / "optimizer.safetensors"))
    (path / "train_state.json").write_text(json.dumps(meta))


def _load_state(path: Path, opt: torch.optim.Optimizer) -> tuple[int, list[float], dict[str, torch.Tensor]]:
    """Step, losses and the raw weights of a checkpoint's run; the optimiser state is loaded into `opt`."""
    meta = json.loads((path / "train_state.json").read_text())
    tensors = load_file(str(path / "optimizer.safetensors"))
    state: dict = {int(i): dict(v) for i, v in meta["state"].items()}
    weights = {}
    for name, value in tensors.items():
        idx, key = name.split(".", 1)
        if idx == "weights":
            weights[key] = value
            continue
        state.setdefault(int(idx), {})[key] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return int(meta["step"]), list(meta["losses"]), weights


def train(policy: VLAPolicy, batches: Iterator[dict], cfg: TrainConfig, out: Path | None = None,
          resume: bool = False, lineage: dict | None = None,
          progress: Callable[[int, float], None] | None = None) -> list[float]:
    """Train for cfg.steps optimiser steps; returns the loss per step. Checkpoints go to `out` (rank 0)."""
    rank, world = distributed()
    device = next(policy.parameters()).device
    torch.manual_seed(cfg.seed + rank)
    # Unused: the last backbone layer's MLP and norm (the expert reads only K/V) and, when pruned, the K/V
    # of layers no expert layer is aligned to.
    model = torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=True) if world > 1 else policy
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, losses = 0, []
    average = _float_state(policy)  # the checkpoint's weights: when resuming, the average so far
    if resume and out is not None and (out / "train_state.json").exists():
        step, losses, raw = _load_state(out, opt)
        policy.load_state_dict(raw, strict=False)
    use_bf16 = cfg.amp == "bf16" or (cfg.amp == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())
    policy.train()
    start = time.time()
    while step < cfg.steps:
        for group in opt.param_groups:
            group["lr"] = cfg.lr_at(step)
        total = 0.0
        for _ in range(cfg.accumulate):
            batch = next(batches)
            delay = batch.get("delay")  # a batch may fix its delays, noise and times (reproducible tests)
            if delay is None:
                delay = sample_delay(batch["actions"].shape[0], policy.cfg.rtc_max_delay, device=device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
                loss, _ = flow_loss(policy, batch["observation"].to(device), batch["instructions"],
                                    batch["state"].to(device), batch["actions"].to(device),
                                    batch["valid"].to(device), delay.to(device), noise=batch.get("noise"),
                                    t=batch.get("t"), net=model, draws=cfg.draws)
            (loss / cfg.accumulate).backward()
            total += loss.item() / cfg.accumulate
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        _update_average(average, policy, min(cfg.ema, (1 + step) / (10 + step)))
        if world > 1:
            t = torch.tensor([total], device=device)
            dist.all_reduce(t)
            total = t.item() / world
        losses.append(total)
        step += 1
        if progress is not None and rank == 0:
            progress(step, total)
        if out is not None and rank == 0 and cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
            _checkpoint(policy, average, opt, out, step, losses, lineage, cfg, time.time() - start)
    if out is not None and rank == 0:
        _checkpoint(policy, average, opt, out, step, losses, lineage, cfg, time.time() - start)
    policy.load_state_dict(average, strict=False)  # the caller gets what the checkpoint holds
    return losses


@torch.no_grad()
def _update_average(average: dict[str, torch.Tensor], policy: VLAPolicy, decay: float) -> None:
    for k, v in policy.state_dict().items():
        if k in average:
            average[k].lerp_(v.detach(), 1.0 - decay)


def _checkpoint(policy: VLAPolicy, average: dict[str, torch.Tensor], opt, out: Path, step: int,
                losses: list[float], lineage: dict | None, cfg: TrainConfig, seconds: float) -> None:
    """Write the checkpoint beside `out` and swap it in, so a crash never leaves half a checkpoint."""
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    info = {**(lineage or {}), "steps": step, "loss_curve": losses, "train": asdict(cfg), "train_seconds": seconds}
    save_checkpoint(policy, tmp, info, weights=average)
    _save_state(tmp, opt, step, losses, _float_state(policy))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
