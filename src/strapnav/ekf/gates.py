"""Chi-square quantiles for the innovation gates, without importing ``scipy.stats``.

``scipy.stats`` takes about 1.7 s to import on a 2-core CI machine (most of the
command-line start-up of ``replay`` and ``live``); the gates need only
``chi2.ppf(p, k)`` for small integer ``k``. The CDF of a chi-square variable with an
integer number of degrees of freedom has a closed form (Abramowitz & Stegun,
*Handbook of Mathematical Functions*, 1964, 26.4.4-26.4.5), which is inverted here by
bisection to full double precision. ``tests/test_gates.py`` checks it against
``scipy.stats.chi2``.
"""

from __future__ import annotations

import math
from functools import lru_cache


def chi2_cdf(x: float, dof: int) -> float:
    """P(X <= x) for X ~ chi-square with ``dof`` (a positive integer) degrees of freedom."""
    if dof < 1 or int(dof) != dof:
        raise ValueError(f"dof must be a positive integer, not {dof!r}")
    if x <= 0.0:
        return 0.0
    dof = int(dof)
    half = 0.5 * x
    if dof % 2 == 0:  # 1 - exp(-x/2) sum_{j < k/2} (x/2)^j / j!
        term, tail = 1.0, 1.0
        for j in range(1, dof // 2):
            term *= half / j
            tail += term
        return max(0.0, 1.0 - math.exp(-half) * tail)
    # odd: erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2) sum_{j < (k-1)/2} x^j / (1 3 ... (2j+1))
    term, tail = 1.0, 0.0
    for j in range((dof - 1) // 2):
        if j:
            term *= x / (2 * j + 1)
        tail += term
    return min(1.0, math.erf(math.sqrt(half)) - math.sqrt(2.0 * x / math.pi) * math.exp(-half) * tail)


@lru_cache(maxsize=64)
def chi2_ppf(p: float, dof: int) -> float:
    """The ``p`` quantile (0 <= p < 1) of a chi-square with ``dof`` degrees of freedom
    (cached: every replay packs the same few gates, and ``tune`` replays hundreds of times)."""
    if not 0.0 <= p < 1.0:
        raise ValueError(f"p must be in [0, 1), not {p!r}")
    if p == 0.0:
        return 0.0
    lo, hi = 0.0, max(1.0, float(dof))
    while chi2_cdf(hi, dof) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
