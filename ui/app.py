"""`hgdagger serve`: the browser view of the folding scene, at http://127.0.0.1:8080 by default.

This version shows the scripted expert folding towel after towel (the 3D scene and the three camera
views, live); taking over from the browser comes with the gated session.
"""

from __future__ import annotations

import socket
import sys
import time

import viser

from hgdagger.errors import UsageError
from hgdagger.experts import FoldingExpert
from hgdagger.scene import FoldingScene, SceneConfig
from ui.scene_view import SceneView

CAMERA_FPS = 25.0


def check_port(host: str, port: int) -> None:
    """Raise a UsageError if `host:port` cannot be bound (viser would silently move to another port)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as e:
            raise UsageError(f"cannot listen on {host}:{port} ({e.strerror}); pass --port with a free port "
                             "or stop the program using it.") from None


def serve(host: str = "127.0.0.1", port: int = 8080, task: str = "towel", seed: int = 0,
          episodes: int | None = None) -> None:
    """Run the live view until interrupted (or for `episodes` episodes)."""
    config = SceneConfig(task=task)
    check_port(host, port)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: serving on {host}: the UI has no authentication; anyone who can reach this "
              "address can watch and control the robot.", file=sys.stderr)
    scene = FoldingScene(config)
    scene.reset(seed)
    server = viser.ViserServer(host=host, port=port, label="hgdagger")
    status = server.gui.add_markdown("starting")
    view = SceneView(server, scene)
    expert = FoldingExpert(scene_config=config)
    print(f"hgdagger: open http://{'localhost' if host == '127.0.0.1' else host}:{server.get_port()} "
          "(Ctrl+C stops)", flush=True)
    dt = 1.0 / config.control_hz
    episode = 0
    try:
        while episodes is None or episode < episodes:
            scene.reset(seed + episode)
            if not view.matches(scene):
                view.remove()
                view = SceneView(server, scene)
            expert.reset(scene)
            status.content = f"**episode {episode}** (seed {seed + episode}): the expert folds"
            next_tick, next_frame = time.perf_counter(), 0.0
            while True:
                info = scene.step(expert.action(scene))
                images = None
                if scene.t >= next_frame:
                    images = scene.observe().images
                    next_frame = scene.t + 1.0 / CAMERA_FPS
                view.update(scene, images)
                next_tick += dt
                time.sleep(max(0.0, next_tick - time.perf_counter()))
                if info.done:
                    break
            result = "folded" if info.outcome.success else f"failed ({info.failure})"
            status.content = f"**episode {episode}**: {result} at {info.t:.1f} s"
            episode += 1
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        scene.close()
