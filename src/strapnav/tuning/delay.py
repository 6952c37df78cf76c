"""GPS delay from the data: a 1-D profile of the innovation likelihood over the delay.

The filter applies a delay ``d`` by fusing each fix against the state at its time of
validity ``stamp - d`` (state history, :mod:`strapnav.ekf.kernel`), so the likelihood of
the GPS innovations is a function of ``d`` with every other parameter held. A receiver
that reports late makes the velocity innovations correlate with the acceleration
(``dv ~ a d``) and the position innovations with the velocity (``dp ~ v d``); both
vanish at the true delay, where the negative log-likelihood (NLL) is smallest.

:func:`profile_delay` evaluates the NLL on a grid (default 0-400 ms in 20 ms steps,
evaluations in parallel), then refines the best grid point with a bounded scalar
minimisation and reads a 1-sigma from the curvature of a parabola through the grid
points around the minimum (NLL(d) ~ c + (d - d0)^2 / (2 sigma^2)).

The module knows nothing about logs or the filter: it takes ``evaluate_many``, a
function from a list of delays to their NLLs (see :func:`strapnav.tuning.fit.tune`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

EvaluateMany = Callable[[Sequence[float]], Sequence[float]]


@dataclass
class DelayProfile:
    """NLL against delay: the grid, the refined minimum and its curvature 1-sigma."""

    delays_s: np.ndarray  # grid [s]
    nll: np.ndarray  # NLL at each grid point
    best_s: float  # refined minimiser [s]
    best_nll: float
    sigma_s: float  # 1-sigma from the curvature (inf when the profile is flat)
    at_edge: bool  # the grid minimum is at an end of the range: the delay may lie outside
    n_evals: int

    @property
    def determined(self) -> bool:
        """The log determines the delay: a curved profile with its minimum inside the range."""
        return math.isfinite(self.sigma_s) and not self.at_edge

    def lines(self) -> list[str]:
        """Short text description (one line per item)."""
        sig = f"{1e3 * self.sigma_s:.1f} ms" if math.isfinite(self.sigma_s) else "undetermined (flat profile)"
        out = [f"GPS delay {1e3 * self.best_s:.1f} ms (1-sigma {sig}; "
               f"profile over {1e3 * self.delays_s[0]:.0f}-{1e3 * self.delays_s[-1]:.0f} ms, "
               f"{self.n_evals} evaluations)"]
        if self.at_edge:
            out.append("warning: the delay profile is smallest at an end of the range searched; "
                       "the true delay may lie outside it")
        rel = self.nll - np.nanmin(self.nll)
        out.append("  delta NLL: " + " ".join(f"{1e3 * d:.0f}:{r:.1f}" for d, r in zip(self.delays_s, rel, strict=True)))
        return out


def delay_grid(delay_max_s: float = 0.4, step_s: float = 0.02, delay_min_s: float = 0.0) -> np.ndarray:
    """``delay_min_s, delay_min_s + step_s, ..., delay_max_s`` (inclusive)."""
    if not (0.0 <= delay_min_s < delay_max_s) or not step_s > 0:
        raise ValueError("need 0 <= delay_min < delay_max and step > 0")
    n = int(math.floor((delay_max_s - delay_min_s) / step_s + 1e-9)) + 1
    g = delay_min_s + step_s * np.arange(n)
    if g[-1] < delay_max_s - 1e-9:
        g = np.append(g, delay_max_s)
    return g


def _parabola(d: np.ndarray, f: np.ndarray) -> tuple[float, float] | None:
    """(vertex, sigma) of the least-squares parabola through the points, or None."""
    ok = np.isfinite(f)
    if ok.sum() < 3:
        return None
    a, b, _ = np.polyfit(d[ok], f[ok], 2)
    if not a > 0:
        return None
    return float(-b / (2 * a)), float(1.0 / math.sqrt(2 * a))


def profile_delay(
    evaluate_many: EvaluateMany,
    grid_s: Sequence[float] | np.ndarray | None = None,
    refine: bool = True,
    xatol_s: float = 0.002,
) -> DelayProfile:
    """Profile the NLL over ``grid_s`` (default :func:`delay_grid`) and refine the minimum.

    ``evaluate_many(delays)`` returns the NLL for each delay (``inf``/``nan`` for a
    failed run). Refinement: bounded Brent minimisation between the neighbours of the
    best grid point, to ``xatol_s``.
    """
    g = np.asarray(delay_grid() if grid_s is None else grid_s, dtype=np.float64)
    if g.size < 2 or np.any(np.diff(g) <= 0):
        raise ValueError("delay grid must be increasing with at least 2 points")
    f = np.asarray(evaluate_many(list(g)), dtype=np.float64)
    f = np.where(np.isfinite(f), f, np.nan)
    n_evals = g.size
    if not np.isfinite(f).any():
        raise RuntimeError("every filter run of the delay profile failed")
    i = int(np.nanargmin(f))
    # the upper end is an edge: the delay may lie beyond it. The lower end is one only
    # when the search starts above 0 ms; a fix cannot be valid after its time stamp, so
    # a minimum at 0 (or between 0 and the next grid point) is an answer, not a hint
    # that the range was too short
    at_edge = g.size > 2 and (i == g.size - 1 or (i == 0 and g[0] > 0.0))
    best_s, best_f = float(g[i]), float(f[i])
    # curvature from the grid points around the minimum
    lo, hi = max(0, i - 2), min(g.size, i + 3)
    par = _parabola(g[lo:hi], f[lo:hi])
    sigma = par[1] if par is not None else math.inf
    if refine:
        a = float(g[max(i - 1, 0)])
        b = float(g[min(i + 1, g.size - 1)])
        cache: dict[float, float] = {}

        def one(d: float) -> float:
            v = float(evaluate_many([d])[0])
            cache[d] = v
            return v if math.isfinite(v) else 1e300

        res = minimize_scalar(one, bounds=(a, b), method="bounded", options={"xatol": xatol_s})
        n_evals += len(cache)
        if math.isfinite(res.fun) and res.fun < best_f:
            best_s, best_f = float(res.x), float(res.fun)
    return DelayProfile(g, f, best_s, best_f, sigma, at_edge, n_evals)
