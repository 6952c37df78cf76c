"""Zero angular rate updates (strapnav.ekf.aiding.zaru): the rest windows, their
streaming twin, and what they do to the gyro bias of a simulated flight with truth."""

from __future__ import annotations

import numpy as np
import pytest

from strapnav.ekf.aiding import zaru
from strapnav.ekf.state import BG, E_BG, K_ZARU
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sensors import ImuSamples
from strapnav.sim import simulate

G = 9.80665


def _rest(n: int, rng: np.random.Generator, bias: np.ndarray, rate_noise: float = 0.02) -> tuple:
    gyro = bias + rng.normal(0.0, rate_noise, (n, 3))
    accel = np.array([0.0, 0.0, -G]) + rng.normal(0.0, 0.1, (n, 3))
    return gyro, accel


def test_a_rest_window_gives_the_mean_rate_and_its_variance() -> None:
    rng = np.random.default_rng(3)
    bias = np.array([0.004, -0.007, 0.002])
    gyro, accel = _rest(200, rng, bias)
    mean, var = zaru.window_event(gyro, accel)
    np.testing.assert_allclose(mean, gyro.mean(axis=0), rtol=0, atol=1e-15)
    # the mean is within 4 sigma of the true bias, and sigma is the noise over sqrt(n)
    assert np.all(np.abs(mean - bias) < 4 * 0.02 / np.sqrt(200))
    np.testing.assert_allclose(np.sqrt(var), 0.02 / np.sqrt(200), rtol=0.15)


def test_motion_vibration_and_short_windows_are_not_rest() -> None:
    rng = np.random.default_rng(4)
    gyro, accel = _rest(200, rng, np.zeros(3))
    turning = gyro.copy()
    turning[100:, 2] += 0.08  # half a window turning at 4.6 deg/s
    assert zaru.window_event(turning, accel) is None
    shaking = accel + rng.normal(0.0, 1.0, accel.shape)  # props spinning on the ground
    assert zaru.window_event(gyro, shaking) is None
    assert zaru.window_event(gyro[: zaru.MIN_SAMPLES - 1], accel[: zaru.MIN_SAMPLES - 1]) is None
    bad = gyro.copy()
    bad[5, 0] = np.nan
    assert zaru.window_event(bad, accel) is None


def test_a_short_fast_stretch_spoils_only_its_own_window() -> None:
    """Five windows of 200 samples in one call: a fifth of the third turns at 0.12 rad/s
    (its window's mean rate 0.024, under STILL_RATE 0.05; that stretch's mean is over
    it), and so does a fifth of the last one's (the window that runs to the end of the
    arrays). Those two are not at rest; the others are, with the means of their own
    samples."""
    rng = np.random.default_rng(6)
    gyro, accel = _rest(1000, rng, np.zeros(3), rate_noise=0.005)
    gyro[440:480, 2] += 0.12
    gyro[960:1000, 2] += 0.12
    starts = np.arange(0, 1000, 200)
    rest, mean, var = zaru.window_events(gyro, accel, starts)
    assert rest.tolist() == [True, True, False, True, False]
    assert abs(gyro[400:600, 2].mean()) < 0.05  # the whole window's mean alone would pass
    for i in (0, 1, 3):
        np.testing.assert_allclose(mean[i], gyro[starts[i]:starts[i] + 200].mean(axis=0), rtol=0, atol=1e-15)
    # the same samples window by window
    for i in range(5):
        one = zaru.window_event(gyro[starts[i]:starts[i] + 200], accel[starts[i]:starts[i] + 200])
        assert (one is not None) == rest[i]


def test_streamed_windows_equal_the_logs_events() -> None:
    """Live (sample by sample) and replay (the whole log) give the same events, to the bit,
    stamped with the sample that closes each window."""
    rng = np.random.default_rng(5)
    n = 1500  # 7.5 s at 200 Hz, with a turn in the middle
    t = 1_000_000 + np.arange(n, dtype=np.int64) * 5000 + rng.integers(-300, 300, n)
    gyro, accel = _rest(n, rng, np.array([0.003, 0.0, -0.004]))
    gyro[500:900, 2] += 0.3
    imu = ImuSamples(t, gyro, accel)
    batch = zaru.events(imu, FilterParams())
    w = zaru.Windows(1.0)
    got = [w.push(int(t[i]), gyro[i], accel[i]) for i in range(n)]
    got = [e for e in got if e is not None]
    assert len(batch) == len(got) == 4  # 7 windows closed; the turn spoils three
    for i, e in enumerate(got):
        assert e.kind[0] == K_ZARU and e.t_us[0] == batch.t_us[i] == e.t_arr[0]
        np.testing.assert_array_equal(e.z[0], batch.z[i])
        np.testing.assert_array_equal(e.r[0], batch.r[i])
    # each stamp is the first sample of the next window on the grid from the first sample
    k = (t - t[0]) // 1_000_000
    assert set(batch.t_us.tolist()) <= set(t[np.flatnonzero(np.diff(k)) + 1].tolist())
    off = FilterParams()
    off.imu.zaru = False
    assert len(zaru.events(imu, off)) == 0


