"""Simulator magnetometer errors (hard/soft iron, disturbance, failure) and wind.

Every check rebuilds the expected quantity independently of the simulator code: its
own Z-Y-X rotation matrices and tilt-compensated compass heading (the textbook
formula), the soft-iron ellipsoid property ``|S^-1 (m - h)| = F``, and the wind
triangle (ground velocity = air velocity + wind, zero sideslip relative to the air).
"""

from __future__ import annotations

import numpy as np
import pytest

from strapnav.errors import InputError
from strapnav.sim import SimErrors, simulate

DEG = np.pi / 180.0
#: the simulator's default declination: the WMM2025's at its default origin (Zurich), 2025.0
DECL = 3.42 * DEG


def rz(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def ry(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rx(a: float) -> np.ndarray:
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def c_n_b(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> NED, Z-Y-X Euler angles."""
    return rz(yaw) @ ry(pitch) @ rx(roll)


def compass_heading(m_b: np.ndarray, roll: float, pitch: float, declination: float) -> float:
    """Tilt-compensated compass: level the body vector with roll and pitch, then
    heading = atan2(-m_y, m_x) + declination."""
    m_h = ry(pitch) @ rx(roll) @ m_b
    return float(np.arctan2(-m_h[1], m_h[0]) + declination)


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _mag_rows(res):  # noqa: ANN001, ANN202
    tr, mag = res.truth, res.log.mag
    idx = np.searchsorted(tr.t_us, mag.t_us)
    assert np.array_equal(tr.t_us[idx], mag.t_us)
    return tr, mag.field_b.astype(np.float64), idx


QUIET = dict(mag_noise=1e-6)  # tiny white noise: per-sample checks at 1e-3 deg level


def test_hard_iron_percent_and_soft_iron():
    si = (1.05, 0.97, 1.02, 0.03, -0.02, 0.04)
    err = SimErrors(mag_hard_iron_pct=6.0, mag_soft_iron=si, **QUIET)
    res = simulate("multirotor", seed=2, duration_s=50.0, imu_rate_hz=100.0, with_baro=False, errors=err)
    tr, m, idx = _mag_rows(res)
    f = 0.48
    h = tr.mag_hard_iron
    assert np.linalg.norm(h) == pytest.approx(0.06 * f, rel=1e-12)
    s = np.array([[si[0], si[3], si[4]], [si[3], si[1], si[5]], [si[4], si[5], si[2]]])
    np.testing.assert_array_equal(tr.mag_soft_iron, s)
    # independent model: m = S C_b/n m_n + h
    m_n = f * np.array([np.cos(63 * DEG) * np.cos(DECL), np.cos(63 * DEG) * np.sin(DECL), np.sin(63 * DEG)])
    pred = np.array([s @ c_n_b(*tr.euler[i]).T @ m_n + h for i in idx])
    assert np.abs(m - pred).max() < 1e-5  # noise 1e-6 per axis
    # the calibration ellipsoid: |S^-1 (m - h)| = F for every sample
    norm = np.linalg.norm(np.linalg.solve(s, (m - h).T), axis=0)
    assert np.abs(norm - f).max() < 1e-5
    # without the soft-iron correction the norm is not constant (the check can fail)
    assert np.ptp(np.linalg.norm(m - h, axis=1)) > 0.005
    # the same seed with the default model gives the same hard-iron direction
    h0 = simulate("multirotor", seed=2, duration_s=5.0, imu_rate_hz=50.0, with_baro=False).truth.mag_hard_iron
    np.testing.assert_allclose(h / np.linalg.norm(h), h0 / np.linalg.norm(h0), atol=1e-12)


def test_disturbance_gives_the_configured_heading_error():
    err = SimErrors(mag_disturbance_deg=30.0, mag_disturbance_start_s=14.0, mag_disturbance_duration_s=20.0,
                    mag_disturbance_ramp_s=1.0, **QUIET)  # fmt: skip
    res = simulate("multirotor", seed=1, duration_s=45.0, imu_rate_hz=100.0, with_baro=False, errors=err)
    tr, m, idx = _mag_rows(res)
    tau = (tr.t_us[idx] - tr.t_us[0]) * 1e-6
    e = np.array([compass_heading(m[j] - tr.mag_hard_iron, *tr.euler[i, :2], DECL) - tr.euler[i, 2]
                  for j, i in enumerate(idx)])  # fmt: skip
    e = np.degrees(wrap(e))
    plateau = (tau >= 15.0) & (tau <= 33.0)  # the window less its 1 s ramps
    outside = (tau < 14.0) | (tau > 34.0)
    assert plateau.sum() > 800 and outside.sum() > 800  # 50 Hz
    assert np.abs(e[plateau] - 30.0).max() < 0.01
    assert np.abs(e[outside]).max() < 0.01
    ramp = (tau > 14.0) & (tau < 15.0)
    assert -0.01 < e[ramp].min() and e[ramp].max() < 30.01  # a smooth edge, not a jump
    assert np.ptp(e[ramp]) > 25.0
    # truth records the angle at every IMU sample
    np.testing.assert_allclose(np.degrees(tr.mag_disturbance[idx]), e, atol=0.01)
    # the disturbance keeps the field's inclination and intensity (a pure rotation)
    n_b = np.linalg.norm(m - tr.mag_hard_iron, axis=1)
    assert np.abs(n_b - 0.48).max() < 1e-5


def test_failure_is_a_persisting_heading_step():
    err = SimErrors(mag_failure_s=30.0, mag_failure_deg=45.0, **QUIET)
    res = simulate("multirotor", seed=1, duration_s=60.0, imu_rate_hz=100.0, with_baro=False, errors=err)
    ok = simulate("multirotor", seed=1, duration_s=60.0, imu_rate_hz=100.0, with_baro=False,
                  errors=SimErrors(**QUIET))  # fmt: skip
    tr, m, idx = _mag_rows(res)
    m0 = ok.log.mag.field_b.astype(np.float64)
    tau = (tr.t_us[idx] - tr.t_us[0]) * 1e-6
    after = tau >= 30.0
    np.testing.assert_array_equal(m[~after], m0[~after])
    # the sensor turned by +45 deg about body z: its xy reading turns by -45 deg, z kept
    az = np.degrees(wrap(np.arctan2(m[:, 1], m[:, 0]) - np.arctan2(m0[:, 1], m0[:, 0])))
    assert np.abs(az[after] + 45.0).max() < 0.01
    np.testing.assert_allclose(m[:, 2], m0[:, 2], atol=2e-6)
    # near level, a compass reads 45 deg clockwise of the true heading
    tilt = np.degrees(np.hypot(tr.euler[idx, 0], tr.euler[idx, 1]))
    level = after & (tilt < 0.2)
    assert level.sum() > 100
    e = np.array([compass_heading(m[j] - rz(45 * DEG).T @ tr.mag_hard_iron, *tr.euler[i, :2], DECL)
                  - tr.euler[i, 2] for j, i in zip(np.nonzero(level)[0], idx[level], strict=True)])  # fmt: skip
    assert np.abs(np.degrees(wrap(e)) - 45.0).max() < 0.5
    assert np.all(tr.mag_rotation[tr.t_us >= tr.t_us[0] + 30_000_000] == 45.0 * DEG)


def test_wind_ground_velocity_is_air_velocity_plus_wind():
    wind = (1.5, -6.0)  # mostly across the 75 deg runway
    res = simulate("fixedwing", seed=0, duration_s=45.0, imu_rate_hz=50.0, with_mag=False, wind_ne=wind)
    calm = simulate("fixedwing", seed=0, duration_s=45.0, imu_rate_hz=50.0, with_mag=False)
    tr = res.truth
    tau = (tr.t_us - tr.t_us[0]) * 1e-6
    # the ground track is scripted: the same with and without wind
    np.testing.assert_allclose(tr.vel_ned, calm.truth.vel_ned, atol=1e-12)
    np.testing.assert_allclose(tr.wind_ned, [1.5, -6.0, 0.0])
    # ground = air + wind (vehicle-carried NED vs local NED differ by ~1e-4 rad)
    np.testing.assert_allclose(tr.vel_ned - tr.air_vel_ned, np.broadcast_to([1.5, -6.0, 0.0], tr.vel_ned.shape),
                               atol=2e-3)  # fmt: skip
    air = tr.vel_ned - np.array([1.5, -6.0, 0.0])
    flying = tau > 21.5
    # zero sideslip relative to the air: body-y air velocity is zero, heading = air azimuth
    v_b = np.array([c_n_b(*tr.euler[i]).T @ air[i] for i in np.nonzero(flying)[0]])
    assert np.abs(v_b[:, 1]).max() < 2e-3
    np.testing.assert_allclose(wrap(tr.euler[flying, 2] - np.arctan2(air[flying, 1], air[flying, 0])), 0, atol=2e-4)
    # heading minus course is the crab angle of the wind triangle: sin(crab) = w_cross / V_air
    course = np.arctan2(tr.vel_ned[:, 1], tr.vel_ned[:, 0])
    crab = wrap(tr.euler[:, 2] - course)
    w_cross = -np.sin(course) * 1.5 + np.cos(course) * -6.0  # wind component to the right of the track
    v_air_h = np.hypot(air[:, 0], air[:, 1])
    np.testing.assert_allclose(np.sin(-crab[flying]), w_cross[flying] / v_air_h[flying], atol=2e-4)
    assert np.degrees(np.abs(crab[flying])).min() > 5.0  # a real crab: 3 m/s across 17-22 m/s
    # on the runway it keeps the runway heading
    np.testing.assert_allclose(tr.euler[tau < 18.0, 2], calm.truth.euler[tau < 18.0, 2], atol=1e-12)
    # coordinated flight still: no lateral specific force in the air
    assert np.abs(tr.specific_force[flying, 1]).max() < 1e-6


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scenario": "multirotor", "wind_ne": (3.0, 0.0)},
        {"scenario": "fixedwing", "wind_ne": (12.0, 5.0)},
        {"errors": SimErrors(mag_hard_iron_pct=-1.0)},
        {"errors": SimErrors(mag_soft_iron=(1.0, 1.0, 1.0, 2.0, 0.0, 0.0))},  # not positive definite
        {"errors": SimErrors(mag_soft_iron=(1.0, 1.0))},
        {"errors": SimErrors(mag_disturbance_deg=30.0, mag_disturbance_duration_s=0.0)},
        {"errors": SimErrors(mag_failure_s=-5.0)},
    ],
)
def test_bad_mag_and_wind_arguments(kwargs):  # noqa: ANN001
    with pytest.raises(InputError):
        simulate(duration_s=5.0, imu_rate_hz=50.0, **kwargs)


def test_cli_options_reach_the_truth_csv(tmp_path, capsys):  # noqa: ANN001
    from strapnav.cli import main

    out = tmp_path / "fw.tlog"
    rc = main(["sim", "--scenario", "fixedwing", "--duration", "30", "--imu-rate", "50", "--gps-rate", "2",
               "--no-baro", "--mag-hard-iron-pct", "5", "--mag-soft-iron", "1.1", "0.9", "1", "0", "0.05", "0",
               "--mag-disturbance", "30", "12", "8", "--mag-failure", "25", "40", "--wind", "0", "-5",
               "-o", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    d = np.genfromtxt(tmp_path / "fw_truth.csv", delimiter=",", names=True)
    t = d["time_s"] - d["time_s"][0]
    hb = np.stack([d["mag_bias_x_gauss"], d["mag_bias_y_gauss"], d["mag_bias_z_gauss"]], axis=1)
    assert np.ptp(hb, axis=0).max() == 0.0
    assert np.linalg.norm(hb[0]) == pytest.approx(0.05 * 0.48, abs=2e-6)
    assert d["mag_soft_xx"][0] == 1.1 and d["mag_soft_xz"][0] == 0.05 and d["mag_soft_xy"][0] == 0.0
    assert d["mag_disturbance_deg"][(t > 13.5) & (t < 18.5)] == pytest.approx(30.0)
    assert np.all(d["mag_disturbance_deg"][(t < 12) | (t > 20)] == 0.0)
    assert np.all(d["mag_rotation_deg"][t >= 25.0] == 40.0) and np.all(d["mag_rotation_deg"][t < 24.9] == 0.0)
    assert np.all(d["wind_n_mps"] == 0.0) and np.all(d["wind_e_mps"] == -5.0)
    # heading differs from course in the air
    course = np.degrees(np.arctan2(d["ve_mps"], d["vn_mps"]))
    assert np.abs(wrap(np.radians(d["yaw_deg"] - course))[t > 22]).min() > np.radians(2)  # 1.3 m/s across the 17 m/s climb-out
    capsys.readouterr()
    for bad in (["--scenario", "multirotor", "--wind", "3", "0"], ["--mag-hard-iron-pct", "-2"],
                ["--mag-soft-iron", "0", "0", "0", "0", "0", "0"], ["--mag-disturbance", "30", "10", "-1"],
                ["--mag-disturbance", "0", "10", "5"]):  # fmt: skip
        assert main(["sim", "--duration", "5", *bad, "-o", str(tmp_path / "x.tlog")]) == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and err.strip().count("\n") == 0
