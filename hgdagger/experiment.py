"""`hgdagger experiment`: the whole HG-DAgger loop headless, with the simulated operator, and a BC baseline.

demos (round 0) -> aggregate 0 (behaviour cloning) -> eval -> for each round r = 1..R: collect with the
round r-1 policy -> aggregate r -> eval -> report. The baseline gets the same expert-labelled frames as
extra demonstrations instead (its own dataset `<name>-bc`: a copy of the chain's demonstrations, checked
against their sealed hash, then more expert episodes until it holds as many frames as round 0 plus every
intervention round). Like the DAgger chain it starts from round 0's checkpoint and trains as many steps as
the chain's later rounds together, so the two differ only in where the extra expert labels come from (more
demonstrations, or takeovers of the policy's own rollouts). Steps already done (a round that exists, a
checkpoint that exists) are kept, so an interrupted experiment continues where it stopped.

`reports/<name>/phases.json` keeps, per round, the seconds each phase (collect, train, eval) ran and what the
simulated operator did in the collection (its takeover reasons, the episodes it gave up, both also episode by
episode), added up over the runs of a resumed experiment (a run killed mid-phase leaves that part of the phase
uncounted).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from hgdagger.demos import record_demos
from hgdagger.errors import UsageError
from hgdagger.evaluate import evaluate_checkpoint
from hgdagger.operators.discrepancy import GATES, DiscrepancyConfig
from hgdagger.operators.scripted import GatingConfig
from hgdagger.report import baseline_report, fitted, report_conditions, round_report, write_report
from hgdagger.rounds import (
    CONTINUE_LR,
    FRESH_LR,
    aggregate,
    baseline_dataset,
    collection_seed,
    finished,
    interrupted,
    load_evaluation,
    report_root,
    round_checkpoint,
)
from hgdagger.scene import SceneConfig, get_task
from hgdagger.store import Dataset
from hgdagger.store.schema import read_json, write_json

CHAIN_SEEDS = 1000  # chain k demonstrates from seed + 1000 k and collects round r from 10,000 r + 1000 k
MAX_CHAINS = 5  # chain 4's demonstrations end before the held-out seeds start at 5000
CALIBRATION_OFFSET = CHAIN_SEEDS // 2  # chain k calibrates its gate from seed + 1000 k + 500


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    dataset: Path
    rounds: int = 4
    demo_episodes: int = 60
    episodes_per_round: int = 20
    bc_steps: int = 6000  # round 0's behaviour cloning
    round_steps: int = 1500  # each later round continues from the previous checkpoint this many steps
    rounds_from_scratch: bool = False  # each round (and BC) trains a fresh policy for bc_steps instead
    batch_size: int = 8
    draws: int = 1  # flow noise draws per sample (policy.train.TrainConfig.draws)
    eval_episodes: int = 20
    eval_seed: int = 5000  # held out: demonstrations use seeds from `seed`, round r collects from 10,000 r
    seed: int = 0
    intervention_weight: float = 1.0
    failed_weight: float = 1.0  # of frames of episodes that did not fold, in the chain and the baseline alike
    balance_tasks: bool = False  # every task's frames drawn as often as another's (ChunkSampler), both alike
    baseline: bool = True
    image_size: tuple[int, int] = (240, 320)
    time_limit: float | None = None  # s per episode; None: the task's own
    preset: str = "tiny"  # the policy; 'state' is the low-dimensional lane, run without rendering any camera
    gate: str = "failure"  # the simulated operator's gate (collect.simulated_operator)
    calibration_episodes: int = 10  # the discrepancy gate's round-0 rollouts that set its threshold
    gate_quantile: float = 0.95  # the threshold is this quantile of round 0's discrepancy on its own folds
    gate_gripper_scale: float = 0.1  # m of discrepancy per unit of gripper opening (DiscrepancyConfig)
    gate_release_holding: bool = False  # the discrepancy gate hands back mid-carry too (DiscrepancyConfig)
    gate_release_subtask: bool = False  # the discrepancy gate hands back once the sub-task taken over in is done
    gate_near: float = 0.0  # m; > 0: the discrepancy gate weighs departures by the aim's nearness (DiscrepancyConfig)
    gate_lag: float = 0.0  # s; > 0: the discrepancy gate lets the policy run this far behind or ahead on the same path
    gate_early_release: float = 0.0  # m; > 0: the discrepancy gate takes over a plan letting go this far short
    hands_resync: float = 0.0  # m; > 0: the operator's hands resynchronise at a takeover (GatingConfig.resync)
    chain: int = 0  # which of several independent chains this is: its seeds are its own (CHAIN_SEEDS apart)
    tasks: tuple[str, ...] = ("towel",)  # several: mixed in every round, seed by seed (record_demos, collect)
    round0_from: Path | None = None  # start from this experiment's round 0 (demonstrations, checkpoint, evaluation)

    def __post_init__(self) -> None:
        counts = ("rounds", "demo_episodes", "episodes_per_round", "bc_steps", "round_steps", "batch_size",
                  "draws", "eval_episodes", "calibration_episodes")
        bad = [name for name in counts if getattr(self, name) < 1]
        if bad:
            raise UsageError(f"experiment: {', '.join(bad)} must be at least 1.")
        if self.gate_gripper_scale <= 0 or min(self.hands_resync, self.gate_near, self.gate_lag,
                                                self.gate_early_release) < 0:
            raise UsageError("experiment: --gate-gripper-scale must be positive, --hands-resync, --gate-near, "
                             "--gate-lag and --gate-early-release 0 or more.")
        if not 0 < self.gate_quantile < 1:
            raise UsageError(f"--gate-quantile {self.gate_quantile:g} is outside (0, 1); give e.g. 0.95 or 0.99.")
        if self.intervention_weight <= 0 or self.failed_weight < 0 or min(self.seed, self.eval_seed) < 0:
            raise UsageError("experiment: the intervention weight must be positive, the failed weight and seeds "
                             "non-negative.")
        if self.gate not in GATES:
            raise UsageError(f"unknown gate {self.gate!r}; valid: {', '.join(GATES)}.")
        if not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise UsageError(f"experiment: tasks {list(self.tasks)} must name at least one task, each once.")
        for task in self.tasks:
            get_task(task)
        collected = self.episodes_per_round * len(self.tasks)  # a round's episodes: one seed each
        if not 0 <= self.chain < MAX_CHAINS or max(self.demo_episodes, collected) > CHAIN_SEEDS:
            raise UsageError(f"experiment: at most {MAX_CHAINS} chains of at most {CHAIN_SEEDS} episodes a round.")
        if self.gate == "discrepancy" and max(self.demo_episodes, self.calibration_episodes) > CALIBRATION_OFFSET:
            raise UsageError(f"experiment: the discrepancy gate takes at most {CALIBRATION_OFFSET} demonstrations "
                             f"and {CALIBRATION_OFFSET} calibration episodes (their seeds lie side by side).")
        held = self.held_out()
        planned = {"the demonstrations": range(self.demo_seed(), self.demo_seed() + self.demo_episodes)}
        planned |= {f"round {r}'s collection": range(self.collection_seed(r),
                                                      self.collection_seed(r) + collected)
                    for r in range(1, self.rounds + 1)}
        if self.gate == "discrepancy":
            planned["the gate's calibration"] = range(self.calibration_seed(),
                                                      self.calibration_seed() + self.calibration_episodes)
        for what, seeds in planned.items():
            if max(seeds.start, held.start) < min(seeds.stop, held.stop):
                raise UsageError(f"experiment: the held-out seeds {held.start}-{held.stop - 1} overlap {what} "
                                 f"({seeds.start}-{seeds.stop - 1}); choose an --eval-seed outside them.")

    def held_out(self) -> range:
        """The evaluation seeds: the same for every chain, so that chains pool seed by seed."""
        return range(self.eval_seed, self.eval_seed + self.eval_episodes)

    def steps_of(self, r: int) -> int:
        """Training steps of round r's checkpoint."""
        return self.bc_steps if r == 0 or self.rounds_from_scratch else self.round_steps

    def baseline_steps(self) -> int:
        """The BC baseline's steps: a fresh policy's, or as many as the chain's continued rounds together."""
        return self.bc_steps if self.rounds_from_scratch else self.rounds * self.round_steps

    def demo_seed(self) -> int:
        return self.seed + CHAIN_SEEDS * self.chain

    def collection_seed(self, r: int) -> int:
        return collection_seed(r) + CHAIN_SEEDS * self.chain

    def calibration_seed(self) -> int:
        """The discrepancy gate's calibration rollouts: seeds the chain never demonstrates, collects or evaluates
        (the round-0 policy folds its own demonstrations' seeds more often than new ones)."""
        return self.demo_seed() + CALIBRATION_OFFSET


