"""The alignment's magnetometer prior (strapnav.ekf.align): which earth field the 3-axis
states start from, and the covariance of that start.

A static, level-ish vehicle with a known body field is aligned; the covariance blocks
of the earth field, the heading, the body bias and the tilt are then checked against a
Monte-Carlo of the *nonlinear* functions the aligner uses (levelling, field strength and
inclination, tilt-compensated heading) with bias and tilt errors drawn from the priors:
a wrong sign or a missing term in the linearisation shows as a mismatch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.ekf.aiding.mag import magnetic_heading
from strapnav.ekf.align import Aligner, levelled_field
from strapnav.ekf.gates import chi2_ppf
from strapnav.ekf.state import ATT, E_MAG_BIAS, E_MAG_EARTH, E_TILT, E_YAW, MAG_EARTH, N_NOMINAL
from strapnav.frames import C_b_nv
from strapnav.geomag import field, field_ned
from strapnav.params import FilterParams

LLH = np.array([math.radians(47.3977), math.radians(8.5456), 488.0])
YEAR = 2025.0
G = 9.80665


def _align(m_b: np.ndarray, roll: float, pitch: float, params: FilterParams) -> Aligner:
    """Static samples (level at roll/pitch), one fix, one magnetometer sample."""
    al = Aligner(params, year=YEAR)
    c_bn = C_b_nv(np.array([roll, pitch, 0.0]))
    f_b = c_bn @ np.array([0.0, 0.0, -G])  # specific force at rest
    al.add_gps(0, LLH, np.zeros(3), 3, 1.0, 2.0, 0.2)
    al.add_mag(0, m_b)
    for i in range(1, 300):
        if al.add_imu(i * 10_000, 0.01, np.zeros(3), f_b, np.zeros(3), f_b) is not None:
            break
    assert al.result is not None and al.result.yaw_source == "magnetometer"
    return al


def _truth(scale: float, yaw: float, roll: float, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """True NED field (the WMM's direction, strength times ``scale``) and the body field."""
    intensity, inclination, decl = field(LLH[0], LLH[1], LLH[2], YEAR)
    m_n = np.array(field_ned(intensity * scale, inclination, decl))
    return m_n, C_b_nv(np.array([roll, pitch, yaw])) @ m_n


def test_consistent_field_keeps_the_wmm() -> None:
    p = FilterParams()
    m_n, m_b = _truth(1.0, 0.7, 0.02, -0.01)
    al = _align(m_b + np.array([0.01, -0.005, 0.008]), 0.02, -0.01, p)  # ~3 % hard iron
    intensity, inclination, decl = field(LLH[0], LLH[1], LLH[2], YEAR)
    np.testing.assert_allclose(al.result.x0[MAG_EARTH], field_ned(intensity, inclination, decl), atol=1e-12)
    assert al.earth_field_nis < 2.0


def test_field_contradicting_the_wmm_is_taken_from_the_sample() -> None:
    """Strength 0.7x the WMM's (ERLE copter: 0.31 against 0.46 gauss): the start holds
    the sample's strength and inclination with the WMM declination; with
    ``earth_from_measurement`` off, the WMM's."""
    m_n, m_b = _truth(0.7, -1.2, 0.0, 0.0)
    al = _align(m_b, 0.0, 0.0, FilterParams())
    assert al.earth_field_nis > chi2_ppf(FilterParams().mag.earth_gate, 2)
    np.testing.assert_allclose(al.result.x0[MAG_EARTH], m_n, atol=2e-4)  # level: |m_b|, its inclination
    off = FilterParams()
    off.mag.earth_from_measurement = False
    al2 = _align(m_b, 0.0, 0.0, off)
    assert np.linalg.norm(al2.result.x0[MAG_EARTH]) == pytest.approx(np.linalg.norm(m_n) / 0.7, rel=1e-9)


@pytest.mark.parametrize("measured", [True, False])
def test_start_covariance_matches_a_monte_carlo_of_the_nonlinear_functions(measured: bool) -> None:
    p = FilterParams()
    p.mag.declination_sigma = 0.0  # the WMM declination prior has its own test
    roll, pitch, yaw = 0.03, -0.02, 2.0
    m_n, m_b = _truth(0.7 if measured else 1.0, yaw, roll, pitch)
    al = _align(m_b, roll, pitch, p)
    P = al.result.P0
    decl = p.mag.declination  # set from the WMM by the alignment
    s_b = math.sqrt(P[E_MAG_BIAS.start, E_MAG_BIAS.start])
    s_t = p.init.tilt_sigma
    rng = np.random.default_rng(5)
    n = 20000
    errs = np.zeros((n, 9))  # field (3), yaw, bias (3), tilt (2)
    x = np.zeros(N_NOMINAL)
    for i in range(n):
        b = rng.normal(0.0, s_b, 3)
        e_t = rng.normal(0.0, s_t, 2)
        mb = m_b + b
        r, q = roll + e_t[0], pitch + e_t[1]
        x[ATT] = [r, q, 0.0]
        e_m = levelled_field(mb, r, q, decl) - m_n if measured else np.zeros(3)
        e_y = math.remainder(magnetic_heading(x, mb) + decl - yaw, 2 * math.pi)
        errs[i] = [*e_m, e_y, *(-b), *e_t]
    mc = np.cov(errs.T)
    idx = [E_MAG_EARTH.start, E_MAG_EARTH.start + 1, E_MAG_EARTH.start + 2, E_YAW,
           E_MAG_BIAS.start, E_MAG_BIAS.start + 1, E_MAG_BIAS.start + 2, E_TILT.start, E_TILT.start + 1]
    model = P[np.ix_(idx, idx)].copy()
    # the model adds priors the Monte-Carlo does not draw: earth_sigma^2 on the field
    # (declination, noise) and a yaw variance of at least init.yaw_sigma_mag^2 (the yaw
    # variance itself is therefore not compared)
    model[3, 3] = mc[3, 3]
    if measured:
        model[0:3, 0:3] -= np.eye(3) * p.mag.earth_sigma**2
    else:
        # the WMM field holds no part of the sample: no cross-covariance with anything
        # (model rows 0-2 must be zero off the field block; the block is the WMM prior)
        model[0:3, 0:3] = 0.0
        mc[0:3, :] = 0.0
        mc[:, 0:3] = 0.0
    scale = np.sqrt(np.outer(np.diag(mc) + 1e-30, np.diag(mc) + 1e-30))
    tol = 0.05 * scale + 1e-9  # Monte-Carlo and linearisation error
    bad = np.abs(model - mc) > tol
    assert not bad.any(), f"covariance mismatch at {np.argwhere(bad).tolist()}:\n{model}\n{mc}"
    assert np.linalg.eigvalsh(P).min() > 0.0


def test_wmm_declination_prior_adds_its_information_to_the_field_declination_only() -> None:
    """``mag.declination_sigma``: the earth field's declination variance goes from v to
    1 / (1/v + 1/sigma^2) (information adds), its strength and inclination keep theirs,
    and there is no prior when the declination is not the WMM's."""
    m_n, m_b = _truth(1.0, 0.7, 0.02, -0.01)
    m_b = m_b + np.array([0.01, -0.005, 0.008])
    off, on = FilterParams(), FilterParams()
    off.mag.declination_sigma = 0.0
    on.mag.declination_sigma = 0.02
    P0, P1 = _align(m_b, 0.02, -0.01, off).result.P0, _align(m_b, 0.02, -0.01, on).result.P0
    x0 = _align(m_b, 0.02, -0.01, on).result.x0
    mn, me, md = x0[MAG_EARTH]
    i = E_MAG_EARTH.start
    # gradients of declination, horizontal strength and down component by the field states
    g_dec, g_h, g_d = np.zeros(P0.shape[0]), np.zeros(P0.shape[0]), np.zeros(P0.shape[0])
    g_dec[i:i + 2] = np.array([-me, mn]) / (mn**2 + me**2)
    g_h[i:i + 2] = np.array([mn, me]) / math.hypot(mn, me)
    g_d[i + 2] = 1.0
    v0, v1 = g_dec @ P0 @ g_dec, g_dec @ P1 @ g_dec
    assert math.degrees(math.sqrt(v0)) > 3.0  # earth_sigma alone: a loose declination
    assert v1 == pytest.approx(1.0 / (1.0 / v0 + 1.0 / 0.02**2), rel=1e-9)
    for g in (g_h, g_d):
        assert g @ P1 @ g == pytest.approx(g @ P0 @ g, rel=1e-9)
    assert np.all(np.linalg.eigvalsh(P1) > 0.0)
    # the user's own declination (declination_auto false) gets no WMM prior
    manual = FilterParams()
    manual.mag.declination_auto = False
    manual.mag.declination = 0.05
    manual_off = FilterParams()
    manual_off.mag.declination_auto = False
    manual_off.mag.declination = 0.05
    manual_off.mag.declination_sigma = 0.0
    np.testing.assert_array_equal(_align(m_b, 0.02, -0.01, manual).result.P0,
                                  _align(m_b, 0.02, -0.01, manual_off).result.P0)
