"""strapnav's solution side by side with the autopilot's own estimate.

Both are brought onto the reference's time stamps (strapnav interpolated; the boot
clock is shared, SPEC §2) and into strapnav's takeoff-origin NED frame (the origins
of the two filters differ, so positions are compared through lat/lon/alt, eqs.
2.22-2.24). Differences are strapnav - onboard.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .earth import geodetic_to_ned, normal_gravity
from .ekf.state import BA
from .frames import C_b_nv, C_nv_b, euler_from_C_b_nv
from .sensors import ReferenceSolution, SensorLog

#: which onboard outputs to prefer, per channel, first available wins
PRIORITY = ("XKF1", "NKF1", "EKF1", "PX4", "POS", "AHR2", "ATT",
            "ATTITUDE+GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED")
#: simulator truth in SITL telemetry: not an onboard estimate, compared only if alone
LAST = ("SIMSTATE",)

#: the window keeps at least this much after the skip, else the skip is shortened
MIN_WINDOW_S = 10.0
#: the window ends this long before a violent event found in the IMU data
EVENT_MARGIN_S = 1.0

CHANNELS = ("north_m", "east_m", "down_m", "horiz_m", "vn_mps", "ve_mps", "vd_mps",
            "roll_deg", "pitch_deg", "yaw_deg")


#: which accelerometer-bias axes an onboard attitude estimate has states for, by the
#: name the readers give it (ArduPilot's first EKF and EKF2: ``accel_zbias`` only;
#: EKF3: a 3-axis ``accel_bias``; DCM, the ``ATT`` of AHRS_EKF_USE = 0: none). Others
#: (PX4's, MAVLink ATTITUDE) depend on the firmware and its settings: not said.
ACCEL_BIAS_STATES: dict[str, tuple[str, str]] = {
    "EKF1": ("z", "ArduPilot's first EKF"),
    "NKF1": ("z", "ArduPilot EKF2"),
    "XKF1": ("xyz", "ArduPilot EKF3"),
    "DCM": ("", "ArduPilot DCM"),
}


def tilt_from_bias(euler: np.ndarray, bias_b: np.ndarray, g: np.ndarray | float = 9.80665) -> np.ndarray:
    """Roll and pitch [rad] by which an estimator that takes the accelerometer bias
    ``bias_b`` (body, m/s^2) for tilt differs from one that estimates it: ``(..., 2)``
    at the attitudes ``euler`` (``(..., 3)``, rad). Levelling (:func:`strapnav.frames.
    level_from_specific_force`) of ``f + b``, where ``f = -g [-sin(theta), sin(phi)
    cos(theta), cos(phi) cos(theta)]`` is the specific force at that attitude, returns
    the attitude plus ``J b`` to first order; the difference is ``-J b``."""
    e = np.asarray(euler, dtype=np.float64)
    b = np.asarray(bias_b, dtype=np.float64)
    sr, cr = np.sin(e[..., 0]), np.cos(e[..., 0])
    sp, cp = np.sin(e[..., 1]), np.cos(e[..., 1])
    roll = (cr * b[..., 1] - sr * b[..., 2]) / (g * cp)
    pitch = -(cp * b[..., 0] + sp * sr * b[..., 1] + sp * cr * b[..., 2]) / g
    return np.stack([roll, pitch], axis=-1)


@dataclass
class Comparison:
    t_s: np.ndarray
    diffs: dict[str, np.ndarray]
    sources: dict[str, str]  # channel group -> reference name
    window: tuple[float, float]
    #: strapnav's accelerometer bias at ``t_s`` (body, m/s^2) ...
    accel_bias: np.ndarray | None = None
    #: ... and the roll/pitch [deg] (:func:`tilt_from_bias`) of its axes the attitude
    #: reference has no states for (all axes when it has them all, or when that is not
    #: known): what the attitude differences hold if the reference takes them for tilt
    bias_tilt: np.ndarray | None = None
    #: (axes, description) of the attitude reference's accelerometer-bias states
    #: (:data:`ACCEL_BIAS_STATES`), None when not known
    bias_states: tuple[str, str] | None = None
    #: strapnav's own 1-sigma at ``t_s``, per channel of ``diffs`` (not ``horiz_m``),
    #: in the same units
    sd: dict[str, np.ndarray] | None = None

    def in_window(self) -> np.ndarray:
        """Which of ``t_s`` lie in the statistics' window (both ends included)."""
        return (self.t_s >= self.window[0]) & (self.t_s <= self.window[1])

    def stats(self) -> dict[str, tuple[float, float, float, int]]:
        """channel -> (RMS, 95th percentile of |diff|, max |diff|, samples) in the window."""
        out = {}
        sel = self.in_window()
        for name, d in self.diffs.items():
            v = d[sel]
            v = v[np.isfinite(v)]
            if v.size == 0:
                continue
            a = np.abs(v)
            out[name] = (float(np.sqrt(np.mean(v * v))), float(np.percentile(a, 95)), float(a.max()), int(v.size))
        return out

    def within(self, k: float = 3.0) -> dict[str, float]:
        """channel -> fraction of the window's samples with ``|diff| <= k * sd``, strapnav's
        own 1-sigma alone. The difference also holds the onboard estimate's error, so
        for an honest sigma this is at most the fraction against the truth: a check
        that can only make strapnav's sigma look too small, never too large."""
        out: dict[str, float] = {}
        if not self.sd:
            return out
        sel = self.in_window()
        for name, d in self.diffs.items():
            sd = self.sd.get(name)
            if sd is None:
                continue
            ok = sel & np.isfinite(d) & np.isfinite(sd)
            if ok.any():
                out[name] = float(np.mean(np.abs(d[ok]) <= k * sd[ok]))
        return out

    def median_sd(self, name: str) -> float:
        """Median of strapnav's 1-sigma of channel ``name`` over the window's samples that
        have a difference (NaN when there are none)."""
        if not self.sd or name not in self.sd or name not in self.diffs:
            return math.nan
        sd = self.sd[name][self.in_window() & np.isfinite(self.diffs[name])]
        sd = sd[np.isfinite(sd)]
        return float(np.median(sd)) if sd.size else math.nan


