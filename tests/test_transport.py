"""Transport details of the live links that lose data silently when wrong, checked
with plain sockets on 127.0.0.1 (no filter involved)."""

from __future__ import annotations

import select
import socket
import threading
import time

import pytest

from strapnav.io import live as L


def _pair() -> tuple[socket.socket, L.Link]:
    """(the server's end, a ``tcp:`` Link connected to it)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    client = L.Link(L.parse_connection(f"tcp:127.0.0.1:{srv.getsockname()[1]}"))
    conn, _ = srv.accept()
    srv.close()
    return conn, client


def _read_all(sock: socket.socket, timeout_s: float = 20.0) -> int:
    n, t_end = 0, time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        r, _, _ = select.select([sock], [], [], 0.5)
        if not r:
            continue
        try:
            data = sock.recv(1 << 16)
        except BlockingIOError:
            continue
        if not data:
            return n
        n += len(data)
    raise AssertionError("no end of stream")


@pytest.mark.skipif(not hasattr(select, "POLLRDHUP"), reason="POLLRDHUP is Linux-only")
@pytest.mark.parametrize("size", [48 << 10, 3 << 20])
def test_tcp_sender_close_loses_nothing_while_the_reader_keeps_writing(size: int) -> None:
    """The sender finishes and closes while the reader, busy, has read none of it and
    still sends heartbeats. A write reaching a closed socket is answered with a RST,
    and the RST would make the reader's kernel drop all it has not read: the close
    waits until everything is acknowledged, and the reader stops writing once the FIN
    is in (the old 1-s linger lost most of the payload here). 48 kB fit in the reader's
    receive buffer, so the FIN comes at once; 3 MB do not, so the sender waits for the
    reader to catch up."""
    payload = b"\x55" * size
    conn, client = _pair()
    conn.setblocking(True)

    def send_and_close() -> None:
        conn.sendall(payload)
        L._close_tcp(conn)

    th = threading.Thread(target=send_and_close)
    th.start()
    # busy for 1.5 s, longer than the old 1-s linger: writes a heartbeat, reads nothing
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        client.send_raw(b"heartbeat")
        time.sleep(0.25)
    sock = client.conn.port
    if size < 64 << 10:
        assert L._peer_half_closed(sock)  # the FIN is here, behind unread data
    assert _read_all(sock) == size
    th.join(timeout=30)
    assert not th.is_alive()
    sock.close()


@pytest.mark.parametrize("kind", ["udpin", "udpout"])
def test_udp_link_asks_for_a_large_receive_buffer(kind: str) -> None:
    """A UDP link's receive buffer is raised from the kernel default (about 250 small
    datagrams, lost in one burst while the filter is busy), capped by net.core.rmem_max."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        default = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    link = L.Link(L.parse_connection(f"{kind}:127.0.0.1:{port}"), 255, 190, None)
    try:
        got = link.conn.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        link.close()
    try:
        cap = 2 * int(open("/proc/sys/net/core/rmem_max").read())  # noqa: SIM115
    except OSError:
        cap = None
    if cap is not None and cap <= default:
        pytest.skip(f"net.core.rmem_max ({cap // 2} B) allows no more than the default")
    assert got > default
