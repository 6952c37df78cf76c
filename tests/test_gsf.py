"""EKF-GSF yaw estimator (strapnav.ekf.gsf).

* step functions against independent computations: the Kalman update, the
  Gaussian-sum weights (scipy's multivariate normal) and the composite yaw/variance;
  the covariance prediction against a finite-difference Jacobian of the prediction;
* the AHRS tilt source: recovers a known tilt from a wrong start, and learns the gyro
  bias at rest (the yaw then does not drift; without it, it does); holds through a
  GPS outage;
* simulated flights with no magnetometer (truth from the simulator): yaw within 5 deg
  of truth within 15 s of the first manoeuvre, error within 3σ after convergence, a
  large σ at rest; multirotor and fixed wing in wind;
* the streaming class and the compiled runner agree, and so does the plain-Python
  path (STRAPNAV_NO_NUMBA=1);
* real copter logs: once converged, the GSF yaw (no magnetometer) agrees with the
  autopilot's own (magnetometer-aided) yaw to a few degrees.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from conftest import shared_log
from strapnav.ekf import gsf
from strapnav.ekf.gsf import (
    H_SIZE,
    H_STARTED,
    H_TILT_OK,
    M_BG,
    M_P,
    M_R,
    M_SIZE,
    M_VE,
    M_VN,
    M_W,
    M_YAW,
    YawGsf,
    gsf_config,
    gsf_fuse_velocity,
    gsf_new,
    gsf_predict,
    gsf_reset,
    gsf_reset_settle,
    gsf_step,
    gsf_yaw,
    run_gsf,
    run_gsf_log,
)
from strapnav.sim import simulate

G = 9.80665


def rz(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def ry(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rx(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _bank(yaws, vel, pvar, weights, tilt=(0.0, 0.0)):  # noqa: ANN001, ANN202
    """A started bank with the given model yaws, velocities, covariances and weights."""
    n = len(yaws)
    s = gsf_new(n)
    s[H_TILT_OK] = s[H_STARTED] = 1.0
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        s[o + M_R : o + M_R + 9] = (rz(yaws[k]) @ ry(tilt[1]) @ rx(tilt[0])).ravel()
        s[o + M_VN], s[o + M_VE], s[o + M_YAW] = vel[k][0], vel[k][1], yaws[k]
        s[o + M_P : o + M_P + 9] = np.asarray(pvar[k]).ravel()
        s[o + M_W] = weights[k]
    return s


def _block(s: np.ndarray, k: int, name: int, size: int = 1) -> np.ndarray:
    o = H_SIZE + k * M_SIZE + name
    return s[o : o + size].copy()


def _yaw(s: np.ndarray, k: int) -> float:
    """A model's current yaw: Z-Y-X yaw of its attitude matrix."""
    r = _block(s, k, M_R, 9).reshape(3, 3)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def test_velocity_fusion_is_a_kalman_update_with_gaussian_sum_weights():
    rng = np.random.default_rng(1)
    n = 5
    yaws = [-2.5, -1.2, 0.1, 1.3, 2.6]
    vel = [(3.0 + 0.3 * k, -1.0 + 0.2 * k) for k in range(n)]
    pvar = []
    for _ in range(n):
        a = rng.normal(size=(3, 3)) * 0.3
        pvar.append(a @ a.T + np.diag([0.2, 0.25, 0.3]))
    w0 = np.array([0.1, 0.3, 0.2, 0.25, 0.15])
    s = _bank(yaws, vel, pvar, w0)
    z, r = np.array([3.5, -0.6]), 0.3**2
    cfg = gsf_config()
    assert gsf_fuse_velocity(s, cfg, 10.0, z[0], z[1], r)
    h = np.hstack([np.eye(2), np.zeros((2, 1))])
    dens = np.empty(n)
    for k in range(n):
        xm = np.array([*vel[k], yaws[k]])  # one model's [vN, vE, yaw]
        p = pvar[k]
        sm = h @ p @ h.T + r * np.eye(2)
        kg = p @ h.T @ np.linalg.inv(sm)
        y = z - xm[:2]
        assert y @ np.linalg.solve(sm, y) < 25.0  # no innovation clipping in this case
        x_new = xm + kg @ y
        p_new = (np.eye(3) - kg @ h) @ p
        np.testing.assert_allclose(_block(s, k, M_VN, 3)[:2], x_new[:2], atol=1e-12)
        assert wrap(_block(s, k, M_YAW)[0] - x_new[2]) == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(_block(s, k, M_P, 9).reshape(3, 3), p_new, atol=1e-12)
        # the attitude turned with the yaw state (about down, tilt kept)
        rm = _block(s, k, M_R, 9).reshape(3, 3)
        np.testing.assert_allclose(rm, rz(x_new[2]), atol=1e-12)
        dens[k] = multivariate_normal(mean=np.zeros(2), cov=sm).pdf(y)
    w = w0 * dens / np.sum(w0 * dens)
    assert w.min() > 1e-5  # floor not active
    np.testing.assert_allclose([_block(s, k, M_W)[0] for k in range(n)], w, rtol=1e-10)
    # composite: circular weighted mean and weighted variance incl. the spread
    ys = np.array([wrap(np.array([*vel[k], yaws[k]])[2] + 0.0) for k in range(n)])
    ys = np.array([_block(s, k, M_YAW)[0] for k in range(n)])
    yaw = np.arctan2(np.sum(w * np.sin(ys)), np.sum(w * np.cos(ys)))
    pyy = np.array([_block(s, k, M_P, 9)[8] for k in range(n)])
    var = np.sum(w * (pyy + wrap(ys - yaw) ** 2))
    got_yaw, got_sd = gsf_yaw(s)
    assert got_yaw == pytest.approx(yaw, abs=1e-12)
    assert got_sd == pytest.approx(np.sqrt(var), rel=1e-12)