def _ordered(refs: dict[str, ReferenceSolution]) -> list[tuple[str, ReferenceSolution]]:
    names = ([n for n in PRIORITY if n in refs]
             + sorted(n for n in refs if n not in PRIORITY and n not in LAST)
             + [n for n in LAST if n in refs])
    return [(n, refs[n]) for n in names]


def _pick(refs: dict[str, ReferenceSolution], have, prefer: str | None = None) -> tuple[str, ReferenceSolution] | None:  # noqa: ANN001
    order = _ordered(refs)
    if prefer and prefer in refs:
        order = [(prefer, refs[prefer])] + [o for o in order if o[0] != prefer]
    for name, r in order:
        if len(r) > 1 and np.isfinite(have(r)).mean() > 0.5:
            return name, r
    return None


def _interp(t_src: np.ndarray, y: np.ndarray, t: np.ndarray, max_gap_s: float = 1.0) -> np.ndarray:
    """Linear interpolation of (n, k) ``y`` onto ``t``; NaN outside or across gaps."""
    out = np.full((t.shape[0], y.shape[1]), np.nan)
    if t_src.shape[0] < 2:
        return out
    n = t_src.shape[0]
    ok = (t >= t_src[0]) & (t <= t_src[-1])  # the end points included
    j1 = np.clip(np.searchsorted(t_src, t), 1, n - 1)
    j0 = j1 - 1
    span = t_src[j1] - t_src[j0]
    ok &= span <= max_gap_s
    w = np.where(span > 0, (t - t_src[j0]) / np.where(span > 0, span, 1.0), 0.0)
    out[ok] = y[j0[ok]] + w[ok, None] * (y[j1[ok]] - y[j0[ok]])
    return out


