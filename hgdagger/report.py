"""`hgdagger report`: per round, how much the operator had to step in and how well the policy did alone.

Round n's intervention metrics come from its episode table (episodes collected with the round n-1
checkpoint); its autonomous figures from `hgdagger eval` of the round-n checkpoint (trained on rounds
0..n). Round 0 holds the demonstrations (every step is the expert's). Where the chain has a behaviour-cloning
baseline (`<D>-bc`, from `hgdagger experiment`) evaluated under the rounds' conditions (seeds, episodes,
task, image size, time limit, committed prefix), it is shown beside the rounds.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from hgdagger.rounds import baseline_dataset, load_evaluation, plain_evaluations, round_checkpoint
from hgdagger.scene.garments import task_name
from hgdagger.stats import sign_test, wilson_interval
from hgdagger.store import Dataset
from hgdagger.store.schema import read_json


def intervention_summary(table: dict[str, np.ndarray], fps: float = 50.0) -> dict:
    """The intervention metrics of one round's episode table (DESIGN.md, 'Intervention metrics').

    An episode the operator held from its first step to its last is a demonstration: it counts in the
    intervention rate (all its steps are human), but not in the takeover metrics, which describe how often
    and how soon the operator had to step in on the policy. They are None for a round of demonstrations.
    """
    steps, human = np.asarray(table["steps"]), np.asarray(table["human_steps"])
    folded = np.asarray(table["success"], dtype=bool)
    takeovers, first = np.asarray(table["takeovers"]), np.asarray(table["first_takeover_step"])
    demo = (first == 0) & (human == steps)
    gated, n = ~demo, len(steps)
    taken = gated & (first >= 0)
    return {
        "episodes": n,
        "demonstrations": int(demo.sum()),
        "steps": int(steps.sum()),
        "human_steps": int(human.sum()),
        "intervention_rate": float(human.sum() / steps.sum()) if steps.sum() else None,
        "takeovers_per_episode": float(takeovers[gated].mean()) if gated.any() else None,
        "episodes_with_takeover": float((takeovers[gated] > 0).mean()) if gated.any() else None,
        "mean_time_to_first_takeover_s": float(first[taken].mean() / fps) if taken.any() else None,
        # of the episodes the operator stepped into, the share that folded in the end: its rescues
        "rescued": float(np.mean(np.asarray(table["success"])[gated & (takeovers > 0)]))
        if (gated & (takeovers > 0)).any() else None,
        "success_rate": float(np.mean(table["success"])) if n else None,
        # of the takeovers, the share the operator handed back before the episode ended (the rest it kept)
        "handed_back": float(np.asarray(table["handed_back"])[taken].sum() / takeovers[taken].sum())
        if taken.any() else None,
        # of the operator's frames (demonstrations aside), the share from episodes that folded in the end:
        # corrections that led somewhere, rather than recoveries of a fold that was lost anyway
        "folded_share": float(human[gated & folded].sum() / human[gated].sum()) if human[gated].sum() else None,
    }


def _autonomous_fields(ev: dict) -> dict:
    """An evaluation's success alone: the rate, the episodes it folded, and the rate's 95 % interval."""
    folded = round(ev["success_rate"] * ev["episodes"])
    return {"autonomous_success": ev["success_rate"], "autonomous_folded": folded,
            "autonomous_ci": list(wilson_interval(folded, ev["episodes"]))}


def paired(before: dict, after: dict) -> dict | None:
    """Two evaluations of the same seeds, episode by episode: the seeds `after` folds and `before` does not
    (gained), the reverse (lost), and the sign test's p of that split. None unless both kept their episodes
    (evaluations older than the per-episode results lack them) and ran the same seeds."""
    if "results" not in before or "results" not in after:
        return None
    # An episode is its task and seed (a run over several tasks runs each seed on every task; an episode
    # recorded before episodes named their task was of its evaluation's one task).
    a, b = ({(r.get("task", ev.get("task")), r["seed"]): r["success"] for r in ev["results"]}
            for ev in (before, after))
    if a.keys() != b.keys():
        return None
    gained, lost = sum(b[s] and not a[s] for s in a), sum(a[s] and not b[s] for s in a)
    return {"gained": gained, "lost": lost, "p": sign_test(gained, lost)}


# What two evaluations must share to be compared episode by episode (older records lack some: not compared).
SAME_CONDITIONS = ("seed", "episodes", "task", "image_size", "time_limit", "commit")
PAIRED_TITLE = "against round 0, seed by seed (gained: folded alone here, not by round 0):"


def conditions_of(ev: dict) -> dict:
    """The fields another evaluation must equal to be compared with `ev`."""
    return {k: ev[k] for k in SAME_CONDITIONS if k in ev}


def shared_conditions(checkpoints: list[Path]) -> dict:
    """The conditions (`conditions_of`) under which the most of these checkpoints have a held-out evaluation,
    the most recently evaluated of those tied; {} where none has one. A report shows every row under them,
    so that its rows compare."""
    tally: dict[str, tuple[int, float, dict]] = {}
    for ckpt in checkpoints:
        newest = {}  # this checkpoint's newest evaluation under each set of conditions
        for ev in plain_evaluations(ckpt, held_out=True):
            newest[json.dumps(conditions_of(ev), sort_keys=True)] = ev
        for key, ev in newest.items():
            count, when, _ = tally.get(key, (0, 0.0, {}))
            tally[key] = (count + 1, max(when, ev.get("evaluated", 0.0)), conditions_of(ev))
    return max(tally.values(), key=lambda t: t[:2])[2] if tally else {}


def report_conditions(path: Path) -> dict:
    """The evaluation conditions a report of dataset `path` shows: those its rounds' checkpoints share most."""
    checkpoints = [round_checkpoint(path, n) for n in Dataset.open(path).rounds()]
    return shared_conditions([c for c in checkpoints if (c / "model.safetensors").exists()])


