"""A full disk under the tlog does not stop guidance.

``persense sim`` and ``persense gcs`` run as two processes in lockstep; the daemon's tlog is
on a small tmpfs that a filler file leaves 32 KiB of, its status file elsewhere. The test
watches the status: the tlog's writes fail while steps go on being planned; then the filler
is deleted, and the writes resume. What could not be kept within ``gcs.tlog_buffer_bytes``
is counted as dropped, and nothing else is missing. The planner's side record, on the same
disk, follows the same discipline.
"""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path
from typing import Any

from gcs.flight_files import load_flight_record
from gcs.mavlink.tlog import read_tlog, tlog_segments
from gcs.plan_record import side_path
from sim_bridge.closed_loop_run import ClosedLoopSpec, run_closed_loop
from tests.conftest import fill_disk

DURATION = 200.0
BUFFER = 16 * 1024


def _status(path: Path) -> dict[str, Any] | None:
    try:
        doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc


def test_guidance_goes_on_while_the_tlog_disk_is_full_and_writing_resumes(
        small_tmpfs: Path, tmp_path: Path) -> None:
    filler = fill_disk(small_tmpfs, leave=32 * 1024)
    tlog = small_tmpfs / "gcs.tlog"
    config = tmp_path / "gcs.yaml"
    # Status 20 times a second, so that the test sees the outage while the lockstep run
    # goes (tens of steps a second).
    config.write_text(f"gcs:\n  tlog_buffer_bytes: {BUFFER}\n  mqtt: {{status_hz: 20}}\n",
                      encoding="utf-8")
    out = tmp_path / "run"
    spec = ClosedLoopSpec(seed=2, duration=DURATION, config=str(config),
                          extra_gcs=("--tlog", str(tlog)))
    seen: dict[str, Any] = {}

    async def watch(_port: int) -> None:
        status = out / "status.json"
        async with asyncio.timeout(60.0):
            while (doc := _status(status)) is None or doc["counters"]["tlog_write_errors"] == 0:
                await asyncio.sleep(0.01)
            seen["full"] = doc
            full_steps = doc["counters"]["steps"]
            # Guidance goes on: 20 more steps planned while the tlog cannot be written.
            while (doc := _status(status)) is None or doc["counters"]["steps"] < full_steps + 20:
                await asyncio.sleep(0.01)
            seen["still_full"] = doc
            filler.unlink()
            while (doc := _status(status)) is None or doc["tlog_error"] is not None:
                await asyncio.sleep(0.01)
            seen["resumed"] = doc

    result = asyncio.run(run_closed_loop(spec, out, timeout_s=180.0, during=watch))
    full, still = seen["full"], seen["still_full"]
    assert "No space left" in full["tlog_error"]
    assert still["tlog_error"] == full["tlog_error"]
    assert still["counters"]["steps"] >= full["counters"]["steps"] + 20
    assert still["counters"]["tlog_pending_bytes"] > 0
    final = result.final_status
    counters = final["counters"]
    assert counters["steps"] == round(DURATION) and result.gcs_rc == 0
    assert final["tlog_error"] is None and counters["tlog_write_errors"] > 0
    dropped = counters["tlog_records_dropped"]
    assert dropped > 0  # 20 steps of telemetry are more than the 16 KiB kept
    # Nothing is lost silently: what the file holds is every record but the dropped ones.
    log = (out / "gcs.log").read_text(encoding="utf-8")
    m = re.search(r"tlog \S+: (\d+) records, (\d+) of them dropped, (\d+) failed writes", log)
    assert m is not None, log
    total, dropped_at_exit = int(m.group(1)), int(m.group(2))
    assert dropped_at_exit == dropped
    records = [r for segment in tlog_segments(tlog) for r in read_tlog(segment)]
    assert len(records) == total - dropped
    # The records missing are one run of consecutive steps: the lockstep setpoints the
    # daemon sent (one SET_ATTITUDE_TARGET a step and UAV) miss only within one window,
    # and everything from the newest kept before the outage's end to the run's end is there.
    for sysid in (1, 2):
        ms = sorted({r.message.time_boot_ms for r in records
                     if r.message.get_type() == "SET_ATTITUDE_TARGET"
                     and r.message.get_srcSystem() == 255 and r.message.target_system == sysid})
        expected = list(range(0, round(DURATION) * 1000, 1000))
        missing = sorted(set(expected) - set(ms))
        assert missing, "the outage dropped setpoints"
        assert missing == list(range(missing[0], missing[-1] + 1000, 1000))
        assert ms[-1] == expected[-1]  # writing resumed to the end
        if sysid == 1:
            missing_1 = missing
    # The memory kept the newest BUFFER bytes: the records after the dropped ones, up to
    # the resumption, are at least that much but for one record. The drop is the longest
    # silence of the file's clock between the last setpoint kept before the missing ones
    # and the first after them (a loaded machine may stall the daemon longer elsewhere).
    setpoints = [i for i, r in enumerate(records)
                 if r.message.get_type() == "SET_ATTITUDE_TARGET"
                 and r.message.get_srcSystem() == 255 and r.message.target_system == 1]
    lo = max(i for i in setpoints if records[i].message.time_boot_ms < missing_1[0])
    hi = min(i for i in setpoints if records[i].message.time_boot_ms > missing_1[-1])
    gaps = [records[k + 1].t_us - records[k].t_us for k in range(lo, hi)]
    after = lo + gaps.index(max(gaps)) + 1
    t_back_us = seen["resumed"]["time_unix"] * 1e6
    kept = sum(len(r.message.get_msgbuf()) + 8 for r in records[after:] if r.t_us <= t_back_us)
    assert kept >= BUFFER - 300

    # The side record shared the full disk: its writes failed and were counted while
    # guidance went on, it resumed, and the steps it holds are all but the dropped ones,
    # whole records (the one the disk cut completed first), the missing ones consecutive.
    assert still["counters"]["plan_record_write_errors"] > 0
    assert still["plan_record_error"] is not None and "No space left" in still[
        "plan_record_error"]
    assert final["plan_record_error"] is None
    plan_dropped = counters["plan_records_dropped"]
    assert plan_dropped > 0  # 20 steps of plan records are more than the 16 KiB kept
    assert side_path(tlog).exists()
    replay = load_flight_record(tlog)
    assert replay.skipped == 0 and replay.header is not None
    step_ts = [s.plan["t"] for s in replay.steps if s.plan is not None]
    assert len(replay.steps) == counters["steps"] - plan_dropped
    gaps = sorted(set(range(round(DURATION))) - {round(t) for t in step_ts})
    assert gaps == list(range(gaps[0], gaps[-1] + 1)) and len(gaps) == plan_dropped
    m = re.search(r"plan record \S+: (\d+) steps \(\d+ bytes\), (\d+) records dropped", log)
    assert m is not None and (int(m.group(1)), int(m.group(2))) == (counters["steps"],
                                                                    plan_dropped)
