"""Several machines on one: Linux network namespaces joined by a virtual switch.

Each host of a deployment (the router, the arm PC, the microphone PC, the
safety console, the operator console, the headset) gets its own network
namespace with one veth port on a bridge in a "lan" namespace, on a private
link-local subnet (``169.254.77.0/24``) that exists only inside these
namespaces: nothing leaves the machine, and the hosts' loopbacks are
separate (the arm PC's simulator on its 127.x address is unreachable from
the consoles).  Cutting a host's cable is taking its port on the switch
down (:meth:`NetnsLab.cut`).

Needs root (CAP_NET_ADMIN) and the ``ip`` command; :func:`unavailable_reason`
says why not when not.  Names carry a per-lab prefix (``rtl<pid>x<n>``) so
that two labs, or anything else on the machine, never collide, and
:meth:`NetnsLab.close` removes everything the lab made (also after a
failure: use it as a context manager).
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
from dataclasses import dataclass

SUBNET = "169.254.77"  # /24, link-local: never routed, only inside the lab's namespaces
HOSTS: dict[str, int] = {  # host -> last octet of its address
    "router": 1,
    "arm": 10,
    "mic": 11,
    "safety": 12,
    "operator": 13,
    "headset": 14,
}
_COUNTER = itertools.count()


class LabError(RuntimeError):
    """A namespace, link or address could not be made (with the ip command's message)."""


def unavailable_reason() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN); run as root"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    name = f"rtlprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise LabError(f"ip {' '.join(args)}: {r.stderr.strip()}")


@dataclass(frozen=True)
class Host:
    name: str
    netns: str
    address: str  # on the lab subnet
    host_port: str  # veth end inside the host
    switch_port: str  # veth end on the bridge (in the lan namespace)

    def argv(self, *argv: str) -> list[str]:
        """Run ``argv`` on this host: ``ip netns exec <netns> argv...``."""
        return ["ip", "netns", "exec", self.netns, *argv]


class NetnsLab:
    """The hosts of :data:`HOSTS` (or a subset) on one virtual switch."""

    def __init__(self, hosts: tuple[str, ...] = tuple(HOSTS)):
        unknown = set(hosts) - HOSTS.keys()
        if unknown:
            raise ValueError(f"unknown hosts {sorted(unknown)}; known: {sorted(HOSTS)}")
        self.prefix = f"rtl{os.getpid() % 100000}x{next(_COUNTER)}"  # <= 10 chars: veth names stay <= 15
        self.lan = f"{self.prefix}-lan"
        self.hosts: dict[str, Host] = {}
        self._made: list[str] = []
        self._wanted = hosts

    def __enter__(self) -> "NetnsLab":
        try:
            self.create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def create(self) -> None:
        _ip("netns", "add", self.lan)
        self._made.append(self.lan)
        _ip("-n", self.lan, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.lan, "link", "set", "br0", "up")
        _ip("-n", self.lan, "link", "set", "lo", "up")
        for i, name in enumerate(self._wanted):
            h = Host(
                name=name,
                netns=f"{self.prefix}-{name}",
                address=f"{SUBNET}.{HOSTS[name]}",
                host_port=f"{self.prefix}h{i}",
                switch_port=f"{self.prefix}s{i}",
            )
            _ip("netns", "add", h.netns)
            self._made.append(h.netns)
            # made inside the host's namespace, so no interface ever appears in the caller's namespace
            _ip(
                "-n",
                h.netns,
                "link",
                "add",
                h.host_port,
                "type",
                "veth",
                "peer",
                "name",
                h.switch_port,
                "netns",
                self.lan,
            )
            _ip("-n", h.netns, "addr", "add", f"{h.address}/24", "dev", h.host_port)
            _ip("-n", h.netns, "link", "set", h.host_port, "up")
            _ip("-n", h.netns, "link", "set", "lo", "up")
            _ip("-n", self.lan, "link", "set", h.switch_port, "master", "br0")
            _ip("-n", self.lan, "link", "set", h.switch_port, "up")
            self.hosts[name] = h

    def cut(self, host: str) -> None:
        """Pull the host's cable: its port on the switch goes down (the host's side stays up)."""
        _ip("-n", self.lan, "link", "set", self.hosts[host].switch_port, "down")

    def restore(self, host: str) -> None:
        _ip("-n", self.lan, "link", "set", self.hosts[host].switch_port, "up")

    def endpoint(self, host: str, port: int = 7447) -> str:
        return f"tcp/{self.hosts[host].address}:{port}"

    def close(self) -> None:
        """Delete every namespace the lab made (their veths go with them); never raises."""
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._made.clear()

    def leftovers(self) -> list[str]:
        """Namespaces of this lab still present (empty after :meth:`close`)."""
        r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
        return [ln.split()[0] for ln in r.stdout.splitlines() if ln.startswith(self.prefix + "-")]


def enter_netns(netns: str) -> None:
    """Move the calling thread into namespace ``netns`` (call it first in a fresh process, before threads).

    Threads started afterwards (Zenoh's) inherit it; used by a benchmark's child process that plays a
    host of the lab.
    """
    import ctypes

    clone_newnet = 0x40000000
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
    try:
        if libc.setns(fd, clone_newnet) != 0:
            err = ctypes.get_errno()
            raise LabError(f"setns into {netns}: {os.strerror(err)}")
    finally:
        os.close(fd)