def test_large_innovations_are_clipped_and_weights_floored():
    n = 5
    yaws = np.linspace(-2.4, 2.4, n)
    p = [np.diag([0.1, 0.1, 0.2])] * n
    s = _bank(yaws, [(0.0, 0.0)] * n, p, [0.2] * n)
    z = np.array([30.0, 0.0])  # 30 m/s off: NIS ~ 4500 for every model
    before = _block(s, 0, M_VN, 2)
    assert gsf_fuse_velocity(s, gsf_config(), 1.0, z[0], z[1], 0.09)
    sm = 0.1 + 0.09
    step = np.linalg.norm(_block(s, 0, M_VN, 2) - before)
    # 5-sigma clip: the state moves by K * (5 sqrt(S)) along the innovation
    assert step == pytest.approx(0.1 / sm * 5.0 * np.sqrt(sm), rel=1e-9)
    w = np.array([_block(s, k, M_W)[0] for k in range(n)])
    assert w.sum() == pytest.approx(1.0) and np.all(w >= 1e-5 / (1 + 5e-5))
    # bad inputs are refused and change nothing
    s2 = s.copy()
    assert not gsf_fuse_velocity(s2, gsf_config(), 2.0, np.nan, 0.0, 0.09)
    np.testing.assert_array_equal(s2, s)