def _against_round_0(path: Path, ev: dict) -> dict | None:
    start = load_evaluation(round_checkpoint(path, 0), **conditions_of(ev))
    return None if start is None else paired(start, ev)


def evaluated_tasks(ev: dict | None) -> dict[str, dict]:
    """An evaluation's autonomous figures task by task (none for one without per-task figures)."""
    return {name: {**_autonomous_fields(t), "autonomous_progress": t["mean_progress"],
                   "completion_time_s": t["mean_completion_time"], "eval_episodes": t["episodes"]}
            for name, t in (ev or {}).get("tasks", {}).items()}


def per_task(table: dict[str, np.ndarray], instructions: tuple[str, ...], ev: dict | None, fps: float) -> dict:
    """A round's figures task by task: the intervention metrics of its episodes of each task, and the
    autonomous figures of each task in its evaluation `ev`. Tasks are named as the task list names them (an
    instruction reworded by an operator stands for itself)."""
    names = [task_name(instructions[k]) if k < len(instructions) else "" for k in table["task_index"]]
    evaluated = evaluated_tasks(ev)
    out = {}
    for name in dict.fromkeys([*names, *evaluated]):
        mine = np.array([n == name for n in names], dtype=bool)
        out[name] = intervention_summary({k: np.asarray(v)[mine] for k, v in table.items()}, fps) | \
            evaluated.get(name, dict.fromkeys(AUTONOMOUS_FIELDS))
    return out


AUTONOMOUS_FIELDS = ("autonomous_success", "autonomous_folded", "autonomous_ci", "autonomous_progress",
                     "completion_time_s", "eval_episodes")


def fit_of(fit: dict[str, float] | None, n: int) -> dict:
    """A round-n checkpoint's flow loss on the demonstrations' frames and on round n's own (its lineage's `fit`,
    training.fit_by_round; None where not measured; round 0's own frames are the demonstrations)."""
    fit = fit or {}
    return {"fit_demos": fit.get("0"), "fit_new": fit.get(str(n)) if n > 0 else None}


def fitted(fit: dict[str, float] | None, n: int) -> str:
    """`fit_of` in words, for the line a command prints once it has trained round n."""
    f = fit_of(fit, n)
    parts = [f"on the demonstrations {f['fit_demos']:.3f}"] if f["fit_demos"] is not None else []
    parts += [f"on round {n}'s frames {f['fit_new']:.3f}"] if f["fit_new"] is not None else []
    return f"flow loss {', '.join(parts)} (fixed draws)" if parts else "fit not measured"


