"""The filter's state layout, defined once: the only place state positions are written.

Nominal (total) state ``x`` (:data:`N_NOMINAL`): the 15 navigation states -- geodetic
position ``[lat, lon, h]`` (rad, rad, m), vehicle-carried NED velocity (m/s), Euler
angles ``[roll, pitch, yaw]`` (rad), accelerometer bias (m/s^2, body) and gyro bias
(rad/s, body) -- plus the aiding-sensor error states: the time-correlated GPS position
error in the takeoff-origin NED frame (first-order Gauss-Markov: fixes are not
independent), the barometer's offset from the GPS height reference (random walk), and
the magnetometer states of 3-axis fusion (:mod:`strapnav.ekf.aiding.mag`): the NED
earth magnetic field (gauss) and the body-frame magnetometer bias / hard iron (gauss),
both slow random walks, as PX4 EKF2 (``mag_I``, ``mag_B``) and ArduPilot EKF3 carry them.

Error state ``dx`` and the covariance ``P`` (:data:`N_ERROR`): the same blocks, except
that the position error is expressed in local NED metres ``[dN, dE, dD]`` (it keeps P
well conditioned). :func:`strapnav.ekf.model.boxplus` applies an error to a nominal
state. The two sizes are equal today; code that sizes a state vector uses
``N_NOMINAL`` and code that sizes P, H, Phi or Q uses ``N_ERROR``.

Besides the Kalman states, the filter carries a small ``aux`` vector of non-Kalman
memory (rate-limit clocks, GPS reset bookkeeping), a ``work`` vector of step scalars,
output flag bits and the measurement-source ids; all their positions are here too.
Nothing outside this module indexes those arrays with a literal number
(``tests/test_state_layout.py`` scans the sources for it).
"""

from __future__ import annotations

# ----------------------------------------------------------------- nominal state
N_NOMINAL = 25
N_NAV = 15  #: the navigation states (everything but the aiding-sensor errors)

I_LAT, I_LON, I_H = 0, 1, 2
I_VN, I_VE, I_VD = 3, 4, 5
I_ROLL, I_PITCH, I_YAW = 6, 7, 8
I_BAX, I_BAY, I_BAZ = 9, 10, 11
I_BGX, I_BGY, I_BGZ = 12, 13, 14
I_GBN, I_GBE, I_GBD = 15, 16, 17
I_BB = 18
I_MFN, I_MFE, I_MFD = 19, 20, 21  #: earth magnetic field, NED [gauss]
I_MBX, I_MBY, I_MBZ = 22, 23, 24  #: magnetometer bias (hard iron), body [gauss]

POS = slice(I_LAT, I_H + 1)  #: lat, lon, h  |  error: dN, dE, dD [m]
VEL = slice(I_VN, I_VD + 1)  #: vN, vE, vD [m/s]
ATT = slice(I_ROLL, I_YAW + 1)  #: roll, pitch, yaw [rad]
BA = slice(I_BAX, I_BAZ + 1)  #: accelerometer bias, body [m/s^2]
BG = slice(I_BGX, I_BGZ + 1)  #: gyro bias, body [rad/s]
GPS_BIAS = slice(I_GBN, I_GBD + 1)  #: GPS position error, origin NED [m]
BARO_BIAS = slice(I_BB, I_BB + 1)  #: baro altitude minus height [m]
MAG_EARTH = slice(I_MFN, I_MFD + 1)  #: earth magnetic field, NED [gauss]
MAG_BIAS = slice(I_MBX, I_MBZ + 1)  #: magnetometer bias, body [gauss]
POSVEL = slice(I_LAT, I_VD + 1)  #: position and velocity (what the state history keeps)
N_POSVEL = 6

# ------------------------------------------------------------------- error state
N_ERROR = 25
E_N, E_E, E_D = 0, 1, 2  #: position error in local NED metres
E_VN, E_VE, E_VD = 3, 4, 5
E_ROLL, E_PITCH, E_YAW = 6, 7, 8
E_BAX, E_BAY, E_BAZ = 9, 10, 11
E_BGX, E_BGY, E_BGZ = 12, 13, 14
E_GBN, E_GBE, E_GBD = 15, 16, 17
E_BB = 18
E_MFN, E_MFE, E_MFD = 19, 20, 21
E_MBX, E_MBY, E_MBZ = 22, 23, 24
#: first index of each 3-vector block of the error state (handy in compiled loops)
E_POS0, E_VEL0, E_ATT0, E_BA0, E_BG0, E_GB0 = E_N, E_VN, E_ROLL, E_BAX, E_BGX, E_GBN
E_MF0, E_MB0 = E_MFN, E_MBX
#: first index of each 3-vector block of the nominal state
I_POS0, I_VEL0, I_ATT0, I_BA0, I_BG0, I_GB0 = I_LAT, I_VN, I_ROLL, I_BAX, I_BGX, I_GBN
I_MF0, I_MB0 = I_MFN, I_MBX

