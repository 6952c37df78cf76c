"""GPS-position NIS on the shared real logs: defaults, recommended GPS model, ``tune``.

For every shared real (not SITL) log with IMU >= 40 Hz (and ALD_0036 at 25 Hz), prints
the mean NIS / dof of GPS position and GPS velocity (accepted updates, the filter's own
gates) and the number of rejected GPS-position updates:

* with today's defaults (:class:`strapnav.params.FilterParams`);
* with ``data/params/recommended_gps.toml`` (the candidate new GPS defaults);
* after ``strapnav tune`` on that log alone (default tunables, ``--jobs``), with the
  fitted GPS terms and their status (determined / held at the start / one-sided / on a
  bound).

``--sim`` adds the simulated flights of tests/test_filter_sim.py (multirotor seeds 1-3,
fixed wing 1-2) with the defaults and with the recommended file: smallest 3-sigma
fraction over the 9 channels, GPS NIS/dof, rejected GPS-position updates; and the same
flights with a receiver-like GPS error (:data:`RECEIVER_LIKE`: 1 cm white, Gauss-Markov
0.2 m / 0.4 m with tau 1000 s, i.e. what the recommended file assumes) replayed with
the recommended file.

    python scripts/gps_nis_study.py [--logs DIR] [--jobs 2] [--no-tune] [--sim]

Run time on the shared 2-core machine (loaded): ~30 s without tuning, ~5 min with it,
+1 min with --sim.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from strapnav.io import open_log  # noqa: E402
from strapnav.params import FilterParams  # noqa: E402
from strapnav.pipeline import replay  # noqa: E402

LOGS = ("DKLA_log171.bin", "ERLE_pxf_copter_5-12-2014_218.BIN", "PFC_test_log_centre_position.BIN",
        "ASCEND_test.ulg", "ALD_log_0036_mechanical_failure.bin")
RECOMMENDED = ROOT / "data" / "params" / "recommended_gps.toml"
#: simulator GPS errors that behave like the real receivers above (smoothed fixes)
RECEIVER_LIKE = {"gps_pos_white_h": 0.01, "gps_pos_white_v": 0.02, "gps_pos_gm_h": 0.2, "gps_pos_gm_v": 0.4,
                 "gps_pos_gm_tau_s": 1000.0, "gps_vel_white": 0.05}
GPS_TERMS = ("gps.pos_scale", "gps.vel_scale", "gps.bias_sigma_h", "gps.bias_sigma_v", "gps.bias_tau_s")


def nis(sol) -> tuple[float, float, int, int]:  # noqa: ANN001
    s = sol.innovations.summary()
    p, v = s["gps_pos"], s["gps_vel"]
    return p["mean_nis"] / p["dof"], v["mean_nis"] / v["dof"], int(p["rejected"]), int(p["used"])


def cell(c: tuple[float, float, int, int]) -> str:
    return f"{c[0]:6.3f} {c[1]:5.2f} {c[2]:4d}"


def status(res, name: str) -> str:  # noqa: ANN001
    if name in res.held:
        return "held"
    if name in res.at_bound:
        return "ON BOUND"
    if name in res.one_sided:
        return "one-sided"
    if name in res.nearest:
        return "plateau: nearest start"
    return "ok" if res.determined(name) else "weak"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, default=ROOT.parent / "shared" / "data" / "logs")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-tune", action="store_true")
    ap.add_argument("--sim", action="store_true")
    a = ap.parse_args()
    if not a.logs.is_dir():
        a.logs = Path("/work/shared/data/logs")
    rec = FilterParams.load(RECOMMENDED)
    print("GPS NIS/dof (position, velocity) and rejected GPS-position updates, per log")
    print(f"{'log':38s} {'fixes':>5s} | {'defaults':^17s} | {'recommended':^17s} | {'tuned':^17s}")
    tuned_rows = []
    for name in LOGS:
        path = a.logs / name
        if not path.is_file():
            print(f"{name}: not found in {a.logs}")
            continue
        log = open_log(path, quiet=True)
        d = nis(replay(log, FilterParams(), rate_hz=1.0))
        r = nis(replay(log, rec, rate_hz=1.0))
        t_cell = ""
        if not a.no_tune:
            from strapnav.tuning.fit import tune

            t0 = time.monotonic()
            res = tune([path], FilterParams(), jobs=a.jobs)
            t = nis(replay(log, res.params, rate_hz=1.0))
            t_cell = cell(t)
            tuned_rows.append((name, res, time.monotonic() - t0))
        print(f"{name:38s} {d[3]:5d} | {cell(d)} | {cell(r)} | {t_cell}", flush=True)
    for name, res, dt in tuned_rows:
        from strapnav.tuning.fit import get_param

        terms = ", ".join(f"{n.split('.')[1]} {get_param(res.params, n):.4g} ({status(res, n)})" for n in GPS_TERMS)
        others = ", ".join(f"{n} ({status(res, n)})" for n in res.tunables if n not in GPS_TERMS)
        print(f"{name}: tune {dt:.0f} s, NLL {res.nll_start:.1f} -> {res.nll_end:.1f}"
              f"{' REFUSED' if res.refused else ''}, delay {1e3 * res.params.gps.delay_s:.0f} ms")
        print(f"    GPS: {terms}")
        print(f"    others: {others}")
        print(f"    on a bound: {', '.join(res.at_bound) or 'none'}; one-sided: {', '.join(res.one_sided) or 'none'}")
        lines = res.lines()
        k = next(i for i, ln in enumerate(lines) if ln.startswith("NIS per aiding source"))
        print("\n".join("    " + ln for ln in lines[k:]))
    if a.sim:
        from strapnav.sim import SimErrors, simulate
        from strapnav.sim.evaluate import score

        print("\nsimulated flights (tests/test_filter_sim.py): min 3-sigma fraction over 9 channels, "
              "GPS NIS/dof pos/vel, rejected GPS-position updates")
        for scen, seed, skip in (("multirotor", 1, 44.0), ("multirotor", 2, 44.0), ("multirotor", 3, 44.0),
                                 ("fixedwing", 1, 70.0), ("fixedwing", 2, 70.0)):
            sim = simulate(scen, seed=seed)
            rx = simulate(scen, seed=seed, errors=SimErrors(**RECEIVER_LIKE))
            row = []
            for s, p in ((sim, FilterParams()), (sim, rec), (rx, rec)):
                sol = replay(s.log, p)
                w = score(sol, s.truth, skip_s=skip).within_3sigma()
                c = nis(sol)
                row.append(f"{100 * w.min():5.1f}% {c[0]:5.2f} {c[1]:5.2f} {c[2]:4d}")
            print(f"  {scen:10s} seed {seed}: defaults {row[0]} | recommended {row[1]} | "
                  f"receiver-like sim, recommended {row[2]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
