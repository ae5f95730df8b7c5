"""JSON objects whose keys come once.

RFC 8259 section 4: "The names within an object SHOULD be unique", and readers disagree on
which of two wins (Python's ``json`` keeps the last silently). Every JSON persense reads from
outside (maps, MQTT payloads, initial behavioural records) is parsed with :func:`unique_keys`,
so a key given twice is refused, as the configuration loader refuses it in YAML.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DuplicateKeyError", "unique_keys"]


class DuplicateKeyError(ValueError):
    """A JSON object gives ``key`` twice; ``keys`` are the object's keys, in order."""

    def __init__(self, key: str, keys: list[str]) -> None:
        super().__init__(key)
        self.key = key
        self.keys = keys

    def __str__(self) -> str:
        return f"duplicate key {self.key[:40]!r} in one object"


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``json.loads``' ``object_pairs_hook``: the object, unless a key comes twice.

    Raises:
        DuplicateKeyError: the first key given twice.
    """
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise DuplicateKeyError(key, [k for k, _ in pairs])
        obj[key] = value
    return obj
