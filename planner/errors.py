"""The planner's exception tree: one root, shallow, each error carries its data."""

from __future__ import annotations

__all__ = ["ConfigError", "MapError", "PlannerError"]


class PlannerError(Exception):
    """Root of every error raised by :mod:`planner`."""


class MapError(PlannerError, ValueError):
    """A city map is invalid. ``element`` names the offending part (``segments[12]``)."""

    def __init__(self, element: str, reason: str) -> None:
        super().__init__(element, reason)
        self.element = element
        self.reason = reason

    def __str__(self) -> str:
        return f"invalid map: {self.element}: {self.reason}"


class ConfigError(PlannerError, ValueError):
    """A configuration value is invalid. ``field`` is its dotted path (``guidance.w1``)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(field, reason)
        self.field = field
        self.reason = reason

    def __str__(self) -> str:
        return f"invalid configuration: {self.field}: {self.reason}"