def vehicle_attitude(euler_imu: np.ndarray, params: dict) -> np.ndarray:
    """strapnav's (IMU-frame) attitude in the frame the autopilot reports.

    ArduPilot reports the attitude of the vehicle body, which it takes to be the
    autopilot board rotated by AHRS_TRIM_X/Y: body-to-earth = C_nv_b(imu) R^T with
    R = C_nv_b(trim_x, trim_y, 0) (AP_AHRS ``_rotation_vehicle_body_to_autopilot_body``).
    """
    tx, ty = float(params.get("AHRS_TRIM_X", 0.0)), float(params.get("AHRS_TRIM_Y", 0.0))
    if tx == 0.0 and ty == 0.0:
        return euler_imu
    c_nv_b = C_nv_b(euler_imu)
    c_nv_v = c_nv_b @ C_b_nv(np.array([tx, ty, 0.0]))
    return euler_from_C_b_nv(np.swapaxes(c_nv_v, -1, -2))


def compare(sol, log: SensorLog, skip_s: float = 30.0, until_s: float | None = None) -> Comparison | None:  # noqa: ANN001
    """Differences strapnav - onboard at the onboard estimate's epochs.

    Attitude: compared in the autopilot's vehicle frame (:func:`vehicle_attitude`),
    against the attitude the autopilot flew on (ArduPilot with AHRS_EKF_USE = 0: the
    DCM ``ATT``, else its EKF). Onboard rows with an all-zero attitude (an EKF not yet
    initialised) are left out.
    """
    sol = sol.main_segment()  # the onboard estimate is on the main boot segment's clock
    if not log.reference or len(sol) < 2:
        return None
    params = log.meta.get("params") or {}
    t_sol = sol.t_us * 1e-6
    ned_sol = sol.ned
    euler_u = vehicle_attitude(sol.euler, params)
    euler_u[:, 2] = np.unwrap(euler_u[:, 2])
    sol_cols = np.column_stack([ned_sol, sol.vel_ned, euler_u])
    pos = _pick(log.reference, lambda r: r.lat)
    vel = _pick(log.reference, lambda r: r.vel_ned[:, 0])
    att = _pick(log.reference, lambda r: r.euler[:, 0],
                prefer="ATT" if params.get("AHRS_EKF_USE", 1.0) == 0.0 else None)
    base = pos or vel or att
    if base is None:
        return None
    t_ref = base[1].t_us * 1e-6
    t_ref = t_ref[(t_ref >= t_sol[0]) & (t_ref <= t_sol[-1])]
    if t_ref.size < 2:
        return None
    gap = max(1.0, 3.0 * float(np.median(np.diff(t_sol))))  # sparse-IMU logs have ~1 s rows
    s = _interp(t_sol, sol_cols, t_ref, max_gap_s=gap)
    sd_i = _interp(t_sol, np.column_stack([sol.sd_pos_ned, sol.sd_vel, np.degrees(sol.sd_euler)]), t_ref,
                   max_gap_s=gap)
    sd: dict[str, np.ndarray] = {}
    diffs: dict[str, np.ndarray] = {}
    sources: dict[str, str] = {}
    if pos:
        name, r = pos
        llh = np.column_stack([r.lat, r.lon, r.alt_m])
        ned_ref = geodetic_to_ned(llh, sol.origin_llh)
        ned_i = _interp(r.t_us * 1e-6, ned_ref, t_ref, max_gap_s=2.0)
        d = s[:, 0:3] - ned_i
        diffs["north_m"], diffs["east_m"], diffs["down_m"] = d[:, 0], d[:, 1], d[:, 2]
        diffs["horiz_m"] = np.hypot(d[:, 0], d[:, 1])
        sd["north_m"], sd["east_m"], sd["down_m"] = sd_i[:, 0], sd_i[:, 1], sd_i[:, 2]
        sources["position"] = name
    if vel:
        name, r = vel
        v_i = _interp(r.t_us * 1e-6, r.vel_ned, t_ref, max_gap_s=2.0)
        d = s[:, 3:6] - v_i
        diffs["vn_mps"], diffs["ve_mps"], diffs["vd_mps"] = d[:, 0], d[:, 1], d[:, 2]
        sd["vn_mps"], sd["ve_mps"], sd["vd_mps"] = sd_i[:, 3], sd_i[:, 4], sd_i[:, 5]
        sources["velocity"] = name
    if att:
        name, r = att
        e = r.euler.copy()
        e[np.all(e == 0.0, axis=1)] = np.nan
        ok = np.isfinite(e[:, 2])
        e[ok, 2] = np.unwrap(e[ok, 2])
        e_i = _interp(r.t_us * 1e-6, e, t_ref, max_gap_s=2.0)
        d = s[:, 6:9] - e_i
        d = (d + np.pi) % (2 * np.pi) - np.pi
        diffs["roll_deg"], diffs["pitch_deg"], diffs["yaw_deg"] = (np.degrees(d[:, i]) for i in range(3))
        # the sigma of strapnav's Euler angles; the vehicle frame (the autopilot's trim)
        # differs from the body frame by a fraction of a degree
        sd["roll_deg"], sd["pitch_deg"], sd["yaw_deg"] = sd_i[:, 6], sd_i[:, 7], sd_i[:, 8]
        sources["attitude"] = name
        kind = "DCM" if name == "ATT" and params.get("AHRS_EKF_USE", 1.0) == 0.0 else name
        states = ACCEL_BIAS_STATES.get(kind)
        bias = _interp(t_sol, sol.x[:, BA], t_ref, max_gap_s=gap)
        lacks = bias.copy()
        if states and states[0] != "xyz":  # the axes it estimates itself are not in its tilt
            for axis in states[0]:
                lacks[:, "xyz".index(axis)] = 0.0
        g = normal_gravity(sol.origin_llh[0], sol.origin_llh[2])
        tilt = np.degrees(tilt_from_bias(s[:, 6:9], lacks, g))
    t0 = t_sol[0] + skip_s
    t1 = t_sol[-1] if until_s is None else until_s
    if not att:
        return Comparison(t_ref, diffs, sources, (t0, t1), sd=sd)
    return Comparison(t_ref, diffs, sources, (t0, t1), bias, tilt, states, sd)


