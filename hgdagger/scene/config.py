"""The scene's configuration: one frozen dataclass, validated when built."""

from __future__ import annotations

from dataclasses import dataclass, replace

from hgdagger.errors import UsageError
from hgdagger.scene.garments import Task, get_task

CAMERAS = ("top", "left_wrist", "right_wrist")
SOLVERS = ("CG", "Newton")


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """How the folding scene is built and stepped.

    The defaults are the measured trade-off recorded in docs/scene.md: an 8x8 towel, 10 ms steps with the
    Newton solver, two physics steps per 50 Hz control tick, decimated visual meshes and no shadows.
    """

    task: str = "towel"
    image_height: int = 240
    image_width: int = 320
    cameras: tuple[str, ...] = CAMERAS  # () renders nothing: observations then hold state and keypoints only
    control_hz: float = 50.0
    timestep: float = 0.01  # s per physics step
    solver: str = "Newton"
    iterations: int = 100
    tolerance: float = 1e-6
    crumple: bool = False  # pleat the cloth and drop it from a height before the episode starts
    time_limit: float | None = None  # s of simulated time per episode; None: the task's own (Task.time_limit)
    visual_keep: float = 0.1  # share of visual-mesh faces kept by decimation (1.0 = shipped meshes)
    position_jitter: float = 0.03  # m, uniform in x and y
    yaw_jitter: float = 0.25  # rad, uniform
    size_jitter: float = 0.1  # relative, drawn from a few discrete scales (the cloth's rest shape is compiled)

    def __post_init__(self) -> None:
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if not 16 <= value <= 2048:
                raise UsageError(f"{name.replace('_', ' ')} {value} is out of range; use 16..2048 pixels.")
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise UsageError(f"unknown camera(s) {unknown}; valid: {', '.join(CAMERAS)} (or none, for the "
                             "low-dimensional lane).")
        if len(set(self.cameras)) != len(self.cameras):
            raise UsageError(f"cameras {list(self.cameras)} name one twice; name each at most once.")
        if self.solver not in SOLVERS:
            raise UsageError(f"unknown solver {self.solver!r}; valid: {', '.join(SOLVERS)}.")
        if self.timestep <= 0 or self.control_hz <= 0:
            raise UsageError("timestep and control_hz must be positive.")
        ratio = 1.0 / (self.control_hz * self.timestep)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise UsageError(
                f"the control period 1/{self.control_hz:g} s is not a whole number of {self.timestep:g} s steps."
            )
        if self.time_limit is not None and not self.time_limit > 0:
            raise UsageError(f"time limit {self.time_limit:g} s is not positive; give the seconds an episode may run.")
        if not 0.0 < self.visual_keep <= 1.0:
            raise UsageError("visual_keep must be in (0, 1].")
        if not 0.0 <= self.size_jitter < 0.5:
            raise UsageError("size_jitter must be in [0, 0.5).")

    def episode_task(self) -> Task:
        """The task as this scene runs it: the named task, with `time_limit` in place of its own if given."""
        task = get_task(self.task)
        return task if self.time_limit is None else replace(task, time_limit=self.time_limit)

    @property
    def substeps(self) -> int:
        """Physics steps per control tick."""
        return round(1.0 / (self.control_hz * self.timestep))
