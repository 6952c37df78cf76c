"""Tuning from data: innovation likelihood, GPS delay profile, ``strapnav tune``.

References independent of the code under test: scipy's multivariate normal density,
a synthetic parabola with a known minimum, and simulated flights whose noise densities,
GPS latency and true trajectory are known (``strapnav.sim``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from strapnav.cli import main
from strapnav.ekf.innovation import InnovationLog
from strapnav.io.tlog import read_tlog
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
from strapnav.sim.evaluate import score
from strapnav.tuning.delay import delay_grid, profile_delay
from strapnav.tuning.fit import (
    DEFAULT_SOURCES,
    FIT_GATE,
    SOURCES,
    Evaluator,
    SourceStats,
    TuneResult,
    get_param,
    innovation_stats,
    set_param,
    tune,
)

TRUE_DELAY = 0.12
DURATION = 90.0
IMU_RATE = 50.0
SEEDS = (1, 2)


# ------------------------------------------------------------------ likelihood
def _fake_log(rng: np.random.Generator, n: int) -> tuple[InnovationLog, list[np.ndarray], list[np.ndarray]]:
    il = InnovationLog.empty(n)
    ys, Ss = [], []
    for i in range(n):
        kind = int(rng.integers(0, 4))
        m = 3 if kind < 2 else 1
        a = rng.standard_normal((m, m))
        S = a @ a.T + 0.5 * np.eye(m)
        y = rng.multivariate_normal(np.zeros(m), S) * (1.0 if i % 7 else 3.0)
        il.t_us[i] = 1_000_000 + 100_000 * i
        il.kind[i] = kind
        il.used[i] = i % 11 != 0
        il.accepted[i] = True
        il.dof[i] = m
        il.S[i, :m, :m] = S
        il.z[i, :m] = y
        il.nis[i] = float(y @ np.linalg.solve(S, y))
        ys.append(y)
        Ss.append(S)
    return il, ys, Ss


def test_innovation_nll_is_the_gaussian_log_density() -> None:
    rng = np.random.default_rng(5)
    il, ys, Ss = _fake_log(rng, 300)
    st = innovation_stats(il)
    from scipy.stats import chi2

    ref = np.zeros(len(SOURCES))
    for i in range(len(il)):
        if not il.used[i]:
            continue
        m = int(il.dof[i])
        cap = chi2.ppf(FIT_GATE, m)
        lp = multivariate_normal(np.zeros(m), Ss[i]).logpdf(ys[i])
        # truncated term above the open gate: the gate value replaces the NIS
        if il.nis[i] > cap:
            lp += 0.5 * (il.nis[i] - cap)
        ref[il.kind[i]] -= lp
    np.testing.assert_allclose(st.nll, ref, rtol=1e-10)
    assert st.used.sum() == il.used.sum()
    mn = st.mean_nis()
    for k in range(4):
        sel = il.used & (il.kind == k)
        assert mn[k] == pytest.approx(np.mean(il.nis[sel]))


def test_a_group_held_together_is_reported_as_a_group() -> None:
    """A cost measured by holding several flat parameters together is the group's: each
    one's line names the others held with it (DKLA: gps.vel_scale and
    mag.heading_sigma held together cost delta NLL 2787, which is not vel_scale's own);
    a parameter held on its own says only its cost."""
    start = FilterParams()
    fitted = set_param(set_param(set_param(start, "gps.vel_scale", 0.0173), "mag.heading_sigma", 0.004),
                       "imu.gyro_noise", 6.4e-4)
    names = ("gps.vel_scale", "mag.heading_sigma", "imu.gyro_noise")
    res = TuneResult(fitted, start, names, ("gps_pos",), SourceStats.zeros(), SourceStats.zeros(), 10.0, -5.0,
                     {n: math.inf for n in names}, None, 1, 0.1, ["a.bin"], "zero",
                     lr_cost={"gps.vel_scale": 2787.1, "mag.heading_sigma": 2787.1, "imu.gyro_noise": 13.1},
                     lr_with={"gps.vel_scale": ("mag.heading_sigma",), "mag.heading_sigma": ("gps.vel_scale",)},
                     nearest={"gps.vel_scale": 0.0019, "imu.gyro_noise": 1e-4})
    text = {ln.split()[0]: ln for ln in res.lines() if ln.startswith("  ") and ln.split()[0] in names}
    assert "held at their start together with mag.heading_sigma, the fit is worse by delta NLL 2787.1" \
        in text["gps.vel_scale"]
    assert "flat likelihood (" in text["gps.vel_scale"]  # moved off its plateau
    assert "curvature flat, but held at their start together with gps.vel_scale" in text["mag.heading_sigma"]
    assert "(the start is worse by delta NLL 13.1)" in text["imu.gyro_noise"]
    assert "together" not in text["imu.gyro_noise"]


def test_a_gps_velocity_sigma_below_any_receivers_noise_is_flagged() -> None:
    """DKLA tuned with every default tunable: gps.vel_scale 0.01732 turns the default
    0.3 m/s into 5.2 mm/s, a tenth of what a u-blox claims; replay with it made yaw
    vs the autopilot 3.68 deg (2 resets), against 2.76 deg tuned without vel_scale.
    The report says so; a plausible sigma, a refused fit or vel_scale not tuned: no
    warning."""
    start = FilterParams()
    fitted = set_param(start, "gps.vel_scale", 0.0173)

    def warned(sig: tuple[float, ...], names: tuple[str, ...] = ("gps.vel_scale",), refused: bool = False) -> list:
        res = TuneResult(fitted, start, names, ("gps_vel",), SourceStats.zeros(), SourceStats.zeros(), 1.0, 0.0,
                         {n: 0.1 for n in names}, None, 1, 0.1, ["a.bin"], "zero", gps_vel_sigma=sig,
                         refused=refused, rejected=fitted if refused else None)
        return [ln for ln in res.lines() if ln.startswith("warning: with gps.vel_scale")]

    (w,) = warned((0.3, 0.0052))
    assert "0.0173" in w and "5.2 mm/s" in w and "tune --fit without gps.vel_scale" in w
    assert warned((0.3, 0.05)) == []
    assert warned((0.0052,), names=("imu.gyro_noise",)) == []
    assert warned((0.0052,), refused=True) == []


def test_window_counts_gps_by_stamp() -> None:
    rng = np.random.default_rng(6)
    il, _, _ = _fake_log(rng, 200)
    t_lo, t_hi = 5_000_000, 15_000_000
    d = 0.25
    st = innovation_stats(il, gps_delay_s=d, t_lo_us=t_lo, t_hi_us=t_hi)
    stamp = il.t_us + np.where(il.kind < 2, int(d * 1e6), 0)
    sel = il.used & (stamp >= t_lo) & (stamp <= t_hi)
    for k in range(4):
        assert st.used[k] == int((sel & (il.kind == k)).sum())


# ------------------------------------------------------------------ delay profile
def test_delay_profile_finds_a_known_minimum() -> None:
    d0, sig = 0.137, 0.011
    calls: list[int] = []

    def f(ds):  # noqa: ANN001, ANN202
        calls.append(len(ds))
        return [0.5 * ((d - d0) / sig) ** 2 + 100.0 for d in ds]

    prof = profile_delay(f, delay_grid(0.4, 0.02))
    assert prof.delays_s[0] == 0.0 and prof.delays_s[-1] == pytest.approx(0.4)
    assert prof.best_s == pytest.approx(d0, abs=0.002)
    assert prof.sigma_s == pytest.approx(sig, rel=0.05)
    assert not prof.at_edge
    assert calls[0] == 21  # the grid is evaluated in one batch
    edge = profile_delay(lambda ds: [-d for d in ds], delay_grid(0.4, 0.02))
    assert edge.at_edge and edge.best_s == pytest.approx(0.4)
    # a receiver with no delay: the minimum at 0 ms is the answer (a fix is never valid
    # after its stamp), not an edge of the search; the same minimum below a search that
    # starts at 100 ms is one
    near0 = lambda ds: [0.5 * ((d - 0.004) / sig) ** 2 for d in ds]  # noqa: E731
    zero = profile_delay(near0, delay_grid(0.4, 0.02))
    assert not zero.at_edge and zero.determined and zero.best_s == pytest.approx(0.004, abs=0.002)
    late = profile_delay(near0, delay_grid(0.4, 0.02, delay_min_s=0.1))
    assert late.at_edge and not late.determined


def test_sim_gps_delay_stamps_late() -> None:
    a = simulate("multirotor", seed=4, duration_s=20.0, imu_rate_hz=50.0)
    b = simulate("multirotor", seed=4, duration_s=20.0, imu_rate_hz=50.0, gps_delay_s=0.15)
    np.testing.assert_array_equal(b.log.gps.t_us, a.log.gps.t_us + 150_000)
    np.testing.assert_array_equal(b.truth.gps_t_us, a.truth.gps_t_us)  # time of validity
    np.testing.assert_array_equal(b.log.gps.lat, a.log.gps.lat)  # same fixes, later stamps
    np.testing.assert_array_equal(b.log.imu.accel, a.log.imu.accel)
    assert b.log.meta["gps_delay_s"] == 0.15


# ------------------------------------------------------------------ acceptance on sim truth
def _true_values(e: SimErrors) -> dict[str, float]:
    return {"imu.accel_noise": e.accel_noise, "imu.gyro_noise": e.gyro_noise,
            "imu.accel_bias_walk": e.accel_bias_walk, "imu.gyro_bias_walk": e.gyro_bias_walk,
            "gps.pos_scale": e.gps_pos_white_h / e.gps_hacc, "gps.vel_scale": 1.0,
            "mag.heading_sigma": FilterParams().mag.heading_sigma, "baro.sigma": e.baro_noise_m}


def _true_params(e: SimErrors) -> FilterParams:
    p = FilterParams()
    p.mag.fusion_3d = False  # tune fits the heading fusion's sigma (see the test below)
    for k, v in _true_values(e).items():
        p = set_param(p, k, v)
    for k, v in (("gps.delay_s", TRUE_DELAY), ("baro.bias_walk", e.baro_drift_m_per_sqrt_s),
                 ("imu.accel_motion", 0.0), ("imu.gyro_motion", 0.0)):
        p = set_param(p, k, v)
    return p


@pytest.mark.slow
def test_tune_recovers_simulated_noise_and_delay() -> None:
    """The issue's acceptance criteria on two simulated flights (seeds 1-2, 90 s each at 50 Hz,
    tuned together as ``strapnav tune LOG LOG`` does; measured: accel / gyro noise
    1.18 / 1.03x the truth, delay 0.8 ms off, NIS / dof 0.99-1.06, position RMS 0.99-1.01x
    the true parameters'; seeds 1-3 took 100 s on a 2-core CI machine): every tunable starts
    10x off and the delay at 0; white-noise densities within a factor 1.5 of the truth,
    delay within 20 ms, mean NIS / dof within 20 % for every aiding source, position RMS
    within 10 % of the true parameters' on every flight.

    (Tuned one flight at a time, the magnetometer can miss the 20 %: the simulator's hard
    iron is a yaw-dependent heading bias the filter does not model; seed 5 gives 1.37.
    scripts/tune_benchmark.py prints the per-seed figures.)"""
    e = SimErrors()
    sims = [simulate("multirotor", seed=s, duration_s=DURATION, imu_rate_hz=IMU_RATE,
                     gps_delay_s=TRUE_DELAY, errors=e) for s in SEEDS]
    start = FilterParams()
    # tune fits mag.heading_sigma from the heading updates; with 3-axis fusion (the
    # default) heading fusion is only the fallback on the ground, too few updates to fit
    start.mag.fusion_3d = False
    for i, (k, v) in enumerate(_true_values(e).items()):  # every tunable off by 10x
        start = set_param(start, k, v * (10.0 if i % 2 == 0 else 0.1))
    # the tunables this test was written for; the GPS error model (Gauss-Markov sigma and
    # tau) has its own test in tests/test_tune_gps.py (fitting it here doubles the time)
    # (the soft-iron stage has its own checks: test_cli_tune_... below, tests/test_magcal.py)
    # in this process (the worker pool gives the same numbers: test_parallel_evaluation_...
    # below) and on a 40 ms delay grid (the profile's minimum is interpolated: 121.5 ms
    # here against 121.4 on the CLI's 20 ms grid), for a third less CPU
    res = tune([r.log for r in sims], start, jobs=1, delay_step_s=0.04, tunables=tuple(_true_values(e)),
               fit_soft_iron=False)
    info = "\n".join(res.lines())
    for name, true in (("imu.accel_noise", e.accel_noise), ("imu.gyro_noise", e.gyro_noise)):
        got = get_param(res.params, name)
        assert get_param(start, name) / true in (pytest.approx(10.0), pytest.approx(0.1))
        assert 1 / 1.5 < got / true < 1.5, f"{name}: {got:.4g} vs true {true:.4g}\n{info}"
    assert abs(res.params.gps.delay_s - TRUE_DELAY) < 0.020, info
    ratio_after, ratio_before = res.after.ratio(), res.before.ratio()
    for src in DEFAULT_SOURCES:
        k = SOURCES.index(src)
        assert res.after.used[k] > 3 * 50
        lo, hi = 0.8, 1.2
        assert lo < ratio_after[k] < hi, f"{src}: mean NIS / dof {ratio_after[k]:.3f}\n{info}"
        assert abs(ratio_before[k] - 1.0) > abs(ratio_after[k] - 1.0), info
    for r in sims:
        rms_true = score(replay(r.log, _true_params(e)), r.truth, 10.0).horiz_rms
        rms_fit = score(replay(r.log, res.params), r.truth, 10.0).horiz_rms
        assert rms_fit <= 1.10 * rms_true, f"seed {r.truth.seed}: {rms_fit:.3f} vs {rms_true:.3f} m\n{info}"


# ------------------------------------------------------------------ parallel path, CLI
@pytest.fixture(scope="module")
def sim_tlogs(tmp_path_factory: pytest.TempPathFactory) -> list:
    d = tmp_path_factory.mktemp("tune")
    paths = []
    for seed in (7, 8):
        r = simulate("multirotor", seed=seed, duration_s=40.0, imu_rate_hz=100.0, gps_delay_s=0.08)
        path = d / f"sim{seed}.tlog"
        r.write_tlog(path)
        paths.append(path)
    return paths


def test_parallel_evaluation_equals_serial(sim_tlogs: list) -> None:
    p = set_param(FilterParams(), "gps.delay_s", 0.05)
    with Evaluator(sim_tlogs, jobs=1) as a, Evaluator(sim_tlogs, jobs=2) as b:
        ea, eb = a.evaluate(p), b.evaluate(p)
        assert a.windows == b.windows
        q = set_param(p, "imu.gyro_noise", 0.01)
        fa, fb = a.evaluate_many([q, p]), b.evaluate_many([q, p])
    np.testing.assert_array_equal(ea.stats.nll, eb.stats.nll)
    assert fa[0].nll(range(4)) == fb[0].nll(range(4)) != fa[1].nll(range(4))
    assert fa[1].nll(range(4)) == ea.nll(range(4))
    # the sum over logs is the sum of the per-log parts
    np.testing.assert_allclose(ea.stats.nll, ea.per_log[0].nll + ea.per_log[1].nll)
    # the GPS velocity 1-sigma the runs used: the median over the window's fixes of the
    # receiver's reported speed accuracy (floored at gps.min_vel_sigma), times vel_scale
    assert ea.vel_sigmas == eb.vel_sigmas
    for path, (t0, t1), got in zip(sim_tlogs, a.windows, ea.vel_sigmas, strict=True):
        gps = read_tlog(path).gps
        sel = (gps.t_us >= t0) & (gps.t_us <= t1) & gps.good(3)
        want = np.median(np.maximum(gps.sacc[sel], p.gps.min_vel_sigma)) * p.gps.vel_scale
        assert sel.sum() > 100 and got == pytest.approx(want, rel=1e-12)


def test_cli_tune_writes_params_that_replay_accepts(sim_tlogs: list, tmp_path, capsys) -> None:  # noqa: ANN001
    out = tmp_path / "tuned.toml"
    rc = main(["tune", *map(str, sim_tlogs), "-o", str(out), "-q", "--jobs", "2",
               "--fit", "gps.pos_scale,baro.sigma", "--delay-step", "0.04", "--delay-max", "0.2"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "NIS per aiding source" in text and f"wrote {out}" in text
    for src in ("gps_pos", "gps_vel", "mag", "baro"):
        assert src in text
    p = FilterParams.load(out)
    assert p.gps.pos_scale != FilterParams().gps.pos_scale
    assert abs(p.gps.delay_s - 0.08) < 0.03
    assert out.read_text().startswith("# strapnav tune")
    # stage 14 ran on the logs' compass: the simulator has no soft iron, so what the two
    # logs determine together is within 0.005 of none (or they did not determine it)
    assert "mag.soft_iron" in text
    assert abs(p.mag.soft_iron_half_diff) <= 0.005 and abs(p.mag.soft_iron_xy) <= 0.005
    csv = tmp_path / "sol.csv"
    assert main(["replay", str(sim_tlogs[0]), "--params", str(out), "-o", str(csv), "-q"]) == 0
    assert csv.stat().st_size > 0


def test_replay_gps_delay_auto_fits_the_simulated_delay(sim_tlogs: list, tmp_path, capsys) -> None:  # noqa: ANN001
    """``replay --gps-delay auto``: the delay the log's own innovations say (the receiver
    stamps its fixes 80 ms late), found before the run and used for it."""
    import re

    csv = tmp_path / "sol.csv"
    assert main(["replay", str(sim_tlogs[0]), "--gps-delay", "auto", "-o", str(csv)]) == 0
    err = capsys.readouterr().err
    m = re.search(r"GPS delay from this log: ([0-9.]+) ms \(1-sigma ([0-9.]+) ms", err)
    assert m, err
    # measured: 82.1 ms, 1-sigma 33 ms (the curvature of a 40-s flight's profile)
    assert abs(float(m.group(1)) - 80.0) < 20.0 and float(m.group(2)) < 50.0
    assert "the parameters' 0 ms is less likely" in err  # a sim log has no autopilot delay
    assert len(csv.read_text().splitlines()) > 100


@pytest.mark.parametrize(("cmd", "value"), [("tune", "auto"), ("batch", "auto"), ("live", "auto"),
                                            ("replay", "soon")])
def test_gps_delay_auto_only_where_it_can_be_fitted(cmd: str, value: str, sim_tlogs: list, tmp_path,  # noqa: ANN001
                                                    capsys) -> None:  # noqa: ANN001
    """Only replay (and report, export) fit the delay from the log; elsewhere ``auto``
    (and a non-number anywhere) is a one-line error, exit 2, before any work."""
    source = "udpin:127.0.0.1:9" if cmd == "live" else str(sim_tlogs[0])
    out = ["-o", str(tmp_path / "x.csv")] if cmd == "replay" else []
    try:
        rc = main([cmd, source, "--gps-delay", value, *out, "-q"])
    except SystemExit as exc:  # argparse refuses a non-number
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and value in err, err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("extra", [["--delay-max", "5"], ["--fit", "imu.nonsense"], ["--jobs", "0"],
                                   ["--sources", "lidar"]])
def test_cli_tune_bad_arguments(sim_tlogs: list, tmp_path, capsys, extra) -> None:  # noqa: ANN001
    rc = main(["tune", str(sim_tlogs[0]), "-o", str(tmp_path / "x.toml"), "-q", *extra])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err


def test_cli_tune_missing_log(tmp_path, capsys) -> None:  # noqa: ANN001
    assert main(["tune", str(tmp_path / "none.bin"), "-q"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_likelihood_on_a_real_log() -> None:
    from conftest import shared_log

    path = shared_log("ASCEND_test.ulg")
    with Evaluator([path], jobs=1, skip_s=2.0) as ev:
        e0 = ev.evaluate(FilterParams())
        assert not e0.errors
        assert e0.stats.used[SOURCES.index("gps_pos")] > 50
        nll0 = e0.nll(range(4))
        assert math.isfinite(nll0)
        # a GPS position noise 30x too loose must be less likely than the default: the
        # innovations then carry ~ 3 ln 30 more NLL per fix from ln det S
        k = SOURCES.index("gps_pos")
        loose = ev.evaluate(set_param(FilterParams(), "gps.pos_scale", 15.0)).stats
        assert loose.nll[k] > e0.stats.nll[k] + 2.0 * e0.stats.used[k]


def test_cli_defaults_match_the_library() -> None:
    """commands/tune.py repeats the fit defaults so the CLI does not import scipy.optimize."""
    from strapnav.commands import tune as cmd
    from strapnav.tuning import fit

    assert cmd.DEFAULT_TUNABLES == fit.DEFAULT_TUNABLES
    assert cmd.DEFAULT_SOURCES == fit.DEFAULT_SOURCES