def test_covariance_prediction_matches_finite_difference_jacobian():
    n = 3
    yaws = [0.4, 2.0, -1.9]
    pvar = [np.array([[0.3, 0.05, 0.02], [0.05, 0.4, -0.03], [0.02, -0.03, 0.2]])] * n
    s = _bank(yaws, [(1.0, 2.0)] * n, pvar, [1 / 3] * n, tilt=(0.1, -0.05))
    cfg = gsf_config(tilt_gain=0.0, bias_gain=0.0, still_tau_s=0.0)  # AHRS = pure gyro
    gyro = np.array([0.01, -0.02, 0.3])
    accel = np.array([2.0, -1.0, -9.5])
    dt = 0.01

    def pred(yaw0: float) -> np.ndarray:
        t = _bank([yaw0], [(1.0, 2.0)], [pvar[0]], [1.0], tilt=(0.1, -0.05))
        t[gsf.H_ACC : gsf.H_ACC + 3] = accel
        gsf_predict(t, cfg, dt, gyro, accel)
        return np.array([_block(t, 0, M_VN)[0], _block(t, 0, M_VE)[0], _yaw(t, 0)])

    s[gsf.H_ACC : gsf.H_ACC + 3] = accel
    gsf_predict(s, cfg, dt, gyro, accel)
    for k in range(n):
        eps = 1e-6
        f = np.eye(3)
        f[:, 2] = wrap(pred(yaws[k] + eps) - pred(yaws[k] - eps)) / (2 * eps)
        q = np.diag([0.3**2 * dt, 0.3**2 * dt, 0.02**2 * dt])
        np.testing.assert_allclose(_block(s, k, M_P, 9).reshape(3, 3), f @ pvar[k] @ f.T + q, atol=1e-8)
        # velocity: v + (R dv)_NE with the attitude at the start of the step (gyro-only AHRS)
        r0 = rz(yaws[k]) @ ry(-0.05) @ rx(0.1)
        np.testing.assert_allclose(_block(s, k, M_VN, 2), np.array([1.0, 2.0]) + (r0 @ accel * dt)[:2], atol=2e-4)
    # the gyro integration is exact: level, 1 s at 0.3 rad/s about z turns the yaw by 0.3
    t = _bank([0.0], [(0.0, 0.0)], [np.eye(3)], [1.0])
    for _ in range(100):
        gsf_predict(t, cfg, 0.01, np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -G]))
    assert _yaw(t, 0) == pytest.approx(0.3, abs=1e-12)


def _static_run(seconds: float, tilt: tuple[float, float], gyro_bias: np.ndarray, cfg: np.ndarray,
                roll_kick: float = 0.0) -> tuple[YawGsf, list[float]]:  # fmt: skip
    """Vehicle at rest with a known tilt; GPS says zero velocity at 5 Hz."""
    c_nb = ry(tilt[1]) @ rx(tilt[0])
    f_b = c_nb.T @ np.array([0.0, 0.0, -G])
    est = YawGsf(cfg=cfg)
    errs = []
    for i in range(int(seconds * 100)):
        est.predict(0.01, gyro_bias, f_b)
        if i % 20 == 0:
            est.fuse_velocity(i * 10_000, 0.0, 0.0, 0.01)
        if i == 10 and roll_kick:  # after alignment, knock every model's roll off
            for k in range(est.n_models):
                o = H_SIZE + k * M_SIZE + M_R
                est.state[o : o + 9] = (est.attitude(k) @ rx(roll_kick)).ravel()
        r = est.attitude(0)
        down_b = r[2]
        errs.append(float(np.degrees(np.arccos(np.clip(down_b @ (-f_b / G), -1, 1)))))
    return est, errs


def test_ahrs_recovers_tilt_and_learns_gyro_bias_at_rest():
    # a 10 deg roll error decays with the tilt gain (0.2 1/s: ~e^-1 after 5 s); the
    # gyro-bias integrator (0.04 1/s) adds a slow mode (~20 s) to the tail
    _, errs = _static_run(60.0, (np.radians(5), np.radians(-3)), np.zeros(3), gsf_config(still_tau_s=0.0),
                          roll_kick=np.radians(10))  # fmt: skip
    assert errs[5] < 0.01  # aligned from the accelerometer at the start
    assert 9.0 < errs[11] < 10.5
    assert 2.0 < errs[511] < 6.0
    assert errs[3011] < 1.5 and errs[-1] < 0.4
    # gyro bias at rest: learnt, so the yaw holds; without, it drifts by bias_z * t
    bias = np.array([0.01, -0.02, 0.005])
    est, errs = _static_run(60.0, (np.radians(2), 0.0), bias, gsf_config())
    np.testing.assert_allclose(est.state[H_SIZE + M_BG : H_SIZE + M_BG + 3], bias, atol=1e-6)
    # learnt from the first still GPS interval on (0.2-0.4 s of the 0.02 rad/s bias
    # unlearnt tilt the AHRS by ~0.5 deg; the tilt gain takes it back within ~5 s)
    assert max(errs[1000:]) < 0.05
    yaws = est.model_yaws
    est2, _ = _static_run(60.0, (np.radians(2), 0.0), bias, gsf_config(still_tau_s=0.0))
    drift = np.degrees(wrap(est2.model_yaws - yaws))
    assert np.all(np.abs(drift) > 10.0)  # 0.005 rad/s for ~60 s = 17 deg
    # at rest the yaw is unobservable: the weights stay equal, σ huge, not ready
    np.testing.assert_allclose(est.weights, 0.2, atol=1e-6)
    assert np.degrees(est.yaw_sd) > 90.0 and not est.ready