E_POS = slice(E_N, E_D + 1)
E_VEL = slice(E_VN, E_VD + 1)
E_ATT = slice(E_ROLL, E_YAW + 1)
E_TILT = slice(E_ROLL, E_PITCH + 1)  #: roll and pitch
E_BA = slice(E_BAX, E_BAZ + 1)
E_BG = slice(E_BGX, E_BGZ + 1)
E_GPS_BIAS = slice(E_GBN, E_GBD + 1)
E_BARO_BIAS = slice(E_BB, E_BB + 1)
E_MAG_EARTH = slice(E_MFN, E_MFD + 1)
E_MAG_BIAS = slice(E_MBX, E_MBZ + 1)

# Backwards-compatible aliases (compiled code uses the scalar names above).
N_STATES = N_NOMINAL
NX = N_ERROR
I_BA = I_BAX
I_BG = I_BGX
I_GB = I_GBN

STATE_NAMES = (
    "lat", "lon", "h", "vn", "ve", "vd", "roll", "pitch", "yaw",
    "bax", "bay", "baz", "bgx", "bgy", "bgz", "gpsbn", "gpsbe", "gpsbd", "barob",
    "magn", "mage", "magd", "magbx", "magby", "magbz",
)
ERROR_NAMES = (
    "dN", "dE", "dD", "dvn", "dve", "dvd", "droll", "dpitch", "dyaw",
    "dbax", "dbay", "dbaz", "dbgx", "dbgy", "dbgz", "dgpsbn", "dgpsbe", "dgpsbd", "dbarob",
    "dmagn", "dmage", "dmagd", "dmagbx", "dmagby", "dmagbz",
)
BLOCKS = {"pos": POS, "vel": VEL, "att": ATT, "ba": BA, "bg": BG, "gps_bias": GPS_BIAS,
          "baro_bias": BARO_BIAS, "mag_earth": MAG_EARTH, "mag_bias": MAG_BIAS}

# ------------------------------------------------------ aux (non-Kalman memory)
A_MAG_OFFSET, A_BARO_OFFSET, A_LAST_MAG, A_LAST_BARO, A_LAST_POS_OK, A_BARO_VALID = range(6)
A_POS_REJECT_SINCE, A_LAST_VEL_OK, A_RESETS = 6, 7, 8
A_INFLATED = 9  #: GPS covariance widened since the last update (cleared by the step)
#: 3-axis magnetometer: rate-limit clock; 1 once the vehicle has taken off (latched)
A_LAST_MAG3, A_AIRBORNE = 10, 11
A_LAST_VIOLENT = 12  #: time of the latest violent IMU step [s]
#: 1 while a ready EKF-GSF agrees with the filter's yaw (set by the yaw watch)
A_YAW_CONFIRMED = 13
#: 1 once the filter's speed has exceeded mag.takeoff_speed (the IMU step latches it; a
#: violent step drops it): no zero-rate updates after that
A_MOVED = 14
#: 1 once a zero-rate update has been accepted since the last motion (the gyro bias is a
#: rest measurement: the first motion widens it)
A_ZARU_FUSED = 15
#: time of the latest accepted barometer update [s] (which height a GPS widening opens)
A_LAST_BARO_OK = 16
N_AUX = 17

