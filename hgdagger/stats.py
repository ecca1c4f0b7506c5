"""The statistics the evaluations are read through: how sure a success rate is, and whether two policies
differ on the same seeds. Plain numbers in, plain numbers out."""

from __future__ import annotations

import math


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % with the default z): unlike p ± z·se it stays
    inside [0, 1] and is not empty at 0/n or n/n; with no trial at all it is the whole of [0, 1]."""
    if n == 0:
        return 0.0, 1.0
    p, z2 = successes / n, z * z
    centre, half = p + z2 / (2 * n), z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    low, high = (centre - half) / (1 + z2 / n), (centre + half) / (1 + z2 / n)
    return (0.0 if successes == 0 else low), (1.0 if successes == n else high)


def sign_test(gained: int, lost: int) -> float:
    """Two-sided exact sign test of a split of discordant pairs: the chance of one at least this uneven if
    either side were as likely (1.0 with no discordant pair)."""
    n = gained + lost
    return min(1.0, 2 * sum(math.comb(n, k) for k in range(min(gained, lost) + 1)) / 2 ** n) if n else 1.0
