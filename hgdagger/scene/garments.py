"""Garments and folding tasks as data.

A garment is a rectangular grid of cloth vertices (optionally with cells cut away by a mask, which is how
shirts, pants and skirts are meant to be described); a task is a garment plus an instruction and a list of
fold stages. Each stage moves grid vertices onto other grid vertices, one move per arm, at the same time.
Adding a garment or a task is adding an entry to `GARMENTS` or `TASKS`; the scene, the expert and the
success metric read only these fields.

Grid indices are (i, j) with i along +x (from the left arm towards the right arm) and j along +y (away
from the robots' base line, the "back" of the table).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hgdagger.errors import UsageError, unknown_name


@dataclass(frozen=True, kw_only=True)
class Garment:
    """A cloth piece: a grid of `count` vertices spanning `size` metres (x, y) when flat."""

    name: str
    size: tuple[float, float]
    count: tuple[int, int]
    mass: float = 0.12  # kg, whole piece
    young: float = 3e3  # Pa; bending/stretching stiffness of the shell model
    poisson: float = 0.2
    thickness: float = 2e-3  # m
    damping: float = 2e-3
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.85, 0.35, 0.25, 1.0)

    def __post_init__(self) -> None:
        if min(self.count) < 3:
            raise UsageError(f"garment {self.name!r}: count {self.count} needs at least 3 vertices a side.")
        if min(self.size) <= 0 or self.mass <= 0:
            raise UsageError(f"garment {self.name!r}: size and mass must be positive.")

    def corner(self, name: str) -> tuple[int, int]:
        """Grid index of a named corner: front_left, front_right, back_left, back_right."""
        nx, ny = self.count
        corners = {"front_left": (0, 0), "front_right": (nx - 1, 0),
                   "back_left": (0, ny - 1), "back_right": (nx - 1, ny - 1)}
        if name not in corners:
            raise unknown_name("corner", name, corners)
        return corners[name]

    def keypoints(self) -> dict[str, tuple[int, int]]:
        """Named grid indices the low-dimensional policy sees: the four corners, the four edge midpoints and
        the centre, in a fixed order."""
        nx, ny = self.count
        mx, my = (nx - 1) // 2, (ny - 1) // 2
        return {"front_left": (0, 0), "front_right": (nx - 1, 0), "back_left": (0, ny - 1),
                "back_right": (nx - 1, ny - 1), "front_mid": (mx, 0), "back_mid": (mx, ny - 1),
                "left_mid": (0, my), "right_mid": (nx - 1, my), "centre": (mx, my)}

    def vertex(self, ij: tuple[int, int]) -> int:
        """Flat vertex id of grid index (i, j), as MuJoCo's grid flexcomp numbers them (i major)."""
        i, j = ij
        return i * self.count[1] + j


@dataclass(frozen=True, kw_only=True)
class Move:
    """One arm carries grid vertex `grasp` and lays it onto where grid vertex `onto` lies."""

    arm: str  # "left" | "right"
    grasp: str  # corner name
    onto: str  # corner name


@dataclass(frozen=True, kw_only=True)
class Task:
    """A folding task: the garment, the instruction given to the policy and the fold stages."""

    name: str
    garment: Garment
    instruction: str
    stages: tuple[tuple[Move, ...], ...]
    time_limit: float = 20.0  # s of simulated time; a failed episode counts as this long
    tolerance: float = 0.03  # m; how close a laid corner must be to its target
    drift: float = 0.03  # m; how far the corners that stay on the table may move
    width_kept: float = 0.85  # the folded piece must keep this share of its width
    moves: tuple[Move, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "moves", tuple(m for stage in self.stages for m in stage))
        for move in self.moves:
            if move.arm not in ("left", "right"):
                raise UsageError(f"task {self.name!r}: arm must be 'left' or 'right', not {move.arm!r}.")
            self.garment.corner(move.grasp), self.garment.corner(move.onto)
        if self.time_limit <= 0:
            raise UsageError(f"task {self.name!r}: time_limit must be positive.")


TOWEL = Garment(name="towel", size=(0.30, 0.26), count=(8, 8))

GARMENTS: dict[str, Garment] = {g.name: g for g in (TOWEL,)}

TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task(
            name="towel",
            garment=TOWEL,
            instruction="fold the towel in half",
            stages=((Move(arm="left", grasp="front_left", onto="back_left"),
                     Move(arm="right", grasp="front_right", onto="back_right")),),
        ),
    )
}


def get_task(name: str) -> Task:
    """The task called `name`; an unknown name is a UsageError that lists the valid ones."""
    if name not in TASKS:
        raise unknown_name("task", name, TASKS)
    return TASKS[name]
