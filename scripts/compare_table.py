#!/usr/bin/env python
"""Regenerate docs/compare.md: strapnav against the autopilot's own estimate on every
shared log (``strapnav replay LOG --compare``, in process).

    python scripts/compare_table.py [--logs DIR] [--skip S] [-o docs/compare.md]

For each log: replay with the default parameters, :func:`strapnav.compare.compare`
over the flight minus the first ``--skip`` seconds (and minus a violent event, detected
from the IMU data), RMS / 95th percentile / max of the differences, and notes that
explain misses from the log's own data (parameters, rates, motion, events). The table
is printed and written as Markdown.
"""

from __future__ import annotations

import argparse
import copy
import datetime as _dt
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOGS = ROOT.parent / "shared" / "data" / "logs"

#: the issue's gates (RMS of strapnav - onboard) on real copter logs with IMU >= 40 Hz
GATES = {"roll_deg": 2.0, "pitch_deg": 2.0, "yaw_deg": 5.0, "horiz_m": 3.0, "vel_mps": 0.5}
GATE_LOGS = ("DKLA_log171.bin", "ERLE_pxf_copter_5-12-2014_218.BIN")
from strapnav.batch import LOG_SUFFIXES as SUFFIXES  # noqa: E402 - every format strapnav reads
from strapnav.tuning.static import EVENT_GYRO  # noqa: E402

#: strapnav further than this from the GPS it fuses (horizontal RMS) counts as diverged
DIVERGED_M = 10.0


@dataclass
class Row:
    name: str
    fmt: str = ""
    vehicle: str = ""
    imu_hz: float = float("nan")
    window: tuple[float, float] | None = None
    sources: dict[str, str] = field(default_factory=dict)
    stats: dict[str, tuple[float, float, float, int]] = field(default_factory=dict)
    #: channel -> fraction of the window's samples within 3 of strapnav's 1-sigma
    within: dict[str, float] = field(default_factory=dict)
    gps_vs_ref_h: float = float("nan")
    sol_vs_gps_h: float = float("nan")
    error: str = ""
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    #: ``replay --gps-delay auto`` on this log: the choice, and horiz/yaw RMS with it
    delay: object = None
    delay_stats: dict[str, float] = field(default_factory=dict)


def _fmt3(st: dict, key: str, digits: int = 2) -> str:
    if key not in st:
        return "-"
    r, p, m, _ = st[key]
    return f"{r:.{digits}f} / {p:.{digits}f} / {m:.{digits}f}"


def _mav_type(v: int) -> str:
    """MAVLink's name of a MAV_TYPE value (14: "octorotor"), from pymavlink's enum."""
    from pymavlink.dialects.v20 import common

    entry = common.enums["MAV_TYPE"].get(v)
    if entry is None or not entry.name.startswith("MAV_TYPE_"):
        return f"MAV_TYPE {v}"
    return entry.name.removeprefix("MAV_TYPE_").lower().replace("_", " ")


def _vehicle(log) -> str:  # noqa: ANN001
    meta = log.meta
    fw = str(meta.get("firmware", ""))
    params = meta.get("params") or {}
    parts = []
    if fw.startswith("PX4"):
        try:
            v = int(fw.split()[1])
            parts.append(f"PX4 v{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}")
        except (IndexError, ValueError):
            parts.append(fw)
    elif fw:
        parts.append(fw.split(" (")[0])
    if meta.get("vehicle_type"):
        parts.append(str(meta["vehicle_type"]).lower())
    elif "MAV_TYPE" in params:
        parts.append(_mav_type(int(params["MAV_TYPE"])))
    if meta.get("hardware"):
        parts.append(str(meta["hardware"]))
    return ", ".join(parts) or "?"


def _is_sitl(log) -> bool:  # noqa: ANN001
    meta = log.meta
    params = meta.get("params") or {}
    return ("SITL" in str(meta.get("hardware", "")) or "SIMSTATE" in log.reference
            or params.get("AHRS_EKF_TYPE") == 10.0 or any(k.startswith("SIM_") for k in params))


