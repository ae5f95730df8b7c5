"""The flight record's reader on bytes: a tlog made frame by frame and its side record.

Every frame is packed by pymavlink as a vehicle or a ground station sends it; the side
record is what :class:`gcs.plan_record.PlanRecordWriter` writes. Damaged inputs are cut or
flipped from these.
"""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.flight_files import load_flight_record
from gcs.flight_record import FlightRecord, FlightRecordError, summary
from gcs.plan_record import PlanRecordWriter, encode_record, header_record, side_path
from gcs.settings import load_map, load_settings
from planner.citymap import CityMap
from planner.mapformat import map_from_dict, map_to_dict

T0 = 1_700_000_000.0  # the flight's Unix start, s
SETTINGS = load_settings(None)
CITY = load_map(SETTINGS.map)


def _pack(msg: Any, sysid: int) -> bytes:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1 if sysid != 255 else 190)
    return bytes(msg.pack(mav))


def _stamp(t: float, frame: bytes) -> bytes:
    return struct.pack(">Q", round(t * 1e6)) + frame


def _flight(city: CityMap = CITY, seconds: int = 10) -> tuple[bytes, list[tuple[float, float]]]:
    """A tlog of UAV 1 flying east at 20 m/s from (-100, 50), one report a second, seen by its
    camera at odd seconds, guided by the ground station 255; the UAV's positions."""
    out = [_stamp(T0, _pack(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                         0, 0, M.MAV_STATE_ACTIVE, 3), 255))]
    truth = []
    for k in range(seconds):
        t = T0 + 0.1 + k
        x, y = -100.0 + 20.0 * k, 50.0
        truth.append((x, y))
        lat, lon, _ = city.origin.to_geodetic(x, y, 0.0)
        out.append(_stamp(t, _pack(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            15 if k < 6 else 12, M.MAV_STATE_ACTIVE, 3), 1)))
        out.append(_stamp(t + 0.01, _pack(M.MAVLink_global_position_int_message(
            k * 1000, round(float(lat) * 1e7), round(float(lon) * 1e7), 100_000, 100_000,
            0, 2000, 0, 9000), 1)))
        out.append(_stamp(t + 0.02, _pack(M.MAVLink_attitude_message(
            k * 1000, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0), 1)))
        if k % 2:
            tlat, tlon, _ = city.origin.to_geodetic(x + 30.0, y - 40.0, 0.0)
            out.append(_stamp(t + 0.03, _pack(M.MAVLink_camera_tracking_geo_status_message(
                M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(float(tlat) * 1e7),
                round(float(tlon) * 1e7), 0.0, 3.0, 3.0, 0.0, 5.0, 0.0, 1.0, 50.0, 0.0,
                math.nan, 0), 1)))
        q = [1.0, 0.0, 0.0, 0.0]
        out.append(_stamp(t + 0.05, _pack(M.MAVLink_set_attitude_target_message(
            k * 1000, 1, 1, 0b11000110, q, 0.0, 0.0, 0.0, 0.5), 255)))
    out.append(_stamp(T0 + 0.06, _pack(M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0), 255)))
    out.append(_stamp(T0 + 0.07, _pack(M.MAVLink_command_long_message(  # a forward's peer
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 12, 0, 0, 0, 0, 0), 250)))
    out.sort(key=lambda r: struct.unpack(">Q", r[:8])[0])
    return b"".join(out), truth


def _plan(k: int, *, accepted: bool) -> dict[str, Any]:
    return {"version": 1, "t": float(k),
            "estimate": {"t": float(k), "x": 1.0 * k, "y": 2.0, "vx": 1.0, "vy": 0.0,
                         "sigma": 3.0, "lost_for": 0.0 if accepted else 1.0,
                         "cov": [9.0, 0.0, 9.0]},
            "detections": [{"t": float(k), "x": 1.0 * k, "y": 2.0, "sigma": 3.0, "source": 1,
                            "accepted": True, "reason": None}] if accepted else [],
            "paths": {"1": [[0.0, 0.0, 100.0]]}, "predicted_visibility": 0.5,
            "prediction": None}


