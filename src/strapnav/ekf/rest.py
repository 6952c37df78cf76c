"""The thresholds of the rest test, shared by the aligner's levelling
(:mod:`strapnav.ekf.align`) and the zero-rate updates (:mod:`strapnav.ekf.aiding.zaru`):
a vehicle at rest turns slower than ``STILL_RATE`` over each stretch of a window, the
norm of its specific force varies by less than ``STILL_ACCEL_STD``, and it moves slower
than ``STILL_SPEED``."""

#: horizontal speed at rest, at most [m/s] (the aligner: every GPS fix of the window; the
#: zero-rate updates: the filter's speed)
STILL_SPEED = 0.5
#: mean rate of each stretch of a window at rest, at most [rad/s]
STILL_RATE = 0.05
#: 1-sigma of the specific force's norm over a window at rest, at most [m/s^2]
STILL_ACCEL_STD = 0.5
