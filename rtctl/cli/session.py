"""The prologue of every program on the bus: load the configuration and the credentials of this node.

A bad ``--config`` or credentials file raises one of :data:`SETUP_ERRORS`, which name what is wrong;
the program prints the sentence and exits with status 2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rtctl.config import Config, ConfigError, load_config
from rtctl.protocol.bus import AccessError, Credentials, Keys, Role, UserCredential, open_session
from safety.access import credentials_for, open_service_session

if TYPE_CHECKING:  # pragma: no cover
    import zenoh

SETUP_ERRORS = (ConfigError, AccessError)


@dataclass(frozen=True)
class Node:
    """A program's configuration and the credentials it logs in with (None when [bus.access] is off)."""

    config: Config
    credentials: Credentials | None

    @property
    def keys(self) -> Keys:
        return Keys(self.config.bus.key_prefix)

    def open(
        self,
        role: Role,
        *,
        enforce: bool | None = None,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        user: UserCredential | None = None,
    ) -> "zenoh.Session":
        """A session logged in as ``role`` (see :func:`rtctl.protocol.bus.open_session`)."""
        return open_session(
            self.config.bus, role, self.credentials,
            enforce=enforce, listen=listen, connect=connect, user=user,
        )

    def open_service(self) -> "zenoh.Session":
        """The service's enforcing session (see :func:`safety.access.open_service_session`)."""
        return open_service_session(self.config.bus, self.credentials)


def load_node(config_path: str | None, credentials_path: str | None = None) -> Node:
    """Load ``config_path`` merged on config/default.toml and the credentials it names.

    ``credentials_path`` overrides ``[bus.access] credentials_file`` (a ``--credentials`` option).
    Raises :class:`rtctl.config.ConfigError` or :class:`rtctl.protocol.bus.AccessError`.
    """
    config = load_config(config_path)
    return Node(config, credentials_for(config, credentials_path))
