"""A closed-loop scripted folding expert on privileged state (cloth vertices, grasp state).

It keeps no plan that the state could contradict: every tick it reads which vertex each gripper holds and
where the corners lie, decides what each arm must do now, and moves a commanded pinch point towards that
goal at a bounded speed, solved into joint targets by IK. So it can take control at any moment of an
episode (after a policy, an operator or random actions) and still finish:

1. restore: a corner the fold lays onto (an anchor) that lies more than `restore_at` from its place in the
   reference layout is picked up and put back there first (re-spreading a dragged or bunched cloth);
2. fold: each arm grasps its corner, both lift together once both hold, carry over the target corner
   (re-aimed every tick), lower, release and retreat. A missed grasp re-opens and tries again; a gripper
   holding the wrong vertex drops it; a corner released off target is grasped again.

It takes control where the state shows which phase an arm is in (going down over its corner, closing on
it, carrying it, letting go), so that an expert started mid-episode commands what the one that ran from the
start does: the operator's labels at a takeover must agree with the demonstrations in the same states.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import Move
from hgdagger.scene.metrics import FoldOutcome
from hgdagger.scene.mjcf import ARMS, CLOTH_HEIGHT
from hgdagger.scene.sim import FoldingScene

RELEASE_ANGLE = 0.3  # rad left on the carry arc within which fingers seen opening are letting go


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Heights in m above the table, speeds in m/s, times in s."""

    hover: float = 0.06
    carry_height: float = 0.08  # apex of the carry arc
    reach: float = 0.96  # share of the fold's half-length the arc spans (slack for the hanging cloth)
    place_height: float = 0.016
    grasp_height: float = 0.015  # pinch point above the table when closing (fingertips 8 mm lower)
    speed: float = 0.3
    carry_speed: float = 0.2
    reach_tol: float = 0.01
    dwell: float = 0.3  # s at rest at the bottom, open, before closing: the close never overlaps the descent
    close_time: float = 0.35
    release_time: float = 0.25
    restore_at: float = 0.02  # an anchor corner further than this from its reference place is put back
    done_margin: float = 0.0  # a laid corner this far inside the task's tolerance needs no more work
    started_at: float = 0.3  # share of the way to its target after which a fold counts as under way

    def __post_init__(self) -> None:
        if min(self.speed, self.carry_speed, self.reach_tol) <= 0:
            raise UsageError("expert speeds and tolerances must be positive.")
        if self.dwell < 0:
            raise UsageError("the expert's dwell before closing must not be negative.")


@dataclass
class _Arm:
    """Per-arm controller state: the current job, its phase, the phase's start time, the commanded pinch."""

    job: str = "idle"
    phase: str = ""
    since: float = 0.0
    pinch: np.ndarray = field(default_factory=lambda: np.zeros(3))
    opening: float = 1.0
    angle: float = np.pi
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))


