"""Magnetometer heading -- everything about when and how it is fused.

* **Events.** Every finite body-frame field sample with a usable norm.
* **When.** At most ``mag.max_rate_hz`` (errors are correlated in time).
* **Model.** The body-frame field is levelled with the current roll and pitch (R_b/nv of
  eq. 2.35 with yaw = 0, transposed); its horizontal direction gives magnetic heading;
  the declination and a slowly learnt offset (hard iron, declination error) turn it
  into a yaw measurement with sigma ``mag.heading_sigma``.
* **Gate.** Chi-square at ``mag.gate``.
* **After.** The heading offset follows yaw (time constant ``offset_tau_s``) while yaw
  is well determined (1-sigma below ``offset_learn_yaw_sigma``), so declination and
  hard-iron errors stop fighting GPS-derived yaw.
"""

from __future__ import annotations

import math

import numpy as np

from ...sensors import MagSamples
from .._jit import jit
from ..events import Events
from ..model import C_nv_b, angle_first_residual, wrap
from ..packing import (
    P_GATE_MAG,
    P_MAG_DECL,
    P_MAG_LEARN_SIGMA,
    P_MAG_PERIOD,
    P_MAG_SIGMA,
    P_MAG_TAU,
    P_USE_MAG,
)
from ..state import (
    A_LAST_MAG,
    A_MAG_OFFSET,
    E_YAW,
    I_PITCH,
    I_ROLL,
    I_YAW,
    K_MAG,
    M_MAX,
    N_ERROR,
)


def events(mag: MagSamples | None) -> Events:
    if mag is None or len(mag) == 0:
        return Events.empty()
    return events_from(mag.t_us, mag.field_b)


def events_at(t_us: int, field_b: np.ndarray) -> Events:
    """The event of one streamed sample (empty if unusable)."""
    return events_from(np.array([t_us], np.int64), np.asarray(field_b, np.float64).reshape(1, 3))


def events_from(t_us: np.ndarray, field_b: np.ndarray) -> Events:
    """Every finite body-frame field sample with a usable norm."""
    n = t_us.shape[0]
    ok = np.all(np.isfinite(field_b), axis=1) & (np.linalg.norm(field_b, axis=1) > 1e-3)
    return Events(np.full(n, K_MAG, np.int64), t_us, field_b, np.zeros((n, 3)),
                  np.ones(n, np.int64)).select(ok)


@jit
def magnetic_heading(x: np.ndarray, m_b: np.ndarray) -> float:
    """Tilt-compensated magnetic heading [rad] of body field ``m_b`` at the state's roll/pitch."""
    c = C_nv_b(x[I_ROLL], x[I_PITCH], 0.0)
    m_l = c @ m_b
    return -math.atan2(m_l[1], m_l[0])


@jit
def heading_model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted yaw and its Jacobian (1 x N_ERROR in a 3 x N_ERROR frame)."""
    z = np.zeros(M_MAX)
    h = np.zeros((M_MAX, N_ERROR))
    z[0] = x[I_YAW]
    h[0, E_YAW] = 1.0
    return z, h


@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return p[P_USE_MAG] != 0.0 and t_s - aux[A_LAST_MAG] >= p[P_MAG_PERIOD] - 1e-9


@jit
def mark(t_s: float, aux: np.ndarray) -> None:
    """Rate-limit clock: a sample was used at ``t_s``."""
    aux[A_LAST_MAG] = t_s


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z = np.zeros(M_MAX)
    R = np.zeros((M_MAX, M_MAX))
    heading = magnetic_heading(x, z_in)
    zp, H = heading_model(x_eval)
    z[0] = wrap(heading + p[P_MAG_DECL] + aux[A_MAG_OFFSET])
    R[0, 0] = p[P_MAG_SIGMA] ** 2
    return True, z, zp, H, R, p[P_GATE_MAG], 1


#: the innovation: its first component is an angle
residual = angle_first_residual


@jit
def after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    mark(t_s, aux)
    tau = p[P_MAG_TAU]
    if tau > 0.0 and math.sqrt(P[E_YAW, E_YAW]) < p[P_MAG_LEARN_SIGMA]:
        err = wrap(x[I_YAW] - z[0])
        aux[A_MAG_OFFSET] = wrap(aux[A_MAG_OFFSET] + min(1.0, p[P_MAG_PERIOD] / tau) * err)
    return False
