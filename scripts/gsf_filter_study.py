"""The EKF-GSF inside the filter, per seed: in-flight yaw alignment without a
magnetometer and the emergency yaw reset (simulated flights with truth).

    python scripts/gsf_filter_study.py [--seeds 0 1 2 3 4] [--parts align fault disturbance]

``align`` (no magnetometer), per seed of the multirotor and the fixed wing:

* ``t_man``: first manoeuvre (truth: 2 s of horizontal acceleration >= 1 m/s^2, or a
  turn), as in ``scripts/gsf_study.py``; ``t_align``: when the filter started
  (``src``: its heading source);
* ``t5``: seconds from ``t_man`` after which the filter's |yaw error| stays <= 5 deg
  (goal <= 15 s);
* ``yaw``, ``roll``, ``pitch``: RMS error from ``t_man + 15 s`` to the end [deg]
  (goals 1.5, 0.3, 0.3); ``yaw_1st``/``yaw_2nd``: yaw RMS over the first and second
  half of that span (does the filter hold the yaw, or drift?); ``max``: max |yaw error|
  over it; ``in3σ``: fraction of those rows with |yaw error| <= 3 yaw_sd;
* ``s_yaw``, ``s_roll``, ``s_pitch``: the same RMS errors of the smoothed solution
  (``replay --smooth``, what an offline reprocessing gives): the backward pass carries
  the accelerometer bias and heading the flight showed later back to its start.

``fault`` (magnetometer failure, ``SimErrors(mag_failure_s, mag_failure_deg)``): the
compass reads ``DEG`` off from ``T`` on. Per seed: resets (times), ``gsf_rdy``: the
first time the filter's GSF was ready after the fault, ``t_reset - max(T, gsf_rdy)``
(goal <= 5 s), ``max_after``: max |yaw error| after the first reset (goal <= 10), and
``max_rdy15``: max |yaw error| from 15 s after ``gsf_rdy`` on (with or without a reset).

``disturbance`` (``--mag-disturbance 30 5 20``: 30 deg for 20 s from 5 s): max |yaw
error| from the start, resets.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gsf_study import first_manoeuvre  # noqa: E402
from strapnav.ekf.state import FLAG_YAW_RESET  # noqa: E402
from strapnav.params import FilterParams  # noqa: E402
from strapnav.pipeline.replay import replay  # noqa: E402
from strapnav.sim import SimErrors, simulate  # noqa: E402

RATE_HZ = 10.0


def _errors(sol, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # noqa: ANN001
    """Time since the truth start [s], euler error (n, 3) [deg], GSF yaw error [deg]."""
    t_true = (truth.t_us - truth.t_us[0]) * 1e-6
    t = (sol.t_us - truth.t_us[0]) * 1e-6
    eul = np.stack([np.interp(t, t_true, np.unwrap(truth.euler[:, i])) for i in range(3)], axis=1)
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    return t, np.degrees(wrap(sol.euler - eul)), np.degrees(wrap(sol.gsf_yaw - eul[:, 2]))


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def align_case(scenario: str, seed: int) -> dict:
    res = simulate(scenario, seed=seed, with_mag=False)
    sol = replay(res.log, FilterParams(), rate_hz=RATE_HZ)
    t, err, _ = _errors(sol, res.truth)
    tm = first_manoeuvre(res.truth)
    bad = np.nonzero(~(np.abs(err[:, 2]) <= 5.0))[0]
    t5 = (t[bad[-1] + 1] if bad.size and bad[-1] + 1 < t.size else t[0]) - tm
    after = t >= tm + 15.0
    e = err[after]
    sd = np.degrees(sol.sd_euler[after, 2])
    half = e.shape[0] // 2
    _, err_s, _ = _errors(replay(res.log, FilterParams(), rate_hz=RATE_HZ, smooth=True), res.truth)
    es = err_s[after]
    return {"s_yaw": _rms(es[:, 2]), "s_roll": _rms(es[:, 0]), "s_pitch": _rms(es[:, 1]),"t_man": tm, "t_align": (sol.init.t_us - res.truth.t_us[0]) * 1e-6, "src": sol.init.yaw_source,
            "t5": t5, "yaw": _rms(e[:, 2]), "roll": _rms(e[:, 0]), "pitch": _rms(e[:, 1]),
            "yaw_1st": _rms(e[:half, 2]), "yaw_2nd": _rms(e[half:, 2]), "max": float(np.max(np.abs(e[:, 2]))),
            "resets": sol.yaw_resets, "in3": float(np.mean(np.abs(e[:, 2]) <= 3.0 * sd))}  # fmt: skip


def tilt_floor_deg(e: SimErrors, gps_rate_hz: float = 5.0, g: float = 9.81) -> float:
    """The 1-sigma tilt error [deg] a causal filter cannot beat on the simulator's
    sensors, even with the accelerometer bias known: one horizontal axis, states
    (velocity, tilt, gyro bias), driven by the accelerometer and gyro white noise and the
    gyro bias walk, observed by the GPS velocity's white error at ``gps_rate_hz``; the
    steady-state posterior of that Kalman filter (discrete Riccati equation, Van Loan
    discretisation). What the forward filter's roll/pitch error has above it is the
    accelerometer bias it is still learning (the smoother, which sees the whole flight,
    gets close to it)."""
    from scipy.linalg import expm, solve_discrete_are

    dt = 1.0 / gps_rate_hz
    a = np.array([[0.0, g, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    qc = np.diag([e.accel_noise**2, e.gyro_noise**2, e.gyro_bias_walk**2])
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n], m[:n, n:], m[n:, n:] = -a, qc, a.T
    em = expm(m * dt)
    phi = em[n:, n:].T
    q = phi @ em[:n, n:]
    h = np.array([[1.0, 0.0, 0.0]])
    r = np.array([[e.gps_vel_white**2]])
    prior = solve_discrete_are(phi.T, h.T, q, r)
    k = prior @ h.T / (h @ prior @ h.T + r)
    post = (np.eye(n) - k @ h) @ prior
    return float(np.degrees(np.sqrt(post[1, 1])))


def fault_case(scenario: str, seed: int, t_fail: float, deg: float) -> dict:
    res = simulate(scenario, seed=seed, errors=SimErrors(mag_failure_s=t_fail, mag_failure_deg=deg))
    sol = replay(res.log, FilterParams(), rate_hz=RATE_HZ)
    t, err, gerr = _errors(sol, res.truth)
    ready = np.nonzero((t >= t_fail) & (sol.gsf_yaw_sd < FilterParams().gsf.reset_sd))[0]
    t_rdy = float(t[ready[0]]) if ready.size else float("nan")
    rs = t[(sol.flags & FLAG_YAW_RESET) != 0]
    first = float(rs[0]) if rs.size else float("nan")
    after = t >= first if rs.size else np.zeros(t.size, bool)
    pre = (t >= t_fail) & (t < first) if rs.size else t >= t_fail
    return {"resets": rs, "gsf_rdy": t_rdy, "delay": first - max(t_fail, t_rdy),
            "max_before": float(np.max(np.abs(err[pre, 2]))) if pre.any() else float("nan"),
            "max_after": float(np.max(np.abs(err[after, 2]))) if after.any() else float("nan"),
            "rms_after": _rms(err[after, 2]), "reinit": len(sol.meta.get("reinit_s", [])),
            "max_rdy15": float(np.max(np.abs(err[t >= t_rdy + 15.0, 2]))) if ready.size else float("nan")}  # fmt: skip


def disturbance_case(scenario: str, seed: int) -> dict:
    res = simulate(scenario, seed=seed, errors=SimErrors(mag_disturbance_deg=30.0, mag_disturbance_start_s=5.0,
                                                         mag_disturbance_duration_s=20.0))  # fmt: skip
    sol = replay(res.log, FilterParams(), rate_hz=RATE_HZ)
    t, err, _ = _errors(sol, res.truth)
    late = t >= 60.0
    return {"max": float(np.max(np.abs(err[:, 2]))), "t_max": float(t[np.argmax(np.abs(err[:, 2]))]),
            "rms60": _rms(err[late, 2]), "resets": sol.yaw_resets}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--parts", nargs="+", default=["align", "fault", "disturbance"],
                    choices=["align", "fault", "disturbance"])  # fmt: skip
    ap.add_argument("--fault", type=float, nargs=2, action="append", metavar=("T", "DEG"),
                    help="magnetometer failure from T s, DEG off (repeatable; default 0 90 and 60 45)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    scen = ("multirotor", "fixedwing")
    if "align" in args.parts:
        print("in-flight yaw alignment, no magnetometer (replay, kernel; errors vs truth)")
        head = (f"{'case':<11}{'seed':>5}{'t_man':>7}{'t_align':>8} {'src':<12}{'t5':>6}{'yaw':>6}{'roll':>6}"
                f"{'pitch':>6}{'yaw_1st':>8}{'yaw_2nd':>8}{'max':>6}{'resets':>7}{'in3σ':>7}"
                f"{'s_yaw':>7}{'s_roll':>7}{'s_pitch':>8}")  # fmt: skip
        print(head)
        for sc in scen:
            for s in args.seeds:
                r = align_case(sc, s)
                print(f"{sc:<11}{s:>5}{r['t_man']:>7.1f}{r['t_align']:>8.1f} {r['src']:<12}{r['t5']:>6.1f}"
                      f"{r['yaw']:>6.2f}{r['roll']:>6.2f}{r['pitch']:>6.2f}{r['yaw_1st']:>8.2f}{r['yaw_2nd']:>8.2f}"
                      f"{r['max']:>6.2f}{r['resets']:>7d}{100 * r['in3']:>6.1f}%"
                      f"{r['s_yaw']:>7.2f}{r['s_roll']:>7.2f}{r['s_pitch']:>8.2f}")  # fmt: skip
        print(f"causal floor of the roll/pitch error on these sensors, accelerometer bias known: "
              f"{tilt_floor_deg(SimErrors()):.2f} deg (tilt_floor_deg)")
    if "fault" in args.parts:
        for t_fail, deg in args.fault or [(0.0, 90.0), (60.0, 45.0)]:
            print(f"\nmagnetometer failure: {deg:g} deg from t = {t_fail:g} s (default fusion: 3-axis in flight)")
            print(f"{'case':<11}{'seed':>5}{'gsf_rdy':>8}{'delay':>7}{'max_before':>11}{'max_after':>10}"
                  f"{'rms_after':>10}{'max_rdy15':>10}{'reinit':>7}  resets [s]")  # fmt: skip
            for sc in scen:
                for s in args.seeds:
                    r = fault_case(sc, s, t_fail, deg)
                    rs = " ".join(f"{v:.1f}" for v in r["resets"]) or "-"
                    print(f"{sc:<11}{s:>5}{r['gsf_rdy']:>8.1f}{r['delay']:>7.1f}{r['max_before']:>11.2f}"
                          f"{r['max_after']:>10.2f}{r['rms_after']:>10.2f}{r['max_rdy15']:>10.2f}{r['reinit']:>7d}  {rs}")  # fmt: skip
    if "disturbance" in args.parts:
        print("\nmagnetic disturbance 30 deg for 20 s from t = 5 s")
        print(f"{'case':<11}{'seed':>5}{'max':>7}{'at [s]':>7}{'rms>60s':>8}{'resets':>7}")
        for sc in scen:
            for s in args.seeds:
                r = disturbance_case(sc, s)
                print(f"{sc:<11}{s:>5}{r['max']:>7.2f}{r['t_max']:>7.1f}{r['rms60']:>8.2f}{r['resets']:>7d}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
