"""What an ArduPilot or PX4 log's parameters and text messages say about the autopilot's
own processing (shared by the DataFlash and MAVLink readers)."""

from __future__ import annotations

#: ArduPilot's u-blox driver lag by the hardware version the driver logs ("u-blox 1 HW:
#: 00080000 ..."), used when GPS_DELAY_MS is 0 (``AP_GPS_UBLOX::get_lag``): 0.22 s for
#: u-blox 5 and 6 and an unknown generation, 0.12 s for the 7, M8, F9 and later ("based
#: on flight logs the 7 and 8 series seem to produce about 120ms lag")
UBLOX_LAG_S = {"00040005": 0.22, "00040007": 0.22, "00070000": 0.12, "00080000": 0.12,
               "00190000": 0.12, "000A0000": 0.12, "000A0001": 0.12}


#: how much older than its time stamp the field in an ArduPilot DataFlash ``MAG`` record
#: is [s]. The driver averages the samples it gathered since its last read, and the
#: record is stamped when it is written. Measured by
#: :func:`strapnav.ekf.aiding.mag.measured_lag` (the 3-axis innovations against the body
#: rate, replayed without compensation) on the four shared real ArduPilot logs with a
#: compass: 36 ms (ERLE copter), 38 ms (DKLA), 40 ms (PFC), 62 ms (ALD_0036).
#: ArduPilot's own EKF2 and EKF3 fuse the compass 60 ms behind its stamp
#: (``magDelay_ms``). A legacy PX4 log measured -5 ms.
MAG_LAG_S = 0.05


def autopilot_gps_delay(params: dict[str, float], messages: list[str]) -> tuple[float, str] | None:
    """(delay [s], where it came from) of the GPS delay the autopilot's EKF applied, from
    the log's parameters and text messages, or None when the log does not say.

    ``GPS_DELAY_MS`` (ArduPilot 3.6 on) when it is set; when it is 0 the driver's own
    lag, known here for u-blox receivers (:data:`UBLOX_LAG_S`, by the hardware version
    the driver reports in a text message). Older firmware set it per EKF:
    ``EK3_GPS_DELAY``, ``EK2_GPS_DELAY``, ``EKF_POS_DELAY`` [ms]."""
    if "GPS_DELAY_MS" in params:
        ms = float(params["GPS_DELAY_MS"])
        if ms > 0:
            return ms * 1e-3, "GPS_DELAY_MS"
        if int(params.get("GPS_TYPE", 1)) not in (1, 2):  # 1 auto, 2 u-blox
            return None
        hw = None
        for m in messages:
            if "u-blox" in m and " HW: " in m:
                hw = m.split(" HW: ", 1)[1][:8].upper()
                break
        if hw is None and not any("detected as u-blox" in m for m in messages):
            return None
        lag = UBLOX_LAG_S.get(hw or "", 0.22)
        return lag, f"GPS_DELAY_MS = 0: the u-blox driver's lag (HW {hw or 'unknown'})"
    for key in ("EK3_GPS_DELAY", "EK2_GPS_DELAY", "EKF_POS_DELAY"):
        if key in params and params[key] > 0:
            return float(params[key]) * 1e-3, key
    return None


#: ArduPilot's per-compass "use for yaw" flags, by compass index (``MAG``, ``MAG2``,
#: ``MAG3`` in a DataFlash log)
COMPASS_USE = ("COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3")


def autopilot_compass(params: dict[str, float], instances: list[int]) -> tuple[int, str] | None:
    """(instance, why) of the compass ArduPilot's EKF fused, when the log's parameters
    name one other than the first of ``instances``; else None (the first is used).

    ``COMPASS_PRIMARY`` (ArduPilot to 4.0, 0-based: compass 0 is ``MAG``, 1 ``MAG2``)
    names it; a compass whose ``COMPASS_USE`` flag is 0 is not fused, and the first one
    that is is taken instead. Later firmware has no ``COMPASS_PRIMARY`` (it orders its
    compasses by ``COMPASS_PRIOn_ID``) and gets None."""
    prim = params.get("COMPASS_PRIMARY")
    if prim is None or not instances:
        return None
    used = [i for i in instances if i >= len(COMPASS_USE) or params.get(COMPASS_USE[i], 1.0) != 0.0]
    if int(prim) in used:
        pick, why = int(prim), f"COMPASS_PRIMARY = {int(prim)}"
    elif used:
        pick, why = used[0], f"COMPASS_PRIMARY = {int(prim)} is not used for yaw ({COMPASS_USE[min(int(prim), 2)]} = 0)"
    else:
        return None
    return (pick, why) if pick != instances[0] else None


def px4_gps_delay(params: dict[str, float]) -> tuple[float, str] | None:
    """PX4's ``EKF2_GPS_DELAY`` [ms] as (delay [s], "EKF2_GPS_DELAY"), or None."""
    d = params.get("EKF2_GPS_DELAY")
    if d is None or not d > 0:
        return None
    return float(d) * 1e-3, "EKF2_GPS_DELAY"
