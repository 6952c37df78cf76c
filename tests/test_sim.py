"""Simulator tests against independent references.

* an independent full-physics ECEF strapdown integrator (RK4, earth rate, Coriolis,
  gravity from its own Somigliana formula, geodetic conversion from pymap3d) must
  reproduce the truth trajectory from the noise-free truth IMU;
* truth velocity must be the time derivative of truth position;
* the static start must be static, with the specific force and gyro of a body at rest
  on the rotating earth;
* GPS errors must have the configured white/Gauss-Markov statistics;
* the GPS outage must have no fixes;
* the written .tlog, decoded by pymavlink, must give back the samples (units).
"""

from __future__ import annotations

import collections
import json
import math
import subprocess
import sys
import textwrap

import numpy as np
import pymap3d
import pytest

from strapnav.errors import InputError
from strapnav.sim import DEFAULT_OUTAGE_S, SimErrors, simulate

OMEGA = 7.292115e-5  # WGS84 earth rate [rad/s]
A_WGS, F_WGS = 6378137.0, 1.0 / 298.257223563
DEG = np.pi / 180.0


# ---------------------------------------------------------------------------------
# independent helpers (deliberately not using strapnav.earth / strapnav.frames)
# ---------------------------------------------------------------------------------
def somigliana(lat: float, h: float) -> float:
    """WGS84 normal gravity (NIMA TR8350.2 eqs. 4-1 and 4-3), written out here."""
    b = A_WGS * (1 - F_WGS)
    e2 = F_WGS * (2 - F_WGS)
    ge, gp, gm = 9.7803253359, 9.8321849378, 3.986004418e14
    k = b * gp / (A_WGS * ge) - 1
    m = OMEGA**2 * A_WGS**2 * b / gm
    s2 = np.sin(lat) ** 2
    g0 = ge * (1 + k * s2) / np.sqrt(1 - e2 * s2)
    return g0 * (1 - 2 / A_WGS * (1 + F_WGS + m - 2 * F_WGS * s2) * h + 3 * h * h / A_WGS**2)


def c_e_n(lat: float, lon: float) -> np.ndarray:
    """NED -> ECEF rotation: columns are north, east, down unit vectors in ECEF."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    north = [-sl * co, -sl * so, cl]
    east = [-so, co, 0.0]
    down = [-cl * co, -cl * so, -sl]
    return np.array([north, east, down]).T


def c_n_b(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> NED for Z-Y-X Euler angles, as the product of elementary rotations."""

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    return rz(yaw) @ ry(pitch) @ rx(roll)


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ])  # fmt: skip


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def dcm_to_quat(c: np.ndarray) -> np.ndarray:
    w = 0.5 * np.sqrt(max(1 + np.trace(c), 1e-12))
    return np.array([w, (c[2, 1] - c[1, 2]) / (4 * w), (c[0, 2] - c[2, 0]) / (4 * w),
                     (c[1, 0] - c[0, 1]) / (4 * w)])  # fmt: skip