def round_report(path: Path, conditions: dict) -> list[dict]:
    """One row per round: its intervention metrics, the autonomous evaluation of its checkpoint on seeds it
    did not train on (the newest under `conditions`, from `report_conditions`), and from round 1 on that
    evaluation paired with round 0's on the same seeds (`vs_round_0`). Where the rounds hold or evaluate
    more than one task, `tasks` holds the same figures task by task (`per_task`)."""
    ds = Dataset.open(path)
    rows = []
    for n in ds.rounds():
        info = ds.info(n)
        table = ds.episode_table(n)
        row = {"round": n, "status": info.status, "frames": info.frames, "collected_with": info.policy,
               **intervention_summary(table, ds.schema.fps)}
        ckpt, ev = round_checkpoint(path, n), None
        row.update(checkpoint=None, autonomous_success=None, autonomous_folded=None, autonomous_ci=None,
                   completion_time_s=None, autonomous_progress=None, eval_episodes=None, eval_seed=None,
                   eval_time_limit=None, train_steps=None, train_seconds=None, fit_demos=None, fit_new=None,
                   vs_round_0=None)
        if (ckpt / "model.safetensors").exists():
            row["checkpoint"] = str(ckpt)
            if (ckpt / "lineage.json").exists():
                lineage = read_json(ckpt / "lineage.json", "checkpoint lineage")
                row.update(train_steps=lineage.get("steps"), train_seconds=lineage.get("train_seconds"),
                           **fit_of(lineage.get("fit"), n))
            ev = load_evaluation(ckpt, held_out=True, **conditions)
            if ev is not None:
                row.update(**_autonomous_fields(ev), completion_time_s=ev["mean_completion_time"],
                           autonomous_progress=ev.get("mean_progress"),  # older evaluations lack it
                           eval_episodes=ev["episodes"], eval_seed=ev["seed"], eval_time_limit=ev.get("time_limit"))
                if n > 0:
                    row["vs_round_0"] = _against_round_0(path, ev)
        tasks = per_task(table, ds.schema.tasks, ev, ds.schema.fps)
        row["tasks"] = tasks if len(tasks) > 1 else None
        rows.append(row)
    return rows


def baseline_report(path: Path, conditions: dict) -> dict | None:
    """The BC baseline's checkpoint evaluated under the conditions the rounds' rows show (`report_conditions`:
    seeds, episodes, task, image size, time limit, committed prefix), or None when there is no baseline, no
    evaluated round, or no evaluation of the baseline that compares."""
    bc = baseline_dataset(path)
    ckpt = round_checkpoint(bc, 0)
    if not conditions or not (bc / "dataset.json").exists() or not (ckpt / "lineage.json").exists():
        return None
    ev = load_evaluation(ckpt, held_out=True, **conditions)
    if ev is None:
        return None
    lineage, info = read_json(ckpt / "lineage.json", "checkpoint lineage"), Dataset.open(bc).info(0)
    return {"dataset": str(bc), "checkpoint": str(ckpt), "episodes": info.episodes, "frames": info.frames,
            "steps": lineage.get("steps"), "train_seconds": lineage.get("train_seconds"),
            **fit_of(lineage.get("fit"), 0), **_autonomous_fields(ev), "autonomous_progress": ev.get("mean_progress"),
            "completion_time_s": ev["mean_completion_time"], "eval_episodes": ev["episodes"], "eval_seed": ev["seed"],
            "eval_time_limit": ev.get("time_limit"), "vs_round_0": _against_round_0(path, ev),
            "tasks": evaluated_tasks(ev) if len(ev.get("tasks", {})) > 1 else None}


