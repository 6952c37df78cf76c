"""Scoring a solution against simulator truth (errors, consistency)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..earth import geodetic_to_ned
from ..frames import wrap_pi

CHANNELS = ("north", "east", "down", "vn", "ve", "vd", "roll", "pitch", "yaw")


@dataclass
class Score:
    t_s: np.ndarray
    err: np.ndarray  # (n, 9): N, E, D [m], vN, vE, vD [m/s], roll, pitch, yaw [rad]
    sd: np.ndarray  # (n, 9)
    gps_horiz_rms: float  # raw GPS horizontal error RMS over the same window [m]

    def rms(self, cols: slice | list[int]) -> float:
        e = self.err[:, cols]
        return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if e.ndim > 1 else float(np.sqrt(np.mean(e * e)))

    @property
    def horiz_rms(self) -> float:
        return self.rms([0, 1])

    @property
    def vel_rms(self) -> float:
        """RMS of the velocity error per axis (the 3-D RMS divided by sqrt 3)."""
        return self.rms([3, 4, 5]) / np.sqrt(3.0)

    @property
    def tilt_rms_deg(self) -> tuple[float, float]:
        return float(np.degrees(self.rms([6]))), float(np.degrees(self.rms([7])))

    @property
    def yaw_rms_deg(self) -> float:
        return float(np.degrees(self.rms([8])))

    def within_3sigma(self) -> np.ndarray:
        """Fraction of samples with |error| <= 3 sigma, per channel."""
        return np.mean(np.abs(self.err) <= 3.0 * self.sd, axis=0)

    def nees(self) -> np.ndarray:
        """Per-channel normalised squared error, averaged (1 for a consistent filter)."""
        return np.mean((self.err / self.sd) ** 2, axis=0)

    def lines(self) -> list[str]:
        w = self.within_3sigma()
        return [
            f"horizontal position RMS {self.horiz_rms:.3f} m (raw GPS {self.gps_horiz_rms:.3f} m)",
            f"velocity RMS {self.vel_rms:.3f} m/s per axis",
            "roll/pitch RMS {:.3f}/{:.3f} deg, yaw RMS {:.3f} deg".format(*self.tilt_rms_deg, self.yaw_rms_deg),
            "within 3 sigma: " + ", ".join(f"{c} {100 * v:.1f}%" for c, v in zip(CHANNELS, w, strict=True)),
        ]


def score(sol, truth, skip_s: float = 0.0, t_range: tuple[float, float] | None = None) -> Score:  # noqa: ANN001
    """Errors of ``sol`` (a Solution) against ``truth`` (a SimTruth) at the solution rows.

    Rows earlier than ``skip_s`` after the filter start are left out (alignment).
    Position errors are compared in the filter's NED frame through lat/lon/h.
    """
    idx = np.searchsorted(truth.t_us, sol.t_us)
    idx = np.clip(idx, 0, truth.t_us.size - 1)
    exact = truth.t_us[idx] == sol.t_us
    t = sol.t_us * 1e-6
    sel = exact & (t >= t[0] + skip_s)
    if t_range is not None:
        sel &= (t >= t_range[0]) & (t <= t_range[1])
    ti = idx[sel]
    ned_sol = geodetic_to_ned(sol.llh[sel], sol.origin_llh)
    ned_true = geodetic_to_ned(truth.llh[ti], sol.origin_llh)
    err = np.empty((int(sel.sum()), 9))
    err[:, 0:3] = ned_sol - ned_true
    err[:, 3:6] = sol.vel_ned[sel] - truth.vel_ned[ti]
    err[:, 6:9] = wrap_pi(sol.euler[sel] - truth.euler[ti])
    sd = np.hstack([sol.sd_pos_ned[sel], sol.sd_vel[sel], sol.sd_euler[sel]])
    # raw GPS over the same window
    tg = truth.gps_t_us * 1e-6
    gsel = truth.gps_valid & (tg >= t[sel][0]) & (tg <= t[sel][-1]) if sel.any() else np.zeros(0, bool)
    ge = truth.gps_pos_err_ned[gsel]
    gps_rms = float(np.sqrt(np.mean(np.sum(ge[:, :2] ** 2, axis=1)))) if ge.size else float("nan")
    return Score(t[sel], err, sd, gps_rms)
