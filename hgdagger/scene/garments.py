"""Garments and folding tasks as data.

A garment is cut from a lattice of cloth vertices: blocks of cells cut away give a shirt's sleeves or the gap
between a pair of pants' legs, and a taper narrows one end (a skirt's waist). Named keypoints (lattice
vertices) replace corners, so a move lays any keypoint onto any other. A task is a garment, an instruction
and fold stages; each stage is one or two moves done at the same time, one per arm. Adding a garment or a
task is adding an entry to `GARMENTS` or `TASKS`; the scene, the expert and the success metric read only
these fields.

Lattice indices are (i, j) with i along +x (from the left arm towards the right arm) and j along +y (away
from the front edge, towards the "back" of the table). Vertices are numbered i-major over the kept ones,
which for an uncut lattice is MuJoCo's grid flexcomp numbering (i * ny + j).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hgdagger.errors import UsageError, unknown_name

Cell = tuple[int, int, int, int]  # a block of cells (i0, j0, i1, j1), half-open: i0 <= i < i1, j0 <= j < j1


@dataclass(frozen=True, kw_only=True)
class Garment:
    """A cloth piece cut from a lattice of `count` vertices spanning `size` metres (x, y) when flat."""

    name: str
    size: tuple[float, float]
    count: tuple[int, int]
    cut: tuple[Cell, ...] = ()  # blocks of cells cut away
    taper: float = 1.0  # the piece's y-extent at i = 0 as a share of its extent at the last i
    points: tuple[tuple[str, tuple[int, int]], ...] = ()  # named keypoints; () = corners, edge midpoints, centre
    # Where the piece's middle lies from the table's cloth centre (m, x y): a fold that carries a keypoint
    # across the whole piece must end where the carrying arm still reaches with its gripper pointing down.
    place: tuple[float, float] = (0.0, 0.0)
    # The two keypoints of the back edge (the left arm's, the right arm's) that the garment is hung from to
    # spread it (hgdagger/experts/spreading.py).
    hang: tuple[str, str] = ("back_left", "back_right")
    mass: float = 0.12  # kg, whole piece
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.85, 0.35, 0.25, 1.0)
    cells: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)
    lattice: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)  # kept vertices, numbered
    _ids: dict[tuple[int, int], int] = field(init=False, repr=False, compare=False)
    _keypoint_ids: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        nx, ny = self.count
        if min(self.count) < 3:
            raise UsageError(f"garment {self.name!r}: count {self.count} needs at least 3 vertices a side.")
        if min(self.size) <= 0 or self.mass <= 0 or not 0 < self.taper <= 1:
            raise UsageError(f"garment {self.name!r}: size and mass must be positive and taper in (0, 1].")
        cells = tuple((i, j) for i in range(nx - 1) for j in range(ny - 1)
                      if not any(i0 <= i < i1 and j0 <= j < j1 for i0, j0, i1, j1 in self.cut))
        used = {(i + di, j + dj) for i, j in cells for di in (0, 1) for dj in (0, 1)}
        lattice = tuple(sorted(used))
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "lattice", lattice)
        object.__setattr__(self, "_ids", {ij: k for k, ij in enumerate(lattice)})
        for name, ij in self.keypoints().items():
            if tuple(ij) not in self._ids:
                raise UsageError(f"garment {self.name!r}: keypoint {name!r} at {ij} is not on the cloth.")
        object.__setattr__(self, "_keypoint_ids", {n: self._ids[tuple(ij)] for n, ij in self.keypoints().items()})
        for name in self.hang:
            self.keypoint(name)

    @property
    def full(self) -> bool:
        """Whether the garment is the whole lattice, untapered (MuJoCo's grid flexcomp builds it)."""
        return not self.cut and self.taper == 1.0

    def keypoints(self) -> dict[str, tuple[int, int]]:
        """Named lattice vertices, in a fixed order: what the moves name and the low-dimensional policy sees.

        Without `points`: the four corners, the four edge midpoints and the centre."""
        if self.points:
            return dict(self.points)
        nx, ny = self.count
        mx, my = (nx - 1) // 2, (ny - 1) // 2
        return {"front_left": (0, 0), "front_right": (nx - 1, 0), "back_left": (0, ny - 1),
                "back_right": (nx - 1, ny - 1), "front_mid": (mx, 0), "back_mid": (mx, ny - 1),
                "left_mid": (0, my), "right_mid": (nx - 1, my), "centre": (mx, my)}

    def keypoint(self, name: str) -> int:
        """Vertex id of the named keypoint."""
        if name not in self._keypoint_ids:
            raise unknown_name(f"keypoint of the {self.name}", name, self._keypoint_ids)
        return self._keypoint_ids[name]

    def vertex(self, ij: tuple[int, int]) -> int:
        """Vertex id of lattice index (i, j)."""
        if tuple(ij) not in self._ids:
            raise UsageError(f"garment {self.name!r}: lattice vertex {ij} is cut away.")
        return self._ids[tuple(ij)]

    def layout(self) -> np.ndarray:
        """(N, 2) rest positions (m) of the vertices, centred on the lattice's middle."""
        nx, ny = self.count
        ij = np.array(self.lattice, dtype=float)
        x = (ij[:, 0] / (nx - 1) - 0.5) * self.size[0]
        width = self.taper + (1.0 - self.taper) * ij[:, 0] / (nx - 1)
        y = (ij[:, 1] / (ny - 1) - 0.5) * self.size[1] * width
        return np.stack([x, y], axis=1)

    def triangles(self) -> np.ndarray:
        """(F, 3) vertex ids, two triangles per kept cell, wound and split as MuJoCo's grid flexcomp does."""
        ids = self._ids
        tris = []
        for i, j in self.cells:
            a, b, c, d = ids[(i, j)], ids[(i + 1, j)], ids[(i + 1, j + 1)], ids[(i, j + 1)]
            tris += [(a, b, c), (a, c, d)]
        return np.array(tris, dtype=int)


@dataclass(frozen=True, kw_only=True)
class Move:
    """One arm carries keypoint `grasp` and lays it onto where keypoint `onto` lies."""

    arm: str  # "left" | "right"
    grasp: str  # keypoint name
    onto: str  # keypoint name


@dataclass(frozen=True, kw_only=True)
class Task:
    """A folding task: the garment, the instruction given to the policy and the fold stages, in order."""

    name: str
    garment: Garment
    instruction: str
    stages: tuple[tuple[Move, ...], ...]
    time_limit: float = 20.0  # s of simulated time; a failed episode counts as this long
    tolerance: float = 0.03  # m; how close a laid keypoint must be to its target
    drift: float = 0.03  # m; how far the last stage's targets may move from their flat places
    width_kept: float = 0.85  # the last stage's targets must keep this share of their spacing
    shape_iou: float = 0.8  # the folded piece's top-down area against the ideal folded shape
    moves: tuple[Move, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "moves", tuple(m for stage in self.stages for m in stage))
        if not self.stages or any(not 1 <= len(stage) <= 2 for stage in self.stages):
            raise UsageError(f"task {self.name!r}: every stage needs one or two moves.")
        for stage in self.stages:
            if len({m.arm for m in stage}) != len(stage):
                raise UsageError(f"task {self.name!r}: a stage gives each arm at most one move.")
        for move in self.moves:
            if move.arm not in ("left", "right"):
                raise UsageError(f"task {self.name!r}: arm must be 'left' or 'right', not {move.arm!r}.")
            self.garment.keypoint(move.grasp), self.garment.keypoint(move.onto)
        if self.time_limit <= 0:
            raise UsageError(f"task {self.name!r}: time_limit must be positive.")


TOWEL = Garment(name="towel", size=(0.30, 0.26), count=(8, 8))

# A short-sleeved shirt, hem at the front: a body of 8 x 6 cells, a 2 x 3-cell sleeve at each shoulder. The
# body is wide enough that the folded sleeves' tips lie 4 cells apart: 2 apart (a body 6 cells wide), the
# grippers laying them collided. An even number of cells from hem to shoulder puts the hem fold's crease on a
# row of vertices: across an odd number it falls between two rows, where one edge must stand upright
# (docs/scene.md).
SHIRT = Garment(
    name="shirt", size=(0.42, 0.245), count=(13, 7), cut=((0, 0, 2, 3), (10, 0, 12, 3)), rgba=(0.25, 0.45, 0.8, 1),
    points=(("left_hem", (2, 0)), ("right_hem", (10, 0)), ("left_shoulder", (2, 6)), ("right_shoulder", (10, 6)),
            ("left_sleeve", (0, 6)), ("right_sleeve", (12, 6)), ("left_chest", (4, 6)), ("right_chest", (8, 6)),
            ("centre", (6, 3))),
    hang=("left_sleeve", "right_sleeve"),
)
# Pants lying on their side, waist at the left (i = 0), legs towards the right arm; the front leg is j < 4.
PANTS = Garment(
    name="pants", size=(0.315, 0.245), count=(10, 8), cut=((4, 3, 9, 4),), rgba=(0.3, 0.3, 0.4, 1), place=(0.07, 0.0),
    points=(("front_waist", (0, 0)), ("back_waist", (0, 7)), ("front_hem", (9, 0)), ("back_hem", (9, 7)),
            ("front_inner_hem", (9, 3)), ("back_inner_hem", (9, 4)), ("crotch", (4, 4)), ("front_hem_in", (9, 1)),
            ("back_waist_in", (0, 6))),
    hang=("back_waist", "back_hem"),
)
# A skirt lying on its side, the narrow waist at the left (i = 0), the hem towards the right arm; its waist is
# 5/7 of the hem's width.
SKIRT = Garment(
    name="skirt", size=(0.28, 0.30), count=(9, 8), taper=5 / 7, rgba=(0.55, 0.3, 0.6, 1), place=(-0.07, 0.0),
    points=(("front_waist", (0, 0)), ("back_waist", (0, 7)), ("front_hem", (8, 0)), ("back_hem", (8, 7)),
            ("front_waist_in", (0, 1)), ("back_hem_in", (8, 5)), ("back_mid", (4, 7)), ("hem_mid", (8, 4)),
            ("centre", (4, 4))),
    hang=("back_waist", "back_hem"),
)

GARMENTS: dict[str, Garment] = {g.name: g for g in (TOWEL, SHIRT, PANTS, SKIRT)}


def _both(left: tuple[str, str], right: tuple[str, str]) -> tuple[Move, Move]:
    return (Move(arm="left", grasp=left[0], onto=left[1]), Move(arm="right", grasp=right[0], onto=right[1]))


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(name="towel", garment=TOWEL, instruction="fold the towel in half",
             stages=(_both(("front_left", "back_left"), ("front_right", "back_right")),)),
        Task(name="shirt", garment=SHIRT, instruction="fold the shirt: sleeves in, then hem up to the shoulders",
             stages=(_both(("left_sleeve", "left_chest"), ("right_sleeve", "right_chest")),
                     _both(("left_hem", "left_shoulder"), ("right_hem", "right_shoulder"))),
             time_limit=30.0),
        # A one-armed fold of a two-layer stack grasps it one vertex in from its corner, on the top layer, and lays
        # it onto the bottom layer's vertex: there the pinch catches both layers, and the corners (the first
        # stage's pair) hang alike (docs/scene.md: at the corner, pants folded 5 of 20 seeds and the skirt 0).
        Task(name="pants", garment=PANTS, instruction="fold the pants: one leg onto the other, then hems to waist",
             stages=(_both(("front_waist", "back_waist"), ("front_hem", "back_hem")),
                     (Move(arm="right", grasp="front_hem_in", onto="back_waist_in"),)),
             time_limit=30.0),
        # The narrow waist half is laid on the wide hem half (laying the wide half on the narrow one bunches it).
        Task(name="skirt", garment=SKIRT, instruction="fold the skirt in half along its length, then waist to hem",
             stages=(_both(("front_waist", "back_waist"), ("front_hem", "back_hem")),
                     (Move(arm="left", grasp="front_waist_in", onto="back_hem_in"),)),
             time_limit=30.0),
    )
}


def get_task(name: str) -> Task:
    """The task called `name`; an unknown name is a UsageError that lists the valid ones."""
    if name not in TASKS:
        raise unknown_name("task", name, TASKS)
    return TASKS[name]


def parse_tasks(text: str) -> tuple[str, ...]:
    """Comma-separated task names (`towel,shirt`), in the order given; an unknown or repeated name is a
    UsageError."""
    names = tuple(n.strip() for n in text.split(","))
    for name in names:
        get_task(name)
    if len(set(names)) != len(names):
        raise UsageError(f"--task {text!r} names a task twice; name each at most once.")
    return names


def task_name(instruction: str) -> str:
    """The name of the task told `instruction`, or the instruction itself (one an operator reworded)."""
    return next((t.name for t in TASKS.values() if t.instruction == instruction), instruction)
