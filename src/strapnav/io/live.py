"""MAVLink links (``strapnav live``'s transport layer) and the online boot clock.

* :func:`parse_connection` / :func:`open_link`: a CONNECTION string (``udpin:HOST:PORT``,
  ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT`` or a serial device) ->
  :class:`Link`. pymavlink's ``mavutil`` is used for the *transport only* (sockets,
  serial); a string that names a file is refused before ``mavutil`` ever sees it
  (``mavlink_connection`` can execute files). Packets are parsed by our own
  ``pymavlink.dialects.v20.ardupilotmega`` parser (MAVLink 1 and 2 frames), so
  importing ``mavutil`` does not choose the dialect or wire version for us, and the
  socket receive time of every packet is known. MAVLink 2 signing: with a key, outgoing
  packets are signed and incoming ones must carry a valid signature (unsigned ones are
  refused unless ``allow_unsigned``); without a key signatures are not checked.
* :class:`OnlineClock`: the streaming form of the tlog clock rules.

The fusion of what arrives (the live session) is in :mod:`strapnav.pipeline.live`;
this module knows nothing of the filter.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import os
import re
import socket
import stat
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ..errors import InputError
from .mavlink import (
    EPOCH_THRESHOLD_US,
    REBOOT_JUMP_US,
    mavlink_dialect,
    stream_is_boot_stamped,
    stream_source,
)

__all__ = [
    "LinkSpec", "Link", "parse_connection", "open_link", "signing_key",
    "reset_parser", "OnlineClock", "request_streams", "DEFAULT_RATES_HZ",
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


def _unacked_bytes(sock: socket.socket) -> int | None:
    """Bytes this end has sent that the peer has not acknowledged yet (Linux
    ``SIOCOUTQ``), or None where that cannot be asked."""
    try:
        import fcntl
        import struct
        import termios

        buf = fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0\0\0\0")  # SIOCOUTQ
        return int(struct.unpack("i", buf)[0])
    except (ImportError, OSError, AttributeError, ValueError):
        return None


def _discard_incoming(sock: socket.socket, until: float) -> bool:
    """Read and drop what the peer sends until ``until`` (monotonic) or its FIN; True
    on the FIN."""
    import select

    while (left := until - time.monotonic()) > 0:
        r, _, _ = select.select([sock], [], [], left)
        if not r:
            return False
        try:
            if not sock.recv(65536):
                return True
        except (BlockingIOError, InterruptedError):
            continue
    return False


def _close_tcp(sock: socket.socket | None, linger_s: float = 1.0, drain_s: float = 20.0) -> None:
    """Close a TCP connection without losing what was sent.

    A socket closed while the peer still writes answers it with a RST, and a RST makes
    the peer's kernel drop everything it has received and not yet read. So: wait (up
    to ``drain_s``, reading what comes in) until the peer has acknowledged all we sent;
    then FIN, which the peer sees right behind the data and stops writing on (see
    :func:`_peer_half_closed`); then read until the peer's FIN or ``linger_s``."""
    if sock is None:
        return
    with contextlib.suppress(OSError):
        if linger_s > 0:
            t_end = time.monotonic() + drain_s
            while _unacked_bytes(sock) and time.monotonic() < t_end:
                if _discard_incoming(sock, min(t_end, time.monotonic() + 0.02)):
                    break  # the peer is gone: nothing more will be acknowledged
        sock.shutdown(socket.SHUT_WR)
        _discard_incoming(sock, time.monotonic() + linger_s)
    with contextlib.suppress(OSError):
        sock.close()


def _peer_half_closed(sock: socket.socket | None) -> bool:
    """True once the TCP peer has shut down its side (its FIN is here, perhaps behind
    data not read yet). Writing to it then would draw a RST, which would make this
    end's kernel drop everything received and not yet read (Linux ``POLLRDHUP``;
    elsewhere never reported)."""
    import select

    flag = getattr(select, "POLLRDHUP", 0)
    if sock is None or not flag or not hasattr(select, "poll"):
        return False
    try:
        p = select.poll()
        p.register(sock, flag)
        return bool(p.poll(0))
    except (OSError, ValueError):
        return False


#: UDP datagrams read per wake-up before the parsed messages are handed on
UDP_BATCH = 64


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
        if spec.kind in ("udpin", "udpout"):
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
            elif self.spec.kind in ("tcp", "tcpin") and _peer_half_closed(self.conn.port):
                return  # the peer is leaving: a write would reset the connection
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
        if self.spec.kind not in ("udpin", "udpout"):
            return [(t_ns, t_unix, m) for m in self._parse(data)]
        # UDP: the datagrams already queued too (each parsed on its own), so a burst
        # costs one wake-up per batch rather than one per packet
        out = [(t_ns, t_unix, m) for m in self._parse(data, datagram=True)]
        for _ in range(UDP_BATCH - 1):
            try:
                data = self.conn.recv(65536)
            except OSError:
                break
            if not data:
                break
            out.extend((t_ns, t_unix, m) for m in self._parse(data, datagram=True))
        return out

    def _parse(self, data: bytes | str, datagram: bool = False) -> list[Any]:
        """The messages in ``data``. A datagram holds whole packets, so a frame cut off
        at its end is counted bad and forgotten rather than swallowing the next one."""
        if isinstance(data, str):
            data = data.encode("latin-1")
        self.bytes_in += len(data)
        try:
            msgs = self.mav.parse_buffer(bytearray(data)) or []
        except self.dialect.MAVError:
            self.bad_packets += 1  # BAD_DATA messages are counted by LiveFusion
            msgs = []
        if datagram and self.mav.buf_index < len(self.mav.buf):
            self.bad_packets += 1
            reset_parser(self.mav)
        return msgs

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


