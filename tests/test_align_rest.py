"""Levelling, gyro bias and the accelerometer's z bias at rest (:mod:`strapnav.ekf.align`),
on simulated flights with truth: a take-off run is not mistaken for rest, and the
biases measured at rest start the filter with a 1-sigma that matches their error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.ekf.state import BA, BG, E_BA, E_BG, I_PITCH, I_ROLL
from strapnav.params import FilterParams
from strapnav.pipeline.replay import replay
from strapnav.sim import simulate


def _start(scenario: str, seed: int, duration_s: float, params: FilterParams | None = None):  # noqa: ANN202
    r = simulate(scenario, seed=seed, duration_s=duration_s, imu_rate_hz=100.0, with_mag=False)
    sol = replay(r.log, params or FilterParams(), rate_hz=10.0)
    k = int(np.searchsorted(r.truth.t_us, sol.init.t_us))
    return r.truth, k, sol.init


def test_take_off_run_is_not_levelled_as_rest() -> None:
    """Fixed wing, seed 0: at rest for ~11 s, then a straight take-off run accelerating
    to 2.5 m/s^2, aligned from the GSF at ~14 s. The accelerometer's norm barely moves
    in the run (+0.3 m/s^2), so an IMU-only rest test levels on the acceleration and
    starts the filter with the pitch ~10 deg off; with the GPS velocity in the test the
    last levelling is from before the run."""
    truth, k, init = _start("fixedwing", 0, 20.0)
    assert init.yaw_source == "gsf"
    t_start = (init.t_us - truth.t_us[0]) * 1e-6
    assert 12.0 < t_start < 16.0  # in the run
    assert float(np.hypot(*truth.vel_ned[k, :2])) > 1.0
    pitch_err = math.degrees(init.x0[I_PITCH] - truth.euler[k, 1])
    roll_err = math.degrees(init.x0[I_ROLL] - truth.euler[k, 0])
    assert abs(pitch_err) < 5.0 and abs(roll_err) < 3.0



def test_slow_start_of_the_run_is_rolled_back_out_of_the_tilt() -> None:
    """The take-off run starts slowly (jerk-limited): for a second or two the speed stays
    under the rest test's 0.5 m/s and the GPS acceleration under its 0.3 m/s^2, so the
    last "static" windows hold up to ~0.5 m/s^2 of forward acceleration, and a levelling
    from them is a/g (up to 3 deg) off in pitch. At the first sample in motion the tilt
    is taken from the spell's levelling two windows before its last, carried on by the
    gyro. Start pitch errors over seeds 0-4 were 1.0-3.4 deg, all positive (the run's
    direction); they are now within the accelerometer-bias share of a rest levelling."""
    errs = []
    for seed in range(5):
        truth, k, init = _start("fixedwing", seed, 20.0)
        assert init.yaw_source == "gsf" and init.static_start
        errs.append(math.degrees(init.x0[I_PITCH] - truth.euler[k, 1]))
    errs = np.array(errs)
    assert np.all(np.abs(errs) < 1.2), errs
    assert abs(np.mean(errs)) < 0.6, errs  # no systematic tilt towards the run

@pytest.mark.parametrize(("scenario", "seed"), [("multirotor", 1), ("fixedwing", 2)])
def test_gyro_bias_from_rest_has_an_honest_sigma(scenario: str, seed: int) -> None:
    """Both vehicles wait at rest before moving: the initial gyro bias is the mean over
    the rest (not one 1-s window), its 1-sigma follows from the simulator's white noise
    over that time (well under the 10 mrad/s of a start in motion), and the error is
    within 3 sigma on every axis."""
    truth, k, init = _start(scenario, seed, 35.0 if scenario == "multirotor" else 16.0)
    sd = np.sqrt(np.diag(init.P0)[E_BG])
    err = init.x0[BG] - truth.gyro_bias[k]
    assert np.all(sd < 0.003)
    assert np.all(np.abs(err) <= 3.0 * sd)


@pytest.mark.parametrize(("scenario", "seed"), [("multirotor", 1), ("fixedwing", 0)])
def test_z_accelerometer_bias_from_rest_has_an_honest_sigma(scenario: str, seed: int) -> None:
    """The spell's mean specific force against WGS84 normal gravity measures the bias
    along the vertical (the simulator's biases are 0.1 m/s^2 1-sigma per axis, constant
    but for a small walk): the filter starts with a z bias within 3 sigma of the truth
    and at most half the prior's error, with a 1-sigma under 0.04 m/s^2 (the default
    floor 0.03 for how the bias moves from rest to flight; the prior is 0.2), while x
    and y keep nearly their prior (level at rest, they are not seen). The simulator
    has no warm-up: with a floor of 0.005 the 1-sigma is under 0.015 (measured
    0.011-0.013) and still covers the error. With ``init.accel_bias_sigma_static`` 0
    it is not made."""
    dur = 35.0 if scenario == "multirotor" else 16.0
    for floor, sd_max in ((FilterParams().init.accel_bias_sigma_static, 0.04), (0.005, 0.015)):
        p = FilterParams()
        p.init.accel_bias_sigma_static = floor
        truth, k, init = _start(scenario, seed, dur, p)
        sd = np.sqrt(np.diag(init.P0)[E_BA])
        err = init.x0[BA] - truth.accel_bias[k]
        sd_x, sd_y, sd_z = sd
        err_z = err[-1]
        assert sd_z < sd_max and abs(err_z) <= 3.0 * sd_z, (floor, err, sd)
        assert abs(err_z) < 0.5 * abs(truth.accel_bias[k, -1])  # better than the prior's 0
        assert min(sd_x, sd_y) > 0.15
    off = FilterParams()
    off.init.accel_bias_sigma_static = 0.0
    _, _, init0 = _start(scenario, seed, dur, off)
    assert np.all(init0.x0[BA] == 0.0)
    np.testing.assert_allclose(np.sqrt(np.diag(init0.P0)[E_BA]), off.init.accel_bias_sigma)


def test_z_bias_from_rest_lets_the_climb_out_show_the_x_bias() -> None:
    """Fixed wing without magnetometer, seed 0 (biases x +0.14, z +0.07 m/s^2): the
    filter starts in the take-off run, after the rest. Knowing the z bias from the
    rest, the climb-out's pitch-up (2 -> 12 deg) shows the x bias in the vertical
    channel, and with it the pitch. Pitch RMS from 15 s after the run passes 1 m/s to the
    end: 0.37 deg with the default floor (0.03 m/s^2), 0.28 with 0.005, 0.48 without the
    rest measurement. Roll waits for the first bank."""
    r = simulate("fixedwing", seed=0, duration_s=150.0, imu_rate_hz=100.0, with_mag=False)
    t_true = (r.truth.t_us - r.truth.t_us[0]) * 1e-6
    start = t_true[np.argmax(np.hypot(*r.truth.vel_ned[:, :2].T) > 1.0)] + 15.0
    rms = []
    for floor in (FilterParams().init.accel_bias_sigma_static, 0.005, 0.0):
        p = FilterParams()
        p.init.accel_bias_sigma_static = floor
        sol = replay(r.log, p, rate_hz=10.0)
        t = (sol.t_us - r.truth.t_us[0]) * 1e-6
        e = np.degrees(sol.euler[:, 1] - np.interp(t, t_true, r.truth.euler[:, 1]))[t >= start]
        rms.append(float(np.sqrt(np.mean(e**2))))
    default, tight, off = rms
    assert off > 0.4 and default < 0.85 * off and tight < 0.32 and tight < default, rms


def test_z_bias_on_a_tilted_rest_is_taken_along_the_measured_gravity() -> None:
    """A vehicle at rest on a slope (roll 15 deg, pitch -6 deg, as the ERLE plane's
    log sits), at latitude 45 deg on the ellipsoid, whose accelerometer has a bias of
    (0.05, -0.08, 0.30) m/s^2 and white noise. The rest measures the bias along the
    measured gravity direction u only: the start's u . b is within 3 sigma of the true
    one, and with its tilt from the levelling the start state explains the rest's mean
    specific force, f = R_b/nv (0, 0, -g) + b, to the noise of the mean. g is WGS84
    normal gravity at 45 deg, 9.8061992 m/s^2 (NIMA TR8350.2, table 3.4), not the code's."""
    from strapnav.ekf.align import Aligner
    from strapnav.ekf.state import ATT
    from strapnav.frames import C_b_nv

    rng = np.random.default_rng(7)
    rate, g45 = 100.0, 9.8061992
    euler = np.radians([15.0, -6.0, 40.0])
    bias = np.array([0.05, -0.08, 0.30])
    f_true = C_b_nv(euler) @ np.array([0.0, 0.0, -g45])
    p = FilterParams()
    p.mag.use = False
    llh = np.array([math.radians(45.0), math.radians(7.0), 0.0])
    al = Aligner(p, max_wait_s=12.0)
    n = int(20.0 * rate)
    acc = f_true + bias + rng.normal(0.0, 0.05, (n, 3))
    gyr = rng.normal(0.0, 0.003, (n, 3))
    init = None
    for i in range(n):
        t_us = 1_000_000 + int(i * 1e6 / rate)
        if i % 20 == 0:
            al.add_gps(t_us, llh, np.zeros(3), 3, 1.0, 2.0, 0.1)
        init = al.add_imu(t_us, 1.0 / rate, gyr[i], acc[i], gyr[i], acc[i])
        if init is not None:
            break
    assert init is not None and init.yaw_source == "none" and init.static_start
    u = (f_true + bias) / np.linalg.norm(f_true + bias)
    b0 = init.x0[BA]
    sd_u = math.sqrt(u @ init.P0[E_BA, E_BA] @ u)
    assert sd_u < 0.04 and abs(u @ (b0 - bias)) <= 3.0 * sd_u, (u @ b0, u @ bias, sd_u)
    # the bias the rest does not see, across u, stays at the prior's 0 (the levelling
    # took it as tilt): b0 lies along u (the measured u, which differs from the true one
    # by the noise of the mean, ~1e-4)
    assert np.linalg.norm(b0 - (u @ b0) * u) < 5e-4
    f_start = C_b_nv(init.x0[ATT]) @ np.array([0.0, 0.0, -g45]) + b0
    f_mean = acc[: int((init.t_us - 1_000_000) * rate * 1e-6)].mean(axis=0)
    assert np.linalg.norm(f_start - f_mean) < 0.02, (f_start, f_mean)


