"""The operator UI in a real headless Chromium (Debian's `chromium`, driven by playwright): live camera feeds
that fit a 1280x720 window, the task selector switching garment at the next episode, Take over flips the
gate, dragging a gizmo moves the arm, Release hands back, a second client only watches (and is promoted when
the operator leaves), the dataset holds exactly the gated frames, and Close round & train
switches to the policy trained on them.
HGDAGGER_SCREENSHOT=PATH also saves the screenshot there."""

import os
import shutil
import threading
import time

import mujoco
import numpy as np
import pytest

from hgdagger.demos import record_demos
from hgdagger.scene import FoldingScene, SceneConfig, get_task
from hgdagger.store import Dataset
from hgdagger.training import untrained_checkpoint
from ui.app import OperatorApp, ServeConfig

CHROMIUM = shutil.which("chromium")
pytestmark = pytest.mark.skipif(CHROMIUM is None,
                                reason="Debian's chromium is missing (apt-get install chromium; see README)")
# Camera images a quarter of the default's pixels: the feeds and the training behave the same, in less time.
# Episodes end only when the test resets them: a towel episode that reached the task's 20 s while the test
# waited for a line about it (on a busy machine) took that line with it.
SCENE = SceneConfig(image_height=120, image_width=160, time_limit=600.0)
ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]


def wait_for(predicate, timeout=120.0, what="condition"):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def press(control) -> None:
    """Click a panel control as a person would, scrolled to the middle of the panel first: scrolled only just
    into view, it can sit under another element of the panel, which then takes the click (seen on a busy
    machine)."""
    control.evaluate("el => el.scrollIntoView({block: 'center'})")
    control.click()


def rotation(wxyz) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(wxyz, float))
    return m.reshape(3, 3)


def project(camera, point) -> np.ndarray:
    """Pixel of a world point in the client's canvas (viser cameras: OpenCV convention, P_world = R p + t)."""
    p = rotation(camera.wxyz).T @ (np.asarray(point) - camera.position)
    f = (camera.image_height / 2) / np.tan(camera.fov / 2)
    return np.array([camera.image_width / 2 + f * p[0] / p[2], camera.image_height / 2 + f * p[1] / p[2]])