def table_rows(rows: list[dict], baseline: dict | None) -> list[dict]:
    """The report table's rows: the rounds, each followed by its tasks' rows where it has several ("1 towel"),
    then the baseline (its intervention figures are none), likewise."""
    shown = []
    for row in [*rows, *([] if baseline is None else [
            {**dict.fromkeys(rows[0]), **{k: v for k, v in baseline.items() if k in rows[0]}, "round": "BC"}])]:
        shown.append(row)
        for name, figures in (row.get("tasks") or {}).items():
            shown.append({**dict.fromkeys(row), **figures, "round": f"{row['round']} {name}"})
    return shown


PLOT_SIZE = (4.8, 3.6)  # inches: every plot of a report page, drawn at one size and shown at one width


def figure():
    """A new plot in the report's one size and style (Agg backend, light grid, integer rounds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=PLOT_SIZE, layout="constrained")
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig, ax


def _task_lines(ax, rows: list[dict], key: str, what: str) -> None:
    """One thin line per task of `key` (a share, drawn in %, labelled `what`) over the rows that have it."""
    names = dict.fromkeys(name for r in rows for name in (r.get("tasks") or {}))
    for k, name in enumerate(names):
        have = [r for r in rows if (r.get("tasks") or {}).get(name, {}).get(key) is not None]
        ax.plot([r["round"] for r in have], [100 * r["tasks"][name][key] for r in have], ":",
                marker="^v<>"[k % 4], linewidth=1, markersize=4, label=f"{name}: {what}")


def _plot(rows: list[dict], out: Path, baseline: dict | None) -> dict[str, Path]:
    import matplotlib.pyplot as plt

    files = {}
    dagger = [r for r in rows if r["round"] >= 1 and r["intervention_rate"] is not None]
    fig, ax = figure()
    ax.plot([r["round"] for r in dagger], [100 * r["intervention_rate"] for r in dagger], "o-", color="#c62828",
            label="intervention rate")
    shared = [r for r in dagger if r["folded_share"] is not None]
    ax.plot([r["round"] for r in shared], [100 * r["folded_share"] for r in shared], "s--", color="#ef6c00",
            label="its frames from folded episodes")
    _task_lines(ax, dagger, "intervention_rate", "intervention rate")
    ax.set(xlabel="round", ylabel="%", title="human steps / all steps", ylim=(0, 100))
    ax.legend(fontsize=8)
    files["intervention"] = out / "intervention.png"
    fig.savefig(files["intervention"], dpi=120)
    plt.close(fig)
    fig, ax = figure()
    ax.plot([r["round"] for r in dagger], [r["takeovers_per_episode"] for r in dagger], "o-", color="#6a1b9a",
            label="takeovers / episode")
    ax.plot([r["round"] for r in dagger], [r["episodes_with_takeover"] for r in dagger], "s--", color="#ef6c00",
            label="share of episodes with one")
    ax.set(xlabel="round", title="takeovers")
    ax.legend(fontsize=8)
    files["takeovers"] = out / "takeovers.png"
    fig.savefig(files["takeovers"], dpi=120)
    plt.close(fig)
    evaluated = [r for r in rows if r["autonomous_success"] is not None]
    fig, ax = figure()
    success = np.array([100 * r["autonomous_success"] for r in evaluated])
    interval = np.array([[100 * v for v in r["autonomous_ci"]] for r in evaluated]).reshape(-1, 2)
    ax.errorbar([r["round"] for r in evaluated], success, yerr=np.abs(interval.T - success), fmt="o-",
                color="#2e7d32", capsize=3, label="success (95 % interval)")
    progressed = [r for r in evaluated if r["autonomous_progress"] is not None]
    ax.plot([r["round"] for r in progressed], [100 * r["autonomous_progress"] for r in progressed], "s--",
            color="#558b2f", label="mean fold progress")
    _task_lines(ax, evaluated, "autonomous_success", "success")
    if baseline is not None:
        ax.axhline(100 * baseline["autonomous_success"], color="#455a64", linestyle=":",
                   label=f"BC baseline success ({baseline['frames']:,} frames)")
        ax.axhspan(*(100 * v for v in baseline["autonomous_ci"]), color="#455a64", alpha=0.12, linewidth=0)
    ax.set(xlabel="checkpoint of round", ylabel="%", ylim=(-5, 105), title="policy alone")
    ax.legend(fontsize=8)
    files["success"] = out / "success.png"
    fig.savefig(files["success"], dpi=120)
    plt.close(fig)
    return files


SUCCESS_FORMAT = "{:.0%} ({autonomous_folded}/{eval_episodes})"  # a success alone and of how many episodes
COLUMNS = [("round", "round", "{}"), ("episodes", "episodes", "{}"), ("frames", "frames", "{}"),
           ("intervention_rate", "intervention rate", "{:.1%}"), ("takeovers_per_episode", "takeovers/ep", "{:.2f}"),
           ("episodes_with_takeover", "eps w/ takeover", "{:.0%}"), ("rescued", "rescued", "{:.0%}"),
           ("handed_back", "handed back", "{:.0%}"),
           ("folded_share", "human frames folded", "{:.0%}"),
           ("mean_time_to_first_takeover_s", "first takeover (s)", "{:.1f}"),
           ("autonomous_success", "autonomous success", SUCCESS_FORMAT),
           ("autonomous_progress", "fold progress", "{:.2f}"),
           ("completion_time_s", "completion (s)", "{:.1f}"),
           ("fit_demos", "loss on demos", "{:.3f}"), ("fit_new", "loss on its frames", "{:.3f}"),
           ("train_seconds", "train (s)", "{:.0f}")]


def cell(row: dict, key: str, fmt: str) -> str:
    """One figure of the table (a format may name other fields of its row)."""
    value = row[key]
    return "–" if value is None else fmt.format(value, **row)


def paired_lines(rows: list[dict]) -> list[str]:
    """The paired comparisons with round 0 in words, one line per row (round or baseline) that has one."""
    return [f"{'BC baseline' if r['round'] == 'BC' else 'round ' + str(r['round'])}: "
            f"{r['vs_round_0']['gained']} seeds gained, {r['vs_round_0']['lost']} lost "
            f"(sign test p {r['vs_round_0']['p']:.2g})" for r in rows if r.get("vs_round_0")]


def write_report(path: Path, rows: list[dict], out: Path, baseline: dict | None = None) -> dict[str, Path]:
    """PNG plots and one self-contained HTML page (the plots inlined) in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    files = _plot(rows, out, baseline)
    images = "".join(
        f'<img alt="{name}" src="data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}">'
        for name, p in files.items())
    head = "".join(f"<th>{html.escape(title)}</th>" for _, title, _ in COLUMNS)
    shown = table_rows(rows, baseline)
    body = "".join("<tr>" + "".join(f"<td>{cell(r, k, f)}</td>" for k, _, f in COLUMNS) + "</tr>" for r in shown)
    pairs = paired_lines(shown)
    pairs = (f"<p>{html.escape(PAIRED_TITLE)}</p><ul>" + "".join(f"<li>{html.escape(line)}</li>" for line in pairs)
             + "</ul>") if pairs else ""
    page = io.StringIO()
    page.write(f"<!doctype html><html><head><meta charset='utf-8'><title>hgdagger report: {html.escape(str(path))}"
               "</title><style>body{font:14px sans-serif;margin:24px}table{border-collapse:collapse}"
               "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}img{width:32%;margin:4px}</style>"
               f"</head><body><h1>{html.escape(str(path))}</h1><table><tr>{head}</tr>{body}</table>{pairs}{images}"
               "<p>Round n's intervention figures are its episodes, collected with the round n-1 checkpoint; "
               "its autonomous success is `hgdagger eval` of the round-n checkpoint (trained on rounds 0..n), drawn "
               "with its 95 % Wilson interval. The two loss columns are the checkpoint's flow loss, by fixed draws, on "
               "the demonstrations and on its round's own frames: a round whose own frames stand far above the "
               "demonstrations', or whose demonstrations rose above round 0's, was trained too briefly."
               + (" The BC row is the baseline: round 0 and more expert demonstrations up to as many expert-labelled "
                  "frames as the rounds, trained from round 0's checkpoint, evaluated under the rounds' "
                  "conditions."
                  if baseline else "") + "</p></body></html>")
    files["html"] = out / "report.html"
    files["html"].write_text(page.getvalue())
    return files
