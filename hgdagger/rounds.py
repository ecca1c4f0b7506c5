"""Where rounds and their checkpoints live: the round to collect into, and the newest trained policy.

Checkpoints of dataset D are `checkpoints/<D's folder name>/round_NNN/` (relative to the working
directory), one per aggregated round.
"""

from __future__ import annotations

from pathlib import Path

from hgdagger.store import Dataset


def checkpoint_root(dataset: Path) -> Path:
    return Path("checkpoints") / Path(dataset).name


def round_checkpoint(dataset: Path, n: int) -> Path:
    return checkpoint_root(dataset) / f"round_{n:03d}"


def latest_checkpoint(dataset: Path) -> Path | None:
    """The checkpoint of the highest aggregated round of `dataset`, or None."""
    rounds = checkpoint_root(dataset).glob("round_[0-9][0-9][0-9]")
    found = sorted(p for p in rounds if (p / "model.safetensors").exists())
    return found[-1] if found else None


def collection_round(dataset: Dataset) -> int:
    """The round an operator session adds to: the newest open round after the demonstrations, else the next."""
    rounds = dataset.rounds()
    if rounds and rounds[-1] >= 1 and dataset.info(rounds[-1]).status == "open":
        return rounds[-1]
    return max([0, *rounds]) + 1
