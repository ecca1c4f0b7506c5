"""Several independent DAgger chains read as one result: per round the mean and spread across chains, and
HG-DAgger against BC seed by seed, pooled over the chains.

Chain k of an experiment named D is the dataset D-chain<k> with its own BC baseline D-chain<k>-bc; every chain
is evaluated on the same held-out seeds, so a (chain, seed) pair is one paired trial. Each chain's own report
(`hgdagger report --dataset D-chain<k>`) stays as it is; this one sits in reports/D/.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

from hgdagger.report import baseline_report, figure, paired, report_conditions, round_report
from hgdagger.rounds import baseline_dataset, load_evaluation, report_root, round_checkpoint
from hgdagger.stats import sign_test
from hgdagger.store.schema import read_json, write_json

SPREAD = ("intervention_rate", "autonomous_success", "takeovers_per_episode", "rescued", "handed_back",
          "folded_share", "mean_time_to_first_takeover_s")


def chain_path(path: Path, k: int) -> Path:
    return path.with_name(f"{path.name}-chain{k}")


def chain_paths(path: Path) -> list[Path]:
    """The chains of experiment `path` that exist, chain 0 first."""
    found = []
    while (chain_path(path, len(found)) / "dataset.json").exists():
        found.append(chain_path(path, len(found)))
    return found


def spread(values: list[float | None]) -> dict | None:
    """Mean, standard deviation, min, max and the values of one figure across chains (None: not measured)."""
    v = [x for x in values if x is not None]
    if not v:
        return None
    return {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
            "min": float(min(v)), "max": float(max(v)), "chains": values}


def _evaluation(checkpoint: Path, conditions: dict) -> dict | None:
    return load_evaluation(checkpoint, held_out=True, **conditions) if conditions else None


def _pool(pairs: list[dict | None]) -> dict | None:
    """Paired comparisons of several chains (`report.paired`) added up, with the sign test of the sums."""
    known = [p for p in pairs if p is not None]
    if not known:
        return None
    gained, lost = sum(p["gained"] for p in known), sum(p["lost"] for p in known)
    return {"gained": gained, "lost": lost, "p": sign_test(gained, lost), "chains": len(known),
            "per_chain": pairs}


def chains_report(path: Path, count: int | None = None) -> dict:
    """Every chain's rows, the per-round spread, the BC spread, and the last round paired with BC and with
    round 0 over (chain, seed) pairs; of the first `count` chains (default: all there are)."""
    paths = chain_paths(path)[:count]
    chains = []
    for p in paths:
        conditions = report_conditions(p)
        phases = report_root(p) / "phases.json"
        seconds = sum(v for entry in (read_json(phases, "phase log").values() if phases.exists() else [])
                      for k, v in entry.items() if k.endswith("_s"))
        chains.append({"dataset": str(p), "conditions": conditions, "rounds": round_report(p, conditions),
                       "bc_baseline": baseline_report(p, conditions), "seconds": seconds})
    numbers = sorted(set.intersection(*(set(r["round"] for r in c["rounds"]) for c in chains))) if chains else []
    rounds = []
    for n in numbers:
        rows = [next(r for r in c["rounds"] if r["round"] == n) for c in chains]
        tasks = dict.fromkeys(name for r in rows for name in (r.get("tasks") or {}))
        rounds.append({"round": n, **{key: spread([r[key] for r in rows]) for key in SPREAD},
                       "tasks": {name: {key: spread([((r.get("tasks") or {}).get(name) or {}).get(key) for r in rows])
                                        for key in SPREAD} for name in tasks} or None})
    last = numbers[-1] if numbers else None
    against_bc, against_0 = [], []
    for p, c in zip(paths, chains, strict=True):
        final = _evaluation(round_checkpoint(p, last), c["conditions"]) if last is not None else None
        bc = _evaluation(round_checkpoint(baseline_dataset(p), 0), c["conditions"])
        start = _evaluation(round_checkpoint(p, 0), c["conditions"])
        against_bc.append(paired(bc, final) if final and bc else None)
        against_0.append(paired(start, final) if final and start else None)
    bc_rows = [c["bc_baseline"] for c in chains]
    return {"experiment": str(path), "chains": chains, "rounds": rounds, "last_round": last,
            "bc_baseline": {"autonomous_success": spread([b and b["autonomous_success"] for b in bc_rows]),
                            "frames": spread([b and b["frames"] for b in bc_rows])},
            "last_vs_bc": _pool(against_bc), "last_vs_round_0": _pool(against_0),
            "chain_seconds": spread([c["seconds"] for c in chains])}


def _band(ax, rounds: list[dict], key: str, scale: float, color: str, label: str) -> None:
    shown = [r for r in rounds if r[key] is not None]
    x = [r["round"] for r in shown]
    for k in range(len(shown[0][key]["chains"]) if shown else 0):
        values = [r[key]["chains"][k] for r in shown]  # a chain's 0 is drawn; only an unmeasured one is left out
        ax.plot(x, [np.nan if v is None else scale * v for v in values], color=color, alpha=0.25, lw=1)
    ax.fill_between(x, [scale * r[key]["min"] for r in shown], [scale * r[key]["max"] for r in shown],
                    color=color, alpha=0.15, lw=0)
    ax.plot(x, [scale * r[key]["mean"] for r in shown], "o-", color=color, label=label)


def write_chains_report(report: dict, out: Path) -> dict[str, Path]:
    """chains.json, two plots (mean line, min-max band, one thin line per chain) and chains.html in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    rounds = report["rounds"]
    fig, ax = figure()
    _band(ax, [r for r in rounds if r["round"] >= 1], "intervention_rate", 100, "#c62828", "mean over chains")
    ax.set(xlabel="round", ylabel="intervention rate (%)", title="human steps / all steps", ylim=(0, 100))
    ax.legend(fontsize=8)
    files["intervention"] = out / "chains-intervention.png"
    fig.savefig(files["intervention"], dpi=120)
    fig, ax = figure()
    _band(ax, rounds, "autonomous_success", 100, "#2e7d32", "HG-DAgger, mean over chains")
    bc = report["bc_baseline"]["autonomous_success"]
    if bc is not None:
        ax.axhline(100 * bc["mean"], color="#455a64", linestyle=":", label="BC baseline, mean")
        ax.axhspan(100 * bc["min"], 100 * bc["max"], color="#455a64", alpha=0.12, lw=0)
    ax.set(xlabel="checkpoint of round", ylabel="success alone (%)", title="policy alone", ylim=(-5, 105))
    ax.legend(fontsize=8)
    files["success"] = out / "chains-success.png"
    fig.savefig(files["success"], dpi=120)
    import matplotlib.pyplot as plt

    plt.close("all")
    write_json(out / "chains.json", report)
    files["json"] = out / "chains.json"

    def fmt(s: dict | None, scale: float = 100, unit: str = "%") -> str:
        return "–" if s is None else f"{scale * s['mean']:.1f}{unit} ({scale * s['min']:.1f}-{scale * s['max']:.1f})"

    head = "".join(f"<th>{t}</th>" for t in ("round", "intervention rate", "success alone", "takeovers/ep",
                                             "frames from folded episodes"))
    body = "".join(f"<tr><td>{r['round']}</td><td>{fmt(r['intervention_rate'])}</td>"
                   f"<td>{fmt(r['autonomous_success'])}</td><td>{fmt(r['takeovers_per_episode'], 1, '')}</td>"
                   f"<td>{fmt(r['folded_share'])}</td></tr>" for r in rounds)
    lines = chains_lines(report)
    images = "".join(f'<img alt="{k}" src="data:image/png;base64,{base64.b64encode(files[k].read_bytes()).decode()}">'
                     for k in ("intervention", "success"))
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>hgdagger chains: "
            f"{html.escape(report['experiment'])}</title><style>body{{font:14px sans-serif;margin:24px}}"
            "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}"
            "img{width:48%;margin:8px}</style></head><body>"
            f"<h1>{html.escape(report['experiment'])}: {len(report['chains'])} chains</h1>"
            f"<table><tr>{head}</tr>{body}</table><ul>"
            + "".join(f"<li>{html.escape(line)}</li>" for line in lines) + f"</ul>{images}"
            "<p>Each figure is the mean over chains, the range across chains in brackets; the band in the plots "
            "is that range, the thin lines the chains.</p></body></html>")
    files["html"] = out / "chains.html"
    files["html"].write_text(page)
    return files


def chains_lines(report: dict) -> list[str]:
    """The pooled comparisons and the BC spread in words."""
    lines = []
    bc = report["bc_baseline"]["autonomous_success"]
    if bc is not None:
        lines.append(f"BC baseline success alone: {100 * bc['mean']:.1f}% ({100 * bc['min']:.1f}-{100 * bc['max']:.1f})"
                     f" at {report['bc_baseline']['frames']['mean']:.0f} expert frames on average")
    for key, what in (("last_vs_bc", "BC"), ("last_vs_round_0", "round 0")):
        pool = report[key]
        if pool is not None:
            lines.append(f"round {report['last_round']} against {what}, pooled over {pool['chains']} chains seed by "
                         f"seed: {pool['gained']} gained, {pool['lost']} lost (sign test p {pool['p']:.2g})")
    if report["chain_seconds"] is not None:
        lines.append(f"one chain's phases (demonstrations, training, collection, evaluation, its baseline): "
                     f"{report['chain_seconds']['mean'] / 60:.1f} min on average")
    return lines
