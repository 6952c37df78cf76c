"""Zero side force on a fixed wing (strapnav.ekf.aiding.side): the windows, which
vehicles it runs on, and what it does on simulated fixed wings with truth: the lateral
accelerometer bias is learned in straight flight, before the first bank, and the roll
with it; the filterpy engine and the compiled kernel agree on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.ekf.aiding import side
from strapnav.ekf.state import BA, E_BA, K_SIDE
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.pipeline.profile import apply_profile, fixed_wing, log_specific
from strapnav.sensors import ImuSamples
from strapnav.sim import simulate
from test_engine_kernel import _compare


def _fixed_wing_params() -> FilterParams:
    p = FilterParams()
    p.imu.fixed_wing = True
    return p


def test_window_mean_and_its_variance() -> None:
    """One window's event is the samples' mean body-y specific force with the variance of
    that mean (np.mean, np.var / n), stamped at the closing sample; too few samples or a
    non-finite one give none."""
    rng = np.random.default_rng(3)
    accel = np.column_stack([rng.normal(0, 1, 50), rng.normal(0.2, 0.3, 50), rng.normal(-9.8, 0.3, 50)])
    ev = side._close(np.zeros((50, 3)), accel, 123)
    assert ev is not None and ev.kind[0] == K_SIDE and ev.t_us[0] == 123 and ev.dim[0] == 1
    assert ev.z[0, 0] == pytest.approx(np.mean(accel[:, 1]), abs=1e-12)
    assert ev.r[0, 0] == pytest.approx(np.var(accel[:, 1]) / 50, rel=1e-9)
    assert side._close(np.zeros((9, 3)), accel[:9], 1) is None
    bad = accel.copy()
    bad[4, 1] = np.nan
    assert side._close(np.zeros((50, 3)), bad, 1) is None


def test_replay_events_equal_the_streaming_windows() -> None:
    """Replay cuts the whole log at once, a live stream one sample at a time: the same
    windows, stamps and bits."""
    rng = np.random.default_rng(8)
    n = 1100
    t = 1_000_000 + np.arange(n, dtype=np.int64) * 5000 + rng.integers(-300, 300, n)
    gyro = rng.normal(0, 0.01, (n, 3))
    accel = np.column_stack([rng.normal(1, 1, n), rng.normal(-0.1, 0.4, n), rng.normal(-9.8, 0.5, n)])
    imu = ImuSamples(t, gyro, accel)
    batch = side.events(imu, _fixed_wing_params())
    w = side.Windows(1.0)
    got = [e for e in (w.push(int(t[i]), gyro[i], accel[i]) for i in range(n)) if e is not None]
    assert len(batch) == len(got) == 5  # 5.5 s: five windows closed
    for i, e in enumerate(got):
        assert e.t_us[0] == batch.t_us[i]
        np.testing.assert_array_equal(e.z[0], batch.z[i])
        np.testing.assert_array_equal(e.r[0], batch.r[i])
    assert len(side.events(imu, FilterParams())) == 0  # not a fixed wing
    off = _fixed_wing_params()
    off.imu.side_force = False
    assert len(side.events(imu, off)) == 0


@pytest.mark.parametrize(("meta", "expected"), [
    ({"vehicle": "fixedwing"}, True),
    ({"vehicle": "multirotor"}, False),
    ({"vehicle_type": "FIXED_WING", "firmware": "ArduPlane V4.3.0"}, True),
    ({"vehicle_type": "FIXED_WING", "firmware": "ArduPlane V3.10.0-dev", "params": {"Q_ENABLE": 1.0}}, False),
    ({"vehicle_type": "QUADROTOR"}, False),
    ({"firmware": "ArduPlane V4.0.8", "params": {"Q_ENABLE": 0.0}}, True),
    ({"firmware": "ArduCopter V3.3-dev"}, False),
    ({"firmware": "PX4 v1.15.0", "params": {"MAV_TYPE": 1.0}}, True),
    ({"firmware": "PX4 v1.15.0", "params": {"MAV_TYPE": 22.0}}, False),  # VTOL
    ({}, False),
])
def test_which_vehicles_are_fixed_wings(meta: dict, expected: bool) -> None:
    assert fixed_wing(meta) is expected


def test_off_below_the_low_imu_rate() -> None:
    """A fixed wing logged at 10 Hz (decimated readings, the vibration aliased into
    them) gets no side-force updates; at 100 Hz it does."""
    rng = np.random.default_rng(2)
    for rate, on in ((10.0, False), (100.0, True)):
        t = (np.arange(40) * 1e6 / rate).astype(np.int64)
        g, a = rng.normal(0, 0.01, (40, 3)), rng.normal(0, 0.3, (40, 3)) + [0.0, 0.0, -9.8]
        p = apply_profile(FilterParams(), t, g, a, is_fixed_wing=True)
        assert p.imu.fixed_wing and p.imu.side_force_active is on
    r = simulate("fixedwing", seed=1, duration_s=5.0, imu_rate_hz=100.0, with_mag=False)
    assert log_specific(FilterParams(), r.log).imu.side_force_active
    m = simulate("multirotor", seed=1, duration_s=5.0, imu_rate_hz=100.0, with_mag=False)
    assert not log_specific(FilterParams(), m.log).imu.fixed_wing


@pytest.fixture(scope="module")
def fw0() -> dict:
    """Fixed wing, seed 0, no magnetometer, 100 Hz, to just before its first bank
    (58 s): its lateral accelerometer bias is -0.09 m/s^2, 0.52 deg of roll."""
    r = simulate("fixedwing", seed=0, duration_s=56.0, imu_rate_hz=100.0, with_mag=False)
    out = {"r": r}
    for name, on in (("on", True), ("off", False)):
        p = FilterParams()
        p.imu.side_force = on
        out[name] = replay(r.log, p, rate_hz=10.0)
    return out


def test_the_lateral_bias_is_learned_before_the_first_bank(fw0: dict) -> None:
    """In the 40 s of straight flight after the take-off run the windows' mean lateral
    force measures the y bias: at the end it is within 3 sigma of the truth and
    0.02 m/s^2 (sigma 0.07, the prior's 0.2), where without the source it stays
    near its levelled 0. The roll from 15 s after the run to the end: 0.2-0.3 deg RMS, against
    the 0.5-0.8 deg that b_y / g leaves without it."""
    r, on, off = fw0["r"], fw0["on"], fw0["off"]
    truth = r.truth
    b_true = truth.accel_bias[-1, 1]
    err = on.x[-1, BA][1] - b_true
    sd = on.sd[-1, E_BA][1]
    assert abs(err) <= 3.0 * sd and abs(err) < 0.02 and sd < 0.1, (err, sd)
    assert abs(off.x[-1, BA][1] - b_true) > 0.06
    used = on.innovations.used & (on.innovations.kind == K_SIDE)
    assert used.sum() > 30 and (off.innovations.kind == K_SIDE).sum() == 0
    t_true = (truth.t_us - truth.t_us[0]) * 1e-6
    start = t_true[np.argmax(np.hypot(*truth.vel_ned[:, :2].T) > 1.0)] + 15.0
    rms = []
    for sol in (on, off):
        t = (sol.t_us - truth.t_us[0]) * 1e-6
        e = np.degrees(sol.euler[:, 0] - np.interp(t, t_true, truth.euler[:, 0]))[t >= start]
        rms.append(float(np.sqrt(np.mean(e**2))))
    assert rms[0] < 0.3 and rms[1] > 0.45, rms
    assert math.degrees(abs(b_true)) / 9.8 * 0.8 < rms[1]  # off: the bias over g


def test_multirotor_has_no_side_force_updates() -> None:
    r = simulate("multirotor", seed=1, duration_s=40.0, imu_rate_hz=50.0, with_mag=False)
    sol = replay(r.log, FilterParams(), rate_hz=5.0)
    assert (sol.innovations.kind == K_SIDE).sum() == 0 and "side" not in sol.innovations.summary()


def test_engine_and_kernel_agree_with_side_force() -> None:
    r = simulate("fixedwing", seed=2, duration_s=45.0, imu_rate_hz=100.0, with_mag=False)
    p = FilterParams()
    k = replay(r.log, p, engine="kernel")
    f = replay(r.log, p, engine="filterpy")
    _compare(k, f)
    ik, jf = k.innovations, f.innovations
    sk, sf = ik.used & (ik.kind == K_SIDE), jf.used & (jf.kind == K_SIDE)
    assert sk.sum() == sf.sum() > 10
    np.testing.assert_allclose(ik.nis[sk], jf.nis[sf], rtol=1e-6, atol=1e-12)


def test_live_fusion_of_a_fixed_wing_tlog_equals_replay(tmp_path) -> None:  # noqa: ANN001
    """The live link learns the vehicle type from its HEARTBEAT (MAV_TYPE_FIXED_WING,
    ahead of the IMU in the tlog), replay from the tlog's: both fuse the side force, and
    the rows are the same."""
    from strapnav.io.tlog import iter_tlog, read_tlog
    from strapnav.pipeline.live import LiveFusion

    res = simulate("fixedwing", seed=1, duration_s=40.0, imu_rate_hz=100.0, with_mag=False)
    path = tmp_path / "fw.tlog"
    res.write_tlog(path)
    log = read_tlog(path)
    assert fixed_wing(log.meta)
    from strapnav.commands.info import describe

    assert "  fixed wing: replay fuses zero side force (imu.side_force)" in describe(log)
    sol = replay(log)
    assert (sol.innovations.used & (sol.innovations.kind == K_SIDE)).sum() > 5
    rows = []
    f = LiveFusion(on_final=rows.append)
    for ts, m in iter_tlog(path.read_bytes()):
        f.add(m, ts)
    f.finish()
    assert f.nav.params.imu.side_force_active
    np.testing.assert_array_equal(np.array([r.t_us for r in rows], dtype=np.int64), sol.t_us)
    np.testing.assert_allclose(np.array([r.x for r in rows]), sol.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.array([r.sd for r in rows]), sol.sd, rtol=0, atol=1e-9)
