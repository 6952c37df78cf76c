"""EKF-GSF yaw study on simulated flights without a magnetometer (per-seed figures).

    python scripts/gsf_study.py [--seeds 0 1 2 3 4] [--models 5] [--min-dt S] [--no-gps-comp]
                                [--no-still-bias] [--vel-noise Q] [--yaw-noise Q] [--tilt-gain K]

For each seed of the multirotor, the fixed wing and the fixed wing in wind, prints:

* ``t_man``: the first manoeuvre, the start of the first 2 s with horizontal
  acceleration >= 1 m/s^2 (truth), or of a turn (course rate >= 5 deg/s for 2 s);
* ``ready``: seconds from ``t_man`` until :func:`~strapnav.ekf.gsf.gsf_ready`;
* ``err@ready``: yaw error at that instant [deg];
* ``t5``: seconds from ``t_man`` after which |error| <= 5 deg for the rest of the flight;
* ``max15``: max |error| from ``t_man + 15 s`` to the end [deg];
* ``rms``: yaw RMS from ``ready`` to the end [deg]; ``sd``: median σ over it [deg];
* ``in3σ``: fraction of samples with |error| <= 3σ from ``ready`` to the end;
* ``nees``: mean of (error/σ)^2 over it (1 for an exactly consistent σ; below 1: σ
  conservative).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from strapnav.ekf.gsf import gsf_config, run_gsf_log
from strapnav.sim import simulate

WIND = (3.0, -6.0)


def first_manoeuvre(truth) -> float:  # noqa: ANN001
    t = (truth.t_us - truth.t_us[0]) * 1e-6
    v = truth.vel_ned[:, :2]
    dt = np.gradient(t)
    a = np.linalg.norm(np.gradient(v, axis=0) / dt[:, None], axis=1)
    speed = np.linalg.norm(v, axis=1)
    course = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    rate = np.where(speed > 2.0, np.abs(np.gradient(course) / dt), 0.0)
    active = (a >= 1.0) | (rate >= np.radians(5.0))
    n2 = int(round(2.0 / np.median(dt)))
    run = np.convolve(active.astype(float), np.ones(n2), mode="valid")
    k = np.nonzero(run >= n2)[0]
    return float(t[k[0]]) if k.size else float("nan")


def study(scenario: str, seed: int, n_models: int, cfg: np.ndarray, wind: tuple[float, float],
          min_dt: float = 0.0) -> dict:
    res = simulate(scenario, seed=seed, with_mag=False, with_baro=False, wind_ne=wind)
    tr = res.truth
    trk = run_gsf_log(res.log, n_models=n_models, cfg=cfg, min_dt_s=min_dt)
    t = (tr.t_us - tr.t_us[0]) * 1e-6
    err = np.degrees((trk.yaw - tr.euler[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    sd = np.degrees(trk.yaw_sd)
    tm = first_manoeuvre(tr)
    iready = np.nonzero(trk.ready & (t >= tm))[0]
    i0 = int(iready[0]) if iready.size else t.size - 1
    bad = np.nonzero(~(np.abs(err) <= 5.0))[0]
    t5 = (t[bad[-1] + 1] if bad.size and bad[-1] + 1 < t.size else (t[0] if not bad.size else np.nan)) - tm
    after15 = t >= tm + 15.0
    e_after, s_after = err[i0:], sd[i0:]
    return {
        "t_man": tm,
        "ready": t[i0] - tm if iready.size else np.nan,
        "err_ready": err[i0],
        "t5": t5,
        "max15": float(np.nanmax(np.abs(err[after15]))) if after15.any() else np.nan,
        "rms": float(np.sqrt(np.mean(e_after**2))),
        "sd": float(np.median(s_after)),
        "in3": float(np.mean(np.abs(e_after) <= 3.0 * s_after)),
        "nees": float(np.mean((e_after / s_after) ** 2)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--models", type=int, default=5)
    ap.add_argument("--min-dt", type=float, default=0.0, help="predict over >= S of IMU increments (0: every sample)")
    ap.add_argument("--no-gps-comp", action="store_true", help="AHRS without GPS-acceleration compensation")
    ap.add_argument("--no-still-bias", action="store_true", help="no gyro-bias learning at rest")
    ap.add_argument("--vel-noise", type=float, default=None, help="velocity process noise [m/s/sqrt(s)]")
    ap.add_argument("--yaw-noise", type=float, default=None, help="yaw process noise [rad/sqrt(s)]")
    ap.add_argument("--tilt-gain", type=float, default=None, help="AHRS tilt gain [1/s]")
    ap.add_argument("--cases", nargs="+", default=["multirotor", "fixedwing", "wind"],
                    choices=["multirotor", "fixedwing", "wind"])  # fmt: skip
    args = ap.parse_args()
    kw = {k: v for k, v in (("vel_noise", args.vel_noise), ("yaw_noise", args.yaw_noise),
                            ("tilt_gain", args.tilt_gain)) if v is not None}  # fmt: skip
    if args.no_still_bias:
        kw["still_tau_s"] = 0.0
    cfg = gsf_config(gps_acc_compensation=not args.no_gps_comp, **kw)
    print(f"EKF-GSF, {args.models} models, GPS-acceleration compensation {'off' if args.no_gps_comp else 'on'}; "
          "no magnetometer; full-length flights (multirotor 180 s, fixed wing 240 s)")  # fmt: skip
    head = f"{'case':<22}{'seed':>5}{'t_man':>7}{'ready':>7}{'err@rdy':>9}{'t5':>7}{'max15':>7}{'rms':>7}{'sd':>7}{'in3σ':>7}{'nees':>6}"
    print(head)
    print("-" * len(head))
    t0 = time.perf_counter()
    cases = {"multirotor": ("multirotor", "multirotor", (0.0, 0.0)),
             "fixedwing": ("fixed wing", "fixedwing", (0.0, 0.0)),
             "wind": (f"fixed wing, wind {np.hypot(*WIND):.1f}", "fixedwing", WIND)}  # fmt: skip
    if args.min_dt:
        kw_show = dict(kw, min_dt_s=args.min_dt)
    else:
        kw_show = kw
    if kw_show:
        print("settings: " + ", ".join(f"{k}={v:g}" for k, v in kw_show.items()))
    for case, scen, wind in (cases[c] for c in args.cases):
        rows = []
        for seed in args.seeds:
            r = study(scen, seed, args.models, cfg, wind, args.min_dt)
            rows.append(r)
            print(f"{case:<22}{seed:>5}{r['t_man']:>7.1f}{r['ready']:>7.1f}{r['err_ready']:>9.2f}{r['t5']:>7.1f}"
                  f"{r['max15']:>7.2f}{r['rms']:>7.2f}{r['sd']:>7.2f}{100 * r['in3']:>6.1f}%{r['nees']:>6.2f}")  # fmt: skip
        worst = {k: max(r[k] for r in rows) for k in ("ready", "t5", "max15", "rms")}
        print(f"{'  worst':<27}{'':>7}{worst['ready']:>7.1f}{'':>9}{worst['t5']:>7.1f}{worst['max15']:>7.2f}"
              f"{worst['rms']:>7.2f}{'':>7}{100 * min(r['in3'] for r in rows):>6.1f}%")  # fmt: skip
    print(f"({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
