"""Withheld GPS fixes: how well a solution predicts fixes it never saw.

On a real log there is no ground truth, and the autopilot's own estimate is a causal
filter like strapnav's: agreeing with it says little about which is nearer the truth
(a smoothed solution, which uses later data, is further from it by construction). The
GPS fixes themselves are a truth-free check, if the filter does not see all of them.
:func:`holdout` removes blocks of fixes (``block_s`` long, one every ``every_s``, from
``skip_s`` after the first good fix on), replays the log without them, and measures
each solution against the fixes it did not have:

* the forward filter (what ``live`` would give), which coasts through each block on the
  IMU and closes on the next fix;
* the Rauch-Tung-Striebel smoothed solution (``replay --smooth``), which also has the
  fixes after the block;
* for context, the autopilot's estimate from the log, which *did* fuse those fixes (a
  bound it is not fair to hold strapnav to).

The residual of a fix is the fix minus the solution's position at the fix's time of
validity (its stamp less the GPS delay the run used), in the solution's takeoff-origin
NED frame (eqs. 2.22-2.24). It holds the GPS error too (about 0.5-1 m on these
receivers), the same for every solution.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from .errors import InputError

if TYPE_CHECKING:  # the command line's parser imports this module: keep it light
    from .params import FilterParams
    from .pipeline.solution import Solution
    from .sensors import SensorLog

#: default blocks: 5 s of fixes withheld every 30 s, from 60 s after the first good fix
BLOCK_S, EVERY_S, SKIP_S = 5.0, 30.0, 60.0


@dataclass(frozen=True)
class HoldoutScore:
    """One solution against the withheld fixes: RMS of fix - solution [m]."""

    name: str
    #: withheld fixes the solution covers (at their time of validity)
    n: int
    #: against the solution's position
    horiz_rms_m: float
    down_rms_m: float
    #: against the fix the solution predicts: its position plus its GPS error state
    #: (the Gauss-Markov part of the GPS error, :data:`strapnav.ekf.state.GPS_BIAS`);
    #: NaN for an estimate without one (the autopilot's)
    pred_horiz_rms_m: float = float("nan")
    pred_down_rms_m: float = float("nan")
    #: the solution fused these fixes (the autopilot's estimate)
    fused: bool = False


@dataclass
class Holdout:
    """What :func:`holdout` withheld and how each solution predicts it."""

    block_s: float
    every_s: float
    skip_s: float
    #: good fixes withheld, and good fixes in the log
    n_withheld: int
    n_good: int
    scores: list[HoldoutScore] = field(default_factory=list)

    def score(self, name: str) -> HoldoutScore:
        for s in self.scores:
            if s.name == name:
                return s
        raise KeyError(name)

    def lines(self) -> list[str]:
        w = max([10, *(len(sc.name) for sc in self.scores)])
        out = [f"withheld {self.n_withheld} of {self.n_good} GPS fixes ({self.block_s:g} s every "
               f"{self.every_s:g} s from {self.skip_s:g} s after the first fix); RMS of fix - solution [m]:",
               f"  {'':{w}s} {'':>6s} {'predicted fix':>19s}   {'position':>19s}",
               f"  {'':{w}s} {'fixes':>6s} {'horizontal':>10s} {'down':>8s}   {'horizontal':>10s} {'down':>8s}"]

        def num(v: float) -> str:
            return f"{v:.3f}" if np.isfinite(v) else "-"

        for sc in self.scores:
            note = "   (fused these fixes)" if sc.fused else ""
            out.append(f"  {sc.name:{w}s} {sc.n:6d} {num(sc.pred_horiz_rms_m):>10s} {num(sc.pred_down_rms_m):>8s}   "
                       f"{num(sc.horiz_rms_m):>10s} {num(sc.down_rms_m):>8s}{note}")
        out.append("predicted fix: the position plus the solution's GPS error state (the receiver's slow error),")
        out.append("  the fix it expects; position: the slow error is left in the residual. Neither is the")
        out.append("  vehicle's own position error: no GPS fix can tell that from the receiver's slow error.")
        return out


def withheld_fixes(t_us: np.ndarray, good: np.ndarray, block_s: float = BLOCK_S, every_s: float = EVERY_S,
                   skip_s: float = SKIP_S) -> np.ndarray:
    """Boolean mask of the fixes to withhold: good fixes whose time since the first good
    fix is at least ``skip_s`` and falls in the last ``block_s`` of an ``every_s``
    period."""
    if not (0.0 < block_s < every_s):
        raise InputError(f"holdout: need 0 < block ({block_s:g} s) < period ({every_s:g} s)")
    if not skip_s >= 0.0:
        raise InputError(f"holdout: the skip must be >= 0 s, got {skip_s:g}")
    good = np.asarray(good, dtype=bool)
    if not good.any():
        return np.zeros(len(good), dtype=bool)
    since = (np.asarray(t_us, dtype=np.int64) - int(t_us[np.argmax(good)])) * 1e-6
    return good & (since >= skip_s) & (np.mod(since - skip_s, every_s) >= every_s - block_s)


def _rms(r: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2))), float(np.sqrt(np.mean(r[:, 2] ** 2)))


def _score(name: str, t_s: np.ndarray, llh: np.ndarray, gps_error: np.ndarray | None, fix_t_s: np.ndarray,
           fix_llh: np.ndarray, origin: np.ndarray, fused: bool = False) -> HoldoutScore | None:
    ok = np.isfinite(llh).all(axis=1)
    t_s, llh = t_s[ok], llh[ok]
    if len(t_s) < 2:
        return None
    inside = (fix_t_s >= t_s[0]) & (fix_t_s <= t_s[-1])
    if not inside.any():
        return None
    ft = fix_t_s[inside]
    at = np.column_stack([np.interp(ft, t_s, llh[:, k]) for k in range(3)])
    from .earth import geodetic_to_ned

    r = geodetic_to_ned(fix_llh[inside], origin) - geodetic_to_ned(at, origin)
    h, d = _rms(r)
    ph = pd = float("nan")
    if gps_error is not None:
        e = gps_error[ok]
        ph, pd = _rms(r - np.column_stack([np.interp(ft, t_s, e[:, k]) for k in range(3)]))
    return HoldoutScore(name, int(inside.sum()), h, d, ph, pd, fused)


def withhold(log: SensorLog, params: FilterParams | None = None, block_s: float = BLOCK_S,
             every_s: float = EVERY_S, skip_s: float = SKIP_S) -> tuple[SensorLog, np.ndarray]:
    """(the log without the withheld fixes, the mask of withheld fixes in ``log.gps``).
    A log with several boots keeps its main boot segment only. An
    :class:`~strapnav.errors.InputError` if there is no fix to withhold."""
    from .params import FilterParams

    p = params if params is not None else FilterParams()
    gps = log.gps
    good = gps.good(p.gps.min_fix) & np.isfinite(gps.lat) & np.isfinite(gps.lon) & np.isfinite(gps.alt_m)
    held = withheld_fixes(gps.t_us, good, block_s, every_s, skip_s)
    if not held.any():
        span = float(np.ptp(gps.t_us[good])) * 1e-6 if good.any() else 0.0
        raise InputError(f"holdout: no fix to withhold: the log's {int(good.sum())} good fixes span "
                         f"{span:.0f} s, and the first {skip_s:g} s of them are kept (a shorter skip or period withholds some)")
    return replace(log, gps=gps.select(~held), boot_segments=[]), held


def score(log: SensorLog, held: np.ndarray, solutions: list[tuple[str, Solution]], block_s: float = BLOCK_S,
          every_s: float = EVERY_S, skip_s: float = SKIP_S, onboard: bool = True) -> Holdout:
    """Score ``solutions`` ((name, Solution), run on the log without the ``held`` fixes
    of ``log.gps``) and, with ``onboard``, the log's own estimate against those fixes.
    Each fix is taken at its time of validity as the solution's run had it: its stamp
    less the GPS delay that run used (the first solution's for the onboard estimate),
    so solutions run with different delays are each scored as they predict the fix."""
    gps = log.gps
    first = solutions[0][1] if solutions else None
    p = first.meta.get("params") if first is not None else None
    good = gps.good(p.gps.min_fix if p is not None else 3) & np.isfinite(gps.lat)
    res = Holdout(block_s, every_s, skip_s, int(held.sum()), int(good.sum()))
    if first is None:
        return res
    def fix_time(sol: Solution) -> np.ndarray:
        q = sol.meta.get("params")
        return gps.t_us[held] * 1e-6 - (float(q.gps.delay_s) if q is not None else 0.0)

    fix_t = fix_time(first)
    fix_llh = np.column_stack([gps.lat[held], gps.lon[held], gps.alt_m[held]])
    origin = first.origin_llh
    for name, s in solutions:
        sc = _score(name, s.time_s, s.llh, s.gps_error, fix_time(s), fix_llh, origin)
        if sc is not None:
            res.scores.append(sc)
    if onboard:
        from .compare import _pick

        got = _pick(log.reference, lambda r: r.lat)
        if got is not None:
            name, ref = got
            llh = np.column_stack([ref.lat, ref.lon, ref.alt_m])
            sc = _score(name, ref.t_us * 1e-6, llh, None, fix_t, fix_llh, origin, fused=True)
            if sc is not None:
                res.scores.append(sc)
    return res


def holdout(log: SensorLog, params: FilterParams | None = None, block_s: float = BLOCK_S,
            every_s: float = EVERY_S, skip_s: float = SKIP_S, rate_hz: float = 50.0,
            smooth: bool = True, onboard: bool = True) -> Holdout:
    """Replay ``log`` with blocks of its GPS fixes withheld (:func:`withhold`) and score
    the forward filter, the smoothed solution (``smooth``) and the log's own estimate
    (``onboard``) against them (:func:`score`). Costs two replays (the smoother
    overwrites the forward rows it smooths, so the filter is a run of its own)."""
    from .api import replay

    kept, held = withhold(log, params, block_s, every_s, skip_s)
    runs = [("filter", replay(kept, params, smooth=False, rate_hz=rate_hz))]
    if smooth:
        runs.append(("smoothed", replay(kept, params, smooth=True, rate_hz=rate_hz)))
    return score(log, held, runs, block_s, every_s, skip_s, onboard)
