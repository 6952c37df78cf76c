"""The EKF-GSF inside the filter: in-flight yaw alignment without a magnetometer, the
emergency yaw reset, the gsf_yaw columns (short simulated flights, truth as reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.ekf.state import (
    E_BAX,
    E_BAY,
    E_BG,
    E_PITCH,
    E_ROLL,
    E_YAW,
    FLAG_MAG_USED,
    FLAG_NAMES,
    FLAG_YAW_RESET,
    I_BAX,
    I_BAY,
    I_BG0,
    I_VN,
    I_YAW,
    N_ERROR,
    N_NOMINAL,
)
from strapnav.ekf.step import YAW_RESET_TILT_VAR, reset_yaw
from strapnav.output import (
    CSV_COLUMNS,
    EXTRA_COLUMNS,
    read_solution_csv,
    summary_lines,
    write_solution_csv,
)
from strapnav.params import FilterParams
from strapnav.pipeline.replay import replay
from strapnav.sim import SimErrors, simulate


def _yaw_err_deg(sol, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN001
    t_true = (truth.t_us - truth.t_us[0]) * 1e-6
    t = (sol.t_us - truth.t_us[0]) * 1e-6
    yt = np.interp(t, t_true, np.unwrap(truth.euler[:, 2]))
    wrap = lambda a: np.degrees((a + np.pi) % (2 * np.pi) - np.pi)  # noqa: E731
    return t, wrap(sol.euler[:, 2] - yt), wrap(sol.gsf_yaw - yt)


@pytest.fixture(scope="module")
def fault_run():
    """Multirotor whose compass reads 90 deg off from the start (wrong orientation)."""
    r = simulate("multirotor", seed=1, duration_s=50.0, imu_rate_hz=100.0,
                 errors=SimErrors(mag_failure_s=0.0, mag_failure_deg=90.0))
    return r, replay(r.log, FilterParams(), rate_hz=10.0)


def test_reset_takes_the_banks_rest_measured_gyro_bias(fault_run) -> None:  # noqa: ANN001
    """The vehicle rested before take-off, so the GSF bank's gyro bias is a rest mean:
    the reset takes it with ``gsf.reset_gyro_bias_sigma`` (3 mrad/s), not the power-on
    ``init.gyro_bias_sigma`` (10 mrad/s), and the truth is inside 3 sigma. With the
    power-on sigma (the behaviour before) the yaw after the reset is worse."""
    r, sol = fault_run
    p = FilterParams()
    assert p.gsf.reset_gyro_bias_sigma < p.init.gyro_bias_sigma / 3
    k = int(np.argmax((sol.flags & FLAG_YAW_RESET) != 0))
    assert sol.yaw_resets >= 1 and k > 0
    sd_bg = sol.sd[k, E_BG]
    assert np.all(sd_bg <= p.gsf.reset_gyro_bias_sigma * 1.01), sd_bg
    assert np.all(sd_bg > 0.5 * p.gsf.reset_gyro_bias_sigma), sd_bg
    j = int(np.searchsorted(r.truth.t_us, sol.t_us[k]))
    err = sol.x[k, I_BG0:I_BG0 + 3] - r.truth.gyro_bias[j]
    assert np.all(np.abs(err) < 3 * sd_bg), (err, sd_bg)
    # the power-on sigma after the reset: a larger yaw error over the rest of the flight
    wide = FilterParams()
    wide.gsf.reset_gyro_bias_sigma = wide.init.gyro_bias_sigma
    sol_w = replay(r.log, wide, rate_hz=10.0)
    assert sol_w.sd[int(np.argmax((sol_w.flags & FLAG_YAW_RESET) != 0)), E_BG][2] > 0.9 * wide.init.gyro_bias_sigma
    t, e, _ = _yaw_err_deg(sol, r.truth)
    t_w, e_w, _ = _yaw_err_deg(sol_w, r.truth)
    t_r = t[k]
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    assert rms(e[t > t_r]) < rms(e_w[t_w > t_r])


def _reset_explicit(P: np.ndarray, var: float, bg_var: float, ba_var: float) -> np.ndarray:
    """J P J^T + diag(var_yaw, var_bg, var_ba), J = I minus the yaw, gyro-bias and
    horizontal accelerometer-bias rows."""
    J = np.eye(N_ERROR)
    J[E_YAW, :] = 0.0
    J[E_BG, :] = 0.0
    J[[E_BAX, E_BAY], :] = 0.0
    Q = np.zeros((N_ERROR, N_ERROR))
    Q[E_YAW, E_YAW] = var
    Q[E_BG, E_BG] = np.eye(3) * bg_var
    Q[E_BAX, E_BAX] = Q[E_BAY, E_BAY] = ba_var
    return J @ P @ J.T + Q


def test_reset_jacobian_matches_explicit_form() -> None:
    """P+ = J P J^T + diag(var_yaw, var_bg, var_ba) with J = I minus the yaw, gyro-bias
    and horizontal accelerometer-bias rows."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(N_ERROR, N_ERROR))
    P = a @ a.T + np.eye(N_ERROR)
    x = rng.normal(size=N_NOMINAL)
    x[I_YAW] = math.radians(170.0)
    want = _reset_explicit(P, 0.01, 1e-6, 0.04)
    bg = np.array([1e-3, -2e-3, 3e-3])
    x2, P2 = x.copy(), P.copy()
    d = reset_yaw(x2, P2, math.radians(-170.0), 0.01, bg, 1e-6, 0.04)
    np.testing.assert_allclose(P2, want, atol=1e-15)  # tilt variances above the floor: kept
    assert d == pytest.approx(math.radians(20.0))  # the short way round
    assert x2[I_YAW] == pytest.approx(math.radians(-170.0))
    np.testing.assert_array_equal(x2[I_BG0:I_BG0 + 3], bg)
    assert x2[I_BAX] == x2[I_BAY] == 0.0
    keep = np.ones(N_NOMINAL, bool)
    keep[[I_YAW, I_BG0, I_BG0 + 1, I_BG0 + 2, I_BAX, I_BAY]] = False
    np.testing.assert_array_equal(x2[keep], x[keep])  # velocity is not rotated


