"""A long simulated flight against truth: RMS and 3-sigma coverage of every position,
velocity and attitude channel (issue 9's 1-hour check).

    python scripts/long_flight_study.py [--scenario multirotor] [--duration 3600] [--rate 200] [--seed 7]

Rows at 10 Hz; the first ``--skip`` seconds (alignment) are left out.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from strapnav.earth import geodetic_to_ned
from strapnav.pipeline import replay
from strapnav.sim import simulate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="multirotor", choices=("multirotor", "fixedwing"))
    ap.add_argument("--duration", type=float, default=3600.0, help="flight length [s]")
    ap.add_argument("--rate", type=float, default=200.0, help="IMU rate [Hz]")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--skip", type=float, default=60.0, help="seconds left out after the start [s]")
    args = ap.parse_args()
    t0 = time.perf_counter()
    r = simulate(args.scenario, seed=args.seed, duration_s=args.duration, imu_rate_hz=args.rate)
    sol = replay(r.log, rate_hz=10.0)
    tt = (r.truth.t_us - r.truth.t_us[0]) * 1e-6
    t = (sol.t_us - r.truth.t_us[0]) * 1e-6
    keep = t > args.skip
    ned_true = geodetic_to_ned(r.truth.llh, sol.origin_llh)

    def wrap(a: np.ndarray) -> np.ndarray:
        return (a + np.pi) % (2 * np.pi) - np.pi

    rows = []
    for k, name in enumerate(("north", "east", "down")):
        rows.append((name, "m", sol.ned[:, k] - np.interp(t, tt, ned_true[:, k]), sol.sd_pos_ned[:, k]))
    for k, name in enumerate(("vn", "ve", "vd")):
        rows.append((name, "m/s", sol.vel_ned[:, k] - np.interp(t, tt, r.truth.vel_ned[:, k]), sol.sd_vel[:, k]))
    for k, name in enumerate(("roll", "pitch", "yaw")):
        err = wrap(sol.euler[:, k] - np.interp(t, tt, np.unwrap(r.truth.euler[:, k])))
        rows.append((name, "deg", np.degrees(err), np.degrees(sol.sd_euler[:, k])))
    print(f"{args.scenario} seed {args.seed}: {args.duration:.0f} s at {args.rate:.0f} Hz, "
          f"{int(keep.sum())} rows after {args.skip:.0f} s")
    print(f"{'channel':8s} {'RMS':>9s}  {'max':>9s}  within 3 sigma")
    for name, unit, err, sd in rows:
        e, s = err[keep], sd[keep]
        print(f"{name:8s} {np.sqrt(np.mean(e**2)):7.3f} {unit:3s} {np.max(np.abs(e)):7.3f} {unit:3s} "
              f"{100 * np.mean(np.abs(e) <= 3 * s):6.2f} %")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