def _tumble_then_rest(settle: bool) -> tuple[YawGsf, float, float, float]:
    """A bank reset at a violent sample, then 0.6 s more of a roll at 300 deg/s whose
    gyro reads 40 % short (a tumble sampled too slowly), then 30 s at rest lying at
    the roll it ended in, GPS velocity zero at 5 Hz. Returns the bank, its tilt error
    [deg] 1 s into the rest and at the end, and the time it aligned its tilt [s]."""
    est = YawGsf(cfg=gsf_config())
    (gsf_reset_settle if settle else gsf_reset)(est.state)
    dt, rate, roll, t_tilt, err1 = 0.01, np.radians(300.0), 0.0, np.nan, np.nan

    def tilt_error() -> float:
        down_b = est.attitude(0)[2]
        return float(np.degrees(np.arccos(np.clip(down_b @ (-f_b / G), -1.0, 1.0)))) if est.tilt_aligned else np.nan

    for i in range(int(30.6 / dt)):
        t = i * dt
        w = rate if t < 0.6 else 0.0
        roll += w * dt
        f_b = rx(roll).T @ np.array([0.0, 0.0, -G])
        est.predict(dt, np.array([0.6 * w, 0.0, 0.0]), f_b)
        if i % 20 == 0:
            est.fuse_velocity(int(t * 1e6), 0.0, 0.0, 0.01)
        if est.tilt_aligned and np.isnan(t_tilt):
            t_tilt = t
        if i == 160:
            err1 = tilt_error()
    return est, err1, tilt_error(), t_tilt


def test_after_a_violent_sample_the_tilt_waits_for_the_vehicle_to_settle():
    """After a tumble the first sample near 1 g may come mid-roll, with rates the IMU
    did not sample well; a tilt aligned there is far off, and every model reads
    g sin(error) as horizontal acceleration until the tilt gain (0.2 1/s) has taken it
    back: on DKLA's crash, where the vehicle still slid at 1 m/s, the bank grew ready
    with 2 deg at rest while up to 160 deg off. gsf_reset_settle waits for 2 s of steady
    rest, so the tilt is right from the start, and at rest the yaw stays unknown."""
    est, err1, err, t_tilt = _tumble_then_rest(settle=True)
    # the spin ends at 0.6 s; then the low-passed force returns to 1 g, and 2 s of rest
    assert 2.6 <= t_tilt <= 4.0
    assert np.isnan(err1) and err < 0.01
    assert np.degrees(est.yaw_sd) > 90.0 and not est.ready
    # a plain reset aligns mid-roll: far off as the rest begins
    _, err1, _, t_tilt = _tumble_then_rest(settle=False)
    assert t_tilt < 0.1 and err1 > 20.0


def first_manoeuvre(truth) -> float:  # noqa: ANN001
    """Start of the first 2 s with horizontal acceleration >= 1 m/s^2 (from truth)."""
    t = (truth.t_us - truth.t_us[0]) * 1e-6
    a = np.linalg.norm(np.gradient(truth.vel_ned[:, :2], t, axis=0), axis=1)
    n2 = int(round(2.0 / (t[1] - t[0])))
    run = np.convolve((a >= 1.0).astype(float), np.ones(n2), mode="valid")
    return float(t[np.nonzero(run >= n2)[0][0]])



