"""Horizontal soft iron of the magnetometer (strapnav.tuning.magcal, mag.soft_iron_*):
the correction against the simulator's own soft-iron model, the fit on simulated
flights with a known soft iron (and with none), the one pipeline (kernel, filterpy
engine), what the command line does with it, and the real logs the fit runs on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import run_cli_in_process, shared_log
from strapnav.ekf.aiding.mag import remove_soft_iron, soft_iron_matrix, without_soft_iron
from strapnav.errors import InputError
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
from strapnav.tuning.magcal import SoftIronFit, fit_soft_iron, heading_span_deg, pooled
from test_engine_kernel import _compare

#: the simulated soft iron: S_xx = 1.07, S_yy = 0.93, S_xy = 0.04 (half_diff 0.07, xy 0.04)
SOFT = (1.07, 0.93, 1.0, 0.04, 0.0, 0.0)


def _yaw_rms_after_60s(res, params: FilterParams) -> float:  # noqa: ANN001 - SimResult
    sol = replay(res.log, params, rate_hz=10.0)
    tr = res.truth
    t_true = (tr.t_us - tr.t_us[0]) * 1e-6
    t = (sol.t_us - tr.t_us[0]) * 1e-6
    yaw_true = np.interp(t, t_true, np.unwrap(tr.euler[:, 2]))
    err = np.degrees((sol.euler[:, 2] - yaw_true + np.pi) % (2 * np.pi) - np.pi)
    return float(np.sqrt(np.mean(err[t >= 60.0] ** 2)))


@pytest.fixture(scope="module")
def soft_flights() -> dict:
    """Fixed wing (200 Hz IMU) and multirotor (100 Hz), 5 % hard iron and SOFT; each with
    its fit."""
    out = {}
    for scenario, rate in (("fixedwing", 200.0), ("multirotor", 100.0)):
        res = simulate(scenario, seed=1, imu_rate_hz=rate,
                       errors=SimErrors(mag_hard_iron_pct=5.0, mag_soft_iron=SOFT))
        out[scenario] = (res, fit_soft_iron(res.log))
    return out


def test_matrix_is_the_simulators_convention() -> None:
    """soft_iron_matrix(d, e) is the simulator's S (its own code, SimErrors) for
    (1 + d, 1 - d, 1, e, 0, 0), and removing it from a field the simulator's model
    distorted, m = S u + b, leaves u + S^-1 b: the true field plus a constant body bias."""
    d, e = 0.07, 0.04
    S = SimErrors(mag_soft_iron=(1 + d, 1 - d, 1.0, e, 0.0, 0.0)).soft_iron_matrix()
    np.testing.assert_allclose(soft_iron_matrix(d, e), S, atol=1e-15)
    rng = np.random.default_rng(0)
    u = rng.normal(0.0, 0.3, (50, 3))
    b = np.array([0.01, -0.02, 0.015])
    got = remove_soft_iron(u @ S.T + b, d, e)
    np.testing.assert_allclose(got - u, np.tile(np.linalg.solve(S, b), (50, 1)), atol=1e-14)
    one = remove_soft_iron((S @ u[0]) + b, d, e)
    np.testing.assert_allclose(one, got[0], atol=1e-15)
    assert remove_soft_iron(u, 0.0, 0.0) is u  # nothing to remove: the same array


@pytest.mark.parametrize("scenario", ["fixedwing", "multirotor"])
def test_fit_recovers_the_simulated_soft_iron(soft_flights: dict, scenario: str) -> None:
    """With 5 % hard iron and a 7 %/4 % soft iron, the fit is within 0.004 of the
    simulator's terms (the true values are an independent input), is determined, and
    takes the yaw error from the soft iron away: RMS after 60 s at most 0.5 deg and at
    most 0.7 times that without (measured: fixed wing 1.03 -> 0.34, multirotor
    0.70 -> 0.36 deg)."""
    res, fit = soft_flights[scenario]
    assert fit.determined, fit.message
    assert fit.half_diff == pytest.approx(0.07, abs=0.004)
    assert fit.xy == pytest.approx(0.04, abs=0.004)
    assert fit.sd_half_diff < 0.005 and fit.sd_xy < 0.005
    assert fit.heading_span_deg > 270.0
    before = _yaw_rms_after_60s(res, FilterParams())
    after = _yaw_rms_after_60s(res, fit.apply(FilterParams()))
    assert after <= 0.5 and after <= 0.7 * before, (before, after)


def test_a_log_too_long_to_smooth_is_fitted_against_the_forward_solution(soft_flights: dict,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Past REFERENCE_MAX_BYTES of smoother memory (256 MiB: about 7 min of a real log)
    the reference is the forward solution, and the message says so; the terms stay
    within 0.006 of the simulator's."""
    import strapnav.tuning.magcal as magcal

    monkeypatch.setattr(magcal, "REFERENCE_MAX_BYTES", 2**20)
    fit = magcal.fit_soft_iron(soft_flights["fixedwing"][0].log)
    assert fit.reference == "forward" and "against the forward solution" in fit.message
    assert fit.determined
    assert fit.half_diff == pytest.approx(0.07, abs=0.006) and fit.xy == pytest.approx(0.04, abs=0.006)


