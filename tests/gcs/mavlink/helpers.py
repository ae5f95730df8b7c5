"""Messages and codecs shared by the MAVLink tests."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.events import Event, MessageReceived, PacketRejected

NOW_US = 1_700_000_000_000_000
"""2023-11-14T22:13:20Z, Unix microseconds: the wall time the tests pretend it is."""


def heartbeat(custom_mode: int = 0) -> Any:
    """A fixed-wing ArduPilot HEARTBEAT (MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_ARDUPILOTMEGA)."""
    return dialect.MAVLink_heartbeat_message(
        type=dialect.MAV_TYPE_FIXED_WING,
        autopilot=dialect.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode=dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        custom_mode=custom_mode,
        system_status=dialect.MAV_STATE_ACTIVE,
        mavlink_version=3,
    )


def global_position(lat_e7: int, lon_e7: int, time_boot_ms: int = 1000) -> Any:
    """GLOBAL_POSITION_INT at a position, 100 m up, heading north."""
    return dialect.MAVLink_global_position_int_message(
        time_boot_ms=time_boot_ms,
        lat=lat_e7,
        lon=lon_e7,
        alt=100_000,
        relative_alt=100_000,
        vx=0,
        vy=0,
        vz=0,
        hdg=0,
    )


def vehicle_codec(**kwargs: Any) -> MavlinkCodec:
    """A codec speaking as an autopilot (system 1, component 1)."""
    return MavlinkCodec(system_id=1, component_id=1, **kwargs)


def messages(events: list[Event]) -> list[Any]:
    return [e.msg for e in events if isinstance(e, MessageReceived)]


def rejections(events: list[Event]) -> list[PacketRejected]:
    return [e for e in events if isinstance(e, PacketRejected)]
