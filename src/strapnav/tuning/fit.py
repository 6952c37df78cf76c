"""Fitting the filter's noise parameters and GPS delay to logs (``strapnav tune``).

Objective
---------
The negative log-likelihood (NLL) of the aiding innovations, the prediction-error
decomposition of a Kalman filter's likelihood: for every aiding update ``i`` (GPS
position, GPS velocity, magnetometer heading, barometric height) with innovation
``y_i = z_i - h(x_i^-)`` (m_i components) and innovation covariance
``S_i = H_i P_i^- H_i^T + R_i``,

    NLL = sum_i 1/2 [ y_i^T S_i^-1 y_i + ln det S_i + m_i ln(2 pi) ],

summed over the updates of the selected sources in every log (``-log N(y; 0, S)``, the
same term as filterpy's ``KalmanFilter.log_likelihood``). The filter already computes
``y^T S^-1 y`` (the NIS) and ``S`` for every update (:class:`InnovationLog`).

Choices that make the objective well posed:

* Gates opened during the fit (probability ``FIT_GATE`` = 1 - 1e-9, i.e. NIS > 37 for
  one degree of freedom): with the user's gates (often 0.99999), which updates are
  fused would change with the parameters being fitted, and a parameter set that rejects
  a source would look good. The sum runs over every *used* update (decimation by
  ``max_rate_hz`` does not depend on the tunables); an update whose NIS still exceeds
  the open gate contributes the gate value (a truncated, outlier-robust term) instead
  of its full NIS, so one glitch cannot drive the noise up.
* A fixed window per log: updates count when their time *stamp* is at least
  ``skip_s`` + ``delay_max`` after the filter's start (alignment transients are not
  evidence about the noise, and every candidate delay then sums over the same fixes),
  and not after the last IMU sample.
* Parameters are fitted as logarithms within sanity bounds (:data:`TUNABLES`) with
  :func:`scipy.optimize.minimize` (Nelder-Mead, bounded) and
  :func:`scipy.optimize.minimize_scalar` (bounded Brent) for 1-D stages: derivative-free
  because the magnetometer-offset learning switches on a covariance threshold, so the
  NLL has small steps. (Bounded Powell was tried: its line searches span the whole
  bounded range, cost ~2x the evaluations and jumped into the wrong basin.) The GPS delay is profiled on a grid (:mod:`strapnav.tuning.delay`). The
  magnetometer's likelihood sets only its own sigma (see :func:`tune` for why and for
  the stages).
* IMU "motion" terms (``imu.accel_motion``/``gyro_motion``: process noise for the change
  of the true signal between samples, ``(motion * dt)^2`` per sample) are white process
  noise with the same effect as the densities at one IMU rate: from one log they cannot
  be told apart. ``motion="zero"`` (default) sets them to 0 during the fit and in the
  result, so ``accel_noise``/``gyro_noise`` are the *effective* densities at the log's
  IMU rate (for instantaneous samples at >= 100 Hz from a smooth flight, the sensor's
  own density). ``motion="hold"`` keeps the starting values and fits the densities on
  top of them (densities then go to their lower bound when the motion terms already
  explain the data).

Uncertainty: after the fit, each tunable gets a conditional 1-sigma of its logarithm
from the NLL curvature (two extra evaluations per tunable, at ``x exp(+-h)``); a
parameter with a flat likelihood (bias random walks in flights of a few minutes) is
reported as not determined by the logs; bias walks whose 1-D fit gains less than 1 in
NLL keep their starting value.

Parallelism: one process per job (:class:`concurrent.futures.ProcessPoolExecutor`),
each holding every log; an evaluation is one task per (log, parameter set), so a delay
profile or the curvature step keeps all jobs busy even with one log.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize, minimize_scalar
from scipy.stats import chi2

from ..ekf.innovation import InnovationLog
from ..ekf.packing import K_GPS_POS, K_GPS_VEL, KIND_NAMES
from ..errors import InputError
from ..params import FilterParams
from ..sensors import SensorLog
from .delay import DelayProfile, delay_grid, profile_delay

#: every measurement kind the filter logs, in its kind order (statistics are indexed so)
SOURCES: tuple[str, ...] = KIND_NAMES
#: the aiding sensors in the objective by default (pseudo-measurements such as the
#: level prior of sparse IMU logs have no fitted noise and stay out)
DEFAULT_SOURCES: tuple[str, ...] = tuple(s for s in SOURCES if s in ("gps_pos", "gps_vel", "mag", "baro"))
#: gate probability used while fitting (see the module docstring)
FIT_GATE = 1.0 - 1e-9
_LN2PI = math.log(2.0 * math.pi)
#: magnetometer heading sigma that stands for "not fused" in the process-noise stages [rad]
NO_MAG_SIGMA = 30.0
_CAP = np.array([np.inf] + [float(chi2.ppf(FIT_GATE, m)) for m in (1, 2, 3)])


@dataclass(frozen=True)
class Tunable:
    """A fitted parameter: dotted name in :class:`FilterParams`, bounds, unit, source it
    belongs to (``None``: process noise, affects every source)."""

    name: str
    lo: float
    hi: float
    unit: str
    source: str | None = None


TUNABLES: dict[str, Tunable] = {t.name: t for t in (
    Tunable("imu.accel_noise", 1e-4, 10.0, "m/s^2/sqrt(Hz)"),
    Tunable("imu.gyro_noise", 1e-6, 1.0, "rad/s/sqrt(Hz)"),
    Tunable("imu.accel_bias_walk", 1e-7, 1.0, "m/s^3/sqrt(Hz)"),
    Tunable("imu.gyro_bias_walk", 1e-9, 0.1, "rad/s^2/sqrt(Hz)"),
    Tunable("gps.pos_scale", 0.01, 20.0, "", "gps_pos"),
    Tunable("gps.vel_scale", 0.02, 50.0, "", "gps_vel"),
    Tunable("mag.heading_sigma", 1e-3, 3.0, "rad", "mag"),
    Tunable("baro.sigma", 0.01, 30.0, "m", "baro"),
)}
DEFAULT_TUNABLES: tuple[str, ...] = tuple(TUNABLES)


def get_param(p: FilterParams, name: str) -> float:
    sec, key = name.split(".")
    return float(getattr(getattr(p, sec), key))


def set_param(p: FilterParams, name: str, value: float) -> FilterParams:
    """Copy of ``p`` with the dotted parameter ``name`` set to ``value``."""
    sec, key = name.split(".")
    return replace(p, **{sec: replace(getattr(p, sec), **{key: value})})


def fit_view(p: FilterParams, motion: str = "zero") -> FilterParams:
    """The parameters as the fit runs them: gates opened (``FIT_GATE``) and, with
    ``motion="zero"``, no IMU motion terms; the GPS delay is the one given (not the
    autopilot's from the log, ``gps.delay_auto``)."""
    q = replace(p, gps=replace(p.gps, gate_pos=FIT_GATE, gate_vel=FIT_GATE, delay_auto=False),
                mag=replace(p.mag, gate=FIT_GATE), baro=replace(p.baro, gate=FIT_GATE))
    if motion == "zero":
        q = replace(q, imu=replace(q.imu, accel_motion=0.0, gyro_motion=0.0))
    elif motion != "hold":
        raise ValueError(f"motion must be 'zero' or 'hold', got {motion!r}")
    return q


# ------------------------------------------------------------------- likelihood
@dataclass
class SourceStats:
    """Per-source sums over the updates in the window (arrays indexed by kind)."""

    used: np.ndarray
    accepted: np.ndarray
    sum_nis: np.ndarray  # over accepted updates
    sum_dof: np.ndarray  # over accepted updates
    nll: np.ndarray  # over used updates (NIS truncated at the fit gate)

    @classmethod
    def zeros(cls) -> SourceStats:
        k = len(SOURCES)
        return cls(np.zeros(k, np.int64), np.zeros(k, np.int64), np.zeros(k), np.zeros(k), np.zeros(k))

    def __add__(self, other: SourceStats) -> SourceStats:
        return SourceStats(self.used + other.used, self.accepted + other.accepted,
                           self.sum_nis + other.sum_nis, self.sum_dof + other.sum_dof,
                           self.nll + other.nll)

    def mean_nis(self) -> np.ndarray:
        """Mean NIS of accepted updates per source (nan where there are none)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.accepted > 0, self.sum_nis / np.maximum(self.accepted, 1), np.nan)

    def mean_dof(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.accepted > 0, self.sum_dof / np.maximum(self.accepted, 1), np.nan)

    def ratio(self) -> np.ndarray:
        """Mean NIS / mean degrees of freedom per source (1 for a consistent filter)."""
        return self.mean_nis() / self.mean_dof()

    def as_dict(self) -> dict[str, dict[str, float]]:
        out = {}
        mn, md = self.mean_nis(), self.mean_dof()
        for k, name in enumerate(SOURCES):
            if self.used[k] == 0:
                continue
            out[name] = {"used": int(self.used[k]), "accepted": int(self.accepted[k]),
                         "mean_nis": float(mn[k]), "dof": float(md[k]), "nll": float(self.nll[k])}
        return out


def innovation_stats(
    il: InnovationLog, gps_delay_s: float = 0.0, t_lo_us: int | None = None,
    t_hi_us: int | None = None,
) -> SourceStats:
    """Per-source NLL (module docstring) and NIS sums over the used updates whose time
    stamp lies in ``[t_lo_us, t_hi_us]``. GPS records carry their time of validity;
    their stamp is that plus ``gps_delay_s``."""
    st = SourceStats.zeros()
    stamp = il.t_us.copy()
    gps = (il.kind == K_GPS_POS) | (il.kind == K_GPS_VEL)
    stamp[gps] += np.int64(round(gps_delay_s * 1e6))
    sel = il.used.copy()
    if t_lo_us is not None:
        sel &= stamp >= t_lo_us
    if t_hi_us is not None:
        sel &= stamp <= t_hi_us
    for m in (1, 2, 3):
        sm = sel & (il.dof == m)
        if not sm.any():
            continue
        S = il.S[sm, :m, :m]
        sign, logdet = np.linalg.slogdet(S)
        nis = il.nis[sm]
        bad = ~(sign > 0) | ~np.isfinite(nis) | ~np.isfinite(logdet)
        term = 0.5 * (np.minimum(nis, _CAP[m]) + logdet + m * _LN2PI)
        term = np.where(bad, np.inf, term)
        kinds = il.kind[sm]
        acc = il.accepted[sm]
        for k in range(len(SOURCES)):
            mk = kinds == k
            if not mk.any():
                continue
            st.used[k] += int(mk.sum())
            st.nll[k] += float(term[mk].sum())
            ma = mk & acc
            st.accepted[k] += int(ma.sum())
            st.sum_nis[k] += float(nis[ma].sum())
            st.sum_dof[k] += float(m * ma.sum())
    return st


# ------------------------------------------------------------------- evaluation
LogSource = SensorLog | str | Path


def _light(log: SensorLog) -> SensorLog:
    """The log with only what the filter reads (smaller to send to workers)."""
    meta = {k: log.meta[k] for k in ("path", "format") if k in log.meta}
    return SensorLog(imu=log.imu, gps=log.gps, mag=log.mag, baro=log.baro, meta=meta)


def _load(src: LogSource, imu: int | None, gps: int | None) -> SensorLog:
    if isinstance(src, SensorLog):
        return _light(src)
    from ..io import open_log

    return _light(open_log(src, imu=imu, gps=gps, quiet=True))


_WORKER_LOGS: list[SensorLog] = []
#: an input error met while a worker read the logs, raised again by its first task: an
#: exception in the pool's initializer would only surface as BrokenProcessPool (a
#: traceback) and lose the one-line message
_WORKER_ERROR: InputError | None = None


def _warm_up() -> None:
    """Run the compiled filter once on a short simulated flight (every aiding path)."""
    from ..ekf.runner import replay
    from ..sim import simulate

    replay(simulate("multirotor", seed=0, duration_s=8.0, imu_rate_hz=50.0).log, FilterParams(), rate_hz=1.0)


def _init_worker(sources: list[LogSource], imu: int | None, gps: int | None) -> None:
    global _WORKER_LOGS, _WORKER_ERROR
    try:
        _WORKER_LOGS = [_load(s, imu, gps) for s in sources]
    except InputError as exc:
        _WORKER_ERROR = exc


@dataclass
class RunResult:
    """One filter run's contribution: stats over the window, the window, failure text."""

    stats: SourceStats
    window: tuple[int, int]
    error: str = ""


def run_one(log: SensorLog, params: FilterParams, window: tuple[int, int] | None,
            skip_s: float, delay_max_s: float, rate_hz: float = 1.0) -> RunResult:
    """Replay ``log`` with ``params`` and sum its innovation statistics in ``window``
    (``None``: derive it from this run, see the module docstring)."""
    from ..ekf.runner import replay
    from ..errors import NoUsableData

    p = params
    if log.mag is None and p.mag.use:
        p = replace(p, mag=replace(p.mag, use=False))
    if log.baro is None and p.baro.use:
        p = replace(p, baro=replace(p.baro, use=False))
    try:
        with np.errstate(all="ignore"):
            sol = replay(log, p, rate_hz=rate_hz)
    except NoUsableData:
        raise
    except (FloatingPointError, ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
        st = SourceStats.zeros()
        st.nll[:] = np.inf
        return RunResult(st, window or (0, 0), error=f"{type(exc).__name__}: {exc}")
    if window is None:
        from .static import first_violent_sample

        t0 = int(sol.init.t_us) + int(round((skip_s + delay_max_s) * 1e6))
        t1 = int(log.imu.t_us[-1])
        k = first_violent_sample(log.imu, t0)
        if k is not None:  # a crash or tumble: its innovations say nothing about noise
            t1 = int(log.imu.t_us[k]) - 1_000_000
        window = (t0, max(t0, t1))
    st = innovation_stats(sol.innovations, p.gps.delay_s, *window)
    return RunResult(st, window)


def _task(i: int, params: FilterParams, window: tuple[int, int] | None, skip_s: float,
          delay_max_s: float) -> RunResult:
    if _WORKER_ERROR is not None:
        raise InputError(str(_WORKER_ERROR))
    return run_one(_WORKER_LOGS[i], params, window, skip_s, delay_max_s)


@dataclass
class Evaluation:
    """Stats summed over the logs for one parameter set."""

    stats: SourceStats
    per_log: list[SourceStats]
    errors: list[str]

    def nll(self, sources: Iterable[int]) -> float:
        v = float(sum(self.stats.nll[k] for k in sources))
        return v if math.isfinite(v) else math.inf


class Evaluator:
    """Runs the filter over a fixed set of logs for many parameter sets.

    ``jobs`` > 1 starts that many worker processes (each reads every log once);
    ``jobs`` = 1 runs in this process. The first evaluation fixes each log's
    likelihood window. Use as a context manager (or call :meth:`close`).
    """

    def __init__(self, logs: Sequence[LogSource], jobs: int = 1, imu: int | None = None,
                 gps: int | None = None, skip_s: float = 5.0, delay_max_s: float = 0.4) -> None:
        if not logs:
            raise InputError("tune: no logs given")
        self.n_logs = len(logs)
        self.skip_s = float(skip_s)
        self.delay_max_s = float(delay_max_s)
        self.windows: list[tuple[int, int] | None] = [None] * self.n_logs
        self.n_evals = 0
        self.n_runs = 0
        self.jobs = max(1, int(jobs))
        self._pool: ProcessPoolExecutor | None = None
        self._logs: list[SensorLog] = []
        if self.jobs > 1:
            import multiprocessing as mp

            # fork (where available) shares the already-imported modules; the logs are
            # read by the workers themselves (in parallel)
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
            if ctx is not None:
                _warm_up()  # compile (or load) the kernel once, before the workers fork
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=ctx, initializer=_init_worker,
                                             initargs=(list(logs), imu, gps))
            self.meta = [{"path": str(s)} if not isinstance(s, SensorLog) else dict(s.meta) for s in logs]
        else:
            self._logs = [_load(s, imu, gps) for s in logs]
            self.meta = [dict(lg.meta) for lg in self._logs]

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def evaluate_many(self, params_list: Sequence[FilterParams]) -> list[Evaluation]:
        """One :class:`Evaluation` per parameter set (all runs submitted at once)."""
        jobs = [(k, i) for k in range(len(params_list)) for i in range(self.n_logs)]
        if self._pool is None:
            results = [run_one(self._logs[i], params_list[k], self.windows[i], self.skip_s,
                               self.delay_max_s) for k, i in jobs]
        else:
            futs = [self._pool.submit(_task, i, params_list[k], self.windows[i], self.skip_s,
                                      self.delay_max_s) for k, i in jobs]
            results = [f.result() for f in futs]
        self.n_evals += len(params_list)
        self.n_runs += len(jobs)
        out: list[Evaluation] = []
        for k in range(len(params_list)):
            per = [results[k * self.n_logs + i] for i in range(self.n_logs)]
            for i, r in enumerate(per):
                if self.windows[i] is None and not r.error:
                    self.windows[i] = r.window
            total = SourceStats.zeros()
            for r in per:
                total = total + r.stats
            out.append(Evaluation(total, [r.stats for r in per], [r.error for r in per if r.error]))
        return out

    def evaluate(self, params: FilterParams) -> Evaluation:
        return self.evaluate_many([params])[0]


# ------------------------------------------------------------------- the fit
@dataclass
class TuneResult:
    """Everything :func:`tune` found; ``params`` is ready for ``replay --params``."""

    params: FilterParams
    start: FilterParams
    tunables: tuple[str, ...]
    sources: tuple[str, ...]
    before: SourceStats  # start params as given (their own gates), fit window
    after: SourceStats  # tuned params (the start's gates), fit window
    nll_start: float  # objective (open gates) at the start
    nll_end: float
    log_sigma: dict[str, float]  # conditional 1-sigma of ln(value)
    delay: DelayProfile | None
    n_evals: int
    elapsed_s: float
    logs: list[str]
    motion: str
    history: list[str] = field(default_factory=list)

    def determined(self, name: str) -> bool:
        """True when the logs pin the parameter to better than a factor ~3 (1-sigma)."""
        s = self.log_sigma.get(name, math.inf)
        return math.isfinite(s) and s < math.log(3.0)

    def lines(self) -> list[str]:
        out = [f"tuned on {len(self.logs)} log(s): {', '.join(Path(x).name for x in self.logs)}",
               f"objective (innovation NLL, open gates): {self.nll_start:.1f} -> {self.nll_end:.1f} "
               f"({self.n_evals} evaluations, {self.elapsed_s:.1f} s)", "parameters:"]
        for name in self.tunables:
            a, b = get_param(self.start, name), get_param(self.params, name)
            s = self.log_sigma.get(name, math.inf)
            unc = f"1-sigma factor {math.exp(s):.2f}" if self.determined(name) else "not determined by these logs"
            unit = TUNABLES[name].unit
            out.append(f"  {name:22s} {a:11.4g} -> {b:11.4g} {unit:16s} ({unc})")
        if self.delay is not None:
            out.append(f"  {'gps.delay_s':22s} {self.start.gps.delay_s:11.4g} -> {self.params.gps.delay_s:11.4g} s")
        if self.motion == "zero":
            out.append("  imu.accel_motion, imu.gyro_motion set to 0: the noise densities above are the "
                       "effective ones at these logs' IMU rates")
        if self.delay is not None:
            out.extend(self.delay.lines())
        out.append("NIS per aiding source (mean NIS / dof of accepted updates; 1 = consistent):")
        out.append(f"  {'source':8s} {'used':>6s} {'before':>16s} {'after':>16s}")
        rb, ra = self.before.ratio(), self.after.ratio()
        mb, ma = self.before.mean_nis(), self.after.mean_nis()
        for k, name in enumerate(SOURCES):
            if self.after.used[k] == 0 and self.before.used[k] == 0:
                continue
            tag = "" if name in self.sources else "  (not in the objective)"
            out.append(f"  {name:8s} {int(self.after.used[k]):6d} {mb[k]:7.3f} ({rb[k]:5.2f}) "
                       f"{ma[k]:7.3f} ({ra[k]:5.2f})"
                       f"  rejected {int(self.before.used[k] - self.before.accepted[k])} -> "
                       f"{int(self.after.used[k] - self.after.accepted[k])}{tag}")
        return out

    def header(self) -> str:
        """Comment block for the params file."""
        lines = ["strapnav tune: fitted by maximising the innovation likelihood",
                 "(strapnav.tuning.fit); the report of that run:", ""]
        return "\n".join(lines + self.lines())


ProgressFn = Callable[[str], None]

#: white-noise tunables that scale one source's measurement noise (fixed-point start)
_SCALES = ("gps.pos_scale", "gps.vel_scale", "mag.heading_sigma", "baro.sigma")
#: process-noise densities (coarse scan, then simplex)
_WHITE_IMU = ("imu.accel_noise", "imu.gyro_noise")
#: slowly varying process noise (1-D fits at the end; often not determined)
_WALKS = ("imu.accel_bias_walk", "imu.gyro_bias_walk")


class _Fit:
    """The state of one :func:`tune` run: the current parameters and the stages."""

    def __init__(self, ev: Evaluator, cur: FilterParams, names: tuple[str, ...],
                 src_idx: list[int], budget: int, xtol: float, say: Callable[[str], None]) -> None:
        self.ev = ev
        self.cur = cur
        self.names = names
        self.src_idx = src_idx
        self.budget = budget
        self.xtol = xtol
        self.say = say

    # -- evaluation helpers
    def nll_many(self, plist: Sequence[FilterParams], src: Sequence[int] | None = None) -> list[float]:
        s = self.src_idx if src is None else src
        return [e.nll(s) for e in self.ev.evaluate_many(plist)]

    def nll(self, p: FilterParams, src: Sequence[int] | None = None) -> float:
        return self.nll_many([p], src)[0]

    @staticmethod
    def with_theta(p: FilterParams, names: Sequence[str], theta: Sequence[float]) -> FilterParams:
        for n, t in zip(names, theta, strict=True):
            lo, hi = TUNABLES[n].lo, TUNABLES[n].hi
            p = set_param(p, n, float(np.clip(math.exp(float(t)), lo, hi)))
        return p

    # -- stages
    def scales(self, p: FilterParams, iters: int = 3, mag: bool = True) -> FilterParams:
        """Fixed-point start for the measurement-noise scales: s <- s sqrt(mean NIS / dof),
        all sources at once (one filter run per iteration). Not the likelihood optimum
        (S also holds the state uncertainty), but within a factor ~1.5 of it, from
        anywhere."""
        todo = [n for n in _SCALES if n in self.names and (mag or n != "mag.heading_sigma")]
        if not todo:
            return p
        for _ in range(iters):
            st = self.ev.evaluate(p).stats
            ratio = st.ratio()
            for n in todo:
                r = ratio[SOURCES.index(TUNABLES[n].source)]
                if np.isfinite(r) and r > 0:
                    f = float(np.clip(math.sqrt(r), 0.05, 20.0))
                    p = self.with_theta(p, [n], [math.log(get_param(p, n) * f)])
        return p

    def scan(self, p: FilterParams, names: Sequence[str], src: Sequence[int],
             factors: Sequence[float] = tuple(3.0 ** k for k in range(-3, 4))) -> FilterParams:
        """Coarse 1-D scans (one parameter after the other, grid points in parallel)."""
        for n in names:
            if n not in self.names:
                continue
            v = get_param(p, n)
            plist = [self.with_theta(p, [n], [math.log(v * f)]) for f in factors]
            vals = self.nll_many(plist, src)
            j = int(np.argmin(vals))
            if math.isfinite(vals[j]):
                p = plist[j]
        return p

    def simplex(self, p: FilterParams, names: Sequence[str], src: Sequence[int], step: float,
                label: str) -> FilterParams:
        """Nelder-Mead in log-parameters (scipy, bounded) from ``p``."""
        names = [n for n in names if n in self.names]
        if not names or self.budget <= 0:
            return p
        theta0 = np.array([math.log(get_param(p, n)) for n in names])
        lo = np.array([math.log(TUNABLES[n].lo) for n in names])
        hi = np.array([math.log(TUNABLES[n].hi) for n in names])
        n0 = self.ev.n_evals

        def f(theta: np.ndarray) -> float:
            v = self.nll(self.with_theta(p, names, theta), src)
            return v if math.isfinite(v) else 1e30

        f0 = f(theta0)
        d = len(names)
        init = np.vstack([theta0] + [np.clip(theta0 + step * np.eye(d)[i], lo, hi) for i in range(d)])
        res = minimize(f, theta0, method="Nelder-Mead", bounds=list(zip(lo, hi, strict=True)),
                       options={"initial_simplex": init, "xatol": self.xtol, "fatol": 0.3,
                                "adaptive": d > 3, "maxfev": self.budget})
        used = self.ev.n_evals - n0
        self.budget -= used
        self.say(f"{label}: NLL {f0:.1f} -> {res.fun:.1f} ({used} evaluations)")
        return self.with_theta(p, names, res.x) if res.fun <= f0 else p

    def line(self, p: FilterParams, n: str, src: Sequence[int], half_width: float,
             keep_if_flat: float | None = None) -> tuple[FilterParams, bool]:
        """Bounded 1-D minimisation of one log-parameter within +-half_width. With
        ``keep_if_flat``, the value stays put unless the NLL drops by more than that
        (returns False then: the logs do not determine it)."""
        if n not in self.names:
            return p, False
        t0 = math.log(get_param(p, n))
        a = max(t0 - half_width, math.log(TUNABLES[n].lo))
        b = min(t0 + half_width, math.log(TUNABLES[n].hi))
        f0 = self.nll(p, src)

        def f(t: float) -> float:
            v = self.nll(self.with_theta(p, [n], [t]), src)
            return v if math.isfinite(v) else 1e30

        res = minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 2 * self.xtol})
        gain = f0 - float(res.fun)
        if keep_if_flat is not None and gain < keep_if_flat:
            return p, False
        return (self.with_theta(p, [n], [res.x]), True) if gain > 0 else (p, True)

    def delay(self, p: FilterParams, grid: np.ndarray, label: str,
              src: Sequence[int] | None = None) -> tuple[FilterParams, DelayProfile]:
        prof = profile_delay(
            lambda ds: self.nll_many([set_param(p, "gps.delay_s", float(d)) for d in ds], src), grid)
        self.say(f"{label}: {1e3 * prof.best_s:.1f} ms ({prof.n_evals} evaluations)")
        return set_param(p, "gps.delay_s", prof.best_s), prof


