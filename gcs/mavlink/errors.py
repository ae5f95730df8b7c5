"""Errors raised by the MAVLink stack; every one derives from :class:`MavlinkError`.

Packets that fail to parse or to authenticate are not errors: the codec reports them as
:class:`~gcs.mavlink.events.PacketRejected` events and counts them, because garbage on a
radio link is normal operation, not an exceptional condition.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as dialect

__all__ = [
    "CommandFailed",
    "CommandInFlight",
    "CommandTimeout",
    "EncodeError",
    "LinkClosed",
    "LinkUrlError",
    "MavlinkError",
    "SigningKeyError",
    "command_name",
    "result_name",
]


def command_name(command: int) -> str:
    """The MAV_CMD enum name of ``command``, or ``MAV_CMD <n>`` if the dialect lacks it."""
    entry = dialect.enums["MAV_CMD"].get(command)
    return str(entry.name) if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    """The MAV_RESULT enum name of ``result``, or ``MAV_RESULT <n>`` if the dialect lacks it."""
    entry = dialect.enums["MAV_RESULT"].get(result)
    return str(entry.name) if entry is not None else f"MAV_RESULT {result}"


class MavlinkError(Exception):
    """Root of every error raised by :mod:`gcs.mavlink`."""


class LinkUrlError(MavlinkError, ValueError):
    """A link URL (``udpin:0.0.0.0:14550``, ``/dev/ttyUSB0,57600`` ...) is malformed."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(url, reason)
        self.url = url
        self.reason = reason

    def __str__(self) -> str:
        return f"bad MAVLink link URL {self.url!r}: {self.reason}"


class SigningKeyError(MavlinkError, ValueError):
    """A signing key or key file is unusable (wrong length, empty passphrase...)."""


class EncodeError(MavlinkError, ValueError):
    """A message could not be packed (a field value does not fit its wire type)."""

    def __init__(self, message_type: str, reason: str) -> None:
        super().__init__(message_type, reason)
        self.message_type = message_type
        self.reason = reason

    def __str__(self) -> str:
        return f"cannot encode {self.message_type}: {self.reason}"


class LinkClosed(MavlinkError, ConnectionError):
    """The link was used after it was closed."""


class CommandInFlight(MavlinkError):
    """A command with the same (target system, target component, command) awaits its ACK.

    The MAVLink command protocol identifies an ACK only by its command id and sender, so two
    identical commands in flight to the same component cannot be told apart.
    """

    def __init__(self, command: int, target_system: int, target_component: int) -> None:
        super().__init__(command, target_system, target_component)
        self.command = command
        self.target_system = target_system
        self.target_component = target_component

    def __str__(self) -> str:
        return (
            f"{command_name(self.command)} ({self.command}) to "
            f"{self.target_system}/{self.target_component} is already awaiting its COMMAND_ACK"
        )


class CommandFailed(MavlinkError):
    """A COMMAND_LONG / COMMAND_INT was answered with a MAV_RESULT other than ACCEPTED."""

    def __init__(
        self,
        command: int,
        result: int,
        *,
        target_system: int,
        target_component: int,
        result_param2: int = 0,
    ) -> None:
        super().__init__(command, result, target_system, target_component)
        self.command = command
        self.result = result
        self.target_system = target_system
        self.target_component = target_component
        self.result_param2 = result_param2

    @property
    def command_name(self) -> str:
        return command_name(self.command)

    @property
    def result_name(self) -> str:
        return result_name(self.result)

    def __str__(self) -> str:
        text = (
            f"{self.command_name} ({self.command}) to "
            f"{self.target_system}/{self.target_component} failed: "
            f"{self.result_name} ({self.result})"
        )
        if self.result_param2:
            text += f", result_param2={self.result_param2}"
        return text


class CommandTimeout(MavlinkError, TimeoutError):
    """No final COMMAND_ACK arrived after every retransmission of a command."""

    def __init__(
        self, command: int, *, target_system: int, target_component: int, attempts: int
    ) -> None:
        super().__init__(command, target_system, target_component, attempts)
        self.command = command
        self.target_system = target_system
        self.target_component = target_component
        self.attempts = attempts

    @property
    def command_name(self) -> str:
        return command_name(self.command)

    def __str__(self) -> str:
        return (
            f"{self.command_name} ({self.command}) to "
            f"{self.target_system}/{self.target_component}: no COMMAND_ACK after "
            f"{self.attempts} attempt{'s' if self.attempts != 1 else ''}"
        )
