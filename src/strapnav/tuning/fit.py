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

Uncertainty: after the fit, each tunable gets a 1-sigma of its logarithm from the NLL
curvature (finite differences at ``x exp(+-h)``): conditional for the IMU terms and
measurement scales; for the GPS error model (white scale, Gauss-Markov sigma h/v, tau)
the marginal one from their joint Hessian, because sigma and tau are confounded in
flights shorter than a few tau (only the wander sigma^2/tau is seen). A parameter whose
1-sigma is worse than a factor 3 is held at its start value, with the others refitted,
when the likelihood-ratio test agrees (the NLL held there is within ``LR_95`` = 1.92 of
the fit; chi2(k)/2 for k held together); it is reported as not determined by the logs.
Bias walks whose 1-D fit gains less than 1 in NLL keep their starting value. A
parameter whose likelihood is highest at one of the (wide, sanity) bounds of
:data:`TUNABLES` is bounded by the logs on one side only: it is set to the value
nearest its start whose NLL is within ``LR_95`` of the best, so no result sits on a
bound.

Refusal: the result must be at least as likely as the start. ``nll_start`` is the
objective (gates opened, the start's own IMU motion terms, its ``delay_s``) at the start
as given; ``nll_end`` at the parameters as written. When ``nll_end > nll_start`` the
result is refused (:attr:`TuneResult.refused`; ``strapnav tune`` then writes nothing and
exits with code 2).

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

from ..ekf.aiding import gps as gps_source
from ..ekf.aiding.mag import measured_lag
from ..ekf.innovation import InnovationLog
from ..ekf.state import K_GPS_POS, K_GPS_VEL, KIND_NAMES
from ..errors import InputError
from ..params import MAX_MAG_DELAY_S, FilterParams
from ..pipeline.profile import configured_mag_delay
from ..sensors import SensorLog
from . import magcal
from .delay import DelayProfile, delay_grid, profile_delay
from .magcal import SoftIronFit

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


#: Bounds are sanity limits, far outside anything a working sensor gives, so that a fit
#: on real logs never stops on one (a parameter the logs cannot pin is kept at its start
#: value instead, see :func:`tune`); the magnetometer sigma is capped near pi (a heading
#: error cannot exceed it) and the GPS correlation time near 12 days.
TUNABLES: dict[str, Tunable] = {t.name: t for t in (
    Tunable("imu.accel_noise", 1e-5, 100.0, "m/s^2/sqrt(Hz)"),
    Tunable("imu.gyro_noise", 1e-7, 10.0, "rad/s/sqrt(Hz)"),
    Tunable("imu.accel_bias_walk", 1e-9, 10.0, "m/s^3/sqrt(Hz)"),
    Tunable("imu.gyro_bias_walk", 1e-11, 1.0, "rad/s^2/sqrt(Hz)"),
    Tunable("gps.pos_scale", 1e-3, 100.0, "", "gps_pos"),
    Tunable("gps.vel_scale", 1e-3, 100.0, "", "gps_vel"),
    Tunable("gps.bias_sigma_h", 1e-3, 1e3, "m", "gps_pos"),
    Tunable("gps.bias_sigma_v", 1e-3, 1e3, "m", "gps_pos"),
    Tunable("gps.bias_tau_s", 0.2, 1e6, "s", "gps_pos"),
    Tunable("mag.heading_sigma", 1e-4, 3.0, "rad", "mag"),
    Tunable("baro.sigma", 1e-3, 100.0, "m", "baro"),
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


def _load(src: LogSource, imu: int | None, gps: int | None, mag: int | None = None) -> SensorLog:
    if isinstance(src, SensorLog):
        return _light(src)
    from ..io import open_log

    return _light(open_log(src, imu=imu, gps=gps, quiet=True, mag=mag))


_WORKER_LOGS: list[SensorLog] = []
#: an input error met while a worker read the logs, raised again by its first task: an
#: exception in the pool's initializer would only surface as BrokenProcessPool (a
#: traceback) and lose the one-line message
_WORKER_ERROR: InputError | None = None


def _warm_up() -> None:
    """Run the compiled filter once on a short simulated flight (every aiding path)."""
    from ..pipeline import replay
    from ..sim import simulate

    replay(simulate("multirotor", seed=0, duration_s=8.0, imu_rate_hz=50.0).log, FilterParams(), rate_hz=1.0)


def _init_worker(sources: list[LogSource], imu: int | None, gps: int | None, mag: int | None = None) -> None:
    global _WORKER_LOGS, _WORKER_ERROR
    try:
        _WORKER_LOGS = [_load(s, imu, gps, mag) for s in sources]
    except InputError as exc:
        _WORKER_ERROR = exc


@dataclass
class RunResult:
    """One filter run's contribution: stats over the window, the window, failure text."""

    stats: SourceStats
    window: tuple[int, int]
    error: str = ""
    #: (the log's magnetometer lag [s], its 1-sigma): the lag this run compensated plus
    #: what its 3-axis innovations still show (:func:`strapnav.ekf.aiding.mag.measured_lag`);
    #: None when they cannot tell
    mag_lag: tuple[float, float] | None = None
    #: median GPS-velocity 1-sigma [m/s] the run used (reported or default, floored and
    #: scaled: :func:`strapnav.ekf.aiding.gps.sigmas`) over the window's usable fixes
    vel_sigma: float = math.nan


#: the smallest GPS-velocity 1-sigma a tuned set should give [m/s]. Receivers claim
#: 0.05 m/s at best (u-blox NEO-M8 data sheet: velocity accuracy 0.05 m/s, 50 % at
#: 30 m/s); a fit far below that has not measured the receiver's noise: the velocity
#: innovations are explained by the filter's own uncertainty (a flat likelihood), or the
#: receiver's velocity is smoothed (time-correlated), which the model does not hold
GPS_VEL_SIGMA_FLOOR = 0.02


def _median_vel_sigma(log: SensorLog, p: FilterParams, window: tuple[int, int]) -> float:
    gps = log.gps
    if gps is None or len(gps) == 0:
        return math.nan
    sel = gps.good(p.gps.min_fix) & (gps.t_us >= window[0]) & (gps.t_us <= window[1])
    if not sel.any():
        return math.nan
    return float(np.median(gps_source.sigmas(gps, p)[2][sel]))


def run_one(log: SensorLog, params: FilterParams, window: tuple[int, int] | None,
            skip_s: float, delay_max_s: float, rate_hz: float = 1.0) -> RunResult:
    """Replay ``log`` with ``params`` and sum its innovation statistics in ``window``
    (``None``: derive it from this run, see the module docstring)."""
    from ..errors import NoUsableData
    from ..pipeline import replay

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
    left = measured_lag(sol.innovations, log.imu) if p.mag.use else None
    lag = None if left is None else (configured_mag_delay(p, log.meta.get("mag_lag_s")) + left[0], left[1])
    return RunResult(st, window, mag_lag=lag, vel_sigma=_median_vel_sigma(log, p, window))


def _soft_iron_task(i: int, params: FilterParams) -> SoftIronFit:
    if _WORKER_ERROR is not None:
        raise InputError(str(_WORKER_ERROR))
    return magcal.fit_soft_iron(_WORKER_LOGS[i], params)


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
    mag_lags: list[tuple[float, float] | None] = field(default_factory=list)
    #: per log, :attr:`RunResult.vel_sigma`
    vel_sigmas: list[float] = field(default_factory=list)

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
                 gps: int | None = None, skip_s: float = 5.0, delay_max_s: float = 0.4,
                 mag: int | None = None) -> None:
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
                                             initargs=(list(logs), imu, gps, mag))
            self.meta = [{"path": str(s)} if not isinstance(s, SensorLog) else dict(s.meta) for s in logs]
        else:
            self._logs = [_load(s, imu, gps, mag) for s in logs]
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
            out.append(Evaluation(total, [r.stats for r in per], [r.error for r in per if r.error],
                                  [r.mag_lag for r in per], [r.vel_sigma for r in per]))
        return out

    def evaluate(self, params: FilterParams) -> Evaluation:
        return self.evaluate_many([params])[0]

    def soft_iron(self, params: FilterParams) -> list[SoftIronFit]:
        """Per log, the magnetometer's horizontal soft iron fitted with ``params``
        (:func:`strapnav.tuning.magcal.fit_soft_iron`)."""
        if self._pool is None:
            return [magcal.fit_soft_iron(lg, params) for lg in self._logs]
        futs = [self._pool.submit(_soft_iron_task, i, params) for i in range(self.n_logs)]
        return [f.result() for f in futs]


# ------------------------------------------------------------------- the fit
@dataclass
class TuneResult:
    """Everything :func:`tune` found; ``params`` is ready for ``replay --params``.

    ``refused``: the fitted set was less likely than the start (``nll_end`` >
    ``nll_start``); ``params`` is then the start and ``rejected`` the fitted set."""

    params: FilterParams
    start: FilterParams
    tunables: tuple[str, ...]
    sources: tuple[str, ...]
    before: SourceStats  # start params as given (their own gates), fit window
    after: SourceStats  # tuned params (the start's gates), fit window
    nll_start: float  # objective (open gates) at the start as given
    nll_end: float  # objective (open gates) at the fitted set as written
    log_sigma: dict[str, float]  # 1-sigma of ln(value) (marginal within the GPS error model)
    delay: DelayProfile | None
    n_evals: int
    elapsed_s: float
    logs: list[str]
    motion: str
    history: list[str] = field(default_factory=list)
    #: parameters the logs do not determine, kept at their start value (name -> why)
    held: dict[str, str] = field(default_factory=dict)
    #: fitted parameters that ended within a factor 1.05 of a bound of :data:`TUNABLES`
    at_bound: tuple[str, ...] = ()
    refused: bool = False
    rejected: FilterParams | None = None
    #: parameters whose likelihood was highest at a bound (name -> that bound): set to the
    #: value nearest their start within ``LR_95`` of the best (the logs bound them on one side)
    one_sided: dict[str, float] = field(default_factory=dict)
    #: parameters with a flat curvature that the likelihood ratio still determines (name ->
    #: the NLL cost of holding them at their start value)
    lr_cost: dict[str, float] = field(default_factory=dict)
    #: of those, the ones whose cost is that of a group held together (name -> the others
    #: held with it): the cost is the group's, not the parameter's alone
    lr_with: dict[str, tuple[str, ...]] = field(default_factory=dict)
    #: of those, the ones moved from the plateau to the value nearest their start within
    #: ``LR_95`` of the best (name -> the plateau value the fit had reached)
    nearest: dict[str, float] = field(default_factory=dict)
    #: the magnetometer lag measured with the fitted set ([s], 1-sigma), written as
    #: ``mag.delay_s``; None when the logs did not determine it
    mag_lag: tuple[float, float] | None = None
    #: per log, the median GPS-velocity 1-sigma [m/s] at ``params`` (:attr:`RunResult.vel_sigma`)
    gps_vel_sigma: tuple[float, ...] = ()
    #: the horizontal soft iron fitted with the fitted set, pooled over the logs
    #: (:func:`strapnav.tuning.magcal.pooled`; written when ``determined``); None when not fitted
    soft_iron: SoftIronFit | None = None

    def determined(self, name: str) -> bool:
        """True when the logs pin the parameter to better than a factor ~3 (1-sigma)."""
        if name in self.held:
            return False
        s = self.log_sigma.get(name, math.inf)
        return math.isfinite(s) and s < math.log(3.0)

    def _start_cost(self, name: str) -> str:
        """What holding ``name`` at its start value cost, and with which others."""
        cost = f"delta NLL {self.lr_cost[name]:.1f}"
        others = self.lr_with.get(name, ())
        if others:
            return f"held at their start together with {', '.join(others)}, the fit is worse by {cost}"
        return f"the start is worse by {cost}"

    def lines(self) -> list[str]:
        fitted = self.rejected if self.refused and self.rejected is not None else self.params
        out = [f"tuned on {len(self.logs)} log(s): {', '.join(Path(x).name for x in self.logs)}",
               f"objective (innovation NLL, open gates): start {self.nll_start:.1f} -> fitted {self.nll_end:.1f} "
               f"({self.n_evals} evaluations, {self.elapsed_s:.1f} s)"]
        if self.refused:
            out.append("REFUSED: the fitted parameters are less likely than the start; "
                       "the start parameters stand (nothing is written)")
        out.append("parameters:")
        for name in self.tunables:
            a, b = get_param(self.start, name), get_param(fitted, name)
            s = self.log_sigma.get(name, math.inf)
            t = TUNABLES[name]
            if name in self.held:
                unc = f"not determined by these logs: {self.held[name]}"
            elif name in self.at_bound:
                unc = f"ON ITS BOUND {t.lo:g}..{t.hi:g}"
            elif name in self.one_sided:
                side = "at most" if self.one_sided[name] == t.lo else "at least"
                unc = (f"the logs say only {side} this: likelihood highest at the bound "
                       f"{self.one_sided[name]:g}, value nearest the start within delta NLL {LR_95}")
            elif self.determined(name):
                unc = f"1-sigma factor {math.exp(s):.2f}"
            elif name in self.nearest:
                unc = (f"flat likelihood ({self._start_cost(name)}): "
                       f"the value nearest the start within delta NLL {LR_95}")
            elif name in self.lr_cost:
                unc = f"curvature flat, but {self._start_cost(name)}"
            else:
                unc = "weakly determined"
            out.append(f"  {name:22s} {a:11.4g} -> {b:11.4g} {t.unit:16s} ({unc})")
        if self.delay is not None:
            out.append(f"  {'gps.delay_s':22s} {self.start.gps.delay_s:11.4g} -> {fitted.gps.delay_s:11.4g} s")
        if self.mag_lag is not None:
            was = "auto" if self.start.mag.delay_auto else f"{self.start.mag.delay_s:.4g}"
            out.append(f"  {'mag.delay_s':22s} {was:>11s} -> {fitted.mag.delay_s:11.4g} s"
                       f"{'':16s}  (measured {1e3 * self.mag_lag[0]:.1f} ms, 1-sigma "
                       f"{1e3 * self.mag_lag[1]:.1f} ms: the 3-axis innovations against the body rate)")
        si = self.soft_iron
        if si is not None:
            if si.significant:
                # the name is one character longer than the column: the start value one shorter
                out.append(f"  {'mag.soft_iron_half_diff':23s} {self.start.mag.soft_iron_half_diff:10.4g} -> "
                           f"{fitted.mag.soft_iron_half_diff:11.4g} {'':16s} (1-sigma {si.sd_half_diff:.4f}: "
                           "the compass against the smoothed attitude)")
                out.append(f"  {'mag.soft_iron_xy':22s} {self.start.mag.soft_iron_xy:11.4g} -> "
                           f"{fitted.mag.soft_iron_xy:11.4g} {'':16s} (1-sigma {si.sd_xy:.4f})")
            else:
                out.append(f"  mag.soft_iron_*: {si.action} ({si.message.removeprefix('soft iron: ')})")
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
        for k, name in enumerate(SOURCES):
            rej_b = int(self.before.used[k] - self.before.accepted[k])
            rej_a = int(self.after.used[k] - self.after.accepted[k])
            if self.after.used[k] and rej_a > rej_b and rej_a > 0.05 * self.after.used[k]:
                out.append(f"warning: the gates reject {100 * rej_a / self.after.used[k]:.0f} % of the {name} "
                           f"updates with these parameters ({rej_b} before): the innovations have heavier "
                           "tails than a Gaussian of this width")
        low = [v for v in self.gps_vel_sigma if math.isfinite(v) and v < GPS_VEL_SIGMA_FLOOR]
        if "gps.vel_scale" in self.tunables and low and not self.refused:
            out.append(f"warning: with gps.vel_scale {get_param(fitted, 'gps.vel_scale'):.4g} the GPS velocity "
                       f"1-sigma is {1e3 * min(low):.1f} mm/s (median of a log's fixes), below any receiver's "
                       f"noise (u-blox claims 50 mm/s): the likelihood cannot tell it from the filter's own "
                       f"velocity uncertainty, or the receiver smooths its velocity; replay then follows the GPS "
                       f"velocity too closely (attitude and yaw too), so consider keeping the start's "
                       f"{get_param(self.start, 'gps.vel_scale'):g} (tune --fit without gps.vel_scale)")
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
#: the GPS position error model: white part (scale on the reported accuracy) and the
#: first-order Gauss-Markov part (sigma, correlation time); fitted together, with a
#: joint curvature (sigma and tau are confounded in flights much shorter than tau: only
#: sigma^2 / tau is seen). Order: which to hold first when the logs do not determine all.
_GPS_MODEL = ("gps.bias_tau_s", "gps.bias_sigma_v", "gps.bias_sigma_h", "gps.pos_scale")
#: 1-sigma of ln(value) above which a parameter counts as not determined (a factor 3)
_UNDETERMINED = math.log(3.0)
#: a fitted value within this of a bound (in ln) counts as on the bound
_AT_BOUND = math.log(1.05)
#: evaluations allowed for the refit of a likelihood-ratio test: a shorter refit can only
#: overstate the cost of holding a parameter, so it errs towards keeping the fitted value
_LR_REFIT_EVALS = 40
#: likelihood-ratio half-width of a 95 % interval for one parameter (chi2(1) 0.95 / 2)
LR_95 = 1.92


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
                label: str, cap: int | None = None) -> FilterParams:
        """Nelder-Mead in log-parameters (scipy, bounded) from ``p``; at most ``cap``
        evaluations (and never more than the budget left)."""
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
                                "adaptive": d > 3,
                                "maxfev": self.budget if cap is None else min(cap, self.budget)})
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

    def hessian(self, p: FilterParams, names: Sequence[str], src: Sequence[int],
                h: float) -> np.ndarray:
        """Central finite-difference Hessian of the NLL in log-parameters at ``p`` (step
        ``h``; 1 + d (d + 3) / 2 evaluations in one batch). Bounds do not apply here."""
        d = len(names)

        def scaled(q: FilterParams, n: str, f: float) -> FilterParams:
            return set_param(q, n, get_param(q, n) * math.exp(f))

        pts = [p]
        for n in names:
            pts += [scaled(p, n, h), scaled(p, n, -h)]
        pairs = [(i, j) for i in range(d) for j in range(i + 1, d)]
        pts += [scaled(scaled(p, names[i], h), names[j], h) for i, j in pairs]
        v = self.nll_many(pts, src)
        f0 = v[0]
        H = np.zeros((d, d))
        for i in range(d):
            H[i, i] = (v[1 + 2 * i] + v[2 + 2 * i] - 2.0 * f0) / (h * h)
        for k, (i, j) in enumerate(pairs):
            H[i, j] = H[j, i] = (v[1 + 2 * d + k] - v[1 + 2 * i] - v[1 + 2 * j] + f0) / (h * h)
        return H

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
    fit_soft_iron: bool = True,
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
    mag: int | None = None,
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
    scales with the magnetometer fused. With a Gauss-Markov term among the tunables,
    (5b) after (5): coarse scans of tau and sigma_h, then a simplex over the GPS error
    model (white scale, sigma h/v, tau) and (5) again with a small step. Then (11) the
    determination tests and (12) the one-sided ones (module docstring), (13) the
    magnetometer lag from the 3-axis innovations of runs with the fitted set
    (:func:`strapnav.ekf.aiding.mag.measured_lag`, written as ``mag.delay_s``), (14) with
    ``fit_soft_iron``, the magnetometer's horizontal soft iron against the smoothed
    attitude of runs with the fitted set, pooled over the logs
    (:mod:`strapnav.tuning.magcal`, written as ``mag.soft_iron_*`` when determined), and
    the refusal check.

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
                   delay_max_s=delay_max_s if fit_delay else 0.0, mag=mag)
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
        # the objective at the start as given (its own motion terms, gates opened): what
        # the written result must beat
        nll_start = fit.nll(fit_view(start, "hold"))
        start_view = cur
        say(f"start: NLL {nll_start:.1f} (fit view, motion terms {motion}: {fit.nll(cur):.1f})")
        grid = delay_grid(delay_max_s, delay_step_s)
        white = [n for n in _WHITE_IMU + _SCALES if n in names]
        gps_model = [n for n in _GPS_MODEL if n in names]
        held: dict[str, str] = {}

        def hold(n: str, why: str) -> None:
            nonlocal cur
            held[n] = why
            cur = set_param(cur, n, get_param(start_view, n))
            fit.names = tuple(m for m in fit.names if m != n)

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

        def gps_fit(p: FilterParams, step: float, label: str, scan: bool) -> FilterParams:
            # (5b) the GPS position error model: white scale, Gauss-Markov sigma and tau
            q = no_mag(p)
            if scan:
                q = fit.scan(q, [n for n in ("gps.bias_tau_s", "gps.bias_sigma_h") if n in gps_model], proc_src)
            return with_mag(fit.simplex(q, gps_model, proc_src, step, label), p)

        def mag_fit(p: FilterParams) -> FilterParams:
            # (6) magnetometer sigma from its own innovations
            if not separate_mag:
                return p
            p, _ = fit.line(p, "mag.heading_sigma", [k_mag], math.log(10.0))
            say(f"mag.heading_sigma: {p.mag.heading_sigma:.3g} rad")
            return p

        label_pf = "noise fit" + (" without magnetometer" if separate_mag else "")
        cur = process_fit(cur, math.log(2.0), label_pf)
        gm_terms = [n for n in gps_model if n != "gps.pos_scale"]
        if gm_terms:
            cur = gps_fit(cur, math.log(2.0), "GPS error model", scan=True)
            cur = process_fit(cur, math.log(1.3), label_pf + " at the GPS error model")
        cur = mag_fit(cur)
        # (8) bias walks (magnetometer off, as the process noise)
        for n in walks:
            q, moved = fit.line(no_mag(cur), n, proc_src, math.log(30.0), keep_if_flat=1.0)
            cur = with_mag(q, cur)
            if not moved:
                hold(n, "likelihood flat, kept at its start value")
            say(f"{n}: {get_param(cur, n):.3g}" + ("" if moved else " (likelihood flat: kept)"))
        # (9) delay again at the fitted noise, (10) noise again when it moved
        if fit_delay and profile is not None:
            d0 = profile.best_s
            cur, profile = fit.delay(cur, grid, "delay profile 2", proc_src)
            if abs(profile.best_s - d0) > 0.005:
                cur = process_fit(cur, math.log(1.3), "noise fit at the new delay")
                if gm_terms:
                    cur = gps_fit(cur, math.log(1.3), "GPS error model at the new delay", scan=False)
                cur = mag_fit(cur)
        if separate_mag:
            # (7) the other sources' scales with the magnetometer fused
            cur = fit.simplex(cur, [n for n in white_proc if n in _SCALES and n in fit.names], proc_src,
                              math.log(1.2), "measurement scales with the magnetometer")
        # (11) what the logs determine. A parameter whose 1-sigma (from the curvature)
        # exceeds a factor 3 is a candidate; it is held at its start value when the
        # likelihood-ratio test agrees: held there, with the others refitted, the NLL is
        # within LR_95 (chi2 95 %) of the fit. The GPS error model uses the marginal 1-sigma
        # of its joint curvature (sigma and tau are confounded in flights much shorter than
        # tau: only sigma^2/tau is seen), one candidate at a time, tau first.
        h = math.log(2.0)
        log_sigma: dict[str, float] = {}
        lr_cost: dict[str, float] = {}
        lr_with: dict[str, tuple[str, ...]] = {}
        free = list(gps_model)
        tested: set[str] = set()
        while free:
            H = fit.hessian(cur, free, proc_src, h)
            marg = marginal_log_sigma(H)
            log_sigma.update(zip(free, marg.tolist(), strict=True))
            bad = [n for n, m in zip(free, marg, strict=True) if not m < _UNDETERMINED and n not in tested]
            if not bad:
                break
            n = next(m for m in _GPS_MODEL if m in bad)
            tested.add(n)
            f_fit = fit.nll(cur, proc_src)
            trial = set_param(cur, n, get_param(start_view, n))
            others = [m for m in free if m != n]
            if others:
                fit.names = tuple(m for m in fit.names if m != n)
                trial = with_mag(fit.simplex(no_mag(trial), others, proc_src, math.log(1.5),
                                             f"GPS error model with {n} held", cap=_LR_REFIT_EVALS), trial)
                fit.names = fit.names + (n,)
            cost = fit.nll(trial, proc_src) - f_fit
            if cost <= LR_95:
                cur = trial
                hold(n, "kept at its start value (flat likelihood, or confounded with the other GPS terms)")
                free.remove(n)
                say(f"{n}: not determined by these logs (held at its start, delta NLL {cost:.2f}): held")
            else:
                lr_cost[n] = cost
                say(f"{n}: curvature flat, but holding it at its start costs delta NLL {cost:.1f}: kept")
        # the others by their conditional curvature, of the objective that fitted them
        obj = {n: ([k_mag] if separate_mag and n == "mag.heading_sigma" else proc_src) for n in names}
        rest = [n for n in names if n not in gps_model and n not in held]
        plist: list[FilterParams] = [cur]
        for n in rest:
            v = get_param(cur, n)
            plist += [set_param(cur, n, v * math.exp(h)), set_param(cur, n, v * math.exp(-h))]
        evs = ev.evaluate_many(plist)
        flat = []
        for j, n in enumerate(rest):
            o = obj[n]
            c = (evs[1 + 2 * j].nll(o) + evs[2 + 2 * j].nll(o) - 2 * evs[0].nll(o)) / (h * h)
            log_sigma[n] = 1.0 / math.sqrt(c) if math.isfinite(c) and c > 1e-12 else math.inf
            if not log_sigma[n] < _UNDETERMINED:
                flat.append(n)
        # a flat bias walk: its 1-D fit from the start value was the likelihood-ratio test
        # (the other stages do not move it); its cost, conditional, is one evaluation
        flat_walks = [n for n in flat if n in walks]
        flat = [n for n in flat if n not in walks]
        if flat_walks:
            f_cur = fit.nll(cur)
            costs = fit.nll_many([set_param(cur, n, get_param(start_view, n)) for n in flat_walks])
            for n, c in zip(flat_walks, costs, strict=True):
                if c - f_cur <= LR_95:
                    hold(n, "kept at its start value")
                    say(f"{n}: not determined by these logs (delta NLL {c - f_cur:.2f} at the start): held")
                else:
                    lr_cost[n] = c - f_cur
        if flat:  # held together at their start, the rest of the white noise refitted
            trial = cur
            for n in flat:
                trial = set_param(trial, n, get_param(start_view, n))
            refit = [n for n in white_proc if n in fit.names and n not in flat]
            saved = fit.names
            fit.names = tuple(m for m in fit.names if m not in flat)
            if refit:
                trial = with_mag(fit.simplex(no_mag(trial), refit, proc_src, math.log(1.3),
                                             "noise fit with the flat ones held", cap=_LR_REFIT_EVALS), trial)
            fit.names = saved
            cost = fit.nll(trial) - fit.nll(cur)
            limit = float(chi2.ppf(0.95, len(flat))) / 2.0
            if cost <= limit:
                cur = trial
                for n in flat:
                    hold(n, "kept at its start value")
                say(f"{', '.join(flat)}: not determined by these logs (held at the start: delta NLL "
                    f"{cost:.2f} <= {limit:.2f}): held")
            else:
                for n in flat:
                    lr_cost[n] = cost
                    lr_with[n] = tuple(m for m in flat if m != n)
                say(f"{', '.join(flat)}: curvature flat, but holding them costs delta NLL {cost:.1f}: kept")
        # (12) a parameter whose likelihood is highest at a bound is bounded by the logs on
        # one side only (e.g. no white GPS noise is seen: its ML value is 0); one on a flat
        # plateau that the likelihood ratio still separates from its start (e.g. a gyro
        # noise anywhere below 1e-4 fits, 0.003 does not) has no best value either. Both go
        # to the value nearest their start that the logs still accept (NLL within LR_95 of
        # the best, the others held)
        one_sided: dict[str, float] = {}
        nearest: dict[str, float] = {}
        for n in [m for m in names if m not in held]:
            t, v = TUNABLES[n], get_param(cur, n)
            edge = t.lo if math.log(v / t.lo) < _AT_BOUND else t.hi if math.log(t.hi / v) < _AT_BOUND else None
            if edge is None and n not in lr_cost:
                continue
            q = cur
            ta, ts = math.log(get_param(cur, n)), math.log(get_param(start_view, n))
            if abs(ts - ta) < _AT_BOUND:
                continue
            f_best = fit.nll(q, obj[n])
            grid_t = np.linspace(ta, ts, 13)[1:]
            vals = fit.nll_many([set_param(q, n, math.exp(x)) for x in grid_t], obj[n])
            ok_t, bad_t = ta, float(grid_t[0])
            for x, fv in zip(grid_t, vals, strict=True):
                if fv - f_best <= LR_95:
                    ok_t = float(x)
                else:
                    bad_t = float(x)
                    break
            else:
                bad_t = ok_t
            for _ in range(4):  # bisection between the last accepted and the first refused
                mid = 0.5 * (ok_t + bad_t)
                if fit.nll(set_param(q, n, math.exp(mid)), obj[n]) - f_best <= LR_95:
                    ok_t = mid
                else:
                    bad_t = mid
            cur = set_param(cur, n, math.exp(ok_t))
            if edge is not None:
                one_sided[n] = edge
                where = f"likelihood highest at its bound {edge:g}"
            else:
                nearest[n] = v
                where = f"likelihood flat around {v:.4g}"
            say(f"{n}: {where}; set to {math.exp(ok_t):.4g}, the value nearest its start within "
                f"delta NLL {LR_95}")
        # the result: tuned values, the start's gates and everything else
        out = start
        for n in names:
            out = set_param(out, n, float(f"{get_param(cur, n):.4g}"))
        if fit_delay:
            out = set_param(out, "gps.delay_s", round(cur.gps.delay_s, 4))
            out = set_param(out, "gps.delay_auto", False)
        if motion == "zero":
            out = replace(out, imu=replace(out.imu, accel_motion=0.0, gyro_motion=0.0))
        # (13) the magnetometer's lag, measured from the 3-axis innovations of a run with
        # the fitted set (not a likelihood fit: the objective leaves 3-axis fusion out).
        # The filter absorbs part of a lag it does not compensate, so a run compensating
        # the measured one is measured again (at most MAG_LAG_ROUNDS runs)
        mag_lag: tuple[float, float] | None = None
        if has_mag and out.mag.fusion_3d:
            trial = out
            for _ in range(MAG_LAG_ROUNDS):
                got = pooled_lag(ev.evaluate(trial).mag_lags)
                if got is None:
                    break
                mag_lag = got
                d = round(min(max(got[0], 0.0), MAX_MAG_DELAY_S), 4)
                moved = trial.mag.delay_auto or abs(d - trial.mag.delay_s) > max(2.0 * got[1], 1e-3)
                trial = replace(trial, mag=replace(trial.mag, delay_s=d, delay_auto=False))
                if not moved:
                    break
            if mag_lag is None:
                say("mag.delay_s: the 3-axis innovations do not determine the magnetometer lag "
                    "(too few, or too little rotation): kept")
            else:
                out = trial
                say(f"mag.delay_s: the 3-axis innovations against the body rate give a lag of "
                    f"{1e3 * mag_lag[0]:.1f} ms (1-sigma {1e3 * mag_lag[1]:.1f} ms)"
                    + ("" if out.mag.delay_s == round(mag_lag[0], 4) else f"; set to {1e3 * out.mag.delay_s:.0f} ms"))
        # (14) the magnetometer's horizontal soft iron, fitted against the attitude of
        # smoothed runs with the fitted set (strapnav.tuning.magcal; not a likelihood fit
        # either), pooled over the logs; written only when they determine it
        soft_iron = None
        if has_mag and fit_soft_iron:
            per_log = ev.soft_iron(out)
            soft_iron = magcal.pooled(per_log)
            for name_i, f in zip(ev.meta, per_log, strict=True):
                say(f"{Path(str(name_i.get('path', 'log'))).name}: {f.message}")
            out = soft_iron.apply(out)
            say(("mag.soft_iron_*: " + soft_iron.message.removeprefix("soft iron: ")) if len(per_log) > 1
                else f"mag.soft_iron_*: {soft_iron.action}")
        out = out.validate()
        nll_end = fit.nll(fit_view(out, "hold"))
        at_bound = tuple(n for n in names if n not in held and (
            math.log(get_param(out, n) / TUNABLES[n].lo) < _AT_BOUND
            or math.log(TUNABLES[n].hi / get_param(out, n)) < _AT_BOUND))
        refused = not (nll_end <= nll_start) and math.isfinite(nll_start)
        if refused:
            say(f"refused: the fitted set is less likely than the start (NLL {nll_start:.1f} -> {nll_end:.1f})")
        rejected = out if refused else None
        if refused:
            out = start
        ev_after = ev.evaluate(out)
        after = ev_after.stats
        vel_sigma = tuple(ev_after.vel_sigmas)
        n_evals = ev.n_evals
        metas = ev.meta
    names_logs = [str(m.get("path", f"log {i}")) for i, m in enumerate(metas)]
    return TuneResult(out, start, names, tuple(SOURCES[k] for k in src_idx), before, after,
                      nll_start, nll_end, log_sigma, profile, n_evals,
                      time.monotonic() - t_start, names_logs, motion, history,
                      held=held, at_bound=at_bound, refused=refused, rejected=rejected,
                      one_sided=one_sided, lr_cost=lr_cost, lr_with=lr_with, nearest=nearest,
                      mag_lag=mag_lag, gps_vel_sigma=vel_sigma, soft_iron=soft_iron)