# -------------------------------------------- work (scalars of the step routine)
W_COV_ACC = 0  #: covariance interval accumulated since the last flush [s]
W_DT_IMU = 1  #: the latest IMU interval [s]
W_HIST_I = 2  #: next slot of the state-history ring
W_HIST_N = 3  #: filled slots of the state-history ring
W_FLAGS = 4  #: output flags pending for the next row
W_GYRO = 5  #: latest mean body rate (3) [rad/s]
W_ACCEL = 8  #: latest mean specific force (3) [m/s^2]
W_VEL_NIS = 11  #: the filter's GPS-velocity NIS per dof, low-passed over ~1 s
W_VEL_T = 12  #: time of the last GPS velocity fused [s]
W_VEL_BAD_SINCE = 13  #: since when W_VEL_NIS is over the reset threshold [s] (< 0: not)
W_YAW_RESETS = 14  #: emergency yaw resets from the GSF so far
W_LAST_YAW_RESET = 15  #: time of the last one [s]
W_MAG_OFF = 16  #: 1 after a GSF yaw reset: the magnetometer is not fused (until step.mag_probation finds it right)
W_YAW_DIS_SINCE = 17  #: since when the GSF and the filter's yaw disagree by more than the reset angle [s]
W_GSF_YAW_T = 18  #: time the GSF yaw was last fused as a heading (no magnetometer) [s]
W_MAG_NIS = 19  #: the 3-axis magnetometer's NIS per dof, low-passed over ~1 s
W_MAG_T = 20  #: time of the last 3-axis magnetometer update [s]
W_MAG_DIS_SINCE = 21  #: since when the GSF and the filter's yaw disagree beyond the magnetometer detector's angle [s]
W_MAG_NIS_BASE = 22  #: the 3-axis magnetometer's usual NIS per dof (follows it down over 10 s, up over 120 s)
W_MAG_BACK_NIS = 23  #: while the magnetometer is off: its 3-axis NIS per dof (not fused), low-passed over ~1 s
W_MAG_BACK_T = 24  #: time of the last such sample [s]
W_MAG_BACK_SINCE = 25  #: since when it has looked healthy with the GSF agreeing [s] (< 0: not)
W_MAG_BACK_TURN = 26  #: heading turned through since then [rad]
W_MAG_BACK_YAW = 27  #: the filter's yaw at the last such sample [rad]
W_MAG_RELEASE_T = 28  #: time of the last release of the magnetometer states (step.mag_release) [s]
#: the covariance epoch bin of the latest IMU step: floor(t_us / covariance period) of the
#: boot clock (the covariance is propagated at the first step of each bin)
W_COV_BIN = 29
#: 1 when the latest IMU step was the first of its bin (a covariance epoch, where the
#: divergence test runs), else 0
W_COV_EPOCH = 30
W_GSF = 31  #: the EKF-GSF packed state (:mod:`strapnav.ekf.gsf`, GSF_SIZE) from here
GSF_MODELS = 5  #: yaw hypotheses of the filter's GSF bank
GSF_SIZE = 28 + 32 * GSF_MODELS  #: gsf.H_SIZE + GSF_MODELS * gsf.M_SIZE (tests check)
N_WORK = W_GSF + GSF_SIZE

# ---------------------------------------------------------- measurement sources
K_GPS_POS, K_GPS_VEL, K_MAG, K_BARO, K_LEVEL, K_MAG3, K_ZARU, K_SIDE = 0, 1, 2, 3, 4, 5, 6, 7
#: "mag" is the heading-only magnetometer fusion, "mag3d" the 3-axis field fusion, "zaru"
#: the zero angular rate update at rest, "side" the zero side force of a fixed wing
KIND_NAMES = ("gps_pos", "gps_vel", "mag", "baro", "level", "mag3d", "zaru", "side")
#: largest measurement dimension; innovation records are sized for it
M_MAX = 3

# ------------------------------------------------------------------ output flags
FLAG_GPS_COAST = 1  #: no GPS position accepted in the last 2 s
FLAG_GIMBAL = 2  #: |pitch| within 1 deg of 90 deg: Euler rates near singular (eq. 2.38)
FLAG_RESET = 4  #: position/velocity reset to GPS, or re-initialised, since the previous row
FLAG_MAG_USED = 8  #: a magnetometer measurement (heading or 3-axis) was fused since the previous row
FLAG_VIOLENT = 16  #: violent motion beyond the IMU model since the previous row (sigma inflated)
FLAG_GPS_INFLATED = 32  #: fixes rejected for gps.inflate_after_s: sigma widened to them
#: the magnetometer was fused as a 3-axis field since the previous row (FLAG_MAG_USED is
#: set too); FLAG_MAG_USED without it means heading-only fusion
FLAG_MAG_3D = 64
FLAG_YAW_RESET = 128  #: yaw reset from the EKF-GSF since the previous row
FLAG_NAMES = {FLAG_GPS_COAST: "gps_coast", FLAG_GIMBAL: "gimbal", FLAG_RESET: "reset",
              FLAG_MAG_USED: "mag_used", FLAG_VIOLENT: "violent", FLAG_GPS_INFLATED: "gps_inflated",
              FLAG_MAG_3D: "mag_3d", FLAG_YAW_RESET: "yaw_reset"}
