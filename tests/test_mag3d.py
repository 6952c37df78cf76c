"""3-axis magnetometer fusion (strapnav.ekf.aiding.mag) on short simulated flights with
an unknown hard iron, its automatic fallback to heading-only fusion, and the World
Magnetic Model figures it starts from.

The figures the issue asks for (>= 5 seeds, 60 s on, both vehicles) are printed by
``scripts/mag_study.py``; these tests hold one short flight to them with some margin.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from strapnav.ekf.aiding.mag import AFTER_VIOLENT_S, due3, field_consistent, use_3d
from strapnav.ekf.packing import pack
from strapnav.ekf.state import (
    A_AIRBORNE,
    A_LAST_VIOLENT,
    E_MB0,
    FLAG_MAG_3D,
    FLAG_MAG_USED,
    I_PITCH,
    I_ROLL,
    I_VN,
    I_YAW,
    KIND_NAMES,
    MAG_BIAS,
    MAG_EARTH,
    N_AUX,
    N_NOMINAL,
)
from strapnav.geomag import field, field_ned
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sensors import MagSamples
from strapnav.sim import simulate
from strapnav.sim.core import SimErrors
from strapnav.sim.evaluate import score

HARD_IRON_PCT = 8.0
DURATION_S = 100.0
TAKEOFF_S = 16.0  # the multirotor sits still until then (strapnav.sim.profiles)


@pytest.fixture(scope="module")
def flight():  # noqa: ANN201
    return simulate("multirotor", seed=3, duration_s=DURATION_S, imu_rate_hz=100.0,
                    errors=SimErrors(mag_hard_iron_pct=HARD_IRON_PCT))


def _counts(sol, kind: str, t0: float = -math.inf, t1: float = math.inf) -> int:  # noqa: ANN001
    il = sol.innovations
    t = il.t_us * 1e-6
    return int((il.used & il.accepted & (il.kind == KIND_NAMES.index(kind)) & (t >= t0) & (t < t1)).sum())


def test_three_axis_fusion_estimates_yaw_and_hard_iron(flight) -> None:  # noqa: ANN001
    sol = replay(flight.log, FilterParams())
    sc = score(sol, flight.truth, skip_s=45.0)
    assert sc.yaw_rms_deg <= 0.9, f"yaw RMS {sc.yaw_rms_deg:.2f} deg"
    b_true = np.asarray(flight.truth.mag_hard_iron)
    assert np.linalg.norm(b_true) > 0.07 * 0.48  # the hard iron really is there (8 %)
    err = np.linalg.norm(sol.x[-1, MAG_BIAS] - b_true) / np.linalg.norm(b_true)
    assert err <= 0.25, f"bias error {100 * err:.1f} % of |b|"
    # the estimated earth field ends near the simulator's (F 0.48 gauss, I 63 deg, D 3 deg)
    np.testing.assert_allclose(sol.x[-1, MAG_EARTH], flight.truth.mag_field_ned, atol=0.01)
    # heading-only on the ground before takeoff, 3-axis in flight; the flags say which
    assert _counts(sol, "mag", t1=TAKEOFF_S) >= 10 and _counts(sol, "mag3d", t1=TAKEOFF_S) == 0
    assert _counts(sol, "mag3d", t0=TAKEOFF_S + 5) >= 9 * (DURATION_S - TAKEOFF_S - 10)
    assert _counts(sol, "mag", t0=TAKEOFF_S + 5) == 0
    t = sol.t_us * 1e-6
    ground, air = t < TAKEOFF_S, t > TAKEOFF_S + 5
    assert np.any(sol.flags[ground] & FLAG_MAG_USED) and not np.any(sol.flags[ground] & FLAG_MAG_3D)
    # 50 Hz rows, 10 Hz 3-axis updates: about every fifth row carries the bit
    assert np.mean((sol.flags[air] & FLAG_MAG_3D) != 0) > 0.18
    # the field sigma (0.05 gauss, PX4's and ArduPilot's default, sized for real vehicles'
    # motor interference and uncalibrated soft iron) is conservative for the simulator's
    # 0.002 gauss noise: NIS well below its 3 dof, never
    # over-confident; every in-flight 3-axis update passes the gate
    il = sol.innovations
    k3 = il.used & (il.kind == KIND_NAMES.index("mag3d"))
    assert il.nis[k3 & il.accepted].mean() < 1.0
    assert np.all(il.accepted[k3])


def test_calibrated_compass_takes_the_tighter_bias_prior() -> None:
    """A compass the autopilot calibrated (``MagSamples.calibrated``): 1.5 % residual hard
    iron, and a scale that misfits the WMM's field as ALD_0036's does (horizontal axes
    12 % strong, z 5 % weak; measured there: 0.305 against the WMM's 0.264 gauss
    horizontal, 0.332 against 0.351 down). The body-bias prior shrinks from 5 % to 2 %
    of the field. With the 5 % prior the bias takes up part of the scale misfit: its
    error leaves 3 sigma on some rows and ends about 6x the bias; with 2 % (measured
    on this flight: 2.3x) it stays inside 3 sigma on every row, in the compiled
    kernel and in the filterpy engine (which measures the data's profile itself)."""
    f = simulate("multirotor", seed=3, duration_s=DURATION_S, imu_rate_hz=100.0,
                 errors=SimErrors(mag_hard_iron_pct=1.5, mag_soft_iron=(1.12, 1.12, 0.95, 0.0, 0.0, 0.0)))
    calibrated = dataclasses.replace(f.log, mag=dataclasses.replace(f.log.mag, calibrated=True))
    b_true = np.asarray(f.truth.mag_hard_iron)
    f_norm = np.linalg.norm(f.truth.mag_field_ned)
    p = FilterParams()
    res = {}
    for name, log in (("uncalibrated", f.log), ("calibrated", calibrated)):
        sol = replay(log, p)
        err = sol.x[:, MAG_BIAS] - b_true
        z = np.abs(err) / sol.sd[:, E_MB0:E_MB0 + 3]
        res[name] = (sol.sd[0, E_MB0:E_MB0 + 3] / f_norm, z.max(), np.linalg.norm(err[-1]) / np.linalg.norm(b_true))
    # the prior at the first row: the fraction of the field each path asked for (the
    # first row follows one levelling window, so the bias sigma has not moved yet)
    np.testing.assert_allclose(res["uncalibrated"][0], p.mag.bias_sigma_frac, rtol=0.03)
    np.testing.assert_allclose(res["calibrated"][0], p.mag.bias_sigma_frac_calibrated, rtol=0.03)
    assert res["uncalibrated"][1] > 3.0, res  # the failure the tighter prior removes
    assert res["calibrated"][1] < 3.0, res
    assert res["calibrated"][2] < 0.6 * res["uncalibrated"][2], res
    eng = replay(calibrated, p, engine="filterpy", rate_hz=1.0)
    np.testing.assert_allclose(eng.sd[0, E_MB0:E_MB0 + 3] / f_norm, p.mag.bias_sigma_frac_calibrated, rtol=0.03)


def test_heading_only_mode_still_works(flight) -> None:  # noqa: ANN001
    params = FilterParams()
    params.mag.fusion_3d = False
    sol = replay(flight.log, params)
    assert _counts(sol, "mag3d") == 0 and _counts(sol, "mag") > 50
    assert not np.any(sol.flags & FLAG_MAG_3D)
    sc = score(sol, flight.truth, skip_s=45.0)
    assert sc.yaw_rms_deg <= 4.0  # the old, loose heading fusion (issue 9: 2-2.6 deg)


def test_disturbed_field_falls_back_to_heading(flight) -> None:  # noqa: ANN001
    """A field 60 % too strong (0.29 gauss, over the 0.2 gauss strength check) for 15 s
    in flight (a nearby magnet): heading-only fusion over it, 3-axis before and after."""
    mag = flight.log.mag
    t = mag.t_us * 1e-6
    bad = (t >= 50.0) & (t < 65.0)
    fb = mag.field_b.copy()
    fb[bad] *= 1.6
    log = dataclasses.replace(flight.log, mag=MagSamples(mag.t_us, fb, mag.instance, mag.source))
    sol = replay(log, FilterParams())
    assert _counts(sol, "mag3d", 50.5, 65.0) == 0
    assert _counts(sol, "mag3d", 40.0, 50.0) >= 90 and _counts(sol, "mag3d", 66.0, 80.0) >= 120
    # heading fusion of the disturbed field: the gate or the loose sigma keep yaw sane
    sc = score(sol, flight.truth, skip_s=45.0)
    assert sc.yaw_rms_deg <= 3.0


def test_mode_checks() -> None:
    """The automatic mode's rules on a hand-made state: airborne (latched on speed), and
    the norm / inclination checks against the estimated earth field."""
    p = pack(FilterParams())
    x = np.zeros(N_NOMINAL)
    x[I_ROLL], x[I_PITCH], x[I_YAW] = 0.1, -0.2, 1.0
    m_n = np.array(field_ned(0.48, math.radians(63.0), math.radians(3.0)))
    x[MAG_EARTH] = m_n
    x[MAG_BIAS] = [0.02, -0.01, 0.015]
    from strapnav.frames import C_b_nv

    m_b = C_b_nv(x[I_ROLL:I_YAW + 1]) @ m_n + x[MAG_BIAS]
    assert field_consistent(x, m_b, p)
    assert not field_consistent(x, 1.5 * m_b, p)  # 0.24 gauss too strong
    # the same norm, 30 deg more inclined
    tilt = C_b_nv(x[I_ROLL:I_YAW + 1]) @ np.array(field_ned(0.48, math.radians(33.0), math.radians(3.0)))
    assert not field_consistent(x, tilt + x[MAG_BIAS], p)
    aux = np.zeros(N_AUX)
    aux[A_LAST_VIOLENT] = -1e18
    assert not use_3d(x, aux, m_b, 100.0, p)  # on the ground
    x[I_VN] = 2.0
    assert use_3d(x, aux, m_b, 100.0, p) and aux[A_AIRBORNE] == 1.0
    x[I_VN] = 0.0
    assert use_3d(x, aux, m_b, 100.0, p)  # latched: hovering still counts as airborne
    # an impact drops the latch, and moving again within AFTER_VIOLENT_S does not take it
    aux[A_LAST_VIOLENT] = 101.0
    x[I_VN] = 2.0
    assert not use_3d(x, aux, m_b, 101.0 + AFTER_VIOLENT_S - 0.1, p) and aux[A_AIRBORNE] == 0.0
    assert use_3d(x, aux, m_b, 101.0 + AFTER_VIOLENT_S, p)
    # the pipeline asks due3 first (measure3 is not reached during the hold): it drops the
    # latch too, so 3-axis fusion waits for a new takeoff after the hold
    aux[A_AIRBORNE], aux[A_LAST_VIOLENT] = 1.0, 150.0
    assert not due3(151.0, aux, p) and aux[A_AIRBORNE] == 0.0
    x[I_VN] = 0.0
    assert due3(150.0 + AFTER_VIOLENT_S, aux, p) and not use_3d(x, aux, m_b, 150.0 + AFTER_VIOLENT_S, p)
    x[I_VN] = 2.0
    p_off = pack(dataclasses.replace(FilterParams(), mag=dataclasses.replace(FilterParams().mag, fusion_3d=False)))
    assert not use_3d(x, aux, m_b, 200.0, p_off)


def test_world_magnetic_model_field() -> None:
    """Zurich (the simulator's origin) in 2025: the WMM gives about F 0.48 gauss,
    inclination 63.5 deg, declination 3.4 deg (NOAA calculator, WMM2025)."""
    f, inc, dec = field(math.radians(47.3977), math.radians(8.5456), 488.0, 2025.0)
    assert f == pytest.approx(0.482, abs=0.005)
    assert math.degrees(inc) == pytest.approx(63.5, abs=0.5)
    assert math.degrees(dec) == pytest.approx(3.4, abs=0.5)
    n, e, d = field_ned(f, inc, dec)
    assert math.hypot(n, e, d) == pytest.approx(f, rel=1e-12)
    assert math.degrees(math.atan2(e, n)) == pytest.approx(math.degrees(dec), abs=1e-9)


def test_streamed_sample_events_equal_the_log_path() -> None:
    """``events_at`` (one streamed sample, built directly) gives ``events_from``'s rows
    for that sample: both sources, or none for a non-finite or zero field."""
    from strapnav.ekf.aiding import mag as mag_source

    rng = np.random.default_rng(5)
    samples = [rng.normal(0, 0.3, 3) for _ in range(20)]
    samples += [np.array([np.nan, 0.1, 0.2]), np.array([0.2, np.inf, 0.1]), np.zeros(3), np.array([1e-4, 0, 0])]
    n_empty = 0
    for k, m in enumerate(samples):
        t = 1_000_000 + 20_000 * k
        got = mag_source.events_at(t, m)
        ref = mag_source.events_from(np.array([t], np.int64), m.reshape(1, 3))
        n_empty += len(ref) == 0
        assert len(got) == len(ref) in (0, 2)
        for f in ("kind", "t_us", "z", "r", "dim", "t_arr"):
            a, b = getattr(got, f), getattr(ref, f)
            assert a.dtype == b.dtype and a.shape == b.shape, f
            np.testing.assert_array_equal(a, b, err_msg=f)
    assert n_empty == 4