def test_reset_widens_a_narrow_tilt_variance_only() -> None:
    """A tilt variance below YAW_RESET_TILT_VAR is raised to it (a PSD increment of the
    diagonal: P+ = J P J^T + Q + D, D >= 0); everything else is as without the floor."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(N_ERROR, N_ERROR))
    s = np.ones(N_ERROR)
    s[[E_ROLL, E_PITCH]] = 1e-3  # roll/pitch sigma ~ 1e-3 rad: far below the floor
    P = (a * s[:, None]) @ (a * s[:, None]).T + np.diag(s**2)
    x = np.zeros(N_NOMINAL)
    want = _reset_explicit(P, 0.01, 1e-6, 0.04)
    assert P[E_ROLL, E_ROLL] < YAW_RESET_TILT_VAR and P[E_PITCH, E_PITCH] < YAW_RESET_TILT_VAR
    want[E_ROLL, E_ROLL] = want[E_PITCH, E_PITCH] = YAW_RESET_TILT_VAR
    P2 = P.copy()
    reset_yaw(x, P2, 0.3, 0.01, np.zeros(3), 1e-6, 0.04)
    np.testing.assert_allclose(P2, want, atol=1e-15)
    assert np.linalg.eigvalsh(P2).min() > 0.0


def test_no_magnetometer_aligns_from_gsf_in_flight() -> None:
    """Fixed wing without magnetometer: heading from the GSF at the first turn (~13 s),
    then within 5 deg of truth; the gsf columns are NaN before the bank's first fix."""
    r = simulate("fixedwing", seed=3, duration_s=40.0, imu_rate_hz=100.0, with_mag=False)
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    assert sol.init.yaw_source == "gsf"
    t_align = (sol.init.t_us - r.truth.t_us[0]) * 1e-6
    assert t_align < 13.0 + 15.0
    t, err, gerr = _yaw_err_deg(sol, r.truth)
    late = t > t_align + 10.0
    assert np.max(np.abs(err[late])) < 5.0
    assert np.nanmax(np.abs(gerr[late])) < 5.0
    assert np.all(np.isfinite(sol.gsf_yaw_sd[late])) and np.all(sol.gsf_yaw_sd[late] < math.radians(10.0))
    assert sol.yaw_resets == 0