def chain_config(cfg: ExperimentConfig, k: int) -> ExperimentConfig:
    """Chain k of a several-chain experiment: into <dataset>-chain<k>, with that chain's seeds (and round 0 from
    chain k of `round0_from`)."""
    from hgdagger.chains import chain_path

    source = None if cfg.round0_from is None else chain_path(cfg.round0_from, k)
    return replace(cfg, dataset=chain_path(cfg.dataset, k), chain=k, round0_from=source)


def _copy_round_0(cfg: ExperimentConfig, log: PhaseLog, say) -> None:
    """Start the chain from `cfg.round0_from`'s round 0: its sealed demonstrations (hash-checked), its finished
    checkpoint with its evaluation and gate calibration, and its phase times (what round 0 cost, paid once)."""
    source = Path(cfg.round0_from)
    src_ckpt, out = round_checkpoint(source, 0), round_checkpoint(cfg.dataset, 0)
    src = Dataset.open(source) if (source / "dataset.json").exists() else None
    if src is None or 0 not in src.rounds() or src.info(0).status != "sealed" or not finished(src_ckpt):
        raise UsageError(f"--round0-from {source}: it has no finished round 0 (sealed demonstrations and a trained "
                         f"{src_ckpt}); run that experiment first.")
    ds = Dataset.open(cfg.dataset) if (cfg.dataset / "dataset.json").exists() else None
    if ds is not None and 0 in ds.rounds() and ds.info(0).hash != src.info(0).hash:
        raise UsageError(f"{cfg.dataset} holds a round 0 of its own; leave out --round0-from, or start a new dataset.")
    if ds is not None and 0 in ds.rounds() and finished(out):
        return  # copied by an earlier run
    say(f"round 0: copied from {source} ({src.info(0).episodes} demonstrations, {src_ckpt})")
    if not finished(out):
        staging = out.with_name(f"{out.name}.copying")
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(src_ckpt, staging)
        shutil.rmtree(out, ignore_errors=True)
        staging.rename(out)
    ds = Dataset.open_or_create(cfg.dataset, src.schema)
    if 0 in ds.rounds():  # copied by a run cut short before the checkpoint was copied
        return
    ds.copy_round(src, 0)
    Dataset.open(cfg.dataset).seal(0)
    phases = report_root(source) / "phases.json"
    if phases.exists():
        log.add(0, {k: v for k, v in read_json(phases, "experiment phase log").get("0", {}).items()
                    if k.endswith("_s")})


