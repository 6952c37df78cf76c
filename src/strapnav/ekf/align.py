"""Initial alignment: origin, levelling, heading, then a small-sigma start for the EKF.

Streaming (one sample at a time, in time order) so that replay and the live link start
the filter identically.

1. The origin of the NED frame is the first good GPS fix (eq. 2.23's P_e,ref) unless
   the user gives one.
2. Roll and pitch come from accelerometer levelling over ``init.level_window_s``
   (:func:`strapnav.frames.level_from_specific_force`); when the window is static (the
   accelerometer and gyro steady, and the GPS velocity, where there is one, near zero and
   not changing: ``STILL_*``) the mean gyro over the static spell (less its last window,
   where a start of motion may hide) is taken as the initial gyro bias, with a 1-sigma
   from the spell's length (``init.gyro_bias_sigma_static``); the best-measured spell
   is kept, so a short one at a slow start of motion does not replace it.
3. Heading: from the magnetometer (tilt-compensated) when there is one and it is
   enabled. Otherwise from the EKF-GSF yaw estimator (:mod:`strapnav.ekf.gsf`), a
   bank that runs on the IMU increments and GPS velocities from the first good fix on:
   once it is ready (:func:`~strapnav.ekf.gsf.gsf_ready`) the heading is its yaw,
   with its 1-sigma; the bank's state goes on into the filter (``InitialState.gsf0``).
   With the GSF off (``gsf.use = false``), in motion (SPEC §6): roll, pitch and a relative yaw are
   integrated with the gyros through S^-1 (eq. 2.38, which does not depend on yaw),
   the specific force is rotated with them (eq. 2.35 with the relative yaw) and
   integrated between GPS velocity fixes; the rotation that best maps these integrated
   specific forces onto the GPS velocity changes is the heading. Alignment completes
   once the horizontal velocity change accumulated over the last ``ALIGN_HORIZON_S``
   exceeds ``init.align_min_dv`` and the windows agree. Whenever the vehicle is at rest
   the integration restarts from a fresh levelling, so gyro drift never accumulates
   for long.
4. A vehicle that keeps moving faster than ``COURSE_SPEED`` for ``COURSE_AFTER_S``
   without aligning (a fixed wing on a straight climb-out) starts from its GPS course.
5. If none of this happens within ``max_wait_s`` of the first fix, the filter starts
   from yaw 0 with a large yaw sigma, and says so.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from itertools import islice

import numpy as np

from ..earth import geodetic_to_ned, ned_to_geodetic
from ..frames import level_from_specific_force
from ..params import FilterParams
from .aiding.mag import MIN_PRIOR_FIELD, magnetic_heading, usable_field
from .events import Origin
from .gates import chi2_ppf
from .gsf import gsf_fuse_velocity, gsf_new, gsf_output, gsf_reset_settle, gsf_step
from .model import C_nv_b, beyond_imu_model, euler_rate, open_loop_step, wrap
from .packing import gsf_cfg
from .rest import STILL_ACCEL_STD, STILL_RATE, STILL_SPEED, imu_window_static
from .state import (
    A_LAST_BARO,
    A_LAST_BARO_OK,
    A_LAST_MAG,
    A_LAST_POS_OK,
    A_LAST_VIOLENT,
    A_POS_REJECT_SINCE,
    ATT,
    BA,
    BG,
    E_ATT,
    E_BA,
    E_BARO_BIAS,
    E_BG,
    E_GB0,
    E_GPS_BIAS,
    E_MAG_BIAS,
    E_MAG_EARTH,
    E_POS,
    E_POS0,
    E_TILT,
    E_VEL,
    E_YAW,
    GSF_MODELS,
    MAG_EARTH,
    N_AUX,
    N_ERROR,
    N_NOMINAL,
    POS,
    VEL,
)

ALIGN_HORIZON_S = 30.0
COURSE_SPEED = 6.0
COURSE_AFTER_S = 10.0
#: a levelling window counts as static only if the GPS agrees: every fix with a velocity
#: over the window (and ``STILL_MARGIN_S`` before it) slower than ``STILL_SPEED`` [m/s]
#: horizontally (:mod:`strapnav.ekf.rest`), and the velocities' least-squares slope under
#: ``STILL_ACCEL`` [m/s^2] (its noise is 0.08 m/s^2 per axis for 8 fixes of 0.1 m/s).
#: The accelerometer's norm alone misses a smooth straight acceleration: in a take-off
#: run at 2.5 m/s^2 the norm grows by 0.3 m/s^2 while the levelled pitch is 14 deg off.
STILL_ACCEL = 0.3
#: ... and the IMU steady (:mod:`strapnav.ekf.rest`): the specific force's norm within
#: ``STILL_ACCEL_STD``, and the rate averaged over each of ``STILL_BLOCKS`` stretches of
#: the window under ``STILL_RATE`` (a test on every sample fails about once a second on
#: the white noise alone at 0.002 rad/s/sqrt(Hz) and 200 Hz, which keeps cutting a
#: static spell short); with fewer samples than blocks, every sample's rate under
#: ``STILL_RATE_SAMPLE``
STILL_BLOCKS = 20
STILL_RATE_SAMPLE = 0.1
STILL_MARGIN_S = 0.5
#: at the start of motion the tilt is the static spell's levelling this many windows
#: before its last, carried to now on the gyro (Aligner._roll_back)
ROLLBACK_WINDOWS = 2


@dataclass
class InitialState:
    t_us: int
    x0: np.ndarray
    P0: np.ndarray
    aux0: np.ndarray
    origin: Origin
    yaw_source: str  # "magnetometer", "gsf", "motion", "gps-course", "none"
    static_start: bool
    #: the aligner's EKF-GSF bank (packed state), continued by the filter
    gsf0: np.ndarray | None = None


@dataclass
class _Fix:
    t_us: int
    llh: np.ndarray
    vel: np.ndarray
    vel_dim: int
    sigma_h: float
    sigma_v: float


def levelled_field(m_b: np.ndarray, roll: float, pitch: float, declination: float) -> np.ndarray:
    """NED earth field [gauss] with the strength and inclination of body field ``m_b``
    levelled at ``roll``/``pitch`` and the given declination [rad]."""
    from ..geomag import field_ned

    m_l = C_nv_b(roll, pitch, 0.0) @ np.asarray(m_b, dtype=np.float64)
    h = math.hypot(m_l[0], m_l[1])
    return np.array(field_ned(float(np.linalg.norm(m_l)), math.atan2(m_l[2], h), declination))


def mag_bias_sigma(params: FilterParams, field_n: np.ndarray) -> float:
    """Initial 1-sigma of each body-bias (hard iron) component [gauss]: ``mag.bias_sigma_frac``
    of the field's intensity (at least ``MIN_PRIOR_FIELD``, 0.25 gauss)."""
    return params.mag.bias_sigma_frac * max(float(np.linalg.norm(field_n)), MIN_PRIOR_FIELD)


