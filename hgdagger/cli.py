"""The `hgdagger` command line. Every result-producing command takes --json.

Exit codes: 0 success, 2 bad input (one line on stderr naming what is wrong and how to mend it),
1 internal error (a traceback only with --debug).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from hgdagger.errors import HgdaggerError, UsageError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Human-gated DAgger for a flow-matching VLA folding cloth in MuJoCo.")
_state = {"debug": False}
DRAWS_HELP = "Flow noise draws per sample and backbone pass (more signal per step for a little more time)."
TASKS_HELP = ("Task name, or several comma-separated (towel,shirt): each seed then runs on every task in turn, "
              "and the figures come per task as well.")
TIME_LIMIT_HELP = "Seconds of simulated time an episode may run (default: the task's, 20 s for the towel)."
CAMERAS_HELP = ("Render and record the three cameras (--no-cameras: only the joint state and the keypoints, "
                "for the state lane; default: as the dataset was recorded).")
GATE_HELP = ("When the simulated operator steps in: 'failure' (on evidence of failure) or 'discrepancy' (when "
             "the policy's commanded motion departs from the expert's).")
RELEASE_HOLDING_HELP = ("The discrepancy gate hands back as soon as the policy agrees, even mid-grasp or mid-carry "
                        "(default: only at a rest point, no gripper holding).")
RELEASE_SUBTASK_HELP = ("The discrepancy gate hands back once the sub-task it took over in is finished (a grasp "
                        "once every arm at work carries, a carry once both grippers are empty) and the policy's "
                        "plans stay within the threshold.")
GATE_NEAR_HELP = ("m; > 0: the discrepancy gate weighs an arm's departure by how close the expert's arm is to "
                  "what it heads for (in full at the corner it grasps or lays, less in free space); 0: off.")
GATE_LAG_HELP = ("s; > 0: the discrepancy gate lets the policy run this far behind or ahead of the expert on the "
                 "same path (a slower reach is no departure); 0: off.")
EARLY_RELEASE_HELP = ("m; > 0: the discrepancy gate also takes over when the policy's plan lets go of a corner this "
                      "far or further from where the expert would lay it (e.g. 0.02); 0: off.")
PRESET_HELP = ("Policy preset: 'tiny' (the image lane), 'state' (the low-dimensional lane; renders no camera) or "
               "'state-wide' (that lane at the tiny width).")
BALANCE_HELP = "Draw every task's frames together as often as any other task's, whatever their counts."
FAILED_WEIGHT_HELP = ("Draw each frame of an episode that did not fold this many times as often as one of an "
                      "episode that did (0 leaves them out); 1 = plain.")


@app.callback()
def _main(debug: Annotated[bool, typer.Option(help="Show tracebacks for internal errors.")] = False) -> None:
    _state["debug"] = debug


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"image size {text!r} is not HEIGHTxWIDTH, e.g. 240x320.") from None
    return h, w


def _emit(result: dict, as_json: bool, render) -> None:
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        render(result)


@app.command("eval")
def eval_(
    policy: Annotated[str, typer.Option(help="'expert' (the scripted expert) or a checkpoint folder.")] = "expert",
    task: Annotated[str, typer.Option(help=TASKS_HELP)] = "towel",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes (per task).")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the first episode; episode i uses seed + i.")] = 0,
    crumple: Annotated[bool, typer.Option(
        help="Pleat the cloth and drop it from a height before each episode: it lies folded over on itself.")] = False,
    perturb: Annotated[float, typer.Option(min=0.0, help="Seconds of random arm motion before the policy.")] = 0.0,
    image_size: Annotated[str, typer.Option(help="Camera image HEIGHTxWIDTH.")] = "240x320",
    time_limit: Annotated[float | None, typer.Option(help=TIME_LIMIT_HELP)] = None,
    commit: Annotated[int | None, typer.Option(
        min=0, help="Planned actions a checkpoint keeps at each replan (0: redraw the whole chunk; "
                    "default: its longest trained RTC delay).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Run headless episodes; report success rate and mean completion time (failures count as the limit).

    A checkpoint's results are also kept in its folder (evaluations.json), where `hgdagger report` finds them.
    """
    from rich.progress import Progress

    from hgdagger.evaluate import evaluate, evaluate_checkpoint, evaluation_record
    from hgdagger.experts import FoldingExpert
    from hgdagger.scene import SceneConfig, parse_tasks

    if seed < 0:
        raise UsageError(f"seed {seed} is negative; use a seed >= 0.")
    tasks = parse_tasks(task)
    h, w = _image_size(image_size)
    config = SceneConfig(task=tasks[0], image_height=h, image_width=w, crumple=crumple, time_limit=time_limit)
    if policy != "expert" and not (Path(policy) / "model.safetensors").exists():
        raise UsageError(f"no checkpoint at {policy!r}; pass --policy expert or a checkpoint folder.")
    with Progress(transient=True, disable=as_json) as bar:
        job = bar.add_task(f"{policy} on {task}", total=episodes * len(tasks))
        advance = lambda r: bar.advance(job)  # noqa: E731
        if policy == "expert":
            summary = evaluate(config, lambda: FoldingExpert(scene_config=config), episodes, seed, perturb,
                               progress=advance, tasks=tasks)
            result = evaluation_record(policy, config, seed, perturb, summary)
        else:  # a checkpoint's figures are also kept in its folder
            result = evaluate_checkpoint(Path(policy), config, episodes, seed, perturb, progress=advance,
                                         commit=commit, tasks=tasks)
    if result.get("seeds_in_training"):
        print(f"hgdagger: warning: {result['seeds_in_training']} of these {episodes} seeds are those of episodes "
              f"{policy} trained on (its lineage.json names the rounds); for held-out figures pick a --seed "
              "outside them (demonstrations from 0, round n from 10,000 n).", file=sys.stderr)

    def render(r: dict) -> None:
        from hgdagger.stats import wilson_interval

        rows = [(task, r)] + (list(r["tasks"].items()) if len(r["tasks"]) > 1 else [])
        for k, (name, figures) in enumerate(rows):
            folded = round(figures["success_rate"] * figures["episodes"])
            low, high = wilson_interval(folded, figures["episodes"])
            limit = "each task's limit" if k == 0 and len(rows) > 1 else f"{figures['time_limit']:g} s"
            print(f"{policy} on {name}: success {figures['success_rate']:.0%} ({folded} of {figures['episodes']} "
                  f"episodes, 95 % interval {low:.0%}-{high:.0%}), mean completion time "
                  f"{figures['mean_completion_time']:.2f} s (failures count as {limit}), "
                  f"mean fold progress {figures['mean_progress']:.2f}")

    _emit(result, as_json, render)