def ecef_to_lat_lon_h(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Geodetic latitude, longitude [rad] and height [m] of an ECEF point, in closed form
    (Heikkinen 1982, as given by Zhu, IEEE Trans. AES 30(3), 1994): exact to well below
    a micrometre near the surface. Written out here because the integrator needs it four
    times per step, and pymap3d's iteration (the reference it is checked against in
    test_geodetic_closed_form_matches_pymap3d) costs ~0.5 ms a call on a CI machine."""
    a = A_WGS
    b = a * (1 - F_WGS)
    e2 = F_WGS * (2 - F_WGS)
    ep2 = (a * a - b * b) / (b * b)
    p = math.hypot(x, y)
    f = 54.0 * b * b * z * z
    g = p * p + (1 - e2) * z * z - e2 * (a * a - b * b)
    c = e2 * e2 * f * p * p / (g * g * g)
    s = (1 + c + math.sqrt(c * c + 2 * c)) ** (1.0 / 3.0)
    pp = f / (3 * (s + 1 / s + 1) ** 2 * g * g)
    q = math.sqrt(1 + 2 * e2 * e2 * pp)
    r0 = -pp * e2 * p / (1 + q) + math.sqrt(0.5 * a * a * (1 + 1 / q) - pp * (1 - e2) * z * z / (q * (1 + q))
                                            - 0.5 * pp * p * p)
    u = math.hypot(p - e2 * r0, z)
    v = math.sqrt((p - e2 * r0) ** 2 + (1 - e2) * z * z)
    z0 = b * b * z / (a * v)
    return math.atan2(z + ep2 * z0, p), math.atan2(y, x), u * (1 - b * b / (a * v))


def gravity_ecef(r: np.ndarray) -> np.ndarray:
    lat, lon, h = ecef_to_lat_lon_h(*r)
    cl = math.cos(lat)
    up = np.array([cl * math.cos(lon), cl * math.sin(lon), math.sin(lat)])
    return -somigliana(lat, h) * up


def strapdown_ecef(r0, v0, c0, t, f_b, w_b):  # noqa: ANN001, ANN201
    """RK4 ECEF mechanization: r' = v, v' = C f - 2 W x v + g(r), C' = C [w]x - [W]x C,
    the attitude as a quaternion body->ECEF. Steps span two samples (k, k+1, k+2) so
    that the midpoint evaluations use the sample in between."""
    wie = np.array([0.0, 0.0, OMEGA])
    qwie = np.concatenate([[0.0], wie])

    def deriv(r, v, q, f, w):  # noqa: ANN001, ANN202
        c = quat_to_dcm(q)
        coriolis = np.array([-OMEGA * v[1], OMEGA * v[0], 0.0])  # wie x v, wie = [0, 0, OMEGA]
        dv = c @ f - 2 * coriolis + gravity_ecef(r)
        dq = 0.5 * quat_mul(q, np.concatenate([[0.0], w])) - 0.5 * quat_mul(qwie, q)
        return v, dv, dq

    r, v, q = r0.copy(), v0.copy(), dcm_to_quat(c0)
    out_r, out_v, out_c = [r.copy()], [v.copy()], [quat_to_dcm(q)]
    for k in range(0, t.size - 2, 2):
        h = (t[k + 2] - t[k]) * 1e-6
        k1 = deriv(r, v, q, f_b[k], w_b[k])
        k2 = deriv(r + h / 2 * k1[0], v + h / 2 * k1[1], q + h / 2 * k1[2], f_b[k + 1], w_b[k + 1])
        k3 = deriv(r + h / 2 * k2[0], v + h / 2 * k2[1], q + h / 2 * k2[2], f_b[k + 1], w_b[k + 1])
        k4 = deriv(r + h * k3[0], v + h * k3[1], q + h * k3[2], f_b[k + 2], w_b[k + 2])
        r = r + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        q = q + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        q /= np.linalg.norm(q)
        out_r.append(r.copy())
        out_v.append(v.copy())
        out_c.append(quat_to_dcm(q))
    return np.array(out_r), np.array(out_v), np.array(out_c)


def test_geodetic_closed_form_matches_pymap3d() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        lat, lon, h = rng.uniform(-89.9, 89.9), rng.uniform(-180, 180), rng.uniform(-500, 20000)
        x, y, z = pymap3d.geodetic2ecef(lat, lon, h)
        got = ecef_to_lat_lon_h(x, y, z)
        assert np.degrees(got[0]) == pytest.approx(lat, abs=1e-10)
        assert np.degrees(got[1]) == pytest.approx(lon, abs=1e-10)
        assert got[2] == pytest.approx(h, abs=1e-5)


def truth_c_e_b(tr, i: int) -> np.ndarray:  # noqa: ANN001
    lat, lon, _ = tr.llh[i]
    return c_e_n(lat, lon) @ c_n_b(*tr.euler[i])


def rot_angle(a: np.ndarray, b: np.ndarray) -> float:
    c = a.T @ b
    return float(np.arccos(np.clip((np.trace(c) - 1) / 2, -1.0, 1.0)))


# ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_multirotor():
    return simulate("multirotor", seed=3, duration_s=60.0, imu_rate_hz=200.0)


@pytest.mark.parametrize("scenario", ["multirotor", "fixedwing", "fixedwing_wind"])
def test_independent_strapdown_reproduces_truth(scenario, short_multirotor):  # noqa: ANN001
    if scenario == "multirotor":
        res = short_multirotor
    elif scenario == "fixedwing":
        res = simulate("fixedwing", seed=3, duration_s=60.0, imu_rate_hz=200.0)
    else:  # crabbing into a wind after lift-off: the IMU must follow the new attitude law
        res = simulate("fixedwing", seed=3, duration_s=40.0, imu_rate_hz=200.0, wind_ne=(-4.0, 5.0))
    tr = res.truth
    # the run must really manoeuvre, or the check would prove little
    assert np.abs(tr.vel_ned).max() > 5.0
    assert np.degrees(np.abs(tr.euler[:, :2])).max() > 8.0
    r, v, c = strapdown_ecef(tr.ecef[0], tr.vel_ecef[0], truth_c_e_b(tr, 0), tr.t_us,
                             tr.specific_force, tr.angular_rate)  # fmt: skip
    idx = np.arange(0, 2 * r.shape[0], 2)
    pos_err = np.linalg.norm(r - tr.ecef[idx], axis=1).max()
    vel_err = np.linalg.norm(v - tr.vel_ecef[idx], axis=1).max()
    att_err = max(rot_angle(c[j], truth_c_e_b(tr, i)) for j, i in enumerate(idx))
    print(f"{scenario}: max errors {pos_err:.2e} m, {vel_err:.2e} m/s, {np.degrees(att_err):.2e} deg")
    # measured ~1e-6 m and ~2e-6 deg; these bounds are far below what leaving out
    # Coriolis (0.2 m) or the transport rate (0.0016 deg, 2.8 cm) in the truth costs
    assert pos_err < 1e-3, pos_err  # m over 60 s
    assert vel_err < 1e-4, vel_err
    assert np.degrees(att_err) < 1e-4, np.degrees(att_err)


def test_strapdown_check_can_fail(short_multirotor):  # noqa: ANN001
    """Drop earth rate from the gyros (the seed's omission): the integrator must see it."""
    tr = short_multirotor.truth
    n = 4001  # 20 s
    w_ie_b = np.array([c_n_b(*tr.euler[i]).T @ c_e_n(*tr.llh[i, :2]).T @ [0, 0, OMEGA]
                       for i in range(n)])  # fmt: skip
    _, _, c = strapdown_ecef(tr.ecef[0], tr.vel_ecef[0], truth_c_e_b(tr, 0), tr.t_us[:n],
                             tr.specific_force[:n], tr.angular_rate[:n] - w_ie_b)  # fmt: skip
    err = np.degrees(rot_angle(c[-1], truth_c_e_b(tr, n - 1)))
    assert err > 0.05  # 20 s x 7.3e-5 rad/s = 0.084 deg


def test_velocity_is_derivative_of_position(short_multirotor):  # noqa: ANN001
    tr = short_multirotor.truth
    dt = np.diff(tr.t_us) * 1e-6
    # ECEF from the geodetic truth through pymap3d, then a central difference
    x, y, z = pymap3d.geodetic2ecef(tr.llh[:, 0], tr.llh[:, 1], tr.llh[:, 2], deg=False)
    r = np.stack([x, y, z], axis=1)
    assert np.abs(r - tr.ecef).max() < 1e-6
    v_fd = (r[2:] - r[:-2]) / (dt[1:] + dt[:-1])[:, None]
    assert np.abs(v_fd - tr.vel_ecef[1:-1]).max() < 1e-3
    # vehicle-carried NED velocity = R_n/e(lat, lon) v_e
    v_ned = np.array([c_e_n(*tr.llh[i, :2]).T @ tr.vel_ecef[i] for i in range(0, len(dt), 97)])
    assert np.abs(v_ned - tr.vel_ned[: len(dt) : 97]).max() < 1e-9
    # local-NED truth positions relative to the origin
    n, e, d = pymap3d.geodetic2ned(tr.llh[:, 0], tr.llh[:, 1], tr.llh[:, 2],
                                   *tr.origin_llh, deg=False)  # fmt: skip
    assert np.abs(np.stack([n, e, d], axis=1) - tr.ned).max() < 1e-4


def test_static_start_is_static(short_multirotor):  # noqa: ANN001
    res = short_multirotor
    tr = res.truth
    static = (tr.t_us - tr.t_us[0]) < 15_000_000
    assert static.sum() == 3000
    assert np.abs(tr.vel_ned[static]).max() == 0.0
    assert np.ptp(tr.ecef[static], axis=0).max() == 0.0
    assert np.ptp(tr.euler[static], axis=0).max() < 1e-15
    lat, lon, h = tr.llh[0]
    cnb = c_n_b(*tr.euler[0])
    f_expected = cnb.T @ [0.0, 0.0, -somigliana(lat, h)]
    w_expected = cnb.T @ (OMEGA * np.array([np.cos(lat), 0.0, -np.sin(lat)]))
    assert np.abs(tr.specific_force[static] - f_expected).max() < 1e-9
    assert np.abs(tr.angular_rate[static] - w_expected).max() < 1e-12
    # the vehicle stands slightly tilted, as on real ground
    assert 0.5 < np.degrees(np.hypot(*tr.euler[0, :2])) < 3.0
    # the noisy IMU averages to truth + turn-on bias over the static period
    m = res.log.imu.accel[static].mean(axis=0)
    bias = tr.accel_bias[static].mean(axis=0)
    sigma = SimErrors().accel_noise * np.sqrt(200.0) / np.sqrt(static.sum())
    assert np.abs(m - f_expected - bias).max() < 5 * sigma


def test_multirotor_scenario_shape():
    res = simulate("multirotor", seed=0, imu_rate_hz=50.0, with_mag=False, with_baro=False)
    tr = res.truth
    tau = (tr.t_us - tr.t_us[0]) * 1e-6
    assert tau[-1] == pytest.approx(180.0)
    speed = np.linalg.norm(tr.vel_ned[:, :2], axis=1)
    assert speed[tau < 15].max() == 0.0
    assert 7.5 < speed.max() <= 8.0 + 1e-9
    acc = np.linalg.norm(np.diff(tr.vel_ned[:, :2], axis=0), axis=1) / np.diff(tau)
    assert 2.5 < acc.max() < 3.2
    yaw = np.unwrap(tr.euler[:, 2])
    assert np.ptp(yaw) > np.radians(300)  # several yaw changes incl. a pirouette
    # lands where the ground is, and stands still at the end
    assert abs(tr.ned[-1, 2]) < 1e-6 and np.abs(tr.vel_ned[-1]).max() < 1e-9
    assert res.log.mag is None and res.log.baro is None


def test_fixedwing_coordinated_turns():
    res = simulate("fixedwing", seed=0, imu_rate_hz=50.0, with_mag=False)
    tr = res.truth
    speed = np.linalg.norm(tr.vel_ned[:, :2], axis=1)
    tau = (tr.t_us - tr.t_us[0]) * 1e-6
    flying = tau > 50
    assert speed[tau < 10].max() == 0.0
    assert 14.9 < speed[flying].min() and speed[flying].max() < 20.1
    # coordinated: no lateral specific force in flight (beyond Coriolis-size residue)
    assert np.abs(tr.specific_force[flying, 1]).max() < 1e-9
    roll = np.degrees(tr.euler[flying, 0])
    assert 24 < roll.max() < 36
    assert 59.0 < -tr.ned[:, 2].min() < 60.5  # climbed to the 60 m circuit height


def test_gps_error_statistics():
    tau_gm = 2.0
    err = SimErrors(gps_pos_gm_tau_s=tau_gm)
    res = simulate("multirotor", seed=11, duration_s=1000.0, imu_rate_hz=50.0, gps_rate_hz=10.0,
                   errors=err, with_mag=False, with_baro=False)  # fmt: skip
    tr, gps = res.truth, res.log.gps
    # the error series is what was applied to the measurements (quantisation ~ 1 cm)
    n, e, d = pymap3d.geodetic2ned(gps.lat, gps.lon, gps.alt_m, tr.gps_llh[:, 0],
                                   tr.gps_llh[:, 1], tr.gps_llh[:, 2], deg=False)  # fmt: skip
    assert np.abs(np.stack([n, e, d], 1) - tr.gps_pos_err_ned).max() < 0.01
    sig_w = np.array([err.gps_pos_white_h, err.gps_pos_white_h, err.gps_pos_white_v])
    sig_g = np.array([err.gps_pos_gm_h, err.gps_pos_gm_h, err.gps_pos_gm_v])
    total = tr.gps_pos_err_ned
    np.testing.assert_allclose(total.std(axis=0), np.hypot(sig_w, sig_g), rtol=0.12)
    gm = tr.gps_pos_gm_ned
    np.testing.assert_allclose(gm.std(axis=0), sig_g, rtol=0.12)
    white = total - gm
    np.testing.assert_allclose(white.std(axis=0), sig_w, rtol=0.05)
    # correlation: pooled over the three axes (each normalised), the lag-one
    # autocorrelation gives tau (sd ~4 %), the autocorrelation at lag tau ~ exp(-1)
    # (sd ~0.04); the white part is uncorrelated
    z = (gm - gm.mean(axis=0)) / gm.std(axis=0)
    lag = int(round(tau_gm * 10))
    rho1 = np.sum(z[:-1] * z[1:]) / np.sum(z * z)
    rho_tau = np.sum(z[:-lag] * z[lag:]) / np.sum(z * z)
    assert -0.1 / np.log(rho1) == pytest.approx(tau_gm, rel=0.2)
    assert abs(rho_tau - np.exp(-1.0)) < 0.12
    for ax in range(3):
        w = white[:, ax]
        assert abs(np.dot(w[:-1], w[1:]) / np.dot(w, w)) < 0.05
    # velocity: white, 0.1 m/s; horizontal speed and course agree with vel_ned
    verr = gps.vel_ned - tr.gps_vel_ned
    np.testing.assert_allclose(verr.std(axis=0), err.gps_vel_white, rtol=0.05)
    assert np.abs(gps.speed - np.hypot(gps.vel_ned[:, 0], gps.vel_ned[:, 1])).max() <= 0.0051
    # reported accuracies are consistent with the model
    assert gps.hacc[0] == pytest.approx(np.hypot(0.3, 0.8), abs=1e-3)
    assert gps.vacc[0] == pytest.approx(np.hypot(0.5, 1.5), abs=1e-3)
    assert gps.sacc[0] == pytest.approx(0.1)


def test_gps_outage_has_no_fixes():
    res = simulate("outage", seed=2, duration_s=40.0, imu_rate_hz=50.0, outage=(20.0, 30.0))
    gps = res.log.gps
    tau = (gps.t_us - res.truth.t_us[0]) * 1e-6
    good = gps.good()
    inside = (tau >= 20.0) & (tau < 30.0)
    assert inside.sum() == 50 and not good[inside].any()
    assert good[~inside].all()
    assert (gps.fix_type[inside] == 1).all()
    default = simulate("outage", seed=2, imu_rate_hz=50.0, with_mag=False, with_baro=False)
    assert default.truth.outage == DEFAULT_OUTAGE_S
    tau = (default.log.gps.t_us - default.truth.t_us[0]) * 1e-6
    assert not default.log.gps.good()[(tau >= 90) & (tau < 120)].any()
    assert default.log.gps.good()[(tau < 90) | (tau >= 120)].all()


def _split_tlog(data: bytes) -> list[tuple[int, bytes]]:
    """Records of a tlog: 8-byte big-endian us stamp + one MAVLink 2 packet."""
    out, i = [], 0
    while i < len(data):
        stamp = int.from_bytes(data[i : i + 8], "big")
        assert data[i + 8] == 0xFD
        n = 10 + data[i + 9] + 2
        out.append((stamp, data[i + 8 : i + 8 + n]))
        i += 8 + n
    assert i == len(data)
    return out


def test_tlog_round_trip(tmp_path):  # noqa: ANN001
    from pymavlink.dialects.v20 import common

    res = simulate("outage", seed=5, duration_s=12.0, imu_rate_hz=100.0, gps_rate_hz=5.0,
                   outage=(6.0, 8.0))  # fmt: skip
    path = tmp_path / "sim.tlog"
    nbytes = res.write_tlog(path)
    data = path.read_bytes()
    assert nbytes == len(data)
    mav = common.MAVLink(None)
    msgs = collections.defaultdict(list)
    stamps = collections.defaultdict(list)
    seqs = []
    for stamp, pkt in _split_tlog(data):
        m = mav.decode(bytearray(pkt))  # raises on a bad CRC
        msgs[m.get_type()].append(m)
        stamps[m.get_type()].append(stamp)
        seqs.append(pkt[4])
    assert np.array_equal(np.diff(np.array(seqs, dtype=np.int64)) % 256, np.ones(len(seqs) - 1))
    log = res.log
    imu = msgs["HIGHRES_IMU"]
    assert len(imu) == len(log.imu)
    t = np.array([m.time_usec for m in imu])
    assert np.array_equal(t, log.imu.t_us)
    epoch = np.array(stamps["HIGHRES_IMU"]) - t
    assert np.all(epoch == epoch[0])
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    gyr = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in imu])
    assert np.array_equal(acc, log.imu.accel) and np.array_equal(gyr, log.imu.gyro)
    assert abs(acc[:, 2].mean() + 9.8) < 0.3  # m/s^2, not mg
    flags = np.array([m.fields_updated for m in imu])
    magrows = (flags & 0x1C0) == 0x1C0
    assert np.array_equal(t[magrows], log.mag.t_us)
    mag = np.array([[m.xmag, m.ymag, m.zmag] for m in imu])[magrows]
    assert np.array_equal(mag, log.mag.field_b)
    assert 0.4 < np.linalg.norm(mag, axis=1).mean() < 0.56  # gauss
    barorows = (flags & (1 << 9)) != 0
    assert np.array_equal(t[barorows], log.baro.t_us)
    p_hi = np.array([m.abs_pressure for m in imu])[barorows] * 100.0
    np.testing.assert_allclose(p_hi, log.baro.pressure_pa, rtol=0, atol=1e-9)
    sp = msgs["SCALED_PRESSURE"]
    assert np.array_equal([m.time_boot_ms * 1000 for m in sp], log.baro.t_us)
    np.testing.assert_allclose([m.press_abs * 100.0 for m in sp], log.baro.pressure_pa, atol=1e-9)
    assert 90000 < log.baro.pressure_pa.mean() < 100000  # Pa at ~490 m
    assert all(m.temperature == 2500 for m in sp)
    g = msgs["GPS_RAW_INT"]
    gps = log.gps
    assert np.array_equal([m.time_usec for m in g], gps.t_us)
    assert np.array_equal([m.fix_type for m in g], gps.fix_type)
    ok = gps.good()
    assert 0 < (~ok).sum() < ok.sum()
    lat = np.radians(np.array([m.lat for m in g]) * 1e-7)
    lon = np.radians(np.array([m.lon for m in g]) * 1e-7)
    np.testing.assert_allclose(lat[ok], gps.lat[ok], rtol=0, atol=1e-15)
    np.testing.assert_allclose(lon[ok], gps.lon[ok], rtol=0, atol=1e-15)
    assert np.all(lat[~ok] == 0)
    alt = np.array([m.alt for m in g]) * 1e-3
    np.testing.assert_allclose(alt[ok], gps.alt_m[ok], atol=1e-9)
    assert np.array_equal([m.alt_ellipsoid for m in g], [m.alt for m in g])
    vel = np.array([m.vel for m in g]) * 0.01
    cog = np.radians(np.array([m.cog for m in g]) * 0.01)
    np.testing.assert_allclose(vel[ok], gps.speed[ok], atol=1e-9)
    np.testing.assert_allclose(cog[ok], gps.course[ok], atol=1e-12)
    assert all(m.vel == 65535 for m, k in zip(g, ok, strict=True) if not k)
    np.testing.assert_allclose(np.array([m.h_acc for m in g])[ok] * 1e-3, gps.hacc[ok])
    np.testing.assert_allclose(np.array([m.vel_acc for m in g])[ok] * 1e-3, gps.sacc[ok])
    # truth lies within a few sigma of the decoded fixes (metres, not degrees)
    tr = res.truth
    n, e, _ = pymap3d.geodetic2ned(lat[ok], lon[ok], alt[ok], tr.gps_llh[ok, 0],
                                   tr.gps_llh[ok, 1], tr.gps_llh[ok, 2], deg=False)  # fmt: skip
    assert np.hypot(n, e).max() < 6 * 0.854
    hb, st = msgs["HEARTBEAT"], msgs["SYSTEM_TIME"]
    assert len(hb) == len(st) == 12 + 1 and hb[0].type == 2
    assert all(s.time_unix_usec - s.time_boot_ms * 1000 == epoch[0] for s in st)