def _interp_cols(t_src: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, t_src, y[:, i], left=np.nan, right=np.nan) for i in range(y.shape[1])])


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def analyse(path: Path, skip_s: float) -> Row:
    from strapnav.compare import compare, compare_over_window
    from strapnav.earth import geodetic_to_ned
    from strapnav.errors import InputError
    from strapnav.io import open_log
    from strapnav.params import FilterParams
    from strapnav.pipeline import replay
    from strapnav.pipeline.profile import log_specific
    from strapnav.tuning.magcal import fit_soft_iron, wants_mag_cal

    row = Row(path.name)
    t_start = time.perf_counter()
    try:
        log = open_log(path, quiet=True)
    except InputError as exc:
        row.error = f"cannot read: {exc}"
        return row
    meta = log.meta
    params = meta.get("params") or {}
    row.fmt = {"dataflash": "DataFlash", "tlog": "tlog", "ulog": "ULog"}.get(meta.get("format", ""), meta.get("format", "?"))
    row.vehicle = _vehicle(log)
    row.imu_hz = log.imu.rate_hz
    try:
        # replay's default: the soft iron fitted to the log first (off with --no-mag-cal)
        base = FilterParams()
        if wants_mag_cal(None, log, base):
            fit = fit_soft_iron(log, base)
            base = fit.apply(base)
            row.notes.append(f"magnetometer {fit.message} (replay's default soft-iron fit)")
        sol = replay(log, base)
    except InputError as exc:  # NoUsableData included
        row.error = " ".join(str(exc).split())
        row.notes.append(f"replay: {row.error} (exit code 2)")
        return row
    t_sol = sol.t_us * 1e-6
    notes = row.notes
    # -- the window: the same rules as `replay --compare` (strapnav.compare) ------------
    cmp, win = compare_over_window(sol, log, skip_s)
    ev = win.until_s is not None
    notes.extend(win.notes)
    if cmp is None:
        row.error = "no onboard estimate to compare with"
        return row
    row.window = cmp.window
    row.sources = dict(cmp.sources)
    st = cmp.stats()
    sel = cmp.in_window()
    if all(k in cmp.diffs for k in ("vn_mps", "ve_mps", "vd_mps")):
        vnorm = np.sqrt(cmp.diffs["vn_mps"] ** 2 + cmp.diffs["ve_mps"] ** 2 + cmp.diffs["vd_mps"] ** 2)[sel]
        vnorm = vnorm[np.isfinite(vnorm)]
        if vnorm.size:
            st["vel_mps"] = (float(np.sqrt(np.mean(vnorm**2))), float(np.percentile(vnorm, 95)),
                             float(vnorm.max()), int(vnorm.size))
    row.stats = st
    row.within = cmp.within(3.0)
    if ev:
        full = compare(sol, log, skip_s=win.skip_s, until_s=None).stats()
        if "roll_deg" in full and "horiz_m" in full:
            notes.append(f"including the event: roll RMS {full['roll_deg'][0]:.1f} deg (max {full['roll_deg'][2]:.0f}), "
                         f"yaw RMS {full['yaw_deg'][0]:.1f} deg, horizontal RMS {full['horiz_m'][0]:.2f} m")
    # -- baselines: GPS against the onboard position, strapnav against the GPS -----------
    good = log.gps.good()
    g = log.gps.select(good)
    tg = g.t_us * 1e-6
    in_win = (tg >= cmp.window[0]) & (tg <= cmp.window[1])
    if in_win.sum() >= 3:
        ned_g = geodetic_to_ned(g.llh[in_win], sol.origin_llh)
        ned_s = _interp_cols(t_sol, sol.ned, tg[in_win])
        d = ned_s[:, :2] - ned_g[:, :2]
        row.sol_vs_gps_h = float(np.sqrt(np.nanmean(np.sum(d**2, axis=1))))
        pos_name = cmp.sources.get("position")
        if pos_name:
            r = log.reference[pos_name]
            ned_r = geodetic_to_ned(np.column_stack([r.lat, r.lon, r.alt_m]), sol.origin_llh)
            ned_ri = _interp_cols(r.t_us * 1e-6, ned_r, tg[in_win])
            d = ned_ri[:, :2] - ned_g[:, :2]
            row.gps_vs_ref_h = float(np.sqrt(np.nanmean(np.sum(d**2, axis=1))))
    # -- notes from the data -----------------------------------------------------------------
    if row.sol_vs_gps_h > DIVERGED_M:
        notes.append(f"strapnav departs from the GPS it fuses (horizontal RMS {row.sol_vs_gps_h:.0f} m over the "
                     "window): a strapnav failure on this log, whatever the reference")
    if row.gps_vs_ref_h > DIVERGED_M and in_win.sum() >= 3:
        others = []
        for name, r in log.reference.items():
            if name == cmp.sources.get("position") or not np.isfinite(r.lat).any():
                continue
            ok = np.isfinite(r.lat)
            alt = np.where(np.isfinite(r.alt_m), r.alt_m, sol.origin_llh[2])  # SIMSTATE has no altitude
            ned_r = geodetic_to_ned(np.column_stack([r.lat, r.lon, alt])[ok], sol.origin_llh)
            ned_ri = _interp_cols(r.t_us[ok] * 1e-6, ned_r, tg[in_win])
            d = ned_ri[:, :2] - ned_g[:, :2]
            others.append(f"{name} {np.sqrt(np.nanmean(np.sum(d**2, axis=1))):.1f} m")
        notes.append(f"the onboard position used ({cmp.sources.get('position')}) is {row.gps_vs_ref_h:.0f} m RMS "
                     "from the GPS fixes, so the position rows measure the reference as much as strapnav"
                     + (f"; other onboard outputs against GPS: {', '.join(others)}" if others else ""))
    elif row.sol_vs_gps_h > DIVERGED_M:
        notes.append(f"GPS and the onboard position agree to {row.gps_vs_ref_h:.1f} m over the same window")
    if log.imu.rate_hz < 40:
        notes.append(f"IMU at {log.imu.rate_hz:.1f} Hz (< 40 Hz, {log.imu.source}): strapdown propagation between "
                     "samples is coarse and the gates of the issue do not apply")
    vdb = float(sol.meta.get("gps_vel_down_bias") or 0.0)
    if vdb:
        notes.append(f"the receiver's down velocity reads {100 * vdb:+.1f} cm/s off its altitude and the barometer: "
                     "removed before fusion (gps.vel_down_bias_auto)")
    if log.mag is not None and len(log.mag):
        mp = log_specific(FilterParams(), log).mag
        lag = f", {1e3 * mp.delay_s:.0f} ms lag compensated" if mp.delay_s else ""
        notes.append(f"magnetometer: {log.mag.source}, body-bias prior {100 * mp.bias_sigma_frac:.0f} % of "
                     f"the field{lag}")
    t_fix = float(tg[0]) if tg.size else float("nan")
    if t_sol[0] - t_fix > 5.0:
        notes.append(f"the solution starts {t_sol[0] - t_fix:.0f} s after the first usable fix "
                     f"(t = {t_fix:.1f} s): alignment waited for motion")
    if "AHRS_EKF_USE" in params:
        v = params["AHRS_EKF_USE"]
        if v == 0.0:
            ekf = next((n for n in ("EKF1", "NKF1", "XKF1") if n in log.reference), None)
            extra = ""
            if ekf and "ATT" in log.reference:
                e, a = log.reference[ekf], log.reference["ATT"]
                ei = _interp_cols(e.t_us * 1e-6, np.degrees(np.unwrap(e.euler, axis=0)), a.t_us * 1e-6)
                dd = _wrap_deg(np.degrees(a.euler) - ei)
                dd = dd[np.isfinite(dd).all(axis=1)]
                if dd.size:
                    rms = np.sqrt(np.mean(dd**2, axis=0))
                    extra = (f"; over the log {ekf} and ATT differ by roll/pitch/yaw RMS "
                             f"{rms[0]:.1f}/{rms[1]:.1f}/{rms[2]:.1f} deg")
            notes.append("AHRS_EKF_USE = 0: the vehicle flew on DCM and the EKF ran in the background; "
                         f"position/velocity are compared with {row.sources.get('position', '?')}, attitude with "
                         f"{row.sources.get('attitude', '?')} (the DCM the autopilot used){extra}")
        else:
            notes.append(f"AHRS_EKF_USE = {v:g}")
    if "AHRS_EKF_TYPE" in params:
        k = int(params["AHRS_EKF_TYPE"])
        what = {2: "EKF2 (NKF*)", 3: "EKF3 (XKF*)", 10: "simulator truth (SITL)"}.get(k, f"type {k}")
        notes.append(f"AHRS_EKF_TYPE = {k}: the autopilot flew on {what}")
    tx, ty = float(params.get("AHRS_TRIM_X", 0.0)), float(params.get("AHRS_TRIM_Y", 0.0))
    if max(abs(tx), abs(ty)) > np.radians(0.3):
        notes.append(f"AHRS_TRIM_X/Y = {np.degrees(tx):.2f}/{np.degrees(ty):.2f} deg: the onboard attitude is of the "
                     "trimmed vehicle frame; compare() rotates strapnav's attitude into it")
    for key in ("EKF2_AID_MASK", "EKF2_GPS_CTRL", "EKF2_HGT_MODE", "EKF2_HGT_REF"):
        if key in params:
            notes.append(f"{key} = {int(params[key])}")
    if _is_sitl(log):
        truth = " (SIMSTATE truth in the log)" if "SIMSTATE" in log.reference else ""
        notes.append(f"simulator (SITL) flight{truth}")
    if tg.size >= 2:
        ned_all = geodetic_to_ned(g.llh, g.llh[0])
        disp = float(np.hypot(ned_all[:, 0], ned_all[:, 1]).max())
        climb = float(-ned_all[:, 2].min())
        hspeed = np.hypot(g.vel_ned[:, 0], g.vel_ned[:, 1]) if np.isfinite(g.vel_ned[:, :2]).any() else np.array([np.nan])
        vmax = float(np.nanmax(hspeed)) if np.isfinite(hspeed).any() else float("nan")
        alt_range = float(np.ptp(g.alt_m))
        if disp < 2.0:
            notes.append(f"vertical-only flight: horizontal GPS displacement {disp:.1f} m, climb {climb:.1f} m; "
                         "heading is not observable from GPS velocity and rests on the magnetometer")
        elif np.isfinite(vmax) and vmax < 3.0 and alt_range < 5.0:
            notes.append(f"ground-level movement, not a flight: max GPS speed {vmax:.1f} m/s, altitude range "
                         f"{alt_range:.1f} m, displacement {disp:.0f} m")
    for w in log.warnings:
        if "boot clock reset" in w:
            notes.append(w)
    by_arrival = sorted(set(meta.get("reference_timed_by_arrival") or []) & set(row.sources.values()))
    if by_arrival:
        notes.append(f"{', '.join(by_arrival)} is timed by tlog arrival (wall clock), not by the autopilot's boot "
                     "clock: a transport delay of a few 100 ms becomes a position difference at speed")
    # -- the GPS delay the log's own innovations say (`replay --gps-delay auto`) ------------
    if log.imu.rate_hz >= 20.0:
        from strapnav.tuning.fit import choose_gps_delay

        row.delay = ch = choose_gps_delay(log, base, jobs=2)
        if ch.fitted:
            q = copy.deepcopy(base)
            q.gps.delay_auto, q.gps.delay_s = False, ch.delay_s
            st2 = compare(replay(log, q), log, skip_s=win.skip_s, until_s=win.until_s).stats()
            row.delay_stats = {k: st2[k][0] for k in ("horiz_m", "yaw_deg") if k in st2}
    row.seconds = time.perf_counter() - t_start
    return row