def test_magnetometer_fault_is_reset_from_gsf(fault_run, tmp_path) -> None:  # noqa: ANN001
    r, sol = fault_run
    assert sol.init.yaw_source == "magnetometer"
    t, err, gerr = _yaw_err_deg(sol, r.truth)
    assert np.median(np.abs(err[t < 20.0])) > 60.0  # the fault is real
    flagged = (sol.flags & FLAG_YAW_RESET) != 0
    assert flagged.sum() == sol.yaw_resets >= 1
    t_reset = t[np.argmax(flagged)]
    # the GSF gets its fix at the first manoeuvre (~29 s); the reset follows within 5 s
    good_gsf = np.nonzero(sol.gsf_yaw_sd < FilterParams().gsf.reset_sd)[0]
    assert t_reset - t[good_gsf[0]] <= 5.0
    after = t >= t_reset
    assert np.max(np.abs(err[after])) <= 15.0
    assert np.max(np.abs(err[t >= t_reset + 5.0])) <= 10.0
    # CSV: flag bit, columns after the existing ones, NaN before the bank's first fix
    assert FLAG_NAMES[FLAG_YAW_RESET] == "yaw_reset"
    out = tmp_path / "s.csv"
    write_solution_csv(out, sol.t_us, sol.x, sol.sd, sol.flags, sol.origin_llh, sol.gsf)
    cols = read_solution_csv(out)
    names = list(CSV_COLUMNS + EXTRA_COLUMNS)
    assert names[-2:] == ["gsf_yaw_deg", "gsf_yaw_sd_deg"] and names[-3] == "flags"
    assert cols["gsf_yaw_sd_deg"][0] > 60.0  # the bank starts with its hypotheses spread
    np.testing.assert_allclose(cols["gsf_yaw_deg"][after], np.degrees(sol.gsf_yaw[after]), atol=1e-4)
    assert ((cols["flags"].astype(int) & FLAG_YAW_RESET) != 0).sum() == sol.yaw_resets
    assert any("yaw reset from the EKF-GSF 1 time" in ln for ln in summary_lines(sol))


def test_gsf_row_is_nan_before_the_first_fix() -> None:
    from strapnav.ekf.packing import pack
    from strapnav.ekf.step import gsf_row, new_memory

    w, _, _ = new_memory()
    assert all(math.isnan(v) for v in gsf_row(w, pack(FilterParams())))


