"""Where rounds and their checkpoints live: the round to collect into and its seeds, and the newest trained policy.

Checkpoints of dataset D are `checkpoints/<D's folder name>/round_NNN/` (relative to the working
directory), one per aggregated round.
"""

from __future__ import annotations

import time
from pathlib import Path

from hgdagger.errors import UsageError
from hgdagger.store import Dataset
from hgdagger.store.schema import read_json, write_json


def checkpoint_root(dataset: Path) -> Path:
    return Path("checkpoints") / Path(dataset).name


def round_checkpoint(dataset: Path, n: int) -> Path:
    return checkpoint_root(dataset) / f"round_{n:03d}"


def report_root(dataset: Path) -> Path:
    """Where `hgdagger report` and `experiment` write a dataset's plots, page and logs by default."""
    return Path("reports") / Path(dataset).name


def baseline_dataset(dataset: Path) -> Path:
    """The behaviour-cloning baseline of a DAgger chain (`hgdagger experiment`): `<D>-bc` beside D, one round."""
    return Path(dataset).with_name(f"{Path(dataset).name}-bc")


def interrupted(checkpoint: Path) -> bool:
    """Whether `checkpoint` is the last periodic checkpoint of a training run that did not finish."""
    lineage = checkpoint / "lineage.json"
    if not (checkpoint / "model.safetensors").exists() or not lineage.exists():
        return False
    info = read_json(lineage, "checkpoint lineage")
    return int(info.get("steps", 0)) < int(info.get("train", {}).get("steps", 0))


def finished(checkpoint: Path) -> bool:
    """Whether `checkpoint` holds a model whose training ran to its end."""
    return (checkpoint / "model.safetensors").exists() and not interrupted(checkpoint)


def latest_checkpoint(dataset: Path) -> Path | None:
    """The checkpoint of the highest aggregated round of `dataset` whose training finished, or None."""
    found = sorted(p for p in checkpoint_root(dataset).glob("round_[0-9][0-9][0-9]") if finished(p))
    return found[-1] if found else None


def collection_round(dataset: Dataset) -> int:
    """The round an operator session adds to: the newest open round after the demonstrations, else the next."""
    rounds = dataset.rounds()
    if rounds and rounds[-1] >= 1 and dataset.info(rounds[-1]).status == "open":
        return rounds[-1]
    return max([0, *rounds]) + 1


def collection_seed(round_number: int) -> int:
    """The first seed of a round's collection: rounds lie 10,000 seeds apart, clear of the demonstrations (from 0)
    and of the held-out evaluation seeds (5000-9999)."""
    return 10_000 * round_number


def next_seed(path: Path, round_number: int) -> int:
    """The seed of round n's next episode: from collection_seed(n), after those of the episodes it holds."""
    held = 0
    if (path / "dataset.json").exists():
        dataset = Dataset.open(path)
        held = dataset.info(round_number).episodes if round_number in dataset.rounds() else 0
    return collection_seed(round_number) + held


def training_seeds(checkpoint: Path) -> set[int]:
    """The seeds of the episodes `checkpoint` and its parents trained on: those of the rounds their lineage
    names, where the dataset (its path as the lineage gives it) still holds them with the same hash."""
    seeds: set[int] = set()
    while checkpoint is not None and (checkpoint / "lineage.json").exists():
        lineage = read_json(checkpoint / "lineage.json", "checkpoint lineage")
        path = Path(lineage.get("dataset", ""))
        if (path / "dataset.json").exists():
            ds = Dataset.open(path)
            for n, digest in lineage.get("rounds", {}).items():
                if int(n) in ds.rounds() and ds.info(int(n)).hash == digest:
                    seeds.update(ds.episode_table(int(n))["seed"].tolist())
        checkpoint = Path(lineage["parent"]) if lineage.get("parent") else None
    return seeds


EVALUATIONS = "evaluations.json"


def save_evaluation(checkpoint: Path, result: dict) -> None:
    """Keep an `eval` result in the checkpoint's folder, newest last, with its per-episode list (seed, success,
    progress, ...) so that two checkpoints evaluated on the same seeds can be compared episode by episode."""
    path = checkpoint / EVALUATIONS
    kept = read_json(path, "evaluation log") if path.exists() else []
    write_json(path, [*kept, {**result, "evaluated": time.time()}])


def plain_evaluations(checkpoint: Path, *, held_out: bool = False) -> list[dict]:
    """A checkpoint's kept evaluations without crumple or perturbation, newest last; with `held_out`, only
    those on none of the seeds it trained on (a record older than that count is taken as held out)."""
    path = checkpoint / EVALUATIONS
    kept = read_json(path, "evaluation log") if path.exists() else []
    return [e for e in kept if not e["crumple"] and not e["perturb"] and not (held_out and e.get("seeds_in_training"))]


def load_evaluation(checkpoint: Path, *, held_out: bool = False, **match) -> dict | None:
    """The newest plain evaluation of a checkpoint whose fields equal `match` (e.g. seed=5000, episodes=20),
    or None."""
    found = [e for e in plain_evaluations(checkpoint, held_out=held_out)
             if all(e.get(k) == v for k, v in match.items())]
    return found[-1] if found else None


