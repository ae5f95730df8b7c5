"""Command-protocol bookkeeping (pure) and the errors it leads to."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.commands import (
    CommandKey,
    Expired,
    PendingCommands,
    Resend,
    RetryPolicy,
    Wait,
)
from gcs.mavlink.errors import CommandFailed, CommandInFlight, CommandTimeout, MavlinkError
from gcs.mavlink.events import MessageReceived

from .helpers import NOW_US

ARM = int(dialect.MAV_CMD_COMPONENT_ARM_DISARM)
ACCEPTED = int(dialect.MAV_RESULT_ACCEPTED)
DENIED = int(dialect.MAV_RESULT_DENIED)
IN_PROGRESS = int(dialect.MAV_RESULT_IN_PROGRESS)
POLICY = RetryPolicy(timeout_us=100, attempts=3, progress_timeout_us=1_000)
KEY = CommandKey(1, 1, ARM)


def ack(
    result: int,
    *,
    source: tuple[int, int] = (1, 1),
    command: int = ARM,
    target: tuple[int, int] = (255, 190),
) -> Any:
    """A COMMAND_ACK as the GCS decodes it off the wire, sent by ``source``."""
    vehicle = MavlinkCodec(system_id=source[0], component_id=source[1])
    gcs = MavlinkCodec()
    message = dialect.MAVLink_command_ack_message(command, result, 0, 0, *target)
    gcs.receive_data(vehicle.encode(message, now_us=NOW_US), now_us=NOW_US)
    [event] = gcs.events_received()
    assert isinstance(event, MessageReceived)
    return event.msg


def pending(key: CommandKey = KEY) -> PendingCommands:
    commands = PendingCommands(system_id=255, component_id=190)
    commands.start(key, now_us=0, policy=POLICY)
    return commands


def test_waits_then_resends_with_rising_confirmation_then_expires() -> None:
    commands = pending()
    assert commands.poll(KEY, now_us=99) == Wait(100)
    assert commands.poll(KEY, now_us=100) == Resend(confirmation=1)
    assert commands.poll(KEY, now_us=150) == Wait(200)
    assert commands.poll(KEY, now_us=250) == Resend(confirmation=2)
    assert commands.poll(KEY, now_us=350) == Expired(attempts=3)


def test_single_attempt_policy_expires_without_resending() -> None:
    commands = PendingCommands(system_id=255, component_id=190)
    commands.start(KEY, now_us=0, policy=RetryPolicy(timeout_us=10, attempts=1))
    assert commands.poll(KEY, now_us=10) == Expired(attempts=1)


def test_final_ack_from_the_target_matches() -> None:
    commands = pending()
    matched = commands.on_ack(ack(DENIED), now_us=50)
    assert matched is not None
    assert (matched.key, matched.result, matched.final) == (KEY, DENIED, True)
    assert matched.message.get_type() == "COMMAND_ACK"


@pytest.mark.parametrize(
    "unrelated",
    [
        {"source": (2, 1)},  # another vehicle
        {"source": (1, 100)},  # another component (a camera)
        {"command": int(dialect.MAV_CMD_DO_SET_MODE)},
        {"target": (200, 190)},  # answers another ground station
        {"target": (255, 1)},  # answers another component of ours
    ],
)
def test_unrelated_acks_match_nothing(unrelated: dict[str, Any]) -> None:
    assert pending().on_ack(ack(ACCEPTED, **unrelated), now_us=50) is None


def test_ack_without_target_fields_still_matches() -> None:
    # Older autopilots leave the MAVLink 2 extension fields target_system/component at 0.
    assert pending().on_ack(ack(ACCEPTED, target=(0, 0)), now_us=50) is not None


def test_command_to_every_component_is_answered_by_one() -> None:
    key = CommandKey(1, 0, ARM)
    matched = pending(key).on_ack(ack(ACCEPTED, source=(1, 1)), now_us=50)
    assert matched is not None and matched.key == key


def test_in_progress_stops_resending_and_extends_the_wait() -> None:
    commands = pending()
    progress = commands.on_ack(ack(IN_PROGRESS), now_us=50)
    assert progress is not None and progress.final is False
    assert commands.poll(KEY, now_us=500) == Wait(1_050)
    assert commands.poll(KEY, now_us=1_050) == Expired(attempts=1)


def test_same_command_to_same_component_cannot_be_in_flight_twice() -> None:
    commands = pending()
    with pytest.raises(CommandInFlight, match="MAV_CMD_COMPONENT_ARM_DISARM"):
        commands.start(KEY, now_us=10, policy=POLICY)
    commands.finish(KEY)
    commands.start(KEY, now_us=10, policy=POLICY)
    assert KEY in commands and len(commands) == 1


def test_policy_validation() -> None:
    with pytest.raises(ValueError, match="attempts"):
        RetryPolicy(attempts=0)
    with pytest.raises(ValueError, match="positive"):
        RetryPolicy(timeout_us=0)


def test_command_failed_names_command_target_and_result() -> None:
    error = CommandFailed(ARM, DENIED, target_system=1, target_component=1)
    assert isinstance(error, MavlinkError)
    assert str(error) == (
        "MAV_CMD_COMPONENT_ARM_DISARM (400) to 1/1 failed: MAV_RESULT_DENIED (2)"
    )
    assert (error.command_name, error.result_name) == (
        "MAV_CMD_COMPONENT_ARM_DISARM",
        "MAV_RESULT_DENIED",
    )


def test_command_failed_with_an_id_unknown_to_the_dialect() -> None:
    error = CommandFailed(65000, 77, target_system=1, target_component=1, result_param2=3)
    assert str(error) == "MAV_CMD 65000 (65000) to 1/1 failed: MAV_RESULT 77 (77), result_param2=3"


def test_command_timeout_is_a_timeout_error_that_counts_attempts() -> None:
    error = CommandTimeout(ARM, target_system=1, target_component=1, attempts=3)
    assert isinstance(error, TimeoutError)
    assert str(error) == (
        "MAV_CMD_COMPONENT_ARM_DISARM (400) to 1/1: no COMMAND_ACK after 3 attempts"
    )
