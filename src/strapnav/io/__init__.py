"""Readers: one module per format, each mapping that format onto :mod:`strapnav.sensors`.

:func:`open_log` recognises a file by its content (and only then by its extension) and
dispatches to the right reader. Nothing outside ``strapnav.io`` knows about formats.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..sensors import SensorLog

#: the formats :func:`detect_format` recognises, as the commands' help and errors name them
LOG_FORMATS = "DataFlash .bin, MAVLink .tlog, PX4 .ulg or legacy PX4 .px4log"

_ULOG_MAGIC = b"ULog\x01\x12\x35"


def detect_format(path: str | Path) -> str:
    """``"dataflash"``, ``"px4log"`` (legacy PX4 sdlog2, framed like DataFlash), ``"tlog"``
    or ``"ulog"`` from the first bytes of the file (and, for the two DataFlash-framed
    formats, the ``.px4log`` extension or sdlog2's ``TIME.StartTime`` in the header).

    Raises :class:`InputError` for a missing, empty or unrecognised file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if not p.is_file():
        raise InputError(f"{p}: not a regular file")
    try:
        with p.open("rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    if not head:
        raise InputError(f"{p}: file is empty")
    if head.startswith(_ULOG_MAGIC):
        return "ulog"
    from .dataflash import sniff_dataflash
    from .tlog import sniff_tlog

    if sniff_dataflash(head):
        if p.suffix.lower() == ".px4log" or b"StartTime" in head:
            return "px4log"
        return "dataflash"
    if sniff_tlog(head):
        return "tlog"
    ext = p.suffix.lower()
    hint = {".bin": "DataFlash", ".tlog": "tlog", ".ulg": "ULog", ".px4log": "PX4 sdlog2"}.get(ext)
    what = f"does not look like a {hint} file" if hint else f"is not a {LOG_FORMATS} file"
    raise InputError(f"{p}: {what} (unrecognised content at byte 0)")


def _with_mag(log: SensorLog, instance: int, path: str) -> SensorLog:
    """``log`` with magnetometer ``instance`` as the one the filter fuses (``--mag N``),
    in each boot segment that has it; the log itself must."""
    from dataclasses import replace

    from ._common import pick_instance

    out = replace(log, mag=pick_instance(log.mags, instance, "MAG", path))
    segs = []
    for seg in log.boot_segments:
        mag = next((m for m in seg.mags if m.instance == instance), None)
        segs.append(out if seg is log else seg if mag is None else replace(seg, mag=mag))
    out.boot_segments = segs
    return out


def open_log(
    path: str | Path,
    imu: int | None = None,
    gps: int | None = None,
    quiet: bool = False,
    mag: int | None = None,
) -> SensorLog:
    """Read any supported log into a :class:`~strapnav.sensors.SensorLog`.

    ``imu``/``gps``/``mag`` choose sensor instances (default: the primary ones; the
    instances are the ones ``strapnav info`` lists). An absent instance is an
    :class:`~strapnav.errors.InputError` that names the ones the log has.
    """
    import numpy as np

    from ..progress import Progress
    from ..sensors import clean_log

    fmt = detect_format(path)
    size = Path(path).stat().st_size
    # corrupt numbers (NaN, inf, huge) become NaN while reading and are dropped after it
    with Progress(f"reading {Path(path).name}", size, quiet=quiet) as prog, np.errstate(all="ignore"):
        if fmt == "px4log":
            from .px4log import read_px4log

            log = read_px4log(path, imu=imu, gps=gps, progress=prog.update)
        elif fmt == "dataflash":
            from .dataflash import read_dataflash

            log = read_dataflash(path, imu=imu, gps=gps, progress=prog.update)
        elif fmt == "tlog":
            from .tlog import read_tlog

            log = read_tlog(path, imu=imu, gps=gps, progress=prog.update)
        else:
            from .ulog import read_ulog

            log = read_ulog(path, imu=imu, gps=gps, progress=prog.update)
    if mag is not None:
        log = _with_mag(log, mag, str(path))
    main = clean_log(log)
    segs = [main if seg is log else clean_log(seg) for seg in log.boot_segments]
    log = main
    log.boot_segments = segs
    for one in [log, *log.boot_segments]:
        one.meta.setdefault("format", fmt)
        one.meta.setdefault("path", str(path))
    if len(log.imu) < 2 or not log.imu.rate_hz > 0:
        dropped = log.meta.get("dropped_samples", {}).get("IMU", 0)
        raise InputError(f"{path}: too few usable IMU samples ({len(log.imu)}"
                         + (f"; {dropped} non-finite or implausible ones dropped" if dropped else "") + ")")
    return log