@pytest.fixture
def app(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # checkpoints/<dataset>/ is relative to the working folder
    untrained_checkpoint(tmp_path / "ckpt")  # a real tiny policy (random weights) that stays near home
    record_demos(tmp_path / "towel", SCENE, 1, seed=0)  # round 0, for "Close round & train"
    holder, stop = {}, threading.Event()

    def run():  # the app is built and run on one thread (its renderer's GL context lives there)
        a = OperatorApp(ServeConfig(dataset=tmp_path / "towel", round=1, policy=str(tmp_path / "ckpt"),
                                    scene=SCENE, port=0, seed=50, train_steps=2))
        holder["app"] = a
        try:
            while not stop.is_set():
                a.run(seconds=0.5)
        finally:
            a.close()
            holder["closed"] = True

    def shutdown():
        stop.set()
        thread.join(timeout=300)
        assert holder.get("closed"), "the app did not close"

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    wait_for(lambda: "app" in holder, 120, "the app to start")
    holder["app"].shutdown = shutdown
    yield holder["app"]
    if not holder.get("closed"):
        shutdown()


def test_operator_ui_end_to_end(app, tmp_path):
    from playwright.sync_api import sync_playwright

    url = f"http://127.0.0.1:{app.server.get_port()}"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.set_default_timeout(300_000)  # playwright's 30 s per action: a busy machine needs more, a fault no less
        page.goto(url)
        page.wait_for_selector("#hgdagger-control", timeout=300_000)
        client = next(iter(app.server.get_clients().values()))
        wait_for(lambda: app.controls[client.client_id].gizmos, what="the operator's gizmos")

        # The three camera views in one picture, at the panel's top: all of it visible on a 1280x720 window.
        page.set_viewport_size({"width": 1280, "height": 720})
        assert page.get_by_text("top; below: left_wrist, right_wrist", exact=True).is_visible()
        wait_for(lambda: (box := page.locator("img[src^='blob:']").bounding_box()) is not None
                 and box["height"] >= 1.5 * SCENE.image_height and box["y"] >= 0
                 and box["y"] + box["height"] <= 720,
                 what="the camera views within a 1280x720 window")
        page.set_viewport_size({"width": 1400, "height": 900})
        # Updating (how fast is `bench session`'s question, not this test's).
        feeds = "els => els.filter(e => e.src.startsWith('blob:')).map(e => e.src)"
        seen = set()
        end = time.time() + 180  # generous: on a busy machine the software-rendering browser is slow, not wrong
        while time.time() < end and len(seen) < 10:
            seen.update(page.eval_on_selector_all("img", feeds))
            time.sleep(0.02)
        assert len(seen) >= 10, len(seen)

        # The policy's plan: each arm's next second drawn, redrawn as new chunks arrive, off by its checkbox.
        plan = app.plan
        wait_for(lambda: plan.redrawn >= 1 and all(h.visible for h in plan.handles.values()), what="the plan")
        first, redrawn = {arm: p.copy() for arm, p in plan.paths.items()}, plan.redrawn
        wait_for(lambda: plan.redrawn >= redrawn + 2, what="the plan to follow new chunks")
        # The loop thread redraws while this one reads: each check is retried until one redraw is read whole.
        wait_for(lambda: all(np.allclose(h.points[0, 0], plan.paths[arm][0], atol=1e-5)  # the line is the path
                             for arm, h in plan.handles.items()), what="the drawn line to be the plan's path")
        assert all(not np.array_equal(plan.paths[arm], first[arm]) for arm in first)  # it moved with new chunks
        # How sure it is: four more noise draws of each chunk drawn thin beside it, their spread in the panel.
        wait_for(lambda: plan.spread is not None and all(h.visible for h in plan.spread_handles.values())
                 and all(len(h.points) == plan.draws * (len(plan.paths[arm]) - 1) and plan.spread[arm] > 0
                         for arm, h in plan.spread_handles.items()), what="the plan's other draws")
        readout = page.get_by_text("Plan spread, next second:")
        readout.wait_for(timeout=120_000)
        assert "left" in readout.inner_text() and " cm" in readout.inner_text()
        press(page.get_by_text("Show the policy's plan"))
        wait_for(lambda: not app.show_plan.value and not any(h.visible for h in plan.handles.values()),
                 what="the plan to be hidden")
        assert app.session.policy.spread_draws == 0 and not any(h.visible for h in plan.spread_handles.values())
        readout.wait_for(state="hidden", timeout=120_000)
        press(page.get_by_text("Show the policy's plan"))
        wait_for(lambda: app.show_plan.value, what="the plan to be shown again")

        # A second client only watches.
        watcher = browser.new_page(viewport={"width": 1000, "height": 700})
        watcher.set_default_timeout(300_000)
        watcher.goto(url)
        watcher.wait_for_selector("text=Watching", timeout=300_000)
        assert watcher.get_by_role("button", name="Take over (T)").is_disabled()
        watcher.get_by_role("button", name="Take over (T)").click(force=True)
        time.sleep(0.5)
        assert not app.session.gate

        # The task selector: the shirt comes with the next episode (the reset), the towel's episode runs on.
        towel_vertices = len(app.view.cloth.vertices)
        selector = page.get_by_role("combobox")
        assert selector.input_value() == "towel"
        press(selector)
        page.get_by_role("option", name="shirt").click()
        wait_for(lambda: app.session.task == "shirt", what="the task switch")
        assert app.session.scene.task.name == "towel"
        page.wait_for_selector("text=next episode: shirt", timeout=120_000)
        texts = "els => els.map(e => e.value)"
        wait_for(lambda: get_task("shirt").instruction in page.eval_on_selector_all("input", texts),
                 what="the shirt's own instruction")
        wait_for(lambda: watcher.get_by_role("combobox").input_value() == "shirt", what="the watcher to see it")
        episode = app.session.status().episode
        press(page.get_by_role("button", name="Reset (N)"))  # a fresh episode
        wait_for(lambda: app.session.status().episode > episode, what="the reset")
        assert app.scene.task.name == "shirt"
        wait_for(lambda: app.view.scene is app.scene and len(app.view.cloth.vertices) == len(app.scene.cloth())
                 != towel_vertices,
                 what="the shirt in the 3D view")
        page.wait_for_selector("text=Task shirt, stage 1 of 2", timeout=120_000)
        press(page.get_by_role("button", name="Take over (T)"))
        wait_for(lambda: app.session.gate, what="the gate to flip")
        wait_for(lambda: not any(h.visible for h in app.plan.handles.values()), what="the plan hidden: a human drives")
        page.wait_for_selector("#hgdagger-control[data-gate='1']", timeout=120_000)

        # Drag the left gizmo along its first axis (the gripper's x points down): the target and the arm follow.
        gizmo = app.controls[client.client_id].gizmos["left"]
        centre, axis = np.array(gizmo.position), rotation(gizmo.wxyz)[:, 0]
        start_pinch = app.scene.pinch("left")
        a, b = project(client.camera, centre), project(client.camera, centre + axis * 0.06)
        direction = (b - a) / np.linalg.norm(b - a)
        page.mouse.move(*b)
        page.mouse.down()
        for k in range(1, 9):
            page.mouse.move(*(b + direction * 5 * k))
        page.mouse.up()
        wait_for(lambda: np.linalg.norm(app.operator.targets["left"].position - centre) > 0.02, what="the target")
        target = app.operator.targets["left"].position.copy()
        wait_for(lambda: np.linalg.norm(app.scene.pinch("left") - start_pinch) > 0.02, what="the arm to move")
        moved = app.scene.pinch("left") - start_pinch
        assert np.dot(moved, target - centre) > 0  # towards the dragged target
        page.screenshot(path=str(tmp_path / "operator-ui.png"))
        if os.environ.get("HGDAGGER_SCREENSHOT"):
            shutil.copy(tmp_path / "operator-ui.png", os.environ["HGDAGGER_SCREENSHOT"])

        page.keyboard.press("r")  # Release, by its hotkey
        wait_for(lambda: not app.session.gate, what="the release")
        page.wait_for_selector("#hgdagger-control[data-gate='0']", timeout=120_000)
        human = app.session.status().round_human_steps

        # Close round & train: round 1 is sealed and trained on; the session goes on with the new policy.
        press(page.get_by_role("button", name="Close round & train"))
        wait_for(lambda: app.session.round == 2, 300, "the new policy")
        assert app.session.policy.name.endswith("round_001")
        page.wait_for_selector("text=round 1 trained", timeout=120_000)

        # The operator's browser closes: the watcher is promoted and may take over.
        page.close()
        take_over = watcher.get_by_role("button", name="Take over (T)")
        wait_for(take_over.is_enabled, what="the watcher's promotion")
        browser.close()

    app.shutdown()  # closing the app commits the round
    dataset = Dataset.open(app.config.dataset)
    assert dataset.info(1).status == "sealed"
    table = dataset.episode_table(1)
    reader = dataset.reader(1)
    assert reader.frames == int(table["human_steps"].sum()) == human > 0
    assert int(table["takeovers"].sum()) == len(reader.segments()) == 1
    actions = reader.read("action")
    assert np.ptp(actions[:, :6], axis=0).max() > 0.05  # the recorded frames carry the dragged arm's motion
    # The takeover was in a shirt episode: it is recorded under the shirt's task, with the shirt's keypoints.
    shirt = dataset.schema.tasks.index(get_task("shirt").instruction)
    taken = table["takeovers"] > 0
    assert table["task_index"][taken].tolist() == [shirt] and reader.segments()[0, 4] == shirt
    assert dataset.schema.tasks[dataset.episode_table(0)["task_index"][0]] == get_task("towel").instruction
    scene = FoldingScene(SceneConfig(task="shirt", cameras=()))
    scene.reset(int(table["seed"][taken][0]))
    assert np.allclose(reader.read("observation.keypoints")[0], scene.keypoints().reshape(-1), atol=0.05)