def test_fit_finds_none_where_there_is_none() -> None:
    """A flight without soft iron (5 % hard iron only), with parameters that fuse the
    compass as a heading only: the fit's reference fuses the 3-axis field all the same
    (a heading-only reference carries the hard iron as a heading error that turns with
    the heading, and gave xy 0.006, 4 sigma, in tune on the simulator). Terms within
    0.003 of 0 (measured 0.0008 / 0.0015); applying them leaves the yaw as it was."""
    res = simulate("fixedwing", seed=2, imu_rate_hz=100.0, errors=SimErrors(mag_hard_iron_pct=5.0))
    p = FilterParams()
    p.mag.fusion_3d = False
    fit = fit_soft_iron(res.log, p)
    assert fit.determined
    assert abs(fit.half_diff) <= 0.003 and abs(fit.xy) <= 0.003
    before = _yaw_rms_after_60s(res, p)
    assert _yaw_rms_after_60s(res, fit.apply(p)) == pytest.approx(before, abs=0.03)


def test_kernel_and_filterpy_engine_apply_it_alike() -> None:
    """One pipeline: the compiled kernel (log corrected before the run) and the filterpy
    engine (the live path, each sample corrected as it is pushed) give the same solution
    with soft-iron parameters; and with them the solution is the one of a log whose
    samples were corrected beforehand."""
    res = simulate("fixedwing", seed=3, duration_s=90.0, imu_rate_hz=100.0,
                   errors=SimErrors(mag_hard_iron_pct=5.0, mag_soft_iron=SOFT))
    p = FilterParams()
    p.mag.soft_iron_half_diff, p.mag.soft_iron_xy = 0.07, 0.04
    k = replay(res.log, p, engine="kernel")
    _compare(k, replay(res.log, p, engine="filterpy"))
    pre = dataclasses.replace(res.log, mag=without_soft_iron(res.log.mag, 0.07, 0.04))
    _compare(k, replay(pre, FilterParams(), engine="kernel"))
    assert np.abs(k.euler[:, 2] - replay(res.log, FilterParams()).euler[:, 2]).max() > 1e-3


def test_params_bounds() -> None:
    p = FilterParams.from_dict({"mag": {"soft_iron_half_diff": -0.05, "soft_iron_xy": 0.3}})
    assert p.mag.soft_iron_half_diff == -0.05
    with pytest.raises(InputError, match="soft_iron_xy"):
        FilterParams.from_dict({"mag": {"soft_iron_xy": 0.31}})
    with pytest.raises(InputError, match="soft_iron_half_diff"):
        FilterParams.from_dict({"mag": {"soft_iron_half_diff": float("nan")}})


def test_heading_span() -> None:
    assert heading_span_deg(np.radians([0.0, 90.0, 180.0])) == pytest.approx(180.0)
    assert heading_span_deg(np.radians([350.0, 10.0])) == pytest.approx(20.0)
    assert heading_span_deg(np.radians([5.0])) == 0.0


def _f(d: float, e: float, sd: float, det: bool = True) -> SoftIronFit:
    return SoftIronFit(d, e, sd, sd, 100, 300.0, det, "")


def test_pooled_over_logs() -> None:
    """Inverse-variance mean of the determined fits; logs that disagree beyond 3-sigma
    give nothing; undetermined ones are left out."""
    got = pooled([_f(0.04, 0.01, 0.01), _f(0.05, 0.02, 0.005), _f(0.9, 0.9, 0.5, det=False)])
    assert got.determined
    assert got.half_diff == pytest.approx((0.04 / 1e-4 + 0.05 / 2.5e-5) / (1 / 1e-4 + 1 / 2.5e-5))
    assert got.sd_half_diff == pytest.approx(1 / np.sqrt(1 / 1e-4 + 1 / 2.5e-5))
    assert not pooled([_f(0.0, 0.0, 0.002), _f(0.05, 0.0, 0.002)]).determined
    assert not pooled([_f(0.0, 0.0, 0.1, det=False)]).determined


