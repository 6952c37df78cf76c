"""Live MAVLink telemetry fusion (``strapnav live``) and its link layer.

Pieces, from the wire inwards:

* :func:`parse_connection` / :func:`open_link`: a CONNECTION string (``udpin:HOST:PORT``,
  ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT`` or a serial device) ->
  :class:`Link`. pymavlink's ``mavutil`` is used for the *transport only* (sockets,
  serial); a string that names a file is refused before ``mavutil`` ever sees it
  (SPEC §4: ``mavlink_connection`` can execute files). Packets are parsed by our own
  ``pymavlink.dialects.v20.ardupilotmega`` parser (MAVLink 1 and 2 frames), so
  importing ``mavutil`` does not choose the dialect or wire version for us, and the
  socket receive time of every packet is known. MAVLink 2 signing: with a key, outgoing
  packets are signed and incoming ones must carry a valid signature (unsigned ones are
  refused unless ``allow_unsigned``); without a key signatures are not checked.
* :class:`LiveFusion`: pymavlink messages + arrival time -> output rows. It converts
  each message with :func:`strapnav.io.mavlink.message_rows` (the same conversion the
  ``.tlog`` reader uses), puts the stamps on the autopilot boot clock
  (:class:`OnlineClock`, the streaming form of the tlog clock rules), picks the same
  streams the tlog reader would, and feeds a :class:`strapnav.ekf.runner.Navigator`
  in the order offline replay uses: by time stamp, ties GPS, magnetometer, barometer,
  then IMU.

Ordering without added latency. A link delivers the IMU sample of time *t* and the
GPS fix of the same *t* in either order (a ``.tlog`` records the IMU first). Offline
replay fuses the fix before the IMU step at *t*. Holding every IMU sample until the
next packet would cost one IMU period of latency, so instead each IMU sample is fused
(and its output row produced) on arrival, after a snapshot of the filter; a
measurement that then arrives for a time at or before that IMU sample but after the
one before it restores the snapshot and re-runs the step in replay order, replacing
the (still provisional) row. A row becomes final -- written to the CSV -- when the next
IMU sample arrives. Before the filter is initialised there are no rows to hurry, and
samples are simply held until a later stamp arrives. The result: a flight streamed in
its recorded order gives the rows of ``replay`` of the same log (tested to 1e-6).

Faults: IMU gaps up to ``max_imu_gap_s`` are predicted across (one long step); longer
ones re-initialise the filter (same NED origin). GPS loss: the filter coasts
(``FLAG_GPS_COAST``, sigma grows). Duplicates and samples older than the previous IMU
sample are dropped and counted; malformed packets (bad CRC, bad signature) are counted.
A boot-clock reset (autopilot reboot) re-initialises the filter. Link loss: silence
longer than ``link_timeout_s`` is reported (and counted in the summary with the longest
silence); a closed TCP connection or a vanished serial device is reopened
(:class:`Link`), and the streams are requested again when packets return.

Ending: ``--duration``, ``--idle-exit``, Ctrl-C (SIGINT) or SIGTERM all end the same
way -- every row made final and written, the CSV closed, the summary on stderr, exit
code 0. A second Ctrl-C while finishing aborts (exit 130).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import socket
import stat
import statistics
import sys
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ..ekf.packing import FLAG_GPS_COAST
from ..ekf.runner import Navigator, OutputRow
from ..errors import InputError
from ..params import FilterParams
from .mavlink import (
    EPOCH_THRESHOLD_US,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_INVALID,
    NON_VEHICLE_TYPES,
    REBOOT_JUMP_US,
    baro_from_rows,
    baro_preference,
    gps_from_rows,
    imu_preference,
    mavlink_dialect,
    message_rows,
    stream_is_boot_stamped,
    stream_source,
)

__all__ = [
    "LinkSpec", "Link", "parse_connection", "open_link", "signing_key",
    "reset_parser", "OnlineClock", "LiveFusion", "LiveStats", "Forwarder", "request_streams",
    "DEFAULT_RATES_HZ",
]

# ---------------------------------------------------------------------------------------
# connections

#: what we ask the vehicle for (message -> Hz). High enough never to thin a recorded
#: stream of the usual rates; the autopilot sends what it can.
DEFAULT_RATES_HZ: dict[str, float] = {
    "HIGHRES_IMU": 400.0, "RAW_IMU": 400.0, "SCALED_IMU2": 400.0, "GPS_RAW_INT": 10.0,
    "SCALED_PRESSURE": 50.0, "SYSTEM_TIME": 1.0,
}
_SERIAL_RE = re.compile(r"^(/dev/(tty|cu)[\w.-]+|/dev/pts/\d+|/dev/serial/[\w/.:-]+|COM\d+)$")
_HOSTPORT_KINDS = ("udpin", "udpout", "udp", "tcp", "tcpin")


@dataclass(frozen=True)
class LinkSpec:
    """A parsed CONNECTION: ``kind`` in udpin/udpout/tcp/tcpin/serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    @property
    def mavutil_device(self) -> str:
        return self.device if self.kind == "serial" else f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        return f"{self.device}@{self.baud}" if self.kind == "serial" else f"{self.kind}:{self.host}:{self.port}"


def parse_connection(text: str, baud: int | None = None) -> LinkSpec:
    """Validate a CONNECTION string; never accepts a file.

    ``udpin:PORT``, ``udpin::PORT`` and ``tcpin:PORT`` listen on 127.0.0.1 (give
    ``0.0.0.0`` explicitly to listen on every interface); ``udp:`` means ``udpin:``.
    A serial device must be a character device (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``,
    ``COM3``)."""
    s = (text or "").strip()
    m = re.match(r"^([a-z]+):(.*)$", s)
    if m and m.group(1) in _HOSTPORT_KINDS:
        kind, rest = m.group(1), m.group(2)
        if kind == "udp":
            kind = "udpin"
        if ":" in rest:
            host, _, port_s = rest.rpartition(":")
        else:
            host, port_s = "", rest
        if not host:
            if kind in ("udpout", "tcp"):
                raise InputError(f"{text}: {kind} needs a host (e.g. {kind}:127.0.0.1:14550)")
            host = "127.0.0.1"
        try:
            port = int(port_s)
        except ValueError:
            raise InputError(f"{text}: port must be a number, got {port_s!r}") from None
        if not (0 < port < 65536):
            raise InputError(f"{text}: port out of range 1..65535")
        if not re.match(r"^[\w.\-]+$", host):
            raise InputError(f"{text}: bad host {host!r}")
        return LinkSpec(kind, host, port)
    if _SERIAL_RE.match(s):
        if not s.upper().startswith("COM"):
            try:
                st = os.stat(s)
            except OSError as exc:
                raise InputError(f"{s}: cannot open serial device ({exc.strerror})") from None
            if not stat.S_ISCHR(st.st_mode):
                raise InputError(f"{s}: not a serial (character) device")
        b = 57600 if baud is None else int(baud)
        if b <= 0:
            raise InputError(f"--baud must be positive, got {b}")
        return LinkSpec("serial", device=s, baud=b)
    hint = ""
    if os.path.exists(s) or Path(s).suffix.lower() in (".tlog", ".bin", ".ulg", ".log"):
        hint = " (that is a file: use `strapnav replay` for logs)"
    raise InputError(
        f"{text}: not a connection; use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        f"tcpin:HOST:PORT or a serial device with --baud{hint}"
    )