@pytest.fixture(scope="module")
def flights() -> dict:
    res = simulate("multirotor", seed=2, duration_s=60.0, imu_rate_hz=100.0)
    off = FilterParams()
    off.imu.zaru = False
    return {"res": res, "on": replay(res.log, FilterParams()), "off": replay(res.log, off)}


def test_rest_before_takeoff_measures_the_gyro_bias(flights: dict) -> None:
    """16 s at rest: the gyro-z bias, which a heading at 0.5 rad cannot show, is known a
    second before takeoff to its true value within 3 sigma, with sigma under 1 mrad/s
    (the simulated gyro's 2 mrad/s per 1-s window with the 1 mrad/s floor, over 15
    windows: 0.6; 10 mrad/s without the updates); the updates stop at the first
    motion."""
    res, on, off = flights["res"], flights["on"], flights["off"]
    tr = res.truth
    moving = np.linalg.norm(tr.vel_ned, axis=1) > 1.0
    t_takeoff = tr.t_us[np.argmax(moving)]
    t_check = t_takeoff - 1_000_000
    k_on = int(np.searchsorted(on.t_us, t_check))
    k_off = int(np.searchsorted(off.t_us, t_check))
    true_bg = tr.gyro_bias[np.searchsorted(tr.t_us, t_check)]
    err = on.x[k_on, BG] - true_bg
    sd = on.sd[k_on, E_BG]
    assert np.all(sd < 1e-3), sd
    assert np.all(np.abs(err) < 3 * sd), (err, sd)
    assert off.sd[k_off, E_BG][2] > 5e-3  # the z axis without them
    il = on.innovations
    used = il.used & (il.kind == K_ZARU)
    acc = used & il.accepted
    assert acc.sum() >= 14
    # the accepted windows all ended before the vehicle started to move (5 cm/s); the one
    # the start of motion falls in (16-17 s, turning at up to 30 mrad/s) fails the gate
    t_move = tr.t_us[np.argmax(np.linalg.norm(tr.vel_ned, axis=1) > 0.05)]
    assert np.all(il.t_us[acc] <= t_move)
    assert np.all(il.t_us[used] <= t_takeoff + 1_000_000)  # none after the first motion


def test_the_first_motion_widens_a_rest_measured_bias_only(flights: dict) -> None:
    """At the first motion the gyro-bias variance grows by imu.gyro_bias_takeoff_sigma^2
    when zero-rate updates measured it; a filter that starts in motion (no magnetometer,
    the GSF's yaw) keeps the aligner's rest bias sigma."""
    on, tr = flights["on"], flights["res"].truth
    t_takeoff = tr.t_us[np.argmax(np.linalg.norm(tr.vel_ned, axis=1) > 1.0)]
    before = on.sd[int(np.searchsorted(on.t_us, t_takeoff - 500_000)), E_BG]
    after = on.sd[int(np.searchsorted(on.t_us, t_takeoff + 500_000)), E_BG]
    q = FilterParams().imu.gyro_bias_takeoff_sigma
    np.testing.assert_allclose(after**2, before**2 + q**2, rtol=0.05)
    r = simulate("fixedwing", seed=0, duration_s=30.0, imu_rate_hz=100.0, with_mag=False)
    sol = replay(r.log, FilterParams())
    assert sol.init.yaw_source == "gsf"
    p0 = np.sqrt(np.diag(sol.init.P0)[E_BG])
    np.testing.assert_allclose(sol.sd[5, E_BG], p0, rtol=0.01)
    assert np.all(p0 < 2e-3)  # the aligner's rest measurement, not the 10 mrad/s prior

