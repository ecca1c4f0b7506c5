"""The dataset's schema (`dataset.json`): what every frame holds. Checked on every open; a mismatch is an error."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from hgdagger.errors import UsageError

FORMAT = "hgdagger-dataset"
VERSION = 1


@dataclass(frozen=True, kw_only=True)
class Schema:
    """fps: control rate; cameras: names in order (none: a collection that skipped the cameras, which only the
    low-dimensional lane can train on); image_size: (H, W); names: the 14 state/action names; keypoint_names:
    the garment keypoint slots each frame holds the positions of (x, y, z each; slot k is the k-th keypoint of
    the episode's garment; none in datasets recorded before keypoints were; datasets recorded before slots
    name the towel's keypoints)."""

    fps: float
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    keypoint_names: tuple[str, ...] = ()
    tasks: tuple[str, ...] = field(default=(), compare=False)  # instructions, indexed by task_index
    version: int = VERSION

    def __post_init__(self) -> None:
        if self.fps <= 0 or min(self.image_size) <= 0:
            raise UsageError("schema needs fps > 0 and a positive image size.")

    @property
    def features(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Frame arrays: name -> (per-frame shape, dtype)."""
        h, w = self.image_size
        out: dict[str, tuple[tuple[int, ...], str]] = {
            "observation.state": ((len(self.state_names),), "float32"),
            "action": ((len(self.action_names),), "float32"),
            "episode_index": ((), "int32"),
            "frame_index": ((), "int32"),
            "timestamp": ((), "float32"),
        }
        if self.keypoint_names:
            out["observation.keypoints"] = ((3 * len(self.keypoint_names),), "float32")
        for cam in self.cameras:
            out[f"observation.images.{cam}"] = ((h, w, 3), "uint8")
        return out

    def to_json(self) -> dict:
        d = asdict(self)
        return {"format": FORMAT, **d}

    @classmethod
    def from_json(cls, d: dict, where: Path) -> Schema:
        if d.get("format") != FORMAT:
            raise UsageError(f"{where} is not an hgdagger dataset description (format {d.get('format')!r}).")
        if d.get("version") != VERSION:
            raise UsageError(f"{where} has format version {d.get('version')}; this hgdagger reads version "
                             f"{VERSION}. Use a matching hgdagger or export the dataset.")
        try:
            return cls(fps=float(d["fps"]), cameras=tuple(d["cameras"]), image_size=tuple(d["image_size"]),
                       state_names=tuple(d["state_names"]), action_names=tuple(d["action_names"]),
                       keypoint_names=tuple(d.get("keypoint_names", ())), tasks=tuple(d.get("tasks", ())),
                       version=int(d["version"]))
        except (KeyError, TypeError, ValueError) as e:
            raise UsageError(f"{where} is malformed ({e}); restore it from a backup.") from None

    def check_compatible(self, other: Schema, where: Path) -> None:
        """Raise a UsageError naming the first difference between this schema and `other` (tasks may differ)."""
        for name in ("fps", "cameras", "image_size", "state_names", "action_names", "keypoint_names", "version"):
            mine, theirs = getattr(self, name), getattr(other, name)
            if name == "keypoint_names":  # slots, however a dataset names them: only their number must agree
                mine, theirs = len(mine), len(theirs)
            if mine != theirs:
                raise UsageError(f"schema mismatch in {where}: {name} is {mine!r} there but {theirs!r} here; "
                                 "record into a new dataset (--dataset NAME) or use matching settings.")


def read_json(path: Path, what: str) -> dict:
    """Read a JSON file the dataset depends on; missing or corrupt is a UsageError naming the file."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{what} {path} is missing; is this an hgdagger dataset?") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"{what} {path} is corrupt ({e.msg if hasattr(e, 'msg') else e}); restore it from a "
                         "backup.") from None


def write_json(path: Path, data: dict) -> None:
    """Write JSON atomically: a reader sees the old file or the new one, never half of it."""
    import os

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