def test_rest_gyro_bias_is_the_plain_mean_of_a_noisy_gyro():
    """A vibrating airframe at rest: gyro noise (0.03 rad/s per sample) of the order of
    the rest test's rate limit (3 deg/s = 0.052 rad/s). The bank's bias must be the
    gyro's mean over the rest, as the rest test is on each GPS interval's mean; a test
    on each sample keeps only the samples nearer zero and shrinks the bias (by ~40 %
    here: about 3 mrad/s off on the 8 mrad/s axis)."""
    rng = np.random.default_rng(7)
    bias = np.array([0.008, -0.006, 0.004])
    f_b = np.array([0.0, 0.0, -G])
    n = 3000  # 30 s at 100 Hz
    gyro = bias + 0.03 * rng.standard_normal((n, 3))
    est = YawGsf()
    for i in range(n):
        est.predict(0.01, gyro[i], f_b)
        if i % 20 == 19:  # GPS at 5 Hz says the vehicle stands still
            est.fuse_velocity((i + 1) * 10_000, 0.0, 0.0, 0.01)
    learnt = est.state[H_SIZE + M_BG : H_SIZE + M_BG + 3]
    # the mean over the accepted span, ~0.55 mrad/s noise per axis: within 2 mrad/s
    np.testing.assert_allclose(learnt, bias, atol=0.002)
    # and close to the sample mean of what it saw (it skips at most the first intervals)
    np.testing.assert_allclose(learnt, gyro[100:].mean(axis=0), atol=0.0005)
    assert est.state[gsf.H_NSTILL] > 0.9 * n

@pytest.mark.parametrize(
    "scenario, seed, duration, wind, min_dt",
    [("multirotor", 4, 50.0, (0.0, 0.0), 0.0), ("fixedwing", 3, 40.0, (3.0, -6.0), 0.02)],
)
def test_yaw_without_magnetometer_on_simulated_flights(scenario, seed, duration, wind, min_dt):  # noqa: ANN001
    res = simulate(scenario, seed=seed, duration_s=duration, imu_rate_hz=100.0, with_mag=False,
                   with_baro=False, wind_ne=wind)  # fmt: skip
    tr = res.truth
    trk = run_gsf_log(res.log, min_dt_s=min_dt)  # the fixed wing's bank at 50 Hz
    np.testing.assert_array_equal(trk.t_us, tr.t_us)
    t = (tr.t_us - tr.t_us[0]) * 1e-6
    err = np.degrees(wrap(trk.yaw - tr.euler[:, 2]))
    sd = np.degrees(trk.yaw_sd)
    tm = first_manoeuvre(tr)
    assert tm < duration - 20.0
    # at rest before the manoeuvre yaw is unobservable: a large σ, not ready
    rest = (t > 3.0) & (t < min(tm, 10.0))
    assert rest.sum() > 200
    assert sd[rest].min() > 60.0 and not trk.ready[rest].any()
    assert np.isnan(trk.yaw[0]) and np.isinf(trk.yaw_sd[0])  # before the first GPS velocity
    # within 15 s of the first manoeuvre: within 5 deg of truth, and it stays there
    late = t >= tm + 15.0
    assert np.abs(err[late]).max() < 5.0, np.abs(err[late]).max()
    ready = np.nonzero(trk.ready)[0]
    assert ready.size and t[ready[0]] <= tm + 15.0
    # σ tells the truth after convergence: every error within 3σ
    after = slice(ready[0], None)
    assert np.all(np.abs(err[after]) < 3.0 * sd[after])
    assert np.median(sd[late]) < 6.0  # and σ is not uselessly wide


def test_gps_outage_holds_yaw_and_recovers():
    """30 s without GPS during the figure eight: the AHRS holds tilt on the gyro, the
    velocity states restart from the first fix after it, yaw and σ stay honest."""
    res = simulate("multirotor", seed=2, duration_s=110.0, imu_rate_hz=100.0, with_mag=False, with_baro=False,
                   outage=(60.0, 90.0))  # fmt: skip
    tr = res.truth
    trk = run_gsf_log(res.log)
    t = (tr.t_us - tr.t_us[0]) * 1e-6
    err = np.degrees(wrap(trk.yaw - tr.euler[:, 2]))
    sd = np.degrees(trk.yaw_sd)
    after = t > 45.0
    assert np.abs(err[after]).max() < 5.0
    assert np.all(np.abs(err[after]) < 3.0 * sd[after])
    # σ grows while yaw is unobserved, and shrinks again after GPS returns
    i60, i89, i105 = (np.searchsorted(t, x) for x in (60.0, 89.0, 105.0))
    assert sd[i89] > sd[i60] + 2.0 and sd[i105] < sd[i89] - 2.0


