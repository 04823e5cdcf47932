"""Liveliness: every node declares a token; the service watches who is on the bus.

A node of role R named N holds the token ``<prefix>/alive/R/N`` (the ACL lets
a peer declare tokens only under its own role).  :class:`PresenceTracker`
counts the tokens per role from Zenoh liveliness samples (PUT = appeared,
DELETE = gone: a closed session at once, a silent peer after the lease);
the loop reads :meth:`PresenceTracker.alive` (an int read, no lock) into
``SupervisorInputs.safety_console_alive``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from rtctl.protocol.bus import Keys, Role, node_token_key

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

log = logging.getLogger(__name__)


class PresenceTracker:
    """Live tokens per role, fed from liveliness samples (any thread), read by the loop.

    Parameters
    ----------
    keys : Keys
    on_change : callable(role, node, present) -> None, optional
        called on the Zenoh thread on every appearance and loss (for the audit log).
    """

    def __init__(self, keys: Keys, on_change: Callable[[Role, str, bool], None] | None = None):
        self._base = keys.alive("")  # "<prefix>/alive/"
        self._present: dict[Role, set[str]] = {r: set() for r in Role}
        self._counts: dict[Role, int] = {r: 0 for r in Role}
        self._lock = threading.Lock()  # Zenoh threads only; the loop reads _counts without it
        self._on_change = on_change
        self.changed = threading.Event()  # set on every change (tests and consoles wait on it)

    def _parse(self, key: str) -> tuple[Role, str] | None:
        if not key.startswith(self._base):
            return None
        parts = key[len(self._base) :].split("/")
        if len(parts) != 2:
            return None
        try:
            return Role(parts[0]), parts[1]
        except ValueError:
            return None

    def update(self, key: str, present: bool) -> None:
        """Record a token ``key`` appearing (``present``) or going away."""
        parsed = self._parse(key)
        if parsed is None:
            log.debug("ignoring liveliness key %s", key)
            return
        role, node = parsed
        with self._lock:
            nodes = self._present[role]
            if present == (node in nodes):
                return
            (nodes.add if present else nodes.discard)(node)
            self._counts[role] = len(nodes)
        log.info("node %s/%s %s", role.value, node, "appeared" if present else "left")
        if self._on_change is not None:
            self._on_change(role, node, present)
        self.changed.set()

    def on_sample(self, sample) -> None:
        """Zenoh liveliness subscriber callback."""
        import zenoh

        self.update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def alive(self, role: Role) -> bool:
        """At least one node of ``role`` holds a token."""
        return self._counts[role] > 0

    def nodes(self, role: Role) -> list[str]:
        with self._lock:
            return sorted(self._present[role])


def watch(session: "zenoh.Session", keys: Keys, tracker: PresenceTracker):
    """Subscribe ``tracker`` to every token under ``<prefix>/alive/**`` (with the tokens already there)."""
    return session.liveliness().declare_subscriber(keys.alive_all, tracker.on_sample, history=True)


def declare_node_token(session: "zenoh.Session", keys: Keys, role: Role, node: str):
    """Declare this node's token; keep the returned object alive as long as the node is."""
    return session.liveliness().declare_token(node_token_key(keys, role, node))
