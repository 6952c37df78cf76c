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

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from .earth import geodetic_to_ned
from .errors import InputError

if TYPE_CHECKING:  # the command line's parser imports this module: keep it light
    from .params import FilterParams
    from .pipeline.solution import Solution
    from .sensors import GpsSamples, SensorLog

#: default blocks: 5 s of fixes withheld every 30 s, from 60 s after the first good fix
BLOCK_S, EVERY_S, SKIP_S = 5.0, 30.0, 60.0
#: a monitored fix's position 1-sigma per axis [m] (:func:`monitored`): its weight is
#: 1e-8 of a 1-m fix's, so the filter's state is as without it
MONITOR_SIGMA_M = 1e4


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


@dataclass(frozen=True)
class HoldoutNis:
    """The forward filter's own uncertainty at the withheld fixes: each fix's NIS
    against the filter's predicted-fix covariance ``H P H' + R`` (``R`` the 1-sigma the
    fix would have had), from a run that sees them with no weight (:func:`monitored`)."""

    #: fixes with a NIS
    n: int
    #: mean NIS / 3 (1 when the filter's uncertainty is honest)
    mean_per_dof: float
    #: fraction within the chi-square 95 % bound (0.95 when honest)
    within_95: float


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
    #: the forward filter's own 1-sigma at the withheld fixes (None: not measured)
    nis: HoldoutNis | None = None
    #: the first re-initialisation of the scored solutions [s] (inf: none); fixes from
    #: then on are not scored
    until_s: float = float("inf")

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

        if np.isfinite(self.until_s):
            out.append(f"  (scored up to the filter's first re-initialisation, at {self.until_s:.1f} s: a new "
                       "alignment after a divergence or a crash)")
        for sc in self.scores:
            note = "   (fused these fixes)" if sc.fused else ""
            out.append(f"  {sc.name:{w}s} {sc.n:6d} {num(sc.pred_horiz_rms_m):>10s} {num(sc.pred_down_rms_m):>8s}   "
                       f"{num(sc.horiz_rms_m):>10s} {num(sc.down_rms_m):>8s}{note}")
        if self.nis is not None and self.nis.n:
            out.append(f"filter's own 1-sigma at {self.nis.n} withheld fixes: mean NIS/dof {self.nis.mean_per_dof:.2f}, "
                       f"{100 * self.nis.within_95:.0f} % within the chi-square 95 % bound (1 and 95 % if honest)")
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


def _good(gps: GpsSamples, min_fix: int) -> np.ndarray:
    """The fixes the filter would fuse as positions: good fix type, finite position."""
    return gps.good(min_fix) & np.isfinite(gps.lat) & np.isfinite(gps.lon) & np.isfinite(gps.alt_m)


def _rms(r: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2))), float(np.sqrt(np.mean(r[:, 2] ** 2)))


def first_reinit_s(sol: Solution) -> float:
    """When ``sol``'s filter first re-initialised [s] (inf: never). After a divergence or
    a crash it starts a new solution, which the withheld fixes are not scored against."""
    reinit = sol.meta.get("reinit_s") or []
    return float(reinit[0]) if len(reinit) else float("inf")