#: at most this many runs measure the magnetometer lag in ``tune`` (stage 13)
MAG_LAG_ROUNDS = 3


def pooled_lag(lags: Sequence[tuple[float, float] | None]) -> tuple[float, float] | None:
    """The inverse-variance mean (and its 1-sigma) of the logs' magnetometer lags that
    were determined; None when none was."""
    got = [(v, s) for v, s in (g for g in lags if g is not None) if s > 0.0]
    if not got:
        return None
    w = np.array([1.0 / (s * s) for _, s in got])
    v = np.array([v for v, _ in got])
    return float(w @ v / w.sum()), float(1.0 / math.sqrt(w.sum()))


def marginal_log_sigma(H: np.ndarray) -> np.ndarray:
    """1-sigma of each log-parameter from a Hessian ``H`` of the NLL with the others
    free (sqrt of the diagonal of H^-1). A direction of zero or negative curvature (a
    flat or confounded combination) makes every parameter in it infinitely uncertain."""
    H = 0.5 * (np.asarray(H, float) + np.asarray(H, float).T)
    d = H.shape[0]
    if not np.all(np.isfinite(H)):
        return np.full(d, np.inf)
    lam, V = np.linalg.eigh(H)
    tiny = 1e-9 * max(float(np.max(np.abs(lam))), 1e-300)
    var = np.zeros(d)
    for k in range(d):
        w = V[:, k] ** 2
        if lam[k] > tiny:
            var += w / lam[k]
        else:
            var = np.where(w > 1e-6, np.inf, var)
    return np.sqrt(var)


