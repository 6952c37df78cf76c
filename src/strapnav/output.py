"""Solution files: the CSV contract of SPEC §3 and the run summary."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import TextIO

import numpy as np

from .earth import geodetic_to_ned
from .ekf.state import (
    ATT,
    BA,
    BG,
    E_ATT,
    E_POS,
    E_VEL,
    FLAG_GPS_COAST,
    FLAG_GPS_INFLATED,
    FLAG_MAG_USED,
    FLAG_VIOLENT,
    FLAG_YAW_RESET,
    I_H,
    I_LAT,
    I_LON,
    POS,
    VEL,
)
from .errors import InputError

#: SPEC §3 columns, in this order, then strapnav's extra columns.
CSV_COLUMNS = (
    "time_s", "lat_deg", "lon_deg", "alt_m", "north_m", "east_m", "down_m",
    "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg",
    "north_sd_m", "east_sd_m", "down_sd_m", "vn_sd_mps", "ve_sd_mps", "vd_sd_mps",
    "roll_sd_deg", "pitch_sd_deg", "yaw_sd_deg",
)
EXTRA_COLUMNS = (
    "accel_bias_x_mps2", "accel_bias_y_mps2", "accel_bias_z_mps2",
    "gyro_bias_x_dps", "gyro_bias_y_dps", "gyro_bias_z_dps", "flags",
    "gsf_yaw_deg", "gsf_yaw_sd_deg",
)
_FMT = (
    ["%.6f", "%.9f", "%.9f", "%.4f", "%.4f", "%.4f", "%.4f", "%.4f", "%.4f", "%.4f",
     "%.4f", "%.4f", "%.4f"]
    + ["%.4f"] * 9
    + ["%.5f"] * 3 + ["%.5f"] * 3 + ["%d"] + ["%.4f"] * 2
)


def csv_table(t_us: np.ndarray, x: np.ndarray, sd: np.ndarray, flags: np.ndarray,
              origin_llh: np.ndarray, gsf: np.ndarray | None = None) -> np.ndarray:
    """Rows of the output CSV as a float array (n, 31); ``gsf`` (n, 2): the EKF-GSF yaw
    and 1-sigma [rad] (None: NaN, as before the bank's first fix)."""
    n = t_us.shape[0]
    ned = geodetic_to_ned(x[:, POS], origin_llh) if n else np.zeros((0, 3))
    out = np.empty((n, len(CSV_COLUMNS) + len(EXTRA_COLUMNS)))
    out[:, 0] = t_us * 1e-6
    out[:, 1] = np.degrees(x[:, I_LAT])
    out[:, 2] = np.degrees(x[:, I_LON])
    out[:, 3] = x[:, I_H]
    out[:, 4:7] = ned
    out[:, 7:10] = x[:, VEL]
    out[:, 10:13] = np.degrees(x[:, ATT])
    out[:, 13:16] = sd[:, E_POS]
    out[:, 16:19] = sd[:, E_VEL]
    out[:, 19:22] = np.degrees(sd[:, E_ATT])
    out[:, 22:25] = x[:, BA]
    out[:, 25:28] = np.degrees(x[:, BG])
    out[:, 28] = flags
    out[:, 29:31] = np.degrees(gsf) if gsf is not None else np.nan
    return out


def write_csv_rows(fh: TextIO, table: np.ndarray) -> None:
    """Rows of :func:`csv_table`; a value not available yet (the EKF-GSF columns before
    its first GPS velocity) is an empty field, never ``nan``."""
    buf = io.StringIO()
    np.savetxt(buf, table, fmt=_FMT, delimiter=",")
    fh.write(buf.getvalue().replace(",nan,nan\n", ",,\n"))


def csv_header() -> str:
    return ",".join(CSV_COLUMNS + EXTRA_COLUMNS) + "\n"


def write_solution_csv(path: str | Path, t_us: np.ndarray, x: np.ndarray, sd: np.ndarray,
                       flags: np.ndarray, origin_llh: np.ndarray, gsf: np.ndarray | None = None) -> None:
    p = Path(path)
    try:
        with p.open("w", newline="") as fh:
            fh.write(csv_header())
            write_csv_rows(fh, csv_table(t_us, x, sd, flags, origin_llh, gsf))
    except OSError as exc:
        raise InputError(f"{p}: cannot write output CSV ({exc.strerror})") from None


def read_solution_csv(path: str | Path) -> dict[str, np.ndarray]:
    """The CSV back as columns (used by tests and comparisons)."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: np.asarray(data[name]) for name in data.dtype.names}


class StreamingCsv:
    """Incremental CSV writer for the live link: header once, rows flushed as written."""

    def __init__(self, path: str | Path, origin_llh: np.ndarray | None = None) -> None:
        self.path = Path(path)
        try:
            self.fh = self.path.open("w", newline="")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write output CSV ({exc.strerror})") from None
        self.fh.write(csv_header())
        self.fh.flush()
        self.origin_llh = origin_llh
        self.rows = 0

    def write(self, t_us: np.ndarray, x: np.ndarray, sd: np.ndarray, flags: np.ndarray,
              gsf: np.ndarray | None = None) -> None:
        assert self.origin_llh is not None
        write_csv_rows(self.fh, csv_table(t_us, x, sd, flags, self.origin_llh, gsf))
        self.fh.flush()
        self.rows += int(t_us.shape[0])

    def close(self) -> None:
        self.fh.close()


def final_sigma_line(sd_pos: np.ndarray, sd_vel: np.ndarray, sd_euler: np.ndarray) -> str:
    """The summary's last-row 1-sigma line."""
    return ("final 1-sigma: position N/E/D {:.2f}/{:.2f}/{:.2f} m, velocity {:.2f}/{:.2f}/{:.2f} m/s, "
            "roll/pitch/yaw {:.2f}/{:.2f}/{:.2f} deg".format(*sd_pos, *sd_vel, *np.degrees(sd_euler)))


def summary_lines(sol, log=None) -> list[str]:  # noqa: ANN001 - Solution / SensorLog
    """Human summary of a run: duration, updates accepted/rejected, final sigma."""
    lines = []
    if len(sol) == 0:
        return ["no output rows"]
    smoothed = " (RTS-smoothed)" if sol.meta.get("smoothed") else ""
    segs = sol.meta.get("segments") or []
    if len(segs) > 1:
        spans = ", ".join(f"{sg['segment']}: {sol.t_us[sg['rows'][0]] * 1e-6:.2f}-"
                          f"{sol.t_us[sg['rows'][1] - 1] * 1e-6:.2f} s" for sg in segs)
        lines.append(f"solution{smoothed}: {len(sol)} rows in {len(segs)} boot segments, each with its own "
                     f"alignment (boot clock {spans}); heading of the first from {sol.init.yaw_source}")
    else:
        dur = (sol.t_us[-1] - sol.t_us[0]) * 1e-6
        lines.append(
            f"solution{smoothed}: {len(sol)} rows over {dur:.1f} s from t={sol.t_us[0] * 1e-6:.2f} s "
            f"(heading initialised from {sol.init.yaw_source}"
            f"{', static start' if sol.init.static_start else ''})"
        )
    for err in sol.meta.get("segment_errors") or []:
        lines.append(f"  not filtered: {err}")
    for name, s in sol.innovations.summary().items():
        lines.append(
            f"  {name:8s}: {s['accepted']:6d} accepted, {s['rejected']:5d} rejected, "
            f"mean NIS {s['mean_nis']:.2f} (dof {s['dof']:.0f})"
        )
    lines.append(final_sigma_line(sol.sd_pos_ned[-1], sol.sd_vel[-1], sol.sd_euler[-1]))
    n_violent = int(np.count_nonzero(sol.flags & FLAG_VIOLENT))
    n_infl = int(np.count_nonzero(sol.flags & FLAG_GPS_INFLATED))
    if n_violent or n_infl:
        lines.append(f"  violent motion beyond the IMU model at {n_violent} rows, GPS rejected long enough to "
                     f"widen sigma at {n_infl} rows (flags 16 / 32)")
    n_yaw = int(np.count_nonzero(sol.flags & FLAG_YAW_RESET))
    if n_yaw:
        # after a reset the magnetometer is off until it reads right again (ekf.step.mag_probation)
        last = int(np.flatnonzero(sol.flags & FLAG_YAW_RESET)[-1])
        back = np.flatnonzero(sol.flags[last + 1:] & FLAG_MAG_USED)
        after = (f"magnetometer fused again from t={sol.t_us[last + 1 + back[0]] * 1e-6:.1f} s"
                 if back.size else "magnetometer not fused after it")
        lines.append(f"  yaw reset from the EKF-GSF {n_yaw} time(s) (flag yaw_reset; last at t="
                     f"{sol.t_us[last] * 1e-6:.1f} s, {after})")
    vdb = float(sol.meta.get("gps_vel_down_bias") or 0.0)
    if vdb:
        lines.append(f"  GPS down velocity: a bias of {100 * vdb:+.1f} cm/s removed before fusion "
                     "(gps.vel_down_bias; measured from this log when its GPS altitude and barometer agree)")
    coast = float(np.mean((sol.flags & FLAG_GPS_COAST) != 0))
    if coast > 0:
        lines.append(f"  coasting without GPS position for {100 * coast:.1f} % of rows")
    if log is not None and len(log.imu) > 1:
        rate = log.imu.rate_hz
        if rate < 40.0:
            lines.append(
                f"  note: IMU rate is only {rate:.1f} Hz; propagation between samples is coarse and "
                "limits the accuracy (process noise raised for the sample interval)"
            )
    ned = sol.rows(slice(-1, None)).ned[0]
    if all(math.isfinite(v) for v in ned):
        lines.append(f"  final position N/E/D {ned[0]:.1f}/{ned[1]:.1f}/{ned[2]:.1f} m from the origin")
    return lines