def _mavutil() -> ModuleType:
    """``pymavlink.mavutil`` for its transports, without leaving its dialect choice in
    the environment (importing it sets ``MAVLINK_DIALECT``)."""
    saved = {k: os.environ.get(k) for k in ("MAVLINK_DIALECT", "MAVLINK20")}
    os.environ["MAVLINK20"] = "1"
    os.environ["MAVLINK_DIALECT"] = "ardupilotmega"
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from pymavlink import mavutil
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return mavutil


def signing_key(text: str) -> bytes:
    """A 32-byte MAVLink 2 signing key: 64 hex digits, or a passphrase hashed with
    SHA-256 (MAVProxy's ``signing setup`` convention)."""
    import hashlib

    t = text.strip()
    if re.fullmatch(r"[0-9a-fA-F]{64}", t):
        return bytes.fromhex(t)
    if not t:
        raise InputError("--signing-key must not be empty")
    return hashlib.sha256(t.encode("utf-8")).digest()


class _TcpClient:
    """A non-blocking TCP client socket with the two ``mavfile`` methods :class:`Link`
    uses (``recv``, ``write``). Our own rather than ``mavutil.mavtcp``, which prints to
    stdout and blocks in its reconnect loop; a closed or reset connection raises
    ``ConnectionError`` here and :class:`Link` reconnects."""

    def __init__(self, host: str, port: int, timeout_s: float = 2.0) -> None:
        self.port = socket.create_connection((host, port), timeout=timeout_s)
        self.port.setblocking(False)
        with contextlib.suppress(OSError):
            self.port.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def recv(self, n: int = 65536) -> bytes:
        try:
            data = self.port.recv(n)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise ConnectionResetError("connection closed by the peer")
        return data

    def write(self, buf: bytes) -> None:
        try:
            self.port.send(buf)
        except (BlockingIOError, InterruptedError):
            pass  # send buffer full: drop (telemetry, not a file transfer)

    def close(self) -> None:
        _close_tcp(self.port)


def _close_tcp(sock: socket.socket | None, linger_s: float = 1.0) -> None:
    """Close a TCP connection gracefully: FIN first, then read (and discard) what the
    peer still sends until its FIN or ``linger_s``; closing with unread data would
    send a RST, which can make the peer lose packets it has not read yet."""
    if sock is None:
        return
    import select

    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_WR)
        t_end = time.monotonic() + linger_s
        while (left := t_end - time.monotonic()) > 0:
            r, _, _ = select.select([sock], [], [], left)
            if not r:
                break
            try:
                if not sock.recv(65536):
                    break
            except (BlockingIOError, InterruptedError):
                continue
    with contextlib.suppress(OSError):
        sock.close()


class Link:
    """One MAVLink link: transport from ``mavutil`` (our own socket for ``tcp:``),
    parsing and sending with our own dialect object. ``recv(timeout)`` returns
    ``[(arrival_ns, arrival_unix_us, msg)]`` where ``arrival_ns`` is
    ``time.perf_counter_ns()`` right after the read.

    A ``tcp:`` connection that the server closes, or a serial device that goes away
    (USB unplugged, the other end of a pseudo-terminal closed), is reopened every
    ``reconnect_s`` seconds until it is back (``disconnects`` / ``reconnects`` count
    them); meanwhile ``recv`` returns nothing and sends are dropped. A ``tcpin:``
    listener accepts the next client after one leaves. Only the first open is an
    :class:`InputError` (nothing there at start)."""

    def __init__(self, spec: LinkSpec, source_system: int = 255, source_component: int = 190,
                 key: bytes | None = None, allow_unsigned: bool = False, reconnect_s: float = 0.5) -> None:
        self.spec = spec
        self._kw: dict[str, Any] = {"source_system": source_system, "source_component": source_component}
        self.reconnect_s = float(reconnect_s)
        self.conn: Any = None
        try:
            self.conn = self._open()
        except OSError as exc:
            raise InputError(f"{spec}: cannot open link ({exc.strerror or exc})") from None
        if spec.kind == "udpin":
            _grow_rcvbuf(self.conn.port)
        d = mavlink_dialect()
        self.dialect = d
        self.mav = d.MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.signed = key is not None
        if key is not None:
            sg = self.mav.signing
            sg.secret_key = key
            sg.sign_outgoing = True
            sg.link_id = 0
            # MAVLink signing timestamp: 10 us units since 2015-01-01
            sg.timestamp = int((time.time() - 1420070400) * 100000)
            sg.allow_unsigned_callback = (lambda _mav, _msgid: True) if allow_unsigned else None
        self.bytes_in = 0
        self.bad_packets = 0
        self.disconnects = 0
        self.reconnects = 0
        self._retry_at = 0.0
        self.closed = False

    def _open(self) -> Any:
        spec = self.spec
        kw = self._kw
        if spec.kind == "tcp":
            return _TcpClient(spec.host, spec.port)
        mavutil = _mavutil()
        if spec.kind == "serial":
            try:
                import serial
            except ImportError:
                raise InputError(f"{spec.device}: serial links need pyserial (pip install pyserial)") from None
            try:
                return mavutil.mavserial(spec.device, baud=spec.baud, **kw)
            except serial.SerialException as exc:
                raise OSError(str(exc)) from None
        if spec.kind == "tcpin":
            return mavutil.mavtcpin(f"{spec.host}:{spec.port}", **kw)
        return mavutil.mavudp(f"{spec.host}:{spec.port}", input=spec.kind == "udpin", **kw)

    @property
    def connected(self) -> bool:
        return self.conn is not None

    def _lost(self) -> None:
        """The transport failed (EOF, reset, device gone): close it, reopen later."""
        if self.spec.kind == "tcpin":
            # the client left: listen for the next one
            conn = self.conn
            _close_tcp(conn.port, 0.0)
            conn.port = None
            conn.fd = conn.listen.fileno()
            self.disconnects += 1
            return
        self.disconnects += 1
        conn, self.conn = self.conn, None
        with contextlib.suppress(Exception):
            conn.close()
        reset_parser(self.mav)
        self._retry_at = time.monotonic() + self.reconnect_s

    def _retry(self, timeout: float) -> None:
        now = time.monotonic()
        if now < self._retry_at:
            time.sleep(max(0.0, min(timeout, self._retry_at - now)))
            return
        self._retry_at = now + self.reconnect_s
        try:
            self.conn = self._open()
        except (OSError, InputError):
            time.sleep(max(0.0, min(timeout, 0.01)))
            return
        self.reconnects += 1

    # the dialect object writes through us
    def write(self, buf: bytes) -> None:
        self.send_raw(bytes(buf))

    def send(self, msg: Any, sysid: int | None = None, compid: int | None = None) -> None:
        """Pack and send ``msg`` (from ``sysid``/``compid`` if given)."""
        if sysid is not None:
            self.mav.srcSystem = sysid
        if compid is not None:
            self.mav.srcComponent = compid
        self.mav.send(msg)

    def send_raw(self, buf: bytes) -> None:
        if self.conn is None:
            return  # link down: dropped, like a radio out of range
        try:
            if self.spec.kind == "serial":
                # straight to the (non-blocking) descriptor: mavserial.write prints to
                # stdout on errors, and pyserial's write blocks while the far end is full
                os.write(self.conn.port.fileno(), buf)
            else:
                self.conn.write(buf)
        except (BlockingIOError, InterruptedError):
            pass  # output buffer full: dropped
        except OSError:
            if self.spec.kind in ("tcp", "serial"):
                self._lost()

    def fileno(self) -> int | None:
        if self.conn is None:
            return None
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else int(self.conn.fd)
        except (AttributeError, OSError, TypeError, ValueError):
            return None

    def recv(self, timeout: float) -> list[tuple[int, int, Any]]:
        """Wait up to ``timeout`` s for data; everything parsed from one read."""
        import select

        if self.conn is None:
            self._retry(timeout)
            return []
        fd = self.fileno()
        if fd is not None:
            try:
                r, _, _ = select.select([fd], [], [], max(0.0, timeout))
            except (OSError, ValueError):
                r = []
            if not r:
                return []
        accepting = self.spec.kind == "tcpin" and self.conn.port is None
        try:
            data = self.conn.recv(65536)
        except OSError:
            # ConnectionError, a pyserial SerialException (an OSError), EIO of a closed pty
            if self.spec.kind in ("tcp", "serial", "tcpin"):
                self._lost()
            elif fd is None:
                time.sleep(min(timeout, 0.01))
            return []
        t_ns = time.perf_counter_ns()
        t_unix = time.time_ns() // 1000
        if not data:
            if fd is not None and self.spec.kind == "serial":
                self._lost()  # readable but empty: the device went away
            elif fd is not None and self.spec.kind == "tcpin" and not accepting and self.conn.port is not None:
                self._lost()  # EOF from the client
            elif fd is None:
                time.sleep(min(timeout, 0.002))
            return []
        if isinstance(data, str):
            data = data.encode("latin-1")
        self.bytes_in += len(data)
        try:
            msgs = self.mav.parse_buffer(bytearray(data)) or []
        except self.dialect.MAVError:
            self.bad_packets += 1  # BAD_DATA messages are counted by LiveFusion
            msgs = []
        if self.spec.kind in ("udpin", "udpout") and self.mav.buf_index < len(self.mav.buf):
            # a datagram holds whole packets: a cut-off frame must not swallow the next one
            self.bad_packets += 1
            reset_parser(self.mav)
        return [(t_ns, t_unix, m) for m in msgs]

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            conn, self.conn = self.conn, None
            if conn is None:
                return
            if self.spec.kind == "tcpin":
                _close_tcp(conn.port)
                conn.port = None
            with contextlib.suppress(Exception):
                conn.close()


