"""Parameters that follow from the data itself -- one rule for every path.

What the filter must know about a log before it starts: the GPS delay the autopilot
was configured with (when the log records it), and how sparse the IMU is. The IMU part
is measured on the first :data:`PROFILE_SAMPLES` IMU samples, which replay and the
live link both have before the filter starts, so both derive the same parameters
(the live session holds its first samples until then):

* below :data:`LOW_RATE_HZ` the between-sample motion terms are raised to the robust
  1-sigma of the sample-to-sample changes of specific force and body rate, and the
  emergency yaw reset from the EKF-GSF is off (``gsf.reset``): the bank's velocity
  prediction from such samples misses the manoeuvres between them, and its resets
  turned PHX's (0.9 Hz) yaw 110 deg and PXRS's (8.6 Hz) 150 deg from the autopilot's,
  against 48 and 18 deg without them. So are the zero-side-force updates
  (``imu.side_force``): such samples are single decimated readings, into which the
  vibration aliases, so a window's mean is not the mean specific force (the ERLE
  plane's 10 Hz log reads 0.5 m/s^2 of mean lateral force, which, fused at sigma 0.3,
  moved its roll 1.3 deg further from the autopilot's and worsened its GPS-velocity
  fit);
* below ``imu.min_strapdown_rate_hz`` the filter runs in sparse mode (no specific-force
  integration, a level prior; velocity a random walk that covers manoeuvring);
* where the log says the autopilot's calibrated compass offsets are already applied
  (``MagSamples.calibrated``), the body-bias prior is ``mag.bias_sigma_frac_calibrated``;
* the magnetometer's lag behind its time stamps, where the reader knows it for the
  log's autopilot (``mag.delay_auto``; ArduPilot DataFlash ``MAG``:
  :data:`strapnav.io.ardupilot.MAG_LAG_S`), replaces ``mag.delay_s``;
* a fixed wing (:func:`fixed_wing`, from the log's vehicle type; the live link's
  HEARTBEAT) sets ``imu.fixed_wing``, which lets the zero-side-force updates run
  (:mod:`strapnav.ekf.aiding.side`);
* offline only (it needs the whole log): a bias of the receiver's down velocity that
  the GPS altitude and the barometer both show (``gps.vel_down_bias_auto``) is removed
  before it is fused. The filterpy engine's replay of a log is given the same value.
"""

from __future__ import annotations

import copy

import numpy as np

from ..params import MAX_MAG_DELAY_S, FilterParams
from ..sensors import SensorLog

#: below this IMU rate the between-sample motion terms are raised from the data
LOW_RATE_HZ = 20.0
#: IMU samples the profile is measured on
PROFILE_SAMPLES = 32
#: fewer samples than this: no IMU profile
MIN_PROFILE_SAMPLES = 11


def configured_gps_delay(params: FilterParams, autopilot_gps_delay_s: object = None) -> tuple[float, bool]:
    """(the GPS delay a run takes [s], whether it is the autopilot's): the autopilot's
    when the log records one in 0..1 s and ``gps.delay_auto``, else ``gps.delay_s``."""
    d = autopilot_gps_delay_s
    if params.gps.delay_auto and isinstance(d, float) and 0.0 <= d <= 1.0:
        return d, True
    return float(params.gps.delay_s), False


def configured_mag_delay(params: FilterParams, mag_lag_s: object = None) -> float:
    """The magnetometer lag a run compensates [s]: the one the reader reports for the
    log (``mag_lag_s``, within 0..:data:`~strapnav.params.MAX_MAG_DELAY_S`) with
    ``mag.delay_auto``, else ``mag.delay_s``."""
    if params.mag.delay_auto and isinstance(mag_lag_s, float) and 0.0 <= mag_lag_s <= MAX_MAG_DELAY_S:
        return mag_lag_s
    return float(params.mag.delay_s)


#: MAVLink MAV_TYPE_FIXED_WING (HEARTBEAT ``type``; PX4's MAV_TYPE parameter)
MAV_TYPE_FIXED_WING = 1


def fixed_wing(meta: dict) -> bool:
    """Does the log's vehicle fly on wings? From what the reader found (``SensorLog.meta``):
    strapnav's simulator (``vehicle``), the MAVLink HEARTBEAT type (``vehicle_type``),
    PX4's ``MAV_TYPE`` parameter, else an ArduPlane firmware string. Not a VTOL: PX4's
    VTOL types, and ArduPlane with ``Q_ENABLE`` (a quadplane reports itself as a fixed
    wing, but hovers and transitions with side forces)."""
    prm = meta.get("params") or {}
    try:
        if float(prm.get("Q_ENABLE") or 0.0) >= 1.0:
            return False
        if meta.get("vehicle") is not None:
            return meta.get("vehicle") == "fixedwing"
        if meta.get("vehicle_type") is not None:
            return str(meta.get("vehicle_type")) == "FIXED_WING"
        if prm.get("MAV_TYPE") is not None:
            return int(float(prm["MAV_TYPE"])) == MAV_TYPE_FIXED_WING
    except (TypeError, ValueError):
        return False
    return str(meta.get("firmware") or "").startswith("ArduPlane")


