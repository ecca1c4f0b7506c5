"""A closed-loop scripted folding expert on privileged state (cloth vertices, grasp state).

It keeps no plan that the state could contradict: every tick it reads which vertices each gripper holds and
where the keypoints lie, decides what each arm must do now, and moves a commanded pinch point towards that
goal at a bounded speed, solved into joint targets by IK. So it can take control at any moment of an
episode (after a policy, an operator or random actions) and still finish. It works on one stage at a time
(the one an arm is carrying a keypoint for, or else the first with a pair not laid), measured against that
stage's ideal layout (`scene.layouts`):

0. spread: a garment too far from flat to fold (a keypoint that no stage moves lies more than `spread_at`
   from its place), before its first fold has begun, is hung from its back edge and laid down drawn out flat
   at its flat place (`hgdagger.experts.spreading`);
1. restore: a keypoint the stage lays onto (an anchor) that lies too far from its ideal place is picked up
   and put back there first (re-spreading a dragged or bunched cloth);
2. fold: each arm grasps its keypoint, both lift together once both hold, carry over the target (re-aimed
   every tick), lower, rise a little, release and retreat. A missed grasp re-opens and tries again; a
   gripper holding the wrong vertex drops it; a keypoint released off target is grasped again.

It takes control where the state shows which phase an arm is in (going down over its keypoint, closing on
it, carrying it, letting go), so that an expert started mid-episode commands what the one that ran from the
start does: the operator's labels at a takeover must agree with the demonstrations in the same states.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.experts.spreading import HandPath, hand_paths, spoilt
from hgdagger.kinematics import BimanualIK, PinchTarget, top_down
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import Move
from hgdagger.scene.grasp import RELEASE_OPENING
from hgdagger.scene.metrics import LAYER, FoldOutcome, laid_height
from hgdagger.scene.mjcf import ARMS, CLOTH_HEIGHT
from hgdagger.scene.observation import GRIPPER_INDEX
from hgdagger.scene.sim import FoldingScene

RELEASE_ANGLE = 0.3  # rad left on the carry arc within which fingers seen opening are letting go
CARRY_PHASES = ("arc", "settle", "lift", "release")
SPREAD_PHASES = ("hold", "rise", "poised", "lay", *CARRY_PHASES[1:])


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Heights in m above the table, speeds in m/s, times in s."""

    hover: float = 0.06
    carry_height: float = 0.08  # apex of the carry arc
    arc_ratio: float = 0.7  # a short fold's apex is at most this share of its arc's radius (a sleeve's, say)
    reach: float = 0.96  # share of the fold's half-length the arc spans (slack for the hanging cloth)
    place_height: float = 0.016
    grasp_height: float = 0.015  # pinch point above the table when closing (fingertips 8 mm lower)
    speed: float = 0.3
    carry_speed: float = 0.2
    reach_tol: float = 0.01
    dwell: float = 0.3  # s at rest at the bottom, open, before closing: the close never overlaps the descent
    close_time: float = 0.35
    release_time: float = 0.25
    release_lift: float = 0.01  # m the pinch rises, still closed, before the fingers open
    let_go_opening: float = 0.8  # an arm that let go waits in place until its fingers are this open
    restore_at: float = 0.02  # an anchor corner further than this from its reference place is put back
    done_margin: float = 0.0  # a laid corner this far inside the task's tolerance needs no more work
    started_at: float = 0.3  # share of the way to its target after which a fold counts as under way
    spread_at: float = 0.05  # a keypoint that no stage moves this far off its flat place: spread the garment
    hang_clearance: float = 0.04  # m between the table and the garment hung to be spread
    spread_speed: float = 0.1  # m/s along the slope that lays a hung garment down
    hang_stretch: float = 0.02  # m a hung garment stretches: the slope starts this much higher and draws it taut
    settle_swing: float = 1.0  # s the hung garment is held still over its place before it is laid

    def __post_init__(self) -> None:
        if min(self.speed, self.carry_speed, self.reach_tol, self.spread_speed, self.spread_at) <= 0:
            raise UsageError("expert speeds and tolerances must be positive.")
        if self.dwell < 0:
            raise UsageError("the expert's dwell before closing must not be negative.")


