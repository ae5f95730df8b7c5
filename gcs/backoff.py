"""Reconnect delays shared by every client that keeps a connection up: the MAVLink TCP and
serial links (gcs.mavlink.transport), the daemon's broker session and the simulator's
detection publisher (gcs.mqtt_client.MqttSession)."""

from __future__ import annotations

import random
from dataclasses import dataclass

__all__ = ["Backoff"]


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reconnect delays: exponential from ``initial_s``, capped at ``max_s``, jittered.

    Attempt n waits ``min(max_s, initial_s * multiplier**n) * (1 - jitter * u)``, u uniform
    in [0, 1), so peers that lost the same server do not return in lockstep.
    """

    initial_s: float = 0.5
    max_s: float = 10.0
    multiplier: float = 2.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if not 0 < self.initial_s <= self.max_s:
            raise ValueError("Backoff needs 0 < initial_s <= max_s")
        if self.multiplier < 1:
            raise ValueError("Backoff multiplier must be >= 1")
        if not 0 <= self.jitter <= 1:
            raise ValueError("Backoff jitter must be within [0, 1]")

    def delay(self, attempt: int, rng: random.Random) -> float:
        """Seconds to wait before reconnect attempt ``attempt`` (0-based)."""
        base = self.initial_s
        for _ in range(max(0, attempt)):
            base *= self.multiplier
            if base >= self.max_s:
                break
        return min(base, self.max_s) * (1.0 - self.jitter * rng.random())
