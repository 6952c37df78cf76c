"""Analytic Jacobians against central finite differences.

The process Jacobian is checked through the discrete step it is used for: the
error-state transition Phi = I + A dt + (A dt)^2/2 of one IMU step must match the
finite-difference derivative of ``boxminus(propagate(boxplus(x, dx)), propagate(x))``.
Measurement Jacobians H are checked against differences of the predicted measurement.
"""

from __future__ import annotations

import numpy as np
import pytest

from strapnav.earth import C_n_e, geodetic_to_ecef
from strapnav.ekf.aiding.baro import height_model
from strapnav.ekf.aiding.gps import position_model, velocity_model
from strapnav.ekf.aiding.mag import field_model, heading_model
from strapnav.ekf.model import boxminus, boxplus, error_jacobian, error_jacobian_full, propagate
from strapnav.ekf.packing import pack
from strapnav.ekf.state import (
    BA,
    BARO_BIAS,
    BG,
    E_ATT,
    E_BA,
    E_BG,
    E_MAG_BIAS,
    E_MAG_EARTH,
    E_PITCH,
    E_ROLL,
    E_VE,
    E_VEL,
    E_VN,
    E_YAW,
    GPS_BIAS,
    I_H,
    I_LAT,
    I_LON,
    I_PITCH,
    I_ROLL,
    I_YAW,
    MAG_BIAS,
    MAG_EARTH,
    N_ERROR,
    POS,
    VEL,
)
from strapnav.params import FilterParams

PARAMS = pack(FilterParams())

# finite-difference step per error-state component
EPS = np.array([0.5, 0.5, 0.5, 1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6,
                0.01, 0.01, 0.01, 0.01, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])
NX = EPS.size
assert NX == N_ERROR


def random_state(rng: np.random.Generator, fast: bool = False) -> np.ndarray:
    x = np.zeros(NX)
    x[I_LAT] = rng.uniform(-1.3, 1.3)
    x[I_LON] = rng.uniform(-np.pi, np.pi)
    x[I_H] = rng.uniform(-100, 3000)
    x[VEL] = rng.normal(0, 80 if fast else 10, 3)
    x[I_ROLL] = rng.uniform(-np.pi, np.pi)
    x[I_PITCH] = rng.uniform(-1.2, 1.2)
    x[I_YAW] = rng.uniform(-np.pi, np.pi)
    x[BA] = rng.normal(0, 0.2, 3)
    x[BG] = rng.normal(0, 0.01, 3)
    x[GPS_BIAS] = rng.normal(0, 1.0, 3)
    x[BARO_BIAS] = rng.normal(0, 1.0, 1)
    # the magnetometer states from their own generator, so the draws above (and the
    # caller's later draws) are the ones the seeds always gave
    mrng = np.random.default_rng(int(abs(x[I_LAT]) * 1e9))
    x[MAG_EARTH] = mrng.normal(0, 0.3, 3)
    x[MAG_BIAS] = mrng.normal(0, 0.03, 3)
    return x


def step(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float) -> np.ndarray:
    y = x.copy()
    propagate(y, gyro, accel, dt, PARAMS)
    return y


def _transition_error(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float) -> float:
    a = error_jacobian_full(x, gyro, accel, PARAMS) * dt
    phi = np.eye(NX) + a + 0.5 * a @ a
    x1 = step(x, gyro, accel, dt)
    fd = np.zeros((NX, NX))
    for j in range(NX):
        d = np.zeros(NX)
        d[j] = EPS[j]
        xp, xm = x.copy(), x.copy()
        boxplus(xp, d)
        boxplus(xm, -d)
        fd[:, j] = (boxminus(step(xp, gyro, accel, dt), x1) - boxminus(step(xm, gyro, accel, dt), x1)) / (2 * EPS[j])
    # scale-aware: entry (i, j) maps an error of size EPS[j] onto component i
    return float((np.abs(fd - phi) * EPS[None, :] / EPS[:, None]).max())


