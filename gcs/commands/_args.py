"""Argument parsers shared by the subcommands."""

from __future__ import annotations

from planner.errors import ConfigError

__all__ = ["host_port"]


def host_port(text: str, *, option: str = "--mqtt") -> tuple[str, int]:
    """Parse ``HOST:PORT`` (HOST defaults to 127.0.0.1); errors name the option."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(option, f"{text!r} is not HOST:PORT with a port in 1..65535")
    return host or "127.0.0.1", int(port)
