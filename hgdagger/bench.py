"""Benchmarks: each measures a speed and its baseline in the same run and reports their ratio.

`sim`: real-time factor of the folding scene at 50 Hz, physics alone and physics plus three camera views,
replaying recorded expert folds (so every run simulates the same contacts), and the same with the
shipped, undecimated visual meshes.
"""

from __future__ import annotations

import platform
import resource
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from hgdagger.errors import UsageError, unknown_name
from hgdagger.experts import FoldingExpert
from hgdagger.scene.config import SceneConfig
from hgdagger.scene.garments import get_task
from hgdagger.scene.sim import FoldingScene


def machine() -> dict:
    import os

    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version()}


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _record(scene: FoldingScene, seed: int, seconds: float) -> list[tuple[int, list[np.ndarray]]]:
    """Expert episodes (seed, actions) until `seconds` of control are recorded."""
    expert = FoldingExpert(scene_config=scene.config)
    episodes: list[tuple[int, list[np.ndarray]]] = []
    total = 0
    while total < seconds * scene.config.control_hz:
        scene.reset(seed + len(episodes))
        expert.reset(scene)
        actions: list[np.ndarray] = []
        while total < seconds * scene.config.control_hz:
            actions.append(expert.action(scene))
            total += 1
            if scene.step(actions[-1]).done:
                break
        episodes.append((seed + len(episodes), actions))
    return episodes


def _replay(scene: FoldingScene, episodes: list[tuple[int, list[np.ndarray]]], render: bool) -> float:
    """Wall time of stepping (and, with `render`, observing) the recorded episodes again."""
    elapsed = 0.0
    for seed, actions in episodes:
        scene.reset(seed)
        if render:
            scene.observe()  # build the renderer outside the timed loop
        start = time.perf_counter()
        for a in actions:
            scene.step(a)
            if render:
                scene.observe()
        elapsed += time.perf_counter() - start
    return elapsed


def _physics_and_views(config: SceneConfig, seed: int, seconds: float) -> tuple[list, float, float]:
    """Expert episodes of `seconds` in the scene of `config`, and the wall times of replaying them without
    and with the views."""
    scene = FoldingScene(config)
    try:
        episodes = _record(scene, seed, seconds)
        return episodes, _replay(scene, episodes, render=False), _replay(scene, episodes, render=True)
    finally:
        scene.close()


def bench_sim(seconds: float = 10.0, seed: int = 0, config: SceneConfig | None = None, task: str = "towel") -> dict:
    """Real-time factors of physics alone and physics + three views over `seconds` of simulated time; for a
    task other than the towel, the towel's measured in the same run beside it."""
    config = replace(config or SceneConfig(), task=task)
    episodes, physics, full = _physics_and_views(config, seed, seconds)
    ticks = sum(len(actions) for _, actions in episodes)
    sim_time = ticks / config.control_hz
    towel = {}
    if task != "towel":
        towel_episodes, _, towel_full = _physics_and_views(replace(config, task="towel"), seed, seconds)
        towel_rtf = sum(len(a) for _, a in towel_episodes) / config.control_hz / towel_full
        towel = {"towel_physics_views_rtf": towel_rtf, "physics_views_rtf_over_towel": sim_time / full / towel_rtf,
                 "goal_over_towel": 0.8}
    # The same replay with the shipped (undecimated) visual meshes: what decimation buys.
    shipped = FoldingScene(replace(config, visual_keep=1.0))
    try:
        full_shipped = _replay(shipped, episodes, render=True)
    finally:
        shipped.close()
    return {
        "benchmark": "sim",
        "task": task,
        "sim_seconds": sim_time,
        "ticks": ticks,
        "episodes": len(episodes),
        "control_hz": config.control_hz,
        "views": list(config.cameras),
        "image_size": [config.image_height, config.image_width],
        "physics_rtf": sim_time / physics,
        "physics_views_rtf": sim_time / full,
        "views_cost_ratio": full / physics,
        "physics_views_rtf_shipped_meshes": sim_time / full_shipped,
        "decimation_speedup": full_shipped / full,
        "tick_ms_physics": 1000 * physics / ticks,
        "tick_ms_physics_views": 1000 * full / ticks,
        "goal_physics_views_rtf": 2.0,
        **towel,
        "peak_memory_mb": peak_memory_mb(),
        "machine": machine(),
    }


