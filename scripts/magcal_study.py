"""The magnetometer's horizontal soft iron fitted from the log (strapnav.tuning.magcal,
``replay --mag-cal``), on simulated flights with truth and on the shared real logs.

    python scripts/magcal_study.py [--seeds 1 2 3 4 5] [--parts sim real]

``sim``, per vehicle and seed, 5 % hard iron: the fit without soft iron (``none``) and
with S_xx 1.07, S_yy 0.93, S_xy 0.04 (``soft``: half_diff 0.07, xy 0.04), its terms and
1-sigma, and yaw RMS from 60 s on without and with the fit applied [deg].

``real``, per shared log with a magnetometer and IMU >= 20 Hz: the fit, then yaw,
roll and horizontal RMS against the onboard estimate over docs/compare.md's window
(default replay, then with the fit), and the change in the GPS-velocity innovation
NLL (negative: the fitted compass agrees better with GPS velocity).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from strapnav.compare import compare_over_window
from strapnav.ekf.state import K_GPS_VEL
from strapnav.io import open_log
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
from strapnav.tuning.fit import innovation_stats
from strapnav.tuning.magcal import fit_soft_iron

SOFT = (1.07, 0.93, 1.0, 0.04, 0.0, 0.0)
LOGS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "logs"
REAL = ("ALD_log_0036_mechanical_failure.bin", "DKLA_log171.bin", "ERLE_pxf_copter_5-12-2014_218.BIN",
        "PFC_test_log_centre_position.BIN", "PX4T_01_07_59.px4log", "ASCEND_test.ulg")


def yaw_rms(res, params: FilterParams) -> float:  # noqa: ANN001 - SimResult
    sol = replay(res.log, params, rate_hz=10.0)
    tr = res.truth
    t = (sol.t_us - tr.t_us[0]) * 1e-6
    yaw = np.interp(t, (tr.t_us - tr.t_us[0]) * 1e-6, np.unwrap(tr.euler[:, 2]))
    err = np.degrees((sol.euler[:, 2] - yaw + np.pi) % (2 * np.pi) - np.pi)
    return float(np.sqrt(np.mean(err[t >= 60.0] ** 2)))


def gps_vel_nll(sol) -> float:  # noqa: ANN001 - Solution
    """The GPS-velocity innovation NLL of the run, as ``strapnav tune`` sums it."""
    return float(innovation_stats(sol.innovations).nll[K_GPS_VEL])


def sim_part(seeds: list[int]) -> None:
    print("vehicle     seed  case  half_diff (sd)      xy (sd)             yaw before -> after [deg]")
    for scenario in ("multirotor", "fixedwing"):
        for seed in seeds:
            for case, soft in (("none", None), ("soft", SOFT)):
                res = simulate(scenario, seed=seed, errors=SimErrors(mag_hard_iron_pct=5.0, mag_soft_iron=soft))
                fit = fit_soft_iron(res.log)
                a, b = yaw_rms(res, FilterParams()), yaw_rms(res, fit.apply(FilterParams()))
                print(f"{scenario:11s} {seed:4d}  {case:4s}  {fit.half_diff:+.4f} ({fit.sd_half_diff:.4f})  "
                      f"{fit.xy:+.4f} ({fit.sd_xy:.4f})  {a:.2f} -> {b:.2f}", flush=True)


def real_part() -> None:
    if not LOGS.is_dir():
        print(f"{LOGS}: not found; skipping the real logs")
        return
    for name in REAL:
        path = LOGS / name
        if not path.exists():
            continue
        log = open_log(path, quiet=True)
        t0 = time.perf_counter()
        fit = fit_soft_iron(log)
        dt = time.perf_counter() - t0
        rows = []
        for p in (FilterParams(), fit.apply(FilterParams())):
            sol = replay(log, p)
            st = compare_over_window(sol, log)[0].stats()
            rows.append((st["yaw_deg"][0], st["roll_deg"][0], st["horiz_m"][0], gps_vel_nll(sol)))
        (y0, r0, h0, n0), (y1, r1, h1, n1) = rows
        print(f"{name}: {fit.message} ({dt:.2f} s)")
        print(f"    yaw {y0:.2f} -> {y1:.2f} deg, roll {r0:.2f} -> {r1:.2f} deg, horizontal {h0:.2f} -> "
              f"{h1:.2f} m, GPS-velocity NLL {n1 - n0:+.1f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--parts", nargs="+", choices=("sim", "real"), default=["sim", "real"])
    args = ap.parse_args(argv)
    if "sim" in args.parts:
        sim_part(args.seeds)
    if "real" in args.parts:
        real_part()
    return 0


if __name__ == "__main__":
    sys.exit(main())
