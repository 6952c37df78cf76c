"""Twins that must agree: the scalar earth/frame functions the compiled filter uses
(``strapnav.ekf.model``) against the vectorised ones of ``strapnav.earth`` /
``strapnav.frames`` (which are checked against pymap3d and published values in
test_earth.py / test_frames.py), and the batch and streaming forms of the output epochs."""

from __future__ import annotations

import numpy as np
import pytest

from strapnav import earth, frames
from strapnav.ekf import model
from strapnav.pipeline.epochs import output_due, output_mask

RNG = np.random.default_rng(42)
N = 400


def _points() -> np.ndarray:
    lat = RNG.uniform(-1.55, 1.55, N)
    lon = RNG.uniform(-np.pi, np.pi, N)
    h = RNG.uniform(-400.0, 20_000.0, N)
    return np.stack([lat, lon, h], axis=1)


def test_radii_gravity_ecef_and_rotation_scalar_equals_vectorised() -> None:
    llh = _points()
    m_v = earth.meridian_radius(llh[:, 0])
    n_v = earth.prime_vertical_radius(llh[:, 0])
    g_v = earth.normal_gravity(llh[:, 0], llh[:, 2])
    e_v = earth.geodetic_to_ecef(llh)
    for i, (lat, lon, h) in enumerate(llh):
        m, n = model.radii(lat)
        assert m == pytest.approx(m_v[i], rel=1e-14) and n == pytest.approx(n_v[i], rel=1e-14)
        g, dg = model.gravity(lat, h)
        assert g == pytest.approx(g_v[i], rel=1e-12)
        # the height derivative against a central difference of the vectorised gravity
        fd = (earth.normal_gravity(lat, h + 1.0) - earth.normal_gravity(lat, h - 1.0)) / 2.0
        assert dg == pytest.approx(float(fd), rel=1e-6)
        np.testing.assert_allclose(model.geodetic_to_ecef(lat, lon, h), e_v[i], rtol=0, atol=1e-8)
        np.testing.assert_allclose(model.C_n_e(lat, lon), earth.C_n_e(lat, lon), rtol=0, atol=1e-15)


def test_attitude_and_euler_rates_scalar_equals_vectorised() -> None:
    euler = np.stack([RNG.uniform(-np.pi, np.pi, N), RNG.uniform(-1.5, 1.5, N),
                      RNG.uniform(-np.pi, np.pi, N)], axis=1)
    w = RNG.normal(0.0, 1.0, (N, 3))
    c_v = frames.C_nv_b(euler)
    r_v = frames.euler_rates(euler, w)
    for i, (r, p, y) in enumerate(euler):
        np.testing.assert_allclose(model.C_nv_b(r, p, y), c_v[i], rtol=0, atol=1e-15)
        np.testing.assert_allclose(model.euler_rate(r, p, w[i]), r_v[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model._euler_rate3(r, p, *w[i]), r_v[i], rtol=1e-12, atol=1e-12)
    a = RNG.uniform(-50.0, 50.0, N)
    np.testing.assert_allclose([model.wrap(v) for v in a], frames.wrap_pi(a), rtol=0, atol=1e-12)


def test_velocity_rates_scalar_equals_vectorised() -> None:
    llh = _points()
    llh[:, 0] = np.clip(llh[:, 0], -1.4, 1.4)
    v = RNG.normal(0.0, 30.0, (N, 3))
    f = RNG.normal(0.0, 5.0, (N, 3))
    g = earth.normal_gravity(llh[:, 0], llh[:, 2])
    ref = earth.ned_velocity_rates(llh, v, f)
    for i in range(N):
        got = model.velocity_rate(llh[i, 0], llh[i, 2], v[i], f[i], g[i], False)
        np.testing.assert_allclose(got, ref[i], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rate_hz", [50.0, 7.0, 200.0])
def test_output_epochs_batch_equals_stream(rate_hz: float) -> None:
    """The batch mask and the streaming rule pick the same IMU samples, on an irregular
    clock with gaps (the first sample of a run is always an epoch)."""
    dt = RNG.choice([2_500, 5_000, 4_999, 10_000, 333_333], size=3000, p=[0.3, 0.4, 0.1, 0.19, 0.01])
    t = 1_234_567 + np.cumsum(dt).astype(np.int64)
    mask = output_mask(t, rate_hz)
    last = None
    got = []
    for tk in t.tolist():
        due, b = output_due(tk, last, rate_hz)
        if due:
            last = b
        got.append(due)
    np.testing.assert_array_equal(np.array(got), mask)
    # and a mask is what it says: the first sample of every 1/rate bin
    bins = np.floor(t / (1e6 / rate_hz)).astype(np.int64)
    assert mask.sum() == np.unique(bins).size