def test_gps_acceleration_compensation_keeps_the_tilt_in_turns():
    """Fixed wing at 25-35 deg bank: the best model's roll/pitch against truth."""
    res = simulate("fixedwing", seed=1, duration_s=110.0, imu_rate_hz=50.0, with_mag=False, with_baro=False)
    tr = res.truth
    from strapnav.ekf.aiding.gps import velocity as gps_velocity
    from strapnav.ekf.events import imu_increments

    dt, gyro, accel = imu_increments(res.log.imu)
    z, _ = gps_velocity(res.log.gps)
    worst = {}
    for comp in (True, False):
        est = YawGsf(cfg=gsf_config(gps_acc_compensation=comp))
        j, tilt_err = 0, []
        for i in range(len(dt)):
            est.predict(dt[i], gyro[i], accel[i])
            while j < len(res.log.gps) and res.log.gps.t_us[j] <= tr.t_us[i]:
                est.fuse_velocity(res.log.gps.t_us[j], z[j, 0], z[j, 1], 0.01)
                j += 1
            if i % 25 == 0 and (tr.t_us[i] - tr.t_us[0]) > 60e6:
                r = est.attitude(int(np.argmax(est.weights)))
                roll = np.arctan2(r[2, 1], r[2, 2])
                pitch = -np.arcsin(r[2, 0])
                tilt_err.append(np.degrees(max(abs(wrap(roll - tr.euler[i, 0])), abs(pitch - tr.euler[i, 1]))))
        worst[comp] = max(tilt_err)
    assert np.degrees(np.abs(tr.euler[tr.t_us - tr.t_us[0] > 60e6, 0])).max() > 24.0  # it does bank
    assert worst[True] < 1.5, worst
    assert worst[False] > 3.0, worst  # the check can fail: without it the tilt is pulled off


def test_streaming_class_matches_runner_and_python_path(tmp_path):  # noqa: ANN001
    res = simulate("fixedwing", seed=2, duration_s=16.0, imu_rate_hz=50.0, with_mag=False, with_baro=False)
    trk = run_gsf_log(res.log)
    from strapnav.ekf.aiding.gps import velocity as gps_velocity
    from strapnav.ekf.events import imu_increments

    dt, gyro, accel = imu_increments(res.log.imu)
    z, _ = gps_velocity(res.log.gps)
    var = res.log.gps.sacc**2
    est = YawGsf()
    yaw = np.empty(len(dt))
    j = 0
    for i in range(len(dt)):
        est.predict(dt[i], gyro[i], accel[i])
        while j < len(res.log.gps) and res.log.gps.t_us[j] <= res.log.imu.t_us[i]:
            est.fuse_velocity(res.log.gps.t_us[j], z[j, 0], z[j, 1], var[j])
            j += 1
        yaw[i] = est.yaw
    np.testing.assert_allclose(yaw, trk.yaw, atol=1e-12, equal_nan=True)
    assert np.degrees(trk.yaw_sd[-1]) < 15.0  # converged during the take-off run: a real comparison
    # the same source, uncompiled (STRAPNAV_NO_NUMBA=1), gives the same track
    out = tmp_path / "py.json"
    code = textwrap.dedent(f"""
        import json, numpy as np
        from strapnav.ekf import _jit
        assert not _jit.HAVE_NUMBA
        from strapnav.ekf.gsf import run_gsf_log
        from strapnav.sim import simulate
        res = simulate("fixedwing", seed=2, duration_s=16.0, imu_rate_hz=50.0, with_mag=False, with_baro=False)
        trk = run_gsf_log(res.log)
        json.dump({{"yaw": np.nan_to_num(trk.yaw, nan=99.0).tolist(), "sd": np.nan_to_num(trk.yaw_sd, posinf=99.0).tolist()}},
                  open({str(out)!r}, "w"))
    """)
    env = dict(os.environ, STRAPNAV_NO_NUMBA="1")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
    py = json.loads(out.read_text())
    np.testing.assert_allclose(py["yaw"], np.nan_to_num(trk.yaw, nan=99.0), atol=1e-9)
    np.testing.assert_allclose(py["sd"], np.nan_to_num(trk.yaw_sd, posinf=99.0), atol=1e-9)