def test_tlog_reads_with_mavutil(tmp_path):  # noqa: ANN001
    """pymavlink's own log reader (in a clean interpreter, MAVLink 2 selected) sees the
    same messages; the path is our own generated file ending in .tlog."""
    res = simulate("fixedwing", seed=1, duration_s=5.0, imu_rate_hz=50.0, gps_rate_hz=2.0)
    path = tmp_path / "fw.tlog"
    res.write_tlog(path)
    code = textwrap.dedent(f"""
        import collections, json, os
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        m = mavutil.mavlink_connection({str(path)!r})
        c = collections.Counter()
        first = None
        while True:
            msg = m.recv_match()
            if msg is None:
                break
            c[msg.get_type()] += 1
            if msg.get_type() == "GPS_RAW_INT" and first is None:
                first = (msg.lat, msg.lon, msg._timestamp)
        print(json.dumps(dict(c))); print(json.dumps(first))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    counts_line, first_line = out.stdout.strip().splitlines()[-2:]
    counts = json.loads(counts_line)
    assert counts == {"HEARTBEAT": 6, "SYSTEM_TIME": 6, "HIGHRES_IMU": 251, "GPS_RAW_INT": 11,
                      "SCALED_PRESSURE": 126}  # fmt: skip  (50/2 = 25 Hz)
    lat_e7, lon_e7, stamp = json.loads(first_line)
    assert abs(lat_e7 * 1e-7 - 47.3977) < 1e-4 and abs(lon_e7 * 1e-7 - 8.5456) < 1e-4
    assert stamp == pytest.approx(1_717_236_001.0)


def test_truth_csv(tmp_path, short_multirotor):  # noqa: ANN001
    path = tmp_path / "truth.csv"
    rows = short_multirotor.write_truth_csv(path, rate_hz=10.0)
    data = np.genfromtxt(path, delimiter=",", names=True)
    assert rows == data.shape[0] == 601
    assert data.dtype.names[:13] == ("time_s", "lat_deg", "lon_deg", "alt_m", "north_m",
                                     "east_m", "down_m", "vn_mps", "ve_mps", "vd_mps",
                                     "roll_deg", "pitch_deg", "yaw_deg")  # fmt: skip
    np.testing.assert_allclose(np.diff(data["time_s"]), 0.1, atol=1e-9)
    assert data["time_s"][0] == pytest.approx(1.0)
    tr = short_multirotor.truth
    n, e, d = pymap3d.geodetic2ned(data["lat_deg"], data["lon_deg"], data["alt_m"],
                                   data["origin_lat_deg"], data["origin_lon_deg"],
                                   data["origin_alt_m"])  # fmt: skip
    np.testing.assert_allclose(n, data["north_m"], atol=2e-4)
    np.testing.assert_allclose(e, data["east_m"], atol=2e-4)
    np.testing.assert_allclose(d, data["down_m"], atol=2e-4)
    assert np.abs(data["yaw_deg"]).max() <= 180.0
    np.testing.assert_allclose(np.radians(data["roll_deg"]), tr.euler[::20, 0], atol=1e-6)


def test_deterministic_and_seeded():
    a = simulate("multirotor", seed=4, duration_s=20.0, imu_rate_hz=50.0)
    b = simulate("multirotor", seed=4, duration_s=20.0, imu_rate_hz=50.0)
    c = simulate("multirotor", seed=5, duration_s=20.0, imu_rate_hz=50.0)
    d = simulate("multirotor", seed=4, duration_s=20.0, imu_rate_hz=50.0, with_mag=False)
    assert np.array_equal(a.log.imu.accel, b.log.imu.accel)
    assert not np.array_equal(a.log.imu.accel, c.log.imu.accel)
    assert np.array_equal(a.truth.llh, c.truth.llh)  # same trajectory, other noise
    assert np.array_equal(a.log.imu.gyro, d.log.imu.gyro)  # independent streams


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scenario": "helicopter"},
        {"imu_rate_hz": 1000.0},
        {"gps_rate_hz": 0.5},
        {"duration_s": -3.0},
        {"outage": (50.0, 40.0)},
    ],
)
def test_bad_arguments(kwargs):  # noqa: ANN001
    with pytest.raises(InputError):
        simulate(**kwargs)


def test_cli_sim_writes_files_and_rejects_bad_input(tmp_path, capsys):  # noqa: ANN001
    from strapnav.cli import main

    out = tmp_path / "fw.tlog"
    rc = main(["sim", "--scenario", "fixedwing", "--duration", "8", "--imu-rate", "50",
               "--gps-rate", "2", "--no-mag", "-o", str(out)])  # fmt: skip
    assert rc == 0
    err = capsys.readouterr().err
    truth = tmp_path / "fw_truth.csv"
    assert str(out) in err and str(truth) in err
    assert out.stat().st_size > 0
    data = np.genfromtxt(truth, delimiter=",", names=True)
    assert data.shape[0] == 81  # 8 s at 10 Hz, both ends
    for bad in (["--imu-rate", "1000"], ["--gps-rate", "0"], ["--duration", "0"],
                ["--outage", "20", "10"], ["--truth-rate", "-1"]):  # fmt: skip
        assert main(["sim", *bad, "-o", str(tmp_path / "x.tlog")]) == 2
        assert "Traceback" not in capsys.readouterr().err
    assert main(["sim", "-o", str(tmp_path / "missing" / "x.tlog")]) == 2


def test_demo_files_are_this_simulators_output(tmp_path):  # noqa: ANN001
    """data/demo.tlog and data/demo_truth.csv are what scripts/make_demo.py writes."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("make_demo", root / "scripts" / "make_demo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tl, tc = tmp_path / "demo.tlog", tmp_path / "demo_truth.csv"
    mod.make(tl, tc)
    assert (root / "data" / "demo.tlog").stat().st_size <= 3_300_000
    if tl.read_bytes() == (root / "data" / "demo.tlog").read_bytes():
        return
    # not byte-identical (e.g. another CPU's last-bit rounding): same samples within float32
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)

    def imu(path: Path) -> np.ndarray:
        rows = []
        for _, pkt in _split_tlog(path.read_bytes()):
            if pkt[7] == 105:  # HIGHRES_IMU
                m = mav.decode(bytearray(pkt))
                rows.append([m.time_usec, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro])
        return np.array(rows)

    np.testing.assert_allclose(imu(tl), imu(root / "data" / "demo.tlog"), rtol=1e-6, atol=1e-6)
    a = np.genfromtxt(tc, delimiter=",", skip_header=1)
    b = np.genfromtxt(root / "data" / "demo_truth.csv", delimiter=",", skip_header=1)
    np.testing.assert_allclose(a, b, rtol=0, atol=2e-4)


