"""The navigation solution: output rows with named accessors.

Consumers (CSV, plots, comparison, tuning, the live session) read states through these
accessors, never through literal positions in ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..ekf.align import InitialState
from ..ekf.innovation import InnovationLog
from ..ekf.state import (
    ATT,
    BA,
    BARO_BIAS,
    BG,
    E_ATT,
    E_BA,
    E_BG,
    E_POS,
    E_VEL,
    GPS_BIAS,
    I_H,
    I_LAT,
    I_LON,
    I_PITCH,
    I_ROLL,
    I_YAW,
    POS,
    VEL,
)
from ..sensors import SensorLog


class _StateAccess:
    """Named views of ``x`` (nominal state) and ``sd`` (error-state 1-sigma), for one
    row (1-D) or many (2-D, rows first)."""

    x: np.ndarray
    sd: np.ndarray

    @property
    def llh(self) -> np.ndarray:
        """Latitude [rad], longitude [rad], height [m]."""
        return self.x[..., POS]

    @property
    def lat(self) -> np.ndarray:
        return self.x[..., I_LAT]

    @property
    def lon(self) -> np.ndarray:
        return self.x[..., I_LON]

    @property
    def height(self) -> np.ndarray:
        return self.x[..., I_H]

    @property
    def vel_ned(self) -> np.ndarray:
        return self.x[..., VEL]

    @property
    def euler(self) -> np.ndarray:
        """Roll, pitch, yaw [rad]."""
        return self.x[..., ATT]

    @property
    def roll(self) -> np.ndarray:
        return self.x[..., I_ROLL]

    @property
    def pitch(self) -> np.ndarray:
        return self.x[..., I_PITCH]

    @property
    def yaw(self) -> np.ndarray:
        return self.x[..., I_YAW]

    @property
    def accel_bias(self) -> np.ndarray:
        return self.x[..., BA]

    @property
    def gyro_bias(self) -> np.ndarray:
        return self.x[..., BG]

    @property
    def gps_error(self) -> np.ndarray:
        """The Gauss-Markov GPS position error estimate, origin NED [m]."""
        return self.x[..., GPS_BIAS]

    @property
    def baro_offset(self) -> np.ndarray:
        return self.x[..., BARO_BIAS]

    @property
    def sd_pos_ned(self) -> np.ndarray:
        """1-sigma position north/east/down [m]."""
        return self.sd[..., E_POS]

    @property
    def sd_vel(self) -> np.ndarray:
        return self.sd[..., E_VEL]

    @property
    def sd_euler(self) -> np.ndarray:
        return self.sd[..., E_ATT]

    @property
    def sd_accel_bias(self) -> np.ndarray:
        return self.sd[..., E_BA]

    @property
    def sd_gyro_bias(self) -> np.ndarray:
        return self.sd[..., E_BG]


@dataclass
class OutputRow(_StateAccess):
    """One output epoch of a streaming filter (``gsf``: the EKF-GSF yaw and 1-sigma
    [rad], NaN before the bank's first fix)."""

    t_us: int
    x: np.ndarray
    sd: np.ndarray
    flags: int
    gsf: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))

    @property
    def gsf_yaw(self) -> float:
        """EKF-GSF yaw [rad] (NaN before the bank's first fix)."""
        return float(self.gsf[0])

    @property
    def gsf_yaw_sd(self) -> float:
        """EKF-GSF yaw 1-sigma [rad] (NaN before the bank's first fix)."""
        return float(self.gsf[1])


@dataclass
class Solution(_StateAccess):
    """The filter's output rows plus everything needed to interpret them.

    ``x`` (n, N_NOMINAL) nominal states, ``sd`` (n, N_ERROR) 1-sigma of the error state
    (NED metres for position; layout :mod:`strapnav.ekf.state`), ``flags`` bit flags
    (``FLAG_*`` there), ``t_us`` the log's boot clock. Use the named accessors
    (``llh``, ``ned``, ``vel_ned``, ``euler``, ``sd_pos_ned`` ...).
    """

    t_us: np.ndarray  # (n,) int64 boot clock
    x: np.ndarray
    sd: np.ndarray
    flags: np.ndarray  # (n,) int64
    origin_llh: np.ndarray  # (3,)
    innovations: InnovationLog
    init: InitialState
    meta: dict = field(default_factory=dict)
    #: (n, 2) EKF-GSF yaw and its 1-sigma [rad] per row (NaN before its first fix);
    #: None: not recorded (all NaN)
    gsf: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.gsf is None:
            self.gsf = np.full((len(self), 2), np.nan)

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    @property
    def gsf_yaw(self) -> np.ndarray:
        """EKF-GSF yaw per row [rad] (NaN before the bank's first fix)."""
        assert self.gsf is not None
        return self.gsf[:, 0]

    @property
    def gsf_yaw_sd(self) -> np.ndarray:
        """EKF-GSF yaw 1-sigma per row [rad] (NaN before the bank's first fix)."""
        assert self.gsf is not None
        return self.gsf[:, 1]

    @property
    def yaw_resets(self) -> int:
        """Emergency yaw resets from the EKF-GSF (rows flagged ``yaw_reset``)."""
        from ..ekf.state import FLAG_YAW_RESET

        return int(np.count_nonzero(self.flags & FLAG_YAW_RESET))

    @property
    def time_s(self) -> np.ndarray:
        return self.t_us * 1e-6

    @property
    def ned(self) -> np.ndarray:
        """Position in the takeoff-origin NED frame [m] (eqs. 2.22-2.24)."""
        from ..earth import geodetic_to_ned

        return geodetic_to_ned(self.llh, self.origin_llh)

    def to_pandas(self, utc: bool = True):  # noqa: ANN201 - pandas.DataFrame (strapnav.api)
        """The CSV contract's columns by name, indexed by ``time_s`` (needs pandas)."""
        from ..api import solution_frame

        return solution_frame(self, utc=utc)

    def comparison(self, log: SensorLog | None = None):  # noqa: ANN201 - strapnav - onboard
        """strapnav - onboard estimate as a DataFrame (needs pandas)."""
        from ..api import comparison_frame

        return comparison_frame(self, log)

    def main_segment(self) -> Solution:
        """The rows of the log's main boot segment (the one its onboard estimate and
        ``info`` refer to); the whole solution when the log has one boot."""
        for sg in self.meta.get("segments", []):
            if sg["main"]:
                a, b = sg["rows"]
                return self.rows(slice(a, b))
        return self

    def rows(self, sel: slice | np.ndarray) -> Solution:
        """The rows ``sel`` as a solution of their own (same origin and innovations)."""
        assert self.gsf is not None
        return Solution(self.t_us[sel], self.x[sel], self.sd[sel], self.flags[sel], self.origin_llh,
                        self.innovations, self.init, dict(self.meta), self.gsf[sel])