def _check_held_out(cfg: ExperimentConfig) -> None:
    """Refuse held-out seeds that an episode already recorded in the chain or its baseline was run with."""
    held = set(cfg.held_out())
    for path in (cfg.dataset, baseline_dataset(cfg.dataset)):
        if not (path / "dataset.json").exists():
            continue
        ds = Dataset.open(path)
        for r in ds.rounds():
            used = sorted(held.intersection(ds.episode_table(r)["seed"].tolist()))
            if used:
                raise UsageError(f"experiment: round {r} of {path} holds episodes of the held-out seeds "
                                 f"(seed {used[0]}, {len(used)} in all); choose an --eval-seed outside the "
                                 "seeds it was recorded with.")


def _evaluate(checkpoint: Path, cfg: ExperimentConfig, scene: SceneConfig, timed: AbstractContextManager,
              say) -> None:
    """Evaluate the checkpoint on the held-out seeds (timed) unless it already holds that evaluation."""
    from hgdagger.policy_controller import default_commit  # torch (seconds): imported once the input is checked

    limit = max(replace(scene, task=t).episode_task().time_limit for t in cfg.tasks)
    kept = load_evaluation(checkpoint, task=",".join(cfg.tasks), seed=cfg.eval_seed,
                           episodes=cfg.eval_episodes * len(cfg.tasks), image_size=[scene.image_height,
                                                                                    scene.image_width],
                           commit=default_commit(checkpoint), time_limit=limit)
    if kept is None:
        say(f"{checkpoint}: evaluating on {cfg.eval_episodes} held-out seeds" +
            (f" of each of {', '.join(cfg.tasks)}" if len(cfg.tasks) > 1 else ""))
        with timed:
            evaluate_checkpoint(checkpoint, scene, cfg.eval_episodes, cfg.eval_seed, tasks=cfg.tasks)


