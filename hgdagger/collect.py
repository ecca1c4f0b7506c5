"""`hgdagger collect`: the gated session without a browser, the simulated operator taking over.

Runs as fast as the machine allows (not paced to real time). The policy's chunks run in the executor's
`sync` mode by default, so a collection is reproducible from its seed; `rtc` runs inference on its thread
as in the browser session.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from hgdagger.demos import schema_for
from hgdagger.errors import UsageError
from hgdagger.operators import GatingConfig, ScriptedOperator
from hgdagger.operators.discrepancy import GATES, DiscrepancyConfig, DiscrepancyOperator
from hgdagger.policy_controller import load_policy
from hgdagger.report import intervention_summary
from hgdagger.rounds import next_seed
from hgdagger.scene import FoldingScene, SceneConfig
from hgdagger.session import Session
from hgdagger.store import Dataset, Recorder


def simulated_operator(gate: str, config: SceneConfig, gating: GatingConfig | None = None,
                       discrepancy: DiscrepancyConfig | None = None) -> ScriptedOperator:
    """The simulated operator of `gate`: 'failure' (steps in on evidence of failure) or 'discrepancy' (on the
    policy's departure from the expert's motion, the failure rules as backstop)."""
    if gate not in GATES:
        raise UsageError(f"unknown gate {gate!r}; valid: {', '.join(GATES)}.")
    if gate == "failure":
        return ScriptedOperator(gating, scene_config=config)
    return DiscrepancyOperator(discrepancy, gating, scene_config=config)


def collect(path: Path, config: SceneConfig, policy: str, round_number: int, episodes: int,
            seed: int | None = None, gating: GatingConfig | None = None, mode: str = "sync",
            progress: Callable[[dict], None] | None = None, gate: str = "failure",
            discrepancy: DiscrepancyConfig | None = None, tasks: tuple[str, ...] = ()) -> dict:
    """Run `episodes` gated episodes (seeds seed, seed+1, ...) into `round_number` of the dataset at `path`;
    by default the round's seeds go on after those of the episodes it already holds. Several `tasks` take
    turns, episode by episode, from the first (default: the config's task alone)."""
    seed = next_seed(path, round_number) if seed is None else seed
    operator = simulated_operator(gate, config, gating, discrepancy)
    dataset = Dataset.open_or_create(path, schema_for(config))
    controller = load_policy(policy, config, mode)
    tasks = tasks or (config.task,)
    session = None
    scene = FoldingScene(replace(config, task=tasks[0]))
    try:
        recorder = Recorder(dataset, round_number, policy=controller.name)
        session = Session(scene, controller, operator, recorder, seed=seed, round_number=round_number)
        try:
            driven = drive(session, operator, episodes, progress, tasks)
        finally:
            session.close()
    finally:
        (scene if session is None else session.scene).close()  # a change of task builds a new scene
    summary = intervention_summary(dataset.episode_table(round_number), config.control_hz)
    return {"dataset": str(path), "round": round_number, "policy": controller.name, "collected": episodes,
            "gate": gate, "threshold": operator.gate.threshold if gate == "discrepancy" else None,
            "takeover_reasons": dict(Counter(r for e in driven for r in e["takeovers"])),
            "given_up": sum(e["given_up"] for e in driven), "per_episode": driven, "round_totals": summary}


def drive(session: Session, operator: ScriptedOperator, episodes: int,
          progress: Callable[[dict], None] | None = None, tasks: tuple[str, ...] = ()) -> list[dict]:
    """Run `session` until `episodes` episodes have ended, the simulated operator deciding before every step;
    with `tasks`, episode k (the running one is 0) folds tasks[k % len(tasks)]. Returns, per episode, its
    seed, task, whether it folded, the operator's reason for each takeover and whether it gave it up."""
    driven: list[dict] = []
    reasons: list[str] = []  # of the episode under way
    if tasks:
        session.set_task(tasks[1 % len(tasks)])  # the episode after the running one
    while len(session.results) < episodes:
        done, scene = len(session.results), session.scene
        decision = operator.decide(scene, session.last_info, session.gate)
        if decision == "take_over":
            session.take_over()
            reasons.append(operator.reason)
        elif decision == "release":
            session.release()
        if decision == "give_up":
            session.mark_failure()  # ends the episode here; the next starts
        else:
            gate = session.gate
            operator.before_tick(scene, gate, session.policy)
            session.tick()
            operator.after_tick(session.last_action, gate)
        if len(session.results) > done:
            row = session.results[-1]
            driven.append({"seed": int(row["seed"]), "task": scene.task.name, "success": bool(row["success"]),
                           "takeovers": reasons, "given_up": decision == "give_up"})
            reasons = []
            if tasks:
                session.set_task(tasks[(len(driven) + 1) % len(tasks)])
            if progress is not None:
                progress(row)
    return driven