def _scene_images(config: SceneConfig, count: int) -> list[dict[str, np.ndarray]]:
    """Real camera frames from an expert fold (noise would not compress like the images we store)."""
    scene, expert = FoldingScene(config), FoldingExpert(scene_config=config)
    scene.reset(0)
    expert.reset(scene)
    frames = []
    try:
        while len(frames) < count:
            frames.append(scene.observe().images)
            if scene.step(expert.action(scene)).done:
                scene.reset(len(frames))
                expert.reset(scene)
    finally:
        scene.close()
    return frames


def bench_store(seconds: float = 6.0) -> dict:
    """Recorder write throughput with three 240x320 views, the control loop's stall at 50 Hz, and sampler
    random access against reading the same frames back through LeRobot (its export of the dataset)."""
    import tempfile
    from pathlib import Path

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hgdagger.demos import schema_for
    from hgdagger.scene.observation import Observation
    from hgdagger.store import Dataset, Recorder
    from hgdagger.store.lerobot_io import export_lerobot
    from hgdagger.store.sampler import ChunkSampler

    config = SceneConfig()
    hz = config.control_hz
    images = _scene_images(config, 100)
    action = np.zeros(14)
    with tempfile.TemporaryDirectory() as tmp:
        ds = Dataset.create(Path(tmp) / "bench", schema_for(config))
        # 1. Throughput: frames handed over as fast as the writer takes them, one long segment.
        n = int(seconds * hz * 2)
        start = time.perf_counter()
        with Recorder(ds, 0, policy="bench") as rec:
            rec.begin_episode(0, "fold the towel in half")
            for t in range(n):
                rec.add_step(Observation(images[t % len(images)], action, "", t / hz), action, gate=True)
            rec.end_episode(True, n / hz)
        write_fps = n / (time.perf_counter() - start)
        # 2. Stall: a paced 50 Hz loop, gated half of the time in segments of 1 s.
        ticks = int(seconds * hz)
        with Recorder(ds, 1, policy="bench") as rec:
            rec.begin_episode(1, "fold the towel in half")
            next_tick = time.perf_counter()
            for t in range(ticks):
                gate = (t // int(hz)) % 2 == 0
                rec.add_step(Observation(images[t % len(images)], action, "", t / hz), action, gate=gate)
                next_tick += 1 / hz
                time.sleep(max(0.0, next_tick - time.perf_counter()))
            rec.end_episode(True, ticks / hz)
        stalls_ms = np.array(rec.stats.stalls) * 1000
        # 3. Random access: our sampler against LeRobot reading its export of round 1.
        out = Path(tmp) / "lerobot"
        export_lerobot(ds, out, rounds=[1])
        sampler = ChunkSampler(ds, [1], horizon=50, seed=0)
        picks = np.random.default_rng(0).integers(0, len(sampler), 200)
        start = time.perf_counter()
        for i in range(0, len(picks), 8):
            sampler.get(sampler.index[picks[i:i + 8]])
        ours = len(picks) / (time.perf_counter() - start)
        lr = LeRobotDataset("local/bench", root=out, video_backend="pyav",
                            delta_timestamps={"action": [k / hz for k in range(50)]})
        start = time.perf_counter()
        for p in picks[:60]:
            lr[int(p)]
        theirs = 60 / (time.perf_counter() - start)
    return {
        "benchmark": "store",
        "views": list(config.cameras),
        "image_size": [config.image_height, config.image_width],
        "write_fps": write_fps,
        "write_goal_fps": 5 * hz,
        "write_ratio_to_control_rate": write_fps / hz,
        "stall_ms_p50": float(np.percentile(stalls_ms, 50)),
        "stall_ms_p99": float(np.percentile(stalls_ms, 99)),
        "stall_ms_max": float(stalls_ms.max()),
        "stall_goal_ms_p99": 2.0,
        "sampler_samples_per_s": ours,
        "lerobot_samples_per_s": theirs,
        "sampler_ratio": ours / theirs,
        "sampler_goal_ratio": 5.0,
        "peak_memory_mb": peak_memory_mb(),
        "machine": machine(),
    }


def bench_policy(seconds: float = 3.0) -> dict:
    """Tiny preset, H=50, 10 Euler steps, on the CPU: chunk latency, denoising time of the pruned expert
    against the full one on the same prefix, and training throughput, of the image lane and the state lane."""
    import torch

    from policy import PolicyConfig, VLAPolicy, flow_loss, get_preset, sample_actions
    from policy.flow import token_times

    torch.manual_seed(0)
    pruned, full = VLAPolicy(PolicyConfig()).eval(), VLAPolicy(PolicyConfig(expert="full")).eval()
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, 3, 240, 320, 3), dtype=torch.uint8, generator=g)
    state, text = torch.randn(1, 14, generator=g), ["fold the towel in half"]

    def timed(fn, min_runs: int = 5) -> float:
        fn()  # warm-up
        runs, start = 0, time.perf_counter()
        while runs < min_runs or time.perf_counter() - start < seconds:
            fn()
            runs += 1
        return (time.perf_counter() - start) / runs

    latency = timed(lambda: sample_actions(pruned, images, text, state))

    def denoise(policy) -> Callable[[], None]:
        with torch.no_grad():
            prefix = policy.backbone(images, text)
        x = torch.randn(1, policy.cfg.horizon, 14)

        def run() -> None:
            with torch.no_grad():
                context = policy.expert.context(prefix, state)
                for k in range(policy.cfg.denoise_steps):
                    t = torch.full((1,), 1.0 - k / policy.cfg.denoise_steps)
                    policy.expert(prefix, state, x, token_times(t, torch.zeros(1, dtype=torch.long), 50), context)
        return run

    t_pruned, t_full = timed(denoise(pruned)), timed(denoise(full))
    batch = 8

    def train_step(cfg: PolicyConfig, observation: torch.Tensor) -> Callable[[], None]:
        policy = VLAPolicy(cfg).train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

        def step() -> None:
            loss, _ = flow_loss(policy, observation, text * batch, torch.randn(batch, 14), torch.randn(batch, 50, 14),
                                torch.ones(batch, 50, dtype=torch.bool), torch.randint(0, 21, (batch,)))
            opt.zero_grad()
            loss.backward()
            opt.step()
        return step

    # The image lane (three 240x320 views) and the state lane (nine keypoints) train the same expert.
    t_step = timed(train_step(PolicyConfig(), torch.randint(0, 256, (batch, 3, 240, 320, 3), dtype=torch.uint8,
                                                            generator=g)), min_runs=3)
    state_cfg = get_preset("state")
    t_state = timed(train_step(state_cfg, torch.randn(batch, 3 * state_cfg.keypoints, generator=g)), min_runs=3)
    state_policy = VLAPolicy(state_cfg).eval()
    state_latency = timed(lambda: sample_actions(state_policy, torch.randn(1, 3 * state_cfg.keypoints), text, state))
    params = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    return {
        "benchmark": "policy",
        "preset": "tiny",
        "horizon": 50,
        "denoise_steps": 10,
        "torch_threads": torch.get_num_threads(),
        "chunk_latency_ms": 1000 * latency,
        "chunk_latency_goal_ms": 100.0,
        "denoise_ms_pruned": 1000 * t_pruned,
        "denoise_ms_full": 1000 * t_full,
        "pruned_over_full": t_pruned / t_full,
        "pruned_over_full_goal": 0.55,
        "train_samples_per_s": batch / t_step,
        "state_lane_train_samples_per_s": batch / t_state,
        "state_over_image_train_speed": t_step / t_state,
        "state_lane_chunk_latency_ms": 1000 * state_latency,
        "params_backbone": params(pruned.backbone),
        "params_expert_pruned": params(pruned.expert),
        "params_expert_full": params(full.expert),
        "peak_memory_mb": peak_memory_mb(),
        "machine": machine(),
    }


