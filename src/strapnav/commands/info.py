"""strapnav info: what a log holds (sensors, rates, durations, fix quality, references)."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from ..io import LOG_FORMATS

HELP = "describe a log: format, vehicle, sensors and their rates, GPS fix quality, onboard estimates"


def _compass_strengths(log, lat: float, lon: float, alt_m: float) -> str | None:  # noqa: ANN001
    """One line: each compass's median field strength against the WMM's at the first
    fix (a compass far from 1x is uncalibrated, badly scaled or disturbed: see --mag)."""
    from ..ekf.aiding.mag import usable_fields
    from ..geomag import field, log_year

    mags = log.mags or ([log.mag] if log.mag is not None else [])
    if not mags:
        return None
    wmm, _, _ = field(lat, lon, alt_m, log_year(log))
    parts = []
    for i, m in enumerate(mags):
        f = m.field_b[usable_fields(m.field_b)]
        if f.shape[0]:
            b = float(np.median(np.linalg.norm(f, axis=1)))
            parts.append(f"MAG {i} {b:.3f} ({b / wmm:.2f}x)")
    if not parts:
        return None
    return f"  compass field strength (median) against the WMM's {wmm:.3f} gauss: " + ", ".join(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help=LOG_FORMATS)


def _span(t_us: np.ndarray) -> str:
    if t_us.size == 0:
        return "-"
    return f"{t_us[0] * 1e-6:9.2f} .. {t_us[-1] * 1e-6:9.2f} s"


def _gaps(t_us: np.ndarray) -> str:
    if t_us.size < 3:
        return ""
    d = np.diff(t_us) * 1e-6
    med = float(np.median(d))
    big = d > max(5 * med, 0.5)
    return f", {int(big.sum())} gaps > {max(5 * med, 0.5):.2f} s (largest {d.max():.2f} s)" if big.any() else ""


def describe(log) -> list[str]:  # noqa: ANN001 - SensorLog
    from ..ekf.aiding.gps import DOWN_BIAS_MIN, vertical_velocity_bias
    from ..params import FilterParams
    from ..pipeline.profile import LOW_RATE_HZ, apply_profile, fixed_wing, log_down_bias

    meta = log.meta
    notes: list[str] = []
    lines = [f"{Path(meta.get('path', '?')).name}: {meta.get('format', '?')}"]
    for key in ("firmware", "vehicle_type", "hardware", "autopilot"):
        if meta.get(key):
            lines.append(f"  {key.replace('_', ' ')}: {meta[key]}")
    if fixed_wing(meta):  # replay's rule: the profile of the first IMU samples
        imu = log.imu
        on = apply_profile(FilterParams(), imu.t_us, imu.gyro, imu.accel, is_fixed_wing=True).imu.side_force_active
        lines.append("  fixed wing: replay fuses zero side force (imu.side_force)" if on else
                     f"  fixed wing: no zero-side-force updates (IMU under {LOW_RATE_HZ:g} Hz)")
    if "start_timestamp_us" in meta and "last_timestamp_us" in meta:
        span = (meta["last_timestamp_us"] - meta["start_timestamp_us"]) * 1e-6
        lines.append(f"  log span: {span:.1f} s")
    if len(log.imu) > 1:
        lines.append(f"  duration (IMU): {log.imu.duration_s:.1f} s on the boot clock, {_span(log.imu.t_us)}")
    lines.append("  sensors (samples, rate, time span):")
    rows = []
    for i, s in enumerate(log.imus or [log.imu]):
        kind = "averaged" if np.isfinite(s.dt_s).any() else "instantaneous"
        mark = "*" if s is log.imu else " "
        rows.append((f"{mark}IMU {i}", s, f"{s.source} ({kind} samples)"))
    for i, s in enumerate(log.gpss or [log.gps]):
        mark = "*" if s is log.gps else " "
        rows.append((f"{mark}GPS {i}", s, s.source))
    for i, s in enumerate(log.mags or ([log.mag] if log.mag is not None else [])):
        mark = "*" if s is log.mag else " "
        rows.append((f"{mark}MAG {i}", s, s.source))
    for i, s in enumerate(log.baros or ([log.baro] if log.baro is not None else [])):
        mark = "*" if s is log.baro else " "
        rows.append((f"{mark}BARO {i}", s, s.source))
    for name, s, src in rows:
        lines.append(f"   {name:7s} {len(s):7d} {s.rate_hz:7.2f} Hz  {_span(s.t_us)}  {src}{_gaps(s.t_us)}")
    lines.append("   (* = used by default; choose others with --imu N / --gps N / --mag N)")
    if meta.get("autopilot_compass"):
        ac = meta["autopilot_compass"]
        lines.append(f"   MAG {ac['instance']} is the compass the autopilot fused ({ac['why']})")
    g = log.gps
    if len(g):
        fx = Counter(int(v) for v in g.fix_type)
        names = {0: "no GPS", 1: "no fix", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTK float", 6: "RTK fixed"}
        fixes = ", ".join(f"{names.get(k, k)}: {v}" for k, v in sorted(fx.items()))
        good = g.good()
        lines.append(f"  GPS fixes: {fixes}; usable (3D or better): {int(good.sum())}")
        if good.any():
            gg = g.select(good)
            sats = gg.nsats[gg.nsats >= 0]
            lines.append(
                f"  first usable fix: {np.degrees(gg.lat[0]):.6f}, {np.degrees(gg.lon[0]):.6f}, "
                f"{gg.alt_m[0]:.1f} m at t = {gg.t_us[0] * 1e-6:.2f} s"
                + (f"; satellites median {int(np.median(sats))}" if sats.size else "")
            )
            hacc = gg.hacc[np.isfinite(gg.hacc)]
            if hacc.size:
                lines.append(f"  reported horizontal accuracy: median {np.median(hacc):.2f} m")
            strengths = _compass_strengths(log, float(gg.lat[0]), float(gg.lon[0]), float(gg.alt_m[0]))
            if strengths:
                lines.append(strengths)
            vel = "NED velocity" if np.isfinite(gg.vel_ned).all(axis=1).any() else "ground speed and course only"
            lines.append(f"  GPS velocity: {vel}")
            held = gg.course_held
            if held.any():
                lines.append(f"  GPS course held (the previous fix's, repeated) on {int(held.sum())} of {len(gg)} "
                             f"usable fixes ({100 * held.mean():.0f} %), at up to {np.nanmax(gg.speed[held]):.2f} m/s: "
                             "the direction was not measured, so their north/east velocity gets the speed "
                             "squared as extra variance")
            vd = vertical_velocity_bias(g)
            if vd is not None:
                bias, used = vd
                lines.append(f"  GPS vertical velocity against the GPS altitude: {100 * bias:+.1f} cm/s "
                             f"(down positive, over {used:.0f} s)")
                if abs(bias) >= DOWN_BIAS_MIN:
                    removed = log_down_bias(log, FilterParams()) is not None
                    notes.append(f"the receiver's vertical velocity and altitude disagree by {bias:+.2f} m/s "
                                 f"({abs(bias) * used:.0f} m over the log): "
                                 + ("the barometer agrees, so replay removes it (gps.vel_down_bias_auto)" if removed
                                    else "not confirmed by a barometer, so replay leaves it in; "
                                    "gps.vel_down_bias or gps.vel_vertical_ratio handle it"))
        default_delay = f"{FilterParams().gps.delay_s:g}"
        d = meta.get("autopilot_gps_delay_s")
        dl = meta.get("autopilot_gps_delay_link_s")
        src = meta.get("autopilot_gps_delay_param")
        if isinstance(d, float):
            said = f"{1e3 * d:.0f} ms, the autopilot's ({src}; replay uses it)"
        elif isinstance(dl, float):
            said = (f"{1e3 * dl:.0f} ms, the autopilot's ({src}), not applied to a telemetry log (replay "
                    f"uses gps.delay_s, {default_delay}, as live does; give --gps-delay)")
        else:
            said = f"not in the log (replay uses gps.delay_s, {default_delay})"
        lines.append(f"  GPS delay: {said}; replay --gps-delay auto fits it to this log")
    if log.mag is not None and len(log.mag):
        lag = meta.get("mag_lag_s")
        said = (f"{1e3 * lag:.0f} ms behind its stamps, compensated (the ArduPilot compass record's; "
                "mag.delay_auto)" if isinstance(lag, float)
                else f"none known for this log (replay uses mag.delay_s, {FilterParams().mag.delay_s:g})")
        lines.append(f"  magnetometer lag: {said}; strapnav tune measures it")
        lines.append(f"  magnetometer soft iron: {onboard_soft_iron(meta.get('params') or {}, log.mag.instance)}; "
                     "replay fits its horizontal part to the log (--no-mag-cal: not), as strapnav tune does")
        alt_ref = meta.get("gps_alt_ref", g.alt_ref)
        lines.append(f"  altitude reference (alt_m in the output): {alt_ref}")
    if log.reference:
        lines.append("  onboard estimates (for --compare):")
        for name, r in log.reference.items():
            have = [k for k, arr in (("position", r.lat), ("velocity", r.vel_ned[:, 0]), ("attitude", r.euler[:, 0]))
                    if np.isfinite(arr).any()]
            lines.append(f"   {name:30s} {len(r):6d} samples {r.rate_hz:6.1f} Hz  {', '.join(have)}")
    for w in log.warnings:
        lines.append(f"  warning: {w}")
    if len(log.imu) > 1 and log.imu.rate_hz < 40:
        notes.append(f"IMU at {log.imu.rate_hz:.1f} Hz limits strapdown accuracy; GPS dominates the solution")
    lines.extend(f"  note: {n}" for n in notes)
    return lines


def run(args: argparse.Namespace) -> int:
    from ..io import open_log

    log = open_log(args.log, quiet=args.quiet)
    print("\n".join(describe(log)))
    return 0


def onboard_soft_iron(prm: dict, instance: int = 0) -> str:
    """What the log's parameters say about a soft-iron correction the autopilot applied
    to the logged field of compass ``instance``: ArduPilot's onboard calibration writes
    the diagonal ``COMPASS_DIA*`` and off-diagonal ``COMPASS_ODI*`` terms (instance 0:
    no digit, 1: ``2``, 2: ``3``) and applies them before the field is logged."""
    if "COMPASS_DIA_X" not in prm and "CAL_MAG0_XSCALE" in prm:
        return _px4_soft_iron(prm)
    k = "" if instance == 0 else str(instance + 1)
    try:
        dia = [float(prm[f"COMPASS_DIA{k}_{a}"]) for a in "XYZ"]
        odi = [float(prm[f"COMPASS_ODI{k}_{a}"]) for a in "XYZ"]
    except (KeyError, TypeError, ValueError):
        return "no onboard correction known for this log"
    if all(v in (0.0, 1.0) for v in dia) and not any(odi):
        return f"none applied onboard (COMPASS_DIA{k}_* 1, COMPASS_ODI{k}_* 0)"
    return (f"the autopilot's calibration is applied to the logged field (COMPASS_DIA{k} "
            f"{'/'.join(f'{v:.3f}' for v in dia)}, COMPASS_ODI{k} {'/'.join(f'{v:+.3f}' for v in odi)})")


def _px4_soft_iron(prm: dict) -> str:
    """PX4 applies each compass's CAL_MAGn_{X,Y,Z}SCALE and (since v1.12) _{X,Y,Z}ODIAG to
    the field it publishes. Older firmware names the compass in use (CAL_MAG_PRIME, a
    device id); otherwise every enabled compass with terms off identity is named."""
    with_terms = []
    prime = prm.get("CAL_MAG_PRIME")  # older PX4: the device id of the compass in use
    ids = {n: prm.get(f"CAL_MAG{n}_ID") for n in range(4)}
    only = [n for n, i in ids.items() if prime and i == prime]
    for n in only or range(4):
        try:
            scale = [float(prm[f"CAL_MAG{n}_{a}SCALE"]) for a in "XYZ"]
        except (KeyError, TypeError, ValueError):
            continue
        if not ids[n] or prm.get(f"CAL_MAG{n}_EN", 1.0) == 0.0:  # no device, or disabled
            continue
        odiag = [float(prm.get(f"CAL_MAG{n}_{a}ODIAG", 0.0) or 0.0) for a in "XYZ"]
        if any(abs(v - 1.0) > 1e-6 for v in scale) or any(abs(v) > 1e-6 for v in odiag):
            with_terms.append(f"CAL_MAG{n} scale {'/'.join(f'{v:.3f}' for v in scale)}"
                              + (f", off-diagonal {'/'.join(f'{v:+.3f}' for v in odiag)}" if any(odiag) else ""))
    if not with_terms:
        return "none applied onboard (every CAL_MAGn scale 1, off-diagonal 0)"
    which = ("the primary compass, CAL_MAG_PRIME" if only else
             "which compass the field is from is not in the parameters")
    return "PX4's calibration is applied to the logged field (" + "; ".join(with_terms) + f"; {which})"
