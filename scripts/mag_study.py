"""3-axis magnetometer fusion on simulated flights with an unknown hard iron (per-seed table).

    python scripts/mag_study.py [--seeds 1 2 3 4 5] [--hard-iron-pct 5] [--scenario multirotor fixedwing]
                                [--heading-only] [--duration S]

Per scenario and seed: yaw RMS from 60 s after the filter start to the end [deg], roll
and pitch RMS over the same span [deg], the body-bias error |b_est - b_true| / |b_true|
at the end (percent), the final 1-sigma of yaw [deg], and the share of magnetometer
updates that were 3-axis. ``--heading-only`` runs the old heading-only fusion for
comparison (``mag.fusion_3d = false``).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from strapnav.ekf.state import E_YAW, KIND_NAMES, MAG_BIAS
from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import simulate
from strapnav.sim.core import SimErrors
from strapnav.sim.evaluate import score

SKIP_S = 60.0


def run(scenario: str, seed: int, pct: float, heading_only: bool, duration: float | None) -> dict[str, float]:
    r = simulate(scenario, seed=seed, duration_s=duration, errors=SimErrors(mag_hard_iron_pct=pct))
    params = FilterParams()
    params.mag.fusion_3d = not heading_only
    sol = replay(r.log, params)
    sc = score(sol, r.truth, skip_s=SKIP_S)
    b_true = np.asarray(r.truth.mag_hard_iron)
    b_est = sol.x[-1, MAG_BIAS]
    il = sol.innovations
    k3, k1 = KIND_NAMES.index("mag3d"), KIND_NAMES.index("mag")
    n3 = int((il.used & il.accepted & (il.kind == k3)).sum())
    n1 = int((il.used & il.accepted & (il.kind == k1)).sum())
    roll, pitch = sc.tilt_rms_deg
    return {"yaw": sc.yaw_rms_deg, "roll": roll, "pitch": pitch,
            "bias_pct": 100.0 * float(np.linalg.norm(b_est - b_true) / np.linalg.norm(b_true)),
            "b_true": float(np.linalg.norm(b_true)),
            "yaw_sd": float(np.degrees(np.median(sol.sd[sol.t_us * 1e-6 >= sol.t_us[0] * 1e-6 + SKIP_S, E_YAW]))),
            "share3": n3 / max(1, n1 + n3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--scenario", nargs="+", default=["multirotor", "fixedwing"])
    ap.add_argument("--hard-iron-pct", type=float, default=5.0)
    ap.add_argument("--heading-only", action="store_true")
    ap.add_argument("--duration", type=float, default=None)
    a = ap.parse_args()
    print(f"hard iron {a.hard_iron_pct:g} % of the field; {'heading-only' if a.heading_only else '3-axis (auto)'} "
          f"fusion; RMS from {SKIP_S:g} s after the filter start")
    print(f"{'scenario':<11} {'seed':>4} {'yaw RMS':>8} {'roll':>6} {'pitch':>6} {'|b| G':>7} {'bias err':>8} "
          f"{'yaw sd':>7} {'3-axis':>7} {'s':>5}")
    for scen in a.scenario:
        for seed in a.seeds:
            t0 = time.perf_counter()
            f = run(scen, seed, a.hard_iron_pct, a.heading_only, a.duration)
            print(f"{scen:<11} {seed:>4} {f['yaw']:>7.2f}° {f['roll']:>5.2f}° {f['pitch']:>5.2f}° {f['b_true']:>7.4f} "
                  f"{f['bias_pct']:>7.1f}% {f['yaw_sd']:>6.2f}° {100 * f['share3']:>6.0f}% {time.perf_counter() - t0:>5.1f}",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
