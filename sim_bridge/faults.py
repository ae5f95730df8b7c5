"""The fault schedule of ``persense sim --faults FILE``: reproducible fault injection.

A YAML file with a ``faults`` list; each entry has a start time and a duration (simulated
seconds), a UAV (index 0..N-1, the truth log's ``uavI``; its MAVLink sysid is I+1) and a
fault::

    faults:
      - {start: 10, duration: 5, uav: 0, fault: camera_off}
      - {start: 20, duration: 3, uav: 1, fault: link_down, direction: both}
      - {start: 30, duration: 4, uav: 0, fault: unresponsive}
      - {start: 40, duration: 2, fault: pause}

``link_down`` takes ``direction``: ``uplink`` (ground to vehicle), ``downlink`` (vehicle to
ground) or ``both`` (default). ``pause`` freezes the whole simulator (no ``uav``) for
``duration`` seconds of wall clock. Parsing is pure; the shell reads the file.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.errors import ConfigError

__all__ = ["Fault", "FaultKind", "FaultSchedule", "LinkDirection", "load_fault_schedule"]


class FaultKind(enum.StrEnum):
    CAMERA_OFF = "camera_off"
    LINK_DOWN = "link_down"
    UNRESPONSIVE = "unresponsive"
    PAUSE = "pause"


class LinkDirection(enum.StrEnum):
    UPLINK = "uplink"
    DOWNLINK = "downlink"
    BOTH = "both"


@dataclass(frozen=True, kw_only=True)
class Fault:
    """One scheduled fault: active for ``start <= t < start + duration``."""

    start: float
    duration: float
    fault: FaultKind
    uav: int | None = None
    direction: LinkDirection = LinkDirection.BOTH

    def active(self, t: float) -> bool:
        return self.start <= t < self.start + self.duration


@dataclass(frozen=True)
class FaultSchedule:
    faults: tuple[Fault, ...] = ()

    def camera_off(self, uav: int, t: float) -> bool:
        return self._any(FaultKind.CAMERA_OFF, uav, t)

    def unresponsive(self, uav: int, t: float) -> bool:
        return self._any(FaultKind.UNRESPONSIVE, uav, t)

    def link_down(self, uav: int, direction: LinkDirection, t: float) -> bool:
        """True if ``uav``'s link is down in ``direction`` (UPLINK or DOWNLINK) at ``t``."""
        return any(
            f.fault is FaultKind.LINK_DOWN and f.uav == uav and f.active(t)
            and f.direction in (direction, LinkDirection.BOTH)
            for f in self.faults
        )

    def pause_starting(self, t0: float, t1: float) -> Fault | None:
        """The first pause whose start lies in [t0, t1), if any."""
        for f in self.faults:
            if f.fault is FaultKind.PAUSE and t0 <= f.start < t1:
                return f
        return None

    def _any(self, kind: FaultKind, uav: int, t: float) -> bool:
        return any(f.fault is kind and f.uav == uav and f.active(t) for f in self.faults)


def parse_fault_schedule(raw: Any, *, n_uavs: int, where: str = "faults") -> FaultSchedule:
    """Validate a parsed YAML document into a :class:`FaultSchedule`.

    Raises:
        ConfigError: naming the entry and the field that is wrong.
    """
    if raw is None:
        return FaultSchedule()
    if not isinstance(raw, dict) or not isinstance(raw.get("faults", []), list):
        raise ConfigError(where, "must be a mapping with a 'faults' list")
    out = []
    for i, entry in enumerate(raw.get("faults") or []):
        at = f"{where}.faults[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(at, "must be a mapping")
        unknown = set(entry) - {"start", "duration", "uav", "fault", "direction"}
        if unknown:
            raise ConfigError(f"{at}.{sorted(unknown)[0]}", "unknown field")
        try:
            kind = FaultKind(str(entry.get("fault")))
        except ValueError:
            raise ConfigError(f"{at}.fault", f"one of {[k.value for k in FaultKind]}") from None
        try:
            start = float(entry["start"])
            duration = float(entry["duration"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError(at, "needs numeric 'start' and 'duration'") from None
        if not (math.isfinite(start) and start >= 0):
            raise ConfigError(f"{at}.start", f"must be a finite number >= 0, not {start}")
        if not (math.isfinite(duration) and duration > 0):
            raise ConfigError(f"{at}.duration", f"must be a finite number > 0, not {duration}")
        uav = entry.get("uav")
        if kind is FaultKind.PAUSE:
            if uav is not None:
                raise ConfigError(f"{at}.uav", "a pause stops the whole simulator")
        elif not isinstance(uav, int) or not 0 <= uav < n_uavs:
            raise ConfigError(f"{at}.uav", f"must be a UAV index 0..{n_uavs - 1}")
        try:
            direction = LinkDirection(entry.get("direction", "both"))
        except ValueError:
            raise ConfigError(f"{at}.direction", "uplink, downlink or both") from None
        if "direction" in entry and kind is not FaultKind.LINK_DOWN:
            raise ConfigError(f"{at}.direction", "only link_down has a direction")
        out.append(Fault(start=start, duration=duration, fault=kind, uav=uav,
                         direction=direction))
    return FaultSchedule(tuple(out))


def load_fault_schedule(path: str | Path, *, n_uavs: int) -> FaultSchedule:
    """Read and validate a fault schedule file (shell side), with the configuration
    loader's bounds (a regular file of at most 1 MB, no duplicate key, no alias bomb)."""
    # Imported here: gcs.settings imports this package.
    from gcs.settings import MAX_CONFIG_BYTES, parse_yaml, read_text_file

    text = read_text_file(path, limit=MAX_CONFIG_BYTES, error=ConfigError, name=str(path))
    try:
        raw = parse_yaml(text)
    except ValueError as exc:
        raise ConfigError(str(path), str(exc)) from None
    return parse_fault_schedule(raw, n_uavs=n_uavs, where=str(path))
