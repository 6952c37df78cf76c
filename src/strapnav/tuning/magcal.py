"""Horizontal soft iron of a log's magnetometer, fitted offline against the filter's
own attitude.

A compass reads ``m = S R_b/nv m_n + b`` (``S`` soft iron, ``b`` hard iron, ``m_n``
the NED earth field, R_b/nv of eq. 2.35). The filter estimates ``b`` and ``m_n`` as
states but not ``S``. In near-level flight only the horizontal, trace-free part of
``S`` turns the heading: a gain difference between body x and y (``half_diff``) and
an x-y coupling (``xy``), which together bend the heading by up to
``hypot(half_diff, xy)`` rad twice per turn. That part is what this module fits
(:func:`strapnav.ekf.aiding.mag.soft_iron_matrix`); the common scale and the body-z
terms go unfitted (the states take them up, and a flight near level cannot tell
them from the field's strength and inclination or from ``b_z``).

**Method** (:func:`fit_soft_iron`):

1. Replay the log, smoothed (RTS, 10 Hz rows; the forward solution for a log too
   long to smooth within :data:`REFERENCE_MAX_BYTES`), with 3-axis magnetometer fusion: the
   reference attitude, whose yaw rests on GPS velocity as well as the compass (the first time with the samples as
   they are, then with the previous fit's terms: :data:`ITERATIONS`).
2. Take the magnetometer samples once airborne (``mag.takeoff_speed``), two per
   second, where the smoothed yaw 1-sigma is under :data:`MAX_REF_YAW_SD` (3 deg).
3. Weighted least squares (scipy) of the samples on ``S(half_diff, xy) R_b/nv m_n + b``
   over ``half_diff``, ``xy``, ``b`` and ``m_n``, each residual weighted by what the
   reference attitude's own 1-sigma puts into the field (yaw times the horizontal
   field, tilt times the whole field) plus a floor (:data:`FLOOR_GAUSS`); weak
   priors (:data:`PRIOR_SOFT_IRON` on the two terms, :data:`PRIOR_BIAS_GAUSS` on
   ``b``) keep a flight at one heading solvable.
4. The covariance is scaled by the residuals' own spread, and inflated by their
   lag-one autocorrelation rho at the thinned rate by ``(1 + rho) / (1 - rho)``
   (errors that persist from one sample to the next carry less information).
5. The terms are **determined** when both 1-sigma are at most ``max_sigma`` (default
   :data:`MAX_SIGMA`: a heading effect of 1.1 deg at 1-sigma), and **significant**
   when they also tell a soft iron from none (:data:`SIGNIFICANCE`).
   :meth:`SoftIronFit.apply` sets them only when significant, and sets 0 when they are
   determined but not significant.

Two passes recover the simulator's soft iron within 0.003 (``tests/test_magcal.py``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from ..ekf.gates import chi2_ppf
from ..errors import NoUsableData
from ..params import MAX_SOFT_IRON, FilterParams
from ..sensors import SensorLog

#: the largest 1-sigma of either term for the fit to count as determined
MAX_SIGMA = 0.02
#: reference rows with a smoothed yaw 1-sigma above this are not used [deg]
MAX_REF_YAW_SD = 3.0
#: samples taken per second
THIN_HZ = 2.0
#: residual floor per component [gauss] (white noise and what the model leaves)
FLOOR_GAUSS = 0.01
#: prior 1-sigma of each soft-iron term and of each hard-iron component [gauss]
PRIOR_SOFT_IRON = 0.1
PRIOR_BIAS_GAUSS = 0.5
#: fewer samples than this: not determined
MIN_SAMPLES = 30
#: the fitted earth-field strength must lie within these multiples of the WMM's (the
#: ERLE copter's compass reads 0.67 of it)
FIELD_RATIO = (0.5, 2.0)
#: fits, each against a reference replayed with the previous one's terms
ITERATIONS = 2
#: a determined fit is applied only when it tells a soft iron from none: the two terms'
#: chi-square against zero, (half_diff / sd)^2 + (xy / sd)^2, above the 95 % point of
#: chi-square with 2 dof (5.99). Below it the log says "none" as well as it says
#: anything, and the terms are set to 0 (DKLA's -0.003 / -0.003 at 1-sigma 0.007,
#: PX4T's -0.020 / +0.016 at 0.019)
SIGNIFICANCE = 0.95
#: the most memory the smoothed reference may record; a longer log is fitted against
#: the forward (filtered) solution instead (about 7 min of a log with a 10 Hz compass
#: and 5 Hz GPS: 15.4 kB per smoother epoch, see strapnav.ekf.smoother). The fit runs
#: before every offline replay by default, so its memory stays well under the run's own.
REFERENCE_MAX_BYTES = 2**28


@dataclass(frozen=True)
class SoftIronFit:
    """What :func:`fit_soft_iron` found. ``half_diff``/``xy`` and their 1-sigma are
    NaN when nothing could be fitted; ``reason`` says why not, or the figures."""

    half_diff: float
    xy: float
    sd_half_diff: float
    sd_xy: float
    samples: int
    heading_span_deg: float
    determined: bool
    reason: str
    #: the reference attitude: "smoothed", or "forward" for a log too long to smooth
    #: within :data:`REFERENCE_MAX_BYTES`
    reference: str = "smoothed"

    @property
    def chi2(self) -> float:
        """The two terms' chi-square against no soft iron (their 1-sigma taken as
        independent); NaN when nothing was fitted."""
        return (self.half_diff / self.sd_half_diff) ** 2 + (self.xy / self.sd_xy) ** 2

    @property
    def significant(self) -> bool:
        """Determined, and distinguishable from no soft iron (:data:`SIGNIFICANCE`)."""
        return self.determined and bool(self.chi2 > chi2_ppf(SIGNIFICANCE, 2))

    @property
    def action(self) -> str:
        """What :meth:`apply` does with it: "set", "set to 0" (determined, not
        significant) or "kept" (not determined: the params stay as they are)."""
        return "set" if self.significant else "set to 0" if self.determined else "kept"

    def apply(self, params: FilterParams) -> FilterParams:
        """A copy of ``params`` with the fitted terms when they are significant, with no
        soft iron when the fit is determined but tells none, else as it is."""
        out = copy.deepcopy(params)
        if self.determined:
            sig = self.significant
            out.mag.soft_iron_half_diff = round(self.half_diff, 5) if sig else 0.0
            out.mag.soft_iron_xy = round(self.xy, 5) if sig else 0.0
        return out

    @property
    def message(self) -> str:
        """One line for the terminal."""
        if not math.isfinite(self.half_diff):
            return f"soft iron: not fitted ({self.reason})"
        fig = (f"half_diff {self.half_diff:+.4f} (1-sigma {self.sd_half_diff:.4f}), "
               f"xy {self.xy:+.4f} (1-sigma {self.sd_xy:.4f}) from {self.samples} samples over "
               f"{self.heading_span_deg:.0f} deg of heading"
               + ("" if self.reference == "smoothed" else
                  f", against the forward solution (the log is too long to smooth within "
                  f"{REFERENCE_MAX_BYTES / 2**20:g} MiB)"))
        if self.significant:
            return f"soft iron: {fig}; applied"
        if self.determined:
            return (f"soft iron: {fig}; none applied (chi-square {self.chi2:.1f} against none, under "
                    f"{chi2_ppf(SIGNIFICANCE, 2):.2f})")
        return f"soft iron: {fig}; not determined ({self.reason}), left at 0"


def has_soft_iron(params: FilterParams) -> bool:
    """The parameters already hold a soft iron (a params file ``tune`` wrote)."""
    return bool(params.mag.soft_iron_half_diff or params.mag.soft_iron_xy)


def wants_mag_cal(choice: bool | None, log: SensorLog, params: FilterParams) -> bool:
    """Whether an offline run fits the soft iron to its log first: ``choice`` is
    ``--mag-cal`` (True), ``--no-mag-cal`` (False) or neither (None, the default: fit,
    unless the parameters hold a soft iron already). Never without a magnetometer in use."""
    if choice is False or log.mag is None or not params.mag.use:
        return False
    return choice is True or not has_soft_iron(params)


def _none(reason: str, n: int = 0) -> SoftIronFit:
    nan = float("nan")
    return SoftIronFit(nan, nan, nan, nan, n, 0.0, False, reason)


def heading_span_deg(yaw_rad: np.ndarray) -> float:
    """How much of the compass rose the headings cover [deg]: 360 minus the largest gap
    between the sorted headings."""
    if yaw_rad.size < 2:
        return 0.0
    h = np.sort(np.mod(np.degrees(yaw_rad), 360.0))
    gaps = np.diff(np.concatenate([h, h[:1] + 360.0]))
    return float(360.0 - gaps.max())


def fit_soft_iron(log: SensorLog, params: FilterParams | None = None, max_sigma: float = MAX_SIGMA,
                  iterations: int = ITERATIONS) -> SoftIronFit:
    """Fit the horizontal soft iron of ``log``'s magnetometer (module docstring), always
    of the samples as logged. ``params`` are those of the reference replay, with the
    soft-iron terms of the previous iteration (none in the first): the reference's yaw
    follows the compass in part, so one pass finds 80-93 % of the simulator's soft iron
    and the second the rest (within 0.003)."""
    p = copy.deepcopy(params or FilterParams())
    if not p.mag.use or log.mag is None or len(log.mag) == 0:
        return _none("no magnetometer in the log" if log.mag is None or len(log.mag) == 0
                     else "the magnetometer is not used (mag.use = false)")
    # the reference fuses the 3-axis field whatever the params say: with heading-only
    # fusion the hard iron is a heading error that turns with the heading, which the
    # reference's yaw would carry into the fit (on the simulator: xy 0.006, 4 sigma,
    # where there is none)
    p.mag.fusion_3d = True
    d, e = 0.0, 0.0
    for _ in range(max(1, iterations)):
        p.mag.soft_iron_half_diff, p.mag.soft_iron_xy = d, e
        fit = _fit_once(log, p, max_sigma)
        if not fit.determined:
            return fit
        d, e = fit.half_diff, fit.xy
    return fit


def _fit_once(log: SensorLog, p: FilterParams, max_sigma: float) -> SoftIronFit:
    from scipy.optimize import least_squares

    from .. import frames, geomag
    from ..ekf.aiding.mag import compensate_lag, rate_at, soft_iron_matrix, usable_fields
    from ..pipeline import replay
    from ..pipeline.profile import configured_mag_delay

    assert log.mag is not None
    reference = "smoothed"
    try:
        sol = replay(log, p, rate_hz=10.0, smooth=True, max_smoother_bytes=REFERENCE_MAX_BYTES).main_segment()
    except NoUsableData:
        # too long to smooth within REFERENCE_MAX_BYTES (or not replayable at all: then
        # the forward run fails too and says why)
        try:
            sol = replay(log, p, rate_hz=10.0).main_segment()
        except NoUsableData as exc:
            return _none(f"the reference replay failed: {exc}")
        reference = "forward"
    if len(sol) < 2:
        return _none("the reference replay gave fewer than 2 rows")
    ts = sol.t_us
    speed = np.hypot(sol.vel_ned[:, 0], sol.vel_ned[:, 1])
    moving = np.flatnonzero(speed > p.mag.takeoff_speed)
    if moving.size == 0:
        return _none("the vehicle never moved faster than mag.takeoff_speed")
    t_air = int(ts[moving[0]])
    tm = log.mag.t_us
    inside = np.flatnonzero((tm >= t_air) & (tm <= ts[-1]) & usable_fields(log.mag.field_b))
    if inside.size < MIN_SAMPLES:
        return _none(f"{inside.size} magnetometer samples in flight", int(inside.size))
    grid = np.arange(int(tm[inside[0]]), int(tm[inside[-1]]) + 1, int(1e6 / THIN_HZ))
    pick = np.unique(np.minimum(np.searchsorted(tm[inside], grid), inside.size - 1))
    idx = inside[pick]
    t = tm[idx]
    eul = np.stack([np.interp(t, ts, np.unwrap(sol.euler[:, i])) for i in range(3)], axis=1)
    sd_yaw = np.interp(t, ts, sol.sd_euler[:, 2])
    sd_tilt = np.interp(t, ts, np.hypot(sol.sd_euler[:, 0], sol.sd_euler[:, 1]))
    ok = np.degrees(sd_yaw) <= MAX_REF_YAW_SD
    n = int(ok.sum())
    if n < MIN_SAMPLES:
        return _none(f"{n} samples where the reference yaw 1-sigma is under {MAX_REF_YAW_SD:g} deg", n)
    # the samples as the filter takes them, turned over the compass lag the run
    # compensates (strapnav.ekf.aiding.mag.compensate_lag), so a turn's lag does not
    # read as a field error
    delay = configured_mag_delay(p, log.meta.get("mag_lag_s"))
    m = compensate_lag(np.asarray(log.mag.field_b, np.float64)[idx][ok], rate_at(log.imu, t[ok]), delay)
    C = frames.C_b_nv(eul[ok])
    lat, lon, h = (float(v) for v in sol.origin_llh)
    F, inc, dec = geomag.field(lat, lon, h, geomag.log_year(log))
    m_n0 = np.array(geomag.field_ned(F, inc, dec))
    h_field = math.hypot(m_n0[0], m_n0[1])
    sig = np.sqrt(FLOOR_GAUSS**2 + (h_field * sd_yaw[ok]) ** 2 + (F * sd_tilt[ok]) ** 2)

    def model(th: np.ndarray) -> np.ndarray:
        return np.einsum("ij,njk,k->ni", soft_iron_matrix(th[0], th[1]), C, th[5:8]) + th[2:5]

    def residuals(th: np.ndarray) -> np.ndarray:
        r = (m - model(th)) / sig[:, None]
        return np.concatenate([r.ravel(), th[:2] / PRIOR_SOFT_IRON, th[2:5] / PRIOR_BIAS_GAUSS])

    if not (np.all(np.isfinite(C)) and np.all(np.isfinite(sig))):
        return _none("the reference attitude is not finite", n)
    try:
        out = least_squares(residuals, np.concatenate([[0.0, 0.0, 0.0, 0.0, 0.0], m_n0]))
    except (ValueError, np.linalg.LinAlgError) as exc:
        return _none(f"the least-squares fit failed ({exc})", n)
    th = out.x
    strength = float(np.linalg.norm(th[5:8]))
    if not (FIELD_RATIO[0] * F <= strength <= FIELD_RATIO[1] * F):
        # a compass that does not turn with the vehicle (stuck, saturated, or not a
        # magnetometer at all) fits a vanishing earth field and a bias that is the reading
        return _none(f"the fitted earth field is {strength:.3g} gauss against the WMM's {F:.3g}: "
                     "the compass does not follow the vehicle's turns", n)
    r = (m - model(th)) / sig[:, None]
    dof = max(r.size - th.size, 1)
    scale = max(float(np.sum(r * r)) / dof, 1e-12)
    with np.errstate(all="ignore"):  # a constant residual has no correlation: left out
        lag1 = [np.corrcoef(r[:-1, c], r[1:, c])[0, 1] for c in range(3)] if n > 3 else []
    lag1 = [v for v in lag1 if np.isfinite(v)]
    rho = float(np.clip(np.mean(lag1), 0.0, 0.95)) if lag1 else 0.0
    J = out.jac
    try:
        cov = np.linalg.inv(J.T @ J) * scale * (1.0 + rho) / (1.0 - rho)
    except np.linalg.LinAlgError:
        return _none("the fit is singular", n)
    sd_d, sd_e = (float(v) for v in np.sqrt(np.maximum(np.diag(cov)[:2], 0.0)))
    span = heading_span_deg(eul[ok, 2])
    d, e = float(th[0]), float(th[1])
    determined = bool(sd_d <= max_sigma and sd_e <= max_sigma)
    reason = "" if determined else f"a 1-sigma above {max_sigma:g}"
    if determined and max(abs(d), abs(e)) > MAX_SOFT_IRON:
        determined, reason = False, f"a term beyond +-{MAX_SOFT_IRON:g}, not a working compass"
    return SoftIronFit(d, e, sd_d, sd_e, n, span, determined, reason, reference)


def pooled(fits: list[SoftIronFit], max_sigma: float = MAX_SIGMA) -> SoftIronFit:
    """One vehicle's soft iron from several logs (``strapnav tune``): the
    inverse-variance mean of the determined fits, determined when its 1-sigma is at most
    ``max_sigma`` and the logs agree with it (each within 3 of its own and the mean's
    1-sigma combined); the first fit's reason when none is determined."""
    good = [f for f in fits if f.determined]
    if not good:
        return fits[0] if fits else _none("no logs")
    if len(good) == 1:
        return good[0]
    out = []
    for a, s in (("half_diff", "sd_half_diff"), ("xy", "sd_xy")):
        w = np.array([1.0 / getattr(f, s) ** 2 for f in good])
        v = np.array([getattr(f, a) for f in good])
        mean = float(np.sum(w * v) / np.sum(w))
        sd = float(1.0 / math.sqrt(np.sum(w)))
        agree = bool(np.all(np.abs(v - mean) <= 3.0 * np.sqrt(1.0 / w + sd**2)))
        out.append((mean, sd, agree))
    (d, sd_d, ok_d), (e, sd_e, ok_e) = out
    n = sum(f.samples for f in good)
    span = max(f.heading_span_deg for f in good)
    if not (ok_d and ok_e):
        return SoftIronFit(d, e, sd_d, sd_e, n, span, False, "the logs disagree on it by more than 3-sigma")
    det = sd_d <= max_sigma and sd_e <= max_sigma
    return SoftIronFit(d, e, sd_d, sd_e, n, span, det, "" if det else f"a 1-sigma above {max_sigma:g}")