class _Job(NamedTuple):
    """An arm's job: its kind, the vertex to handle, where its carry aims (3,), where it is laid (3,),
    where a fold's carry starts (3,; None: from where the vertex is picked), and the stage it belongs to."""

    kind: str
    vertex: int
    dest: np.ndarray
    final: np.ndarray
    origin: np.ndarray | None
    stage: int = -1


_RETREAT = _Job("retreat", -1, np.zeros(3), np.zeros(3), None)


@dataclass
class _Arm:
    """Per-arm controller state: the current job, its phase, the phase's start time, the commanded pinch."""

    job: str = "idle"
    stage: int = -1
    phase: str = ""
    since: float = 0.0
    pinch: np.ndarray = field(default_factory=lambda: np.zeros(3))
    opening: float = 1.0
    angle: float = np.pi
    progress: float = 0.0  # share of the spreading slope behind the hand
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))


class FoldingExpert:
    """Scripted expert: `reset(scene)` at (or after) the start of an episode, then `action(scene)` each tick."""

    def __init__(self, config: ExpertConfig | None = None, scene_config: SceneConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.ik = BimanualIK(scene_config)
        self.arms: dict[str, _Arm] = {}
        self.aims: dict[str, np.ndarray] = {}  # per arm, after each action: the point its job works towards

    def reset(self, scene: FoldingScene) -> None:
        """Take control from the scene's current state (any moment of an episode)."""
        # Start from the joint targets last sent (not the measured pose), so taking over causes no jump.
        self.ik.set_joints(scene.command)
        self.arms = {a: self._fresh(scene, a) for a in ARMS}

    def resync(self, scene: FoldingScene, tolerance: float) -> None:
        """Take the controls after watching (running in the shadow of another driver, its joint solutions
        sent nowhere): the IK starts from the joint targets last sent, so the first command does not jump;
        an arm whose own commanded pinch point had run further than `tolerance` (m) from theirs starts
        afresh, its phase read from the state as `reset` does (its remembered phase belongs to where its own
        command had gone); the others keep their phases."""
        self.ik.set_joints(scene.command)
        for a, st in self.arms.items():
            if np.linalg.norm(st.pinch - self.ik.pinch_pose(a)[0]) > tolerance:
                self.arms[a] = self._fresh(scene, a)

    def _fresh(self, scene: FoldingScene, arm: str) -> _Arm:
        """An arm's controller state read from the scene: commanded at the pose last sent (self.ik's joints)."""
        st = _Arm(pinch=self.ik.pinch_pose(arm)[0], opening=scene.openings()[arm], since=scene.t)
        # Fingers commanded open and still opening, holding nothing, are letting go: wait in place as the
        # expert that let go would.
        letting_go = scene.command[GRIPPER_INDEX[arm]] > RELEASE_OPENING and st.opening < self.config.let_go_opening
        if letting_go and not scene.layers(arm):
            st.phase = "release"
        return st

    # -- deciding ------------------------------------------------------------------------------------------
    def _jobs(self, scene: FoldingScene, verts: np.ndarray) -> dict[str, _Job]:
        """Per arm, from the state alone, the job of the stage being folded: the last stage already under way,
        or else the first one with work left."""
        task, g, cfg = scene.task, scene.task.garment, self.config
        layouts = scene.layouts
        # A stage is under way while one of its keypoints is held by an arm working on it: its carry may move
        # an earlier stage's pairs (they travel with it), which must not send the arms back to that stage. (A
        # later stage may grasp a keypoint an earlier one carried, so what is held alone does not tell which
        # stage it is for; nor does geometry, since an earlier fold pulls a later one's keypoints closer.)
        begun = self._begun(scene)
        if self._spread_due(scene, verts, begun):
            paths = hand_paths(task, layouts[0], cfg.hang_clearance)
            return {arm: _Job("spread", g.keypoint(g.hang[i]), path.end, path.end, path.start)
                    for i, (arm, path) in enumerate(paths.items())}
        jobs: dict[str, _Job] = {}
        for k in range(max(begun, default=0), len(task.stages)):
            restores, folds = {}, {}
            for move in task.stages[k]:
                a, b = g.keypoint(move.grasp), g.keypoint(move.onto)
                place = layouts[k][b]
                # A later stage's anchors lie by folded layers, which picking them up disturbs: put one back
                # only once it is beyond what the success check allows.
                limit = cfg.restore_at if k == 0 else task.drift
                misplaced = np.linalg.norm(verts[b, :2] - place[:2]) > limit
                if b in scene.layers(move.arm) or (misplaced and not self._started(scene, verts, move, layouts[k])):
                    restores[move.arm] = _Job("restore", b, place, place, None, k)
                elif not self._laid(scene, verts, move, k):
                    # The carry aims at the anchor's ideal place, not where it is now (chasing an anchor
                    # that the fold drags would drag it further); the last few cm go onto the anchor itself.
                    folds[move.arm] = _Job("fold", a, place, verts[b], layouts[k][a], k)
            # Every anchor of a stage is in place before any of its folds begins; idle arms stand back.
            if restores or folds:
                jobs.update(restores or folds)
                break
        return jobs

    def _spread_due(self, scene: FoldingScene, verts: np.ndarray, begun: list[int]) -> bool:
        """Whether the garment is to be spread now: a spread under way (an arm spreading holds its hang
        keypoint) goes on; otherwise one begins when the garment is spoilt and no fold has begun."""
        g = scene.task.garment
        if any(self._job_of(a) == "spread" and g.keypoint(name) in scene.layers(a)
               for a, name in zip(ARMS, g.hang, strict=True)):
            return True
        # A garment whose first fold has come some way is not spread: that fold would be undone, and a fold
        # drags its anchors (the shirt's sleeves pull the neckline 5-6 cm) on its way.
        first = scene.task.stages[0]
        folding = any(self._folded(scene, verts, m, scene.layouts[0]) >= self.config.started_at for m in first)
        return not begun and not folding and spoilt(scene.task, verts, scene.layouts, self.config.spread_at)

    def _begun(self, scene: FoldingScene) -> list[int]:
        """The stages under way: one of whose keypoints an arm working on that stage holds."""
        g = scene.task.garment
        return [k for k, stage in enumerate(scene.task.stages)
                if any(g.keypoint(m.grasp) in scene.layers(m.arm) and self._stage_of(m.arm) == k for m in stage)]

    def _done(self, scene: FoldingScene, verts: np.ndarray) -> list[bool]:
        """Per stage, whether every keypoint of it lies laid on its target."""
        return [all(self._laid(scene, verts, m, k) for m in stage) for k, stage in enumerate(scene.task.stages)]

    def _started(self, scene: FoldingScene, verts: np.ndarray, move: Move, layout: np.ndarray) -> bool:
        """Whether the fold `move` is under way: its anchor then lies under the top layer, and restoring the
        anchor would undo the fold. `layout` is the ideal layout before the move's stage."""
        a = scene.task.garment.keypoint(move.grasp)
        return a in scene.layers(move.arm) or self._folded(scene, verts, move, layout) > self.config.started_at

    def _job_of(self, arm: str) -> str:
        """The kind of job `arm` is doing ("idle" before its first)."""
        return self.arms[arm].job if arm in self.arms else "idle"

    def _stage_of(self, arm: str) -> int:
        """The stage `arm` is working on (-1 before its first job)."""
        return self.arms[arm].stage if arm in self.arms else -1

    def _folded(self, scene: FoldingScene, verts: np.ndarray, move: Move, layout: np.ndarray) -> float:
        """How far the move's keypoint has come towards its target, as a share of the way (1: on it)."""
        g = scene.task.garment
        a, b = g.keypoint(move.grasp), g.keypoint(move.onto)
        span = max(float(np.linalg.norm(layout[a, :2] - layout[b, :2])), 1e-6)
        return 1.0 - float(np.linalg.norm(verts[a, :2] - verts[b, :2])) / span

    def lost(self, scene: FoldingScene, outcome: FoldOutcome) -> bool:
        """Whether the fold can no longer succeed by this expert's means: an anchor lies past the task's drift
        limit under a fold already under way, or every keypoint is laid on targets narrowed past `width_kept`.
        A stage that a later one has begun or finished is not judged by its anchors: the later fold carries
        them on by design."""
        task, verts = scene.task, scene.cloth()
        g = task.garment
        layouts = scene.layouts
        begun = self._begun(scene)
        if self._spread_due(scene, verts, begun):
            return False  # spreading is its way back
        done = self._done(scene, verts)
        later = max([*begun, *(k for k, d in enumerate(done) if d)], default=-1)
        for k, stage in enumerate(task.stages):
            if k < later:
                continue
            for move in stage:
                b = g.keypoint(move.onto)
                if (np.linalg.norm(verts[b, :2] - layouts[k][b, :2]) > task.drift
                        and self._started(scene, verts, move, layouts[k])):
                    return True
        return outcome.width_ratio < task.width_kept and all(done)

    def _laid(self, scene: FoldingScene, verts: np.ndarray, move: Move, stage: int) -> bool:
        """Whether the move's keypoint lies released on its target. One held again by an arm that is working
        on a later stage (which folds it further) counts as laid for this one."""
        g = scene.task.garment
        a, b = g.keypoint(move.grasp), g.keypoint(move.onto)
        held = a in scene.layers(move.arm) and self._stage_of(move.arm) <= stage
        return (
            not held
            and np.linalg.norm(verts[a, :2] - verts[b, :2]) < scene.task.tolerance - self.config.done_margin
            and verts[a, 2] < laid_height(stage)
        )

    # -- acting --------------------------------------------------------------------------------------------
    def action(self, scene: FoldingScene) -> np.ndarray:
        """14 joint targets for this tick."""
        if not self.arms:
            self.reset(scene)
        cfg, t, verts = self.config, scene.t, scene.cloth()
        dt = 1.0 / scene.config.control_hz
        jobs = self._jobs(scene, verts)
        # A pinch on a stack holds every layer, in no particular order: holding the vertex wanted means
        # holding it among them.
        holding = {}
        for a in ARMS:
            wanted = jobs[a].vertex if a in jobs else -1
            holding[a] = wanted if wanted in scene.layers(a) else scene.held(a)
        targets, openings = {}, scene.openings()
        for arm in ARMS:
            st = self.arms[arm]
            job, vertex, dest, final, origin, stage = jobs.get(arm, _RETREAT)
            here = scene.pinch(arm)
            # Read from the fingers and the last command, not a clock, so that an expert taking over as the arm
            # lets go waits as long as the one that let go.
            # (Fingers the cloth holds from opening fully give up waiting after `release_time` twice over.)
            letting_go = (st.phase in CARRY_PHASES and holding[arm] is None and openings[arm] < cfg.let_go_opening
                          and scene.command[GRIPPER_INDEX[arm]] > RELEASE_OPENING
                          and t - st.since < 2 * cfg.release_time)
            # The same keypoint may be folded again in a later stage: a new stage is a new job.
            if (job, stage) != (st.job, st.stage) and not letting_go:
                st.job, st.stage, st.phase, st.since = job, stage, "", t
            aim = None  # what this tick's job works towards: the goal, unless named below
            if letting_go:
                # Fingers that open and move off at once drag the cloth they just laid: open in place first.
                goal, opening, speed = st.pinch, 1.0, cfg.speed * 0.3
            elif holding[arm] is not None and holding[arm] != vertex:
                goal, opening, speed = here + [0, 0, 0.02], 1.0, cfg.speed  # wrong vertex: let go
            elif job == "retreat":
                goal, opening, speed = self._retreat(arm, st, here), 1.0, cfg.speed
            elif job == "spread" and holding[arm] == vertex:
                partner = next(a for a in ARMS if a != arm)
                offset = here - verts[vertex]
                goal, opening, speed = self._spread(st, verts[vertex], HandPath(origin, final), self.arms[partner],
                                                    holding[partner] == jobs[partner].vertex, t, dt)
                goal, aim = goal + offset, final
            elif holding[arm] == vertex:
                partners = [a for a in ARMS if a != arm and a in jobs and jobs[a].kind == job]
                lag = max([self.arms[p].angle if holding[p] == jobs[p].vertex else np.pi for p in partners],
                          default=0.0)
                ready = all(self.arms[p].phase in CARRY_PHASES[1:] for p in partners)
                # A fold turns the keypoint about the fold line (from its ideal place before the stage); a
                # restore carries it from where it was picked.
                # The held vertex hangs where it was caught, up to BIND_RADIUS off the pinch point:
                # steer the vertex, not the pinch point, onto the destination.
                offset = here - verts[vertex]
                goal, opening, speed = self._carry(st, verts[vertex], origin, dest, final, lag, ready, t, dt,
                                                   commanded=st.pinch - offset, opening=st.opening,
                                                   above=LAYER * max(stage, 0))
                goal, aim = goal + offset, final
            else:
                goal, opening, speed = self._grasp(st, here, verts[vertex], t)
                aim = verts[vertex]
            self.aims[arm] = np.array(goal if aim is None else aim, dtype=float)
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
            far = np.linalg.norm(here[:2] - above[:2]) >= cfg.reach_tol
            if not far and abs(here[2] - above[2]) < 2 * cfg.reach_tol:
                self._enter(st, "descend", t)
            if far and here[2] < above[2] - 2 * cfg.reach_tol:
                # Open fingers low over the cloth drag it sideways: rise clear of it first.
                return np.array([here[0], here[1], above[2]]), 1.0, cfg.speed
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
               opening: float = 0.0, above: float = 0.0) -> tuple[np.ndarray, float, float]:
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
        if st.phase not in CARRY_PHASES:
            st.origin = here.copy() if origin is None else origin
        origin = st.origin
        mid = (origin + dest) / 2
        radius = max(float(np.linalg.norm(dest[:2] - origin[:2])) / 2, 1e-3)
        u = np.array([*(dest[:2] - origin[:2]) / (2 * radius), 0.0])
        # A later stage lays its layers `above` higher: pressed onto the earlier stage's pairs, they push them apart.
        place = np.array([final[0], final[1], max(final[2] - CLOTH_HEIGHT, 0.0) + cfg.place_height + above])
        if st.phase not in CARRY_PHASES:
            at = here if commanded is None else commanded
            along = float(np.dot(at[:2] - mid[:2], u[:2])) / radius
            st.angle = float(np.arccos(np.clip(along, -1.0, 1.0)))
            self._enter(st, "release" if opening > 0.15 and st.angle < RELEASE_ANGLE else "arc", t)
        if st.phase == "arc":
            # Lifting a keypoint higher than the fold's half-length would pull the rest of the piece along.
            apex = min(cfg.carry_height, cfg.arc_ratio * radius)
            if st.angle > lag - 0.15:
                st.angle = max(0.0, st.angle - cfg.carry_speed / radius * dt)
            point = mid + u * (np.cos(st.angle) * radius * cfg.reach) + [0, 0, np.sin(st.angle) * apex]
            point[2] = max(point[2], place[2])
            if st.angle <= 0.0 and np.linalg.norm(here - point) < 2 * cfg.reach_tol:
                self._enter(st, "settle", t)
            return point, 0.0, cfg.speed
        return self._let_go(st, here, place, ready, t)

    def _let_go(self, st: _Arm, here: np.ndarray, place: np.ndarray, ready: bool, t: float
                ) -> tuple[np.ndarray, float, float]:
        """The end of a carry or a spread: settle on `place`, and once every partner has too (`ready`), rise a
        little still closed, then open there."""
        cfg = self.config
        if st.phase == "settle":
            if ready and (np.linalg.norm(here - place) < cfg.reach_tol or t - st.since > 1.0):
                self._enter(st, "lift", t)
            return place, 0.0, cfg.speed * 0.3
        # Fingertips that open while pressed into the laid layers push them off target: rise a little first.
        above = place + [0, 0, cfg.release_lift]
        if st.phase == "lift":
            if here[2] > above[2] - 0.003 or t - st.since > 0.3:
                self._enter(st, "release", t)
            return above, 0.0, cfg.speed * 0.3
        return above, 1.0, cfg.speed * 0.3

    def _spread(self, st: _Arm, here: np.ndarray, path: HandPath, partner: _Arm, partner_holds: bool, t: float,
                dt: float) -> tuple[np.ndarray, float, float]:
        """Hang the garment from the held keypoint (`here`, where it is now) and lay it down along `path`: wait
        until the partner holds its own, rise and move over the path's start at once, hold still there until
        the partner has arrived too, go down the slope no faster than the partner, and let go together."""
        cfg = self.config
        if st.phase not in SPREAD_PHASES:
            st.origin, st.progress = here.copy(), 0.0
            self._enter(st, "hold", t)
        start, end = path.start, np.array([path.end[0], path.end[1], cfg.place_height])
        if st.phase == "hold":
            if partner_holds:
                self._enter(st, "rise", t)
            return st.origin, 0.0, cfg.speed
        if st.phase == "rise":
            # Up and over at once, slowing down on the way in: a hung garment that stops short swings.
            if np.linalg.norm(here - start) < 2 * cfg.reach_tol or t - st.since > 4.0:
                self._enter(st, "poised", t)
            return start, 0.0, max(min(2 * cfg.spread_speed, 3 * np.linalg.norm(here - start)), 0.02)
        arrived = SPREAD_PHASES[SPREAD_PHASES.index("poised"):]
        if st.phase == "poised" and partner.phase in arrived and t - st.since > cfg.settle_swing:
            self._enter(st, "lay", t)
        if st.phase == "poised":
            return start, 0.0, cfg.speed
        # The slope starts where the hung garment's lowest edge, stretched, touches the table over its flat
        # place; it then lays the cloth no faster than the hands draw it back, so the laid part lies taut.
        touch = np.array([start[0], start[1], start[2] - cfg.hang_clearance + cfg.hang_stretch])
        if st.phase == "lay":
            ahead = {"lay": partner.progress + 0.05, "poised": 0.0}.get(partner.phase, 1.0)
            st.progress = min(st.progress + cfg.spread_speed / max(np.linalg.norm(end - touch), 1e-3) * dt, ahead, 1.0)
            if st.progress >= 1.0:
                self._enter(st, "settle", t)
            return touch + (end - touch) * st.progress, 0.0, cfg.speed
        return self._let_go(st, here, end, partner.phase in CARRY_PHASES[1:], t)

    def _retreat(self, arm: str, st: _Arm, here: np.ndarray) -> np.ndarray:
        if st.phase != "back":
            st.phase = "up" if here[2] < self.config.hover + 0.03 else "back"
        if st.phase == "up":
            if here[2] > self.config.hover + 0.02:
                st.phase = "back"
            return np.array([here[0], here[1], self.config.hover + 0.04])
        side = -1.0 if arm == "left" else 1.0
        return np.array([0.27 * side, 0.5, 0.15])
