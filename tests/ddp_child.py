"""Trains the tiny policy for a few steps on a fixed global batch; under torchrun each rank takes its share.

Usage: [torchrun --nproc-per-node N] ddp_child.py OUT.json
"""

import itertools
import json
import sys
from dataclasses import replace

import torch

from policy import PolicyConfig, VLAPolicy
from policy.train import TrainConfig, distributed, train


def global_batch(n: int = 4) -> dict:
    g = torch.Generator().manual_seed(7)
    return {"observation": torch.randint(0, 256, (n, 3, 32, 48, 3), dtype=torch.uint8, generator=g),
            "instructions": ["fold the towel in half"] * n, "state": torch.randn(n, 14, generator=g),
            "actions": torch.randn(n, 8, 14, generator=g), "valid": torch.ones(n, 8, dtype=torch.bool),
            "noise": torch.randn(n, 8, 14, generator=g), "t": torch.rand(n, generator=g) * 0.9 + 0.05,
            "delay": torch.full((n,), 2)}


def main() -> None:
    rank, world = distributed()
    torch.manual_seed(0)
    policy = VLAPolicy(replace(PolicyConfig(), horizon=8, rtc_max_delay=3))
    full = global_batch()
    share = len(full["actions"]) // world
    mine = {k: v[rank * share:(rank + 1) * share] for k, v in full.items()}
    losses = train(policy, itertools.repeat(mine), TrainConfig(steps=4, lr=1e-3, warmup=1))
    if rank == 0:
        with open(sys.argv[1], "w") as f:
            json.dump(losses, f)
    if world > 1:
        torch.distributed.destroy_process_group()  # gloo's threads must stop before the interpreter does


if __name__ == "__main__":
    main()