def _side(city: CityMap = CITY, steps: int = 10, **header: Any) -> bytes:
    doc = header_record(city, SETTINGS.planner, vehicles=[1], t_unix=T0, tlog="gcs.tlog",
                        segment=0)
    doc.update(header)
    records = [encode_record(doc)]
    for k in range(steps):
        status = {"paused": False, "level": "all", "planner": "paper",
                  "track": {"t": float(k), "x": 1.0 * k, "y": 2.0},
                  "predicted_visibility": 0.5,
                  "uavs": [{"sysid": 1, "profile": "ardupilot", "planned": True,
                            "held": None}],
                  "counters": {"steps": k + 1}}
        records.append(encode_record({"record": "step", "t_unix": T0 + 0.2 + k,
                                      "status": status, "plan": _plan(k, accepted=k % 3 != 2)}))
    return b"".join(records)


def test_a_tlog_and_its_side_record_give_the_flight_at_any_time() -> None:
    tlog, truth = _flight()
    r = FlightRecord.parse([("gcs.tlog", tlog)], [("gcs.tlog.plan.jsonl.gz", _side())])
    assert r.t_start == T0 and r.vehicles == [1] and r.notes == [] and r.skipped == 0
    for k, (x, y) in enumerate(truth):
        s = r.uav_at(1, T0 + k + 0.5)
        assert s is not None and s.t_vehicle == k
        assert (s.x, s.y) == pytest.approx((x, y), abs=0.02)  # degE7 is about 1 cm
        assert s.heading_deg == pytest.approx(90.0) and s.live
        assert s.mode_name == ("GUIDED (15)" if k < 6 else "LOITER (12)")
    assert r.uav_at(1, T0) is None  # before it was heard
    assert [(round(m.t - T0, 2), m.mode_name) for m in r.mode_changes] == [
        (0.1, "GUIDED (15)"), (6.1, "LOITER (12)")]
    # The commands the ground station sent, in both directions' log.
    sent = r.commands_between(-math.inf, T0 + 3.0)
    assert [(c.source, c.command_name or c.type) for c in sent] == [
        (255, "MAV_CMD_DO_SET_MODE"), (250, "MAV_CMD_DO_SET_MODE"),
        (255, "SET_ATTITUDE_TARGET"), (255, "SET_ATTITUDE_TARGET"),
        (255, "SET_ATTITUDE_TARGET")]
    assert sent[2].fields["type_mask"] == 0b11000110 and sent[2].target_system == 1
    dets = r.detections
    assert [d.t_vehicle for d in dets] == [1.0, 3.0, 5.0, 7.0, 9.0]
    assert (dets[0].x, dets[0].y) == pytest.approx((truth[1][0] + 30.0, 10.0), abs=0.02)
    # The step at or before t: its plan view and status.
    assert r.plan_at(T0 + 0.1) is None
    plan = r.plan_at(T0 + 4.5)
    assert plan is not None and plan["t"] == 4.0
    status = r.status_at(T0 + 4.5)
    assert status["track"] == {"t": 4.0, "x": 4.0, "y": 2.0}
    assert status["counters"] == {"steps": 5} and status["level"] == "all"
    uav = status["uavs"][0]
    assert uav["sysid"] == 1 and uav["profile"] == "ardupilot" and uav["planned"]
    assert (uav["x"], uav["y"]) == pytest.approx(truth[4], abs=0.02)
    assert [s.plan["t"] for s in r.steps_between(T0 + 2.0, T0 + 5.0) if s.plan] == [2.0, 3.0,
                                                                                     4.0]
    doc = summary(r)
    assert doc["steps"] == 10 and doc["measured_visibility"] == pytest.approx(0.7)
    assert doc["track_losses"] == 3 and doc["track_lost_longest_s"] == 1.0
    assert doc["commands"] == {"MAV_CMD_DO_SET_MODE": 1, "SET_ATTITUDE_TARGET": 10}
    assert doc["commands_of_others"] == {"250": {"MAV_CMD_DO_SET_MODE": 1}}
    assert doc["detections"] == {"total": 5, "by_sysid": {"1": 5}}