def test_a_fit_that_cannot_tell_a_soft_iron_from_none_applies_none() -> None:
    """Determined terms are applied only when their chi-square against zero is over the
    95 % point of chi-square(2) (5.99): 2.5 sigma on one axis (6.25) passes, 2.4 (5.76)
    does not, 2 sigma on both (8) passes, 1.5 and 1 sigma (3.25) does not. A determined
    fit that does not replaces a soft iron the params held with none; an undetermined
    one keeps it."""
    held = FilterParams()
    held.mag.soft_iron_half_diff, held.mag.soft_iron_xy = 0.05, -0.02
    weak = _f(0.015, 0.01, 0.01)
    assert weak.determined and not weak.significant and weak.chi2 == pytest.approx(3.25)
    assert "none applied (chi-square 3.2 against none, under 5.99)" in weak.message
    out = weak.apply(held)
    assert out.mag.soft_iron_half_diff == 0.0 and out.mag.soft_iron_xy == 0.0
    for d, e, sd in ((0.025, 0.0, 0.01), (0.02, 0.02, 0.01)):
        fit = _f(d, e, sd)
        assert fit.significant and fit.message.endswith("applied")
        assert fit.apply(held).mag.soft_iron_half_diff == d and fit.apply(held).mag.soft_iron_xy == e
    assert not _f(0.024, 0.0, 0.01).significant
    und = _f(0.05, 0.05, 0.05, det=False)
    assert not und.significant and und.apply(held).mag.soft_iron_half_diff == 0.05


def test_no_magnetometer_is_not_fitted() -> None:
    res = simulate("multirotor", seed=0, duration_s=30.0, with_mag=False)
    fit = fit_soft_iron(res.log)
    assert not fit.determined and "no magnetometer" in fit.message
    assert fit.apply(FilterParams()).mag.soft_iron_xy == 0.0


def test_live_refuses_mag_cal() -> None:
    res = run_cli_in_process("live", "udpin:127.0.0.1:14999", "--mag-cal")
    assert res.returncode == 2
    assert "--mag-cal" in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_ald_yaw_within_2_deg_of_ekf2_with_the_default_soft_iron_fit() -> None:
    """Issue 9's ALD_0036 gate (yaw vs NKF1 <= 2 deg RMS over docs/compare.md's window)
    with replay's defaults, which fit the soft iron to the log first (the step
    ``replay`` runs without ``--no-mag-cal``: :func:`soft_iron_step`): the log
    determines a soft iron of about -6.2 % / -4.4 % (1-sigma 1.5 %) over 100 deg of
    heading, and the yaw difference goes from 2.78 (``--no-mag-cal``) to 1.26 deg."""
    import argparse

    from strapnav.commands.replay import soft_iron_step
    from strapnav.compare import compare_over_window
    from strapnav.io import open_log

    log = open_log(shared_log("ALD_log_0036_mechanical_failure.bin"), quiet=True)
    p = soft_iron_step(argparse.Namespace(mag_cal=None, quiet=True), log, FilterParams())
    assert p.mag.soft_iron_half_diff == pytest.approx(-0.062, abs=0.005)
    assert p.mag.soft_iron_xy == pytest.approx(-0.044, abs=0.005)
    sol = replay(log, p)
    st = compare_over_window(sol, log)[0].stats()
    assert st["yaw_deg"][3] > 1000
    assert st["yaw_deg"][0] <= 2.0, f"ALD yaw vs NKF1 {st['yaw_deg'][0]:.2f} deg RMS with the soft iron fit"


def test_vertical_flight_is_not_fitted() -> None:
    """ASCEND climbs 10 m with 0.3 m of horizontal travel: the fit says it cannot."""
    from strapnav.io import open_log

    fit = fit_soft_iron(open_log(shared_log("ASCEND_test.ulg"), quiet=True))
    assert not fit.determined and "not fitted" in fit.message