def tune(
    logs: Sequence[LogSource],
    start: FilterParams | None = None,
    *,
    tunables: Sequence[str] = DEFAULT_TUNABLES,
    sources: Sequence[str] = DEFAULT_SOURCES,
    fit_delay: bool = True,
    delay_max_s: float = 0.4,
    delay_step_s: float = 0.02,
    motion: str = "zero",
    jobs: int = 1,
    skip_s: float = 5.0,
    max_evals: int = 1000,
    xtol: float = 0.08,
    joint: bool = False,
    imu: int | None = None,
    gps: int | None = None,
    progress: ProgressFn | None = None,
) -> TuneResult:
    """Fit ``tunables`` (and, with ``fit_delay``, ``gps.delay_s`` over 0..``delay_max_s``)
    to ``logs`` (paths or :class:`SensorLog`) by minimising the innovation NLL of
    ``sources``; see the module docstring. ``start``: starting parameters (default
    :class:`FilterParams`); everything not fitted is kept from it, including its gates.
    Tunables of a source no log has (e.g. no barometer) are dropped. ``xtol``: simplex
    tolerance on the logarithms. ``max_evals``: cap on parameter sets evaluated by the
    simplex stages. ``progress(msg)`` receives one line per stage.

    Stages (coarse to fine): (1) measurement-noise scales by NIS fixed point; (2) coarse
    scans of the IMU white-noise densities (factors 1/27..27); (3) scales again;
    (4) delay profile on the grid; (5) simplex over the IMU white noise and the GPS/baro
    scales, magnetometer de-weighted to no information (``NO_MAG_SIGMA``; still used
    for the initial heading, so the alignment does not change); (6) magnetometer sigma, 1-D, from the magnetometer's
    own innovations with the magnetometer fused; (8) bias random walks, 1-D each, kept
    at the start value when the likelihood is flat; (9) delay profile again, and (5), (6)
    again when the delay moved by more than 5 ms; (7) a last simplex over the GPS/baro
    scales with the magnetometer fused.

    Why the magnetometer is kept out of the process-noise fit (unless ``joint``): its
    error in real vehicles and in the simulator is mostly a hard-iron offset, a heading
    bias that changes with yaw, which the filter does not model (only a slow offset
    learner). Its likelihood then prefers a tight heading sigma together with an
    inflated gyro noise that lets yaw follow the biased heading: on a simulated flight
    (seed 3, hard-iron heading error 4.5 deg) the joint optimum had gyro noise 3.2x the
    truth with a lower NLL than any point near the truth. ``joint=True`` fits every
    white-noise parameter on the full likelihood (stage 5 with the magnetometer fused
    and in the objective, no stage 6/7).
    """
    t_start = time.monotonic()
    start = (start or FilterParams()).validate()
    for n in tunables:
        if n not in TUNABLES:
            raise InputError(f"tune: unknown tunable '{n}' (known: {', '.join(TUNABLES)})")
    for s in sources:
        if s not in SOURCES:
            raise InputError(f"tune: unknown source '{s}' (known: {', '.join(SOURCES)})")
    if not (0.0 < delay_max_s <= 2.0) or not (0.0 < delay_step_s <= delay_max_s):
        raise InputError(f"tune: need 0 < delay step <= delay max <= 2 s, got {delay_step_s}, {delay_max_s}")
    history: list[str] = []

    def say(msg: str) -> None:
        history.append(msg)
        if progress is not None:
            progress(msg)

    ev = Evaluator(logs, jobs=jobs, imu=imu, gps=gps, skip_s=skip_s,
                   delay_max_s=delay_max_s if fit_delay else 0.0)
    with ev:
        # the start as the user gave it (this run also fixes the windows)
        before_ev = ev.evaluate(start)
        if before_ev.errors:
            raise InputError(f"tune: the filter failed on the starting parameters ({before_ev.errors[0]})")
        before = before_ev.stats
        src_idx = [SOURCES.index(s) for s in sources if before.used[SOURCES.index(s)] > 0]
        if not src_idx:
            raise InputError("tune: none of the selected aiding sources has updates in the logs")
        names = tuple(n for n in tunables
                      if TUNABLES[n].source is None or before.used[SOURCES.index(TUNABLES[n].source)] > 0)
        cur = fit_view(start, motion)
        default = FilterParams()
        for n in names:  # start values inside the bounds (0 -> the default)
            v = get_param(cur, n)
            cur = set_param(cur, n, float(np.clip(v if v > 0 else get_param(default, n),
                                                  TUNABLES[n].lo, TUNABLES[n].hi)))
        fit = _Fit(ev, cur, names, src_idx, max_evals, xtol, say)
        k_mag = SOURCES.index("mag")
        has_mag = k_mag in src_idx and cur.mag.use
        # the magnetometer's likelihood informs only its own sigma unless ``joint``
        separate_mag = has_mag and not joint and any(k != k_mag for k in src_idx)
        proc_src = [k for k in src_idx if k != k_mag] if separate_mag else src_idx
        nll_start = fit.nll(cur)
        say(f"start: NLL {nll_start:.1f}")
        grid = delay_grid(delay_max_s, delay_step_s)
        white = [n for n in _WHITE_IMU + _SCALES if n in names]

        # (1)-(3) into the right decade
        cur = fit.scales(cur)
        cur = fit.scan(cur, _WHITE_IMU, proc_src)
        cur = fit.scales(cur, iters=2)
        say(f"coarse start: NLL {fit.nll(cur):.1f}")
        profile: DelayProfile | None = None
        if fit_delay:  # (4)
            cur, profile = fit.delay(cur, grid, "delay profile 1", proc_src)
        white_proc = [n for n in white if n != "mag.heading_sigma"] if separate_mag else white
        walks = [n for n in _WALKS if n in names]

        def no_mag(p: FilterParams) -> FilterParams:
            # the magnetometer carries no information at a 30 rad sigma; it stays "used"
            # so that the initial alignment (heading from it) is the same as with it
            return replace(p, mag=replace(p.mag, heading_sigma=NO_MAG_SIGMA)) if separate_mag else p

        def with_mag(p: FilterParams, ref: FilterParams) -> FilterParams:
            return replace(p, mag=ref.mag) if separate_mag else p

        def process_fit(p: FilterParams, step: float, label: str) -> FilterParams:
            # (5) process noise and the other sources' scales, magnetometer off
            return with_mag(fit.simplex(no_mag(p), white_proc, proc_src, step, label), p)

        def mag_fit(p: FilterParams) -> FilterParams:
            # (6) magnetometer sigma from its own innovations
            if not separate_mag:
                return p
            p, _ = fit.line(p, "mag.heading_sigma", [k_mag], math.log(10.0))
            say(f"mag.heading_sigma: {p.mag.heading_sigma:.3g} rad")
            return p

        cur = process_fit(cur, math.log(2.0), "noise fit" + (" without magnetometer" if separate_mag else ""))
        cur = mag_fit(cur)
        # (8) bias walks (magnetometer off, as the process noise)
        for n in walks:
            q, moved = fit.line(no_mag(cur), n, proc_src, math.log(30.0), keep_if_flat=1.0)
            cur = with_mag(q, cur)
            say(f"{n}: {get_param(cur, n):.3g}" + ("" if moved else " (likelihood flat: kept)"))
        # (9) delay again at the fitted noise, (10) noise again when it moved
        if fit_delay and profile is not None:
            d0 = profile.best_s
            cur, profile = fit.delay(cur, grid, "delay profile 2", proc_src)
            if abs(profile.best_s - d0) > 0.005:
                cur = process_fit(cur, math.log(1.3), "noise fit at the new delay")
                cur = mag_fit(cur)
        if separate_mag:
            # (7) the other sources' scales with the magnetometer fused
            cur = fit.simplex(cur, [n for n in white_proc if n in _SCALES], proc_src,
                              math.log(1.2), "measurement scales with the magnetometer")
        nll_end = fit.nll(cur)
        # conditional curvature per tunable, of the objective that fitted it
        h = math.log(2.0)
        obj = {n: ([k_mag] if separate_mag and n == "mag.heading_sigma" else proc_src) for n in names}
        f_at = {tuple(o): e.nll(o) for o in map(tuple, obj.values())
                for e in [ev.evaluate(cur)]}
        log_sigma: dict[str, float] = {}
        plist, which = [], []
        for n in names:
            v = get_param(cur, n)
            plist += [set_param(cur, n, v * math.exp(h)), set_param(cur, n, v * math.exp(-h))]
            which.append(n)
        evs = ev.evaluate_many(plist) if plist else []
        for j, n in enumerate(which):
            o = tuple(obj[n])
            c = (evs[2 * j].nll(o) + evs[2 * j + 1].nll(o) - 2 * f_at[o]) / (h * h)
            log_sigma[n] = 1.0 / math.sqrt(c) if math.isfinite(c) and c > 1e-12 else math.inf
        # the result: tuned values, the start's gates and everything else
        out = start
        for n in names:
            out = set_param(out, n, float(f"{get_param(cur, n):.4g}"))
        if fit_delay:
            out = set_param(out, "gps.delay_s", round(cur.gps.delay_s, 4))
            out = set_param(out, "gps.delay_auto", False)
        if motion == "zero":
            out = replace(out, imu=replace(out.imu, accel_motion=0.0, gyro_motion=0.0))
        out = out.validate()
        after = ev.evaluate(out).stats
        n_evals = ev.n_evals
        metas = ev.meta
    names_logs = [str(m.get("path", f"log {i}")) for i, m in enumerate(metas)]
    return TuneResult(out, start, names, tuple(SOURCES[k] for k in src_idx), before, after,
                      nll_start, nll_end, log_sigma, profile, n_evals,
                      time.monotonic() - t_start, names_logs, motion, history)


def default_jobs() -> int:
    """Worker processes by default: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)
