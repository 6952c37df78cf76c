"""Aiding sources, one module each, registered in :data:`SOURCES`.

Each source module holds everything about its measurement: how its events are built
from the sensor containers (and their noise R), when an event is due (rate limits,
switches), the model z(x) with its Jacobian H over the error state, its gate, and what
follows a fusion or a rejection (offsets, resets). Control (``due``) is kept apart
from fusion (``measure`` / ``after``), as PX4 EKF2's aid sources do.

The compiled step (:mod:`strapnav.ekf.step`) reaches a source through the dispatchers
below (numba cannot call through a table of functions): adding a source is its module,
its id in :mod:`strapnav.ekf.state`, one entry in :data:`SOURCES` and one line in each
dispatcher it takes part in.

Every update yields the uniform innovation record
(:class:`strapnav.ekf.innovation.Innovation`: z, predicted z, H, R, S, NIS, accepted).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ...params import FilterParams
from ...sensors import SensorLog
from .._jit import jit
from ..events import Events, Origin
from ..state import (
    E_YAW,
    K_BARO,
    K_GPS_POS,
    K_GPS_VEL,
    K_LEVEL,
    K_MAG,
    K_MAG3,
    K_SIDE,
    K_ZARU,
    KIND_NAMES,
)
from . import baro, gps, level, mag, side, zaru
from .record import blank

#: :func:`holds_yaw`: a yaw 1-sigma above this is unknown to the update [rad]
YAW_UNKNOWN_SIGMA = 0.8


@dataclass(frozen=True)
class Source:
    """One registered aiding source: its id(s), name and event builder."""

    name: str
    kinds: tuple[int, ...]
    #: (log, origin, params) -> Events, empty when the source is switched off
    events: Callable[[SensorLog, Origin, FilterParams], Events]


SOURCES: tuple[Source, ...] = (
    Source("gps", (K_GPS_POS, K_GPS_VEL), lambda log, o, p: gps.events(log.gps, o, p)),
    # one event per sample for each of heading and 3-axis fusion (the filter picks one)
    Source("mag", (K_MAG, K_MAG3), lambda log, o, p: mag.events(log.mag, log.imu, p.mag.delay_s) if p.mag.use
           else Events.empty()),
    Source("baro", (K_BARO,), lambda log, o, p: baro.events(log.baro) if p.baro.use else Events.empty()),
    Source("level", (K_LEVEL,), lambda log, o, p: level.events(log.imu.t_us, log.imu.accel, p)),
    Source("zaru", (K_ZARU,), lambda log, o, p: zaru.events(log.imu, p)),
    Source("side", (K_SIDE,), lambda log, o, p: side.events(log.imu, p)),
)
assert sorted(k for s in SOURCES for k in s.kinds) == list(range(len(KIND_NAMES)))


def log_events(log: SensorLog, origin: Origin, params: FilterParams, after_us: int | None = None,
               until_us: int | None = None) -> Events:
    """Every source's events of a whole log, in processing order; with ``after_us`` /
    ``until_us`` only those available (``t_arr``) after / at or before them."""
    ev = Events.concat([s.events(log, origin, params) for s in SOURCES])
    order = ev.order()
    if after_us is not None or until_us is not None:
        t = ev.t_arr[order]
        keep = np.ones(t.shape[0], dtype=np.bool_)
        if after_us is not None:
            keep &= t > after_us
        if until_us is not None:
            keep &= t <= until_us
        order = order[keep]
    return ev.select(order)


# ------------------------------------------------------------- dispatchers
@jit
def due(kind: int, t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    """False for events that are switched off or rate-limited away (checked before any
    covariance work is spent on them)."""
    if kind == K_GPS_POS:
        return gps.pos_due(t_s, aux, p)
    if kind == K_GPS_VEL:
        return gps.vel_due(t_s, aux, p)
    if kind == K_MAG:
        return mag.due(t_s, aux, p)
    if kind == K_BARO:
        return baro.due(t_s, aux, p)
    if kind == K_LEVEL:
        return level.due(t_s, aux, p)
    if kind == K_MAG3:
        return mag.due3(t_s, aux, p)
    if kind == K_ZARU:
        return zaru.due(t_s, aux, p)
    if kind == K_SIDE:
        return side.due(t_s, aux, p)
    return False


@jit
def mark(kind: int, t_s: float, aux: np.ndarray) -> None:
    """The rate-limit bookkeeping of a used event (also run by the pre-pass that drops
    rate-limited events before the compiled loop, :func:`strapnav.ekf.kernel.due_mask`)."""
    if kind == K_MAG:
        mag.mark(t_s, aux)
    elif kind == K_BARO:
        baro.mark(t_s, aux)
    elif kind == K_MAG3:
        mag.mark3(t_s, aux)


@jit
def measure(
    kind: int, x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    """(use, z, z_pred, H, R, gate, m): arrays sized M_MAX / M_MAX x N_ERROR of which the
    first ``m`` rows count. ``x`` is the current state (Jacobians, tilt compensation),
    ``x_eval`` the state at the measurement's time of validity (predicted z)."""
    if kind == K_GPS_POS:
        return gps.pos_measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_GPS_VEL:
        return gps.vel_measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_MAG:
        return mag.measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_BARO:
        return baro.measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_LEVEL:
        return level.measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_MAG3:
        return mag.measure3(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_ZARU:
        return zaru.measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_SIDE:
        return side.measure(x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    z, zp, H, R = blank()
    return False, z, zp, H, R, 0.0, 0


@jit
def holds_tilt(kind: int, aux: np.ndarray) -> bool:
    """Does this update leave roll and pitch alone (consider states of the update,
    :func:`strapnav.ekf.update.kalman_update`)?"""
    if kind == K_MAG3:
        return mag.holds_tilt(aux)
    return False


@jit
def holds_yaw(kind: int, P: np.ndarray) -> bool:
    """Does this update leave the yaw alone (a consider state of the update, as the tilt
    above)? Yes for every source but the magnetometer while the yaw 1-sigma is above
    ``YAW_UNKNOWN_SIGMA``, i.e. after a start without any heading (``yaw_source``
    "none": 1-sigma 90 deg). The error-state model is linear in the yaw error, so with an
    error that may be anything it has no business reading the yaw from a GPS or baro
    update: what it read was the accelerometer noise in the covariance step's
    specific force (ASCEND_test.ulg without its compass, a vertical climb: the yaw
    1-sigma fell from 90 to 3 deg with the yaw 141 deg off). A heading comes from the
    magnetometer or the EKF-GSF once it is ready (:func:`strapnav.ekf.step.gsf_heading`)."""
    if kind == K_MAG or kind == K_MAG3:
        return False
    return P[E_YAW, E_YAW] > YAW_UNKNOWN_SIGMA * YAW_UNKNOWN_SIGMA


@jit
def residual(kind: int, z: np.ndarray, zp: np.ndarray, m: int) -> np.ndarray:
    """Innovation z - z_pred (angles wrapped to (-pi, pi])."""
    if kind == K_MAG:
        return mag.residual(z, zp, m)
    if kind == K_LEVEL:
        return level.residual(z, zp, m)
    y = np.empty(m)
    for i in range(m):
        y[i] = z[i] - zp[i]
    return y


@jit
def after(
    kind: int, accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray,
    r_in: np.ndarray, dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray,
    c_ref: np.ndarray,
) -> bool:
    """What follows an update; True when it reset position and velocity."""
    if kind == K_GPS_POS:
        return gps.pos_after(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_GPS_VEL:
        return gps.vel_after(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_MAG:
        return mag.after(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_BARO:
        return baro.after(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_MAG3:
        return mag.after3(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if kind == K_ZARU:
        return zaru.after(accepted, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    return False