def _lineage_options(lineage: dict) -> dict[str, float | None]:
    """The training options a checkpoint's lineage records, by the names `_say_if_trained_otherwise` uses."""
    train, weights = lineage.get("train") or {}, lineage.get("weights") or {}
    later = [w for k, w in weights.items() if k != "0"]
    return {"steps": train.get("steps"), "batch size": lineage.get("batch_size"), "draws": train.get("draws", 1),
            "failed weight": lineage.get("failed_weight", 1.0), "intervention weight": later[-1] if later else None}


def _training_options(cfg: ExperimentConfig, steps: int, chain_round: int = 0) -> dict[str, float]:
    """What this run trains a checkpoint with, by the names of `_lineage_options` (the intervention weight
    only for the chain's rounds after the demonstrations)."""
    asked = {"steps": steps, "batch size": cfg.batch_size, "draws": cfg.draws, "failed weight": cfg.failed_weight}
    return asked | ({"intervention weight": cfg.intervention_weight} if chain_round > 0 else {})


def _say_if_trained_otherwise(checkpoint: Path, r: int, asked: dict[str, float], say) -> None:
    """A kept checkpoint is not trained again; say so when its lineage records other options than this run asks
    (a round with no takeover holds a copy of the previous round's checkpoint, which is not this run's to judge)."""
    lineage = read_json(checkpoint / "lineage.json", "checkpoint lineage")
    if str(r) not in lineage.get("rounds", {}):
        return
    had = _lineage_options(lineage)
    differ = [k for k, v in asked.items() if had.get(k) is not None and float(had[k]) != float(v)]
    if differ:
        say(f"keeping {checkpoint}, trained with {', '.join(f'{k} {had[k]:g}' for k in differ)}; this run asks "
            f"{', '.join(f'{k} {asked[k]:g}' for k in differ)}. Delete it to train it again.")


class PhaseLog:
    """Per round, the seconds of each phase and the operator's counts, saved after every phase."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rounds: dict[str, dict] = read_json(path, "experiment phase log") if path.exists() else {}

    @contextmanager
    def timed(self, r: int | str, phase: str) -> Iterator[None]:
        """Adds the seconds of the block to round r's `<phase>_s` when it finishes."""
        t0 = time.perf_counter()
        yield
        self.add(r, {f"{phase}_s": time.perf_counter() - t0})

    def add(self, r: int | str, counts: dict) -> None:
        """Adds numbers to numbers, counts per key to counts, lists (per episode) after the list kept."""
        entry = self.rounds.setdefault(str(r), {})
        for key, value in counts.items():
            if isinstance(value, dict):
                merged = entry.setdefault(key, {})
                for k, v in value.items():
                    merged[k] = merged.get(k, 0) + v
            else:
                entry[key] = entry.get(key, type(value)()) + value
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json(self.path, self.rounds)