def delay_lines(rows: list[Row]) -> list[str]:
    out = ["| log | configured [ms] | from the log [ms] (1σ) | ΔNLL of the configured | replay uses "
           "| horiz [m] | yaw [deg] |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        ch = r.delay
        if ch is None:
            continue
        prof = ch.profile
        fit = f"{1e3 * prof.best_s:.0f} ({1e3 * prof.sigma_s:.0f})" if prof.determined else "not determined"
        dn = f"{ch.delta_nll:.1f}" if np.isfinite(ch.delta_nll) else "-"
        use = f"{1e3 * ch.delay_s:.0f} ms ({'fitted' if ch.fitted else 'configured'})"
        who = "autopilot" if ch.from_autopilot else "parameters"
        out.append(f"| {r.name} | {1e3 * ch.configured_s:.0f} ({who}) | {fit} | {dn} | {use} "
                   f"| {_moved(r, 'horiz_m')} | {_moved(r, 'yaw_deg')} |")
    return out


def _moved(r: Row, key: str) -> str:
    if key not in r.stats:
        return "-"
    a = r.stats[key][0]
    return f"{a:.2f} → {r.delay_stats[key]:.2f}" if key in r.delay_stats else f"{a:.2f} (same)"


def gate_lines(rows: list[Row]) -> list[str]:
    out = ["| log | " + " | ".join(f"{k} <= {v:g}" for k, v in GATES.items()) + " | all |",
           "|---|" + "---|" * (len(GATES) + 1)]
    for row in rows:
        if row.name not in GATE_LOGS:
            continue
        cells, ok_all = [], True
        for k, thr in GATES.items():
            if k not in row.stats:
                cells.append("n/a")
                ok_all = False
                continue
            v = row.stats[k][0]
            ok = v <= thr
            ok_all &= ok
            cells.append(f"{v:.2f} {'pass' if ok else '**FAIL**'}")
        out.append(f"| {row.name} | " + " | ".join(cells) + f" | {'pass' if ok_all else '**FAIL**'} |")
    return out


def markdown(rows: list[Row], skip_s: float, logs_dir: Path) -> str:
    from strapnav import __version__

    try:
        import subprocess

        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "src"], capture_output=True,
                               text=True, timeout=10).stdout.strip()
        commit += " + uncommitted changes in src/" if dirty else ""
    except Exception:  # noqa: BLE001 - provenance only
        commit = "?"
    lines = [
        "# strapnav against the autopilot's own estimate",
        "",
        f"Generated by `python scripts/compare_table.py` on {_dt.date.today().isoformat()} "
        f"(strapnav {__version__}, commit {commit}) from the logs in `{logs_dir.name}/` "
        "(`../shared/data/logs/`, described in its MANIFEST.md). Do not edit by hand: rerun the script.",
        "",
        "Each log is replayed with the default parameters (`strapnav replay LOG --compare`: the compass's "
        "soft iron fitted to the log first where it has a magnetometer, see each log's notes). "
        "Differences are strapnav - onboard at the onboard estimate's epochs, after the first "
        f"{skip_s:g} s of the solution (shorter where the log is short) and before any violent event "
        f"found in the IMU data (|gyro| > {EVENT_GYRO:g} rad/s or |accel| > 5 g). Each cell is "
        "RMS / 95th percentile / max of the absolute difference. *horiz* is the horizontal distance, "
        "*down* the vertical difference, *vel* the norm of the 3-D velocity difference; attitude in "
        "degrees. *GPS-onb* is the horizontal RMS distance between the GPS fixes and the onboard position "
        "over the same window, and *nav-GPS* strapnav's own horizontal RMS distance from those fixes: "
        "where nav-GPS is large, strapnav is at fault; where GPS-onb is large, the references disagree. "
        "*yaw in 3σ* is the fraction of the samples whose yaw difference is within 3 of strapnav's own yaw "
        "1σ (`Comparison.within`); the onboard estimate's own error can only lower it.",
        "",
        "| log | format | vehicle | IMU Hz | window [s] | onboard (pos / vel / att) | horiz [m] | down [m] "
        "| vel [m/s] | roll [deg] | pitch [deg] | yaw [deg] | yaw in 3σ | GPS-onb [m] | nav-GPS [m] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.window is None:
            lines.append(f"| {r.name} | {r.fmt} | {r.vehicle} | {r.imu_hz:.1f} | - | {r.error} |" + " - |" * 9)
            continue
        win = f"{r.window[0]:.1f} - {r.window[1]:.1f}"
        src = " / ".join(r.sources.get(k, "-") for k in ("position", "velocity", "attitude"))
        in3 = f"{100 * r.within['yaw_deg']:.1f} %" if "yaw_deg" in r.within else "-"
        lines.append(
            f"| {r.name} | {r.fmt} | {r.vehicle} | {r.imu_hz:.1f} | {win} | {src} | {_fmt3(r.stats, 'horiz_m')} "
            f"| {_fmt3(r.stats, 'down_m')} | {_fmt3(r.stats, 'vel_mps')} | {_fmt3(r.stats, 'roll_deg')} "
            f"| {_fmt3(r.stats, 'pitch_deg')} | {_fmt3(r.stats, 'yaw_deg')} "
            f"| {in3} | {r.gps_vs_ref_h:.2f} "
            f"| {r.sol_vs_gps_h:.2f} |"
        )
    lines += [
        "",
        "## Gates of the issue",
        "",
        "Real copter logs with IMU >= 40 Hz, RMS over the window above (DKLA: before the violent event at "
        "~239.1 s). *vel* is the RMS of the 3-D velocity difference norm, the strictest reading of "
        "\"velocity <= 0.5 m/s\".",
        "",
        *gate_lines(rows),
        "",
        "## GPS delay from each log (`replay --gps-delay auto`)",
        "",
        "The delay the log's own innovations say (`strapnav.tuning.fit.choose_gps_delay`: the innovation "
        "likelihood profiled over 0-400 ms with the default parameters), against the one the default replay "
        "takes (the autopilot's configured delay when the log records it, else the parameters' 0). Replay "
        "uses the fit when the configured delay lies outside its 95 % interval (ΔNLL > 1.92); the last two "
        "columns are the default replay's RMS differences from the onboard estimate, then with the fitted "
        "delay. Logs with IMU below 20 Hz are left out.",
        "",
        *delay_lines(rows),
        "",
        "## Notes per log (from the log's own data)",
        "",
    ]
    for r in rows:
        lines.append(f"### {r.name}")
        lines += [f"- {n}" for n in r.notes] or ["- nothing unusual detected"]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=Path, default=DEFAULT_LOGS, help=f"folder of logs (default {DEFAULT_LOGS})")
    ap.add_argument("--skip", type=float, default=30.0, help="seconds left out at the start (default 30)")
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "docs" / "compare.md", help="Markdown file")
    args = ap.parse_args(argv)
    if not args.logs.is_dir():
        print(f"compare_table: {args.logs}: no such folder", file=sys.stderr)
        return 2
    files = sorted(p for p in args.logs.iterdir() if p.suffix.lower() in SUFFIXES)
    if not files:
        print(f"compare_table: {args.logs}: no .bin/.tlog/.ulg files", file=sys.stderr)
        return 2
    rows = []
    for p in files:
        print(f"  {p.name} ...", file=sys.stderr, flush=True)
        rows.append(analyse(p, args.skip))
    text = markdown(rows, args.skip, args.logs)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    print(text)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
