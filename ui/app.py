"""`hgdagger serve`: the browser operator, at http://127.0.0.1:8080 by default.

One control loop (this thread) runs the gated session at the control rate, paced to real time: it runs the
commands the browser queued, ticks the session, and every 1/`camera_fps` s sends the camera views and the 3D
mirror; the live panels refresh at `PANEL_HZ`. Viser's own threads only queue commands.
"""

from __future__ import annotations

import queue
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import viser

from hgdagger.demos import schema_for
from hgdagger.errors import UsageError
from hgdagger.operators import TeleopOperator
from hgdagger.policy_controller import load_policy
from hgdagger.rounds import next_seed, round_checkpoint
from hgdagger.scene import FoldingScene, SceneConfig
from hgdagger.session import Session
from hgdagger.store import Dataset, Recorder
from ui.controls import ClientControls
from ui.plan_view import PlanView
from ui.roles import OperatorRole
from ui.scene_view import SceneView

PANEL_HZ = 5.0
LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclass(frozen=True)
class ServeConfig:
    dataset: Path
    round: int
    policy: str  # 'expert', 'noisy-expert' or a checkpoint folder
    scene: SceneConfig
    host: str = "127.0.0.1"
    port: int = 8080
    seed: int | None = None  # of the first episode; None: the round's next (hgdagger.rounds.next_seed)
    camera_fps: float = 25.0
    scene_fps: float = 10.0  # the 3D mirror; without a GPU each of its frames costs the browser most
    executor: str = "rtc"
    train_steps: int = 1000  # of "Close round & train"
    plan: bool = True  # draw the policy's next second for each arm (a checkbox in the UI turns it off)

    def __post_init__(self) -> None:
        for name in ("camera_fps", "scene_fps"):
            if not 1.0 <= getattr(self, name) <= self.scene.control_hz:
                raise UsageError(f"{name.replace('_', '-')} must be between 1 and the control rate "
                                 f"({self.scene.control_hz:g} Hz).")


