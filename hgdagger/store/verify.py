"""`hgdagger dataset verify`: counts, commit consistency, every chunk readable, sealed hashes recomputed."""

from __future__ import annotations

import numpy as np

from hgdagger.errors import UsageError
from hgdagger.store.dataset import HASH_BLOCK, Dataset


def _check_round(ds: Dataset, n: int) -> list[str]:
    problems: list[str] = []
    try:
        r = ds.reader(n)
    except UsageError as e:
        return [str(e)]
    ends, segs, eps = r.segment_ends(), r.segments(), r.episodes()
    if len(ends) and (np.any(np.diff(ends) <= 0) or ends[-1] != r.frames):
        problems.append(f"round {n}: segment ends {ends[-3:].tolist()} do not end at the {r.frames} committed frames")
    if len(segs) and not np.array_equal(np.diff(np.concatenate([[0], ends])), segs[:, 2]):
        problems.append(f"round {n}: segment lengths disagree with segment ends")
    # Segments of an episode cut short by a crash have no row until the round's next writer adds it.
    interrupted = int(segs[segs[:, 0] >= len(eps["seed"]), 2].sum()) if len(segs) else 0
    if int(eps["human_steps"].sum()) + interrupted != r.frames:
        problems.append(f"round {n}: episodes log {int(eps['human_steps'].sum())} human steps but the round "
                        f"holds {r.frames} frames")
    for e, human in enumerate(eps["human_steps"]):
        if int(segs[segs[:, 0] == e, 2].sum()) != int(human):
            problems.append(f"round {n}: episode {e}'s segments hold a different number of frames than its "
                            "human steps")
            break
    for name in r.data:
        for start in range(0, r.frames, HASH_BLOCK):
            try:
                r.read(name, start, start + HASH_BLOCK)
            except Exception as exc:  # noqa: BLE001 - any decode failure is corruption to report
                problems.append(f"round {n}: {name} frames {start}..{start + HASH_BLOCK} are unreadable "
                                f"({type(exc).__name__}); the chunk files are corrupt")
                break
    entry = ds.manifest["rounds"][str(n)]
    if entry.get("status") == "sealed" and not problems:
        if ds.content_hash(n) != entry.get("hash"):
            problems.append(f"round {n}: content hash differs from the one recorded when it was sealed")
        elif int(entry.get("frames", -1)) != r.frames:
            problems.append(f"round {n}: holds {r.frames} frames, {entry.get('frames')} when sealed")
    return problems


def verify(ds: Dataset) -> dict:
    """A report: {"ok": bool, "rounds": {n: [problems]}, "problems": [...]}; reads, never writes."""
    rounds = {n: _check_round(ds, n) for n in ds.rounds()}
    problems = [p for ps in rounds.values() for p in ps]
    return {"dataset": str(ds.path), "ok": not problems, "rounds": {str(k): v for k, v in rounds.items()},
            "problems": problems}