def test_compiled_rest_test_agrees_with_numpy_and_with_its_definition() -> None:
    """The aligner runs the IMU half of its rest test compiled (numba loops) at every
    sample; the numpy version is the readable reference. Both give the same verdict on
    windows built to lie on either side of each threshold (a block's mean rate, the
    norm's scatter, a low-rate window's single sample, NaN, a length that is not a
    multiple of the block count), and that verdict is the one the thresholds define."""
    from strapnav.ekf.align import STILL_BLOCKS, STILL_RATE_SAMPLE
    from strapnav.ekf.rest import (
        STILL_ACCEL_STD,
        STILL_RATE,
        _imu_window_static_compiled,
        imu_window_static_reference,
    )

    rng = np.random.default_rng(5)
    g = np.array([0.0, 0.0, -9.81])
    args = (STILL_BLOCKS, STILL_RATE, STILL_RATE_SAMPLE, STILL_ACCEL_STD)
    cases: list[tuple[np.ndarray, np.ndarray, bool]] = []
    for n in (203, 200, 7):  # 3 samples before the first block; exact; under STILL_BLOCKS
        acc = g + 0.01 * rng.standard_normal((n, 3))
        gyr = 0.002 * rng.standard_normal((n, 3))
        cases.append((acc, gyr, True))
        top = STILL_RATE if n >= STILL_BLOCKS else STILL_RATE_SAMPLE
        k = n // STILL_BLOCKS if n >= STILL_BLOCKS else 1
        for rate, static in ((0.9 * top, True), (1.1 * top, False)):
            burst = gyr.copy()
            burst[n - k:, 2] = rate  # the newest block (or sample) turns at `rate`
            cases.append((acc, burst, static))
        for sd, static in ((0.9 * STILL_ACCEL_STD, True), (1.1 * STILL_ACCEL_STD, False)):
            shake = acc.copy()
            wobble = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
            shake[:, 2] = -9.81 + sd * (wobble - wobble.mean()) / np.std(wobble)  # norm's 1-sigma: sd
            cases.append((shake, gyr, static))
        nan = acc.copy()
        nan[n // 2, 0] = np.nan
        cases.append((nan, gyr, False))
    # a block over the threshold hidden among the oldest samples left out: still static
    acc, gyr = g + np.zeros((203, 3)), np.zeros((203, 3))
    gyr[:3, 2] = 1.0
    cases.append((acc, gyr, True))
    cases.append((np.zeros((0, 3)), np.zeros((0, 3)), False))
    for i, (acc, gyr, expected) in enumerate(cases):
        ref = imu_window_static_reference(acc, gyr, *args)
        got = _imu_window_static_compiled(np.ascontiguousarray(acc), np.ascontiguousarray(gyr), *args)
        assert ref == expected, f"case {i}: numpy says {ref}, the definition {expected}"
        assert got == ref, f"case {i}: compiled {got}, numpy {ref}"
    # and on random windows near both thresholds at once
    verdicts = []
    for _ in range(300):
        n = int(rng.integers(1, 260))
        acc = g + rng.uniform(0.2, 0.8) * rng.standard_normal((n, 3))
        gyr = rng.uniform(0.0, 0.03) * rng.standard_normal((n, 3)) + rng.uniform(-0.04, 0.04, 3)
        verdicts.append(imu_window_static_reference(acc, gyr, *args))
        assert _imu_window_static_compiled(acc, gyr, *args) == verdicts[-1]
    assert 0.2 < np.mean(verdicts) < 0.8  # both verdicts were exercised