def violent_event(log: SensorLog, t0_s: float, t1_s: float) -> tuple[float, float, float] | None:
    """(time of the first violent IMU sample, max |gyro|, max |accel| from then on) within
    [t0_s, t1_s], or None; "violent" is :func:`strapnav.tuning.static.first_violent_sample`
    (|gyro| > 10 rad/s or |accel| > 5 g)."""
    from .tuning.static import first_violent_sample

    imu = log.imu
    if len(imu) == 0:
        return None
    t = imu.t_us * 1e-6
    i = first_violent_sample(imu, int(t0_s * 1e6))
    if i is None or t[i] > t1_s:
        return None
    g = np.linalg.norm(imu.gyro[i:], axis=1)
    a = np.linalg.norm(imu.accel[i:], axis=1)
    return float(t[i]), float(g.max()), float(a.max())


@dataclass
class Window:
    """The span the statistics cover and why (the same rules as ``docs/compare.md``)."""

    skip_s: float
    until_s: float | None
    notes: list[str]


def comparison_window(sol, log: SensorLog, skip_s: float = 30.0) -> Window:  # noqa: ANN001
    """Skip the first ``skip_s`` of the solution (shortened to a third of the span when
    fewer than :data:`MIN_WINDOW_S` would remain) and end :data:`EVENT_MARGIN_S` before
    the first violent event in the IMU data (:func:`violent_event`): the window of
    ``scripts/compare_table.py`` and ``docs/compare.md``."""
    from .tuning.static import EVENT_ACCEL, EVENT_GYRO

    notes: list[str] = []
    t_sol = sol.t_us * 1e-6
    span = float(t_sol[-1] - t_sol[0]) if len(t_sol) else 0.0
    skip = skip_s
    if span - skip < MIN_WINDOW_S:
        skip = round(span / 3.0, 1)
        notes.append(f"the solution spans only {span:.1f} s, so the skip is shortened from {skip_s:g} s "
                     f"to {skip:.1f} s")
    until = None
    if len(t_sol):
        ev = violent_event(log, float(t_sol[0]) + skip, float(t_sol[-1]))
        if ev is not None:
            until = ev[0] - EVENT_MARGIN_S
            notes.append(f"violent event from t = {ev[0]:.2f} s (|gyro| up to {ev[1]:.1f} rad/s, |accel| up to "
                         f"{ev[2]:.0f} m/s^2; thresholds {EVENT_GYRO:g} rad/s, {EVENT_ACCEL:.0f} m/s^2): the "
                         f"window ends {EVENT_MARGIN_S:g} s before it")
    return Window(skip, until, notes)


