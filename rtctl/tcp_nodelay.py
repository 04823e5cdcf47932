"""Turn off Nagle's algorithm on sockets a C++ library opened in this process (ur-rtde's RTDE links).

ur-rtde 1.6.5 leaves TCP_NODELAY off on its RTDE sockets (checked with getsockopt here).  The
controller acknowledges the client's input packages only with its next 500 Hz output package
(delayed ACK), so with Nagle on, a command written between two of them (a servoStop raised by a stop
in the middle of a cycle) sits in the client's send buffer until the previous servoL is acknowledged:
0-2 ms, 1.2 ms median, measured by ``rtctl bench stop`` as the time from the loop's servoStop call
to the simulator's reader getting the package.  The library offers no option for it, so the adapter
finds the sockets by their peer address in ``/proc/self/fd`` and sets the option on a duplicate of
each file descriptor (socket options belong to the socket, not to the descriptor).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Iterator

log = logging.getLogger(__name__)


def _peer_ips(host: str, port: int) -> set[str]:
    try:
        return {ai[4][0] for ai in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)}
    except OSError:
        return set()


def _sockets_to(host: str, port: int, fd_dir: str = "/proc/self/fd") -> Iterator[socket.socket]:
    """Duplicates of this process's TCP sockets connected to ``host:port``, each closed after use."""
    ips = _peer_ips(host, port)
    try:
        fds = [int(name) for name in os.listdir(fd_dir)]
    except OSError as exc:
        log.debug("cannot list %s (%s): no sockets found", fd_dir, exc)
        return
    for fd in fds:
        try:
            dup = os.dup(fd)
        except OSError:
            continue  # closed since the listing
        try:
            sock = socket.socket(fileno=dup)
        except OSError:
            os.close(dup)  # not a socket
            continue
        try:
            peer = sock.getpeername() if sock.type == socket.SOCK_STREAM else None
        except OSError:
            peer = None  # not connected
        if sock.family not in (socket.AF_INET, socket.AF_INET6) or peer is None or (
            peer[1] != port or peer[0] not in ips
        ):
            sock.close()  # closes the duplicate only
            continue
        try:
            yield sock
        finally:
            sock.close()


def set_nodelay_to(host: str, port: int, fd_dir: str = "/proc/self/fd") -> int:
    """Set TCP_NODELAY on every TCP socket of this process connected to ``host:port``.

    Returns the number of sockets changed.  Best effort: a descriptor that is not a connected TCP
    socket is skipped, and a platform without ``/proc`` changes nothing.
    """
    changed = 0
    for sock in _sockets_to(host, port, fd_dir):
        try:
            if not sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                changed += 1
        except OSError:
            continue
    return changed


def nodelay_of(host: str, port: int) -> list[int]:
    """TCP_NODELAY (0 or 1) of each socket of this process connected to ``host:port``, sorted."""
    return sorted(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) for sock in _sockets_to(host, port))
