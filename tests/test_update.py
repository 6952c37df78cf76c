"""The gated Joseph-form update every source goes through (strapnav.ekf.update), against
the textbook formulas written densely with numpy."""

from __future__ import annotations

import numpy as np
import pytest

from strapnav.ekf.state import E_PITCH, E_ROLL, E_VEL, E_YAW, I_LAT, I_VN, I_YAW, N_ERROR, N_NOMINAL
from strapnav.ekf.update import kalman_update


def _problem(rng: np.random.Generator, m: int, sparse: bool) -> tuple:
    L = rng.normal(0, 1, (N_ERROR, N_ERROR))
    P = L @ L.T * 0.05 + np.eye(N_ERROR) * 0.1
    if sparse:  # a GPS-like H: a few non-zeros per row
        H = np.zeros((m, N_ERROR))
        for a in range(m):
            H[a, rng.choice(N_ERROR, 3, replace=False)] = rng.normal(0, 1, 3)
    else:  # a magnetometer-like H: most of a row
        H = rng.normal(0, 1, (m, N_ERROR))
        H[:, : E_VEL.stop] = 0.0  # no position or velocity
    A = rng.normal(0, 0.3, (m, m))
    R = A @ A.T + np.eye(m) * 0.2
    y = rng.normal(0, 0.3, m)
    x = np.zeros(N_NOMINAL)
    x[I_LAT] = 0.7
    return x, P, y, H, R


def _joseph(P: np.ndarray, H: np.ndarray, R: np.ndarray, K: np.ndarray) -> np.ndarray:
    ikh = np.eye(N_ERROR) - K @ H
    return ikh @ P @ ikh.T + K @ R @ K.T


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("sparse", [True, False])
def test_update_is_the_textbook_joseph_form(m: int, sparse: bool) -> None:
    rng = np.random.default_rng(10 * m + sparse)
    for _ in range(5):
        x, P0, y, H, R = _problem(rng, m, sparse)
        S_want = H @ P0 @ H.T + R
        K_want = P0 @ H.T @ np.linalg.inv(S_want)
        x1, P1 = x.copy(), P0.copy()
        nis, acc, S, K = kalman_update(x1, P1, y, H, R, 1e9)
        assert acc
        np.testing.assert_allclose(S, S_want, rtol=1e-12)
        np.testing.assert_allclose(K, K_want, rtol=1e-10, atol=1e-12)
        assert nis == pytest.approx(float(y @ np.linalg.solve(S_want, y)), rel=1e-10)
        np.testing.assert_allclose(P1, _joseph(P0, H, R, K_want), rtol=1e-10, atol=1e-12)
        assert np.array_equal(P1, P1.T)
        # the correction K y reaches the (additive) velocity states as it is
        np.testing.assert_allclose(x1[I_VN:I_VN + 3], (K_want @ y)[E_VEL], rtol=1e-10, atol=1e-14)


def test_a_gated_update_changes_nothing_and_held_tilt_is_not_moved() -> None:
    rng = np.random.default_rng(3)
    x, P0, y, H, R = _problem(rng, 3, False)
    x1, P1 = x.copy(), P0.copy()
    nis, acc, _, _ = kalman_update(x1, P1, y, H, R, 1e-6)
    assert not acc and nis > 1e-6
    assert np.array_equal(x1, x) and np.array_equal(P1, P0)
    # roll and pitch as consider states: zero gain rows, and P is the Joseph form of that gain
    x2, P2 = x.copy(), P0.copy()
    _, acc, S, K = kalman_update(x2, P2, y, H, R, 1e9, True)
    assert acc
    K_want = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    K_want[[E_ROLL, E_PITCH]] = 0.0
    assert np.all(K[[E_ROLL, E_PITCH]] == 0.0)
    np.testing.assert_allclose(P2, _joseph(P0, H, R, K_want), rtol=1e-10, atol=1e-12)


def test_held_yaw_is_not_moved_and_its_covariance_is_the_joseph_form_of_that_gain() -> None:
    """``hold_yaw`` (a start without a heading, strapnav.ekf.aiding.holds_yaw): the yaw gain
    row is zero, the yaw stays where it was, and P is the exact covariance of the gain
    used, so the yaw variance can only stay or grow, never fall."""
    rng = np.random.default_rng(4)
    for sparse in (True, False):
        x, P0, y, H, R = _problem(rng, 3, sparse)
        H[:, E_YAW] = rng.normal(0, 1, 3)  # the update would read the yaw
        x1, P1 = x.copy(), P0.copy()
        _, acc, _, K = kalman_update(x1, P1, y, H, R, 1e9, False, True)
        assert acc
        K_want = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
        assert abs(K_want[E_YAW]).max() > 1e-3  # unheld, the yaw would move
        K_want[E_YAW] = 0.0
        assert np.all(K[E_YAW] == 0.0) and x1[I_YAW] == x[I_YAW]
        np.testing.assert_allclose(P1, _joseph(P0, H, R, K_want), rtol=1e-10, atol=1e-12)
        assert P1[E_YAW, E_YAW] >= P0[E_YAW, E_YAW] - 1e-12