#: boot-stamped samples that decide whether a clock jump is real (as the tlog reader)
LOOK_AHEAD = 5


class OnlineClock:
    """Streaming form of the tlog clock rules (:mod:`strapnav.io.mavlink` docstring),
    deciding every sample exactly as the tlog reader does.

    Boot-stamped samples define ``d = arrival - boot``. A boot-stamped sample whose ``d``
    jumps by more than ``REBOOT_JUMP_US`` from the running level is held, with everything
    that arrives after it, until the next :data:`LOOK_AHEAD` boot-stamped samples are in:
    if at least three of them agree with it the jump is confirmed -- a reboot if its boot
    time went back (status ``"reboot"``), else a ground-station clock step -- otherwise
    it is junk (dropped). UNIX-epoch ``time_usec`` is mapped with the median
    ``time_unix_usec - boot`` of the SYSTEM_TIME messages seen; GPS stamps that are 0,
    unmappable or far from the arrival estimate get the boot stamp of the last
    boot-stamped sample, as in the tlog reader. :meth:`push` returns the samples decided so far, in arrival order;
    :meth:`flush` decides the rest at the end of the data."""

    def __init__(self) -> None:
        self.level: int | None = None
        self.max_boot = -(2**62)
        self._q: deque[tuple[str, int, tuple, int, bool]] = deque()
        self._unix: deque[float] = deque(maxlen=64)
        self.unix_off: float | None = None
        self.unix_first: float | None = None  # the boot segment's first UNIX offset (its date)
        self.last_ref_boot: int | None = None  # boot stamp of the last boot-stamped sample
        self.gcs_steps = 0
        self.reboots = 0
        self.junk = 0
        self.timed_by_arrival = 0

    @staticmethod
    def is_boot_ref(key: str, t_raw: int) -> bool:
        """Samples whose stamp is boot time (the tlog reader's ``_boot_refs``)."""
        return stream_is_boot_stamped(key) or (key.startswith(("IMU:", "MAG:", "BARO:"))
                                               and 0 < t_raw < EPOCH_THRESHOLD_US)

    def push(self, key: str, t_raw: int, row: tuple, t_arr: int) -> list[tuple[str, int | None, str, tuple, int]]:
        """One converted row; returns the rows decided now as (key, boot time or None
        to drop, status, row, arrival)."""
        self._q.append((key, int(t_raw), row, int(t_arr), self.is_boot_ref(key, int(t_raw))))
        return self._drain(final=False)

    def flush(self) -> list[tuple[str, int | None, str, tuple, int]]:
        """End of data: decide what is still held."""
        return self._drain(final=True)

    @property
    def holding(self) -> int:
        return len(self._q)

    def _drain(self, final: bool) -> list[tuple[str, int | None, str, tuple, int]]:
        out: list[tuple[str, int | None, str, tuple, int]] = []
        q = self._q
        while q:
            key, t_raw, row, t_arr, ref = q[0]
            status = "ok"
            if ref:
                d = t_arr - t_raw
                if self.level is None or abs(d - self.level) <= REBOOT_JUMP_US:
                    self.level = d
                    self.max_boot = max(self.max_boot, t_raw)
                    self.last_ref_boot = t_raw
                else:
                    nxt: list[int] = []
                    for e in itertools.islice(q, 1, None):
                        if e[4]:
                            nxt.append(e[3] - e[1])
                            if len(nxt) == LOOK_AHEAD:
                                break
                    if len(nxt) < LOOK_AHEAD and not final:
                        break  # wait for the samples that decide it
                    agree = sum(1 for v in nxt if abs(v - d) <= REBOOT_JUMP_US)
                    if nxt and agree >= max(1, min(3, len(nxt))):
                        if t_raw < self.max_boot - REBOOT_JUMP_US:
                            self.reboots += 1
                            self.max_boot = t_raw
                            self._unix.clear()
                            self.unix_off = None
                            self.unix_first = None
                            status = "reboot"
                        else:
                            self.gcs_steps += 1
                            self.max_boot = max(self.max_boot, t_raw)
                        self.level = d
                        self.last_ref_boot = t_raw
                    else:
                        self.junk += 1
                        status = "junk"
            q.popleft()
            if status == "junk":
                out.append((key, None, status, row, t_arr))
                continue
            t = t_raw if ref else self._map_other(key, t_raw, t_arr)
            if key == "SYSTEM_TIME":
                self.system_time(row[0], t_raw)
            out.append((key, t, status if t is not None else "junk", row, t_arr))
        return out

    def _map_other(self, key: str, t_raw: int, t_arr: int) -> int | None:
        """A sample whose stamp is not boot time (UNIX time, 0, or none)."""
        src = stream_source(key)
        if src == "SIMSTATE":
            return self.estimate(t_arr)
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
                return self.last_ref_boot if self.last_ref_boot is not None else est
            self.junk += 1
            return None
        return t

    def estimate(self, t_arr: int) -> int:
        return t_arr - (self.level if self.level is not None else 0)

    def system_time(self, time_unix_usec: float, boot_us: int) -> None:
        if time_unix_usec > EPOCH_THRESHOLD_US:
            if not self._unix:
                self.unix_first = float(time_unix_usec - boot_us)
            self._unix.append(time_unix_usec - boot_us)
            self.unix_off = float(np.median(np.asarray(self._unix)))
