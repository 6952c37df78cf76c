"""Scenario trajectories: smooth kinematics in the origin's local NED frame plus an
attitude law.

Time ``tau`` is seconds from the start of the simulation. Every trajectory is static
(exactly zero velocity and acceleration) until its ``static_s``; all motion is built
from :class:`~strapnav.sim.profiles.StepProfile` smooth steps (C4 velocity), so
position, velocity and acceleration are exact closed forms (the fixed-wing horizontal
position is a Gauss-Legendre quadrature of a velocity that is analytic between
breakpoints, exact to rounding).

Attitude laws (Euler angles Z-Y-X relative to the vehicle-carried NED frame, eq. 2.35)
receive the true specific force in vehicle-carried NED, ``f_nv``:

* multirotor: body z along the thrust direction ``-f_nv/|f_nv|`` with the scripted
  yaw ``psi``; in the once-yawed frame ``z1 = R_int1/nv(psi) (-f/|f|)`` (eq. 2.17) and
  the third column of eq. 2.35 gives ``pitch = atan2(z1_x, z1_z)``,
  ``roll = atan2(-z1_y, hypot(z1_x, z1_z))``. On the ground a small fixed tilt
  (the vehicle standing on uneven ground) is added and fades out during takeoff.
* fixed wing: coordinated flight. Yaw = the scripted heading ``psi`` (zero sideslip,
  no wind; corrected by the ~1e-4 rad azimuth difference between the origin's local
  NED axes and the vehicle-carried ones), pitch = flight-path angle
  ``atan2(-v_D, |v_H|)`` + angle of attack, roll such that the body y specific force is
  zero: with ``f2 = R_int2/int1(theta) R_int1/nv(psi) f_nv`` (eqs. 2.17-2.18),
  ``roll = atan2(f2_y, -f2_z)`` (eq. 2.19 row 2 set to zero).
  With a wind ``w`` the heading becomes the azimuth of the air velocity ``v - w``
  (still zero sideslip, now relative to the air: heading = course + crab angle) and
  the flight-path angle is taken relative to the air; on the runway the heading is
  the runway's, and the crab fades in at lift-off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .. import frames
from .profiles import S_PEAK_RATE, StepProfile, smoothstep

F64 = NDArray[np.float64]
G0 = 9.80665
_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)


def _stack(*cols: F64) -> F64:
    return np.stack(cols, axis=-1)


@dataclass
class Trajectory:
    """Base: ``kinematics(tau)`` -> local-NED position, velocity, acceleration (n, 3)."""

    vehicle: str
    duration_s: float
    static_s: float
    description: str = ""
    ground_roll: float = 0.0
    ground_pitch: float = 0.0
    tilt_fade_t: float = 0.0
    tilt_fade_T: float = 2.0
    notes: dict[str, float] = field(default_factory=dict)

    def kinematics(self, tau: F64) -> tuple[F64, F64, F64]:  # pragma: no cover - abstract
        raise NotImplementedError

    def attitude(self, tau: F64, f_nv: F64, v_loc: F64, c_nv_loc: F64) -> F64:  # pragma: no cover
        raise NotImplementedError

    def _ground_tilt(self, tau: F64) -> tuple[F64, F64]:
        w = 1.0 - smoothstep((tau - self.tilt_fade_t) / self.tilt_fade_T)
        return w * self.ground_roll, w * self.ground_pitch


@dataclass
class MultirotorTrajectory(Trajectory):
    vn: StepProfile = field(default_factory=StepProfile)
    ve: StepProfile = field(default_factory=StepProfile)
    vd: StepProfile = field(default_factory=StepProfile)
    yaw: StepProfile = field(default_factory=StepProfile)

    def kinematics(self, tau: F64) -> tuple[F64, F64, F64]:
        prof = (self.vn, self.ve, self.vd)
        p = _stack(*(q.integral(tau) for q in prof))
        v = _stack(*(q(tau) for q in prof))
        a = _stack(*(q(tau, 1) for q in prof))
        return p, v, a

    def attitude(self, tau: F64, f_nv: F64, v_loc: F64, c_nv_loc: F64) -> F64:
        psi = self.yaw(tau)
        z = -f_nv / np.linalg.norm(f_nv, axis=-1, keepdims=True)
        z1 = np.einsum("...ij,...j->...i", frames.C_int1_nv(psi), z)
        pitch = np.arctan2(z1[..., 0], z1[..., 2])
        roll = np.arctan2(-z1[..., 1], np.hypot(z1[..., 0], z1[..., 2]))
        gr, gp = self._ground_tilt(tau)
        return _stack(roll + gr, pitch + gp, psi)


@dataclass
class FixedWingTrajectory(Trajectory):
    speed: StepProfile = field(default_factory=StepProfile)  # horizontal ground speed
    turn_rate: StepProfile = field(default_factory=StepProfile)  # heading rate [rad/s]
    heading0: float = 0.0
    vd: StepProfile = field(default_factory=StepProfile)
    alpha: StepProfile = field(default_factory=StepProfile)  # angle of attack [rad]
    #: air-mass velocity (north, east) in the local NED frame [m/s]
    wind_ne: tuple[float, float] = (0.0, 0.0)
    #: the crab angle fades in over [airborne_t, airborne_t + airborne_T] (lift-off)
    airborne_t: float = 19.0
    airborne_T: float = 2.0
    _knots: F64 = field(default_factory=lambda: np.zeros(0))
    _cum: F64 = field(default_factory=lambda: np.zeros((0, 2)))

    def heading(self, tau: F64) -> F64:
        return self.heading0 + self.turn_rate.integral(tau)

    def _vh(self, tau: F64) -> F64:
        psi = self.heading(tau)
        s = self.speed(tau)
        return _stack(s * np.cos(psi), s * np.sin(psi))

    def prepare(self) -> None:
        """Cumulative north/east position at knots (breakpoints + 0.25 s grid)."""
        grid = np.arange(0.0, self.duration_s + 2.0, 0.25)
        bps = [b for b in self.speed.breakpoints + self.turn_rate.breakpoints if b >= 0.0]
        knots = np.unique(np.concatenate([grid, np.asarray(bps, dtype=np.float64)]))
        a, b = knots[:-1], knots[1:]
        half = 0.5 * (b - a)
        s = a[:, None] + half[:, None] * (_GL_X[None, :] + 1.0)
        vh = self._vh(s)  # (k, 10, 2)
        seg = np.einsum("kj,kjc->kc", half[:, None] * _GL_W[None, :], vh)
        self._knots = knots
        self._cum = np.concatenate([np.zeros((1, 2)), np.cumsum(seg, axis=0)])

    def _pos_ne(self, tau: F64) -> F64:
        if self._knots.size == 0:
            self.prepare()
        k = np.clip(np.searchsorted(self._knots, tau, side="right") - 1, 0, self._knots.size - 1)
        a = self._knots[k]
        half = 0.5 * (tau - a)
        s = a[..., None] + half[..., None] * (_GL_X + 1.0)
        vh = self._vh(s)
        return self._cum[k] + np.einsum("...j,...jc->...c", half[..., None] * _GL_W, vh)

    def kinematics(self, tau: F64) -> tuple[F64, F64, F64]:
        psi = self.heading(tau)
        r = self.turn_rate(tau)
        s, sd = self.speed(tau), self.speed(tau, 1)
        c, sn = np.cos(psi), np.sin(psi)
        ne = self._pos_ne(tau)
        p = _stack(ne[..., 0], ne[..., 1], self.vd.integral(tau))
        v = _stack(s * c, s * sn, self.vd(tau))
        a = _stack(sd * c - s * sn * r, sd * sn + s * c * r, self.vd(tau, 1))
        return p, v, a

    def attitude(self, tau: F64, f_nv: F64, v_loc: F64, c_nv_loc: F64) -> F64:
        psi_loc = self.heading(tau)
        u = _stack(np.cos(psi_loc), np.sin(psi_loc), np.zeros_like(psi_loc))
        u_nv = np.einsum("...ij,...j->...i", c_nv_loc, u)
        dpsi = frames.wrap_pi(np.arctan2(u_nv[..., 1], u_nv[..., 0]) - psi_loc)
        psi = psi_loc + dpsi
        if self.wind_ne[0] != 0.0 or self.wind_ne[1] != 0.0:
            # zero sideslip relative to the air: heading = azimuth of v - w once airborne
            an = v_loc[..., 0] - self.wind_ne[0]
            ae = v_loc[..., 1] - self.wind_ne[1]
            crab = frames.wrap_pi(np.arctan2(ae, an) - psi_loc)
            w = smoothstep((tau - self.airborne_t) / self.airborne_T)
            psi = psi + w * crab
            gamma = np.arctan2(-v_loc[..., 2], np.hypot(an, ae))
        else:
            gamma = np.arctan2(-v_loc[..., 2], np.hypot(v_loc[..., 0], v_loc[..., 1]))
        gr, gp = self._ground_tilt(tau)
        theta = gamma + self.alpha(tau) + gp
        f2 = np.einsum(
            "...ij,...jk,...k->...i", frames.C_int2_int1(theta), frames.C_int1_nv(psi), f_nv
        )
        roll = np.arctan2(f2[..., 1], -f2[..., 2]) + gr
        return _stack(roll, theta, psi)


# --------------------------------------------------------------------------------------
# Scenario builders
# --------------------------------------------------------------------------------------
def _deg(x: float) -> float:
    return float(np.radians(x))


class _Horizontal:
    """Velocity-target helper: ``go(t, T, speed, heading_deg)`` steps vn/ve to a new
    horizontal velocity (straight-line blend of the velocity vector)."""

    def __init__(self, vn: StepProfile, ve: StepProfile) -> None:
        self.vn, self.ve = vn, ve
        self.cur = np.zeros(2)
        self.max_accel = 0.0

    def go(self, t: float, T: float, speed: float, heading_deg: float = 0.0) -> None:
        h = _deg(heading_deg)
        new = np.array([speed * np.cos(h), speed * np.sin(h)])
        d = new - self.cur
        if np.linalg.norm(d) > 0:
            self.vn.add(t, T, float(d[0]))
            self.ve.add(t, T, float(d[1]))
        self.max_accel = max(self.max_accel, float(np.linalg.norm(d)) * S_PEAK_RATE / T)
        self.cur = new


MULTIROTOR_BLOCK_S = 120.0


def multirotor(duration_s: float = 180.0) -> MultirotorTrajectory:
    """Quadrotor: 16 s static on the ground, a 16 m climb, then repeated 120 s blocks of
    manoeuvres at 3-8 m/s (legs with 90-deg turns, speed changes, a figure eight at
    6 m/s with 19 m loop radius, climbs and descents of 6-10 m, yaw steps of 45-90 deg
    and a 360-deg pirouette in hover), and a landing followed by >= 5 s static when it
    fits in ``duration_s`` (otherwise the flight is cut at ``duration_s``). Horizontal
    accelerations peak at 1.8-3.0 m/s^2."""
    tr = MultirotorTrajectory(
        vehicle="multirotor",
        duration_s=duration_s,
        static_s=16.0,
        ground_roll=_deg(1.2),
        ground_pitch=_deg(-0.8),
        tilt_fade_t=16.0,
        tilt_fade_T=2.0,
        yaw=StepProfile(x0=_deg(35.0)),
    )
    hz = _Horizontal(tr.vn, tr.ve)
    tr.vd.add(16.0, 3.0, -2.0).add(24.0, 3.0, 2.0)  # climb 2 m/s for 8 s: 16 m
    t = 28.0

    def height(at: float) -> float:
        return float(-tr.vd.integral(np.array([at]))[0])

    def block(b: float) -> None:
        hz.go(b + 0.0, 5.0, 5.0, 30.0)
        hz.go(b + 12.0, 6.0, 5.0, 120.0)
        hz.go(b + 24.0, 4.0, 8.0, 120.0)
        hz.go(b + 34.0, 7.0, 3.0, 210.0)
        hz.go(b + 46.0, 4.0, 0.0)
        tr.vd.add(b + 38.0, 2.0, -1.0).add(b + 44.0, 2.0, 1.0)  # climb 6 m
        tr.yaw.add(b + 12.0, 6.0, _deg(90.0)).add(b + 34.0, 6.0, _deg(90.0))
        tr.yaw.add(b + 46.0, 4.0, _deg(-45.0))
        hz.go(b + 52.0, 5.5, 6.0, 0.0)  # figure eight: 8 x 45 deg one way, 8 the other
        for k in range(16):
            hd = 45.0 * (k + 1) if k < 8 else 360.0 - 45.0 * (k - 7)
            hz.go(b + 60.0 + 2.5 * k, 5.0, 6.0, hd)
        tr.vd.add(b + 70.0, 3.0, 1.0).add(b + 80.0, 3.0, -1.0)  # descend 10 m
        tr.vd.add(b + 88.0, 3.0, -1.0).add(b + 98.0, 3.0, 1.0)  # climb 10 m
        hz.go(b + 103.0, 5.0, 0.0)
        tr.yaw.add(b + 110.0, 8.0, _deg(360.0))  # pirouette in hover

    descent = 1.5
    nblocks = 0
    while True:
        h_after = height(t) + 6.0  # each block ends 6 m higher than it starts
        if t + MULTIROTOR_BLOCK_S + h_after / descent + 2.0 + 5.0 <= duration_s or nblocks == 0:
            block(t)
            nblocks += 1
            t += MULTIROTOR_BLOCK_S
        else:
            break
        if t >= duration_s:
            break
    landed = False
    h = height(t)
    if t + h / descent + 2.0 + 5.0 <= duration_s:
        tr.vd.add(t, 2.0, descent).add(t + h / descent, 2.0, -descent)
        landed = True
    tr.description = (
        f"multirotor: static {tr.static_s:.0f} s, {nblocks} manoeuvre block(s) of "
        f"{MULTIROTOR_BLOCK_S:.0f} s" + (", landing" if landed else ", no landing (cut)")
    )
    tr.notes = {"max_horizontal_accel": hz.max_accel, "blocks": float(nblocks)}
    return tr


def fixedwing(duration_s: float = 240.0, wind_ne: tuple[float, float] = (0.0, 0.0)) -> FixedWingTrajectory:
    """Fixed wing: 10 s static on the runway (heading 75 deg), a 12 s take-off roll to
    17 m/s, rotation to 4 deg angle of attack, a climb at 3 m/s to 60 m, then
    rectangular circuits of coordinated 90-deg turns at 25 deg bank (15-20 m/s, speed
    changes on the downwind and base legs, a 20 m descent and re-climb) and a 360-deg
    orbit at 35 deg bank on every second circuit, until ``duration_s``. With a wind
    ``wind_ne`` (m/s) the ground track stays the same; the aircraft crabs into the
    wind once airborne (lift-off at 19-21 s)."""
    tr = FixedWingTrajectory(
        vehicle="fixedwing",
        duration_s=duration_s,
        static_s=10.0,
        ground_roll=_deg(0.3),
        ground_pitch=_deg(2.0),
        tilt_fade_t=19.0,
        tilt_fade_T=2.0,
        heading0=_deg(75.0),
        wind_ne=(float(wind_ne[0]), float(wind_ne[1])),
        airborne_t=19.0,
        airborne_T=2.0,
    )
    v = 17.0
    tr.speed.add(10.0, 12.0, v)
    tr.alpha.add(19.0, 2.0, _deg(4.0))
    tr.vd.add(20.0, 4.0, -3.0).add(40.0, 4.0, 3.0)  # 60 m

    def turn(t: float, angle_deg: float, bank_deg: float, speed: float) -> float:
        r = G0 * np.tan(_deg(bank_deg)) / speed
        width = _deg(abs(angle_deg)) / r
        tr.turn_rate.pulse(t, 2.0, width, float(np.sign(angle_deg) * r))
        return t + width + 2.0

    t = 46.0
    circuit = 0
    while t < duration_s:
        t = turn(t + 12.0, 90.0, 25.0, v)  # upwind, then crosswind turn
        t = turn(t + 8.0, 90.0, 25.0, v)  # crosswind, then downwind turn
        tr.speed.add(t + 1.0, 5.0, 20.0 - v)  # accelerate on the downwind leg
        v = 20.0
        tr.vd.add(t + 4.0, 3.0, 2.0).add(t + 14.0, 3.0, -2.0)  # descend 20 m
        if circuit % 2 == 1:
            t = turn(t + 8.0, 360.0, 35.0, v)  # orbit
        t = turn(t + 20.0, 90.0, 25.0, v)  # downwind, then base turn
        tr.speed.add(t + 1.0, 5.0, 15.0 - v)  # slow on base
        v = 15.0
        t = turn(t + 8.0, 90.0, 25.0, v)  # base, then final/upwind turn
        tr.speed.add(t + 1.0, 5.0, 17.0 - v)
        v = 17.0
        tr.vd.add(t + 2.0, 3.0, -2.0).add(t + 12.0, 3.0, 2.0)  # climb back 20 m
        circuit += 1
    tr.description = f"fixed wing: static {tr.static_s:.0f} s, take-off, {circuit} circuit(s)"
    tr.notes = {"circuits": float(circuit)}
    tr.prepare()
    return tr
