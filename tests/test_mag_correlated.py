"""Is the yaw 1-sigma honest when the compass error is time-correlated, as on real
vehicles? The shared real logs' 3-axis innovations are 0.004-0.014 gauss per axis with
a lag-one-second autocorrelation of 0.19-0.77 (README, "Yaw with a magnetometer"); the
filter treats each 10 Hz sample as independent with sigma 0.05 gauss. The simulator's
Gauss-Markov compass error (SimErrors.mag_gm_sigma / mag_gm_tau_s) puts that in a
flight with truth."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import run_cli_in_process
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
from strapnav.sim.core import gauss_markov


def test_gauss_markov_statistics() -> None:
    """1-sigma and the autocorrelation exp(-lag / tau) of the process (its definition),
    from a long draw; zero sigma leaves the simulated compass bit-identical."""
    dt, tau, sigma = 0.02, 2.0, 0.03
    x = gauss_markov(200_000, dt, sigma, tau, np.random.default_rng(1))
    np.testing.assert_allclose(x.std(axis=0), sigma, rtol=0.05)
    lag = int(round(tau / dt))
    for c in range(3):
        assert np.corrcoef(x[:-lag, c], x[lag:, c])[0, 1] == pytest.approx(np.exp(-1.0), abs=0.04)
    a = simulate("multirotor", seed=1, duration_s=20.0)
    b = simulate("multirotor", seed=1, duration_s=20.0, errors=SimErrors(mag_gm_sigma=0.0))
    np.testing.assert_array_equal(a.log.mag.field_b, b.log.mag.field_b)


@pytest.mark.parametrize(("scenario", "seed"), [("multirotor", 1), ("fixedwing", 2)])
def test_yaw_sigma_is_honest_with_a_correlated_compass_error(scenario: str, seed: int) -> None:
    """5 % hard iron plus a 0.01 gauss, 2 s Gauss-Markov error on each axis: from 60 s on
    at least 95 % of the yaw errors are within 3 sigma and the yaw RMS is at most 1.5
    deg. Measured: multirotor seed 1 1.38 deg, fixed wing seed 2 0.68 deg, both 100 %
    (seed 3 / seed 1: 0.70 / 0.56 deg, 100 %; 0.42-0.45 and 0.34-0.40 deg without the
    correlated error). Mutation check: with mag.field_sigma 0.01, the innovations' own
    spread, as if the errors were white, the coverage is 78-89 % and the test fails."""
    res = simulate(scenario, seed=seed, errors=SimErrors(mag_hard_iron_pct=5.0, mag_gm_sigma=0.01,
                                                          mag_gm_tau_s=2.0))
    sol = replay(res.log, FilterParams(), rate_hz=10.0)
    tr = res.truth
    t = (sol.t_us - tr.t_us[0]) * 1e-6
    yaw_true = np.interp(t, (tr.t_us - tr.t_us[0]) * 1e-6, np.unwrap(tr.euler[:, 2]))
    err = (sol.euler[:, 2] - yaw_true + np.pi) % (2 * np.pi) - np.pi
    after = t >= 60.0
    assert np.mean(np.abs(err[after]) <= 3.0 * sol.sd_euler[after, 2]) >= 0.95
    assert np.degrees(np.sqrt(np.mean(err[after] ** 2))) <= 1.5


def test_sim_refuses_a_negative_sigma(tmp_path) -> None:  # noqa: ANN001
    res = run_cli_in_process("sim", "--mag-noise-gm", "-0.01", "2", "-o", str(tmp_path / "x.tlog"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "correlated magnetometer error" in res.stderr
    assert not (tmp_path / "x.tlog").exists()