def reset_parser(mav: Any) -> None:
    """Forget a partly received frame (pymavlink ``MAVLink`` parser state)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = 8  # HEADER_LEN_V1 + 2, as a fresh parser starts
    mav.have_prefix_error = False


def _grow_rcvbuf(sock: socket.socket, size: int = 8 << 20) -> None:
    """Ask for a large UDP receive buffer so a busy moment does not drop packets."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    if force is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, force, size)


def open_link(connection: str, baud: int | None = None, source_system: int = 255,
              source_component: int = 190, key: bytes | None = None,
              allow_unsigned: bool = False) -> Link:
    return Link(parse_connection(connection, baud), source_system, source_component, key, allow_unsigned)


def request_streams(link: Link, sysid: int, compid: int, rates_hz: dict[str, float],
                    legacy: bool = False) -> None:
    """Ask the vehicle for each message at its rate: MAV_CMD_SET_MESSAGE_INTERVAL
    (COMMAND_LONG 511, param1 message id, param2 interval us), or with ``legacy`` the
    old REQUEST_DATA_STREAM groups (RAW_SENSORS: IMU and pressure; EXTENDED_STATUS:
    GPS_RAW_INT, SYSTEM_TIME in ArduPilot)."""
    d = link.dialect
    if legacy:
        imu = max(rates_hz.get(k, 0.0) for k in ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU2", "SCALED_PRESSURE"))
        for stream_id, hz in ((d.MAV_DATA_STREAM_RAW_SENSORS, imu),
                              (d.MAV_DATA_STREAM_EXTENDED_STATUS, rates_hz.get("GPS_RAW_INT", 5.0))):
            link.send(d.MAVLink_request_data_stream_message(sysid, compid, stream_id, max(1, int(round(hz))), 1))
        return
    for name, hz in rates_hz.items():
        mid = getattr(d, "MAVLINK_MSG_ID_" + name, None)
        if mid is None or hz <= 0:
            continue
        link.send(d.MAVLink_command_long_message(
            sysid, compid, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), 1e6 / hz, 0, 0, 0, 0, 0))


# ---------------------------------------------------------------------------------------
# the boot clock, online


class OnlineClock:
    """Streaming form of the tlog clock rules (:mod:`strapnav.io.mavlink` docstring).

    Boot-stamped samples define ``d = arrival - boot``. A boot-stamped sample whose ``d``
    jumps by more than ``REBOOT_JUMP_US`` from the running level is held as suspect;
    when the next three agree with it the jump is confirmed: a reboot if its boot time
    went back (``map`` then reports ``"reboot"``), else a ground-station clock step.
    Until then the suspect samples are junk (dropped). UNIX-epoch ``time_usec`` is mapped
    with the median ``time_unix_usec - boot`` of the SYSTEM_TIME messages seen;
    GPS stamps that are 0, unmappable or far from the arrival estimate are timed by
    arrival (arrival minus the last ``d``)."""

    def __init__(self) -> None:
        self.level: int | None = None
        self.max_boot = -(2**62)
        self._suspect: list[tuple[int, int]] = []  # (d, boot)
        self._unix: deque[float] = deque(maxlen=64)
        self.unix_off: float | None = None
        self.gcs_steps = 0
        self.reboots = 0
        self.junk = 0
        self.timed_by_arrival = 0

    def _boot_ref(self, boot: int, t_arr: int) -> str:
        d = t_arr - boot
        if self.level is None or abs(d - self.level) <= REBOOT_JUMP_US:
            self.level = d
            self.max_boot = max(self.max_boot, boot)
            self._suspect.clear()
            return "ok"
        if self._suspect and abs(d - self._suspect[0][0]) > REBOOT_JUMP_US:
            self._suspect.clear()
        self._suspect.append((d, boot))
        if len(self._suspect) < 4:
            self.junk += 1
            return "junk"
        d0, b0 = self._suspect[0]
        self._suspect.clear()
        self.level = d
        if b0 < self.max_boot - REBOOT_JUMP_US:
            self.reboots += 1
            self.max_boot = boot
            self._unix.clear()
            self.unix_off = None
            return "reboot"
        self.gcs_steps += 1
        self.max_boot = max(self.max_boot, boot)
        return "ok"

    def estimate(self, t_arr: int) -> int:
        return t_arr - (self.level if self.level is not None else 0)

    def map(self, key: str, t_raw: int, t_arr: int) -> tuple[int | None, str]:
        """``(boot time or None to drop, status)`` for one converted row."""
        src = stream_source(key)
        if key == "SYSTEM_TIME":
            return t_raw, self._boot_ref(t_raw, t_arr)
        if stream_is_boot_stamped(key) or (0 < t_raw < EPOCH_THRESHOLD_US
                                          and key.startswith(("IMU:", "MAG:", "BARO:"))):
            st = self._boot_ref(t_raw, t_arr)
            return (None, st) if st == "junk" else (t_raw, st)
        if src == "SIMSTATE":
            return self.estimate(t_arr), "arrival"
        t = t_raw
        fallback = t_raw <= 0
        if t_raw >= EPOCH_THRESHOLD_US:
            if self.unix_off is not None:
                t = t_raw - int(round(self.unix_off))
            else:
                fallback = True
        est = self.estimate(t_arr)
        if fallback or abs(t - est) > REBOOT_JUMP_US:
            if key.startswith("GPS:"):
                self.timed_by_arrival += 1
                return est, "arrival"
            self.junk += 1
            return None, "junk"
        return t, "ok"

    def system_time(self, time_unix_usec: float, boot_us: int) -> None:
        if time_unix_usec > EPOCH_THRESHOLD_US:
            self._unix.append(time_unix_usec - boot_us)
            self.unix_off = float(np.median(np.asarray(self._unix)))


