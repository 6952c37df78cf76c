"""Withheld GPS fixes (strapnav.holdout, ``strapnav holdout``): which fixes are withheld,
the residuals against an independent computation (the simulator's own GPS error
realisation, pymap3d for the frame), the verdict against simulated truth, and on a
real log."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import run_cli_in_process, shared_log
from strapnav.earth import geodetic_to_ned
from strapnav.errors import InputError
from strapnav.holdout import holdout, score, withheld_fixes, withhold
from strapnav.params import FilterParams
from strapnav.sim import simulate


def test_withheld_fixes_are_the_last_seconds_of_each_period_after_the_skip() -> None:
    t_us = np.arange(0, 200_000_000, 200_000, dtype=np.int64)  # 5 Hz for 200 s
    good = np.ones(len(t_us), dtype=bool)
    good[:50] = False  # the first good fix is at 10 s
    held = withheld_fixes(t_us, good, block_s=5.0, every_s=30.0, skip_s=60.0)
    since = t_us[held] * 1e-6 - 10.0
    assert since.min() == pytest.approx(85.0)  # 60 s kept, then the last 5 s of the first 30 s
    # blocks at 85-90, 115-120, 145-150, 175-180 s after the first fix: 25 fixes each
    assert held.sum() == 4 * 25
    assert set(np.floor((since - 60.0) / 30.0).astype(int)) == {0, 1, 2, 3}
    assert np.all(np.mod(since - 60.0, 30.0) >= 25.0 - 1e-9)
    bad = good.copy()
    bad[500:510] = False  # a bad fix inside a block is not "withheld": it was never used
    assert not withheld_fixes(t_us, bad)[500:510].any()
    with pytest.raises(InputError, match="block"):
        withheld_fixes(t_us, good, block_s=30.0, every_s=30.0)


@pytest.fixture(scope="module")
def flight():  # noqa: ANN201
    return simulate("multirotor", seed=1, duration_s=150.0, imu_rate_hz=50.0)


def test_residuals_of_the_true_path_are_the_simulated_gps_error(flight) -> None:  # noqa: ANN001
    """A stand-in solution on the true path: its residuals at the withheld fixes are the
    simulator's own GPS error (white + Gauss-Markov) and what pymap3d makes of the fixes
    and the true positions; with the true Gauss-Markov part as its GPS error state, they
    are the white part alone."""
    log, truth = flight.log, flight.truth
    kept, held = withhold(log, FilterParams())
    assert len(kept.gps) == len(log.gps) - held.sum() and held.sum() > 50
    assert not np.isin(kept.gps.t_us, log.gps.t_us[held]).any()
    k = np.searchsorted(truth.gps_t_us, log.gps.t_us[held])
    assert np.array_equal(truth.gps_t_us[k], log.gps.t_us[held])
    t_s = truth.t_us * 1e-6
    gm = np.column_stack([np.interp(t_s, truth.gps_t_us * 1e-6, truth.gps_pos_gm_ned[:, j]) for j in range(3)])
    true_path = SimpleNamespace(time_s=t_s, llh=truth.llh, gps_error=gm,
                                meta={"params": FilterParams()}, origin_llh=truth.origin_llh)
    (sc,) = score(log, held, [("truth", true_path)], onboard=False).scores
    assert sc.n == held.sum()
    err = truth.gps_pos_err_ned[k]
    assert sc.horiz_rms_m == pytest.approx(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)), rel=1e-3)
    assert sc.down_rms_m == pytest.approx(np.sqrt(np.mean(err[:, 2] ** 2)), rel=1e-3)
    pymap3d = pytest.importorskip("pymap3d")
    o = np.degrees(truth.origin_llh[:2])

    def ned(lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
        return np.column_stack(pymap3d.geodetic2ned(np.degrees(lat), np.degrees(lon), h, o[0], o[1],
                                                    truth.origin_llh[2]))

    g = log.gps
    r = ned(g.lat[held], g.lon[held], g.alt_m[held]) - ned(*truth.gps_llh[k].T)
    assert sc.horiz_rms_m == pytest.approx(np.sqrt(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2)), rel=1e-3)
    white = err - truth.gps_pos_gm_ned[k]
    assert sc.pred_horiz_rms_m == pytest.approx(np.sqrt(np.mean(white[:, 0] ** 2 + white[:, 1] ** 2)),
                                                rel=0.02, abs=0.01)


def test_the_residual_measures_the_predicted_fix_against_the_truth(flight) -> None:  # noqa: ANN001
    """What the holdout measures, against simulated truth: its predicted-fix RMS is the
    fix's white error and the true error of the predicted fix (position plus GPS error
    state, against true position plus the true Gauss-Markov error) added in quadrature,
    within 10 %; and the smoother predicts the withheld fixes better than the filter
    (measured on this flight: 0.59 against 1.21 m, true errors 0.37 against 1.05 m).

    It is not the vehicle's position error alone: on this flight the smoothed position is
    0.78 m from the truth at those fixes and the filter's 0.53 m. The split between the
    vehicle's position and the receiver's slow error is what no GPS fix can check."""
    from strapnav.api import replay

    log, truth = flight.log, flight.truth
    kept, held = withhold(log, FilterParams())
    sols = [(name, replay(kept, FilterParams(), smooth=smooth)) for name, smooth in (("filter", False),
                                                                                    ("smoothed", True))]
    res = score(log, held, sols, onboard=False)
    k = np.searchsorted(truth.gps_t_us, log.gps.t_us[held])
    t = log.gps.t_us[held] * 1e-6
    o = truth.origin_llh
    true_fix = geodetic_to_ned(truth.gps_llh[k], o) + truth.gps_pos_gm_ned[k]
    white = truth.gps_pos_err_ned[k] - truth.gps_pos_gm_ned[k]
    white_h = np.sqrt(np.mean(white[:, 0] ** 2 + white[:, 1] ** 2))
    true_err = {}
    for (name, sol), sc in zip(sols, res.scores, strict=True):
        at = np.column_stack([np.interp(t, sol.time_s, sol.llh[:, j]) for j in range(3)])
        gb = np.column_stack([np.interp(t, sol.time_s, sol.gps_error[:, j]) for j in range(3)])
        e = geodetic_to_ned(at, o) + gb - true_fix
        true_err[name] = np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))
        assert sc.name == name
        assert sc.pred_horiz_rms_m == pytest.approx(np.hypot(white_h, true_err[name]), rel=0.10)
    f, s = res.score("filter"), res.score("smoothed")
    assert s.pred_horiz_rms_m < 0.7 * f.pred_horiz_rms_m, "\n".join(res.lines())
    assert true_err["smoothed"] < 0.7 * true_err["filter"]


def test_holdout_scores_a_filter_and_a_smoother_run_without_the_withheld_fixes(flight) -> None:  # noqa: ANN001
    from strapnav.api import replay

    res = holdout(flight.log, FilterParams(), onboard=False)
    kept, held = withhold(flight.log, FilterParams())
    sols = [("filter", replay(kept, FilterParams())), ("smoothed", replay(kept, FilterParams(), smooth=True))]
    assert res.scores == score(flight.log, held, sols, onboard=False).scores
    assert (res.n_withheld, res.n_good) == (held.sum(), flight.log.gps.good().sum())
    with pytest.raises(InputError, match="no fix to withhold"):
        holdout(flight.log, FilterParams(), skip_s=200.0)


@pytest.mark.slow
def test_real_log_the_smoother_predicts_withheld_fixes_better_than_the_filter() -> None:
    """DKLA (Copter, 5-s blocks every 30 s, up to its crash at 239 s): measured 1.20 m
    (filter) against 0.16 m (smoothed) for the predicted fix, 1.34 against 0.50 m for
    the position; EKF1, which fused those fixes, 0.21 m."""
    path = shared_log("DKLA_log171.bin")
    p = run_cli_in_process("holdout", str(path), "--no-mag-cal", "-q")
    assert p.returncode == 0, p.stderr
    rows = {ln.split()[0]: ln.split() for ln in p.stdout.splitlines()
            if ln.startswith("  ") and ln.split()[0] in ("filter", "smoothed", "EKF1")}
    assert set(rows) == {"filter", "smoothed", "EKF1"}, p.stdout
    f_pred, f_pos = float(rows["filter"][2]), float(rows["filter"][4])
    s_pred, s_pos = float(rows["smoothed"][2]), float(rows["smoothed"][4])
    assert s_pred < 0.5 * f_pred and s_pos < 0.6 * f_pos, p.stdout
    assert rows["EKF1"][2] == "-" and float(rows["EKF1"][4]) < 1.0 and "fused these fixes" in p.stdout
    assert p.stdout.startswith("withheld ") and int(rows["filter"][1]) == int(rows["EKF1"][1]) >= 90
    # fixes after the crash are not scored: the re-initialisation is at the violent event
    # that MANIFEST.md gives (t = 239.1-239.9 s, IMU rates over 10 rad/s)
    m = re.search(r"first re-initialisation, at ([0-9.]+) s", p.stdout)
    assert m and 238.5 <= float(m.group(1)) <= 240.0, p.stdout
    assert f"filter's own 1-sigma at {rows['filter'][1]} withheld fixes: mean NIS/dof" in p.stdout


@pytest.mark.parametrize("args, message", [
    (("--block", "30", "--every", "30"), "--block 30 must be above 0 and below --every 30"),
    (("--skip", "1e6"), "no fix to withhold"),
    (("--every", "nan"), "expected a finite number of seconds"),
])
def test_cli_bad_holdout_options_are_one_line(args: tuple[str, ...], message: str) -> None:
    p = run_cli_in_process("holdout", str(shared_log("DKLA_log171.bin")), "--no-mag-cal", "-q", *args)
    assert p.returncode == 2 and message in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert p.stdout == ""


def test_cli_an_unreadable_log_is_one_line(tmp_path) -> None:  # noqa: ANN001
    p = tmp_path / "random.bin"
    p.write_bytes(np.random.default_rng(3).integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    for path in (p, tmp_path / "none.bin"):
        res = run_cli_in_process("holdout", str(path), "-q")
        assert res.returncode == 2 and path.name in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr


def test_tune_holdout_fits_without_the_withheld_fixes_and_scores_them(flight, tmp_path, capsys,  # noqa: ANN001
                                                                      monkeypatch) -> None:  # noqa: ANN001
    """``tune --holdout``: the fit gets each log without its withheld fixes, and the
    report scores the start and the fitted parameters on them."""
    import strapnav.tuning.fit as fit
    from strapnav.cli import main

    path = tmp_path / "sim.tlog"
    flight.write_tlog(path)
    given = []
    real_tune = fit.tune

    def spy(logs, *a, **kw):  # noqa: ANN001, ANN002, ANN003, ANN202
        given.extend(logs)
        return real_tune(logs, *a, **kw)

    monkeypatch.setattr(fit, "tune", spy)
    out = tmp_path / "t.toml"
    rc = main(["tune", str(path), "--holdout", "-o", str(out), "-q", "--jobs", "1", "--fit", "gps.pos_scale",
               "--no-delay", "--no-soft-iron", "--max-evals", "30"])
    text = capsys.readouterr().out
    assert rc == 0 and out.is_file(), text
    from strapnav.io import open_log

    log = open_log(path, quiet=True)
    _, held = withhold(log, FilterParams())
    (kept,) = given
    assert len(kept.gps) == len(log.gps) - held.sum()
    assert not np.isin(kept.gps.t_us, log.gps.t_us[held]).any()
    from strapnav.api import replay

    m = re.search(rf"sim\.tlog: {held.sum()} withheld; start ([0-9.]+) / ([0-9.]+); fitted ([0-9.]+) / ([0-9.]+)", text)
    assert m, text
    start_f, start_s, fit_f, fit_s = map(float, m.groups())
    # the start's figure is the holdout's own for the start parameters on the kept log
    res = score(log, held, [("filter", replay(kept, FilterParams()))], onboard=False)
    assert start_f == pytest.approx(res.score("filter").pred_horiz_rms_m, abs=1e-3)
    assert 0.0 < start_s < start_f and 0.0 < fit_s < fit_f


def test_tune_holdout_on_a_log_too_short_is_one_line(tmp_path) -> None:  # noqa: ANN001
    r = simulate("multirotor", seed=2, duration_s=40.0, imu_rate_hz=50.0)
    path = tmp_path / "short.tlog"
    r.write_tlog(path)
    res = run_cli_in_process("tune", str(path), "--holdout", "-o", str(tmp_path / "t.toml"), "-q")
    assert res.returncode == 2 and "short.tlog: --holdout: no fix to withhold" in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "t.toml").exists()


class _FakeFit:
    """What the command reads of a TuneResult, for the selection logic alone."""

    def __init__(self, start: FilterParams, params: FilterParams, name: str) -> None:
        self.start, self.params, self.refused, self.name = start, params, False, name
        self.nll_start = self.nll_end = 0.0

    def lines(self) -> list[str]:
        return [f"fake fit {self.name}"]

    def header(self) -> str:
        return f"fake fit {self.name}"


@pytest.mark.parametrize("full_score, refit_score, chosen", [
    ((1.5, 0.9), (0.9, 0.45), "refit"),  # the full fit worse than the start, the refit better
    ((1.5, 0.9), (1.2, 0.6), None),  # both worse: nothing written
    ((0.8, 0.4), (0.7, 0.3), "refit"),  # both better: the better one
    ((0.8, 0.4), (0.9, 0.45), "full"),
])
def test_tune_holdout_refits_without_the_gps_terms_and_writes_the_better(
        flight, tmp_path, capsys, monkeypatch, full_score, refit_score, chosen) -> None:  # noqa: ANN001
    """The choice ``tune --holdout`` makes (the fit and the scores stand-ins; the start
    predicts the withheld fixes at 1.0 / 0.5 m): a full fit with GPS position terms is
    fitted again without them, and of the two the one that predicts the withheld fixes
    best (pooled RMS of filter and smoothed) is written if it beats the start, else
    nothing is."""
    import strapnav.commands.tune as cmd
    import strapnav.tuning.fit as fit
    from strapnav.cli import main
    from strapnav.tuning.fit import set_param

    path = tmp_path / "sim.tlog"
    flight.write_tlog(path)
    calls = []

    def fake_tune(logs, start, *, tunables, **kw):  # noqa: ANN001, ANN003, ANN202
        calls.append(tuple(tunables))
        p = set_param(start, "baro.sigma", 0.1 + len(calls))  # tells the two fits apart
        if "gps.pos_scale" in tunables:
            p = set_param(p, "gps.pos_scale", 0.01)
        return _FakeFit(start, p, str(len(calls)))

    def fake_scores(held, sets, cache=None):  # noqa: ANN001, ANN202
        def one(params: FilterParams) -> tuple[float, float]:
            if params.baro.sigma == pytest.approx(1.1):
                return full_score
            if params.baro.sigma == pytest.approx(2.1):
                return refit_score
            return (1.0, 0.5)  # the start

        return [[one(params)] for _, params in sets]

    monkeypatch.setattr(fit, "tune", fake_tune)
    monkeypatch.setattr(cmd, "_holdout_scores", fake_scores)
    out = tmp_path / "t.toml"
    rc = main(["tune", str(path), "--holdout", "-o", str(out), "-q", "--fit", "gps.pos_scale,gps.bias_sigma_h,baro.sigma"])
    text = capsys.readouterr()
    assert calls == [("gps.pos_scale", "gps.bias_sigma_h", "baro.sigma"), ("baro.sigma",)]
    assert "fitting again with gps.pos_scale, gps.bias_sigma_h held at the start" in text.out
    if chosen == "refit":
        assert rc == 0
        written = FilterParams.load(out)
        assert written.baro.sigma == pytest.approx(2.1) and written.gps.pos_scale == FilterParams().gps.pos_scale
        assert "# --holdout: the fitted without the GPS position terms" in out.read_text()
    elif chosen == "full":
        assert rc == 0
        written = FilterParams.load(out)
        assert written.baro.sigma == pytest.approx(1.1) and written.gps.pos_scale == pytest.approx(0.01)
        assert "# --holdout: the full fit predicts the withheld GPS fixes best" in out.read_text()
    else:
        assert rc == 2 and not out.exists()
        assert "neither fit predicts the withheld GPS fixes better than the start" in text.err
        assert len(text.err.strip().splitlines()) == 1


def test_each_solution_is_scored_at_its_own_gps_delay(flight) -> None:  # noqa: ANN001
    """Solutions run with different GPS delays, scored together, are each scored as they
    predict the fix (at the stamp less their own delay): a run scored beside another
    gets the figure it gets alone."""
    from strapnav.api import replay

    kept, held = withhold(flight.log, FilterParams())
    late = FilterParams()
    late.gps.delay_s = 0.3
    a, b = replay(kept, FilterParams()), replay(kept, late)
    both = score(flight.log, held, [("a", a), ("b", b)], onboard=False)
    alone = score(flight.log, held, [("b", b)], onboard=False)
    assert both.score("b") == alone.score("b")
    assert both.score("a").pred_horiz_rms_m != both.score("b").pred_horiz_rms_m


def test_monitored_fixes_leave_the_filter_as_without_them(flight) -> None:  # noqa: ANN001
    """The run that records the withheld fixes' innovations (:func:`monitored`) is the
    withheld run to within a millimetre, and has a NIS for every withheld fix."""
    from strapnav.api import replay
    from strapnav.ekf.state import K_GPS_POS
    from strapnav.holdout import fix_nis, monitored

    kept, held = withhold(flight.log, FilterParams())
    a, b = replay(kept, FilterParams()), replay(monitored(flight.log, held), FilterParams())
    assert np.array_equal(a.t_us, b.t_us)
    assert np.max(np.abs(a.ned - b.ned)) < 1e-3 and np.max(np.abs(a.euler - b.euler)) < 1e-5
    nis = fix_nis(flight.log, held, b)
    assert np.isfinite(nis).all() and (nis >= 0).all()
    # the first withheld fix, which follows the same fixes in every run: its NIS is the one
    # the filter computes when it fuses the fix as usual (a replay of the whole log)
    full = replay(flight.log, FilterParams()).innovations
    i = np.flatnonzero((full.kind == K_GPS_POS) & full.used & (full.t_us == flight.log.gps.t_us[held][0]))
    assert len(i) == 1 and nis[0] == pytest.approx(full.nis[i[0]], rel=1e-4)
    # against the covariance without the monitor's R, the same innovations look tiny
    il = b.innovations
    assert np.nanmax(il.nis[(il.kind == K_GPS_POS) & il.used & np.isin(il.t_us, flight.log.gps.t_us[held])]) < 1e-6