def compare_over_window(sol, log: SensorLog, skip_s: float = 30.0) -> tuple[Comparison | None, Window]:  # noqa: ANN001
    """:func:`compare` over :func:`comparison_window`: the statistics ``replay --compare``,
    the report, ``batch``, the API and ``docs/compare.md`` give. Returns the comparison
    (None without an onboard estimate) and the window with its reasons."""
    win = comparison_window(sol, log, skip_s)
    return compare(sol, log, skip_s=win.skip_s, until_s=win.until_s), win


def reference_problem(log: SensorLog) -> str | None:
    """Why ``--compare`` cannot work on ``log`` (None when it has an onboard estimate with
    position, velocity or attitude); checked before the filter runs, so nothing is written."""
    if not log.reference:
        return "the log has no onboard estimate to compare with"
    if not any(_pick(log.reference, f) for f in (lambda r: r.lat, lambda r: r.vel_ned[:, 0],
                                                  lambda r: r.euler[:, 0])):
        return "the log's onboard estimates hold no usable position, velocity or attitude"
    return None


def format_stats(cmp: Comparison, notes: list[str] | None = None) -> list[str]:
    st = cmp.stats()
    lines = [
        f"strapnav - onboard ({', '.join(f'{k}: {v}' for k, v in cmp.sources.items())}), "
        f"t = {cmp.window[0]:.1f} .. {cmp.window[1]:.1f} s",
    ]
    lines += [f"  window: {n}" for n in (notes or [])]
    inside = cmp.within(3.0)
    lines.append(f"  {'channel':10s} {'RMS':>9s} {'p95':>9s} {'max':>9s} {'n':>7s} {'in 3sd':>7s}")
    for name in CHANNELS:
        if name in st:
            r, p, m, n = st[name]
            f = f"{100 * inside[name]:6.1f}%" if name in inside else ""
            lines.append(f"  {name:10s} {r:9.3f} {p:9.3f} {m:9.3f} {n:7d} {f:>7s}".rstrip())
    lines += bias_tilt_lines(cmp)
    return lines


