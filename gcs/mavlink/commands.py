"""Bookkeeping of the MAVLink command protocol (COMMAND_LONG / COMMAND_INT -> COMMAND_ACK).

Pure: the caller passes every time as ``now_us`` from a monotonic clock, sends what
:meth:`PendingCommands.poll` asks for, and owns whatever waits for the answer (the asyncio
layer keeps a ``dict[CommandKey, Future]``).

Rules followed (MAVLink devguide, "Command Protocol"):

- a command is identified by (target system, target component, command id); its
  COMMAND_ACK comes *from* that system/component and names the command id;
- unanswered commands are resent after a timeout, COMMAND_LONG with ``confirmation``
  incremented (0 for the first transmission);
- MAV_RESULT_IN_PROGRESS is not final: the sender stops resending and waits for the final
  ACK, each progress ACK extending the wait;
- a COMMAND_ACK whose ``target_system`` / ``target_component`` name another station is not
  ours (0 means unspecified, as older autopilots send).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.errors import CommandInFlight

__all__ = [
    "CommandAck",
    "CommandDue",
    "CommandKey",
    "Expired",
    "PendingCommands",
    "Resend",
    "RetryPolicy",
    "Wait",
    "command_params",
]

_IN_PROGRESS = int(dialect.MAV_RESULT_IN_PROGRESS)


@dataclass(frozen=True, slots=True)
class CommandKey:
    """What a COMMAND_ACK is matched on."""

    target_system: int
    target_component: int
    command: int


@dataclass(frozen=True, slots=True)
class RetryPolicy:
    """How long to wait for a COMMAND_ACK, and how often to send.

    Attributes:
        timeout_us: wait per transmission before resending, µs.
        attempts: transmissions in all (the first one included), >= 1.
        progress_timeout_us: after a MAV_RESULT_IN_PROGRESS ACK, how long to wait for the
            next ACK, µs.
    """

    timeout_us: int = 1_000_000
    attempts: int = 3
    progress_timeout_us: int = 30_000_000

    def __post_init__(self) -> None:
        if self.timeout_us <= 0 or self.progress_timeout_us <= 0:
            raise ValueError("command timeouts must be positive")
        if self.attempts < 1:
            raise ValueError(f"attempts must be >= 1, got {self.attempts}")


@dataclass(frozen=True, slots=True)
class Resend:
    """Send the command again; for COMMAND_LONG set ``confirmation`` to this value."""

    confirmation: int


@dataclass(frozen=True, slots=True)
class Wait:
    """Nothing to do before ``deadline_us`` unless an ACK arrives."""

    deadline_us: int


@dataclass(frozen=True, slots=True)
class Expired:
    """No final ACK: give up after ``attempts`` transmissions."""

    attempts: int


CommandDue: TypeAlias = Resend | Wait | Expired


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK matched to a pending command.

    Attributes:
        key: the command it answers.
        result: MAV_RESULT value.
        final: False for MAV_RESULT_IN_PROGRESS.
        progress: percentage for IN_PROGRESS (255 = unknown), else as sent.
        result_param2: command-specific detail, e.g. the failing parameter.
        message: the COMMAND_ACK message itself.
    """

    key: CommandKey
    result: int
    final: bool
    progress: int
    result_param2: int
    message: Any


@dataclass(slots=True)
class _Pending:
    policy: RetryPolicy
    sent: int
    deadline_us: int
    in_progress: bool = False


class PendingCommands:
    """Commands awaiting their COMMAND_ACK.

    Args:
        system_id: our system id; ACKs addressed to another system are ignored.
        component_id: our component id; ACKs addressed to another component are ignored.
    """

    def __init__(self, *, system_id: int, component_id: int) -> None:
        self._system_id = system_id
        self._component_id = component_id
        self._pending: dict[CommandKey, _Pending] = {}

    def __contains__(self, key: object) -> bool:
        return key in self._pending

    def __len__(self) -> int:
        return len(self._pending)

    def start(self, key: CommandKey, *, now_us: int, policy: RetryPolicy) -> None:
        """Record the first transmission of ``key``, made at ``now_us``.

        Raises:
            CommandInFlight: the same command to the same component is still pending.
        """
        if key in self._pending:
            raise CommandInFlight(key.command, key.target_system, key.target_component)
        self._pending[key] = _Pending(policy, sent=1, deadline_us=now_us + policy.timeout_us)

    def poll(self, key: CommandKey, *, now_us: int) -> CommandDue:
        """What to do about ``key`` at ``now_us``. A :class:`Resend` counts as sent.

        Raises:
            KeyError: ``key`` is not pending.
        """
        entry = self._pending[key]
        if now_us < entry.deadline_us:
            return Wait(entry.deadline_us)
        if entry.in_progress or entry.sent >= entry.policy.attempts:
            return Expired(entry.sent)
        entry.sent += 1
        entry.deadline_us = now_us + entry.policy.timeout_us
        return Resend(confirmation=min(entry.sent - 1, 255))

    def on_ack(self, msg: Any, *, now_us: int) -> CommandAck | None:
        """Match a COMMAND_ACK; None if no pending command is answered by it.

        A final ACK leaves the command pending until :meth:`finish`; an IN_PROGRESS one
        stops retransmission and extends the deadline by ``progress_timeout_us``.
        """
        target_system = int(getattr(msg, "target_system", 0))
        target_component = int(getattr(msg, "target_component", 0))
        if target_system not in (0, self._system_id):
            return None
        if target_component not in (0, self._component_id):
            return None
        command = int(msg.command)
        source = msg.get_srcSystem()
        key = CommandKey(source, msg.get_srcComponent(), command)
        if key not in self._pending:
            key = CommandKey(source, 0, command)  # sent to every component of the system
            if key not in self._pending:
                return None
        entry = self._pending[key]
        result = int(msg.result)
        final = result != _IN_PROGRESS
        if not final:
            entry.in_progress = True
            entry.deadline_us = now_us + entry.policy.progress_timeout_us
        return CommandAck(
            key=key,
            result=result,
            final=final,
            progress=int(getattr(msg, "progress", 0)),
            result_param2=int(getattr(msg, "result_param2", 0)),
            message=msg,
        )

    def finish(self, key: CommandKey) -> None:
        """Forget ``key`` (answered, expired or abandoned). Unknown keys are ignored."""
        self._pending.pop(key, None)


def command_params(params: Sequence[float], count: int) -> list[float]:
    """``params`` as the ``count`` float parameters of COMMAND_LONG (7) or COMMAND_INT (4):
    the missing ones are 0.

    Raises:
        ValueError: more parameters than the message has.
    """
    if len(params) > count:
        raise ValueError(f"at most {count} command parameters, got {len(params)}")
    return [float(p) for p in params] + [0.0] * (count - len(params))