def test_info_says_what_the_autopilot_applied() -> None:
    """ArduPilot's COMPASS_DIA*/ODI* are read per compass instance (the second compass's
    are DIA2/ODI2); unit terms are no correction; a log without them says so."""
    from strapnav.commands.info import onboard_soft_iron

    prm = {"COMPASS_DIA_X": 1.0, "COMPASS_DIA_Y": 1.0, "COMPASS_DIA_Z": 1.0, "COMPASS_ODI_X": 0.0,
           "COMPASS_ODI_Y": 0.0, "COMPASS_ODI_Z": 0.0, "COMPASS_DIA2_X": 0.95, "COMPASS_DIA2_Y": 1.05,
           "COMPASS_DIA2_Z": 1.0, "COMPASS_ODI2_X": -0.017, "COMPASS_ODI2_Y": 0.0, "COMPASS_ODI2_Z": 0.0}
    assert onboard_soft_iron(prm, 0).startswith("none applied onboard")
    got = onboard_soft_iron(prm, 1)
    assert "applied to the logged field" in got and "0.950/1.050/1.000" in got and "-0.017" in got
    assert "no onboard correction known" in onboard_soft_iron({}, 0)
    res = run_cli_in_process("info", str(shared_log("DKLA_log171.bin")))
    line = next(ln for ln in res.stdout.splitlines() if "soft iron" in ln)
    assert "COMPASS_DIA 0.996/1.008/1.003" in line  # the log's own parameters


@pytest.mark.parametrize("soft", [None, SOFT])
def test_the_fits_sigma_covers_a_correlated_compass_error(soft: tuple | None) -> None:
    """With the real logs' time-correlated compass error (0.01 gauss, 2 s Gauss-Markov,
    tests/test_mag_correlated.py) the residuals' lag-one correlation widens the 1-sigma
    (0.0005 -> about 0.005 on the fixed wing), and the terms lie within 3 of it of the
    truth (measured on seeds 1-3 of both vehicles: within 1.2 sigma)."""
    res = simulate("fixedwing", seed=1, imu_rate_hz=100.0,
                   errors=SimErrors(mag_hard_iron_pct=5.0, mag_soft_iron=soft, mag_gm_sigma=0.01))
    fit = fit_soft_iron(res.log)
    d, e = (0.07, 0.04) if soft else (0.0, 0.0)
    assert fit.determined
    assert 0.002 < fit.sd_half_diff < 0.02 and 0.002 < fit.sd_xy < 0.02
    assert abs(fit.half_diff - d) <= 3 * fit.sd_half_diff and abs(fit.xy - e) <= 3 * fit.sd_xy


def test_replay_says_it_takes_a_params_files_soft_iron_out(tmp_path) -> None:  # noqa: ANN001
    """The offline commands fit the soft iron by default; a params file that sets the
    soft iron is used as it is unless ``--mag-cal`` asks for this log's; ``--no-mag-cal``
    fits none. (A 60-s simulated tlog with a compass: five replays of the 180-s demo
    took 6.4 s of the suite.)"""
    demo = str(tmp_path / "short.tlog")
    simulate("multirotor", seed=0, duration_s=60.0, imu_rate_hz=50.0).write_tlog(demo)
    prm = tmp_path / "p.toml"
    prm.write_text("[mag]\nsoft_iron_half_diff = 0.03\nsoft_iron_xy = -0.01\n")
    res = run_cli_in_process("replay", demo, "--params", str(prm), "--rate", "2", "-o", str(tmp_path / "o.csv"))
    assert res.returncode == 0, res.stderr
    assert "soft iron is taken out (half_diff +0.0300, xy -0.0100)" in res.stderr
    assert "fitting the magnetometer" not in res.stderr
    fitted = lambda err: any(ln.startswith("soft iron: half_diff") for ln in err.splitlines())  # noqa: E731
    res = run_cli_in_process("replay", demo, "--params", str(prm), "--mag-cal", "--rate", "2",
                             "-o", str(tmp_path / "o2.csv"))
    assert res.returncode == 0, res.stderr
    assert "(--mag-cal) ..." in res.stderr and fitted(res.stderr)
    res = run_cli_in_process("replay", demo, "--rate", "2", "-o", str(tmp_path / "o3.csv"))
    assert res.returncode == 0, res.stderr
    assert "(--no-mag-cal to skip) ..." in res.stderr and fitted(res.stderr)
    res = run_cli_in_process("replay", demo, "--no-mag-cal", "--rate", "2", "-o", str(tmp_path / "o4.csv"))
    assert res.returncode == 0, res.stderr
    assert "soft iron" not in res.stderr and "fitting the magnetometer" not in res.stderr
    # a params file that sets it to zero (as tune writes one where the logs do not
    # determine it) is the user's choice too
    zero = tmp_path / "zero.toml"
    zero.write_text("[mag]\nsoft_iron_half_diff = 0.0\nsoft_iron_xy = 0.0\n")
    res = run_cli_in_process("replay", demo, "--params", str(zero), "--rate", "2", "-o", str(tmp_path / "o5.csv"))
    assert res.returncode == 0, res.stderr
    assert "fitting the magnetometer" not in res.stderr
    assert "no soft iron (the params file sets none; --mag-cal fits this log's)" in res.stderr