@pytest.mark.parametrize("seed", range(6))
def test_transition_matrix_matches_finite_differences(seed: int) -> None:
    """Phi agrees with the discrete step to second order in dt: the remaining difference
    (the midpoint integrator's curvature terms) shrinks ~4x when dt halves, which a wrong
    first-order term (an error in A) could not do."""
    rng = np.random.default_rng(seed)
    x = random_state(rng, fast=seed % 2 == 1)
    gyro = rng.normal(0, 1.0, 3)
    accel = np.array([0, 0, -9.8]) + rng.normal(0, 3.0, 3)
    e2 = _transition_error(x, gyro, accel, 2e-3)
    e1 = _transition_error(x, gyro, accel, 1e-3)
    assert e1 < 2e-5
    assert e1 < 0.35 * e2 + 1e-9, (e1, e2)
    # and the dynamics are really being tested: the off-identity part is not negligible
    a = error_jacobian(x, gyro, accel) * 1e-3
    assert np.abs(a).max() > 1e-3


def test_jacobian_has_expected_couplings() -> None:
    """Independent physics: velocity error grows as f_n x attitude error (small angles)."""
    x = np.zeros(NX)
    x[I_LAT] = 0.8
    f_b = np.array([0.0, 0.0, -9.81])
    a = error_jacobian(x, np.zeros(3), f_b)
    # level, yaw 0: a roll error tilts -g into east: d(vE)/d(roll) = -f_z = +g ... sign from C^T
    assert a[E_VE, E_ROLL] == pytest.approx(9.81, rel=1e-12)
    assert a[E_VN, E_PITCH] == pytest.approx(-9.81, rel=1e-12)
    np.testing.assert_allclose(a[E_VEL, E_BA], -np.eye(3), atol=1e-15)
    np.testing.assert_allclose(a[E_ATT, E_BG], -np.eye(3), atol=1e-15)


def _fd_measurement(fun, x: np.ndarray, m: int) -> np.ndarray:
    fd = np.zeros((m, NX))
    for j in range(NX):
        d = np.zeros(NX)
        d[j] = EPS[j]
        xp, xm = x.copy(), x.copy()
        boxplus(xp, d)
        boxplus(xm, -d)
        fd[:, j] = (fun(xp)[:m] - fun(xm)[:m]) / (2 * EPS[j])
    return fd


