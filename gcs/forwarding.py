"""Forwarding to other ground stations (``gcs.forward``): MAVLink routing, sans-I/O.

An operator on one telemetry radio runs QGroundControl or MAVProxy beside the daemon, as
MAVProxy's ``--out`` allows: every frame heard from a vehicle goes to every forward peer,
and a peer's frames go on to the vehicle links by the MAVLink routing rules
(https://mavlink.io/en/guide/routing.html). This module decides where a peer's frame goes,
or why it goes nowhere; the shell (:mod:`gcs.daemon`) moves the bytes, unchanged.

A peer is another ground station that an attacker may hold, so what it may send on is
bounded: not with the daemon's own system id (its frames would pass for the daemon's), not
with the id of a system heard on a vehicle link (they would pass for a vehicle's), only to a
system heard on a vehicle link or to all (broadcast), and at most ``rate`` frames a second
(a burst of one second's worth), so that a flood cannot fill the vehicles' uplink and push
out the daemon's own setpoints. What is refused is counted by reason.
"""

from __future__ import annotations

import enum
from collections import Counter
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ForwardRefusal",
    "ForwardRouter",
    "Refused",
    "Routed",
]


class ForwardRefusal(enum.StrEnum):
    """Why a forward peer's frame was not sent on to the vehicles."""

    OWN_SYSTEM_ID = "own_system_id"
    """Sent with the daemon's system id (255): on the vehicle link it would pass for the
    daemon's own stream. QGroundControl's default id is 255: give it another (254)."""
    VEHICLE_SYSTEM_ID = "vehicle_system_id"
    """Sent with the id of a system heard on a vehicle link: it would pass for that one."""
    UNKNOWN_TARGET = "unknown_target"
    """Addressed (``target_system``) to a system heard on no vehicle link."""
    RATE_LIMITED = "rate_limited"
    """Beyond the forward link's ``forward_rate``."""


@dataclass(frozen=True, slots=True)
class Routed:
    """Send the frame, unchanged, on these vehicle links (``target_system`` 0: to every
    peer of each, else to where that system was heard)."""

    links: tuple[int, ...]
    target_system: int


@dataclass(frozen=True, slots=True)
class Refused:
    """The frame goes nowhere; ``detail`` names it and its source for the log."""

    reason: ForwardRefusal
    detail: str


class _TokenBucket:
    """At most ``rate`` frames a second, ``rate`` of them at once (time given, not read)."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self.tokens = rate
        self.last: float | None = None

    def take(self, now: float) -> bool:
        if self.last is not None and now > self.last:
            self.tokens = min(self.rate, self.tokens + (now - self.last) * self.rate)
        self.last = now if self.last is None else max(self.last, now)
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class ForwardRouter:
    """Where the vehicles' frames and the forward peers' frames go.

    Args:
        peers: the number of forward links (indices 0..peers-1).
        vehicle_links: the number of vehicle links (indices 0..vehicle_links-1).
        rate: frames per second each forward link may send on (``gcs.forward_rate``).
        own_system_id: the daemon's MAVLink system id.

    Attributes:
        packets_out: vehicle frames sent to the peers (one per peer reached).
        packets_in: peer frames sent on to the vehicles.
        refused: peer frames refused here, by :class:`ForwardRefusal` (the shell adds the
            codec's rejections and the frames dropped from a full queue).
    """

    def __init__(self, *, peers: int, vehicle_links: int, rate: float,
                 own_system_id: int = 255) -> None:
        self.own_system_id = own_system_id
        self.vehicle_links = vehicle_links
        self._buckets = [_TokenBucket(rate) for _ in range(peers)]
        # MAVLink routing: system id -> the vehicle link it was last heard on.
        self._heard: dict[int, int] = {}
        self.packets_out = 0
        self.packets_in = 0
        self.refused: Counter[str] = Counter()

    def vehicle_heard(self, system_id: int, link: int) -> None:
        """A frame from ``system_id`` was accepted on vehicle link ``link``."""
        self._heard[system_id] = link

    def sent_to_peers(self, n: int) -> None:
        """A vehicle frame reached ``n`` peers."""
        self.packets_out += n

    def from_peer(self, peer: int, msg: Any, *, now: float) -> Routed | Refused:
        """Where forward link ``peer``'s decoded message ``msg`` goes, at shell time ``now``, s.

        MAVLink routing (mavlink.io guide "Routing"): a message whose ``target_system`` is
        0 or absent is a broadcast, to every vehicle link; one addressed to a system goes
        only to the link that system was heard on, and nowhere when it was never heard.
        """
        source = int(msg.get_srcSystem())
        name = msg.get_type()
        detail = f"{name} from {source}/{int(msg.get_srcComponent())}"
        if source == self.own_system_id:
            return self._refuse(ForwardRefusal.OWN_SYSTEM_ID, detail)
        if source in self._heard:
            return self._refuse(ForwardRefusal.VEHICLE_SYSTEM_ID, detail)
        target = int(getattr(msg, "target_system", 0) or 0)
        if target:
            link = self._heard.get(target)
            if link is None:
                return self._refuse(ForwardRefusal.UNKNOWN_TARGET, f"{detail} to {target}")
            links: tuple[int, ...] = (link,)
        else:
            links = tuple(range(self.vehicle_links))
        if not self._buckets[peer].take(now):
            return self._refuse(ForwardRefusal.RATE_LIMITED, detail)
        self.packets_in += 1
        return Routed(links, target)

    def _refuse(self, reason: ForwardRefusal, detail: str) -> Refused:
        self.refused[str(reason)] += 1
        return Refused(reason, detail)
