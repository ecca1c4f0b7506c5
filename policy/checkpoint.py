"""Checkpoints: `config.json` (preset, dims, normalisation stats), `model.safetensors`, `lineage.json`."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from policy.config import BackboneConfig, PolicyConfig
from policy.model import VLAPolicy


def config_from_json(d: dict) -> PolicyConfig:
    d = dict(d)
    b = dict(d.pop("backbone"))
    b["image_size"] = tuple(b["image_size"])
    d["cameras"] = tuple(d["cameras"])
    return PolicyConfig(backbone=BackboneConfig(**b), **d)


def save_checkpoint(policy: VLAPolicy, path: Path, lineage: dict | None = None,
                    weights: dict[str, torch.Tensor] | None = None) -> None:
    """`weights` (e.g. the trainer's average) replace the policy's own floating-point tensors."""
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in {**policy.state_dict(), **(weights or {})}.items()}
    save_file(state, str(path / "model.safetensors"))
    stats = {k: getattr(policy, k).tolist() for k in ("state_mean", "state_std", "action_mean", "action_std")}
    (path / "config.json").write_text(json.dumps({"policy": asdict(policy.cfg), "normalisation": stats}, indent=2))
    if lineage is not None:
        (path / "lineage.json").write_text(json.dumps(lineage, indent=2))


def read_config(path: Path) -> PolicyConfig:
    """The policy config a checkpoint folder was saved with (no weights loaded)."""
    return config_from_json(json.loads((path / "config.json").read_text())["policy"])


def load_checkpoint(path: Path, device: str = "cpu") -> VLAPolicy:
    policy = VLAPolicy(read_config(path))
    policy.load_state_dict(load_file(str(path / "model.safetensors"), device=device))
    return policy.to(device).eval()