class FoldingExpert:
    """Scripted expert: `reset(scene)` at (or after) the start of an episode, then `action(scene)` each tick."""

    def __init__(self, config: ExpertConfig | None = None, scene_config: SceneConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.ik = BimanualIK(scene_config)
        self.arms: dict[str, _Arm] = {}

    def reset(self, scene: FoldingScene) -> None:
        """Take control from the scene's current state (any moment of an episode)."""
        # Start from the joint targets last sent (not the measured pose), so taking over causes no jump.
        self.ik.set_joints(scene.command)
        self.arms = {a: _Arm(pinch=self.ik.pinch_pose(a)[0], opening=scene.openings()[a], since=scene.t)
                     for a in ARMS}

    # -- deciding ------------------------------------------------------------------------------------------
    def _jobs(self, scene: FoldingScene, verts: np.ndarray) -> dict[str, tuple[str, int, np.ndarray, np.ndarray]]:
        """Per arm, from the state alone: (job, vertex to handle, where its carry aims (3,), where it is laid (3,))."""
        task, g, cfg = scene.task, scene.task.garment, self.config
        jobs: dict[str, tuple[str, int, np.ndarray, np.ndarray]] = {}
        for stage in task.stages:
            restores, folds = {}, {}
            for move in stage:
                a, b = g.vertex(g.corner(move.grasp)), g.vertex(g.corner(move.onto))
                misplaced = np.linalg.norm(verts[b, :2] - scene.reference[b, :2]) > cfg.restore_at
                if scene.held(move.arm) == b or (misplaced and not self._started(scene, verts, move)):
                    restores[move.arm] = ("restore", b, scene.reference[b], scene.reference[b])
                elif not self._laid(scene, verts, move):
                    # The carry aims at the anchor's reference place, not where it is now (chasing an anchor
                    # that the fold drags would drag it further); the last few cm go onto the anchor itself.
                    folds[move.arm] = ("fold", a, scene.reference[b], verts[b])
            # Every anchor of a stage is in place before any of its folds begins; idle arms stand back.
            if restores or folds:
                jobs.update(restores or folds)
                break
        return jobs

    def _started(self, scene: FoldingScene, verts: np.ndarray, move: Move) -> bool:
        """Whether the fold `move` is under way: its anchor then lies under the top layer, and restoring the
        anchor would undo the fold."""
        g = scene.task.garment
        a, b = g.vertex(g.corner(move.grasp)), g.vertex(g.corner(move.onto))
        span = max(float(np.linalg.norm(scene.reference[a, :2] - scene.reference[b, :2])), 1e-6)
        folded = 1.0 - float(np.linalg.norm(verts[a, :2] - verts[b, :2])) / span
        return scene.held(move.arm) == a or folded > self.config.started_at

    def lost(self, scene: FoldingScene, outcome: FoldOutcome) -> bool:
        """Whether the fold can no longer succeed by this expert's means: an anchor lies past the task's drift
        limit under a fold already under way, or every corner is laid on an edge narrowed past `width_kept`."""
        task, verts = scene.task, scene.cloth()
        g = task.garment
        for move in task.moves:
            b = g.vertex(g.corner(move.onto))
            if (np.linalg.norm(verts[b, :2] - scene.reference[b, :2]) > task.drift
                    and self._started(scene, verts, move)):
                return True
        return outcome.width_ratio < task.width_kept and all(self._laid(scene, verts, m) for m in task.moves)

    def _laid(self, scene: FoldingScene, verts: np.ndarray, move: Move) -> bool:
        g = scene.task.garment
        a, b = g.vertex(g.corner(move.grasp)), g.vertex(g.corner(move.onto))
        return (
            scene.held(move.arm) is None
            and np.linalg.norm(verts[a, :2] - verts[b, :2]) < scene.task.tolerance - self.config.done_margin
            and verts[a, 2] < 0.03
        )

    # -- acting --------------------------------------------------------------------------------------------
    def action(self, scene: FoldingScene) -> np.ndarray:
        """14 joint targets for this tick."""
        if not self.arms:
            self.reset(scene)
        cfg, t, verts = self.config, scene.t, scene.cloth()
        dt = 1.0 / scene.config.control_hz
        jobs = self._jobs(scene, verts)
        holding = {a: scene.held(a) for a in ARMS}
        targets = {}
        for arm in ARMS:
            st = self.arms[arm]
            job, vertex, dest, final = jobs.get(arm, ("retreat", -1, np.zeros(3), np.zeros(3)))
            if job != st.job:
                st.job, st.phase, st.since = job, "", t
            here = scene.pinch(arm)
            if holding[arm] is not None and holding[arm] != vertex:
                goal, opening, speed = here + [0, 0, 0.02], 1.0, cfg.speed  # wrong vertex: let go
            elif job == "retreat":
                goal, opening, speed = self._retreat(arm, st, here), 1.0, cfg.speed
            elif holding[arm] == vertex:
                partners = [a for a in ARMS if a != arm and jobs.get(a, ("",))[0] == job]
                lag = max([self.arms[p].angle if holding[p] == jobs[p][1] else np.pi for p in partners],
                          default=0.0)
                ready = all(self.arms[p].phase in ("settle", "release") for p in partners)
                # A fold turns the corner about the fold line; a restore carries it from where it was picked.
                origin = scene.reference[vertex] if job == "fold" else None
                # The held vertex hangs where it was caught, up to BIND_RADIUS off the pinch point:
                # steer the vertex, not the pinch point, onto the destination.
                offset = here - verts[vertex]
                goal, opening, speed = self._carry(st, verts[vertex], origin, dest, final, lag, ready, t, dt,
                                                   commanded=st.pinch - offset, opening=st.opening)
                goal = goal + offset
            else:
                goal, opening, speed = self._grasp(st, here, verts[vertex], t)
            step = goal - st.pinch
            dist = np.linalg.norm(step)
            limit = speed / scene.config.control_hz
            st.pinch = goal.copy() if dist <= limit else st.pinch + step * (limit / dist)
            st.opening = opening
            targets[arm] = PinchTarget(st.pinch, top_down(arm, st.pinch), opening)
        return self.ik.solve(targets, dt=dt)

    def _enter(self, st: _Arm, phase: str, t: float) -> None:
        st.phase, st.since = phase, t

    def _grasp(self, st: _Arm, here: np.ndarray, vertex: np.ndarray, t: float) -> tuple[np.ndarray, float, float]:
        cfg = self.config
        above = np.array([vertex[0], vertex[1], max(vertex[2], 0.0) + cfg.hover])
        down = np.array([vertex[0], vertex[1], max(vertex[2] - CLOTH_HEIGHT, 0.0) + cfg.grasp_height])
        if st.phase not in ("approach", "descend", "dwell", "close", "reopen"):
            self._enter(st, self._grasp_entry(st.opening, here, above, down), t)
        if st.phase == "reopen":
            if t - st.since > cfg.release_time:
                self._enter(st, "approach", t)
            return here + [0, 0, 0.01], 1.0, cfg.speed
        if st.phase == "approach":
            if np.linalg.norm(here[:2] - above[:2]) < cfg.reach_tol and abs(here[2] - above[2]) < 2 * cfg.reach_tol:
                self._enter(st, "descend", t)
            return above, 1.0, cfg.speed
        if st.phase == "descend":
            if np.linalg.norm(here - down) < cfg.reach_tol or t - st.since > 1.5:
                self._enter(st, "dwell", t)
            return down, 1.0, cfg.speed * 0.5
        if st.phase == "dwell":
            if t - st.since >= cfg.dwell:
                self._enter(st, "close", t)
            return down, 1.0, cfg.speed * 0.5
        # close: still not holding after the fingers shut means a miss
        if t - st.since > cfg.close_time + 0.3:
            self._enter(st, "reopen", t)
        return down, 0.0, cfg.speed * 0.5

    def _grasp_entry(self, opening: float, here: np.ndarray, above: np.ndarray, down: np.ndarray) -> str:
        """The grasp phase the state shows, so that an expert taking over mid-grasp (the operator at a takeover)
        carries on as the expert that ran from the start would, instead of starting over: fingers closing at
        the vertex go on closing, an open gripper over it and below the hover height goes on down (resting at
        the bottom), one elsewhere approaches; a closed gripper anywhere else must first open above the cloth."""
        tol = 3 * self.config.reach_tol  # the descent ends within reach_tol or on a timeout: allow for either
        over = float(np.linalg.norm(here[:2] - above[:2])) < tol
        at_bottom = over and abs(here[2] - down[2]) < tol
        if opening < 0.95 and at_bottom:
            return "close"
        if opening <= 0.5:
            return "reopen"
        if at_bottom:
            return "dwell"
        return "descend" if over and here[2] < above[2] - tol else "approach"

    def _carry(self, st: _Arm, here: np.ndarray, origin: np.ndarray | None, dest: np.ndarray, final: np.ndarray,
               lag: float, ready: bool, t: float, dt: float, commanded: np.ndarray | None = None,
               opening: float = 0.0) -> tuple[np.ndarray, float, float]:
        """Carry a held corner from `origin` round the fold line over `dest`, and lay it on `final`.

        The corner travels a half-ellipse about the midpoint of origin and dest: lifting it straight to a
        fixed height would need more cloth than the top layer has and drag the far edge along. `st.angle`
        runs from pi (at the origin) to 0 (over the destination); `lag` is the angle of the slowest partner arm
        (pi while it holds nothing yet), and no arm runs ahead of it, which would skew the fold. Both let go
        together (`ready`: every partner has settled), since a corner released early is dragged by the other.

        Entering mid-carry (`commanded`: where the last command put the held vertex; `opening`: the gripper's
        measured opening), the angle is read from the command rather than the lagging cloth, and fingers
        already opening over the destination go on letting go.
        """
        cfg = self.config
        if st.phase not in ("arc", "settle", "release"):
            st.origin = here.copy() if origin is None else origin
        origin = st.origin
        mid = (origin + dest) / 2
        radius = max(float(np.linalg.norm(dest[:2] - origin[:2])) / 2, 1e-3)
        u = np.array([*(dest[:2] - origin[:2]) / (2 * radius), 0.0])
        place = np.array([final[0], final[1], max(final[2] - CLOTH_HEIGHT, 0.0) + cfg.place_height])
        if st.phase not in ("arc", "settle", "release"):
            at = here if commanded is None else commanded
            along = float(np.dot(at[:2] - mid[:2], u[:2])) / radius
            st.angle = float(np.arccos(np.clip(along, -1.0, 1.0)))
            self._enter(st, "release" if opening > 0.15 and st.angle < RELEASE_ANGLE else "arc", t)
        if st.phase == "arc":
            if st.angle > lag - 0.15:
                st.angle = max(0.0, st.angle - cfg.carry_speed / radius * dt)
            point = mid + u * (np.cos(st.angle) * radius * cfg.reach) + [0, 0, np.sin(st.angle) * cfg.carry_height]
            point[2] = max(point[2], place[2])
            if st.angle <= 0.0 and np.linalg.norm(here - point) < 2 * cfg.reach_tol:
                self._enter(st, "settle", t)
            return point, 0.0, cfg.speed
        if st.phase == "settle":
            if ready and (np.linalg.norm(here - place) < cfg.reach_tol or t - st.since > 1.0):
                self._enter(st, "release", t)
            return place, 0.0, cfg.speed * 0.3
        return place, 1.0, cfg.speed * 0.3

    def _retreat(self, arm: str, st: _Arm, here: np.ndarray) -> np.ndarray:
        if st.phase != "back":
            st.phase = "up" if here[2] < self.config.hover + 0.03 else "back"
        if st.phase == "up":
            if here[2] > self.config.hover + 0.02:
                st.phase = "back"
            return np.array([here[0], here[1], self.config.hover + 0.04])
        side = -1.0 if arm == "left" else 1.0
        return np.array([0.27 * side, 0.5, 0.15])