def apply_profile(params: FilterParams, t_us: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                  autopilot_gps_delay_s: object = None, mag_calibrated: bool = False,
                  gps_down_bias: float | None = None, mag_lag_s: object = None,
                  is_fixed_wing: bool = False) -> FilterParams:
    """A copy of ``params`` with the data's profile applied (see the module docstring):
    ``t_us``/``gyro``/``accel`` are the first IMU samples (at most :data:`PROFILE_SAMPLES`
    are used); ``mag_calibrated``: the magnetometer's calibrated offsets are applied
    (``MagSamples.calibrated``); ``gps_down_bias``: the receiver's down-velocity bias
    measured over the whole log (:func:`~strapnav.ekf.aiding.gps.measured_down_bias`),
    None when it was not (or could not be) measured; ``mag_lag_s``: the lag the reader
    reports for the magnetometer (:func:`configured_mag_delay`); ``is_fixed_wing``: the
    vehicle is a fixed wing (:func:`fixed_wing`; a params file may say so too)."""
    params = copy.deepcopy(params).validate()
    params.imu.fixed_wing = params.imu.fixed_wing or bool(is_fixed_wing)
    params.gps.delay_s = configured_gps_delay(params, autopilot_gps_delay_s)[0]
    params.mag.delay_s = configured_mag_delay(params, mag_lag_s)
    if params.gps.vel_down_bias_auto and gps_down_bias is not None:
        params.gps.vel_down_bias = float(gps_down_bias)
    if mag_calibrated:
        params.mag.bias_sigma_frac = min(params.mag.bias_sigma_frac, params.mag.bias_sigma_frac_calibrated)
    t_us, gyro, accel = t_us[:PROFILE_SAMPLES], gyro[:PROFILE_SAMPLES], accel[:PROFILE_SAMPLES]
    n = t_us.shape[0]
    span = (int(t_us[-1]) - int(t_us[0])) * 1e-6 if n > 1 else 0.0
    if n < MIN_PROFILE_SAMPLES or span <= 0.0:
        return params
    rate = (n - 1) / span
    if rate < LOW_RATE_HZ:
        # sparse IMU: what the vehicle did between samples is unknown; the motion terms
        # must cover how much specific force and body rate change from one sample to
        # the next, measured from the data (robust 1-sigma of the differences)
        da = np.diff(accel, axis=0)
        dg = np.diff(gyro, axis=0)
        sa = float(1.4826 * np.median(np.abs(da - np.median(da, axis=0))))
        sg = float(1.4826 * np.median(np.abs(dg - np.median(dg, axis=0))))
        params.imu.accel_motion = max(params.imu.accel_motion, sa)
        params.imu.gyro_motion = max(params.imu.gyro_motion, sg)
        params.gsf.reset = False
        params.imu.side_force = False
    if rate < params.imu.min_strapdown_rate_hz:
        params.imu.sparse = True
        # velocity between fixes: a random walk that covers manoeuvring (~3 m/s^2)
        params.imu.accel_motion = max(params.imu.accel_motion, 3.0 / np.sqrt(1.0 / rate))
    return params


def log_down_bias(log: SensorLog, params: FilterParams) -> float | None:
    """The receiver's down-velocity bias measured over the whole log (GPS altitude and
    barometer agreeing), or None: what only offline replay can know before it starts."""
    from ..ekf.aiding.gps import measured_down_bias

    b = log.baro
    if not params.gps.vel_down_bias_auto or b is None or len(b.alt_m) != len(b):
        return None
    return measured_down_bias(log.gps, b.t_us, b.alt_m, params.gps.min_fix)


def log_facts(log: SensorLog, params: FilterParams) -> dict[str, object]:
    """What a log says about its own sensors, as :func:`apply_profile`'s keyword
    arguments (also the :class:`~strapnav.pipeline.stream.Navigator`'s, when it replays
    a log): the autopilot's GPS delay, whether the compass offsets are calibrated, the
    receiver's down-velocity bias, the magnetometer's lag, whether it is a fixed wing."""
    return {"autopilot_gps_delay_s": log.meta.get("autopilot_gps_delay_s"),
            "mag_calibrated": log.mag is not None and log.mag.calibrated,
            "gps_down_bias": log_down_bias(log, params),
            "mag_lag_s": log.meta.get("mag_lag_s"),
            "is_fixed_wing": fixed_wing(log.meta)}


def log_specific(params: FilterParams, log: SensorLog) -> FilterParams:
    """:func:`apply_profile` for a whole log."""
    imu = log.imu
    return apply_profile(params, imu.t_us, imu.gyro, imu.accel, **log_facts(log, params))
