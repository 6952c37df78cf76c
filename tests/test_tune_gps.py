"""``strapnav tune`` and the GPS error model (issue 9, "Honest sigma").

References independent of the code under test: the inverse of a known matrix, and
simulated flights whose GPS error (white part plus first-order Gauss-Markov, sigma and
tau) is known (``strapnav.sim``). Kept small: one or two short flights at 50 Hz, only the
GPS terms fitted, no delay profile.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from strapnav.cli import main
from strapnav.params import FilterParams
from strapnav.sim import SimErrors, simulate
from strapnav.tuning import fit
from strapnav.tuning.fit import TUNABLES, get_param, marginal_log_sigma, set_param, tune

GPS_TERMS = ("gps.pos_scale", "gps.bias_sigma_h", "gps.bias_sigma_v", "gps.bias_tau_s")


def _sim_truth_params(e: SimErrors) -> FilterParams:
    """Every non-GPS parameter at the simulator's truth (IMU densities, baro)."""
    p = FilterParams()
    for k, v in (("imu.accel_noise", e.accel_noise), ("imu.gyro_noise", e.gyro_noise),
                 ("imu.accel_bias_walk", e.accel_bias_walk), ("imu.gyro_bias_walk", e.gyro_bias_walk),
                 ("imu.accel_motion", 0.0), ("imu.gyro_motion", 0.0), ("baro.sigma", e.baro_noise_m),
                 ("baro.bias_walk", e.baro_drift_m_per_sqrt_s)):
        p = set_param(p, k, v)
    return p


def test_marginal_sigma_is_the_inverse_hessian_diagonal() -> None:
    rng = np.random.default_rng(3)
    a = rng.standard_normal((4, 4))
    H = a @ a.T + 0.5 * np.eye(4)
    np.testing.assert_allclose(marginal_log_sigma(H), np.sqrt(np.diag(np.linalg.inv(H))), rtol=1e-10)
    # a confounded pair (only x0 + x1 is seen) is undetermined; x2 stays finite
    Hs = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 4.0]])
    m = marginal_log_sigma(Hs)
    assert np.isinf(m[0]) and np.isinf(m[1]) and m[2] == pytest.approx(0.5)
    assert np.all(np.isinf(marginal_log_sigma(np.array([[1.0, 0.0], [0.0, -1.0]]))[1:]))


def test_bounds_are_wide_sanity_limits() -> None:
    """The old bounds stopped real-log fits (gps.pos_scale on its floor 0.01 on ASCEND)."""
    for name, t in TUNABLES.items():
        default = get_param(FilterParams(), name)
        assert t.lo <= default / 30 and t.hi >= min(default * 30, 3.0), name
    assert TUNABLES["gps.pos_scale"].lo <= 1e-3


def test_tune_recovers_the_simulated_gps_error_model() -> None:
    """One 60 s flight whose GPS error is 0.3 m white + Gauss-Markov 0.8 m (h) / 1.5 m
    (v) with tau 10 s; the four GPS terms start a factor 2 off. What innovations can
    see comes back: the white part within a factor 1.3 and the short-term wander
    sigma_h^2 / tau within a factor 2 (sigma and tau separately are nearly confounded:
    the filter's position absorbs slow GPS error), GPS position NIS/dof within 20 % of 1,
    a better likelihood and nothing on a bound."""
    e = SimErrors(gps_pos_gm_tau_s=10.0)
    r = simulate("multirotor", seed=1, duration_s=60.0, imu_rate_hz=50.0, errors=e)
    truth = {"gps.pos_scale": e.gps_pos_white_h / e.gps_hacc, "gps.bias_sigma_h": e.gps_pos_gm_h,
             "gps.bias_sigma_v": e.gps_pos_gm_v, "gps.bias_tau_s": e.gps_pos_gm_tau_s}
    start = _sim_truth_params(e)
    for i, (k, v) in enumerate(truth.items()):
        start = set_param(start, k, v * (2.0 if i % 2 == 0 else 0.5))
    res = tune([r.log], start, tunables=GPS_TERMS, fit_delay=False, jobs=1)
    info = "\n".join(res.lines())
    assert not res.refused and res.nll_end < res.nll_start
    got = res.params.gps
    assert 1 / 1.3 < got.pos_scale / truth["gps.pos_scale"] < 1.3, info
    wander = (got.bias_sigma_h ** 2 / got.bias_tau_s) / (e.gps_pos_gm_h ** 2 / e.gps_pos_gm_tau_s)
    assert 0.5 < wander < 2.0, f"sigma_h^2/tau {wander:.2f} x the truth\n{info}"
    assert not res.at_bound, info
    k = fit.SOURCES.index("gps_pos")
    assert 0.8 < res.after.ratio()[k] < 1.2, info
    assert abs(res.before.ratio()[k] - 1) > abs(res.after.ratio()[k] - 1)