def bench_executor(seconds: float = 6.0) -> dict:
    """The three execution modes at 50 Hz against a simulated chunk policy with 100-300 ms latency: the
    largest action jump at chunk switches, and the longest the control loop waited in one tick."""
    from hgdagger.executor import ChunkExecutor, simulated_policy

    hz, horizon = 50.0, 50
    freqs = np.linspace(0.25, 0.5, 14)

    def trajectory(t: float) -> np.ndarray:
        return 0.5 * np.sin(2 * np.pi * freqs * t)

    out: dict = {"benchmark": "executor", "hz": hz, "horizon": horizon, "latency_s": [0.1, 0.3],
                 "chunk_error_rad": 0.05, "seconds_per_mode": seconds}
    for mode in ("sync", "naive", "rtc"):
        infer = simulated_policy(trajectory, horizon, hz, (0.1, 0.3), error=0.05, seed=1)
        ex = ChunkExecutor(infer, mode, horizon, low=-np.ones(14) * 3, high=np.ones(14) * 3, replan_every=10,
                           initial_delay=15, hz=hz)
        ticks, waits, prev, steps = int(seconds * hz), [], None, []
        start = time.perf_counter()
        for k in range(ticks):
            t0 = time.perf_counter()
            action = ex.step(k / hz)
            waits.append(time.perf_counter() - t0)
            if action is not None and prev is not None:
                steps.append(float(np.max(np.abs(action - prev))))
            prev = action
            time.sleep(max(0.0, start + (k + 1) / hz - time.perf_counter()))
        jumps = ex.stats.switch_jumps[1:]  # the first switch follows the initial wait
        out[mode] = {"max_switch_jump": max(jumps) if jumps else 0.0, "max_step": max(steps) if steps else 0.0,
                     "chunks": ex.stats.chunks, "max_tick_wait_ms": 1000 * max(waits),
                     "p99_tick_wait_ms": 1000 * float(np.percentile(waits, 99)),
                     "mean_delay_ticks": float(np.mean(ex.stats.delays)) if ex.stats.delays else 0.0}
    out["rtc_over_naive_jump"] = out["rtc"]["max_switch_jump"] / max(out["naive"]["max_switch_jump"], 1e-9)
    out["goal_rtc_over_naive_jump"] = 0.3
    out["peak_memory_mb"] = peak_memory_mb()
    out["machine"] = machine()
    return out


def bench_session(seconds: float = 20.0) -> dict:
    from hgdagger.bench_session import bench_session as run  # needs the UI and a browser

    return run(seconds)


def bench_chain(seconds: float = 15.0) -> dict:
    from hgdagger.bench_chain import bench_chain as run  # trains and evaluates both lanes

    return run(seconds)


BENCHMARKS: dict[str, Callable[..., dict]] = {"sim": bench_sim, "store": bench_store, "policy": bench_policy,
                                              "executor": bench_executor, "session": bench_session,
                                              "chain": bench_chain}


def run_benchmark(name: str, seconds: float | None = None, task: str | None = None) -> dict:
    """Run benchmark `name`; `seconds` shortens or lengthens the simulated time where it applies; `task`
    (sim only) measures that garment beside the towel."""
    if name not in BENCHMARKS:
        raise unknown_name("benchmark", name, BENCHMARKS)
    kwargs: dict = {} if seconds is None else {"seconds": seconds}
    if task is not None:
        if name != "sim":
            raise UsageError(f"--task applies to `bench sim` only, not `bench {name}`; drop it.")
        get_task(task)
        kwargs["task"] = task
    return BENCHMARKS[name](**kwargs)