def _bc_baseline(cfg: ExperimentConfig, scene: SceneConfig, frames: int, steps: int, log: PhaseLog, say) -> None:
    from hgdagger.training import train_on_rounds

    bc = baseline_dataset(cfg.dataset)
    ds = Dataset.open(bc) if (bc / "dataset.json").exists() else None
    if ds is None or 0 not in ds.rounds():
        say(f"baseline: the chain's demonstrations copied into {bc}")
        chain = Dataset.open(cfg.dataset)
        Dataset.open_or_create(bc, chain.schema).copy_round(chain, 0)
    # One more expert episode at a time, the tasks taking turns, seeds going on after the demonstrations'.
    held, n = cfg.held_out(), len(cfg.tasks)
    done = Dataset.open(bc).info(0).episodes
    seed = cfg.demo_seed() + done // n
    while Dataset.open(bc).info(0).frames < frames:
        seed = held.stop if seed in held else seed
        with log.timed("bc", "collect"):
            record_demos(bc, scene, 1, seed, tasks=(cfg.tasks[done % n],))
        done += 1
        if done % n == 0:
            seed += 1
    out = round_checkpoint(bc, 0)
    if finished(out):
        _say_if_trained_otherwise(out, 0, _training_options(cfg, steps), say)
    else:
        say(f"baseline: behaviour cloning on {Dataset.open(bc).info(0).frames} frames, {steps} more steps")
        if Dataset.open(bc).info(0).status == "open":
            Dataset.open(bc).seal(0)
        with log.timed("bc", "train"):
            fresh = cfg.rounds_from_scratch  # as the chain's rounds: a fresh policy, or round 0's continued
            train_on_rounds(bc, [0], out, preset=cfg.preset, steps=steps, batch_size=cfg.batch_size,
                            lr=FRESH_LR if fresh else CONTINUE_LR,
                            parent=None if fresh else round_checkpoint(cfg.dataset, 0),
                            failed_weight=cfg.failed_weight, draws=cfg.draws, resume=interrupted(out), seed=cfg.chain,
                            balance_tasks=cfg.balance_tasks)
    _evaluate(out, cfg, scene, log.timed("bc", "eval"), say)


def _gate_threshold(cfg: ExperimentConfig, scene: SceneConfig, log: PhaseLog, say) -> DiscrepancyConfig | None:
    """The discrepancy gate calibrated on the chain's round-0 policy (kept beside its checkpoint), or None for
    the failure gate."""
    if cfg.gate != "discrepancy":
        return None
    from hgdagger.operators.discrepancy import CALIBRATION, calibrate_threshold
    from hgdagger.policy_controller import PolicyController

    kept = round_checkpoint(cfg.dataset, 0) / "gate.json"
    gate = DiscrepancyConfig(quantile=cfg.gate_quantile, gripper_scale=cfg.gate_gripper_scale,
                             release_holding=cfg.gate_release_holding, release_subtask=cfg.gate_release_subtask,
                             near=cfg.gate_near, lag=cfg.gate_lag, early_release=cfg.gate_early_release)
    # A calibration copied with another experiment's round 0 is kept only if it measured the same way.
    found = read_json(kept, "gate calibration") if kept.exists() else {}
    measured = (found.get("rule"), found.get("quantile"), found.get("gripper_scale"),
                found.get("near", DiscrepancyConfig.near), found.get("lag", DiscrepancyConfig.lag), found.get("seed"))
    seed = cfg.calibration_seed()
    if measured != (CALIBRATION, gate.quantile, gate.gripper_scale, gate.near, gate.lag, seed):
        say(f"discrepancy gate: calibrating on {cfg.calibration_episodes} round-0 rollouts from unseen seeds "
            f"{seed}-{seed + cfg.calibration_episodes - 1} (quantile {gate.quantile:g})")
        with log.timed(0, "calibrate"):
            found = calibrate_threshold(PolicyController(round_checkpoint(cfg.dataset, 0)), scene,
                                        cfg.calibration_episodes, seed, gate, tasks=cfg.tasks)
        write_json(kept, found)
    return replace(gate, threshold=found["threshold"])


def scene_for(cfg: ExperimentConfig) -> SceneConfig:
    """The experiment's scene: the state lane renders no camera (it sees none)."""
    from policy import PolicyConfigError, get_preset  # torch (seconds): only once the input is checked

    try:
        lane = get_preset(cfg.preset).lane
    except PolicyConfigError as e:
        raise UsageError(str(e)) from None
    h, w = cfg.image_size
    return SceneConfig(task=cfg.tasks[0], image_height=h, image_width=w, time_limit=cfg.time_limit,
                       **({"cameras": ()} if lane == "state" else {}))


def run_chains(cfg: ExperimentConfig, chains: int, say: Callable[[str], None] = print) -> dict:
    """`chains` independent chains of `cfg` (chain k into <dataset>-chain<k>, with its own seeds and BC
    baseline), then their joint report in reports/<dataset>/ (hgdagger/chains.py)."""
    from hgdagger.chains import chains_report, write_chains_report

    start = time.perf_counter()
    configs = [chain_config(cfg, k) for k in range(chains)]  # all checked
    for k, chain in enumerate(configs):
        say(f"chain {k} of {chains}: {chain.dataset}")
        run_experiment(chain, say)
    report = chains_report(cfg.dataset, chains)
    files = write_chains_report(report, report_root(cfg.dataset))
    return {**report, "files": {k: str(v) for k, v in files.items()}, "wall_seconds": time.perf_counter() - start}