def default_jobs() -> int:
    """Worker processes by default: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def estimate_gps_delay(
    log: LogSource,
    params: FilterParams | None = None,
    *,
    sources: Sequence[str] = DEFAULT_SOURCES,
    delay_max_s: float = 0.4,
    delay_step_s: float = 0.02,
    jobs: int = 1,
    skip_s: float = 5.0,
    imu: int | None = None,
    gps: int | None = None,
) -> DelayProfile:
    """The GPS delay one log says it has, with every other parameter as in ``params``:
    the profile of the innovation likelihood of ``sources`` over 0..``delay_max_s``
    (:func:`strapnav.tuning.delay.profile_delay`), as ``tune`` runs it for the delay
    but with nothing else fitted and the IMU motion terms held (``fit_view`` with
    ``motion="hold"``), so the delay is the one for these parameters. A flat profile
    (``sigma_s`` infinite) or a minimum at an end of the grid (``at_edge``) means the
    log does not determine it (no accelerations to time the fixes by)."""
    p = (params or FilterParams()).validate()
    src = [SOURCES.index(s) for s in sources]
    base = fit_view(p, motion="hold")
    with Evaluator([log], jobs=jobs, imu=imu, gps=gps, skip_s=skip_s, delay_max_s=delay_max_s) as ev:
        return profile_delay(
            lambda ds: [e.nll(src) for e in ev.evaluate_many([set_param(base, "gps.delay_s", float(d))
                                                              for d in ds])],
            delay_grid(delay_max_s, delay_step_s))


@dataclass(frozen=True)
class DelayChoice:
    """What :func:`choose_gps_delay` decided for one log."""

    delay_s: float  #: the delay to run with [s]
    configured_s: float  #: the one the run would use otherwise [s]
    from_autopilot: bool  #: that one is the autopilot's (else the parameters')
    profile: DelayProfile
    fitted: bool  #: ``delay_s`` is the fit's (else the configured one was kept)
    delta_nll: float  #: NLL at the configured delay minus the best (nan: undetermined)
    message: str  #: one line for the user

    @property
    def source(self) -> str:
        """Whose the configured delay is, for the user."""
        return _whose_delay(self.from_autopilot)


def _whose_delay(from_autopilot: bool) -> str:
    return "the autopilot's" if from_autopilot else "the parameters'"


def choose_gps_delay(log: SensorLog, params: FilterParams | None = None, jobs: int = 1) -> DelayChoice:
    """The GPS delay to replay ``log`` with (``replay --gps-delay auto``): the fit of
    :func:`estimate_gps_delay` when the log determines it (finite curvature, minimum
    inside the 0-400 ms search) and the configured delay -- the autopilot's when the log
    records it and ``gps.delay_auto``, else ``gps.delay_s`` -- lies outside the fit's
    95 % likelihood interval (delta NLL over :data:`LR_95`); else the configured one."""
    from ..pipeline.profile import configured_gps_delay

    p = (params or FilterParams()).validate()
    configured, auto = configured_gps_delay(p, log.meta.get("autopilot_gps_delay_s"))
    src = _whose_delay(auto)
    kept = f"kept {src} {1e3 * configured:.0f} ms"
    try:
        prof = estimate_gps_delay(log, p, jobs=jobs)
    except RuntimeError:  # every run of the profile failed; the replay itself will say why
        empty = DelayProfile(np.zeros(0), np.zeros(0), configured, math.nan, math.inf, False, 0)
        return DelayChoice(configured, configured, auto, empty, False, math.nan,
                           f"GPS delay: no filter run of the fit succeeded; {kept}")
    if not prof.determined:
        why = (f"best at {1e3 * prof.best_s:.0f} ms, an end of the {1e3 * prof.delays_s[0]:.0f}-"
               f"{1e3 * prof.delays_s[-1]:.0f} ms search" if prof.at_edge else "flat likelihood")
        return DelayChoice(configured, configured, auto, prof, False, math.nan,
                           f"GPS delay: this log does not determine it ({why}); {kept}")
    f = np.where(np.isfinite(prof.nll), prof.nll, np.nanmax(prof.nll))
    worse = float(np.interp(configured, prof.delays_s, f) - prof.best_nll)
    found = (f"GPS delay from this log: {1e3 * prof.best_s:.1f} ms (1-sigma {1e3 * prof.sigma_s:.1f} ms, "
             f"{prof.n_evals} filter runs)")
    if worse <= LR_95:  # inside the 95 % likelihood interval: no reason to move
        return DelayChoice(configured, configured, auto, prof, False, worse,
                           f"{found}; {kept}, within its 95 % interval (delta NLL {worse:.1f})")
    return DelayChoice(float(prof.best_s), configured, auto, prof, True, worse,
                       f"{found}; {src} {1e3 * configured:.0f} ms is less likely by delta NLL {worse:.1f}")
