"""The folding scene: reset by seed, step 14 joint targets at the control rate, observe three views.

`FoldingScene` owns one MuJoCo model per cloth size (the cloth's rest shape is compiled, so size jitter
picks one of a few discrete scales, each compiled once), the grasp model and the cameras. It ends an
episode on success, on the time limit or when the simulation blows up (never raising for that).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from hgdagger.errors import UsageError
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import Task
from hgdagger.scene.grasp import GraspAssist
from hgdagger.scene.metrics import FoldOutcome, flat_layout, fold_outcome, staged_layouts
from hgdagger.scene.mjcf import ARM_JOINTS, ARMS, build_mjcf
from hgdagger.scene.observation import HOME, STATE_DIM, Observation, finger_to_opening, opening_to_finger
from hgdagger.scene.render import Cameras

SCALES = 5  # discrete cloth sizes spanning 1 +- size_jitter
MAX_SPEED = 50.0  # rad/s or m/s; any dof faster than this means the simulation has blown up
CRUMPLE_HEIGHT = 0.12  # m
CRUMPLE_SQUEEZE = (0.6, 0.8)  # share of its length a crumpled cloth keeps along its pleats' direction
CRUMPLE_PERIOD = (0.06, 0.12)  # m, the pleats' period along that direction
SETTLE_TIME = 1.0  # s of physics after a crumple drop, before the episode starts
SUCCESS_HOLD = 0.5  # s a fold must stay successful (cloth settled after release) to end the episode


@dataclass(frozen=True)
class StepInfo:
    """What one control step did.

    `done` is set once the fold has stayed successful for SUCCESS_HOLD (the completion time is `t` then),
    at the time limit, or on a blow-up; `failure` says why an episode ended unsuccessfully.
    """

    t: float
    outcome: FoldOutcome
    done: bool
    failure: str | None


class _Compiled:
    """A compiled model with its data, grasp model, cameras and index tables."""

    def __init__(self, config: SceneConfig, task: Task, scale: float) -> None:
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(config, task.garment, scale))
        self.data = mujoco.MjData(self.model)
        self.grasp = GraspAssist(self.model)
        self.cameras: Cameras | None = None
        m = self.model
        self.arm_qadr = np.array(
            [m.jnt_qposadr[m.joint(f"vx300s_{s}/{j}").id] for s in ARMS for j in ARM_JOINTS]
        )
        self.finger_qadr = {s: m.jnt_qposadr[m.joint(f"vx300s_{s}/left_finger").id] for s in ARMS}
        self.rfinger_qadr = {s: m.jnt_qposadr[m.joint(f"vx300s_{s}/right_finger").id] for s in ARMS}
        self.arm_ctrl = np.array([m.actuator(f"{s}_{j}").id for s in ARMS for j in ARM_JOINTS])
        self.finger_ctrl = {s: (m.actuator(f"{s}_left_finger").id, m.actuator(f"{s}_right_finger").id) for s in ARMS}
        self.vert_qadr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in m.flex_vertbodyid])
        self.vert_body_pos = m.body_pos[m.flex_vertbodyid].copy()
        lo, hi = m.jnt_range[[m.joint(f"vx300s_{s}/{j}").id for s in ARMS for j in ARM_JOINTS]].T
        self.arm_lo, self.arm_hi = lo, hi


class FoldingScene:
    """The simulated folding task. Call `reset(seed)`, then `step(action)` until `info.done`."""

    def __init__(self, config: SceneConfig | None = None) -> None:
        self.config = config or SceneConfig()
        self.task = self.config.episode_task()
        self.instruction = self.task.instruction  # what the policy is told (an operator may reword it)
        j = self.config.size_jitter
        self.scales = tuple(np.linspace(1 - j, 1 + j, SCALES)) if j > 0 else (1.0,)
        self._compiled: dict[int, _Compiled] = {}
        self._c: _Compiled | None = None
        self.seed: int | None = None
        self.reference = np.zeros((0, 3))
        self.layouts: list[np.ndarray] = []  # the reference folded stage by stage (metrics.staged_layouts)
        self.command = HOME.copy()
        self.t = 0.0
        self.steps = 0
        self.blown_up = False

    # -- episode ------------------------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Start an episode whose cloth pose, size and (with crumple) drop are drawn from `seed`."""
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UsageError(f"seed must be a non-negative integer, not {seed!r}.")
        cfg = self.config
        rng = np.random.default_rng(int(seed))
        k = int(rng.integers(len(self.scales)))
        if k not in self._compiled:
            self._compiled[k] = _Compiled(cfg, self.task, self.scales[k])
        c = self._c = self._compiled[k]
        m, d = c.model, c.data
        mujoco.mj_resetData(m, d)
        c.grasp.reset(d)
        offset = tuple(rng.uniform(-cfg.position_jitter, cfg.position_jitter, size=2))
        yaw = float(rng.uniform(-cfg.yaw_jitter, cfg.yaw_jitter))
        verts = flat_layout(self.task, self.scales[k], yaw, offset)
        self.reference = verts
        self.layouts = staged_layouts(self.task, verts)
        if cfg.crumple:
            verts = self._crumpled(verts, rng)
        d.qpos[c.vert_qadr[:, None] + np.arange(3)] = verts - c.vert_body_pos
        self.command = HOME.copy()
        self._set_arm_qpos(HOME)
        self._apply(self.command)
        mujoco.mj_forward(m, d)
        if cfg.crumple:
            for _ in range(int(SETTLE_TIME / m.opt.timestep)):
                mujoco.mj_step(m, d)
        d.time = 0.0
        self.seed, self.t, self.steps, self.blown_up = int(seed), 0.0, 0, False
        self._success_since: float | None = None

    def _crumpled(self, flat: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Lift the flat cloth, pleated along a random direction (a zigzag that keeps every length, shortening
        the piece to `squeeze` of its length that way) and bent by a smooth random height field, to be dropped
        and settled: the pleats fall over onto each other, so the cloth lies folded over on itself."""
        centre = flat[:, :2].mean(axis=0)
        rel = flat[:, :2] - centre
        angle = rng.uniform(0, np.pi)
        u = np.array([np.cos(angle), np.sin(angle)])
        squeeze = rng.uniform(*CRUMPLE_SQUEEZE)
        period = rng.uniform(*CRUMPLE_PERIOD)
        along = rel @ u
        phase = along / period + rng.uniform()
        zigzag = period * np.abs(phase - np.floor(phase) - 0.5)  # slope +-1 along u
        lifted = flat.copy()
        lifted[:, :2] = flat[:, :2] - np.outer(along * (1 - squeeze), u)
        waves = rng.normal(0, 1, size=(3, 2))
        shift = rng.uniform(0, 2 * np.pi, size=3)
        z = sum(0.02 * np.sin(rel @ w * 12 + p) for w, p in zip(waves, shift, strict=True))
        lifted[:, 2] = CRUMPLE_HEIGHT + z + np.sqrt(1 - squeeze**2) * zigzag
        return lifted

    def _set_arm_qpos(self, q14: np.ndarray) -> None:
        c = self._require()
        arm = np.concatenate([q14[0:6], q14[7:13]])
        c.data.qpos[c.arm_qadr] = arm
        for s, gi in (("left", 6), ("right", 13)):
            f = float(opening_to_finger(q14[gi]))
            c.data.qpos[c.finger_qadr[s]] = f
            c.data.qpos[c.rfinger_qadr[s]] = -f

    def _apply(self, action: np.ndarray) -> None:
        c = self._require()
        arm = np.concatenate([action[0:6], action[7:13]])
        c.data.ctrl[c.arm_ctrl] = np.clip(arm, c.arm_lo, c.arm_hi)
        for s, gi in (("left", 6), ("right", 13)):
            f = float(opening_to_finger(action[gi]))
            lf, rf = c.finger_ctrl[s]
            c.data.ctrl[lf], c.data.ctrl[rf] = f, -f

    def step(self, action: np.ndarray) -> StepInfo:
        """Hold the 14 joint targets `action` for one control period and judge the result."""
        c = self._require()
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (STATE_DIM,):
            raise ValueError(f"action must have shape ({STATE_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf; the executor must reject it before the simulator")
        self.command = action.copy()
        self._apply(action)
        m, d = c.model, c.data
        bad_before = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        command = {"left": float(action[6]), "right": float(action[13])}
        for _ in range(self.config.substeps):
            mujoco.mj_step(m, d)
            c.grasp.update(d, self.openings(), command)
        self.steps += 1
        self.t = self.steps / self.config.control_hz
        if (
            d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad_before
            or not np.all(np.isfinite(d.qpos))
            or np.max(np.abs(d.qvel)) > MAX_SPEED
        ):
            self.blown_up = True
        outcome = self.outcome()
        if not outcome.success:
            self._success_since = None
        elif self._success_since is None:
            self._success_since = self.t
        settled = self._success_since is not None and self.t - self._success_since >= SUCCESS_HOLD - 1e-9
        failure = None
        if self.blown_up:
            failure = "simulation became unstable"
        elif self.t >= self.task.time_limit - 1e-9 and not settled:
            failure = "time limit"
        return StepInfo(self.t, outcome, settled or failure is not None, failure)

    # -- state --------------------------------------------------------------------------------------------
    def _require(self) -> _Compiled:
        if self._c is None:
            raise RuntimeError("call reset(seed) before using the scene")
        return self._c

    @property
    def model(self) -> mujoco.MjModel:
        return self._require().model

    @property
    def data(self) -> mujoco.MjData:
        return self._require().data

    def openings(self) -> dict[str, float]:
        c = self._require()
        return {s: float(finger_to_opening(c.data.qpos[c.finger_qadr[s]])) for s in ARMS}

    def qpos(self) -> np.ndarray:
        """(14,) joint positions in the ALOHA layout."""
        c = self._require()
        arm = c.data.qpos[c.arm_qadr]
        o = self.openings()
        return np.concatenate([arm[:6], [o["left"]], arm[6:], [o["right"]]])

    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each (14,): the joints' ranges and [0, 1] for the grippers."""
        c = self._require()
        lo, hi = c.arm_lo, c.arm_hi
        return (np.concatenate([lo[:6], [0.0], lo[6:], [0.0]]), np.concatenate([hi[:6], [1.0], hi[6:], [1.0]]))

    def cloth(self) -> np.ndarray:
        """(N, 3) cloth vertex positions, m (privileged state)."""
        return self._require().data.flexvert_xpos.copy()

    def held(self, arm: str) -> int | None:
        """The cloth vertex `arm` caught, or None."""
        return self._require().grasp.held(arm)

    def layers(self, arm: str) -> tuple[int, ...]:
        """Every cloth vertex `arm` holds: the caught one, then the layers stacked with it."""
        return self._require().grasp.layers(arm)

    def cloth_faces(self) -> np.ndarray:
        """(F, 3) vertex indices of the cloth's triangles."""
        m = self.model
        start = m.flex_elemdataadr[0]
        return m.flex_elem[start: start + 3 * m.flex_elemnum[0]].reshape(-1, 3).copy()

    def pinch(self, arm: str) -> np.ndarray:
        """(3,) world position of the point between `arm`'s fingertips."""
        c = self._require()
        return c.data.site_xpos[c.grasp.site[arm]].copy()

    def outcome(self) -> FoldOutcome:
        holding = any(self.held(a) is not None for a in ARMS)
        if self.blown_up:
            return FoldOutcome(False, 0.0, (), 0.0, 0.0, False)
        return fold_outcome(self.task, self.cloth(), self.reference, holding, self.layouts)

    def keypoints(self) -> np.ndarray:
        """(K, 3) positions (m) of the garment's named keypoints (Garment.keypoints), privileged state."""
        g = self.task.garment
        return self.cloth()[[g.keypoint(name) for name in g.keypoints()]]

    def observe(self) -> Observation:
        """The cameras' views (none if the scene has no cameras), the joint state and the keypoints."""
        c = self._require()
        images: dict[str, np.ndarray] = {}
        if self.config.cameras:
            if c.cameras is None:
                cfg = self.config
                c.cameras = Cameras(c.model, cfg.cameras, cfg.image_height, cfg.image_width)
            images = c.cameras.render(c.data)
        return Observation(images, self.qpos(), self.instruction, self.t, self.keypoints())

    def close(self) -> None:
        for c in self._compiled.values():
            if c.cameras is not None:
                c.cameras.close()
        self._compiled.clear()
        self._c = None


def task_scenes(config: SceneConfig, tasks: tuple[str, ...] = ()) -> list[FoldingScene]:
    """One scene per task of `tasks` (default: the config's own), in that order, the config otherwise alike."""
    return [FoldingScene(replace(config, task=t)) for t in tasks or (config.task,)]