def check_port(host: str, port: int) -> None:
    """Raise a UsageError if `host:port` cannot be bound (viser would silently move to another port)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as e:
            raise UsageError(f"cannot listen on {host}:{port} ({e.strerror}); pass --port with a free port "
                             "or stop the program using it.") from None


class OperatorApp:
    """The session, the viser server and one `ClientControls` per browser; `run()` is the control loop."""

    def __init__(self, config: ServeConfig) -> None:
        check_port(config.host, config.port)
        self.config = config
        dataset = Dataset.open_or_create(config.dataset, schema_for(config.scene))
        policy = load_policy(config.policy, config.scene, mode=config.executor)
        scene = FoldingScene(config.scene)
        self.operator = TeleopOperator(config.scene)
        recorder = Recorder(dataset, config.round, policy=policy.name)
        seed = next_seed(config.dataset, config.round) if config.seed is None else config.seed
        self.session = Session(scene, policy, self.operator, recorder, seed=seed, round_number=config.round)
        self.where = f"`{config.dataset}` round {config.round}"
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.roles = OperatorRole()
        self.controls: dict[int, ClientControls] = {}
        self.server = viser.ViserServer(host=config.host, port=config.port, label="hgdagger")
        try:
            self.server.gui.configure_theme(control_width="large")
            self.server.gui.main_panel.dock_right()
            self.view = SceneView(self.server, self.scene)
            self.plan = PlanView(self.server, config.scene)
            self.show_plan = self.server.gui.add_checkbox("Show the policy's plan", initial_value=config.plan,
                                                          order=9)
            self.server.on_client_connect(self._connect)
            self.server.on_client_disconnect(self._disconnect)
        except BaseException:  # e.g. Ctrl+C while the scene is sent: the server's thread would keep us alive
            self.close()
            raise
        self.ticks = 0
        self.frames_sent = 0
        self.training: str | None = None  # what "Close round & train" is doing, while it runs
        self.last_training = ""

    @property
    def scene(self) -> FoldingScene:
        """The session's scene: another object after a change of garment (Session.set_task)."""
        return self.session.scene

    @property
    def url(self) -> str:
        host = "localhost" if self.config.host == "127.0.0.1" else self.config.host
        return f"http://{host}:{self.server.get_port()}"

    def _connect(self, client: viser.ClientHandle) -> None:
        controls = ClientControls(client, self.commands, self.where, self.session.instruction,
                                  close_round=lambda s: self.close_round_and_train(),
                                  task=self.session.scene.task.name)
        self.controls[client.client_id] = controls
        self._set_role(client.client_id, self.roles.connect(client.client_id))

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.controls.pop(client.client_id, None)
        promoted = self.roles.disconnect(client.client_id)
        if promoted is not None:
            self._set_role(promoted, True)

    def _set_role(self, client_id: int, operator: bool) -> None:
        """Show a client its role, on the loop thread; skipped for a client that has left by then (e.g. the
        watcher promoted when the operator's browser closed, closing a moment later itself)."""
        def show(session: Session) -> None:
            controls = self.controls.get(client_id)
            if controls is not None:
                controls.set_operator(operator, self.operator.poses(self.scene))

        self.commands.put(show)

    def step(self, render: bool, mirror: bool = True) -> None:
        """Run the queued commands, one tick, the camera feeds when `render`, the 3D mirror when `mirror`."""
        while True:
            try:
                self.commands.get_nowait()(self.session)
            except queue.Empty:
                break
        self.session.tick(render=render)
        self.ticks += 1
        self.plan.update(self.session.policy, self.show_plan.value and not self.session.gate)
        images = self.session.frame.images if render and self.session.frame is not None else None
        if images is not None or mirror:
            self.view.update(self.scene, images, mirror)
            self.frames_sent += images is not None

    def close_round_and_train(self) -> None:
        """Close the round, aggregate it in the background (progress in the panel), then switch the session to
        the new policy, recording into the next round. Runs on the loop thread (queued by the button)."""
        if self.training is not None or self.session.recorder is None:
            return
        n = self.session.close_round()
        self.training = f"closing round {n}"
        threading.Thread(target=self._train, args=(n,), name="hgdagger-aggregate", daemon=True).start()

    def _train(self, n: int) -> None:
        from hgdagger.rounds import aggregate, collection_round

        cfg = self.config
        steps = cfg.train_steps

        def progress(k: int, loss: float) -> None:
            self.training = f"training on rounds 0..{n}: step {k}/{steps}, loss {loss:.4f}"

        try:
            result = aggregate(cfg.dataset, n, steps=steps, progress=progress,
                               from_scratch=not (round_checkpoint(cfg.dataset, n - 1) / "model.safetensors").exists())
            spec, note = result["checkpoint"], f"round {n} trained: now running {result['checkpoint']}"
        except Exception as e:  # noqa: BLE001 - shown to the operator; the session goes on
            spec, note = cfg.policy, f"could not train on round {n}: {e}"
        dataset = Dataset.open(cfg.dataset)
        policy = load_policy(spec, cfg.scene, mode=cfg.executor)
        round_number = collection_round(dataset)
        seed = next_seed(cfg.dataset, round_number)  # read here, on the training thread, not in the control loop

        def switch(session: Session) -> None:
            session.switch(policy, Recorder(dataset, round_number, policy=policy.name), round_number, seed=seed)
            self.where = f"`{cfg.dataset}` round {round_number}"
            for controls in self.controls.values():
                controls.where = self.where
            self.training, self.last_training = None, note

        self.commands.put(switch)

    def refresh_panels(self) -> None:
        status = self.session.status()
        poses = self.operator.poses(self.scene)
        training = self.training or self.last_training
        for controls in list(self.controls.values()):
            controls.update(status, self.roles.holder, poses, training)

    def run(self, seconds: float | None = None, stop: threading.Event | None = None) -> None:
        """The control loop, paced to real time, until interrupted, `stop` is set or `seconds` have passed."""
        dt = 1.0 / self.config.scene.control_hz
        frame_every = max(1, round(self.config.scene.control_hz / self.config.camera_fps))
        mirror_every = max(1, round(self.config.scene.control_hz / self.config.scene_fps))
        panel_every = max(1, round(self.config.scene.control_hz / PANEL_HZ))
        start = next_tick = time.perf_counter()
        while (seconds is None or time.perf_counter() - start < seconds) and not (stop and stop.is_set()):
            self.step(render=self.ticks % frame_every == 0, mirror=self.ticks % mirror_every == 0)
            if self.ticks % panel_every == 0:
                self.refresh_panels()
            next_tick += dt
            lag = next_tick - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
            elif lag < -0.25:  # far behind (e.g. a stall): carry on from now rather than rush to catch up
                next_tick = time.perf_counter()

    def close(self) -> None:
        self.server.stop()
        self.session.close()
        self.scene.close()


def serve(config: ServeConfig, note: str = "") -> None:
    """Open the operator UI and run until Ctrl+C; what was recorded is committed on the way out."""
    if config.host not in LOOPBACK:
        print(f"warning: serving on {config.host}: the UI has no authentication; anyone who can reach this "
              "address can watch and control the robot.", file=sys.stderr)
    try:
        app = OperatorApp(config)
    except KeyboardInterrupt:
        print(f"hgdagger: stopped while starting; round {config.round} of {config.dataset} is as it was", flush=True)
        return
    print(f"hgdagger: open {app.url}  (policy {app.session.policy.name}; recording into round {config.round} of "
          f"{config.dataset}; Ctrl+C stops){note}", flush=True)
    try:
        app.run()
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        print(f"hgdagger: round {config.round} of {config.dataset} committed "
              f"({app.session.status().round_human_steps} human steps in the round)", flush=True)