@pytest.mark.parametrize("seed", range(5))
def test_measurement_jacobians(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    x = random_state(rng)
    ref = np.array([x[I_LAT] + rng.normal(0, 1e-3), x[I_LON] + rng.normal(0, 1e-3), rng.uniform(0, 500)])
    ref_e = geodetic_to_ecef(ref)
    c_ref = C_n_e(ref[0], ref[1])
    z, H = position_model(x, ref_e, c_ref)
    np.testing.assert_allclose(_fd_measurement(lambda s: position_model(s, ref_e, c_ref)[0], x, 3), H[:3], atol=1e-6)
    for dim in (2, 3):
        _, H = velocity_model(x, dim)
        np.testing.assert_allclose(_fd_measurement(lambda s, d=dim: velocity_model(s, d)[0], x, dim), H[:dim], atol=1e-9)
    _, H = heading_model(x)
    np.testing.assert_allclose(_fd_measurement(lambda s: heading_model(s)[0], x, 1), H[:1], atol=1e-9)
    _, H = height_model(x)
    np.testing.assert_allclose(_fd_measurement(lambda s: height_model(s)[0], x, 1), H[:1], atol=1e-9)
    _, H = field_model(x)
    np.testing.assert_allclose(_fd_measurement(lambda s: field_model(s)[0], x, 3), H[:3], atol=1e-8)
    assert np.abs(H[:3, E_ATT]).max() > 0.01  # the attitude columns are really tested


def test_field_model_is_eq_2_35() -> None:
    """The predicted body field is R_b/nv (eq. 2.35, strapnav.frames) times the earth
    field plus the bias; H on the bias is the identity and on the field R_b/nv."""
    from strapnav.frames import C_b_nv

    rng = np.random.default_rng(21)
    for _ in range(20):
        x = random_state(rng)
        z, H = field_model(x)
        r = C_b_nv(x[E_ATT])
        np.testing.assert_allclose(z, r @ x[MAG_EARTH] + x[MAG_BIAS], atol=1e-12)
        np.testing.assert_allclose(H[:, E_MAG_EARTH], r, atol=1e-12)
        np.testing.assert_allclose(H[:, E_MAG_BIAS], np.eye(3), atol=0)
    # level, facing east (yaw 90 deg): body y points south, so a north field reads on -y
    x = np.zeros(NX)
    x[I_YAW] = np.pi / 2
    x[MAG_EARTH] = [0.2, 0.0, 0.4]
    z, H = field_model(x)
    np.testing.assert_allclose(z, [0.0, -0.2, 0.4], atol=1e-12)
    # d(z)/d(yaw): rotating the body further east turns the north field towards body -x
    np.testing.assert_allclose(H[:, E_YAW], [-0.2, 0.0, 0.0], atol=1e-12)


def test_magnetometer_states_are_random_walks() -> None:
    """The field and bias states do not move in propagation, have no rows in A, and get
    walk^2 dt of process noise (the params' values, not the packed ones)."""
    from strapnav.ekf.model import process_noise

    rng = np.random.default_rng(9)
    x = random_state(rng)
    y = step(x, rng.normal(0, 1, 3), np.array([0.0, 0.0, -9.8]), 0.01)
    np.testing.assert_array_equal(y[MAG_EARTH], x[MAG_EARTH])
    np.testing.assert_array_equal(y[MAG_BIAS], x[MAG_BIAS])
    a = error_jacobian_full(x, rng.normal(0, 1, 3), rng.normal(0, 5, 3), PARAMS)
    assert not np.any(a[E_MAG_EARTH]) and not np.any(a[E_MAG_BIAS])
    mp = FilterParams().mag
    q = process_noise(x, 0.5, 0.005, PARAMS)
    np.testing.assert_allclose(np.diag(q)[E_MAG_EARTH], mp.earth_walk**2 * 0.5, rtol=1e-12)
    np.testing.assert_allclose(np.diag(q)[E_MAG_BIAS], mp.bias_walk**2 * 0.5, rtol=1e-12)
    assert not np.any(q[E_MAG_EARTH][:, :E_MAG_EARTH.start]) and not np.any(q[E_MAG_BIAS][:, :E_MAG_EARTH.start])


def test_position_model_is_eq_2_23() -> None:
    """The predicted NED position equals eqs. 2.22-2.24 computed by strapnav.earth
    (with the GPS error state zero)."""
    from strapnav.earth import geodetic_to_ned

    rng = np.random.default_rng(7)
    for _ in range(20):
        x = random_state(rng)
        x[GPS_BIAS] = 0.0
        ref = x[POS] + np.array([1e-4, -2e-4, 30.0])
        z, _ = position_model(x, geodetic_to_ecef(ref), C_n_e(ref[0], ref[1]))
        np.testing.assert_allclose(z, geodetic_to_ned(x[POS], ref), atol=1e-6)


def test_boxplus_boxminus_round_trip() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = random_state(rng)
        d = rng.normal(0, 1, NX) * EPS * 10
        y = x.copy()
        boxplus(y, d)
        np.testing.assert_allclose(boxminus(y, x), d, rtol=1e-6, atol=1e-9)


def test_process_noise_added_in_place_equals_dense_q() -> None:
    from strapnav.ekf.model import add_process_noise, process_noise

    rng = np.random.default_rng(11)
    for _ in range(10):
        x = random_state(rng)
        P = np.zeros((NX, NX))
        add_process_noise(P, x, 0.02, 0.005, PARAMS)
        np.testing.assert_allclose(P, process_noise(x, 0.02, 0.005, PARAMS), rtol=1e-12, atol=1e-18)


def test_sparsity_pattern_covers_every_nonzero() -> None:
    """The covariance step multiplies only over A's declared pattern: nothing outside it."""
    from strapnav.ekf.model import A_COLS, A_ROWS

    mask = np.zeros((NX, NX), dtype=bool)
    mask[A_ROWS, A_COLS] = True
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = random_state(rng, fast=True)
        a = error_jacobian_full(x, rng.normal(0, 1, 3), rng.normal(0, 5, 3), PARAMS)
        assert not np.any(a[~mask])


def test_sparsity_pattern_has_no_structural_zero() -> None:
    """Every declared entry of A is non-zero at a generic state (the covariance step does
    no multiplication by a term the Jacobian never has), and none is declared twice."""
    from strapnav.ekf.model import A_COLS, A_ROWS

    pairs = list(zip(A_ROWS.tolist(), A_COLS.tolist(), strict=True))
    assert len(set(pairs)) == len(pairs)
    assert pairs == sorted(pairs)  # row-major: each row's products are summed in column order
    rng = np.random.default_rng(6)
    x = random_state(rng, fast=True)
    a = error_jacobian_full(x, rng.normal(0, 1, 3), rng.normal(0, 5, 3), PARAMS)
    assert np.all(a[A_ROWS, A_COLS] != 0.0)


def test_sparse_covariance_step_equals_dense_phi_p_phi_t() -> None:
    """The in-place covariance step (A's non-zero rows only) is (I + A dt) P (I + A dt)^T + Q
    formed densely, for full, random covariances."""
    from strapnav.ekf.model import process_noise, propagate_covariance_inplace

    rng = np.random.default_rng(7)
    for _ in range(20):
        x = random_state(rng, fast=True)
        g, f = rng.normal(0, 1, 3), rng.normal(0, 5, 3)
        L = rng.normal(0, 1, (NX, NX))
        P0 = L @ L.T + NX * np.eye(NX)
        dt = 0.02
        phi = np.eye(NX) + error_jacobian_full(x, g, f, PARAMS) * dt
        want = phi @ P0 @ phi.T + process_noise(x, dt, 0.005, PARAMS)
        P = P0.copy()
        propagate_covariance_inplace(P, x, g, f, dt, 0.005, PARAMS)
        np.testing.assert_allclose(P, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
        assert np.array_equal(P, P.T)


def _inflation_case(seed: int) -> tuple:
    """A random state and covariance, a reference 1e-4 rad away, the packed defaults, the
    predicted fix, H and a small fix noise R (the diagonal)."""
    rng = np.random.default_rng(300 + seed)
    x = random_state(rng)
    ref = np.array([x[I_LAT] + 1e-4, x[I_LON] - 1e-4, 100.0])
    ref_e, c_ref = geodetic_to_ecef(ref), C_n_e(ref[0], ref[1])
    a = rng.normal(size=(N_ERROR, N_ERROR))
    P0 = a @ a.T * 1e-2 + np.eye(N_ERROR)
    p = pack(FilterParams())
    zp, H = position_model(x, ref_e, c_ref)
    r = np.array([0.02, 0.03, 0.05])
    return x, ref_e, c_ref, P0, p, zp, H[:3], r


def _nis(P: np.ndarray, H: np.ndarray, r: np.ndarray, y: np.ndarray, rows: slice = slice(0, 3)) -> float:
    """y' S^-1 y of the part ``rows`` of a fix, by numpy's solver."""
    S = (H @ P @ H.T + np.diag(r))[rows, rows]
    return float(y[rows] @ np.linalg.solve(S, y[rows]))


def _gate(dof: int) -> float:
    from scipy.stats import chi2
    return float(chi2.ppf(FilterParams().gps.gate_pos, dof))


def _widened(P0: np.ndarray, P: np.ndarray) -> np.ndarray:
    """P - P0 must be a non-negative diagonal: the widening only adds variance."""
    d = P - P0
    np.testing.assert_array_equal(d, np.diag(np.diag(d)))
    assert np.all(np.diag(d) >= 0.0)
    return np.diag(d)


@pytest.mark.parametrize("baro_holds", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_inflation_widens_each_part_of_a_rejected_fix_by_its_own_nis(seed: int, baro_holds: bool) -> None:
    """``inflate_to_innovation`` tests the horizontal (2 dof) and the vertical (1 dof) part
    of a rejected fix on their own, against scipy's chi-square quantiles. For each part
    that fails it adds variance, and only variance (P - P0 is a non-negative diagonal):
    to north/east position, or to the height (the GPS down error state while the
    barometer holds the height), until that part of this fix is a 1-sigma one (NIS =
    dof, by numpy's solver); and to the velocity, times NIS / gate of the part. A fix
    inside the gate leaves P as it was."""
    from strapnav.ekf.aiding.gps import inflate_to_innovation
    from strapnav.ekf.state import E_D, E_E, E_GBD, E_N, E_VD, E_VE, E_VN

    x, ref_e, c_ref, P0, p, zp, H, r = _inflation_case(seed)
    far = zp + np.array([40.0, -25.0, 30.0])
    y = far - zp
    nis_h, nis_v = _nis(P0, H, r, y, slice(0, 2)), _nis(P0, H, r, y, slice(2, 3))
    assert nis_h > _gate(2) and nis_v > _gate(1)
    P = P0.copy()
    assert inflate_to_innovation(x, P, np.r_[far, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, baro_holds)
    d = _widened(P0, P)
    height = E_GBD if baro_holds else E_D
    assert np.flatnonzero(d).tolist() == sorted([E_N, E_E, height, E_VN, E_VE, E_VD])
    assert d[E_N] == d[E_E] > 0.0
    np.testing.assert_allclose(d[[E_VN, E_VE]], P0[[E_VN, E_VE], [E_VN, E_VE]] * (nis_h / _gate(2) - 1), rtol=1e-9)
    np.testing.assert_allclose(d[E_VD], P0[E_VD, E_VD] * (nis_v / _gate(1) - 1), rtol=1e-9)
    # H maps the origin's NED onto the vehicle's (1e-4 rad apart): within 1e-3 of dof
    assert _nis(P, H, r, y, slice(0, 2)) == pytest.approx(2.0, rel=1e-3)
    assert _nis(P, H, r, y, slice(2, 3)) == pytest.approx(1.0, rel=1e-3)
    # the readable path (plain Python: STRAPNAV_NO_NUMBA=1) gives the same P
    plain = getattr(inflate_to_innovation, "py_func", inflate_to_innovation)
    Pp = P0.copy()
    assert plain(x, Pp, np.r_[far, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, baro_holds)
    np.testing.assert_allclose(Pp, P, rtol=1e-13, atol=0)
    near = zp + 0.1
    P = P0.copy()
    assert not inflate_to_innovation(x, P, np.r_[near, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, baro_holds)
    np.testing.assert_array_equal(P, P0)


@pytest.mark.parametrize("seed", range(3))
def test_inflation_leaves_the_horizontal_of_a_fix_rejected_on_its_height(seed: int) -> None:
    """A fix that agrees horizontally but not in height (ERLE copter 218 at takeoff with a
    tuned set: 2.7 m against a height sigma of 0.22 m) widens only the vertical: nothing
    but the height (here the GPS down error state: the barometer holds the height) and
    the down velocity changes. Widening all six rows by the 3-dof NIS, as before,
    widened the horizontal at every rejected fix, to 443 m in 1.2 s there."""
    from strapnav.ekf.aiding.gps import inflate_to_innovation
    from strapnav.ekf.state import E_GBD, E_VD

    x, ref_e, c_ref, P0, p, zp, H, r = _inflation_case(seed)
    S = H @ P0 @ H.T + np.diag(r)
    z = zp + np.array([0.0, 0.0, 6.0 * np.sqrt(S[2, 2])])  # NIS 36 against the 1-dof gate 19.5
    assert _nis(P0, H, r, z - zp) > _gate(3) and _nis(P0, H, r, z - zp, slice(0, 2)) < _gate(2) / 10
    P = P0.copy()
    assert inflate_to_innovation(x, P, np.r_[z, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, True)
    d = _widened(P0, P)
    assert np.flatnonzero(d).tolist() == [E_VD, E_GBD]
    assert d[E_GBD] == pytest.approx(35.0 * S[2, 2], rel=1e-12)
    assert _nis(P, H, r, z - zp, slice(2, 3)) == pytest.approx(1.0, rel=1e-12)


def test_inflation_of_a_fix_only_its_3_dof_test_rejects() -> None:
    """Both parts inside their own gates but the whole fix outside (the three together are
    unlikely): the same variance goes to north, east and the height, making the whole
    fix NIS = 3; the velocity variance takes NIS / gate of the whole."""
    from strapnav.ekf.aiding.gps import inflate_to_innovation
    from strapnav.ekf.state import E_D, E_E, E_N, E_VD, E_VE, E_VN

    x, ref_e, c_ref, P0, p, zp, H, r = _inflation_case(0)
    S = H @ P0 @ H.T + np.diag(r)
    u = np.linalg.cholesky(S[:2, :2]) @ np.array([0.6, 0.8])  # horizontal NIS 1 along u
    y = np.r_[np.sqrt(0.9 * _gate(2)) * u, 0.0]
    y[2] = np.sqrt(0.9 * _gate(1) * S[2, 2])
    nis3 = _nis(P0, H, r, y)
    assert _nis(P0, H, r, y, slice(0, 2)) < _gate(2) and _nis(P0, H, r, y, slice(2, 3)) < _gate(1) < _gate(3) < nis3
    P = P0.copy()
    assert inflate_to_innovation(x, P, np.r_[zp + y, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, False)
    d = _widened(P0, P)
    assert np.flatnonzero(d).tolist() == [E_N, E_E, E_D, E_VN, E_VE, E_VD]
    assert d[E_N] == d[E_E] == d[E_D]
    np.testing.assert_allclose(d[[E_VN, E_VE, E_VD]], np.diag(P0)[[E_VN, E_VE, E_VD]] * (nis3 / _gate(3) - 1),
                               rtol=1e-9)  # NIS by two solvers
    assert _nis(P, H, r, y) == pytest.approx(3.0, rel=1e-3)


@pytest.mark.parametrize("seed", range(3))
def test_a_widening_and_a_fix_never_leave_less_uncertainty_than_the_fix_alone(seed: int) -> None:
    """The widened P is at least the old one, so the fix fused after it leaves at least
    the uncertainty the fix fused without it would (the Kalman posterior grows with the
    prior). With the position tied to the GPS error state, as fixes tie them, the old
    row-and-column scaling broke that: on ERLE copter 218 with a tuned set one fix after
    the widening took the horizontal sigma from 4.3 m to 0.15 m, below the 1.25 m
    before the widening. Checked here with a textbook Kalman update in numpy."""
    from strapnav.ekf.aiding.gps import inflate_to_innovation
    from strapnav.ekf.state import E_GB0, E_POS0

    x, ref_e, c_ref, P0, p, zp, H, r = _inflation_case(seed)
    for i in range(3):  # fix = position + GPS error known to 5 cm, each alone to 1.3 m
        P0[E_POS0 + i, :] = P0[:, E_POS0 + i] = P0[E_GB0 + i, :] = P0[:, E_GB0 + i] = 0.0
        P0[E_POS0 + i, E_POS0 + i] = P0[E_GB0 + i, E_GB0 + i] = 1.3**2
        P0[E_POS0 + i, E_GB0 + i] = P0[E_GB0 + i, E_POS0 + i] = -(1.3**2) + 0.05**2 / 2
    z = zp + np.array([3.0, -2.0, 0.5])

    def posterior(P: np.ndarray) -> np.ndarray:
        S = H @ P @ H.T + np.diag(r)
        K = P @ H.T @ np.linalg.inv(S)
        return P - K @ S @ K.T

    P = P0.copy()
    assert inflate_to_innovation(x, P, np.r_[z, 0.0, 0.0, 0.0], r, p, ref_e, c_ref, True)
    _widened(P0, P)
    assert np.linalg.eigvalsh(posterior(P) - posterior(P0)).min() > -1e-12
    # the scaling it replaces: rows and columns of position and velocity times k
    k = np.ones(N_ERROR)
    k[E_POS0:E_POS0 + 6] = np.sqrt(_nis(P0, H, r, z - zp) / _gate(3))
    scaled = P0 * np.outer(k, k)
    assert np.linalg.eigvalsh(posterior(scaled) - posterior(P0)).min() < -0.1