def propagated_cov(L: np.ndarray, p_bb: np.ndarray, p_tt: np.ndarray) -> np.ndarray:
    """Covariance of ``L_b b + L_t e_t`` (``L = [L_b | L_t]``, columns body field x/y/z
    then roll/pitch) for independent bias ``b`` and tilt error ``e_t``."""
    l_b, l_t = L[:, :3], L[:, 3:]
    return l_b @ p_bb @ l_b.T + l_t @ p_tt @ l_t.T


class _ImuWindow:
    """The levelling window's IMU samples (stamp, raw specific force, raw rate) in
    arrays, oldest first: the rest test and the levelling read views of them, where a
    deque of per-sample arrays had to be copied into an array at every sample."""

    def __init__(self, capacity: int = 1024) -> None:
        self.t_us = np.zeros(capacity, dtype=np.int64)
        self._acc = np.zeros((capacity, 3))
        self._gyr = np.zeros((capacity, 3))
        self._i0 = self._i1 = 0

    def __len__(self) -> int:
        return self._i1 - self._i0

    def append(self, t_us: int, accel: np.ndarray, gyro: np.ndarray) -> None:
        if self._i1 == self.t_us.shape[0]:  # full to the end: compact, or grow
            n = len(self)
            cap = self.t_us.shape[0] * (2 if 2 * n > self.t_us.shape[0] else 1)
            t, a, g = self.t_us[self._i0:self._i1], self._acc[self._i0:self._i1], self._gyr[self._i0:self._i1]
            self.t_us, self._acc, self._gyr = np.zeros(cap, dtype=np.int64), np.zeros((cap, 3)), np.zeros((cap, 3))
            self.t_us[:n], self._acc[:n], self._gyr[:n] = t, a, g
            self._i0, self._i1 = 0, n
        self.t_us[self._i1] = t_us
        self._acc[self._i1] = accel
        self._gyr[self._i1] = gyro
        self._i1 += 1

    def pop_front(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Drop the oldest sample; its stamp, rate and specific force."""
        i = self._i0
        self._i0 += 1
        return int(self.t_us[i]), self._gyr[i].copy(), self._acc[i].copy()

    @property
    def first_us(self) -> int:
        return int(self.t_us[self._i0])

    @property
    def last_us(self) -> int:
        return int(self.t_us[self._i1 - 1])

    @property
    def accel(self) -> np.ndarray:
        return self._acc[self._i0:self._i1]

    @property
    def gyro(self) -> np.ndarray:
        return self._gyr[self._i0:self._i1]


class Aligner:
    """Feed samples in time order; ``result`` is set once the filter can start."""

    def __init__(self, params: FilterParams, origin_llh: np.ndarray | None = None,
                 max_wait_s: float = 60.0, year: float | Callable[[], float | None] | None = None) -> None:
        self.params = params  # its mag.declination is set here when declination_auto
        self.year = year
        self.origin = Origin(np.asarray(origin_llh, dtype=np.float64)) if origin_llh is not None else None
        self.max_wait_us = max_wait_s * 1e6
        self.result: InitialState | None = None
        self._win = _ImuWindow()
        self._fix: _Fix | None = None
        self._first_fix_us: int | None = None
        self._mag: tuple[int, np.ndarray] | None = None
        # motion alignment memory
        self._levelled = False
        self._att = np.zeros(3)  # roll, pitch, relative yaw
        self._bg = np.zeros(3)
        self._static = False
        #: gyro sum, sample count, first stamp, specific-force sum and sum of its outer
        #: products of the samples that have left the window during the current static
        #: spell (None: no spell): the gyro bias is their mean, which leaves out the last
        #: window, where a start of motion may hide
        self._still: tuple[np.ndarray, int, int, np.ndarray, np.ndarray] | None = None
        #: (mean specific force, its covariance, seconds, stamp) of the longest spell over
        #: two windows long: its magnitude against normal gravity measures the
        #: accelerometer bias along the vertical (:meth:`_rest_accel_bias`)
        self._f_spell: tuple[np.ndarray, np.ndarray, float, int] | None = None
        #: (bias, 1-sigma, stamp) of the best-measured spell over two windows long
        self._bg_spell: tuple[np.ndarray, float, int] | None = None
        self._bg_sigma = float(params.init.gyro_bias_sigma)  # 1-sigma of self._bg
        #: anchors of the current static spell: [stamp, attitude, integrated gyro since]
        #: of a levelling every window (_roll_back); the stamp of the spell's last
        #: static levelling; whether the motion after it was handled
        self._anchors: deque[list] = deque()
        self._last_static_us: int | None = None
        self._rolled = True
        self._u = np.zeros(3)  # integrated rotated specific force
        self._last_t: int | None = None
        self._vel_hist: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._pairs: deque[tuple[int, float, float, float, float]] = deque()
        self._fast_since: int | None = None
        #: (stamp, velocity) of the recent fixes with a horizontal velocity, for _window_static
        self._recent_vel: deque[tuple[int, np.ndarray]] = deque()
        #: fixes appended to _recent_vel so far, and ((fixes in the window, that count),
        #: verdict) of the rest test's GPS half
        self._n_vel = 0
        self._gps_static: tuple[tuple[int, int], bool] | None = None
        self._declination_set = False
        #: WMM (intensity [gauss], inclination [rad]) at the origin, when known
        self._wmm: tuple[float, float] | None = None
        #: NIS (2 dof) of the magnetometer sample's field against the WMM's at the alignment
        self.earth_field_nis = math.nan
        # EKF-GSF bank: runs from the first good fix on (both paths see the same samples
        # from there), on the same settings as the filter's
        self._gsf_on = bool(params.gsf.use)
        self._gsf = gsf_new(GSF_MODELS)
        self._gsf_cfg = gsf_cfg(params)
        self._gsf_min_dt = float(params.gsf.min_dt_s)

    # --------------------------------------------------------------- inputs
    def add_gps(self, t_us: int, llh: np.ndarray, vel: np.ndarray, vel_dim: int,
                sigma_h: float, sigma_v: float, sigma_vel: float = math.nan) -> None:
        """One good fix (stamp ``t_us``); ``sigma_vel``: its velocity 1-sigma per axis
        [m/s] (as the filter's GPS-velocity events), for the GSF bank."""
        if self.result is not None:
            return
        if self._gsf_on and vel_dim >= 2:
            t_valid = int(t_us) - int(round(self.params.gps.delay_s * 1e6))
            gsf_fuse_velocity(self._gsf, self._gsf_cfg, t_valid * 1e-6, float(vel[0]), float(vel[1]),
                              float(sigma_vel) ** 2)
        if self.origin is None:
            self.origin = Origin(np.array(llh, dtype=np.float64))
        if self._first_fix_us is None:
            self._first_fix_us = int(t_us)
        self._fix = _Fix(int(t_us), np.array(llh, dtype=np.float64), np.array(vel, dtype=np.float64),
                         int(vel_dim), float(sigma_h), float(sigma_v))
        if vel_dim >= 2:
            self._recent_vel.append((int(t_us), self._fix.vel.copy()))
            self._n_vel += 1
            keep = int((self.params.init.level_window_s + STILL_MARGIN_S) * 1e6)
            while self._recent_vel and self._recent_vel[0][0] < int(t_us) - keep:
                self._recent_vel.popleft()
        if self._levelled and vel_dim >= 2:
            self._motion_pair(int(t_us), self._fix.vel.copy())
        fast = vel_dim >= 2 and float(np.hypot(vel[0], vel[1])) > COURSE_SPEED
        if not fast:
            self._fast_since = None
        elif self._fast_since is None:
            self._fast_since = int(t_us)

    def add_mag(self, t_us: int, field_b: np.ndarray) -> None:
        if usable_field(field_b):
            self._mag = (int(t_us), np.array(field_b, dtype=np.float64))

    def add_imu(self, t_us: int, dt: float, gyro_mean: np.ndarray, accel_mean: np.ndarray,
                gyro: np.ndarray, accel: np.ndarray) -> InitialState | None:
        """One IMU sample (its interval increment and its raw value)."""
        if self.result is not None:
            return self.result
        t_us = int(t_us)
        gyro_mean = np.asarray(gyro_mean, dtype=np.float64)
        accel_mean = np.asarray(accel_mean, dtype=np.float64)
        # the bank steps on IMU samples after its first fix only: a live re-initialisation
        # hands the aligner the fixes it already holds before the IMU sample that ends a
        # gap, and that sample's interval (the whole gap) must not be predicted over
        ip = self.params.imu
        if self._gsf_on and beyond_imu_model(gyro_mean, accel_mean, ip.violent_gyro, ip.violent_accel):
            # beyond the IMU model (a tumble, an impact; a re-initialisation after one
            # starts in its tail), as in the filter's step: the bank's attitudes are
            # lost, and its tilt waits for the vehicle to settle
            gsf_reset_settle(self._gsf)
        elif self._gsf_on and self._first_fix_us is not None and t_us > self._first_fix_us:
            gsf_step(self._gsf, self._gsf_cfg, float(dt), gyro_mean, accel_mean, self._gsf_min_dt)
        self._win.append(t_us, accel, gyro)
        win = int(self.params.init.level_window_s * 1e6)
        if self._anchors and self._last_static_us is not None and t_us - self._last_static_us > win:
            self._anchors.clear()  # the spell is over: a later rest starts new anchors
        elif dt > 0:
            for anchor in self._anchors:  # the gyro since each anchor
                anchor[2] += dt * gyro_mean
        while len(self._win) and self._win.first_us < t_us - win:
            t_old, g_old, a_old = self._win.pop_front()
            if self._still is not None:
                s_g, n_g, t_g, s_a, s_aa = self._still
                self._still = (s_g + g_old, n_g + 1, t_g if n_g else t_old, s_a + a_old, s_aa + np.outer(a_old, a_old))
        full = self._win.last_us - self._win.first_us >= 0.8 * win
        if not self._levelled:
            if self._fix is None or not full:
                return None
            self._level(t_us, self._window_static())
            return self._try_heading(t_us)
        if full and self._window_static():
            self._level(t_us, True)  # at rest again: restart from a fresh levelling
            return self._try_heading(t_us)
        # integrate roll, pitch, relative yaw and the rotated specific force
        self._still = None
        if not self._rolled:
            self._rolled = True
            self._roll_back(win, dt, gyro_mean)
        if dt > 0:
            open_loop_step(self._att, self._u, gyro_mean, self._bg, accel_mean, float(dt))
        self._last_t = t_us
        return self._try_heading(t_us)

    # -------------------------------------------------------------- helpers
    def _window_static(self) -> bool:
        if not imu_window_static(self._win.accel, self._win.gyro, STILL_BLOCKS, STILL_RATE, STILL_RATE_SAMPLE,
                                 STILL_ACCEL_STD):
            return False
        t0 = self._win.first_us - int(STILL_MARGIN_S * 1e6)
        # the GPS half changes only with the fixes in it, the newest ones of a time-ordered
        # deque: a new fix, or the oldest passing t0 (a few times a second, not at every sample)
        first = 0
        while first < len(self._recent_vel) and self._recent_vel[first][0] < t0:
            first += 1
        key = (len(self._recent_vel) - first, self._n_vel)
        if self._gps_static is None or self._gps_static[0] != key:
            self._gps_static = (key, self._gps_window_static(first))
        return self._gps_static[1]

    def _gps_window_static(self, first: int) -> bool:
        """The GPS half of the rest test: every recent fix from index ``first`` on (those
        of the window) slower than ``STILL_SPEED`` and their least-squares acceleration
        under ``STILL_ACCEL``."""
        recent = list(islice(self._recent_vel, first, None))
        if not recent:
            return True  # no GPS velocity to say otherwise
        vel = np.array([v[:2] for _, v in recent])
        if np.hypot(vel[:, 0], vel[:, 1]).max() >= STILL_SPEED:
            return False
        if len(recent) < 3:
            return True
        # horizontal acceleration: least-squares slope of the velocities over the fixes
        t = np.array([t for t, _ in recent], dtype=np.float64) * 1e-6
        dt = t - t.mean()
        slope = dt @ (vel - vel.mean(axis=0)) / (dt @ dt)
        return bool(np.hypot(slope[0], slope[1]) < STILL_ACCEL)

    def _roll_back(self, win: int, dt: float, gyro_mean: np.ndarray) -> None:
        """At the first sample in motion after a static spell: take the tilt of the
        spell's levelling ``ROLLBACK_WINDOWS`` windows before its last, carried to now
        on the gyro. The last static windows often hold the start of the motion: a
        take-off run that starts slowly passes the rest test (the speed under
        STILL_SPEED, the GPS acceleration under STILL_ACCEL) for a second or two, and
        levelling from them puts the acceleration into the pitch (a/g: 3 deg at
        0.5 m/s^2). As the gyro bias, which is the spell's mean less its last window."""
        if self._last_static_us is None or not self._anchors:
            return
        cut = self._last_static_us - ROLLBACK_WINDOWS * win
        pick = self._anchors[0]  # the oldest, when none is old enough
        for anchor in self._anchors:
            if anchor[0] <= cut:
                pick = anchor
        # the spell was static: the rotation since the anchor is small, and its
        # integrated bias-corrected rate, mapped through S^-1 at the anchor, is the change
        span = (self._last_static_us - pick[0]) * 1e-6
        if span <= 0.0:
            return
        rate = (pick[2] - max(dt, 0.0) * gyro_mean) / span - self._bg  # less this sample's
        self._att = pick[1] + span * euler_rate(pick[1][0], pick[1][1], rate)
        self._att[2] = wrap(self._att[2])

    def _level(self, t_us: int, static: bool) -> None:
        acc, gyr = self._win.accel, self._win.gyro
        f = acc.mean(axis=0)
        rp = level_from_specific_force(f)
        self._att = np.array([rp[0], rp[1], 0.0])
        self._static = static
        ip = self.params.init
        if not static:
            self._anchors.clear()
            self._rolled = True
            self._still = None
            self._bg = np.zeros(3)
            self._bg_sigma = float(ip.gyro_bias_sigma)
        else:
            win = int(ip.level_window_s * 1e6)
            if self._last_static_us is None or t_us - self._last_static_us > win:
                self._anchors.clear()  # a new spell (a flicker of motion keeps the old)
            if not self._anchors or t_us - self._anchors[-1][0] >= win:
                self._anchors.append([int(t_us), self._att.copy(), np.zeros(3)])
            while self._anchors[0][0] < t_us - (ROLLBACK_WINDOWS + 1) * win:
                self._anchors.popleft()
            self._last_static_us = int(t_us)
            self._rolled = False
            if self._still is None:
                self._still = (np.zeros(3), 0, 0, np.zeros(3), np.zeros((3, 3)))
            s_g, n_g, t_g, s_a, s_aa = self._still
            kept = None
            if self._bg_spell is not None:  # an earlier spell's, aged by the bias walk
                bg, sd, t_m = self._bg_spell
                kept = (bg, math.sqrt(sd**2 + self.params.imu.gyro_bias_walk**2 * max(t_us - t_m, 0) * 1e-6))
            if n_g >= gyr.shape[0]:  # the spell is over two windows long: its mean so far
                spell_s = (self._win.first_us - t_g) * 1e-6
                if self._f_spell is None or spell_s >= self._f_spell[2]:
                    f_mean = s_a / n_g
                    cov_mean = (s_aa / n_g - np.outer(f_mean, f_mean)) / n_g  # of the mean
                    self._f_spell = (f_mean, cov_mean, spell_s, t_us)
                sd = self._bias_sigma(spell_s)
                if kept is None or sd <= kept[1]:
                    self._bg_spell = (s_g / n_g, sd, t_us)
                    kept = (s_g / n_g, sd)
            if kept is None:  # one window's mean, with the 1-sigma of a start in motion
                kept = (gyr.mean(axis=0), float(ip.gyro_bias_sigma))
            # a short spell (often one that a slow start of motion let through) does not
            # replace what a longer one measured
            self._bg, self._bg_sigma = kept[0], float(kept[1])
        self._levelled = True
        self._last_t = t_us
        self._u = np.zeros(3)
        self._vel_hist.clear()
        self._pairs.clear()

    def _bias_sigma(self, spell_s: float) -> float:
        """1-sigma of a gyro bias measured as the mean over ``spell_s`` seconds of rest: what
        the white noise leaves of the mean (2 mrad/s for 1 s in the simulator, enough to
        drift a yaw without a magnetometer by 7 deg a minute) and the floor
        ``init.gyro_bias_sigma_static``, at most ``init.gyro_bias_sigma``."""
        ip = self.params.init
        return min(ip.gyro_bias_sigma, math.sqrt(self.params.imu.gyro_noise**2 / max(spell_s, 1e-3)
                                                 + ip.gyro_bias_sigma_static**2))

    def _motion_pair(self, t_us: int, vel: np.ndarray) -> None:
        self._vel_hist.append((t_us, self._u.copy(), vel))
        win = int(self.params.init.align_window_s * 1e6)
        while len(self._vel_hist) >= 2 and self._vel_hist[-1][0] - self._vel_hist[0][0] >= win:
            t0, u0, v0 = self._vel_hist.popleft()
            du = (self._u - u0)[:2]
            dv = (vel - v0)[:2]
            nu, nv = float(np.hypot(*du)), float(np.hypot(*dv))
            if nv < 0.2 or nu < 0.2:
                continue
            # rotation angle taking du onto dv (about down)
            self._pairs.append((t_us, du[0] * dv[1] - du[1] * dv[0], du[0] * dv[0] + du[1] * dv[1], nu * nv, nv))
        while self._pairs and self._pairs[0][0] < t_us - ALIGN_HORIZON_S * 1e6:
            self._pairs.popleft()

    def _declination(self) -> None:
        """With ``declination_auto``, set the declination from the World Magnetic Model at
        the origin, once, when the heading is first needed (by then a live link has
        told the date)."""
        if self._declination_set or not self.params.mag.declination_auto or self.origin is None:
            return
        from ..geomag import field

        year = self.year() if callable(self.year) else self.year
        o = self.origin.llh
        intensity, inclination, decl = field(o[0], o[1], o[2], year)
        self.params.mag.declination = decl
        self._wmm = (intensity, inclination)
        self._declination_set = True

    def _earth_field(self, jac: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """Initial NED earth field [gauss] of the 3-axis magnetometer states, and whether
        it was taken from the measurement.

        The WMM's strength and inclination at the origin, with the declination in use,
        unless the magnetometer sample contradicts them: with
        ``mag.earth_from_measurement``, when the levelled sample's field
        (:func:`levelled_field`) differs from the WMM's by more than the chi-square
        gate ``mag.earth_gate`` (2 dof: strength along the horizontal, and vertical)
        allows for the bias prior, the tilt's and ``mag.earth_sigma``, the sample's
        strength and inclination are taken instead (PX4 EKF2 always sets its
        earth-field states from the measurement). The WMM then does not describe the
        field this sensor sees: scale errors, a local anomaly (ERLE copter: 0.31 gauss
        measured, 0.46 WMM). Without the WMM the sample's are taken. ``jac``:
        :meth:`_field_jacobians` of the sample (None without one)."""
        from ..geomag import field_ned

        mp = self.params.mag
        if self._mag is None or jac is None:
            if self._wmm is None:
                return np.zeros(3), False
            return np.array(field_ned(self._wmm[0], self._wmm[1], mp.declination)), False
        m_meas = levelled_field(self._mag[1], self._att[0], self._att[1], mp.declination)
        if self._wmm is None:
            return m_meas, True
        m_wmm = np.array(field_ned(self._wmm[0], self._wmm[1], mp.declination))
        if not mp.earth_from_measurement:
            return m_wmm, False
        s_b, s_t = mag_bias_sigma(self.params, m_wmm), self.params.init.tilt_sigma
        cov = propagated_cov(jac[:3], s_b**2 * np.eye(3), s_t**2 * np.eye(2)) + mp.earth_sigma**2 * np.eye(3)
        u = np.array([math.cos(mp.declination), math.sin(mp.declination), 0.0])
        basis = np.column_stack([u, [0.0, 0.0, 1.0]])  # both fields lie in this plane
        r = basis.T @ (m_meas - m_wmm)
        nis = float(r @ np.linalg.solve(basis.T @ cov @ basis, r))
        self.earth_field_nis = nis
        if nis > chi2_ppf(mp.earth_gate, 2):
            return m_meas, True
        return m_wmm, False

    def _field_jacobians(self) -> np.ndarray:
        """(4, 5) derivatives of the sample's levelled field (rows 0-2, NED) and heading
        (row 3) by the body field (columns 0-2) and roll/pitch (3-4), central
        differences of :func:`levelled_field` and :func:`magnetic_heading`."""
        assert self._mag is not None
        m_b = self._mag[1]
        roll, pitch = float(self._att[0]), float(self._att[1])
        decl = self.params.mag.declination

        def f(mb: np.ndarray, r: float, p: float) -> np.ndarray:
            x = np.zeros(N_NOMINAL)
            x[ATT] = [r, p, 0.0]
            return np.append(levelled_field(mb, r, p, decl), magnetic_heading(x, mb))

        d = 1e-7
        jac = np.zeros((4, 5))
        for k in range(5):
            e = np.zeros(5)
            e[k] = d
            diff = f(m_b + e[:3], roll + e[3], pitch + e[4]) - f(m_b - e[:3], roll - e[3], pitch - e[4])
            diff[3] = wrap(diff[3])
            jac[:, k] = diff / (2 * d)
        return jac

    def _rest_accel_bias(self, x: np.ndarray, P: np.ndarray, t_us: int) -> None:
        """The accelerometer bias along the vertical, from the longest static spell.

        At rest the specific force is gravity alone, so its magnitude over the spell
        less the WGS84 normal gravity at the fix (eq. 2.30) is, to first order, the
        bias along the measured direction ``u``: ``z = |f| - g = u . b``. A scalar
        Kalman update of the accelerometer-bias states (uncorrelated with the rest at
        this point) with ``H = u`` and a variance of: the spell's own scatter along
        ``u`` over its sample count (the variance of the mean, were the noise white),
        the bias walk since the spell, and the floor ``init.accel_bias_sigma_static``
        squared: how far the bias in flight may lie from the bias at rest (warm-up,
        vibration rectification once the motors run; the gravity anomaly, typically under
        1e-3 m/s^2, and the height change since the spell are far below it). The
        scale-factor error at 1 g is part of what it measures, and in level flight
        acts as a z bias too. Across ``u`` the levelling has already taken the bias as
        tilt, so with a diagonal prior the update moves the bias along ``u`` only and
        the start state still explains the spell's mean. Without it a filter that
        starts in motion (the EKF-GSF's in-flight alignment) knows the z
        bias only to ``init.accel_bias_sigma`` and cannot tell an x bias from the pitch
        when the climb-out tilts the body. Nothing without a spell over two windows,
        nor with ``init.accel_bias_sigma_static`` 0."""
        from ..earth import normal_gravity

        if self._f_spell is None or self._fix is None or not self.params.init.accel_bias_sigma_static > 0.0:
            return
        f, cov_mean, _, t_m = self._f_spell
        norm = float(np.linalg.norm(f))
        if not norm > 0.0:
            return
        ip, imu = self.params.init, self.params.imu
        u = f / norm
        z = norm - float(normal_gravity(self._fix.llh[0], self._fix.llh[2]))
        r = (max(float(u @ cov_mean @ u), 0.0) + imu.accel_bias_walk**2 * max(t_us - t_m, 0) * 1e-6
             + ip.accel_bias_sigma_static**2)
        ba = slice(E_BA.start, E_BA.stop)
        pb = P[ba, ba]
        ph = pb @ u
        s = float(u @ ph) + r
        k = ph / s
        x[BA] = x[BA] + k * (z - float(u @ x[BA]))
        P[ba, ba] = pb - np.outer(k, ph)

    def _mag_covariance(self, P: np.ndarray, jac: np.ndarray | None, field_measured: bool,
                        yaw_measured: bool) -> None:
        """Cross-covariances of an alignment that used the magnetometer sample.

        The earth field taken from the sample (``field_measured``) and the heading taken
        from it (``yaw_measured``) hold the sample's bias ``b`` and the aligned tilt's
        error ``e_t``: ``e_m = A b + J e_t``, ``e_yaw = G b + K e_t``, with ``A, G`` the
        derivatives by the body field and ``J, K`` by roll/pitch (central differences of
        the very functions used), while the bias state's error is ``-b``. These are
        linear maps of independent errors, so ``P`` stays positive definite: e.g.
        ``P_mm = A P_bb A^T + J P_tt J^T + earth_sigma^2 I``, ``P_mb = -A P_bb``,
        ``P_mt = J P_tt``, ``P_yb = -G P_bb``; the yaw variance stays at least its
        prior (``init.yaw_sigma_mag``). ``jac``: :meth:`_field_jacobians`."""
        if jac is None or not (field_measured or yaw_measured):
            return
        rows = ([E_MAG_EARTH.start + i for i in range(3)] if field_measured else []) + ([E_YAW] if yaw_measured else [])
        sel = ([0, 1, 2] if field_measured else []) + ([3] if yaw_measured else [])
        L = jac[sel]  # errors of the rows = L_b b + L_t e_t
        bias = [E_MAG_BIAS.start + i for i in range(3)]
        tilt = [E_TILT.start, E_TILT.start + 1]
        p_bb = P[np.ix_(bias, bias)].copy()
        p_tt = P[np.ix_(tilt, tilt)].copy()
        block = propagated_cov(L, p_bb, p_tt)
        prior = np.diag(P)[rows].copy()  # earth_sigma^2 (noise, declination), yaw prior
        for i, r in enumerate(rows):
            if r == E_YAW:
                block[i, i] = max(block[i, i], prior[i])  # the heading prior is the floor
            else:
                block[i, i] += prior[i]
        P[np.ix_(rows, rows)] = block
        P[np.ix_(rows, bias)] = -L[:, :3] @ p_bb
        P[np.ix_(bias, rows)] = P[np.ix_(rows, bias)].T
        P[np.ix_(rows, tilt)] = L[:, 3:] @ p_tt
        P[np.ix_(tilt, rows)] = P[np.ix_(rows, tilt)].T

    def _declination_prior(self, P: np.ndarray, x: np.ndarray) -> None:
        """The WMM's declination as a prior on the earth-field states' (``mag.declination_sigma``):
        a scalar Kalman update of ``P`` with ``h = d atan2(m_e, m_n) / d m_n`` and a zero
        innovation (the field was built with that declination). Only when the WMM gave
        the declination."""
        s = self.params.mag.declination_sigma
        mn, me = float(x[MAG_EARTH][0]), float(x[MAG_EARTH][1])
        hn2 = mn * mn + me * me
        if s <= 0.0 or not self._declination_set or hn2 <= 0.0:
            return
        h = np.zeros(N_ERROR)
        h[E_MAG_EARTH.start] = -me / hn2
        h[E_MAG_EARTH.start + 1] = mn / hn2
        ph = P @ h
        P -= np.outer(ph, ph) / (h @ ph + s * s)
        P[:] = 0.5 * (P + P.T)

    def _try_heading(self, t_us: int) -> InitialState | None:
        self._declination()
        ip = self.params.init
        mp = self.params.mag
        if mp.use and self._mag is not None and abs(self._mag[0] - t_us) < 1_000_000:
            x = np.zeros(N_NOMINAL)
            x[ATT] = self._att
            yaw = wrap(magnetic_heading(x, self._mag[1]) + mp.declination)
            return self._finish(t_us, yaw - self._att[2], ip.yaw_sigma_mag, "magnetometer")
        if self._gsf_on:
            gyaw, gsd, ready = gsf_output(self._gsf, self._gsf_cfg)
            if ready:
                return self._finish(t_us, gyaw - self._att[2], float(gsd), "gsf")
        if self._pairs and not self._gsf_on:
            cross = sum(p[1] for p in self._pairs)
            dot = sum(p[2] for p in self._pairs)
            norms = sum(p[3] for p in self._pairs)
            dv = sum(p[4] for p in self._pairs)
            if dv >= ip.align_min_dv and norms > 0:
                consistency = math.hypot(cross, dot) / norms
                if consistency > 0.7:
                    yaw0 = math.atan2(cross, dot)
                    sigma = max(ip.yaw_sigma_motion, math.sqrt(max(0.0, 2.0 * (1.0 - consistency))))
                    return self._finish(t_us, yaw0, sigma, "motion")
        if self._fast_since is not None and self._fix is not None and t_us - self._fast_since > COURSE_AFTER_S * 1e6:
            v = self._fix.vel
            return self._finish(t_us, math.atan2(v[1], v[0]) - self._att[2], 0.35, "gps-course")
        if self._first_fix_us is not None and t_us - self._first_fix_us > self.max_wait_us and self._fix:
            v = self._fix.vel
            if self._fix.vel_dim >= 2 and math.hypot(v[0], v[1]) > 3.0:
                return self._finish(t_us, math.atan2(v[1], v[0]) - self._att[2], 0.5, "gps-course")
            return self._finish(t_us, -self._att[2], math.pi / 2, "none")
        return None

    def _finish(self, t_us: int, yaw0: float, yaw_sigma: float, source: str) -> InitialState:
        assert self._fix is not None and self.origin is not None
        ip = self.params.init
        fix = self._fix
        x = np.zeros(N_NOMINAL)
        lag = (t_us - fix.t_us) * 1e-6
        vel = fix.vel.copy() if fix.vel_dim >= 2 else np.zeros(3)
        if fix.vel_dim < 3:
            vel[2] = 0.0
        ned = geodetic_to_ned(fix.llh, self.origin.llh) + vel * lag
        x[POS] = ned_to_geodetic(ned, self.origin.llh)
        x[VEL] = vel
        x[ATT] = [self._att[0], self._att[1], wrap(yaw0 + self._att[2])]
        x[BG] = self._bg
        jac = self._field_jacobians() if self._mag is not None else None
        x[MAG_EARTH], field_measured = self._earth_field(jac)  # the bias (MAG_BIAS) starts at 0
        P = np.zeros((N_ERROR, N_ERROR))
        sig = np.zeros(N_ERROR)
        sig[E_POS] = [fix.sigma_h, fix.sigma_h, fix.sigma_v]
        sig[E_VEL] = ip.vel_sigma
        sig[E_ATT] = [ip.tilt_sigma, ip.tilt_sigma, yaw_sigma]
        sig[E_BA] = ip.accel_bias_sigma
        sig[E_BG] = self._bg_sigma
        gp = self.params.gps
        sig[E_GPS_BIAS] = [gp.bias_sigma_h, gp.bias_sigma_h, gp.bias_sigma_v]
        sig[E_BARO_BIAS] = fix.sigma_v  # replaced at the first baro sample
        mp = self.params.mag
        sig[E_MAG_EARTH] = mp.earth_sigma
        sig[E_MAG_BIAS] = mag_bias_sigma(self.params, x[MAG_EARTH])
        np.fill_diagonal(P, sig**2)
        self._rest_accel_bias(x, P, t_us)
        self._mag_covariance(P, jac, field_measured, source == "magnetometer")
        self._declination_prior(P, x)
        # the fix = position + GPS error state: the position inherits the error state's
        # variance with a negative cross-covariance (x = fix, error state = 0)
        for i in range(3):
            gb = sig[E_GB0 + i] ** 2
            P[E_POS0 + i, E_POS0 + i] += gb
            P[E_POS0 + i, E_GB0 + i] = P[E_GB0 + i, E_POS0 + i] = -gb
        aux = np.zeros(N_AUX)
        aux[A_LAST_POS_OK] = t_us * 1e-6
        aux[A_POS_REJECT_SINCE] = -1.0
        aux[A_LAST_MAG] = -1e18
        aux[A_LAST_BARO] = -1e18
        aux[A_LAST_BARO_OK] = -1e18
        aux[A_LAST_VIOLENT] = -1e18
        self.result = InitialState(int(t_us), x, P, aux, self.origin, source, self._static,
                                   self._gsf.copy() if self._gsf_on else None)
        return self.result
