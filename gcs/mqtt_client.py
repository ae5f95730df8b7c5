"""A broker account's fields, checked once and turned into aiomqtt client options, and the
one broker session that both MQTT clients keep up.

The daemon (``gcs.mqtt``) and the simulator's detection publisher (``sim.mqtt``) connect to
the same kind of broker: a username with a password read from a file, and TLS with a CA and
optionally a client certificate (docs/security.md). Both check and build them here, so a
misconfiguration gets the same error, naming the field, from either, and both reconnect
through :class:`MqttSession`.
"""

from __future__ import annotations

import random
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.errors import ConfigError

from .backoff import Backoff
from .files import read_regular_text

__all__ = ["BrokerAccount", "MqttSession", "check_topic_level", "read_password"]


class MqttSession:
    """One broker connection kept up for as long as its owner wants it.

    Each attempt makes a fresh ``aiomqtt.Client`` (keepalive 10 s) and hands it to the
    owner's ``serve``. When the broker goes away (``aiomqtt.MqttError``) the owner hears of it
    with the delay before the next attempt: ``backoff``'s, capped and jittered, which starts
    again from its first after a connection that was up.

    Args:
        host, port: the broker.
        options: ``aiomqtt.Client`` keyword arguments (:meth:`BrokerAccount.client_options`).
        backoff: the reconnect delays.
        rng: the jitter's generator.
    """

    def __init__(self, *, host: str, port: int, options: dict[str, Any], backoff: Backoff,
                 rng: random.Random) -> None:
        self.host, self.port = host, port
        self._options = options
        self._backoff = backoff
        self._rng = rng

    def client(self) -> Any:
        """A new, unconnected client (an async context manager)."""
        import aiomqtt

        return aiomqtt.Client(hostname=self.host, port=self.port, keepalive=10,
                              **self._options)

    async def run(self, serve: Callable[[Any], Awaitable[bool]], *,
                  stopped: Callable[[], bool],
                  lost: Callable[[Exception, float], Awaitable[bool]]) -> None:
        """Connect and ``serve(client)`` until ``serve`` returns True or ``stopped()``.

        Args:
            serve: runs while connected; True: the owner is done.
            stopped: checked before each attempt.
            lost: told the error and the delay before the next attempt; it waits (or not)
                and returns False to give up.
        """
        import aiomqtt

        attempt = 0
        while not stopped():
            try:
                async with self.client() as client:
                    attempt = 0
                    if await serve(client):
                        return
            except aiomqtt.MqttError as exc:
                delay = self._backoff.delay(attempt, self._rng)
                attempt += 1
                if not await lost(exc, delay):
                    return


@dataclass(frozen=True, kw_only=True)
class BrokerAccount:
    """Who a client is to the broker, and how it trusts it: the fields shared by
    ``gcs.mqtt`` and ``sim.mqtt``.

    Attributes:
        client_id: the MQTT client identifier; None lets the client library choose.
        username: sent in CONNECT; None connects anonymously.
        password_file: a file whose first line is the password (needs ``username``).
        tls_ca: CA certificate (PEM) the broker's certificate must chain to; None: no TLS.
        tls_cert, tls_key: a client certificate and its key, for brokers that require one
            (both or neither; they need ``tls_ca``).
    """

    client_id: str | None = None
    username: str | None = None
    password_file: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def check_account(self, where: str) -> None:
        """Raises ConfigError, naming ``where``'s field, for fields that do not go together."""
        if self.username is not None and not self.username:
            raise ConfigError(f"{where}.username", "must not be empty")
        if self.password_file is not None and self.username is None:
            raise ConfigError(f"{where}.password_file", f"needs {where}.username")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError(f"{where}.tls_cert", "tls_cert and tls_key go together")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ConfigError(f"{where}.tls_ca", "a client certificate needs tls_ca")

    def client_options(self, where: str) -> dict[str, Any]:
        """Keyword arguments of ``aiomqtt.Client`` (besides host and port): the identifier,
        the username and the password read now, and the TLS parameters.

        Raises:
            ConfigError: naming ``where``'s field, when the password file cannot be read or
                a TLS file does not exist.
        """
        import aiomqtt

        for name in ("tls_ca", "tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ConfigError(f"{where}.{name}", f"{path} is not a readable file")
        tls = None
        if self.tls_ca is not None:
            tls = aiomqtt.TLSParameters(ca_certs=self.tls_ca, certfile=self.tls_cert,
                                        keyfile=self.tls_key)
        return {
            "identifier": self.client_id,
            "username": self.username,
            "password": read_password(self.password_file, f"{where}.password_file"),
            "tls_params": tls,
        }


def read_password(path: str | None, field: str) -> str | None:
    """The first line of the file ``path`` without its line ending, or None without a file.

    Raises:
        ConfigError: naming ``field``, when the file cannot be read.
    """
    if path is None:
        return None
    try:
        text = read_regular_text(path)
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ConfigError(field, f"cannot read {path}: {reason}") from None
    return text.split("\n", 1)[0].removesuffix("\r")


def check_topic_level(name: str, field: str, *, levels: bool) -> None:
    """Raise ConfigError (naming ``field``) unless ``name`` may stand in a topic that is
    published on or subscribed to as it is (MQTT 3.1.1 section 4.7): not empty, no wildcard
    ``+`` or ``#``, no NUL, not a ``$`` topic (the broker's own, section 4.7.2), at most
    60,000 bytes (room for the levels after it within MQTT's 65,535); with
    ``levels=False``, also a single level (no ``/``)."""
    if not name:
        raise ConfigError(field, "must not be empty")
    if "+" in name or "#" in name:
        raise ConfigError(field, f"{name!r}: a topic cannot hold the wildcards + and #")
    if "\0" in name:
        raise ConfigError(field, "must not contain NUL")
    if name.startswith("$"):
        raise ConfigError(field, f"{name!r}: topics starting with $ are the broker's")
    if not levels and "/" in name:
        raise ConfigError(field, f"{name!r}: must be a single topic level (no /) or +")
    if len(name.encode("utf-8", "surrogatepass")) > 60000:
        raise ConfigError(field, "is too long for an MQTT topic")
