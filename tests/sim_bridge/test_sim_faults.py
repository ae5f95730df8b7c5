"""The fault schedule over real loopback UDP: links down in each direction, a paused simulator.

Windows are in simulated seconds; telemetry carries the simulated clock (time_boot_ms), so
what was sent inside a window is told from what was sent outside it without wall timing.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

from gcs.mavlink import dialect as M
from sim_bridge.faults import Fault, FaultKind, FaultSchedule, LinkDirection
from sim_bridge.simulator import SimConfig

from .conftest import SimHarness

Make = Callable[..., SimHarness]
GUIDED, LOITER = 15, 12
START, DURATION = 1.0, 5.0  # the link window, simulated s
SET_GUIDED = (M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
              0, 0, 0, 0, 0)


def _ms(h: SimHarness, sysid: int) -> list[int]:
    return [m.time_boot_ms for m in h.received
            if m.get_srcSystem() == sysid and m.get_type() == "GLOBAL_POSITION_INT"]


def _acks(h: SimHarness, sysid: int) -> list[Any]:
    return [m for m in h.received if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid]


def test_link_down_in_each_direction_and_both(harness: Make) -> None:
    faults = FaultSchedule(tuple(
        Fault(start=START, duration=DURATION, fault=FaultKind.LINK_DOWN, uav=i, direction=d)
        for i, d in enumerate((LinkDirection.DOWNLINK, LinkDirection.UPLINK,
                               LinkDirection.BOTH))))
    h = harness(SimConfig(n_uavs=3), faults=faults, speed=5.0)
    # Inside the window (sysid 2's downlink still reports the clock): a mode change to each.
    h.wait_for(lambda m: h.of("GLOBAL_POSITION_INT", 2)(m) and m.time_boot_ms >= 1500)
    dropped = h.sim.stats.dropped_link
    for sysid in (1, 2, 3):
        h.send(M.MAVLink_command_long_message(sysid, 1, *SET_GUIDED))
    h.wait_for(lambda m: h.of("GLOBAL_POSITION_INT", 2)(m) and m.time_boot_ms >= 7000)
    assert h.sim.stats.dropped_link == dropped + 2  # uplinks of sysid 2 and 3
    end_ms = round((START + DURATION) * 1000)
    for sysid, telemetry_in_window in ((1, False), (2, True), (3, False)):
        inside = [ms for ms in _ms(h, sysid) if 1000 <= ms < end_ms - 20]
        assert bool(inside) is telemetry_in_window, sysid
        assert any(ms < 1000 for ms in _ms(h, sysid)) and any(ms >= end_ms for ms in _ms(h, sysid))
    # Downlink only: obeyed, but its ACK was lost. Uplink down: never heard, never acked.
    assert not _acks(h, 1) and not _acks(h, 2) and not _acks(h, 3)
    assert h.wait_mode(GUIDED, sysid=1)
    for sysid in (2, 3):
        assert h.wait_for(h.of("HEARTBEAT", sysid)).custom_mode == LOITER
        # After the window, the same command is heard and acknowledged.
        assert h.set_mode(GUIDED, sysid=sysid) == M.MAV_RESULT_ACCEPTED
        assert h.wait_mode(GUIDED, sysid=sysid)


def test_pause_freezes_simulated_time_and_ignores_commands(harness: Make) -> None:
    pause_at, pause_s = 2.0, 1.0  # simulated s; wall s
    faults = FaultSchedule((Fault(start=pause_at, duration=pause_s, fault=FaultKind.PAUSE),))
    h = harness(SimConfig(n_uavs=1), faults=faults, speed=10.0)
    arrivals: list[tuple[float, int]] = []  # (wall clock, time_boot_ms) of GLOBAL_POSITION_INT

    def note(m: Any) -> bool:
        if h.of("GLOBAL_POSITION_INT")(m):
            arrivals.append((time.monotonic(), m.time_boot_ms))
        return h.of("GLOBAL_POSITION_INT")(m) and m.time_boot_ms >= 1700

    h.wait_for(note)  # the last report before the pause at 2 s
    time.sleep(0.3 * pause_s)  # well inside the pause
    h.sock.sendto(h.codec.encode(M.MAVLink_command_long_message(1, 1, *SET_GUIDED),
                                 now_us=h.now_us()), h.peer)
    h.wait_for(lambda m: note(m) and m.time_boot_ms >= 3000)
    # Simulated time stood still: no report is missing across the pause, and the gap
    # between the reports on either side of it is the pause itself in wall clock.
    (wall_a, ms_a), (wall_b, ms_b) = next(
        (a, b) for a, b in itertools.pairwise(arrivals) if a[1] < 2000 <= b[1])
    assert ms_b - ms_a <= 260  # one period of GLOBAL_POSITION_INT (4 Hz, on 20 ms ticks)
    assert wall_b - wall_a >= 0.8 * pause_s
    # The command that came during the pause was dropped: no ACK, mode unchanged.
    assert not _acks(h, 1)
    assert h.wait_for(h.of("HEARTBEAT")).custom_mode == LOITER
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert h.wait_mode(GUIDED)
