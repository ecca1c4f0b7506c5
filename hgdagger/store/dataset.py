"""A versioned dataset of gated segments: rounds that are open or sealed, a schema, a manifest.

```
datasets/<name>/
  dataset.json        Schema: format version, fps, cameras, image size, state/action names, tasks
  manifest.json       per round: status open|sealed, counts, content hash (sealed), collecting policy
  rounds/round_000/   round 0 = demonstrations; rounds >= 1 hold intervention segments (see rounds.py)
```

Sealing records the round's content hash (sha256 over its committed arrays, decompressed, in a fixed order);
a sealed round refuses writes and `verify` recomputes the hash. The schema is checked on every open.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.store.rounds import EPISODE_FIELDS, RoundReader, RoundWriter, create_round, read_commit
from hgdagger.store.schema import Schema, read_json, write_json

HASH_BLOCK = 256  # frames per read while hashing


def round_name(n: int) -> str:
    return f"round_{n:03d}"


def _content_hash(r: RoundReader) -> str:
    """sha256 of a round's committed content (decompressed arrays in a fixed order, with their shapes)."""
    h = hashlib.sha256()
    for name in sorted(r.data):
        h.update(name.encode())
        for start in range(0, r.frames, HASH_BLOCK):
            block = r.read(name, start, start + HASH_BLOCK)
            h.update(np.ascontiguousarray(block).tobytes())
    h.update(r.segment_ends().tobytes())
    h.update(r.segments().tobytes())
    for name, values in r.episodes().items():
        h.update(name.encode())
        h.update(np.ascontiguousarray(values).tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class RoundInfo:
    number: int
    status: str
    frames: int
    segments: int
    episodes: int
    policy: str
    hash: str | None


class Dataset:
    """Open with `Dataset.open(path)` or make with `Dataset.create(path, schema)`; never both in one call."""

    def __init__(self, path: Path, schema: Schema, manifest: dict) -> None:
        self.path, self.schema, self.manifest = path, schema, manifest

    # -- construction --------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: Path | str, schema: Schema) -> Dataset:
        path = Path(path)
        if (path / "dataset.json").exists():
            raise UsageError(f"a dataset already exists at {path}; open it, or pick another --dataset.")
        (path / "rounds").mkdir(parents=True, exist_ok=True)
        write_json(path / "dataset.json", schema.to_json())
        manifest: dict = {"rounds": {}}
        write_json(path / "manifest.json", manifest)
        return cls(path, schema, manifest)

    @classmethod
    def open(cls, path: Path | str, expect: Schema | None = None) -> Dataset:
        """Open an existing dataset; with `expect`, refuse one whose schema differs."""
        path = Path(path)
        if not path.is_dir():
            raise UsageError(f"no dataset at {path}; create one with `hgdagger demos --dataset {path}`.")
        schema = Schema.from_json(read_json(path / "dataset.json", "dataset description"), path / "dataset.json")
        if expect is not None:
            schema.check_compatible(expect, path)
        manifest = read_json(path / "manifest.json", "manifest")
        if not isinstance(manifest.get("rounds"), dict):
            raise UsageError(f"manifest {path / 'manifest.json'} is malformed; restore it from a backup.")
        return cls(path, schema, manifest)

    @classmethod
    def open_or_create(cls, path: Path | str, schema: Schema) -> Dataset:
        path = Path(path)
        return cls.open(path, expect=schema) if (path / "dataset.json").exists() else cls.create(path, schema)

    # -- rounds --------------------------------------------------------------------------------------------
    def rounds(self) -> list[int]:
        return sorted(int(k) for k in self.manifest["rounds"])

    def round_path(self, n: int) -> Path:
        return self.path / "rounds" / round_name(n)

    def _entry(self, n: int) -> dict:
        entry = self.manifest["rounds"].get(str(n))
        if entry is None:
            have = ", ".join(map(str, self.rounds())) or "none yet"
            raise UsageError(f"round {n} does not exist in {self.path} (rounds: {have}).")
        return entry

    def add_task(self, instruction: str) -> int:
        """Index of `instruction` in the schema's task list, adding it if new."""
        if instruction in self.schema.tasks:
            return self.schema.tasks.index(instruction)
        from dataclasses import replace

        self.schema = replace(self.schema, tasks=(*self.schema.tasks, instruction))
        write_json(self.path / "dataset.json", self.schema.to_json())
        return len(self.schema.tasks) - 1

    def writer(self, n: int, policy: str) -> RoundWriter:
        """A writer for round `n`, creating it if new; a sealed round refuses."""
        entry = self.manifest["rounds"].get(str(n))
        if entry is not None and entry["status"] == "sealed":
            raise UsageError(f"round {n} of {self.path} is sealed and cannot take more data; collect into "
                             f"round {max(self.rounds()) + 1}.")
        path = self.round_path(n)
        if entry is None:
            if path.exists():
                raise UsageError(f"{path} exists but the manifest does not list it; move it away first.")
            create_round(path, self.schema)
            self.manifest["rounds"][str(n)] = {"status": "open", "policy": policy, "created": time.time()}
            write_json(self.path / "manifest.json", self.manifest)
        return RoundWriter(path, self.schema)

    def reader(self, n: int) -> RoundReader:
        self._entry(n)
        return RoundReader(self.round_path(n), self.schema)

    def info(self, n: int) -> RoundInfo:
        entry = self._entry(n)
        c = read_commit(self.round_path(n))
        return RoundInfo(n, entry["status"], c.frames, c.segments, c.episodes, entry.get("policy", ""),
                         entry.get("hash"))

    def content_hash(self, n: int) -> str:
        return _content_hash(self.reader(n))

    def seal(self, n: int) -> str:
        """Seal round n (idempotent): record its hash and counts; afterwards it refuses writes."""
        entry = self._entry(n)
        if entry["status"] == "sealed":
            return entry["hash"]
        writer = RoundWriter(self.round_path(n), self.schema)  # takes the lock: no writer may be active
        try:
            c = writer.commit_state
            digest = self.content_hash(n)
            entry.update(status="sealed", hash=digest, frames=c.frames, segments=c.segments, episodes=c.episodes,
                         sealed=time.time())
            write_json(self.path / "manifest.json", self.manifest)
        finally:
            writer.close()
        return digest

    def copy_round(self, source: Dataset, n: int) -> None:
        """Copy `source`'s sealed round n in as this dataset's round n, open to take more data.

        The copy is checked against the source's recorded hash, so neither a corrupt source nor a bad copy
        carries over; a copy cut short leaves only a staging folder that the next try replaces.
        """
        entry = source._entry(n)
        if entry["status"] != "sealed":
            raise UsageError(f"round {n} of {source.path} is still open; seal it before copying it.")
        if str(n) in self.manifest["rounds"]:
            raise UsageError(f"round {n} already exists in {self.path}; copy into a new dataset.")
        source.schema.check_compatible(self.schema, source.path)
        if source.schema.tasks != self.schema.tasks[:len(source.schema.tasks)]:
            raise UsageError(f"{self.path} numbers its tasks differently from {source.path}; copy into a new "
                             "dataset.")
        if self.round_path(n).exists():
            raise UsageError(f"{self.round_path(n)} exists but the manifest does not list it; move it away first.")
        staging = self.round_path(n).with_name(f"{round_name(n)}.copying")
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(source.round_path(n), staging, ignore=shutil.ignore_patterns(".lock"))
        try:
            intact = _content_hash(RoundReader(staging, self.schema)) == entry["hash"]
        except Exception:  # noqa: BLE001 - a chunk that no longer decodes
            intact = False
        if not intact:
            shutil.rmtree(staging)
            raise UsageError(f"round {n} of {source.path} no longer matches its recorded hash; run `hgdagger "
                             f"dataset verify {source.path}`.")
        staging.rename(self.round_path(n))
        self.manifest["rounds"][str(n)] = {"status": "open", "policy": entry.get("policy", ""),
                                           "created": time.time(), "copied_from": str(source.path)}
        write_json(self.path / "manifest.json", self.manifest)

    def episode_table(self, n: int) -> dict[str, np.ndarray]:
        """Round n's episode log (EPISODE_FIELDS), with `handed_back`: per episode, how many of the operator's
        segments ended before the episode did (control given back to the policy, not kept to the end)."""
        reader = self.reader(n)
        table, segments = reader.episodes(), reader.segments()
        steps = np.asarray(table["steps"])
        segments = segments[segments[:, 0] < len(steps)]  # an episode cut short has segments but no row yet
        episode = segments[:, 0]
        released = episode[segments[:, 1] + segments[:, 2] < steps[episode]]
        table["handed_back"] = np.bincount(released, minlength=len(steps))
        return table


__all__ = ["Dataset", "RoundInfo", "EPISODE_FIELDS", "round_name"]