def test_the_default_fit_is_skipped_where_it_cannot_apply() -> None:
    """wants_mag_cal: no fit without a magnetometer in use, none over a params file's
    soft iron unless asked, none when told not to."""
    from types import SimpleNamespace

    from strapnav.tuning.magcal import wants_mag_cal

    log, nolog = SimpleNamespace(mag=object()), SimpleNamespace(mag=None)
    plain, held, off = FilterParams(), FilterParams(), FilterParams()
    held.mag.soft_iron_xy = 0.02
    off.mag.use = False
    assert wants_mag_cal(None, log, plain) and wants_mag_cal(True, log, plain) and wants_mag_cal(True, log, held)
    assert not wants_mag_cal(None, log, held) and not wants_mag_cal(False, log, plain)
    assert not any(wants_mag_cal(c, nolog, plain) or wants_mag_cal(c, log, off) for c in (None, True, False))


def test_batch_fits_each_log_and_says_what_it_used(tmp_path) -> None:  # noqa: ANN001
    """batch fits each log's soft iron by default, as replay does: each summary row has
    the soft iron its run used (the fit where the log determines it, 0 where it does
    not); with ``--no-mag-cal`` (``mag_cal=False``), 0."""
    from strapnav.batch import BatchOptions, process_log

    ald = shared_log("ALD_log_0036_mechanical_failure.bin")
    asc = shared_log("ASCEND_test.ulg")
    row = process_log(ald, tmp_path / "ald.csv", BatchOptions(rate_hz=5.0))
    assert row["status"] == "ok", row["error"]
    assert row["soft_iron_half_diff"] == pytest.approx(-0.062, abs=0.005)
    assert row["soft_iron_xy"] == pytest.approx(-0.044, abs=0.005)
    fitted_yaw = row["rms_yaw_deg"]
    row = process_log(asc, tmp_path / "asc.csv", BatchOptions(rate_hz=5.0, mag_cal=True))
    assert row["status"] == "ok" and row["soft_iron_half_diff"] == 0.0 and row["soft_iron_xy"] == 0.0
    row = process_log(ald, tmp_path / "ald0.csv", BatchOptions(rate_hz=5.0, mag_cal=False))
    assert row["soft_iron_half_diff"] == 0.0
    # closer to the autopilot's EKF2 with the fit, over replay --compare's window (which
    # ends before the mechanical failure): measured 1.26 against 2.78 deg
    assert fitted_yaw < row["rms_yaw_deg"] - 1.0


def test_export_takes_mag_cal_too(tmp_path) -> None:  # noqa: ANN001
    """report and export share replay's filter options (commands/_solve.py)."""
    res = run_cli_in_process("export", str(shared_log("ALD_log_0036_mechanical_failure.bin")), "--mag-cal",
                             "--kml", str(tmp_path / "a.kml"), "--rate", "2")
    assert res.returncode == 0, res.stderr
    assert any(ln.startswith("soft iron:") and ln.endswith("applied") for ln in res.stderr.splitlines())
    assert (tmp_path / "a.kml").stat().st_size > 0


def test_two_halves_of_a_real_flight_agree() -> None:
    """A check on real data that needs no onboard estimate: the ERLE copter's compass
    fitted on the first and on the second half of its flight gives the same soft iron
    within 3 of their combined 1-sigma, with the same signs (measured -0.023 / +0.040
    and -0.049 / +0.021, 1-sigma 0.012 and 0.005: 2.0 and 1.5 sigma apart). A soft iron
    that came from the reference attitude's errors would not repeat like that."""
    from strapnav.io import open_log
    from strapnav.sensors import SensorLog

    log = open_log(shared_log("ERLE_pxf_copter_5-12-2014_218.BIN"), quiet=True)

    def part(a: int, b: int) -> SensorLog:
        return SensorLog(imu=log.imu.between(a, b), gps=log.gps.between(a, b), mag=log.mag.between(a, b),
                         baro=log.baro.between(a, b), reference=log.reference, meta=log.meta)

    mid = (log.t0_us + log.t1_us) // 2
    first, second = fit_soft_iron(part(log.t0_us, mid)), fit_soft_iron(part(mid - 30_000_000, log.t1_us))
    assert first.determined and second.determined
    for a, s in (("half_diff", "sd_half_diff"), ("xy", "sd_xy")):
        va, vb = getattr(first, a), getattr(second, a)
        assert np.sign(va) == np.sign(vb)
        assert abs(va - vb) <= 3.0 * np.hypot(getattr(first, s), getattr(second, s)), (a, va, vb)