def check_rounds(ds: Dataset, path: Path, n: int) -> None:
    """Refuse (UsageError) a missing round 0..n, an empty round n, or a sealed round whose content changed."""
    rounds = ds.rounds()
    missing = [k for k in range(n + 1) if k not in rounds]
    if missing:
        first = missing[0]
        how = "record demonstrations with `hgdagger demos`" if first == 0 else \
            f"collect it with `hgdagger collect --round {first}` or `hgdagger serve --round {first}`"
        raise UsageError(f"round {first} of {path} does not exist (rounds: "
                         f"{', '.join(map(str, rounds)) or 'none'}); {how}.")
    if ds.info(n).frames == 0:
        raise UsageError(f"round {n} of {path} holds no frames (no takeovers were recorded); collect more "
                         "episodes into it before aggregating.")
    for k in range(n + 1):
        info = ds.info(k)
        if info.status != "sealed":
            continue
        try:
            same = ds.content_hash(k) == info.hash
        except Exception as e:  # noqa: BLE001 - a chunk that no longer decodes
            raise UsageError(f"round {k} of {path} changed after it was sealed and no longer reads ({e}); "
                             "restore it from a copy; `hgdagger dataset verify` says more.") from None
        if not same:
            raise UsageError(f"round {k} of {path} changed after it was sealed (content hash mismatch: "
                             f"{info.hash[:12]} recorded); restore it from a copy; `hgdagger dataset verify` says "
                             "more.")


def seal_through(ds: Dataset, n: int) -> list[int]:
    """Seal every open round 0..n (a round trained on must not change); returns those sealed now."""
    sealed = [k for k in range(n + 1) if ds.info(k).status == "open"]
    for k in sealed:
        ds.seal(k)
    return sealed


FRESH_LR = 3e-4  # peak learning rate of a policy trained from scratch
CONTINUE_LR = 1e-4  # of a round that continues from the last one: fine-tuning a converged policy


def aggregate(path: Path, n: int, preset: str = "tiny", steps: int = 1000, batch_size: int = 8,
              lr: float | None = None, from_scratch: bool = False, intervention_weight: float = 1.0,
              failed_weight: float = 1.0, overwrite: bool = False, draws: int = 1, seed: int = 0,
              progress=None, balance_tasks: bool = False) -> dict:
    """Seal round `n` (and any open round before it), train on rounds 0..n (D <- D ∪ D_int) from the round n-1
    checkpoint (or a fresh `preset` with `from_scratch`, or for round 0), into `round_checkpoint(path, n)`.
    `lr` defaults to CONTINUE_LR when continuing and FRESH_LR otherwise.

    `intervention_weight` scales how often each intervention frame (rounds >= 1) is drawn relative to a
    demonstration frame (intervention-weighted regression, as in Sirius/IWR); 1 is plain aggregation.
    `failed_weight` scales how often the frames of episodes that did not fold in the end are drawn, in every
    round (0 leaves out an operator's takeovers that did not rescue the episode); 1 is plain aggregation.
    `balance_tasks` draws every task's frames as often as any other's (ChunkSampler).
    A run of round n that was cut short (its folder holds a periodic checkpoint) is resumed, not refused.
    """
    if intervention_weight <= 0:
        raise UsageError(f"--intervention-weight must be positive, not {intervention_weight}.")
    if failed_weight < 0:
        raise UsageError(f"--failed-weight must be 0 or more, not {failed_weight}.")
    ds = Dataset.open(path)
    check_rounds(ds, path, n)
    parent = None if n == 0 or from_scratch else round_checkpoint(path, n - 1)
    if parent is not None and not (parent / "model.safetensors").exists():
        raise UsageError(f"no checkpoint of round {n - 1} at {parent} to continue from; run `hgdagger aggregate "
                         f"--round {n - 1}` first, or pass --from-scratch.")
    if parent is not None and interrupted(parent):
        raise UsageError(f"the training of round {n - 1} at {parent} was cut short; run `hgdagger aggregate "
                         f"--round {n - 1}` again to finish it first.")
    out = round_checkpoint(path, n)
    resume = interrupted(out) and not overwrite  # a run cut short (a crash, a kill) continues where it stopped
    if (out / "model.safetensors").exists() and not (overwrite or resume):
        raise UsageError(f"{out} already holds a checkpoint of round {n}; pass --overwrite to train it again.")
    from hgdagger.training import train_on_rounds  # torch (seconds) only once the rounds are checked

    sealed = seal_through(ds, n)
    lr = lr if lr is not None else (FRESH_LR if parent is None else CONTINUE_LR)
    weights = {k: 1.0 if k == 0 else intervention_weight for k in range(n + 1)}
    result = train_on_rounds(path, list(range(n + 1)), out, preset=preset, steps=steps, batch_size=batch_size,
                             lr=lr, parent=parent, weights=weights, failed_weight=failed_weight, draws=draws,
                             resume=resume, seed=seed, progress=progress, balance_tasks=balance_tasks)
    return {**result, "round": n, "sealed": sealed, "parent": str(parent) if parent else None, "resumed": resume,
            "hashes": {str(k): ds.info(k).hash for k in range(n + 1)}}