def _score(name: str, t_s: np.ndarray, llh: np.ndarray, gps_error: np.ndarray | None, fix_t_s: np.ndarray,
           fix_llh: np.ndarray, origin: np.ndarray, until_s: float = float("inf"),
           fused: bool = False) -> HoldoutScore | None:
    ok = np.isfinite(llh).all(axis=1)
    t_s, llh = t_s[ok], llh[ok]
    if len(t_s) < 2:
        return None
    inside = (fix_t_s >= t_s[0]) & (fix_t_s <= t_s[-1]) & (fix_t_s < until_s)
    if not inside.any():
        return None
    ft = fix_t_s[inside]
    at = np.column_stack([np.interp(ft, t_s, llh[:, k]) for k in range(3)])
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
    good = _good(gps, p.gps.min_fix)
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
    so solutions run with different delays are each scored as they predict the fix.
    Fixes from a solution's first re-initialisation on (a divergence, a crash) are not
    scored against it."""
    gps = log.gps
    first = solutions[0][1] if solutions else None
    p = first.meta.get("params") if first is not None else None
    good = _good(gps, p.gps.min_fix if p is not None else 3)
    res = Holdout(block_s, every_s, skip_s, int(held.sum()), int(good.sum()))
    if first is None:
        return res

    def fix_time(sol: Solution) -> np.ndarray:
        q = sol.meta.get("params")
        return gps.t_us[held] * 1e-6 - (float(q.gps.delay_s) if q is not None else 0.0)

    res.until_s = min(first_reinit_s(sol) for _, sol in solutions)
    fix_t = fix_time(first)
    fix_llh = np.column_stack([gps.lat[held], gps.lon[held], gps.alt_m[held]])
    origin = first.origin_llh
    for name, s in solutions:
        sc = _score(name, s.time_s, s.llh, s.gps_error, fix_time(s), fix_llh, origin, first_reinit_s(s))
        if sc is not None:
            res.scores.append(sc)
    if onboard:
        from .compare import _pick

        got = _pick(log.reference, lambda r: r.lat)
        if got is not None:
            name, ref = got
            llh = np.column_stack([ref.lat, ref.lon, ref.alt_m])
            sc = _score(name, ref.t_us * 1e-6, llh, None, fix_t, fix_llh, origin, first_reinit_s(first), fused=True)
            if sc is not None:
                res.scores.append(sc)
    return res


def monitored(log: SensorLog, held: np.ndarray, params: FilterParams | None = None) -> SensorLog:
    """``log`` with its ``held`` fixes kept for the innovation record only: their
    position 1-sigma becomes :data:`MONITOR_SIGMA_M` (the reported accuracy divided by
    ``gps.pos_scale``) and their velocity unknown. The filter then records each one's
    innovation and covariance and barely moves (the main boot segment only, as
    :func:`withhold`)."""
    from .params import FilterParams

    p = params if params is not None else FilterParams()
    g = log.gps
    acc = MONITOR_SIGMA_M / p.gps.pos_scale
    hacc, vacc = g.hacc.copy(), g.vacc.copy()
    hacc[held] = acc
    vacc[held] = acc
    vel = g.vel_ned.copy()
    vel[held] = np.nan
    speed, course = g.speed.copy(), g.course.copy()
    speed[held] = np.nan
    course[held] = np.nan
    gps = replace(g, hacc=hacc, vacc=vacc, vel_ned=vel, speed=speed, course=course)
    return replace(log, gps=gps, boot_segments=[])


def fix_nis(log: SensorLog, held: np.ndarray, sol: Solution) -> np.ndarray:
    """Per withheld fix, its NIS against the predicted-fix covariance of ``sol`` (a
    forward run on :func:`monitored`): ``nu' (S - R_monitor + R) ^-1 nu``, with ``R``
    the 1-sigma the fix would have had with the run's parameters. NaN where the run
    has no record of the fix, and from its first re-initialisation on."""
    from .ekf.aiding.gps import sigmas
    from .ekf.state import K_GPS_POS

    p = sol.meta["params"]
    g = log.gps
    t_valid = g.t_us[held] - np.int64(round(p.gps.delay_s * 1e6))
    sh, sv, _ = sigmas(g.select(held), p)
    il = sol.innovations
    pos = np.flatnonzero((il.kind == K_GPS_POS) & il.used)
    k = np.minimum(np.searchsorted(il.t_us[pos], t_valid), max(len(pos) - 1, 0))
    out = np.full(len(t_valid), np.nan)
    if not len(pos):
        return out
    i = pos[k]
    ok = (il.t_us[i] == t_valid) & (t_valid * 1e-6 < first_reinit_s(sol))
    i = i[ok]
    nu = il.z[i] - il.z_pred[i]
    S = il.S[i] - il.R[i]
    S[:, [0, 1, 2], [0, 1, 2]] += np.column_stack([sh[ok] ** 2, sh[ok] ** 2, sv[ok] ** 2])
    out[ok] = np.einsum("ni,ni->n", nu, np.linalg.solve(S, nu[..., None])[..., 0])
    return out


def evaluate(log: SensorLog, kept: SensorLog, held: np.ndarray, params: FilterParams | None = None, *,
             block_s: float = BLOCK_S, every_s: float = EVERY_S, skip_s: float = SKIP_S, rate_hz: float = 50.0,
             smooth: bool = True, onboard: bool = True, nis: bool = True, origin_llh: np.ndarray | None = None,
             progress: Callable[[float], None] | None = None) -> Holdout:
    """Run the filter on ``kept`` (:func:`withhold` of ``log``), with ``smooth`` the
    smoother in a run of its own (it overwrites the forward rows it smooths), and score
    both and, with ``onboard``, the log's own estimate against the ``held`` fixes
    (:func:`score`); with ``nis`` a third run on :func:`monitored` gives the filter's own
    1-sigma there (:func:`fix_nis`). ``progress(f)``: the share of the runs done."""
    from .api import replay

    jobs = [("filter", kept, False)] + ([("smoothed", kept, True)] if smooth else [])
    if nis:
        jobs.append(("monitored", monitored(log, held, params), False))
    sols = {}
    for k, (name, lg, smoothed) in enumerate(jobs):
        step = None if progress is None else (lambda f, k=k: progress((k + f) / len(jobs)))
        sols[name] = replay(lg, params, smooth=smoothed, rate_hz=rate_hz, origin_llh=origin_llh, progress=step)
    res = score(log, held, [(n, sols[n]) for n in ("filter", "smoothed") if n in sols], block_s, every_s, skip_s,
                onboard)
    if nis:
        res.nis = nis_summary(fix_nis(log, held, sols["monitored"]))
    return res


def holdout(log: SensorLog, params: FilterParams | None = None, block_s: float = BLOCK_S,
            every_s: float = EVERY_S, skip_s: float = SKIP_S, rate_hz: float = 50.0,
            smooth: bool = True, onboard: bool = True, nis: bool = True) -> Holdout:
    """Replay ``log`` with blocks of its GPS fixes withheld (:func:`withhold`) and score
    the solutions against them (:func:`evaluate`). Costs two replays, and one more for
    ``nis``."""
    kept, held = withhold(log, params, block_s, every_s, skip_s)
    return evaluate(log, kept, held, params, block_s=block_s, every_s=every_s, skip_s=skip_s, rate_hz=rate_hz,
                    smooth=smooth, onboard=onboard, nis=nis)


def nis_summary(nis: np.ndarray) -> HoldoutNis:
    """:class:`HoldoutNis` of per-fix NIS values (NaN ones left out)."""
    from .ekf.gates import chi2_ppf

    v = nis[np.isfinite(nis)]
    if not len(v):
        return HoldoutNis(0, float("nan"), float("nan"))
    return HoldoutNis(len(v), float(np.mean(v) / 3.0), float(np.mean(v <= chi2_ppf(0.95, 3))))
