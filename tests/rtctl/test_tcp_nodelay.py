"""set_nodelay_to: Nagle off on this process's sockets to one peer, and only on those."""

from __future__ import annotations

import os
import socket

from rtctl.tcp_nodelay import nodelay_of, set_nodelay_to


def _pair(listener: socket.socket) -> tuple[socket.socket, socket.socket]:
    client = socket.create_connection(listener.getsockname())
    server, _ = listener.accept()
    return client, server


def _nodelay(s: socket.socket) -> int:
    return s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)


def test_sets_nodelay_on_sockets_to_the_peer_only():
    with socket.create_server(("127.0.0.1", 0)) as target, socket.create_server(("127.0.0.1", 0)) as other:
        port = target.getsockname()[1]
        c1, s1 = _pair(target)
        c2, s2 = _pair(target)
        c3, s3 = _pair(other)
        try:
            assert (_nodelay(c1), _nodelay(c2), _nodelay(c3)) == (0, 0, 0)  # Linux default: Nagle on
            assert nodelay_of("127.0.0.1", port) == [0, 0]
            assert set_nodelay_to("127.0.0.1", port) == 2
            assert nodelay_of("127.0.0.1", port) == [1, 1]
            assert (_nodelay(c1), _nodelay(c2)) == (1, 1)
            assert _nodelay(c3) == 0  # another peer's socket is left as it was
            # the accepted ends have the peer's ephemeral port, not ``port``: untouched
            assert (_nodelay(s1), _nodelay(s2)) == (0, 0)
            # the originals are still open and usable (only the duplicates were closed)
            c1.sendall(b"x")
            assert s1.recv(1) == b"x"
            assert set_nodelay_to("127.0.0.1", port) == 0  # already set: nothing to change
            fds = len(os.listdir("/proc/self/fd"))
            for _ in range(20):
                set_nodelay_to("127.0.0.1", port)
                nodelay_of("127.0.0.1", port)
            assert len(os.listdir("/proc/self/fd")) == fds  # every duplicate descriptor was closed
        finally:
            for s in (c1, s1, c2, s2, c3, s3):
                s.close()


def test_unresolvable_host_or_missing_proc_changes_nothing(tmp_path):
    assert set_nodelay_to("no-such-host.invalid", 30004) == 0
    assert set_nodelay_to("127.0.0.1", 30004, fd_dir=str(tmp_path / "absent")) == 0