def test_info_reads_px4s_compass_calibration() -> None:
    """PX4: CAL_MAGn_{X,Y,Z}SCALE / ODIAG; CAL_MAG_PRIME (a device id) picks the compass
    in use where the firmware logs it; disabled compasses (CAL_MAGn_EN 0) are left out.
    On PXRS (PX4 1.9) the primary is CAL_MAG0, scale 0.977/0.985/1.039."""
    from strapnav.commands.info import onboard_soft_iron

    base = {f"CAL_MAG{n}_{a}SCALE": 1.0 for n in range(2) for a in "XYZ"} | {"CAL_MAG0_ID": 7, "CAL_MAG1_ID": 9}
    assert onboard_soft_iron(base).startswith("none applied onboard")
    two = base | {"CAL_MAG0_XSCALE": 1.1, "CAL_MAG1_YSCALE": 0.9}
    got = onboard_soft_iron(two)
    assert "CAL_MAG0 scale 1.100/1.000/1.000" in got and "CAL_MAG1 scale 1.000/0.900/1.000" in got
    assert "not in the parameters" in got
    got = onboard_soft_iron(two | {"CAL_MAG_PRIME": 9})
    assert "CAL_MAG1" in got and "CAL_MAG0" not in got and "CAL_MAG_PRIME" in got
    assert "CAL_MAG1" not in onboard_soft_iron(two | {"CAL_MAG1_EN": 0.0})
    res = run_cli_in_process("info", str(shared_log("PXRS_esc_status_log.ulg")))
    line = next(ln for ln in res.stdout.splitlines() if "soft iron" in ln)
    assert "CAL_MAG0 scale 0.977/0.985/1.039; the primary compass" in line


def test_a_compass_that_does_not_turn_is_not_fitted() -> None:
    """A stuck compass (the same reading throughout) fits perfectly with a vanishing
    earth field and a bias equal to the reading; the fit says so instead of applying
    terms. Zero readings are unusable samples, as in the filter."""
    res = simulate("fixedwing", seed=1, duration_s=120.0, imu_rate_hz=50.0)
    m = res.log.mag
    stuck = dataclasses.replace(res.log, mag=dataclasses.replace(m, field_b=np.tile([0.2, 0.0, 0.4], (len(m), 1))))
    fit = fit_soft_iron(stuck)
    assert not fit.determined and "does not follow the vehicle's turns" in fit.message
    zero = dataclasses.replace(res.log, mag=dataclasses.replace(m, field_b=np.zeros_like(m.field_b)))
    assert "0 magnetometer samples" in fit_soft_iron(zero).message


def test_batch_takes_a_params_files_soft_iron_as_replay_does(tmp_path) -> None:  # noqa: ANN001
    """A params file path given to batch that sets the soft iron, to zero as tune writes
    it where its logs did not determine it, is used as it is (replay's rule), not refitted
    per log; ``mag_cal=True`` still refits (ALD_0036's fit: -0.062 / -0.044)."""
    from strapnav.batch import BatchOptions, process_log

    ald = shared_log("ALD_log_0036_mechanical_failure.bin")
    zero = tmp_path / "zero.toml"
    zero.write_text("[mag]\nsoft_iron_half_diff = 0.0\nsoft_iron_xy = 0.0\n")
    row = process_log(ald, tmp_path / "ald.csv", BatchOptions(rate_hz=5.0, params=zero))
    assert row["status"] == "ok", row["error"]
    assert row["soft_iron_half_diff"] == 0.0 and row["soft_iron_xy"] == 0.0
    row = process_log(ald, tmp_path / "ald2.csv", BatchOptions(rate_hz=5.0, params=zero, mag_cal=True))
    assert row["soft_iron_half_diff"] == pytest.approx(-0.062, abs=0.005)