def test_mag_and_baro_models(short_multirotor):  # noqa: ANN001
    from strapnav.sensors import pressure_altitude

    res = short_multirotor
    tr, mag, baro = res.truth, res.log.mag, res.log.baro
    err = tr.errors
    idx = np.searchsorted(tr.t_us, mag.t_us)
    assert np.array_equal(tr.t_us[idx], mag.t_us)
    assert mag.rate_hz == pytest.approx(50.0)
    # body field minus hard iron, rotated to NED with the true attitude = earth field
    m_n = np.array([c_n_b(*tr.euler[i]) @ (mag.field_b[j] - tr.mag_hard_iron)
                    for j, i in enumerate(idx)])  # fmt: skip
    resid = m_n - tr.mag_field_ned
    assert np.abs(resid.mean(axis=0)).max() < 5 * err.mag_noise / np.sqrt(len(idx))
    np.testing.assert_allclose(resid.std(axis=0), err.mag_noise, rtol=0.1)
    f = tr.mag_field_ned
    assert np.linalg.norm(f) == pytest.approx(0.48)
    assert np.degrees(np.arctan2(f[2], np.hypot(f[0], f[1]))) == pytest.approx(63.0)
    # the WMM2025's declination at the default origin (Zurich), 2025.0 (pygeomag): a
    # simulated flight carries no WMM declination error unless one is set
    from strapnav.geomag import field
    from strapnav.sim.core import DEFAULT_ORIGIN_LLH

    wmm_decl = math.degrees(field(*DEFAULT_ORIGIN_LLH, 2025.0)[2])
    assert np.degrees(np.arctan2(f[1], f[0])) == pytest.approx(wmm_decl, abs=0.01)
    assert 0.0 < np.linalg.norm(tr.mag_hard_iron) < 0.1
    # barometer: ISA pressure altitude = true height + modelled error (float32 hPa)
    ib = np.searchsorted(tr.t_us, baro.t_us)
    alt_err = pressure_altitude(baro.pressure_pa) - tr.llh[ib, 2]
    np.testing.assert_allclose(alt_err, tr.baro_alt_err_m, atol=0.01)
    np.testing.assert_allclose(baro.alt_m, pressure_altitude(baro.pressure_pa))
    white = np.diff(tr.baro_alt_err_m) / np.sqrt(2)  # drift increments are tiny
    assert np.std(white) == pytest.approx(err.baro_noise_m, rel=0.1)
    # ISA: about 1 hPa per 8.5 m near 500 m
    p = baro.pressure_pa
    down = -tr.ned[ib, 2]
    slope = np.polyfit(down, p, 1)[0]
    assert -12.5 < slope < -10.5  # Pa per metre


