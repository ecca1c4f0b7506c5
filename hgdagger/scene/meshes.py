"""Decimated copies of the ViperX visual meshes, made once and cached on disk.

Rendering cost is dominated by the arms' visual meshes (about 30k faces); decimated copies make three
camera views several times cheaper. Only the visual geoms use them; collision keeps the shipped meshes.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

MIN_FACES = 150  # below this a link loses its recognisable shape
MIN_PART_AREA = 0.02  # parts (screws, nuts) with less than this share of the surface are dropped


def cache_dir() -> Path:
    """Where built scene assets live: $HGDAGGER_CACHE, else $XDG_CACHE_HOME/hgdagger, else ~/.cache/hgdagger."""
    if root := os.environ.get("HGDAGGER_CACHE"):
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "hgdagger"


def decimated(source: Path, keep: float) -> Path:
    """Path of an STL holding `source` decimated to about `keep` of its faces (built on first use).

    The file name carries a hash of the source bytes and `keep`, so a changed asset or ratio never reuses a
    stale copy; it is written to a temporary name and renamed, so concurrent builders cannot see half a file.
    """
    import fast_simplification
    import trimesh

    data = source.read_bytes()
    digest = hashlib.sha256(data + f"{keep:.4f}".encode()).hexdigest()[:12]
    out = cache_dir() / "meshes" / f"{source.stem}-{digest}.stl"
    if out.exists():
        return out
    mesh = trimesh.load(source, file_type="stl", force="mesh")
    parts = mesh.split(only_watertight=False)
    total = sum(p.area for p in parts)
    target = max(MIN_FACES, int(len(mesh.faces) * keep))
    light = []
    for part in parts:
        # Screw heads and nuts are dense, barely visible at camera resolution and resist decimation.
        if part.area < MIN_PART_AREA * total:
            continue
        goal = max(12, int(target * part.area / total))
        if goal < len(part.faces):
            points, tris = fast_simplification.simplify(
                np.asarray(part.vertices, dtype=np.float32), np.asarray(part.faces), 1.0 - goal / len(part.faces)
            )
            part = trimesh.Trimesh(points, tris, process=False)
        if len(part.faces) > 3 * goal:  # open or non-manifold pieces barely decimate: their hull looks alike
            part = part.convex_hull
        light.append(part)
    mesh = trimesh.util.concatenate(light)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    mesh.export(tmp, file_type="stl")
    os.replace(tmp, out)
    return out