def test_a_tlog_alone_replays_the_uavs_and_says_the_plan_layers_are_absent() -> None:
    tlog, truth = _flight()
    r = FlightRecord.parse([("gcs.tlog", tlog)], city=CITY)
    assert not r.has_plan and r.plan_at(r.t_end) is None and r.steps == []
    assert any("no side record" in n for n in r.notes)
    s = r.status_at(r.t_end)
    assert s["track"] is None and (s["uavs"][0]["x"], s["uavs"][0]["y"]) == pytest.approx(
        truth[-1], abs=0.02)
    assert len(r.detections) == 5
    assert summary(r)["measured_visibility"] is None
    with pytest.raises(FlightRecordError, match=r"gcs.tlog: no side record gives the map"):
        FlightRecord.parse([("gcs.tlog", tlog)])


def test_a_truncated_tlog_replays_what_it_holds_and_says_where_it_ends() -> None:
    tlog, _ = _flight()
    cut = tlog[:len(tlog) // 2 + 7]
    r = FlightRecord.parse([("gcs.tlog", cut)], city=CITY)
    assert any(n.startswith("gcs.tlog: truncated record at offset") for n in r.notes)
    whole = FlightRecord.parse([("gcs.tlog", tlog)], city=CITY)
    assert 0 < len(r.detections) < len(whole.detections)
    assert r.t_end < whole.t_end
    with pytest.raises(FlightRecordError, match="no MAVLink record in it"):
        FlightRecord.parse([("x.tlog", b"this is not a telemetry log at all")], city=CITY)
    with pytest.raises(FlightRecordError, match="no MAVLink record in it"):
        FlightRecord.parse([("x.tlog", b"")], city=CITY)


def test_a_damaged_side_record_is_skipped_and_counted_and_a_cut_one_ends_cleanly() -> None:
    tlog, _ = _flight()
    side = _side()
    members = []  # the members' offsets, from their gzip headers
    i = side.find(b"\x1f\x8b\x08")
    while i >= 0:
        members.append(i)
        i = side.find(b"\x1f\x8b\x08", i + 1)
    third = members[3]  # the header, then steps 0, 1, 2, ...
    flipped = bytearray(side)
    for j in range(third + 12, third + 40):
        flipped[j] ^= 0x5A
    r = FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", bytes(flipped))])
    assert r.skipped == 1 and any(n.startswith(f"p.gz: member at offset {third}")
                                  for n in r.notes)
    assert [s.plan["t"] for s in r.steps if s.plan] == [0.0, 1.0, 3.0, 4.0, 5.0, 6.0, 7.0,
                                                        8.0, 9.0]
    cut = FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", side[:len(side) - 10])])
    assert len(cut.steps) == 9 and any("truncated" in n for n in cut.notes)
    # A member whose JSON is no step record is skipped too.
    junk = side + zlib.compress(b"x") + encode_record({"record": "step", "t_unix": "late"})
    r = FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", junk)])
    assert len(r.steps) == 10 and r.skipped == 2


def test_a_side_record_of_another_version_or_format_is_refused() -> None:
    tlog, _ = _flight()
    with pytest.raises(FlightRecordError, match=r"p.gz: a side record of version 2/1; this "
                                                r"persense reads 1/1"):
        FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", _side(version=2))])
    with pytest.raises(FlightRecordError, match=r"p.gz: not a side record"):
        FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", _side(format="other"))])
    header = header_record(CITY, SETTINGS.planner, vehicles=[1], t_unix=T0, tlog="gcs.tlog",
                           segment=0)
    steps_only = _side()[len(encode_record(header)):]
    with pytest.raises(FlightRecordError, match=r"p.gz: no header in the side record"):
        FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", steps_only)])


def test_a_tlog_of_another_map_is_refused() -> None:
    tlog, _ = _flight()
    doc = map_to_dict(CITY)
    doc["origin"] = {**doc["origin"], "lat": 60.17, "lon": 24.94}
    elsewhere = map_from_dict(doc)
    with pytest.raises(FlightRecordError, match=r"gcs.tlog: its vehicles fly \d+ km from the "
                                                r"map's extent: a tlog of another map"):
        FlightRecord.parse([("gcs.tlog", tlog)], city=elsewhere)
    with pytest.raises(FlightRecordError, match="recorded over another map"):
        FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", _side())], city=elsewhere)
    # The side record of another run: its steps a day away from the tlog's.
    late = FlightRecord.parse([("gcs.tlog", tlog)], [("p.gz", _side())])
    assert late.steps
    shifted, _ = _flight()
    moved = b"".join(struct.pack(">Q", struct.unpack(">Q", r[:8])[0] + 86_400_000_000) + r[8:]
                     for r in _records(shifted))
    with pytest.raises(FlightRecordError, match="the side record of another run"):
        FlightRecord.parse([("gcs.tlog", moved)], [("p.gz", _side())])


def _records(tlog: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(tlog):
        n = 8 + 12 + tlog[i + 9] if tlog[i + 8] == 0xFD else 8 + 8 + tlog[i + 9]
        out.append(tlog[i:i + n])
        i += n
    return out


def test_the_side_record_keeps_its_headers_bounded_and_rotates_with_the_tlog(
        tmp_path: Path) -> None:
    # A directory that does not exist yet: every write fails (counted), the memory stays
    # bounded with the header kept, and when it appears the newest steps are written.
    base = tmp_path / "later" / "gcs.tlog"
    header = header_record(CITY, SETTINGS.planner, vehicles=[1], t_unix=T0, tlog="gcs.tlog",
                           segment=0)
    writer = PlanRecordWriter(base, header, max_pending_bytes=8 * 1024, flush_interval_us=0)
    status = {"paused": False, "uavs": [], "counters": {}, "noise": np.arange(8).tolist()}
    for k in range(40):
        writer.write_step(t_unix=T0 + k, status=status, plan=_plan(k, accepted=True),
                          segment=0)
    assert writer.write_errors > 0 and writer.error is not None
    assert writer.records_dropped > 0 and writer.pending_bytes <= 8 * 1024 + len(
        encode_record(header))
    base.parent.mkdir()
    for k in range(40, 45):
        writer.write_step(t_unix=T0 + k, status=status, plan=_plan(k, accepted=True),
                          segment=1 if k >= 43 else 0)
    writer.close()
    assert writer.error is None
    tlog, _ = _flight()
    first = side_path(base)
    second = side_path(tmp_path / "later" / "gcs.1.tlog")
    assert first.name == "gcs.tlog.plan.jsonl.gz" and second.exists()
    r = FlightRecord.parse([("gcs.tlog", tlog)], [(first.name, first.read_bytes())])
    kept = [round(s.t - T0) for s in r.steps]
    assert kept == list(range(kept[0], 43)) and kept[0] > 0  # the newest, in one run
    assert len(kept) + writer.records_dropped == 43
    r2 = FlightRecord.parse([("gcs.tlog", tlog)], [(second.name, second.read_bytes())])
    assert [round(s.t - T0) for s in r2.steps] == [43, 44]  # its own header first
    assert r2.header is not None and r2.header["segment"] == 1
    assert r2.header["tlog"] == "gcs.1.tlog"


def test_the_loader_reads_a_run_s_files_and_names_what_it_cannot(tmp_path: Path) -> None:
    tlog, _ = _flight()
    (tmp_path / "gcs.tlog").write_bytes(tlog)
    side_path(tmp_path / "gcs.tlog").write_bytes(_side())
    r = load_flight_record(tmp_path / "gcs.tlog")
    assert r.has_plan and len(r.steps) == 10
    with pytest.raises(FlightRecordError, match=r"nope.tlog: no such file"):
        load_flight_record(tmp_path / "nope.tlog")
    with pytest.raises(FlightRecordError, match="is a directory"):
        load_flight_record(tmp_path)


def test_a_reader_that_goes_away_ends_persense_replay_quietly(tmp_path: Path) -> None:
    # `persense replay run.tlog --at 5 | head`: the pipe closes before the command has
    # written; no traceback, the shell's 141 (128 + SIGPIPE).
    tlog, _ = _flight()
    (tmp_path / "gcs.tlog").write_bytes(tlog)
    side_path(tmp_path / "gcs.tlog").write_bytes(_side())
    proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "replay",
                             str(tmp_path / "gcs.tlog"), "--at", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141 and err == ""