def bias_tilt_lines(cmp: Comparison) -> list[str]:
    """What strapnav's accelerometer bias says about the roll/pitch differences: its
    window mean, the tilt it amounts to (:attr:`Comparison.bias_tilt`) and the mean
    differences, with what the reference estimates itself (none when no attitude was
    compared). A reference without horizontal bias states levels on the biased
    specific force, so its roll and pitch differ from strapnav's by about that tilt."""
    if cmp.bias_tilt is None or cmp.accel_bias is None or "roll_deg" not in cmp.diffs:
        return []
    sel = cmp.in_window()
    d = np.column_stack([cmp.diffs["roll_deg"], cmp.diffs["pitch_deg"]])
    sel &= np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(cmp.bias_tilt), axis=1)
    if not sel.any() or not np.any(cmp.accel_bias[sel] != 0.0):
        return []  # none estimated (a sparse-IMU log: no strapdown, no bias states)
    b = cmp.accel_bias[sel].mean(axis=0)
    tilt = cmp.bias_tilt[sel].mean(axis=0)
    diff = d[sel].mean(axis=0)
    name = cmp.sources.get("attitude", "the reference")
    axes, what = cmp.bias_states if cmp.bias_states else (None, "")
    if axes is None:
        who = f"whether {name} estimates it is not known here"
    elif axes == "xyz":
        who = f"{name} ({what}) estimates it on all three axes itself, so its tilt need not hold it"
    elif axes == "":
        who = f"{name} ({what}) has no accelerometer-bias states: it takes the bias for tilt"
    else:
        rest = "/".join(a for a in "xyz" if a not in axes)
        who = f"{name} ({what}) has a {'/'.join(axes)} accelerometer bias only: it takes the {rest} bias for tilt"
    used = "xyz" if axes in (None, "xyz", "") else "".join(a for a in "xyz" if a not in axes)
    shown = ", ".join(f"{a} {b['xyz'.index(a)]:+.3f}" for a in used)
    return [f"  strapnav's accelerometer bias (window mean: {shown} m/s^2) is roll {tilt[0]:+.2f}, "
            f"pitch {tilt[1]:+.2f} deg of tilt;",
            f"    {who} (mean differences: roll {diff[0]:+.2f}, pitch {diff[1]:+.2f} deg)"]


def compare_paths(out_csv: Path) -> list[Path]:
    """The files ``run_compare`` writes next to the solution CSV."""
    stem = Path(out_csv).with_suffix("")
    return [Path(f"{stem}_compare.csv"), Path(f"{stem}_compare_stats.csv"), Path(f"{stem}_compare.png")]


def run_compare(sol, log: SensorLog, out_csv: Path, quiet: bool = False,  # noqa: ANN001
                skip_s: float = 30.0, until_s: float | None = None) -> list[Path]:
    """Print the comparison and write ``<out>_compare.csv``, ``_compare_stats.csv`` and
    ``_compare.png`` next to the solution CSV. Returns the paths written (none, after a
    note saying why, when the onboard estimate does not overlap the solution).

    The statistics cover :func:`comparison_window` (the first ``skip_s`` skipped, the
    window ending before a violent event), unless ``until_s`` is given; the window and
    its reasons are printed, and the plot's legend gives the same RMS as the table."""
    from .plot import plot_compare
    from .progress import note

    if until_s is None:
        cmp, win = compare_over_window(sol, log, skip_s)
    else:
        win = Window(skip_s, until_s, [])
        cmp = compare(sol, log, skip_s=skip_s, until_s=until_s)
    if cmp is None:
        note("compare: nothing compared: the onboard estimate does not overlap the solution", quiet)
        return []
    for line in format_stats(cmp, win.notes):
        note(line, quiet)
    paths = compare_paths(out_csv)
    names = [c for c in CHANNELS if c in cmp.diffs]
    table = np.column_stack([cmp.t_s] + [cmp.diffs[c] for c in names])
    np.savetxt(paths[0], table, delimiter=",", fmt="%.5f", header=",".join(["time_s"] + names), comments="")
    with paths[1].open("w") as fh:
        fh.write("channel,rms,p95,max,n,source,t_from_s,t_to_s,in_3sd\n")
        src = {"n": "position", "e": "position", "d": "position", "h": "position", "v": "velocity",
               "r": "attitude", "p": "attitude", "y": "attitude"}
        inside = cmp.within(3.0)
        for name, (r, p, m, n) in cmp.stats().items():
            group = src[name[0]] if not name.startswith("v") else "velocity"
            f = f"{inside[name]:.4f}" if name in inside else ""
            fh.write(f"{name},{r:.5f},{p:.5f},{m:.5f},{n},{cmp.sources.get(group, '')},"
                     f"{cmp.window[0]:.3f},{cmp.window[1]:.3f},{f}\n")
    plot_compare(str(paths[2]), cmp.t_s, cmp.diffs, title=f"strapnav - onboard: {Path(log.meta.get('path', '')).name}",
                 window=cmp.window)
    return paths