def test_tune_holds_what_the_logs_cannot_determine() -> None:
    """A 40 s flight whose GPS error is white only (Gauss-Markov part 1 mm): with no
    wander to see, sigma_h and tau cannot both be determined. One is held at its start
    value and reported as not determined; the other has its likelihood highest at a
    bound (no wander), so it goes to the value nearest its start that the logs accept;
    nothing ends on a bound, and the wander the filter assumes (sigma_h^2 / tau) drops
    by more than 10x from the start's."""
    e = SimErrors(gps_pos_gm_h=1e-3, gps_pos_gm_v=1e-3)
    r = simulate("multirotor", seed=2, duration_s=40.0, imu_rate_hz=50.0, errors=e)
    start = set_param(_sim_truth_params(e), "gps.pos_scale", e.gps_pos_white_h / e.gps_hacc)
    res = tune([r.log], start, tunables=("gps.bias_sigma_h", "gps.bias_tau_s"), fit_delay=False, jobs=1,
               skip_s=2.0)
    info = "\n".join(res.lines())
    assert len(res.held) == 1, info
    (held,) = res.held
    (other,) = {"gps.bias_sigma_h", "gps.bias_tau_s"} - {held}
    assert get_param(res.params, held) == get_param(start, held)
    assert f"{held}" in info and "not determined by these logs" in info
    assert other in res.one_sided and "the logs say only" in info, info
    assert not res.at_bound, info
    for name in (held, other):
        t = TUNABLES[name]
        assert t.lo * 1.05 < get_param(res.params, name) < t.hi / 1.05
    wander = res.params.gps.bias_sigma_h ** 2 / res.params.gps.bias_tau_s
    assert wander < 0.1 * start.gps.bias_sigma_h ** 2 / start.gps.bias_tau_s, info
    assert res.nll_end < res.nll_start


def test_cli_tune_refuses_a_fit_worse_than_its_start(tmp_path, capsys, monkeypatch) -> None:  # noqa: ANN001
    """Constructed: the simplex stage is replaced by one that makes gps.pos_scale 5x worse,
    so the fitted set is less likely than the start. tune must say so on stderr (one
    line), exit 2, write nothing, and still print its report."""
    r = simulate("multirotor", seed=7, duration_s=30.0, imu_rate_hz=50.0)
    log = tmp_path / "sim.tlog"
    r.write_tlog(log)

    def worse(self, p, names, src, step, label):  # noqa: ANN001, ANN202, ARG001
        return set_param(p, "gps.pos_scale", get_param(p, "gps.pos_scale") * 5.0)

    monkeypatch.setattr(fit._Fit, "simplex", worse)
    out = tmp_path / "tuned.toml"
    rc = main(["tune", str(log), "-o", str(out), "-q", "--jobs", "1", "--fit", "gps.pos_scale", "--no-delay"])
    cap = capsys.readouterr()
    assert rc == 2
    assert not out.exists()
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and "less likely than the start" in err[0] and "nothing written" in err[0]
    assert "REFUSED" in cap.out and "NIS per aiding source" in cap.out
    # the library call says the same and hands back the start
    res = tune([r.log], FilterParams(), tunables=("gps.pos_scale",), fit_delay=False)
    assert res.refused and res.nll_end > res.nll_start
    assert res.params == FilterParams() and res.rejected is not None
    assert math.isclose(res.rejected.gps.pos_scale / res.params.gps.pos_scale, 1.0) is False