# ---------------------------------------------------------------------------------------
# fusion

_ORDER = {"GPS": 0, "MAG": 1, "BARO": 2, "IMU": 3}  # replay's tie order (runner._merged_order)


@dataclass
class LiveStats:
    """Counters for the status line and the summary."""

    messages: Counter = field(default_factory=Counter)  # by type, vehicle only
    samples: Counter = field(default_factory=Counter)  # fused samples by kind (IMU, GPS, MAG, BARO)
    other_systems: Counter = field(default_factory=Counter)
    seq_lost: int = 0
    bad_packets: int = 0
    undecodable: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    reordered: int = 0
    late: int = 0
    junk_stamps: int = 0
    imu_gaps: int = 0
    reinits: int = 0
    reboots: int = 0
    rows: int = 0
    rows_coast: int = 0
    first_t_us: int | None = None
    last_row: OutputRow | None = None
    gps_fix: int = 0
    gps_sats: int = -1
    innov: dict[str, list[int]] = field(default_factory=dict)  # source -> [accepted, rejected]
    latency_ns: list[int] = field(default_factory=list)


def _snapshot(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    out = {}
    for k, v in obj.__dict__.items():
        if k in skip:
            continue
        if isinstance(v, np.ndarray):
            v = v.copy()
        elif isinstance(v, list):
            v = list(v)
        out[k] = v
    return out


def _restore(obj: Any, snap: dict[str, Any]) -> None:
    for k, v in snap.items():
        if isinstance(v, np.ndarray):
            v = v.copy()
        elif isinstance(v, list):
            v = list(v)
        obj.__dict__[k] = v


class _Snap:
    __slots__ = ("nav", "ekf", "n_rows", "n_innov")

    def __init__(self, nav: Navigator) -> None:
        self.nav = _snapshot(nav, ("rows", "innovations", "ekf", "aligner", "params", "init"))
        self.ekf = _snapshot(nav.ekf) if nav.ekf is not None else None
        self.n_rows = len(nav.rows)
        self.n_innov = len(nav.innovations)


class LiveFusion:
    """MAVLink messages in arrival order -> filter output rows (see module docstring).

    ``add(msg, t_arrival_us, arrival_ns)`` returns the output row this message produced
    or changed (or None). ``on_final(row)`` is called once per row when it can no longer
    change; :meth:`finish` flushes the last one. ``sysid`` selects the vehicle (default:
    the first autopilot heartbeat); ``imu_instance``/``gps_instance`` as in replay.
    """

    def __init__(self, params: FilterParams | None = None, rate_hz: float = 50.0,
                 origin_llh: np.ndarray | None = None, sysid: int | None = None,
                 imu_instance: int | None = None, gps_instance: int | None = None,
                 max_imu_gap_s: float = 1.0,
                 on_final: Callable[[OutputRow], None] | None = None,
                 record_latency: bool = False) -> None:
        self.params = (params or FilterParams()).validate()
        self.rate_hz = float(rate_hz)
        self.origin_llh = origin_llh
        self.want_sysid = sysid
        self.imu_instance = imu_instance
        self.gps_instance = gps_instance
        self.max_gap_us = int(max_imu_gap_s * 1e6)
        self.on_final = on_final
        self.record_latency = record_latency
        self.vehicle_sysid: int | None = None
        self.vehicle_compid: int | None = None
        self.vehicle_type: int | None = None
        self.vehicle_autopilot: int | None = None
        self.stats = LiveStats()
        self.clock = OnlineClock()
        self._seen: dict[str, tuple[int, int]] = {}  # stream key -> (instance, preference)
        self._chosen: dict[str, str | None] = {"IMU": None, "MAG": None, "BARO": None, "GPS": None}
        self._last_t: dict[str, int] = {}
        self._seqs: dict[tuple[int, int], int] = {}
        self._early: deque[tuple[Any, int, int | None]] = deque(maxlen=4000)
        self._n = 0
        self._new_nav()

    # ------------------------------------------------------------------ state
    def _year(self) -> float | None:
        """The vehicle's date (for the declination) from its SYSTEM_TIME, like replay."""
        from ..geomag import year_from_unix_offset

        return year_from_unix_offset(self.clock.unix_off)

    def _new_nav(self) -> None:
        origin = self.origin_llh
        if origin is None and getattr(self, "nav", None) is not None and self.nav.init is not None:
            origin = self.nav.init.origin.llh  # keep the NED frame across re-initialisations
            self.origin_llh = origin
        self.nav = Navigator(self.params, self.rate_hz, origin, use_mag=True, year=self._year)
        self._hold: list[tuple[int, int, int, str, Any]] = []  # before alignment
        self._snap: _Snap | None = None
        self._redo: list[tuple[int, int, int, str, Any]] = []
        self._t_prev: int | None = None  # IMU time before the snapshot
        self._t_imu: int | None = None  # newest IMU time applied

    @property
    def aligned(self) -> bool:
        return self.nav.aligned

    @property
    def origin(self) -> np.ndarray | None:
        if self.nav.init is not None:
            return self.nav.init.origin.llh
        return self.origin_llh

    # ------------------------------------------------------------------ input
    def add(self, msg: Any, t_arrival_us: int, arrival_ns: int | None = None) -> OutputRow | None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.bad_packets += 1
            return None
        if mtype.startswith("UNKNOWN"):
            return None
        sysid = msg.get_srcSystem()
        if self.vehicle_sysid is None:
            if mtype == "HEARTBEAT":
                self._heartbeat(msg)
            if self.vehicle_sysid is None:
                # kept until a heartbeat says which system is the vehicle
                self._early.append((msg, t_arrival_us, arrival_ns))
                return None
            early = [e for e in self._early if e[0].get_srcSystem() == self.vehicle_sysid and e[0] is not msg]
            for e in self._early:
                if e[0].get_srcSystem() != self.vehicle_sysid:
                    self.stats.other_systems[e[0].get_srcSystem()] += 1
            self._early.clear()
            for e in early:
                self.add(*e)
        if sysid != self.vehicle_sysid:
            self.stats.other_systems[sysid] += 1
            return None
        self.stats.messages[mtype] += 1
        self._count_seq(msg)
        try:
            rows = message_rows(msg, mtype)
        except (AttributeError, TypeError, ValueError):
            self.stats.undecodable += 1
            return None
        out = None
        for key, traw, row in rows:
            r = self._row(key, traw, row, int(t_arrival_us))
            if r is not None:
                out = r
        if out is not None and self.record_latency and arrival_ns is not None:
            self.stats.latency_ns.append(time.perf_counter_ns() - arrival_ns)
        return out

    def _heartbeat(self, m: Any) -> None:
        if self.vehicle_sysid is not None:
            return
        sid = m.get_srcSystem()
        if self.want_sysid is not None:
            if sid != self.want_sysid:
                return
        elif m.autopilot == MAV_AUTOPILOT_INVALID or m.type in NON_VEHICLE_TYPES:
            return
        self.vehicle_sysid = sid
        self.vehicle_compid = m.get_srcComponent()
        self.vehicle_type = int(m.type)
        self.vehicle_autopilot = int(m.autopilot)

    def _count_seq(self, msg: Any) -> None:
        k = (msg.get_srcSystem(), msg.get_srcComponent())
        s = msg.get_seq()
        last = self._seqs.get(k)
        if last is not None:
            gap = (s - last - 1) % 256
            if gap < 128:  # larger: a duplicate or a reordered packet, not a loss
                self.stats.seq_lost += gap
        self._seqs[k] = s

    def _row(self, key: str, traw: int, row: tuple, t_arr: int) -> OutputRow | None:
        kind = key.split(":", 1)[0]
        if key == "SYSTEM_TIME":
            st = self.clock._boot_ref(traw, t_arr)
            if st == "reboot":
                self._reboot()
            if st != "junk":
                self.clock.system_time(row[0], traw)
            return None
        if kind not in _ORDER:
            return None
        t, st = self.clock.map(key, traw, t_arr)
        if st == "reboot":
            self._reboot()
        if t is None:
            self.stats.junk_stamps += 1
            return None
        self._note_stream(key, kind)
        if self._chosen[kind] != key:
            return None
        # duplicates / stale samples of this stream
        last = self._last_t.get(key)
        if last is not None and t == last:
            self.stats.duplicates += 1
            return None
        self._last_t[key] = t if last is None else max(t, last)
        self.stats.samples[kind] += 1
        if kind == "GPS":
            g = gps_from_rows(np.array([t], np.int64), np.array([row], np.float64),
                              int(key.rsplit(":", 1)[1]), stream_source(key))
            self.stats.gps_fix = int(g.fix_type[0])
            self.stats.gps_sats = int(g.nsats[0]) if g.nsats is not None else -1
            payload: Any = g
        elif kind == "BARO":
            payload = float(baro_from_rows(np.array([t], np.int64), np.array([row], np.float64), 0, "").alt_m[0])
        elif kind == "MAG":
            payload = np.array(row[0:3], dtype=np.float64)
        else:
            payload = (np.array(row[3:6], dtype=np.float64), np.array(row[0:3], dtype=np.float64))
        self._n += 1
        return self._sample((t, _ORDER[kind], self._n, kind, payload))

    def _note_stream(self, key: str, kind: str) -> None:
        if key in self._seen:
            return
        src = stream_source(key)
        inst = int(key.rsplit(":", 1)[1])
        ap = self.vehicle_autopilot in (None, MAV_AUTOPILOT_ARDUPILOTMEGA)
        pref = baro_preference(src) if kind == "BARO" else imu_preference(src, ap)
        self._seen[key] = (inst, pref)
        self._choose()

    def _choose(self) -> None:
        def best(kind: str, want: int | None, baro: bool = False) -> str | None:
            c = [(k, v) for k, v in self._seen.items() if k.startswith(kind + ":")
                 and (want is None or v[0] == want)]
            if not c:
                return None
            return min(c, key=lambda kv: (kv[1][1], kv[1][0], kv[0]) if baro else (kv[1][0], kv[1][1], kv[0]))[0]

        imu = self._chosen["IMU"] if self.nav.aligned else best("IMU", self.imu_instance)
        if imu != self._chosen["IMU"]:
            if self._chosen["IMU"] is not None:
                self._new_nav()  # a better IMU stream appeared before alignment
            self._chosen["IMU"] = imu
        mag = None
        if imu is not None:
            same = "MAG:" + imu.split(":", 1)[1]
            if same in self._seen:
                mag = same
        self._chosen["MAG"] = mag or best("MAG", None)
        self._chosen["BARO"] = best("BARO", None, baro=True)
        self._chosen["GPS"] = best("GPS", self.gps_instance)

    # ------------------------------------------------------------------ ordering
    def _sample(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        if not self.nav.aligned:
            return self._held(s)
        t, kind = s[0], s[3]
        if kind == "IMU":
            if self._t_imu is not None and t - self._t_imu > self.max_gap_us:
                self.stats.imu_gaps += 1
                self.stats.reinits += 1
                self._commit(all_rows=True)
                self._new_nav()
                return self._held(s)
            if self._t_imu is None or t > self._t_imu:
                self._commit()
                self._t_prev = self._t_imu
                self._snap = _Snap(self.nav)
                self._redo = [s]
                self._t_imu = t
                return self._apply(s)
            if t == self._t_imu:
                self.stats.duplicates += 1
                return None
        if self._t_imu is None or t > self._t_imu:
            self._redo.append(s)
            return self._apply(s)
        if self._snap is not None and (self._t_prev is None or t > self._t_prev):
            # belongs before the IMU step just run: re-run it in replay order
            self.stats.reordered += 1
            _restore(self.nav, self._snap.nav)
            if self._snap.ekf is not None and self.nav.ekf is not None:
                _restore(self.nav.ekf, self._snap.ekf)
            del self.nav.rows[self._snap.n_rows:]
            del self.nav.innovations[self._snap.n_innov:]
            self._redo.append(s)
            self._redo.sort(key=lambda x: (x[0], x[1], x[2]))
            out = None
            for r in self._redo:
                row = self._apply(r)
                if row is not None:
                    out = row
            return out
        if kind == "IMU":
            self.stats.out_of_order += 1
            return None
        self.stats.late += 1
        return self._apply(s)

    def _held(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        """Before alignment: hold samples until a later stamp arrives, then release them
        in replay order."""
        self._hold.append(s)
        t_new = s[0]
        if len(self._hold) > 1 and any(h[0] < t_new for h in self._hold[:-1]):
            ready = sorted((h for h in self._hold if h[0] < t_new), key=lambda x: (x[0], x[1], x[2]))
            self._hold = [h for h in self._hold if h[0] >= t_new]
            for i, r in enumerate(ready):
                self._apply(r)
                if r[3] == "IMU":
                    self._t_imu = r[0]
                if self.nav.aligned:
                    rest = ready[i + 1:] + self._hold
                    self._hold = []
                    self._t_prev = self._t_imu
                    self._snap = None
                    self._redo = []
                    out = None
                    for q in sorted(rest, key=lambda x: (x[0], x[1], x[2])):
                        row = self._sample(q)
                        if row is not None:
                            out = row
                    return out or (self.nav.rows[-1] if self.nav.rows else None)
        return None

    def _apply(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        t, _, _, kind, p = s
        nav = self.nav
        if kind == "IMU":
            return nav.push_imu(t, p[0], p[1], False)
        if kind == "GPS":
            nav.push_gps(p)
        elif kind == "MAG":
            nav.push_mag(t, p)
        else:
            nav.push_baro(t, p)
        return None

    # ------------------------------------------------------------------ output
    def _commit(self, all_rows: bool = False) -> None:
        """Rows and innovations before the snapshot point are final."""
        nav = self.nav
        rows = nav.rows
        for r in rows:
            self._final(r)
        rows.clear()
        st = self.stats.innov
        for _kind, _t, rec in nav.innovations:
            if rec is None:
                continue
            a = st.setdefault(rec.source, [0, 0])
            a[0 if rec.accepted else 1] += 1
        nav.innovations.clear()
        if self._snap is not None:
            self._snap.n_rows = 0
            self._snap.n_innov = 0

    def _final(self, r: OutputRow) -> None:
        s = self.stats
        s.rows += 1
        if s.first_t_us is None:
            s.first_t_us = r.t_us
        if r.flags & FLAG_GPS_COAST:
            s.rows_coast += 1
        s.last_row = r
        if self.on_final is not None:
            self.on_final(r)

    def current_row(self) -> OutputRow | None:
        """The newest (possibly provisional) row."""
        if self.nav.rows:
            return self.nav.rows[-1]
        return self.stats.last_row

    def finish(self) -> None:
        """End of data: release held samples and make every row final."""
        if self._hold:
            hold = sorted(self._hold, key=lambda x: (x[0], x[1], x[2]))
            self._hold = []
            for s in hold:
                if self.nav.aligned:
                    self._sample(s)
                else:
                    self._apply(s)
        self._commit(all_rows=True)
        self._snap = None
        self.stats.reboots = self.clock.reboots

    def _reboot(self) -> None:
        self.stats.reinits += 1
        self._commit(all_rows=True)
        self._last_t.clear()
        self._new_nav()

    # ------------------------------------------------------------------ status
    def rates(self) -> dict[str, str | None]:
        return dict(self._chosen)

    def summary_lines(self, wall_s: float) -> list[str]:
        s = self.stats
        lines = []
        if s.rows and s.last_row is not None and s.first_t_us is not None:
            lines.append(f"solution: {s.rows} rows over {(s.last_row.t_us - s.first_t_us) * 1e-6:.1f} s "
                         f"of boot time (t={s.first_t_us * 1e-6:.2f}..{s.last_row.t_us * 1e-6:.2f} s) "
                         f"in {wall_s:.1f} s wall")
            for name, (acc, rej) in sorted(s.innov.items()):
                lines.append(f"  {name:8s}: {acc:6d} accepted, {rej:5d} rejected")
            sd = s.last_row.sd
            lines.append("final 1-sigma: position N/E/D {:.2f}/{:.2f}/{:.2f} m, velocity {:.2f}/{:.2f}/{:.2f} m/s, "
                         "roll/pitch/yaw {:.2f}/{:.2f}/{:.2f} deg".format(*sd[:6], *np.degrees(sd[6:9])))
            if s.rows_coast:
                lines.append(f"  coasting without GPS position for {100.0 * s.rows_coast / s.rows:.1f} % of rows")
        else:
            lines.append("no output rows (the filter never initialised: no good GPS fix with IMU data?)")
        used = ", ".join(f"{k} {v}" for k, v in self._chosen.items() if v)
        lines.append(f"streams used: {used or 'none'}")
        lines.append(
            f"link: {sum(s.messages.values())} vehicle messages, {s.seq_lost} lost (sequence gaps), "
            f"{s.bad_packets} malformed, {s.duplicates} duplicates, {s.reordered} reordered, "
            f"{s.out_of_order} out of order dropped, {s.late} late")
        extra = []
        if s.imu_gaps:
            extra.append(f"{s.imu_gaps} long IMU gap(s)")
        if s.reinits:
            extra.append(f"{s.reinits} re-initialisation(s)")
        if self.clock.reboots:
            extra.append(f"{self.clock.reboots} autopilot reboot(s)")
        if self.clock.gcs_steps:
            extra.append(f"{self.clock.gcs_steps} ground-clock step(s)")
        if s.junk_stamps:
            extra.append(f"{s.junk_stamps} samples with unusable stamps dropped")
        if self.clock.timed_by_arrival:
            extra.append(f"{self.clock.timed_by_arrival} GPS fixes timed by arrival")
        if s.other_systems:
            extra.append("ignored systems " + ", ".join(f"{k} ({v} msgs)" for k, v in sorted(s.other_systems.items())))
        if extra:
            lines.append("  " + "; ".join(extra))
        return lines


# ---------------------------------------------------------------------------------------
# forwarding the fused state


class Forwarder:
    """Publishes rows as MAVLink from its own system/component id: GLOBAL_POSITION_INT
    + ATTITUDE (``fmt="gpi"``) or ODOMETRY (``fmt="odometry"``, NED from the origin),
    at most ``rate_hz``, plus a HEARTBEAT each second (MAV_TYPE of the vehicle,
    MAV_AUTOPILOT_INVALID... a GCS shows it as its own vehicle)."""

    def __init__(self, link: Link, sysid: int = 250, compid: int = 197, fmt: str = "gpi",
                 rate_hz: float = 10.0, vehicle_type: int = 2) -> None:
        if fmt not in ("gpi", "odometry"):
            raise InputError(f"--forward-format must be gpi or odometry, got {fmt!r}")
        self.link, self.sysid, self.compid, self.fmt = link, sysid, compid, fmt
        self.period_us = int(1e6 / rate_hz) if rate_hz > 0 else 0
        self.vehicle_type = vehicle_type
        self._last_t: int | None = None
        self._last_hb = 0.0
        self.sent = 0

    def heartbeat(self, now: float) -> None:
        if now - self._last_hb >= 1.0:
            self._last_hb = now
            d = self.link.dialect
            self.link.send(d.MAVLink_heartbeat_message(self.vehicle_type, d.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                       d.MAV_STATE_ACTIVE, 3), self.sysid, self.compid)

    def publish(self, row: OutputRow, origin_llh: np.ndarray | None) -> bool:
        if self._last_t is not None and self.period_us and row.t_us - self._last_t < self.period_us and row.t_us >= self._last_t:
            return False
        self._last_t = row.t_us
        d = self.link.dialect
        x = row.x
        t_ms = int(row.t_us // 1000) & 0xFFFFFFFF
        if self.fmt == "gpi":
            hdg = int(round(math.degrees(x[8]) * 100)) % 36000
            alt_mm = int(round(x[2] * 1000))
            rel_mm = alt_mm - (int(round(origin_llh[2] * 1000)) if origin_llh is not None else 0)
            self.link.send(d.MAVLink_global_position_int_message(
                t_ms, int(round(math.degrees(x[0]) * 1e7)), int(round(math.degrees(x[1]) * 1e7)),
                alt_mm, rel_mm, _i16(x[3] * 100), _i16(x[4] * 100), _i16(x[5] * 100), hdg), self.sysid, self.compid)
            self.link.send(d.MAVLink_attitude_message(t_ms, float(x[6]), float(x[7]), float(x[8]),
                                                      0.0, 0.0, 0.0), self.sysid, self.compid)
        else:
            from ..earth import geodetic_to_ned
            from ..frames import C_nv_b

            ned = geodetic_to_ned(x[None, 0:3], origin_llh)[0] if origin_llh is not None else np.zeros(3)
            c = np.asarray(C_nv_b(float(x[6]), float(x[7]), float(x[8])))
            q = _quat_from_dcm(c)
            vb = c.T @ x[3:6]
            cov = np.full(21, np.nan, dtype=np.float32)
            cov[0], cov[6], cov[11] = row.sd[0] ** 2, row.sd[1] ** 2, row.sd[2] ** 2
            cov[15], cov[18], cov[20] = row.sd[6] ** 2, row.sd[7] ** 2, row.sd[8] ** 2
            vcov = np.full(21, np.nan, dtype=np.float32)
            vcov[0], vcov[6], vcov[11] = row.sd[3] ** 2, row.sd[4] ** 2, row.sd[5] ** 2
            self.link.send(d.MAVLink_odometry_message(
                int(row.t_us), d.MAV_FRAME_LOCAL_NED, d.MAV_FRAME_BODY_FRD,
                float(ned[0]), float(ned[1]), float(ned[2]), [float(v) for v in q],
                float(vb[0]), float(vb[1]), float(vb[2]), float("nan"), float("nan"), float("nan"),
                [float(v) for v in cov], [float(v) for v in vcov], 0, d.MAV_ESTIMATOR_TYPE_VIO, 100),
                self.sysid, self.compid)
        self.sent += 1
        return True


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def _quat_from_dcm(c: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the body->NED rotation matrix ``c``."""
    tr = c[0, 0] + c[1, 1] + c[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s]
    else:
        i = int(np.argmax([c[0, 0], c[1, 1], c[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + c[i, i] - c[j, j] - c[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (c[k, j] - c[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (c[j, i] + c[i, j]) / s
        q[1 + k] = (c[k, i] + c[i, k]) / s
    qa = np.asarray(q)
    return qa / np.linalg.norm(qa)


def percentile(values: list[int] | np.ndarray, q: float) -> float:
    a = np.asarray(values, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def median(values: list[int]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def is_tty(stream: Any = None) -> bool:
    s = stream if stream is not None else sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):
        return False


# ---------------------------------------------------------------------------------------
# the session: link -> fusion -> CSV / status / forward


@dataclass
class LiveConfig:
    connection: str
    baud: int | None = None
    output: str | None = None
    duration_s: float | None = None
    sysid: int | None = None
    imu: int | None = None
    gps: int | None = None
    rate_hz: float = 50.0
    params: FilterParams | None = None
    origin_llh: np.ndarray | None = None
    forward: str | None = None
    forward_sysid: int = 250
    forward_compid: int = 197
    forward_format: str = "gpi"
    forward_rate_hz: float = 10.0
    heartbeat_timeout_s: float = 30.0
    link_timeout_s: float = 3.0
    idle_exit_s: float | None = None
    max_imu_gap_s: float = 1.0
    key: bytes | None = None
    allow_unsigned: bool = False
    request: bool = True
    rates_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    quiet: bool = False
    status: bool | None = None  # None: only when stderr is a terminal
    record_latency: bool = False
    warmup: bool = True


def warm_up(params: FilterParams | None = None) -> None:
    """Run a Navigator over a few seconds of synthetic static data so the compiled
    (numba) functions are ready before the first real packet."""
    from ..sensors import GpsSamples

    nav = Navigator(params, 50.0, None, use_mag=True)
    g = 9.80665
    for k in range(400):
        t = 1_000_000 + k * 10_000
        if k % 20 == 0:
            gp = GpsSamples(np.array([t], np.int64), np.array([0.8]), np.array([0.15]), np.array([100.0]),
                            np.array([3], np.int8), vel_ned=np.zeros((1, 3)), speed=np.zeros(1),
                            course=np.zeros(1), hacc=np.array([1.0]), vacc=np.array([1.5]),
                            sacc=np.array([0.2]), nsats=np.array([12], np.int16))
            nav.push_gps(gp)
        if k % 5 == 0:
            nav.push_mag(t, np.array([0.2, 0.0, 0.4]))
            nav.push_baro(t, 100.0)
        nav.push_imu(t, np.zeros(3), np.array([0.0, 0.0, -g]))


class LiveSession:
    """``strapnav live``: see :class:`LiveConfig` for the options."""

    def __init__(self, cfg: LiveConfig) -> None:
        self.cfg = cfg
        self.spec = parse_connection(cfg.connection, cfg.baud)
        self.fwd_spec = parse_connection(cfg.forward) if cfg.forward else None
        self.csv = None
        self._csv_factory: Callable[[], Any] | None = None
        self._pending: list[OutputRow] = []
        self.fusion = LiveFusion(cfg.params, cfg.rate_hz, cfg.origin_llh, cfg.sysid, cfg.imu, cfg.gps,
                                 cfg.max_imu_gap_s, on_final=self._on_final,
                                 record_latency=cfg.record_latency)
        self.link: Link | None = None
        self.fwd: Forwarder | None = None
        self.events: list[str] = []
        self.acks = 0
        self.legacy_requested = False
        self.link_losses = 0
        self.longest_silence_s = 0.0
        self.stop_reason: str | None = None
        self.link_down = False
        self.status_lines = 0
        self.rx_messages = 0  # every MAVLink message parsed from the link, any sender
        self._status_on = (not cfg.quiet) and (cfg.status if cfg.status is not None else is_tty())

    def _on_final(self, row: OutputRow) -> None:
        self._pending.append(row)
        if self.fwd is not None:
            self.fwd.publish(row, self.fusion.origin)

    def note(self, text: str) -> None:
        if not self.cfg.quiet:
            if self._status_on:
                sys.stderr.write("\r\x1b[K")
            print(text, file=sys.stderr, flush=True)

    def run(self) -> int:
        from ..output import StreamingCsv

        cfg = self.cfg
        if cfg.output:
            # checked now, created with the first final row: a session that computes
            # nothing leaves no CSV that looks like a result
            out = Path(cfg.output)
            try:
                out.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"-o {out}: cannot create folder {out.parent} ({exc.strerror})") from None
            if out.is_dir() or not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
                raise InputError(f"{out}: cannot write output CSV")
            self._csv_factory = lambda: StreamingCsv(cfg.output, cfg.origin_llh)
        with _stop_signals(self._request_stop):
            return self._run()

    def _request_stop(self, signame: str) -> None:
        """Ctrl-C (SIGINT) or SIGTERM: end like ``--duration`` -- the loop stops at its
        next turn (within ~50 ms), rows are flushed, the summary printed, exit 0. A
        second signal while finishing is a plain KeyboardInterrupt."""
        if self.stop_reason is not None:
            raise KeyboardInterrupt
        self.stop_reason = signame

    def _run(self) -> int:
        cfg = self.cfg
        try:
            self.link = Link(self.spec, 255, 190, cfg.key, cfg.allow_unsigned)
        except BaseException:
            if self.csv is not None:
                self.csv.close()
            raise
        try:
            if self.fwd_spec is not None:
                flink = Link(self.fwd_spec, cfg.forward_sysid, cfg.forward_compid, cfg.key, cfg.allow_unsigned)
                self.fwd = Forwarder(flink, cfg.forward_sysid, cfg.forward_compid, cfg.forward_format,
                                     cfg.forward_rate_hz)
            if cfg.warmup:
                warm_up(cfg.params)
            self.note(f"listening on {self.spec}" if self.spec.kind in ("udpin", "tcpin")
                      else f"connected to {self.spec}")
            t_start = time.monotonic()
            try:
                self._loop(t_start)
            except KeyboardInterrupt:  # not through our handler (e.g. not the main thread)
                self.stop_reason = self.stop_reason or "KeyboardInterrupt"
            if self.stop_reason is not None:
                self.note(f"{self.stop_reason}: finishing")
            wall = time.monotonic() - t_start
        finally:
            self.fusion.finish()
            self._write_pending()
            if self.csv is not None:
                self.csv.close()
            self.link.close()
            if self.fwd is not None:
                self.fwd.link.close()
        if self._status_on:
            sys.stderr.write("\n")
        if self.rx_messages == 0:
            got = f" ({self.link.bytes_in} bytes that held no valid packet)" if self.link.bytes_in else ""
            raise InputError(f"no MAVLink messages received on {self.spec} in {wall:.1f} s{got}"
                             + ("; nothing written" if self.cfg.output else ""))
        for line in self.fusion.summary_lines(wall):
            self.note(line)
        if self.fusion.stats.undecodable:
            self.note(f"dropped {self.fusion.stats.undecodable} vehicle message(s) with undecodable, "
                      "non-finite or implausible fields")
        self.note(f"streams requested: {self._request_text()}")
        self.note(self._link_text())
        if self.cfg.output:
            if self.csv is not None:
                print(f"wrote {self.cfg.output} ({self.fusion.stats.rows} rows)")
            else:
                self.note(f"no output rows: {self.cfg.output} not written")
        return 0

    def _link_text(self) -> str:
        text = f"link lost {self.link_losses} time(s)"
        if self.link_losses:
            text += f", longest silence {self.longest_silence_s:.1f} s"
            if self.link_down:
                text += " (still lost at the end)"
        lk = self.link
        if lk is not None and (lk.disconnects or lk.reconnects):
            text += f"; {lk.disconnects} disconnect(s), {lk.reconnects} reconnect(s)"
        if self.stop_reason is not None:
            text += f"; ended by {self.stop_reason}"
        return text

    def _request_text(self) -> str:
        if not self.cfg.request:
            return "not requested (--no-request)"
        if self.acks:
            return f"SET_MESSAGE_INTERVAL, {self.acks} acknowledged"
        if self.legacy_requested:
            return "SET_MESSAGE_INTERVAL not acknowledged, REQUEST_DATA_STREAM sent"
        return "none sent (no vehicle)"

    def _write_pending(self) -> None:
        rows = self._pending
        if not rows:
            return
        if self.csv is None and self._csv_factory is not None:
            self.csv = self._csv_factory()
        if self.csv is not None:
            if self.csv.origin_llh is None:
                self.csv.origin_llh = self.fusion.origin
            t = np.array([r.t_us for r in rows], dtype=np.int64)
            x = np.array([r.x for r in rows])
            sd = np.array([r.sd for r in rows])
            fl = np.array([r.flags for r in rows], dtype=np.int64)
            self.csv.write(t, x, sd, fl)
        rows.clear()

    def _loop(self, t_start: float) -> None:
        cfg = self.cfg
        link = self.link
        assert link is not None
        fus = self.fusion
        d = link.dialect
        last_rx = None
        last_hb = 0.0
        last_flush = time.monotonic()
        last_status = 0.0
        req_at = None
        lost = False
        seen_conn = (0, 0)
        status_prev: tuple[float, Counter] | None = None
        last_any = t_start  # the last packet from anyone (or the start): for --idle-exit
        # a ground station that connects out (udpout:, tcp:) speaks first, so that a
        # vehicle which waits to hear one (``stream ... udpin:``) starts sending
        speak_first = self.spec.kind in ("udpout", "tcp")
        while self.stop_reason is None:
            now = time.monotonic()
            if cfg.duration_s is not None and now - t_start >= cfg.duration_s:
                break
            if cfg.idle_exit_s is not None and now - last_any >= cfg.idle_exit_s:
                break
            if fus.vehicle_sysid is None and now - t_start > cfg.heartbeat_timeout_s:
                raise InputError(f"{self.spec}: no heartbeat from a vehicle within {cfg.heartbeat_timeout_s:g} s"
                                 + (f" (sysid {cfg.sysid})" if cfg.sysid is not None else ""))
            if last_rx is not None:
                idle = now - last_rx
                if not lost and idle >= cfg.link_timeout_s:
                    lost = True
                    self.link_losses += 1
                    self.note(f"link lost: no packets for {idle:.1f} s")
                if lost:
                    self.longest_silence_s = max(self.longest_silence_s, idle)
            self.link_down = lost
            if (fus.vehicle_sysid is not None or speak_first) and now - last_hb >= 1.0:
                last_hb = now
                link.send(d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), 255, 190)
            batch = link.recv(0.05)
            if batch:
                self.rx_messages += len(batch)
                last_any = time.monotonic()
            if (link.disconnects, link.reconnects) != seen_conn:
                if link.disconnects > seen_conn[0]:
                    self.note(f"{self.spec}: disconnected; "
                              + ("waiting for the next client" if self.spec.kind == "tcpin"
                                 else f"reopening every {link.reconnect_s:g} s"))
                if link.reconnects > seen_conn[1]:
                    self.note(f"{self.spec}: reconnected")
                seen_conn = (link.disconnects, link.reconnects)
            for t_ns, t_unix, msg in batch:
                had = fus.vehicle_sysid
                fus.add(msg, t_unix, t_ns)
                if fus.vehicle_sysid is not None and msg.get_srcSystem() == fus.vehicle_sysid:
                    t_rx = time.monotonic()
                    if lost:
                        lost = self.link_down = False
                        silence = t_rx - (last_rx if last_rx is not None else t_rx)
                        self.longest_silence_s = max(self.longest_silence_s, silence)
                        self.note(f"link back after {silence:.1f} s")
                        if cfg.request:
                            req_at = None  # ask again
                    last_rx = t_rx
                if had is None and fus.vehicle_sysid is not None:
                    self.note(f"vehicle: sysid {fus.vehicle_sysid} compid {fus.vehicle_compid} "
                              f"({_enum(d, 'MAV_TYPE', fus.vehicle_type)}, {_enum(d, 'MAV_AUTOPILOT', fus.vehicle_autopilot)})")
                if msg.get_type() == "COMMAND_ACK" and msg.get_srcSystem() == fus.vehicle_sysid:
                    if msg.command == d.MAV_CMD_SET_MESSAGE_INTERVAL and msg.result == d.MAV_RESULT_ACCEPTED:
                        self.acks += 1
            now = time.monotonic()
            if cfg.request and fus.vehicle_sysid is not None:
                if req_at is None:
                    req_at = now
                    request_streams(link, fus.vehicle_sysid, fus.vehicle_compid or 0, cfg.rates_hz)
                elif not self.acks and not self.legacy_requested and now - req_at > 2.0:
                    self.legacy_requested = True
                    request_streams(link, fus.vehicle_sysid, fus.vehicle_compid or 0, cfg.rates_hz, legacy=True)
            if self.fwd is not None:
                self.fwd.heartbeat(now)
            if now - last_flush >= 0.2:
                last_flush = now
                self._write_pending()
            if self._status_on and now - last_status >= 0.5:
                last_status = now
                status_prev = self._status(now, status_prev, lost)

    def _status(self, now: float, prev: tuple[float, Counter] | None, lost: bool) -> tuple[float, Counter]:
        fus = self.fusion
        s = fus.stats
        cur = (now, Counter(s.samples))
        rates = ""
        if prev is not None and now > prev[0]:
            dt = now - prev[0]
            rates = " ".join(f"{kind} {(cur[1][kind] - prev[1][kind]) / dt:.0f}/s"
                             for kind, key in fus.rates().items() if key)
        r = fus.current_row()
        if fus.vehicle_sysid is None:
            state = "waiting for heartbeat"
        elif r is None:
            state = "aligning"
        else:
            coast = " COAST" if r.flags & FLAG_GPS_COAST else ""
            state = (f"t={r.t_us * 1e-6:.1f}s{coast} sigma N/E/D {r.sd[0]:.2f}/{r.sd[1]:.2f}/{r.sd[2]:.2f} m "
                     f"yaw {math.degrees(r.sd[8]):.1f}deg")
        fix = {0: "no GPS", 1: "no fix", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTK float", 6: "RTK fixed"}.get(s.gps_fix, str(s.gps_fix))
        line = (f"{'LINK LOST ' if lost else ''}{state} | fix {fix} sats {s.gps_sats} | {rates} | "
                f"lost {s.seq_lost} bad {s.bad_packets} | rows {s.rows}")
        sys.stderr.write("\r\x1b[K" + line[:200])
        sys.stderr.flush()
        self.status_lines += 1
        return cur


@contextlib.contextmanager
def _stop_signals(handler: Callable[[str], None]) -> Iterator[None]:
    """Route SIGINT and SIGTERM to ``handler(name)`` while the block runs (main thread
    only; elsewhere signals stay as they are and Ctrl-C is a KeyboardInterrupt)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {}
    for sig, name in ((signal.SIGINT, "interrupted (SIGINT)"), (signal.SIGTERM, "terminated (SIGTERM)")):
        saved[sig] = signal.signal(sig, lambda _s, _f, n=name: handler(n))
    try:
        yield
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)


def _enum(d: ModuleType, enum: str, value: int | None) -> str:
    try:
        return d.enums[enum][value].name.removeprefix(enum + "_")
    except (KeyError, AttributeError, TypeError):
        return str(value)