def test_step_accumulates_increments_and_fusion_flushes_them():
    rng = np.random.default_rng(3)
    cfg = gsf_config()
    s = gsf_new(5)
    ref = gsf_new(5)
    f0 = np.array([0.3, -0.2, -9.7])
    for _ in range(3):  # align both
        gsf_predict(s, cfg, 0.01, np.zeros(3), f0)
        gsf_predict(ref, cfg, 0.01, np.zeros(3), f0)
    gsf_fuse_velocity(s, cfg, 0.0, 1.0, 0.5, 0.04)
    gsf_fuse_velocity(ref, cfg, 0.0, 1.0, 0.5, 0.04)
    dts = np.array([0.004, 0.005, 0.003, 0.006])
    gy = rng.normal(size=(4, 3)) * 0.1
    ac = f0 + rng.normal(size=(4, 3))
    for k in range(3):  # 12 ms gathered: one prediction with the mean rate and force
        gsf_step(s, cfg, dts[k], gy[k], ac[k], 0.012)
    gsf_predict(ref, cfg, 0.012, (dts[:3, None] * gy[:3]).sum(0) / 0.012, (dts[:3, None] * ac[:3]).sum(0) / 0.012)
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-12)
    gsf_step(s, cfg, dts[3], gy[3], ac[3], 0.012)  # pending, not yet predicted
    assert s[gsf.H_PEND] == pytest.approx(0.006)
    gsf_fuse_velocity(s, cfg, 0.02, 1.1, 0.4, 0.04)  # flushes first
    gsf_predict(ref, cfg, dts[3], gy[3], ac[3])
    gsf_fuse_velocity(ref, cfg, 0.02, 1.1, 0.4, 0.04)
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-12)


def test_runner_arguments():
    with pytest.raises(ValueError):
        run_gsf(np.zeros(3, np.int64), np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3)),
                np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), n_models=1)  # fmt: skip
    # no GPS at all: never starts
    t = np.arange(100, dtype=np.int64) * 10_000
    trk = run_gsf(t, np.full(100, 0.01), np.zeros((100, 3)), np.tile([0.0, 0.0, -G], (100, 1)),
                  np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))  # fmt: skip
    assert np.all(np.isnan(trk.yaw)) and not trk.ready.any()
    # 8 models work too
    trk8 = run_gsf(t, np.full(100, 0.01), np.zeros((100, 3)), np.tile([0.0, 0.0, -G], (100, 1)),
                   t[::20], np.zeros((5, 2)), np.full(5, 0.01), n_models=8)  # fmt: skip
    assert np.isfinite(trk8.yaw[-1]) and np.degrees(trk8.yaw_sd[-1]) > 90.0


@pytest.mark.parametrize(
    "name, ref, median_max",
    # measured: DKLA median 3.3 deg (p95 15), ERLE copter median 4.2 deg (p95 12; ATT, since
    # AHRS_EKF_USE=0 there)
    [("DKLA_log171.bin", "EKF1", 5.0), ("ERLE_pxf_copter_5-12-2014_218.BIN", "ATT", 6.0)],
)
def test_real_copter_logs_agree_with_the_onboard_yaw(name, ref, median_max):  # noqa: ANN001
    from strapnav.io import open_log

    log = open_log(shared_log(name), quiet=True)
    trk = run_gsf_log(log)
    r = log.reference[ref]
    ok = np.isfinite(r.euler[:, 2])
    t_ref = r.t_us[ok]
    i = np.clip(np.searchsorted(trk.t_us, t_ref), 0, trk.t_us.size - 1)
    ready = trk.ready[i]
    assert ready.mean() > 0.5  # converged for most of the flight
    d = np.degrees(np.abs(wrap(trk.yaw[i] - r.euler[ok, 2])))[ready]
    assert np.median(d) < median_max, np.median(d)
    assert np.mean(d < 3.0 * np.degrees(trk.yaw_sd[i][ready]) + 3.0) > 0.9  # σ (plus the reference's own few deg)
