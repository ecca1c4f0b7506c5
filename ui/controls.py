"""One browser client's controls: who is in control, the buttons and hotkeys, the arm gizmos, the live panel.

The operator client gets working controls and one end-effector gizmo per arm; watchers see the same panel with
the controls disabled. Callbacks only queue plain session calls (`commands`), which the control loop runs
between ticks: the UI holds no control logic. Dragging a gizmo takes over if the policy is in control.
"""

from __future__ import annotations

import queue
from collections.abc import Callable

import mujoco
import numpy as np
import viser

from hgdagger.kinematics import MIN_HEIGHT
from hgdagger.scene import TASKS
from hgdagger.scene.mjcf import ARMS
from hgdagger.session import Session, SessionStatus

Command = Callable[[Session], None]
HOTKEYS = {"Take over": "T", "Release": "R", "Reset": "N", "Mark failure": "F",
           "Toggle left gripper": "Q", "Toggle right gripper": "E"}


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rotation, float).reshape(9))
    return q


def _rotation(wxyz) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(wxyz, float))
    return m.reshape(3, 3)


def banner(status: SessionStatus, operator: bool, holder: int | None) -> str:
    """HTML: a full-width red (human) or green (policy) bar saying who drives, and this client's role."""
    if status.gate:
        who, colour = "HUMAN in control" + (" — you drive the arms" if operator else ""), "#c62828"
    else:
        who, colour = "POLICY in control", "#2e7d32"
    role = "You hold the operator role." if operator else f"Watching: client {holder} holds the operator role."
    return (f'<div id="hgdagger-control" data-gate="{int(status.gate)}" style="background:{colour};color:white;'
            f'padding:10px 12px;border-radius:6px;font:600 20px sans-serif">{who}</div>'
            f'<div id="hgdagger-role" style="margin:6px 2px;font:14px sans-serif">{role}</div>')


def live_panel(status: SessionStatus, where: str) -> str:
    if status.round is None:
        where = "not recording (training)"
    rate = f"{status.intervention_rate:.1%}" if status.round_steps else "–"
    switch = f" (next episode: **{status.next_task}**)" if status.next_task != status.task else ""
    return "\n".join([
        f"**Round** {status.round if status.round is not None else '–'} → {where}  ",
        f"**Policy** `{status.policy}`  ",
        f"**Task** {status.task}, {status.stage}{switch}  ",
        f"**Episode** {status.episode} (seed {status.seed}) · **t** {status.t:5.1f} s · "
        f"**takeovers** {status.takeovers}  ",
        f"**This round** {status.round_episodes} episodes done · {status.round_takeovers} takeovers · "
        f"**intervention rate** {rate}  ",
        f"{status.last_episode}",
    ])


class ClientControls:
    def __init__(self, client: viser.ClientHandle, commands: queue.SimpleQueue, where: str, instruction: str,
                 close_round: Command, task: str = "towel") -> None:
        self.client, self.commands, self.where = client, commands, where
        self.operator = False
        self.gizmos: dict[str, viser.TransformControlsHandle] = {}
        self.dragging: set[str] = set()
        gui = client.gui
        self.banner = gui.add_html("connecting…", order=0)
        self.panel = gui.add_markdown("", order=1)
        with gui.add_folder("Control", order=2):
            self.buttons = {
                "Take over": gui.add_button("Take over (T)", color="red"),
                "Release": gui.add_button("Release (R)", color="green"),
                "Reset": gui.add_button("Reset (N)"),
                "Mark failure": gui.add_button("Mark failure (F)"),
                "Toggle left gripper": gui.add_button("Left gripper open/close (Q)"),
                "Toggle right gripper": gui.add_button("Right gripper open/close (E)"),
                "Close round & train": gui.add_button("Close round & train"),
            }
        actions: dict[str, Command] = {
            "Take over": lambda s: s.take_over(),
            "Release": lambda s: s.release(),
            "Reset": lambda s: s.reset(),
            "Mark failure": lambda s: s.mark_failure(),
            "Toggle left gripper": lambda s: self._toggle(s, "left"),
            "Toggle right gripper": lambda s: self._toggle(s, "right"),
            "Close round & train": close_round,
        }
        self.hotkeys = {}
        for name, button in self.buttons.items():
            button.on_click(self._queue_from(actions[name]))
            if name in HOTKEYS:
                self.hotkeys[name] = gui.add_command(name, hotkey=HOTKEYS[name])
                self.hotkeys[name].on_trigger(self._queue_from(actions[name]))
        with gui.add_folder("Task", order=3):
            self.task = gui.add_dropdown("Task", tuple(TASKS), initial_value=task,
                                         hint="The garment folded from the next episode on")
            self.task.on_update(self._queue_from(self._set_task))
            self.instruction = gui.add_text("Instruction", initial_value=instruction,
                                            hint="Applies from the next episode")
            self.instruction.on_update(self._queue_from(lambda s: s.set_instruction(self.instruction.value)))

    def _queue_from(self, command: Command):
        async def handler(_event) -> None:  # async: runs in order on the event loop, never blocks
            if self.operator:
                self.commands.put(command)
        return handler

    def _set_task(self, session: Session) -> None:
        session.set_task(self.task.value)
        self.instruction.value = session.instruction  # the new task's own, which the operator may reword

    @staticmethod
    def _toggle(session: Session, arm: str) -> None:
        session.take_over()
        target = session.operator.targets[arm]
        session.operator.grip(arm, 0.0 if target.opening > 0.5 else 1.0)

    def set_operator(self, operator: bool, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        self.operator = operator
        for button in self.buttons.values():
            button.disabled = not operator
        self.instruction.disabled = self.task.disabled = not operator
        if operator and not self.gizmos:
            for arm in ARMS:
                position, rotation = poses[arm]
                gizmo = self.client.scene.add_transform_controls(
                    f"/operator/{arm}_gripper", scale=0.12, position=position, wxyz=_wxyz(rotation),
                    translation_limits=((-0.8, 0.8), (-0.1, 1.2), (MIN_HEIGHT, 0.6)),
                )
                gizmo.on_update(self._on_drag(arm, gizmo))
                self.gizmos[arm] = gizmo
        elif not operator:
            for gizmo in self.gizmos.values():
                gizmo.remove()
            self.gizmos = {}

    def _on_drag(self, arm: str, gizmo: viser.TransformControlsHandle):
        async def handler(event) -> None:
            if not self.operator:
                return
            if event.phase == "start":
                self.dragging.add(arm)
                self.commands.put(lambda s: s.take_over())
            position, rotation = np.array(gizmo.position), _rotation(gizmo.wxyz)
            self.commands.put(lambda s: s.gate and s.operator.move(arm, position, rotation))
            if event.phase == "end":
                self.dragging.discard(arm)
        return handler

    def update(self, status: SessionStatus, holder: int | None,
               poses: dict[str, tuple[np.ndarray, np.ndarray]], training: str = "") -> None:
        self.banner.content = banner(status, self.operator, holder)
        if not self.operator and self.task.value != status.next_task:  # watchers see the operator's choice
            self.task.value = status.next_task
        self.panel.content = live_panel(status, self.where) + (f"  \n**Round & train:** {training}" if training else "")
        if not status.gate:  # the gizmos follow the arms until the operator grabs one
            for arm, gizmo in self.gizmos.items():
                if arm not in self.dragging:
                    position, rotation = poses[arm]
                    gizmo.position, gizmo.wxyz = position, _wxyz(rotation)
