"""`hgdagger bench session`: the whole operator loop against real time, with one real browser connected.

The loop is `serve`'s: physics at 50 Hz, the three views, a tiny policy (random weights, same compute as a
trained one) in the RTC executor on its thread, the recorder (the operator takes over for 2 s of every 4, so
half the steps are written), the 3D mirror and the camera feed sent to one headless Chromium (software
WebGL, 1280x720). Reported: the real-time factor (simulated / wall seconds, the baseline being real time),
the control tick's work time, the frames per second each camera image showed in the browser (counted in the page)
against the rate sent, the server's CPU use and its peak memory; all with the policy's plan drawn, after a
first stretch of half the time without it (`real_time_factor_without_plan`: what drawing it costs).
"""

from __future__ import annotations

import resource
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hgdagger.errors import UsageError

BROWSER_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]
COUNT_FEED_UPDATES = """() => { window.__feeds = 0; new MutationObserver(ms => { for (const m of ms)
  if (m.attributeName === 'src') window.__feeds++; }).observe(document.body,
  {attributes: true, subtree: true, attributeFilter: ['src']}); }"""


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def bench_session(seconds: float = 20.0) -> dict:
    chromium = shutil.which("chromium")
    if chromium is None:
        raise UsageError("bench session needs Debian's chromium (apt-get install chromium); see the README.")
    from playwright.sync_api import sync_playwright

    from hgdagger.bench import machine, peak_memory_mb
    from hgdagger.scene import SceneConfig
    from hgdagger.training import untrained_checkpoint
    from ui.app import OperatorApp, ServeConfig

    tmp = Path(tempfile.mkdtemp(prefix="hgdagger-bench-"))
    untrained_checkpoint(tmp / "policy")
    holder: dict = {}
    ready, measure, done = threading.Event(), threading.Event(), threading.Event()

    def loop() -> None:  # built and run on one thread (the renderer's GL context lives there)
        app = OperatorApp(ServeConfig(dataset=tmp / "data", round=1, policy=str(tmp / "policy"),
                                      scene=SceneConfig(), port=0))
        holder["app"] = app
        ready.set()
        work = []
        original = app.step

        def timed(render: bool, mirror: bool = True) -> None:
            t0 = time.perf_counter()
            if app.ticks % 200 == 0:  # 2 s of policy, 2 s of operator
                app.commands.put(lambda s: s.release() if s.gate else s.take_over())
            original(render, mirror)
            if measure.is_set():
                work.append(time.perf_counter() - t0)

        app.step = timed
        try:
            app.run(stop=done)  # one paced loop: restarting it would forgive the lag at each restart
        finally:
            holder["work"] = work
            app.close()

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    ready.wait(300)
    app = holder["app"]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=BROWSER_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            page.goto(f"http://127.0.0.1:{app.server.get_port()}")
            page.wait_for_selector("#hgdagger-control", timeout=120_000)
            time.sleep(2.0)  # let the page settle
            page.evaluate(COUNT_FEED_UPDATES)
            # The same loop without the policy's plan drawn, then with it: its cost in one run.
            app.show_plan.value = False
            time.sleep(1.0)
            t0, ticks0 = time.perf_counter(), app.ticks
            time.sleep(seconds / 2)
            rtf_without_plan = (app.ticks - ticks0) / 50.0 / (time.perf_counter() - t0)
            app.show_plan.value, redrawn0 = True, app.plan.redrawn
            time.sleep(1.0)
            page.evaluate("() => { window.__feeds = 0; }")  # the observer counts on; start its count afresh
            t0, ticks0, frames0, cpu0 = time.perf_counter(), app.ticks, app.frames_sent, _cpu_seconds()
            measure.set()
            time.sleep(seconds)
            wall = time.perf_counter() - t0
            ticks, frames, cpu = app.ticks - ticks0, app.frames_sent - frames0, _cpu_seconds() - cpu0
            shown = page.evaluate("() => window.__feeds")
            plans = app.plan.redrawn - redrawn0
            browser.close()
    finally:
        done.set()
        thread.join(120)
    work = np.array(holder.get("work", [0.0])) * 1000
    hz = 50.0
    status = app.session.status()
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "machine": machine(),
        "seconds": round(wall, 2),
        "real_time_factor": ticks / hz / wall,
        "real_time_factor_without_plan": rtf_without_plan,
        "plan_redraws_per_s": plans / wall,
        "tick_work_ms_mean": float(work.mean()),
        "tick_work_ms_p99": float(np.percentile(work, 99)),
        "camera_fps_sent": frames / wall,
        "camera_fps_in_client": shown / wall,  # camera pictures (every view in one) shown per s
        "client_over_sent": shown / max(frames, 1),
        "human_steps_recorded": status.round_human_steps,
        "server_cpu_cores": cpu / wall,
        "peak_memory_mb": peak_memory_mb(),
    }
