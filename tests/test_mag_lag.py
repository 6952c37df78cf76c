"""The magnetometer's lag behind its time stamps: compensated, measured, configured.

References independent of the code under test: a body turning at a constant rate
(scipy's rotation algebra gives the field at any instant), simulated flights whose
compass samples are stamped a known time late (``simulate(mag_lag_s=...)``), and the
real ArduPilot logs, whose lag the innovations show without any compensation.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import shared_log
from strapnav.ekf.aiding.mag import compensate_lag, measured_lag
from strapnav.errors import InputError
from strapnav.io import open_log
from strapnav.io.ardupilot import MAG_LAG_S
from strapnav.io.dataflash_writer import write_dataflash
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.pipeline.profile import log_specific
from strapnav.sim import simulate
from strapnav.tuning.fit import pooled_lag, tune


def test_a_lagged_sample_is_turned_to_the_attitude_at_its_stamp() -> None:
    """A body turning at a constant body rate omega: its attitude (body to earth) at t
    is C0 exp([omega t]x); the earth field in the body frame is C(t)^T m_n. A sample
    taken at t - lag and turned over the lag equals the field at t."""
    rng = np.random.default_rng(5)
    m_n = np.array([0.21, 0.02, 0.43])
    for _ in range(20):
        omega = rng.normal(0.0, 2.0, 3)
        c0 = Rotation.from_rotvec(rng.normal(0.0, 1.0, 3))
        t, lag = rng.uniform(0.0, 3.0), rng.uniform(0.0, 0.2)

        def body_field(s: float, omega: np.ndarray = omega, c0: Rotation = c0) -> np.ndarray:
            return (c0 * Rotation.from_rotvec(omega * s)).inv().apply(m_n)

        got = compensate_lag(body_field(t - lag)[None, :], omega[None, :], lag)[0]
        np.testing.assert_allclose(got, body_field(t), rtol=0, atol=1e-14)
        assert np.linalg.norm(body_field(t - lag) - body_field(t)) > 1e-4  # it did turn
    # no lag: the samples themselves
    z = rng.normal(size=(4, 3))
    np.testing.assert_array_equal(compensate_lag(z, rng.normal(size=(4, 3)), 0.0), z)


def test_a_simulated_lag_is_measured_and_its_compensation_removes_it() -> None:
    """A multirotor whose compass samples are stamped 50 ms late: without compensation
    the 3-axis innovations show a lag of 30-60 ms (the filter absorbs a little of it);
    compensating 50 ms leaves under 10 ms, with a lower 3-axis NIS."""
    r = simulate("multirotor", seed=1, duration_s=120.0, imu_rate_hz=100.0, mag_lag_s=0.05)
    runs = {}
    for d in (0.0, 0.05):
        p = FilterParams()
        p.mag.delay_s = d
        sol = replay(r.log, p)
        lag = measured_lag(sol.innovations, r.log.imu)
        assert lag is not None
        runs[d] = (lag, sol.innovations.summary()["mag3d"]["mean_nis"])
    (lag0, _), nis0 = runs[0.0]
    (lag5, sd5), nis5 = runs[0.05]
    assert 0.03 < lag0 < 0.06, lag0
    assert abs(lag5) < 0.01 and sd5 < 0.005, (lag5, sd5)
    assert nis5 < nis0


def test_no_lag_is_found_where_there_is_none() -> None:
    """The same flight stamped on time: what the innovations show is well under the
    lags of the real logs (36-66 ms)."""
    r = simulate("multirotor", seed=1, duration_s=120.0, imu_rate_hz=100.0)
    lag = measured_lag(replay(r.log, FilterParams()).innovations, r.log.imu)
    assert lag is not None and abs(lag[0]) < 0.015, lag


def test_tune_measures_the_lag() -> None:
    """``tune`` writes the lag it measured as ``mag.delay_s`` (not auto), from runs that
    compensate it: a 90 s flight stamped 40 ms late comes out at 25-60 ms."""
    r = simulate("multirotor", seed=3, duration_s=90.0, imu_rate_hz=50.0, mag_lag_s=0.04)
    res = tune([r.log], FilterParams(), tunables=("baro.sigma",), fit_delay=False, jobs=1)
    info = "\n".join(res.lines())
    assert res.mag_lag is not None, info
    assert 0.025 < res.params.mag.delay_s < 0.06 and not res.params.mag.delay_auto, info
    assert "mag.delay_s" in info and "3-axis innovations" in info
    assert pooled_lag([None, (0.04, 0.01), (0.06, 0.01)]) == pytest.approx((0.05, 0.01 / np.sqrt(2)))
    assert pooled_lag([None]) is None


def test_an_ardupilot_log_has_its_compass_lag_compensated() -> None:
    """ALD_0036 (ArduCopter 3.4, compass records at 10 Hz): the reader reports
    ArduPilot's lag; without it the 3-axis innovations show over 40 ms (66 measured),
    with it (the default) under 20 ms. A synthetic DataFlash log is not ArduPilot's."""
    log = open_log(shared_log("ALD_log_0036_mechanical_failure.bin"), quiet=True)
    assert log.meta["mag_lag_s"] == MAG_LAG_S
    assert log_specific(FilterParams(), log).mag.delay_s == MAG_LAG_S
    sol = replay(log, FilterParams())
    lag = measured_lag(sol.innovations, log.imu)
    assert lag is not None and abs(lag[0]) < 0.02, lag
    p = FilterParams()
    p.mag.delay_auto = False
    raw = measured_lag(replay(log, p).innovations, log.imu)
    assert raw is not None and raw[0] > 0.04, raw


def test_a_synthetic_dataflash_log_has_no_lag(tmp_path) -> None:  # noqa: ANN001
    r = simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=50.0)
    path = tmp_path / "sim.bin"
    write_dataflash(path, r.log.imu, r.log.gps, r.log.mag, r.log.baro)
    assert "mag_lag_s" not in open_log(path, quiet=True).meta


@pytest.mark.parametrize("value", [-0.01, 0.6])
def test_the_lag_parameter_is_bounded(value: float) -> None:
    with pytest.raises(InputError, match="mag.delay_s"):
        FilterParams.from_dict({"mag": {"delay_s": value}})