def run_experiment(cfg: ExperimentConfig, say: Callable[[str], None] = print) -> dict:
    path = cfg.dataset
    start = time.perf_counter()
    _check_held_out(cfg)
    scene = scene_for(cfg)
    from hgdagger.collect import collect  # torch (seconds): imported once the input is checked

    log = PhaseLog(report_root(path) / "phases.json")
    ds = Dataset.open(path) if (path / "dataset.json").exists() else None
    if cfg.round0_from is not None:
        _copy_round_0(cfg, log, say)
        _check_held_out(cfg)
    elif ds is None or 0 not in ds.rounds():
        say(f"round 0: {cfg.demo_episodes} expert demonstrations into {path}" +
            (f" for each of {', '.join(cfg.tasks)}" if len(cfg.tasks) > 1 else ""))
        with log.timed(0, "collect"):
            record_demos(path, scene, cfg.demo_episodes, cfg.demo_seed(), tasks=cfg.tasks)
    gate = None
    for r in range(cfg.rounds + 1):
        ds = Dataset.open(path)
        if r > 0 and (r not in ds.rounds() or ds.info(r).status == "open"):
            total = cfg.episodes_per_round * len(cfg.tasks)
            say(f"round {r}: collecting {total} episodes with the round {r - 1} policy")
            done = ds.info(r).episodes if r in ds.rounds() else 0
            if done < total:  # seeds from the chain's collection seed, after those already run; tasks in turn
                turn = done % len(cfg.tasks)
                with log.timed(r, "collect"):
                    got = collect(path, scene, str(round_checkpoint(path, r - 1)), r, total - done,
                                  seed=cfg.collection_seed(r) + done, gate=cfg.gate, discrepancy=gate,
                                  gating=GatingConfig(resync=cfg.hands_resync),
                                  tasks=cfg.tasks[turn:] + cfg.tasks[:turn])
                log.add(r, {k: got[k] for k in ("takeover_reasons", "given_up", "per_episode")})
        out, steps = round_checkpoint(path, r), cfg.steps_of(r)
        if finished(out):
            _say_if_trained_otherwise(out, r, _training_options(cfg, steps, chain_round=r), say)
        else:  # aggregate resumes a run that was cut short
            if r > 0 and Dataset.open(path).info(r).frames == 0:  # no takeover at all: nothing new to learn
                Dataset.open(path).seal(r)
                shutil.copytree(round_checkpoint(path, r - 1), out)
            else:
                say(f"round {r}: aggregate rounds 0..{r}, {steps} steps")
                with log.timed(r, "train"):
                    trained = aggregate(path, r, preset=cfg.preset, steps=steps, batch_size=cfg.batch_size,
                                        from_scratch=cfg.rounds_from_scratch,
                                        intervention_weight=cfg.intervention_weight, failed_weight=cfg.failed_weight,
                                        draws=cfg.draws, seed=cfg.chain, balance_tasks=cfg.balance_tasks)
                say(f"round {r}: {fitted(trained['fit'], r)}")
        _evaluate(out, cfg, scene, log.timed(r, "eval"), say)
        if r == 0:
            gate = _gate_threshold(cfg, scene, log, say)
    conditions = report_conditions(path)  # of the rounds' checkpoints: the baseline's evaluation adds none
    rows = round_report(path, conditions)
    result = {"config": {**asdict(cfg), "dataset": str(path),
                         "round0_from": None if cfg.round0_from is None else str(cfg.round0_from)},
              "rounds": rows, "phases": log.rounds,
              "gate_threshold": None if gate is None else gate.threshold}
    if cfg.baseline:
        frames = sum(row["frames"] for row in rows)
        _bc_baseline(cfg, scene, frames, cfg.baseline_steps(), log, say)
        result["bc_baseline"] = baseline_report(path, conditions)
    out = report_root(path)
    files = write_report(path, rows, out, result.get("bc_baseline"))
    result["files"] = {k: str(v) for k, v in files.items()}
    result["wall_seconds"] = time.perf_counter() - start
    write_json(out / "experiment.json", result)
    return result