def test_multirotor_thrust_along_body_z(short_multirotor):  # noqa: ANN001
    tr = short_multirotor.truth
    tau = (tr.t_us - tr.t_us[0]) * 1e-6
    flying = tau > 19.0  # after the ground tilt has faded
    assert np.abs(tr.specific_force[flying, :2]).max() < 1e-9
    assert tr.specific_force[flying, 2].max() < -7.0


def test_step_profiles_windowed_sums_are_the_plain_sums_bit_for_bit() -> None:
    """StepProfile evaluates each smooth step only over its own span on (sorted) arrays of
    64 samples or more; the result must be the plain all-samples sums' to the last bit,
    for sorted, shuffled and 2-D times, every derivative and the integral (a short array
    takes the plain loops: the reference here, 50 samples at a time)."""
    from strapnav.sim.profiles import StepProfile

    rng = np.random.default_rng(4)
    prof = StepProfile(x0=-0.7)
    for _ in range(40):
        prof.add(float(rng.uniform(0, 290)), float(rng.uniform(0.05, 12.0)), float(rng.normal(0, 3)))
    t = np.concatenate([np.linspace(0.0, 300.0, 1501), np.full(7, 150.0), [0.0, 300.0]])
    t.sort()
    shuffled = rng.permutation(t)
    nodes = t[::5, None] + np.linspace(-0.3, 0.3, 10)[None, :]  # rows overlap: not sorted when flat
    for times in (t, shuffled, nodes):
        flat = times.reshape(-1)
        for fn in ([lambda x, d=d: prof(x, d) for d in range(5)] + [prof.integral]):
            ref = np.concatenate([fn(flat[i:i + 50]) for i in range(0, flat.size, 50)])
            got = fn(times)
            assert got.shape == times.shape
            assert got.reshape(-1).tobytes() == ref.tobytes()
    with_nan = t.copy()
    with_nan[100] = np.nan  # NaN takes the plain loops, whose value it always had
    assert prof(with_nan)[100] == prof(np.array([np.nan]))[0]