def test_engine_carries_the_bank_and_matches_kernel() -> None:
    """The streaming (filterpy) path runs the same bank and the same reset (fixed wing,
    compass 90 deg off: reset at the first turn)."""
    r = simulate("fixedwing", seed=0, duration_s=18.0, imu_rate_hz=50.0,
                 errors=SimErrors(mag_failure_s=0.0, mag_failure_deg=90.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    assert sol.yaw_resets == 1
    # the bound after the reset (measured 8.2 deg; 11.3 before the tilt and
    # accelerometer-bias parts of the reset)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    assert np.max(np.abs(err[t >= t[np.argmax((sol.flags & FLAG_YAW_RESET) != 0)]])) <= 10.0
    s2 = replay(r.log, FilterParams(), rate_hz=10.0, engine="filterpy")
    np.testing.assert_array_equal(s2.flags, sol.flags)
    np.testing.assert_allclose(s2.gsf, sol.gsf, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(s2.x, sol.x, atol=1e-6)


def test_heading_step_in_flight_is_reset_within_5_s() -> None:
    """A 45 deg compass step at 60 s in flight: 3-axis fusion would absorb it within
    seconds; the magnetometer-innovation detector resets the yaw from the GSF within 5 s
    and the error stays under 10 deg after the reset."""
    r = simulate("multirotor", seed=1, duration_s=80.0, imu_rate_hz=100.0,
                 errors=SimErrors(mag_failure_s=60.0, mag_failure_deg=45.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    flagged = (sol.flags & FLAG_YAW_RESET) != 0
    assert sol.yaw_resets == 1 and flagged.sum() == 1
    t_reset = t[np.argmax(flagged)]
    assert 60.0 < t_reset <= 65.0
    assert np.max(np.abs(err[t >= t_reset])) <= 10.0
    assert np.max(np.abs(err[t < 60.0][-100:])) < 5.0  # fine before the step


def test_fixed_wing_compass_step_in_a_bank_is_reset_within_5_s() -> None:
    """A 45 deg compass step at 60 s while the fixed wing banks (body z near the field,
    so the step first shows as a few hundredths of a gauss). 3-axis fusion takes it for
    a new body bias, and the yaw is only 1-4 deg off for the next 15 s, so the GSF
    cannot disagree yet; the step in the magnetometer's NIS (detector 4) resets the yaw
    within 5 s (before it: a reset 19.4 s after the step; before the magnetometer
    detector's angle was two combined sigmas, ~80 s, after errors up to 19 deg)."""
    r = simulate("fixedwing", seed=1, duration_s=90.0, imu_rate_hz=50.0,
                 errors=SimErrors(mag_failure_s=60.0, mag_failure_deg=45.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    flagged = (sol.flags & FLAG_YAW_RESET) != 0
    assert sol.yaw_resets == 1
    t_reset = t[np.argmax(flagged)]
    assert 60.0 < t_reset <= 65.0
    assert np.max(np.abs(err[t >= 60.0])) <= 10.0
    assert np.max(np.abs(err[t >= t_reset])) <= 5.0
    # gsf.reset_on_mag_step = false turns detector 4 off: the other detectors are later
    off = FilterParams()
    off.gsf.reset_on_mag_step = False
    sol = replay(r.log, off, rate_hz=10.0)
    flagged = (sol.flags & FLAG_YAW_RESET) != 0
    assert not flagged[t <= 65.0].any()


def _ready_bank() -> np.ndarray:
    """A GSF bank's packed state, ready in flight (no-magnetometer fixed wing, 30 s)."""
    from strapnav.ekf.aiding.gps import sigmas, velocity
    from strapnav.ekf.events import imu_increments
    from strapnav.ekf.gsf import YawGsf

    r = simulate("fixedwing", seed=3, duration_s=30.0, imu_rate_hz=100.0, with_mag=False)
    dt, gyro, accel = imu_increments(r.log.imu)
    g = r.log.gps.select(r.log.gps.good(FilterParams().gps.min_fix))
    z, _ = velocity(g)
    _, _, s_vel = sigmas(g, FilterParams())
    bank, j = YawGsf(), 0
    for i in range(r.log.imu.t_us.size):
        bank.predict(dt[i], gyro[i], accel[i])
        while j < g.t_us.size and g.t_us[j] <= r.log.imu.t_us[i]:
            bank.fuse_velocity(int(g.t_us[j]), z[j, 0], z[j, 1], s_vel[j] ** 2)
            j += 1
    assert bank.ready and bank.yaw_sd < math.radians(6.0)
    return bank.state.copy()


def test_gsf_heading_is_fused_only_while_the_yaw_sigma_is_above_the_floor() -> None:
    """Without a magnetometer the GSF yaw is fused as a heading only while the filter's
    own yaw 1-sigma is above ``gsf.heading_floor``: below it the filter knows its yaw
    better than the bank, whose error is correlated over tens of seconds, and a fusion
    would only pull it towards that error. With the floor at 0 it is fused at any sigma."""
    from strapnav.ekf.gsf import gsf_yaw
    from strapnav.ekf.packing import pack
    from strapnav.ekf.state import A_LAST_MAG, N_AUX
    from strapnav.ekf.step import NO_TIME, gsf_heading, new_memory

    bank = _ready_bank()
    yaw_gsf = float(gsf_yaw(bank)[0])
    for floor, sd_deg, fused in ((0.07, 2.0, False), (0.07, 6.0, True), (0.0, 2.0, True), (0.0, 0.5, True)):
        params = FilterParams()
        params.gsf.heading_floor = floor
        p = pack(params)
        w, _, _ = new_memory(bank)
        x = np.zeros(N_NOMINAL)
        x[I_YAW] = yaw_gsf + math.radians(1.0)
        x[I_VN] = 5.0  # flying, not hovering (see the next test)
        P = np.eye(N_ERROR) * 1e-4
        P[E_YAW, E_YAW] = math.radians(sd_deg) ** 2
        aux = np.zeros(N_AUX)
        aux[A_LAST_MAG] = NO_TIME
        P0, x0 = P.copy(), x.copy()
        assert gsf_heading(x, P, aux, w, p, 100.0) is fused, (floor, sd_deg)
        if fused:
            assert P[E_YAW, E_YAW] < P0[E_YAW, E_YAW] and x[I_YAW] != x0[I_YAW]
        else:
            np.testing.assert_array_equal(P, P0)
            np.testing.assert_array_equal(x, x0)


@pytest.mark.parametrize("sd_deg", [5.0, 8.0, 20.0])
def test_in_a_hover_the_gsf_heading_leaves_the_yaw_no_surer_than_the_bank(sd_deg: float) -> None:
    """Below GSF_HOVER_SPEED the GSF heading update moves the yaw exactly as at speed, but
    leaves its variance at least min(before, (GSF_HOVER_SD_FRACTION * the bank's sigma)^2):
    in a hover the bank's yaw drifts with the filter's own gyro, and fused every second
    it would make the filter surer than the bank. Every other entry of P is the
    ordinary update's."""
    from strapnav.ekf.gsf import gsf_yaw
    from strapnav.ekf.packing import pack
    from strapnav.ekf.state import A_LAST_MAG, N_AUX
    from strapnav.ekf.step import (
        GSF_HOVER_SD_FRACTION,
        GSF_HOVER_SPEED,
        NO_TIME,
        gsf_heading,
        new_memory,
    )

    bank = _ready_bank()
    yaw_gsf, sd_gsf = (float(v) for v in gsf_yaw(bank)[:2])  # sigma 4.9 deg
    params = FilterParams()
    params.gsf.heading_sigma_scale = 0.5  # a strong update: one of them reaches the bound
    p = pack(params)
    out = {}
    for speed in (GSF_HOVER_SPEED + 2.0, GSF_HOVER_SPEED - 2.0):
        w, _, _ = new_memory(bank)
        x = np.zeros(N_NOMINAL)
        x[I_YAW] = yaw_gsf + math.radians(1.0)
        x[I_VN] = speed
        a = np.random.default_rng(7).normal(size=(N_ERROR, N_ERROR))
        P = a @ a.T * 1e-6 + np.eye(N_ERROR) * 1e-4
        P[E_YAW, E_YAW] = math.radians(sd_deg) ** 2
        aux = np.zeros(N_AUX)
        aux[A_LAST_MAG] = NO_TIME
        P0 = P.copy()
        assert gsf_heading(x, P, aux, w, p, 100.0)
        out[speed] = (x, P, P0)
    (x_fly, P_fly, P0), (x_hov, P_hov, _) = out.values()
    np.testing.assert_array_equal(x_hov[I_YAW], x_fly[I_YAW])  # the same correction
    least = min(P0[E_YAW, E_YAW], (GSF_HOVER_SD_FRACTION * sd_gsf) ** 2)
    assert P_fly[E_YAW, E_YAW] < least  # what the ordinary update leaves
    assert P_hov[E_YAW, E_YAW] == least
    rest = np.ones_like(P_fly, dtype=bool)
    rest[E_YAW, E_YAW] = False
    np.testing.assert_array_equal(P_hov[rest], P_fly[rest])


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_bank_takes_delayed_gps_velocity_at_the_current_step(seed: int) -> None:
    """Fixed-wing flights whose GPS fixes are stamped 0.3 s late, the filter told so. A
    fix in a turn is 0.3 s of turn old; fused against the bank's current velocity it
    reads as a heading error of the turn rate times the delay (measured before: the
    bank's yaw 4.9-5.8 deg RMS from truth on these flights). Carried to the current
    step by the filter's own velocity change, the bank's yaw stays within 1.5 deg RMS
    of truth after 60 s (measured 0.56-0.67)."""
    r = simulate("fixedwing", seed=seed, duration_s=150.0, imu_rate_hz=100.0, gps_delay_s=0.3)
    p = FilterParams()
    p.gps.delay_s = 0.3
    sol = replay(r.log, p)
    truth = r.truth
    i = np.clip(np.searchsorted(truth.t_us, sol.t_us), 0, len(truth.t_us) - 1)
    assert np.all(truth.t_us[i] == sol.t_us)
    err = np.degrees(np.angle(np.exp(1j * (sol.gsf_yaw - truth.euler[i, 2]))))
    late = np.isfinite(err) & ((sol.t_us - sol.t_us[0]) * 1e-6 > 60.0)
    assert late.sum() > 1000
    rms = float(np.sqrt(np.mean(err[late] ** 2)))
    assert rms < 1.5, f"seed {seed}: GSF yaw {rms:.2f} deg RMS from truth"


def _mag_back_after(sol, t: np.ndarray, t_reset: float) -> float | None:  # noqa: ANN001
    """When the magnetometer was fused again after the reset at ``t_reset`` (None: never)."""
    used = ((sol.flags & FLAG_MAG_USED) != 0) & (t > t_reset + 0.5)
    return float(t[np.argmax(used)]) if used.any() else None


@pytest.mark.parametrize("seed", [0, 4])
def test_a_passing_disturbance_gives_the_magnetometer_back(seed: int) -> None:
    """The compass reads 45 deg off for 3 s at 60 s, then right again (a transient: motor
    current in a pirouette, a parked car). The step detector resets the yaw from the GSF
    and switches the magnetometer off; once its unfused 3-axis NIS has been back at its
    usual level for 20 s while the heading turned a quarter turn, with the GSF agreeing,
    it is fused again. Measured: back at 84.6-84.7 s on seeds 0-4, yaw RMS from 93 s to
    the end 0.57 0.44 0.38 0.59 0.73 deg; kept off for the rest of the flight (as before,
    and as PX4 EKF2 and ArduPilot EKF3 do) 1.62 0.59 0.53 0.67 1.67 deg."""
    r = simulate("multirotor", seed=seed, imu_rate_hz=100.0,
                 errors=SimErrors(mag_disturbance_deg=45.0, mag_disturbance_start_s=60.0,
                                  mag_disturbance_duration_s=3.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    flagged = (sol.flags & FLAG_YAW_RESET) != 0
    assert sol.yaw_resets == 1
    t_reset = float(t[np.argmax(flagged)])
    assert 60.0 < t_reset <= 63.0
    back = _mag_back_after(sol, t, t_reset)
    assert back is not None and 80.0 <= back <= 100.0, back
    late = t >= 93.0
    assert np.sqrt(np.mean(err[late] ** 2)) <= 1.0
    assert np.max(np.abs(err[t >= t_reset])) <= 10.0
    assert any("magnetometer fused again from t=" in ln for ln in summary_lines(sol))


def test_a_compass_that_stays_wrong_stays_off() -> None:
    """The compass turns 45 deg at 60 s and stays so: after the reset its unfused
    innovations stay large at every heading, and it is never fused again in the two
    minutes left (the yaw rests on the GSF and the GPS velocity)."""
    r = simulate("multirotor", seed=4, imu_rate_hz=100.0,
                 errors=SimErrors(mag_failure_s=60.0, mag_failure_deg=45.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    assert sol.yaw_resets == 1
    t_reset = float(t[np.argmax((sol.flags & FLAG_YAW_RESET) != 0)])
    assert 60.0 < t_reset <= 65.0 and t[-1] - t_reset > 100.0
    assert _mag_back_after(sol, t, t_reset) is None
    assert np.max(np.abs(err[t >= t_reset])) <= 10.0
    assert any("magnetometer not fused after it" in ln for ln in summary_lines(sol))


def test_both_paths_give_the_magnetometer_back_at_the_same_step() -> None:
    """The way back runs in the shared measurement step: the compiled kernel and the
    filterpy engine (the live path) fuse the magnetometer again on the same sample."""
    r = simulate("multirotor", seed=0, duration_s=100.0, imu_rate_hz=50.0,
                 errors=SimErrors(mag_disturbance_deg=45.0, mag_disturbance_start_s=60.0,
                                  mag_disturbance_duration_s=3.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, _, _ = _yaw_err_deg(sol, r.truth)
    assert sol.yaw_resets == 1
    assert _mag_back_after(sol, t, float(t[np.argmax((sol.flags & FLAG_YAW_RESET) != 0)])) is not None
    s2 = replay(r.log, FilterParams(), rate_hz=10.0, engine="filterpy")
    np.testing.assert_array_equal(s2.flags, sol.flags)
    np.testing.assert_allclose(s2.x, sol.x, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 2])
def test_a_disturbance_before_the_gsf_is_ready_is_not_learnt_for_good(seed: int) -> None:
    """The compass reads 30 deg off from 5 to 25 s, while the multirotor stands and then
    climbs straight up: 3-axis fusion starts in the climb and learns the disturbed field,
    and no GSF can check it before the first manoeuvre (~30 s). When the disturbance
    ends, the step in the magnetometer's innovations gives the bias and horizontal
    earth field their prior variances back (step.mag_release), so the filter learns them
    again. Measured, seeds 0-4 at 100 Hz: yaw RMS after 60 s 0.34 0.48 0.60 0.43 0.62 deg,
    all within 3 sigma; without the release 2.95 2.92 3.25 3.06 2.18 deg with 92-97 %
    within 3 sigma (errors up to 8.7 deg against a sigma of 1.5)."""
    r = simulate("multirotor", seed=seed, imu_rate_hz=100.0,
                 errors=SimErrors(mag_disturbance_deg=30.0, mag_disturbance_start_s=5.0,
                                  mag_disturbance_duration_s=20.0))
    sol = replay(r.log, FilterParams(), rate_hz=10.0)
    t, err, _ = _yaw_err_deg(sol, r.truth)
    late = t >= 60.0
    assert np.sqrt(np.mean(err[late] ** 2)) <= 1.0
    sd = np.degrees(sol.sd_euler[late, 2])
    assert np.mean(np.abs(err[late]) <= 3.0 * sd) >= 0.99