def dataset_path(name: str) -> Path:
    """`--dataset NAME` is datasets/NAME; anything with a slash (or an existing folder) is a path."""
    if "/" in name or name.startswith(".") or Path(name).is_dir():
        return Path(name)
    return Path("datasets") / name


@app.command()
def demos(
    task: Annotated[str, typer.Option(help=TASKS_HELP)] = "towel",
    episodes: Annotated[int, typer.Option(min=1, help="Number of expert episodes (per task).")] = 20,
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "towel",
    seed: Annotated[int, typer.Option(min=0, help="Seed of the first episode.")] = 0,
    image_size: Annotated[str, typer.Option(help="Camera image HEIGHTxWIDTH.")] = "240x320",
    time_limit: Annotated[float | None, typer.Option(help=TIME_LIMIT_HELP)] = None,
    rerun: Annotated[Path | None, typer.Option(help="Also write one rerun .rrd per episode into this folder.")] = None,
    cameras: Annotated[bool | None, typer.Option("--cameras/--no-cameras", help=CAMERAS_HELP)] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Record the scripted expert's episodes as round 0 (demonstrations) of a dataset."""
    from rich.progress import Progress

    from hgdagger.demos import record_demos
    from hgdagger.scene import parse_tasks

    path = dataset_path(dataset)
    tasks = parse_tasks(task)
    config = _session_scene(tasks[0], image_size, path, time_limit, cameras)
    with Progress(disable=as_json) as bar:
        job = bar.add_task(f"demos -> {path}", total=episodes * len(tasks))
        rows = record_demos(path, config, episodes, seed, progress=lambda r: bar.advance(job), rerun=rerun,
                            tasks=tasks)
    result = {"dataset": str(path), "round": 0, "episodes": len(rows),
              "frames": int(sum(r["human_steps"] for r in rows)),
              "success_rate": sum(r["success"] for r in rows) / len(rows)}
    _emit(result, as_json, lambda r: print(f"recorded {r['episodes']} expert episodes ({r['frames']} frames, "
                                           f"{r['success_rate']:.0%} folded) into round 0 of {r['dataset']}"))


def _session_policy(policy: str | None, path: Path) -> str:
    """The policy a session runs: as given, else the newest aggregated checkpoint, else the noisy expert."""
    from hgdagger.experts.noisy import NAME
    from hgdagger.rounds import latest_checkpoint

    if policy is None:
        found = latest_checkpoint(path)
        if found is not None:
            return str(found)
        print(f"no trained policy for {path} yet (no checkpoints/{path.name}/round_NNN): the policy is the "
              f"scripted expert with drifting joint errors ({NAME}); `hgdagger aggregate` trains one from the "
              "recorded rounds.", file=sys.stderr)
        return NAME
    if policy not in ("expert", NAME) and not (Path(policy) / "model.safetensors").exists():
        raise UsageError(f"no checkpoint at {policy!r}; pass --policy expert, {NAME} or a checkpoint folder.")
    return policy


def _session_scene(task: str, image_size: str | None, path: Path, time_limit: float | None,
                   cameras: bool | None = None):
    """The scene of a session recording into `path`: its cameras (all three, or none) and their size are the
    dataset's unless given."""
    from hgdagger.scene import SceneConfig, get_task
    from hgdagger.scene.config import CAMERAS
    from hgdagger.store import Dataset

    get_task(task)
    schema = Dataset.open(path).schema if (path / "dataset.json").exists() else None
    if image_size is None:
        h, w = schema.image_size if schema is not None else (240, 320)
    else:
        h, w = _image_size(image_size)
    if cameras is None:
        cameras = schema is None or bool(schema.cameras)
    return SceneConfig(task=task, image_height=h, image_width=w, time_limit=time_limit,
                       cameras=CAMERAS if cameras else ())


def _session_round(round_number: int | None, path: Path, config) -> int:
    """The round a session records into: as given (1 or later, no gap), else `collection_round`."""
    from hgdagger.demos import schema_for
    from hgdagger.rounds import collection_round
    from hgdagger.store import Dataset

    ds = Dataset.open(path, schema_for(config)) if (path / "dataset.json").exists() else None
    rounds = ds.rounds() if ds is not None else []
    if round_number is None:
        return collection_round(ds) if rounds else 1
    if round_number < 1:
        raise UsageError("round 0 holds the demonstrations (`hgdagger demos`); collect into round 1 or later.")
    if round_number > max([0, *rounds]) + 1:
        raise UsageError(f"round {round_number} would leave a gap (the dataset's rounds: "
                         f"{', '.join(map(str, rounds)) or 'none'}); use --round {max([0, *rounds]) + 1}.")
    return round_number


@app.command()
def collect(
    operator: Annotated[str, typer.Option(help="Who takes over: 'scripted' (the simulated operator).")] = "scripted",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 10,
    round_number: Annotated[int | None, typer.Option("--round", help="Round to record into (default: the open "
                                                     "round after the demonstrations, else the next).")] = None,
    policy: Annotated[str | None, typer.Option(help="Checkpoint folder, 'expert' or 'noisy-expert' (default: "
                                               "the newest aggregated checkpoint, else noisy-expert).")] = None,
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "towel",
    task: Annotated[str, typer.Option(help="Task name, or several comma-separated (towel,shirt), taking turns "
                                      "episode by episode.")] = "towel",
    seed: Annotated[int | None, typer.Option(min=0, help="Seed of the first episode (default: round n's seeds "
                                             "start at 10,000 n and go on after the episodes it holds).")] = None,
    executor: Annotated[str, typer.Option(help="Chunk execution: sync (reproducible) or rtc (threaded).")] = "sync",
    image_size: Annotated[str | None, typer.Option(help="Camera image HEIGHTxWIDTH (default: the dataset's, "
                                                   "else 240x320).")] = None,
    time_limit: Annotated[float | None, typer.Option(help=TIME_LIMIT_HELP)] = None,
    cameras: Annotated[bool | None, typer.Option("--cameras/--no-cameras", help=CAMERAS_HELP)] = None,
    gate: Annotated[str, typer.Option(help=GATE_HELP)] = "failure",
    threshold: Annotated[float | None, typer.Option(help="The discrepancy gate's threshold, m (default: the "
                                                    "calibration beside round 0's checkpoint, else 0.05).")] = None,
    gate_release_holding: Annotated[bool, typer.Option(help=RELEASE_HOLDING_HELP)] = False,
    gate_release_subtask: Annotated[bool, typer.Option(help=RELEASE_SUBTASK_HELP)] = False,
    gate_near: Annotated[float | None, typer.Option(help=GATE_NEAR_HELP + " Default: the calibration's, else 0.")]
    = None,
    gate_lag: Annotated[float | None, typer.Option(help=GATE_LAG_HELP + " Default: the calibration's, else 0.")]
    = None,
    gate_early_release: Annotated[float, typer.Option(help=EARLY_RELEASE_HELP)] = 0.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """The gated session without a browser: the simulated operator takes over when the policy goes wrong."""
    from rich.progress import Progress

    from hgdagger.operators.discrepancy import GATES, DiscrepancyConfig

    if gate not in GATES:
        raise UsageError(f"unknown gate {gate!r}; valid: {', '.join(GATES)}.")
    if operator != "scripted":
        raise UsageError(f"unknown operator {operator!r}; `collect` runs the simulated operator: --operator scripted "
                         "(the browser operator is `hgdagger serve`).")
    if executor not in ("sync", "rtc"):
        raise UsageError(f"unknown executor mode {executor!r}; use sync or rtc.")
    from hgdagger.scene import parse_tasks

    path = dataset_path(dataset)
    tasks = parse_tasks(task)
    config = _session_scene(tasks[0], image_size, path, time_limit, cameras)
    n = _session_round(round_number, path, config)
    spec = _session_policy(policy, path)
    from hgdagger.rounds import round_checkpoint

    calibration = round_checkpoint(path, 0) / "gate.json"
    found = json.loads(calibration.read_text()) if calibration.exists() else {}
    # The threshold was measured with the calibration's weighting: the two go together unless both are given.
    threshold = float(found.get("threshold", DiscrepancyConfig.threshold)) if threshold is None else threshold
    near = float(found.get("near", DiscrepancyConfig.near)) if gate_near is None else gate_near
    lag = float(found.get("lag", DiscrepancyConfig.lag)) if gate_lag is None else gate_lag
    discrepancy = DiscrepancyConfig(threshold=threshold, near=near, lag=lag, release_holding=gate_release_holding,
                                    release_subtask=gate_release_subtask, early_release=gate_early_release)
    from hgdagger.collect import collect as run  # imports torch (seconds): only once the input is checked

    with Progress(disable=as_json) as bar:
        job = bar.add_task(f"collect round {n} -> {path}", total=episodes)
        result = run(path, config, spec, n, episodes, seed, mode=executor, progress=lambda r: bar.advance(job),
                     gate=gate, discrepancy=discrepancy, tasks=tasks)

    def render(r: dict) -> None:
        t = r["round_totals"]
        print(f"round {r['round']} of {r['dataset']}: {r['collected']} episodes collected with {r['policy']}; the "
              f"round's intervention rate {t['intervention_rate']:.1%} ({t['human_steps']} of {t['steps']} steps), "
              f"{t['takeovers_per_episode']:.2f} takeovers per episode, {t['success_rate']:.0%} folded")

    _emit(result, as_json, render)


dataset_app = typer.Typer(help="Inspect and check datasets.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")


@dataset_app.command("info")
def dataset_info(
    dataset: Annotated[str, typer.Argument(help="Dataset name (under datasets/) or path.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """List the rounds: status, frames, segments, episodes, collecting policy, content hash."""
    from dataclasses import asdict

    from hgdagger.store import Dataset

    ds = Dataset.open(dataset_path(dataset))
    rounds = [asdict(ds.info(n)) for n in ds.rounds()]
    s = ds.schema
    result = {"dataset": str(ds.path), "fps": s.fps, "cameras": list(s.cameras), "image_size": list(s.image_size),
              "tasks": list(s.tasks), "rounds": rounds,
              "frames": sum(r["frames"] for r in rounds), "episodes": sum(r["episodes"] for r in rounds)}

    def render(r: dict) -> None:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{r['dataset']}  ({r['fps']:g} fps, {', '.join(r['cameras'])}, "
                            f"{r['image_size'][0]}x{r['image_size'][1]})")
        for col in ("round", "status", "frames", "segments", "episodes", "policy", "hash"):
            table.add_column(col)
        for x in r["rounds"]:
            table.add_row(str(x["number"]), x["status"], str(x["frames"]), str(x["segments"]), str(x["episodes"]),
                          x["policy"], (x["hash"] or "")[:12])
        Console().print(table)

    _emit(result, as_json, render)


@dataset_app.command("verify")
def dataset_verify(
    dataset: Annotated[str, typer.Argument(help="Dataset name (under datasets/) or path.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Check counts, commits, every chunk and the sealed rounds' hashes; exit 2 on the first problem."""
    from hgdagger.store import Dataset
    from hgdagger.store.verify import verify

    report = verify(Dataset.open(dataset_path(dataset)))
    if as_json:
        print(json.dumps(report, indent=2))
    if not report["ok"]:
        more = f" (and {len(report['problems']) - 1} more)" if len(report["problems"]) > 1 else ""
        raise UsageError(f"{report['dataset']}: {report['problems'][0]}{more}")
    if not as_json:
        print(f"{report['dataset']}: ok ({len(report['rounds'])} rounds verified)")


@app.command("train")
def train_cmd(
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "towel",
    rounds: Annotated[str, typer.Option(help="Comma-separated rounds to train on.")] = "0",
    out: Annotated[Path | None, typer.Option(help="Checkpoint folder (default checkpoints/<dataset>/train).")] = None,
    preset: Annotated[str, typer.Option(help="Policy preset for a fresh policy.")] = "tiny",
    parent: Annotated[Path | None, typer.Option(help="Continue from this checkpoint.")] = None,
    steps: Annotated[int, typer.Option(min=1, help="Optimiser steps.")] = 2000,
    batch_size: Annotated[int, typer.Option(min=1, help="Samples per step.")] = 8,
    lr: Annotated[float, typer.Option(help="Peak learning rate.")] = 3e-4,
    draws: Annotated[int, typer.Option(min=1, help=DRAWS_HELP)] = 1,
    balance_tasks: Annotated[bool, typer.Option(help=BALANCE_HELP)] = False,
    resume: Annotated[bool, typer.Option(help="Resume an interrupted run in --out.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Train the flow-matching policy on rounds of a dataset (under torchrun: data-parallel)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from hgdagger.store import Dataset

    path = dataset_path(dataset)
    try:
        chosen = [int(x) for x in rounds.split(",")]
    except ValueError:
        raise UsageError(f"--rounds {rounds!r} is not a comma-separated list of round numbers, e.g. 0,1,2.") from None
    ds = Dataset.open(path)
    for n in chosen:
        ds.info(n)  # an unknown round is refused before torch is imported (seconds)
    from hgdagger.training import train_on_rounds

    out = out or Path("checkpoints") / path.name / "train"
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("loss {task.fields[loss]:.4f}"), TimeRemainingColumn(), disable=as_json) as bar:
        job = bar.add_task(f"train -> {out}", total=steps, loss=float("nan"))
        result = train_on_rounds(path, chosen, out, preset=preset, steps=steps, batch_size=batch_size, lr=lr,
                                 parent=parent, resume=resume, draws=draws, balance_tasks=balance_tasks,
                                 progress=lambda k, loss: bar.update(job, completed=k, loss=loss))
    _emit(result, as_json, lambda r: print(
        f"trained {r['steps']} steps on {r['frames']} frames: loss {r['first_loss']:.4f} -> {r['last_loss']:.4f}; "
        f"checkpoint {r['checkpoint']}" + ("; flow loss per round (fixed draws): " if r["fit"] else "")
        + ", ".join(f"round {n} {v:.3f}" for n, v in r["fit"].items())))


@app.command()
def aggregate(
    round_number: Annotated[int, typer.Option("--round", min=0, help="The round to seal and train through.")],
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "towel",
    preset: Annotated[str, typer.Option(help="Policy preset for a fresh policy (round 0 or --from-scratch).")] = "tiny",
    steps: Annotated[int, typer.Option(min=1, help="Optimiser steps.")] = 1000,
    batch_size: Annotated[int, typer.Option(min=1, help="Samples per step (per process).")] = 8,
    lr: Annotated[float | None, typer.Option(help="Peak learning rate (default 1e-4 continuing from round N-1, "
                                              "3e-4 from scratch).")] = None,
    from_scratch: Annotated[bool, typer.Option(help="Train a fresh policy instead of continuing round N-1's.")] = False,
    intervention_weight: Annotated[float, typer.Option(help="Draw each intervention frame this many times as "
                                                       "often as a demonstration frame (IWR); 1 = plain.")] = 1.0,
    failed_weight: Annotated[float, typer.Option(help=FAILED_WEIGHT_HELP)] = 1.0,
    balance_tasks: Annotated[bool, typer.Option(help=BALANCE_HELP)] = False,
    overwrite: Annotated[bool, typer.Option(help="Train round N's checkpoint again if it exists.")] = False,
    draws: Annotated[int, typer.Option(min=1, help=DRAWS_HELP)] = 1,
    nproc: Annotated[int, typer.Option(min=1, help="Processes (GPUs) to train on, through torchrun.")] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Seal round N, aggregate rounds 0..N (D <- D ∪ D_int) and post-train: checkpoints/<dataset>/round_NNN/."""
    import os

    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from hgdagger.rounds import aggregate as run
    from hgdagger.rounds import round_checkpoint

    path = dataset_path(dataset)
    if nproc > 1 and "WORLD_SIZE" not in os.environ:
        from hgdagger.rounds import check_rounds, seal_through
        from hgdagger.store import Dataset

        ds = Dataset.open(path)
        check_rounds(ds, path, round_number)
        seal_through(ds, round_number)  # here, once, before the ranks start
        args, skip = [], False
        for a in sys.argv[1:]:  # the same command, each rank in one process
            if not skip and a != "--nproc" and not a.startswith("--nproc="):
                args.append(a)
            skip = a == "--nproc"
        os.execv(sys.executable, [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}",
                                  "-m", "hgdagger.cli", *args])  # torchrun, from this environment
    out = round_checkpoint(path, round_number)
    first_rank = os.environ.get("RANK", "0") == "0"  # under torchrun, one process reports
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("loss {task.fields[loss]:.4f}"), TimeRemainingColumn(),
                  disable=as_json or not first_rank) as bar:
        job = bar.add_task(f"aggregate rounds 0..{round_number} -> {out}", total=steps, loss=float("nan"))
        result = run(path, round_number, preset=preset, steps=steps, batch_size=batch_size, lr=lr,
                     from_scratch=from_scratch, intervention_weight=intervention_weight,
                     failed_weight=failed_weight, overwrite=overwrite, balance_tasks=balance_tasks,
                     draws=draws, progress=lambda k, loss: bar.update(job, completed=k, loss=loss))
    if not first_rank:
        return
    from hgdagger.report import fitted

    _emit(result, as_json, lambda r: print(
        f"round {r['round']}: sealed {r['sealed'] or 'nothing new'}; trained {r['steps']} steps on {r['frames']} "
        f"frames of rounds 0..{r['round']} (loss {r['first_loss']:.4f} -> {r['last_loss']:.4f}) from "
        f"{r['parent'] or 'a fresh policy'}; checkpoint {r['checkpoint']}; {fitted(r['fit'], r['round'])}"))


@app.command()
def report(
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "towel",
    out: Annotated[Path | None, typer.Option(help="Folder for the plots and report.html "
                                             "(default reports/<dataset>).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the per-round figures as JSON.")] = False,
) -> None:
    """Per round: intervention rate, takeovers, time to first takeover, autonomous success; table, PNGs, HTML.

    For an experiment of several chains (datasets <dataset>-chain0, -chain1, ...): per round the mean and range
    across chains, and the last round against BC seed by seed, pooled over the chains."""
    from hgdagger.chains import chain_paths, chains_report, write_chains_report
    from hgdagger.report import (
        COLUMNS,
        PAIRED_TITLE,
        baseline_report,
        cell,
        paired_lines,
        report_conditions,
        round_report,
        table_rows,
        write_report,
    )
    from hgdagger.rounds import report_root

    path = dataset_path(dataset)
    if not (path / "dataset.json").exists() and chain_paths(path):
        joint = chains_report(path)
        files = write_chains_report(joint, out or report_root(path))
        _emit({**joint, "files": {k: str(v) for k, v in files.items()}}, as_json, _render_chains)
        return
    conditions = report_conditions(path)
    rows = round_report(path, conditions)
    baseline = baseline_report(path, conditions)
    files = write_report(path, rows, out or report_root(path), baseline)
    result = {"dataset": str(path), "rounds": rows, "bc_baseline": baseline,
              "files": {k: str(v) for k, v in files.items()}}

    def render(r: dict) -> None:
        from rich import box
        from rich.console import Console
        from rich.table import Table

        # Figures are not cut short while the terminal is as wide as they are: each column is as wide as its
        # widest value, widened towards its longest title word a character at a time, column by column, while
        # the terminal has room; titles wrap.
        shown = table_rows(r["rounds"], r["bc_baseline"])
        cells = [[cell(row, k, f) for k, _, f in COLUMNS] for row in shown]
        widths = [max((len(c[i]) for c in cells), default=1) for i in range(len(COLUMNS))]
        words = [max(v, *(len(w) for w in title.split())) for v, (_, title, _) in zip(widths, COLUMNS, strict=True)]
        console = Console()
        room = console.width - len(COLUMNS) - 1 - sum(widths)  # a space between columns and at each edge
        while room > 0 and widths != words:
            for i in (i for i in range(len(COLUMNS)) if widths[i] < words[i] and room > 0):
                widths[i], room = widths[i] + 1, room - 1
        table = Table(title=f"{r['dataset']}: DAgger rounds", box=box.SIMPLE_HEAD, padding=(0, 0))
        for width, (_, title, _) in zip(widths, COLUMNS, strict=True):
            table.add_column(title, justify="right", width=width, overflow="fold")
        for c in cells:
            table.add_row(*c)
        console.print(table)
        pairs = paired_lines(shown)
        if pairs:
            print(PAIRED_TITLE)
            print("\n".join(f"  {line}" for line in pairs))
        print(f"plots and page: {r['files']['html']}")

    _emit(result, as_json, render)


@app.command()
def experiment(
    rounds: Annotated[int, typer.Option(min=1, help="DAgger rounds after the demonstrations.")] = 4,
    episodes_per_round: Annotated[int, typer.Option(min=1, help="Episodes collected per round (per task).")] = 20,
    demo_episodes: Annotated[int, typer.Option(min=1, help="Expert demonstrations (round 0; per task).")] = 60,
    bc_steps: Annotated[int, typer.Option(min=1, help="Training steps of round 0 (behaviour cloning).")] = 6000,
    round_steps: Annotated[int, typer.Option(min=1, help="Training steps of each later round.")] = 1500,
    rounds_from_scratch: Annotated[bool, typer.Option(help="Train every round (and BC) afresh on all its data "
                                                      "for --bc-steps, instead of continuing the last "
                                                      "checkpoint for --round-steps.")] = False,
    batch_size: Annotated[int, typer.Option(min=1, help="Samples per step.")] = 8,
    draws: Annotated[int, typer.Option(min=1, help=DRAWS_HELP)] = 1,
    eval_episodes: Annotated[int, typer.Option(min=1, help="Held-out evaluation episodes per round (per "
                                                "task).")] = 20,
    eval_seed: Annotated[int, typer.Option(min=0, help="First held-out evaluation seed.")] = 5000,
    intervention_weight: Annotated[float, typer.Option(help="IWR weight of intervention frames.")] = 1.0,
    failed_weight: Annotated[float, typer.Option(help=FAILED_WEIGHT_HELP)] = 1.0,
    balance_tasks: Annotated[bool, typer.Option(help=BALANCE_HELP)] = False,
    baseline: Annotated[bool, typer.Option(help="Also train the BC baseline at equal expert frames.")] = True,
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")] = "experiment",
    image_size: Annotated[str, typer.Option(help="Camera image HEIGHTxWIDTH.")] = "240x320",
    time_limit: Annotated[float | None, typer.Option(help=TIME_LIMIT_HELP)] = None,
    preset: Annotated[str, typer.Option(help=PRESET_HELP)] = "tiny",
    task: Annotated[str, typer.Option(help="Task name, or several comma-separated (towel,shirt): every round "
                                      "mixes them, seed by seed, with the episode counts per task.")] = "towel",
    gate: Annotated[str, typer.Option(help=GATE_HELP)] = "failure",
    chains: Annotated[int, typer.Option(min=1, help="Independent chains (own seeds for demonstrations, training "
                                        "and collection; the same held-out seeds), each with its BC baseline.")] = 1,
    calibration_episodes: Annotated[int, typer.Option(min=1, help="Round-0 rollouts that calibrate the "
                                                      "discrepancy gate's threshold.")] = 10,
    gate_quantile: Annotated[float, typer.Option(help="The discrepancy gate's threshold: this quantile of the "
                                                 "round-0 policy's discrepancy on its own folds (higher: "
                                                 "later takeovers).")] = 0.95,
    gate_gripper_scale: Annotated[float, typer.Option(help="The discrepancy gate's metres of discrepancy per "
                                                      "unit of gripper opening (lower: gripper timing "
                                                      "matters less).")] = 0.1,
    hands_resync: Annotated[float, typer.Option(help="m; > 0: at a takeover the operator's hands start from "
                                                "the joint targets last sent, an arm whose watched command ran "
                                                "further than this starting afresh (0: off).")] = 0.0,
    gate_release_holding: Annotated[bool, typer.Option(help=RELEASE_HOLDING_HELP)] = False,
    gate_release_subtask: Annotated[bool, typer.Option(help=RELEASE_SUBTASK_HELP)] = False,
    gate_near: Annotated[float, typer.Option(help=GATE_NEAR_HELP)] = 0.0,
    gate_lag: Annotated[float, typer.Option(help=GATE_LAG_HELP)] = 0.0,
    gate_early_release: Annotated[float, typer.Option(help=EARLY_RELEASE_HELP)] = 0.0,
    chain: Annotated[int | None, typer.Option(min=0, help="Run only chain K of a several-chain experiment (chains "
                                              "run side by side; `hgdagger report` joins them).")] = None,
    round0_from: Annotated[str | None, typer.Option(help="Start from another experiment's round 0 (its "
                                                    "demonstrations, checkpoint, evaluation and gate calibration; "
                                                    "chain K from its chain K), to compare gates or settings from "
                                                    "one start.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """The whole loop headless: demos -> train -> per round collect (simulated operator) -> aggregate -> eval."""
    from hgdagger.experiment import ExperimentConfig, chain_config, run_chains, run_experiment
    from hgdagger.scene import parse_tasks

    cfg = ExperimentConfig(tasks=parse_tasks(task), dataset=dataset_path(dataset), rounds=rounds,
                           demo_episodes=demo_episodes,
                           episodes_per_round=episodes_per_round, bc_steps=bc_steps, round_steps=round_steps,
                           rounds_from_scratch=rounds_from_scratch, batch_size=batch_size, draws=draws,
                           eval_episodes=eval_episodes, eval_seed=eval_seed,
                           intervention_weight=intervention_weight, failed_weight=failed_weight, baseline=baseline,
                           balance_tasks=balance_tasks,
                           image_size=_image_size(image_size), time_limit=time_limit, preset=preset, gate=gate,
                           calibration_episodes=calibration_episodes, gate_quantile=gate_quantile,
                           gate_gripper_scale=gate_gripper_scale, hands_resync=hands_resync,
                           gate_release_holding=gate_release_holding, gate_release_subtask=gate_release_subtask,
                           gate_near=gate_near, gate_lag=gate_lag, gate_early_release=gate_early_release,
                           round0_from=None if round0_from is None else dataset_path(round0_from))
    say = (lambda m: print(m, file=sys.stderr)) if as_json else print
    if chain is not None:  # one chain of several, into <dataset>-chain<K>, with that chain's seeds
        cfg = chain_config(cfg, chain)
    elif chains > 1:
        result = run_chains(cfg, chains, say)
        _emit(result, as_json, _render_chains)
        return
    result = run_experiment(cfg, say=say)

    def render(r: dict) -> None:
        from hgdagger.report import SUCCESS_FORMAT, cell

        for row in r["rounds"]:
            rate = "–" if row["intervention_rate"] is None else f"{row['intervention_rate']:.1%}"
            ok = cell(row, "autonomous_success", SUCCESS_FORMAT)
            phases = r["phases"].get(str(row["round"]), {})
            took = ", ".join(f"{k[:-2]} {phases[k] / 60:.1f}" for k in ("collect_s", "train_s", "eval_s")
                             if k in phases)
            print(f"round {row['round']}: intervention rate {rate}, autonomous success {ok}"
                  + (f" (minutes: {took})" if took else ""))
        if r.get("bc_baseline"):
            print(f"BC baseline ({r['bc_baseline']['frames']} expert frames): "
                  f"autonomous success {cell(r['bc_baseline'], 'autonomous_success', SUCCESS_FORMAT)}")
        print(f"report: {r['files']['html']} ({r['wall_seconds']:.0f} s)")

    _emit(result, as_json, render)


def _render_chains(r: dict) -> None:
    from hgdagger.chains import chains_lines

    def fmt(s: dict | None) -> str:
        return "–" if s is None else f"{s['mean']:.1%} ({s['min']:.1%}-{s['max']:.1%})"

    print(f"{r['experiment']}: {len(r['chains'])} chains (mean over chains, range in brackets)")
    for row in r["rounds"]:
        print(f"round {row['round']}: intervention rate {fmt(row['intervention_rate'])}, success alone "
              f"{fmt(row['autonomous_success'])}, human frames from folded episodes {fmt(row['folded_share'])}")
    for line in chains_lines(r):
        print(line)
    print(f"report: {r['files']['html']}")


export_app = typer.Typer(help="Write a dataset in another format.", no_args_is_help=True)
import_app = typer.Typer(help="Bring a dataset in from another format.", no_args_is_help=True)
app.add_typer(export_app, name="export")
app.add_typer(import_app, name="import")


@export_app.command("lerobot")
def export_lerobot(
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")],
    out: Annotated[Path, typer.Option(help="New folder for the LeRobotDataset v3.")],
    rounds: Annotated[str | None, typer.Option(help="Comma-separated rounds (default: all).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Export as a LeRobotDataset v3: one LeRobot episode per gated segment, with an `intervention` flag."""
    from rich.progress import Progress

    from hgdagger.store import Dataset
    from hgdagger.store.lerobot_io import export_lerobot as run

    ds = Dataset.open(dataset_path(dataset))
    chosen = ds.rounds() if rounds is None else [int(x) for x in rounds.split(",")]
    for n in chosen:
        ds.info(n)  # unknown rounds are refused before anything is written
    total = sum(ds.info(n).frames for n in chosen)
    with Progress(disable=as_json, transient=True) as bar:
        job = bar.add_task(f"export -> {out}", total=total)
        result = run(ds, out, chosen, progress=lambda k: bar.advance(job, k))
    _emit(result, as_json, lambda r: print(f"wrote {r['episodes']} LeRobot episodes ({r['frames']} frames) "
                                           f"to {r['out']}"))


@import_app.command("lerobot")
def import_lerobot(
    repo: Annotated[Path, typer.Option(help="Folder of a local LeRobotDataset (ALOHA layout).")],
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Make a LeRobot ALOHA dataset (14-dim state and action) the round-0 demonstrations of a dataset."""
    from rich.progress import Progress

    from hgdagger.store.lerobot_io import import_lerobot as run

    with Progress(disable=as_json, transient=True) as bar:
        job = bar.add_task(f"import {repo}", total=None)
        result = run(repo, dataset_path(dataset), progress=lambda k: bar.advance(job, k))
    _emit(result, as_json, lambda r: print(f"imported {r['episodes']} episodes ({r['frames']} frames) as round 0 "
                                           f"of {r['dataset']}"))


@app.command()
def serve(
    dataset: Annotated[str, typer.Option(help="Dataset name (under datasets/) or path to record into.")] = "towel",
    round_number: Annotated[int | None, typer.Option("--round", help="Round to record into (default: the open "
                                                     "round after the demonstrations, else the next).")] = None,
    policy: Annotated[str | None, typer.Option(help="Checkpoint folder, 'expert' or 'noisy-expert' (default: "
                                               "the newest aggregated checkpoint, else noisy-expert).")] = None,
    host: Annotated[str, typer.Option(help="Address to listen on; only 127.0.0.1 is private.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port to listen on.")] = 8080,
    task: Annotated[str, typer.Option(help="Task name.")] = "towel",
    seed: Annotated[int | None, typer.Option(min=0, help="Seed of the first episode (default: round n's seeds "
                                             "start at 10,000 n and go on after the episodes it holds).")] = None,
    image_size: Annotated[str | None, typer.Option(help="Camera image HEIGHTxWIDTH (default: the dataset's, "
                                                   "else 240x320).")] = None,
    time_limit: Annotated[float | None, typer.Option(help=TIME_LIMIT_HELP)] = None,
    camera_fps: Annotated[float, typer.Option(help="Camera feed rate in the browser.")] = 25.0,
    executor: Annotated[str, typer.Option(help="Chunk execution: rtc (default), naive or sync.")] = "rtc",
) -> None:
    """Open the operator UI (http://127.0.0.1:8080 by default): watch the policy, take over, release."""
    from hgdagger.executor import MODES

    if executor not in MODES:
        raise UsageError(f"unknown executor mode {executor!r}; use one of {', '.join(MODES)}.")
    path = dataset_path(dataset)
    config = _session_scene(task, image_size, path, time_limit)
    n = _session_round(round_number, path, config)
    spec = _session_policy(policy, path)
    from ui.app import ServeConfig
    from ui.app import serve as run  # the UI is imported only by this command

    note = "" if (path / "rounds" / "round_000").exists() else \
        f"\nhgdagger: {path} has no demonstrations yet; `hgdagger demos --dataset {dataset}` records round 0."
    run(ServeConfig(dataset=path, round=n, policy=spec, scene=config, host=host, port=port, seed=seed,
                    camera_fps=camera_fps, executor=executor), note=note)


@app.command()
def bench(
    name: Annotated[str, typer.Argument(help="Benchmark name: sim, store, policy, executor, session, "
                                                      "chain.")],
    seconds: Annotated[float | None, typer.Option(min=0.5, help="Simulated seconds to measure over.")] = None,
    task: Annotated[str | None, typer.Option(help="`bench sim` only: measure this task's garment, beside the "
                                             "towel in the same run.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Run a benchmark; it prints the measured figures and their ratio against its baseline."""
    from hgdagger.bench import run_benchmark

    result = run_benchmark(name, seconds, task)

    def render(r: dict) -> None:
        for key, value in r.items():
            print(f"{key:>24}: {value:.3f}" if isinstance(value, float) else f"{key:>24}: {value}")

    _emit(result, as_json, render)


def main() -> None:
    """Entry point: typer reports its own usage errors (exit 2); ours are one line and exit 2 too."""
    try:
        app()
    except HgdaggerError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except Exception as e:  # noqa: BLE001 - the last line of defence of a CLI
        if _state["debug"]:
            raise
        print(f"internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
